"""Batched registration: register_batch's two strategies against a Python loop over register.

    python benchmarks/bench_batch.py                  # generated 3-D family (+ face50 if present)
    python benchmarks/bench_batch.py --repeats 7 --noise isotropic

Each case registers one template to B shapes (the shape-model workload), non-rigid, beta = lam
= 2, tol 1e-6, max_iter 80, float64, one device:

* ``vmap``: ``register_batch(..., strategy="vmap")`` -- one vectorised EM loop for the batch,
  which runs until the slowest item has converged;
* ``map``: ``register_batch(..., strategy="map")`` -- ``lax.map`` over the items inside the one
  compiled program, each loop stopping at its own convergence (the CPU default, "auto");
* ``loop``: a Python loop over a jitted ``register`` (blocking on each result).

Reports warm seconds (median over interleaved repeats; the first, compiling call separately),
ratios to ``map``, the iteration counts (sum over items vs B x max, the work a vectorised loop
does) and the largest difference of ``moved`` between the strategies.  The shared machine is
noisy: compare ratios within one run.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets  # noqa: E402

FACE50 = Path(__file__).resolve().parents[2] / "shared" / "data" / "cpd" / "face50"


def cases(n_family: int, m_family: int):
    fam = datasets.shape_family(n_family, n=m_family, seed=2, rotate=0.1, stds=(0.15, 0.1, 0.06),
                                noise=0.005)
    out = [("generated family", [np.asarray(s) for s in fam.shapes], np.asarray(fam.template))]
    if (FACE50 / "X.txt").exists():
        sub = np.arange(0, 392, 3)
        rng = np.random.default_rng(0)
        template = np.loadtxt(FACE50 / "X.txt")[sub]
        faces = [np.loadtxt(FACE50 / f"Y_{k:02d}.txt")[sub] for k in range(1, 41)]
        out.append(("face50 (40 x 131)", [f[rng.permutation(len(f))] for f in faces], template))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--noise", default="anisotropic")
    ap.add_argument("--family", type=int, default=40, help="shapes in the generated family")
    ap.add_argument("--points", type=int, default=150, help="points per generated shape")
    a = ap.parse_args()
    opts = dict(beta=2.0, lam=2.0, max_iter=80, tol=1e-6, noise=a.noise)
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}, {len(jax.devices())} device(s); "
          f"noise={a.noise}")
    for name, shapes, template in cases(a.family, a.points):
        Xs = jnp.asarray(np.stack(shapes))
        T = jnp.asarray(template)
        one = jax.jit(lambda X: acpd.register(X, T, **opts))
        runs = {
            "vmap": lambda: acpd.register_batch(Xs, T, strategy="vmap", shard=False, **opts),
            "map": lambda: acpd.register_batch(Xs, T, strategy="map", shard=False, **opts),
            "loop": lambda: [jax.block_until_ready(one(X)) for X in Xs],
        }
        cold, times, outs = {}, {k: [] for k in runs}, {}
        for k, f in runs.items():
            t = time.perf_counter()
            outs[k] = jax.block_until_ready(f())
            cold[k] = time.perf_counter() - t
        for _ in range(a.repeats):
            for k, f in runs.items():
                t = time.perf_counter()
                jax.block_until_ready(f())
                times[k].append(time.perf_counter() - t)
        med = {k: float(np.median(v)) for k, v in times.items()}
        it = np.array([int(r.n_iter) for r in outs["loop"]])
        moved = {"vmap": outs["vmap"].moved, "map": outs["map"].moved,
                 "loop": jnp.stack([r.moved for r in outs["loop"]])}
        print(f"\n{name}: B = {Xs.shape[0]}, M = {T.shape[0]}, N = {Xs.shape[1]}; iterations "
              f"sum {it.sum()} vs B x max {len(it) * it.max()} ({len(it) * it.max() / it.sum():.2f}x)")
        print(f"{'strategy':<8} {'warm s':>8} {'/ map':>7} {'cold s':>8}")
        for k in runs:
            print(f"{k:<8} {med[k]:8.3f} {med[k] / med['map']:7.2f} {cold[k]:8.2f}")
        print("max |moved| difference: vmap-loop %.1e, map-loop %.1e" % (
            float(jnp.max(jnp.abs(moved["vmap"] - moved["loop"]))),
            float(jnp.max(jnp.abs(moved["map"] - moved["loop"])))))


if __name__ == "__main__":
    main()
