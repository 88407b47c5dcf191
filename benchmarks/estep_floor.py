"""The dense E-step against the exp + GEMM floor (issue 10, item 4), in one run on one data set.

    python benchmarks/estep_floor.py                          # M = N = 5000, d = 3, float64
    python benchmarks/estep_floor.py --n 2000 --dtype float32 --reps 9 --md out.md

What is timed (ms per call; every repetition runs all entries in a new random order, each once
untimed and then once timed; the table gives medians, and the speed-up column the median of
the ratios to the E-step with ``jnp.exp`` (as it was before ``poly_exp``) paired within a
repetition, so the ratios hold on a machine shared with other jobs):

* floor, NumPy: ``np.exp`` over the M x N array of log-kernels (into a preallocated array) plus
  the two GEMMs of the E-step's shapes, M x (d+1) @ (d+1) x N and M x N @ N x (d+1);
* floor, jnp: the same three operations in one jitted function (whole arrays, no blocks);
* the E-step as the library runs it (jitted ``estep``, ``choose_block``) and variants of its
  block body: the tile's exp as ``jnp.exp`` or as ``estep.poly_exp`` (a polynomial in plain jnp
  ops), at the automatic block size and at fixed block sizes; and ``no exp`` (the exp replaced
  by 1 + z: wrong numbers, a lower bound on what any exp could reach inside this loop).

Accuracy: the max relative error (max |a - b| / max |b|) of P1, PX, Pt1 and the relative nll
difference, each against the float64 E-step with ``jnp.exp`` at the automatic block.
"""

from __future__ import annotations

import argparse
import importlib
import os
import platform
import time
from functools import partial

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from aniso_cpd_jax import datasets  # noqa: E402

es = importlib.import_module("aniso_cpd_jax.estep")
_BLOCK_STATS = es._block_stats


def _data(n, dtype):
    case = datasets.synthetic_case(n, stds=(0.005, 0.005, 0.03), seed=0)
    X = jnp.asarray(case.X, dtype)
    T = jnp.asarray(case.Y, dtype)
    L = jnp.linalg.cholesky(jnp.asarray(case.cov, dtype) * 4.0)
    return X, T, L


def _floor_inputs(X, T, L):
    """The E-step's GEMM operands for the whole M x N problem (as NumPy arrays)."""
    X64, T64, L64 = (np.asarray(a, np.float64) for a in (X, T, L))
    center = X64.mean(0)
    Li = np.linalg.inv(L64)
    Tw, Xw = (T64 - center) @ Li.T, (X64 - center) @ Li.T
    A = np.concatenate([Tw, -0.5 * np.sum(Tw * Tw, 1, keepdims=True)], 1)
    Xa = np.concatenate([Xw, np.ones((len(Xw), 1))], 1)
    mx = (A @ Xa.T).max(0)
    V = np.concatenate([X64, np.ones((len(X64), 1))], 1)
    dt = np.dtype(X.dtype)
    return A.astype(dt), np.ascontiguousarray(Xa.T.astype(dt)), mx.astype(dt), V.astype(dt)


def numpy_floor(A, XaT, mx, V):
    G = np.empty((A.shape[0], XaT.shape[1]), A.dtype)

    def run():
        np.matmul(A, XaT, out=G)
        np.subtract(G, mx, out=G)
        np.exp(G, out=G)
        return G @ V

    return run


def jnp_floor(A, XaT, mx, V):
    f = jax.jit(lambda A, XaT, mx, V: jnp.exp(A @ XaT - mx) @ V)
    args = tuple(jnp.asarray(a) for a in (A, XaT, mx, V))
    jax.block_until_ready(f(*args))
    return lambda: f(*args)


def _one_plus(z):
    return 1.0 + z


def estep_variant(X, T, L, exp=None, block=None):
    """Jitted E-step whose block body uses ``exp`` for the tile (None: the library's own)."""
    n, m = X.shape[0], T.shape[0]
    dt = X.dtype
    if exp is not None:
        es._block_stats = partial(_BLOCK_STATS, exp=exp)
    try:
        f = jax.jit(lambda X, T, L: es.estep(X, T, L, jnp.asarray(0.1, dt), jnp.ones(n, dt),
                                             jnp.ones(m, dt), block=block))
        jax.block_until_ready(f(X, T, L))  # traced and compiled with the variant in place
    finally:
        es._block_stats = _BLOCK_STATS
    return lambda: f(X, T, L), f


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5000)
    ap.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    ap.add_argument("--reps", type=int, default=9)
    ap.add_argument("--blocks", default="32,64,128,256", help="fixed block sizes to try")
    ap.add_argument("--md", default=None, help="also write the table to this Markdown file")
    a = ap.parse_args(argv)
    n, dtype = a.n, jnp.dtype(a.dtype)
    load0 = os.getloadavg()[0]
    X, T, L = _data(n, dtype)
    auto = es.choose_block(n, n)

    entries = {}  # name -> (callable, jitted estep or None)
    fl = _floor_inputs(X, T, L)
    entries["floor, NumPy exp + 2 GEMMs"] = (numpy_floor(*fl), None)
    entries["floor, jnp exp + 2 GEMMs"] = (jnp_floor(*fl), None)
    entries[f"estep (library, block {auto})"] = estep_variant(X, T, L)
    entries[f"jnp.exp, block {auto}"] = estep_variant(X, T, L, exp=jnp.exp)
    entries[f"poly_exp, block {auto}"] = estep_variant(X, T, L, exp=es.poly_exp)
    for b in (int(s) for s in a.blocks.split(",") if s):
        entries[f"jnp.exp, block {b}"] = estep_variant(X, T, L, exp=jnp.exp, block=b)
        entries[f"poly_exp, block {b}"] = estep_variant(X, T, L, exp=es.poly_exp, block=b)
    entries[f"no exp (1 + z; wrong values), block {auto}"] = estep_variant(X, T, L, exp=_one_plus)

    names = list(entries)
    ts = {k: [] for k in names}
    rng = np.random.default_rng(0)
    for _ in range(a.reps):
        for i in rng.permutation(len(names)):  # a new order each repetition
            k = names[i]
            fn = entries[k][0]
            jax.block_until_ready(fn())  # untimed: the previous entry's data out of the caches
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            ts[k].append(time.perf_counter() - t0)
    med = {k: 1e3 * float(np.median(v)) for k, v in ts.items()}
    base = f"jnp.exp, block {auto}"  # the E-step as it was before poly_exp
    # paired within each repetition (the load of a shared machine drifts between repetitions)
    paired = {k: float(np.median(np.asarray(ts[base]) / np.asarray(v))) for k, v in ts.items()}

    # accuracy against the float64 E-step with jnp.exp at the automatic block
    X64, T64, L64 = (jnp.asarray(v, jnp.float64) for v in (X, T, L))
    ref = estep_variant(X64, T64, L64, exp=jnp.exp)[1](X64, T64, L64)

    def errs(st):
        out = []
        for f in ("P1", "PX", "Pt1"):
            u, v = np.asarray(getattr(st, f), np.float64), np.asarray(getattr(ref, f))
            out.append(float(np.max(np.abs(u - v)) / np.max(np.abs(v))))
        out.append(abs(float(st.nll) - float(ref.nll)) / abs(float(ref.nll)))
        return out

    npf = med["floor, NumPy exp + 2 GEMMs"]
    jf = med["floor, jnp exp + 2 GEMMs"]
    head = (f"M = N = {n}, d = 3, {a.dtype}; {a.reps} interleaved repetitions, medians; "
            f"{platform.processor() or platform.machine()}, jax {jax.__version__}, "
            f"numpy {np.__version__}; load average {load0:.1f} before, "
            f"{os.getloadavg()[0]:.1f} after")
    lines = [head, "",
             f"| entry | ms | / NumPy floor | / jnp floor | speed-up vs jnp.exp, block {auto} | "
             "P1 err | PX err | Pt1 err | nll err |",
             "|---|---|---|---|---|---|---|---|---|"]
    for k in names:
        f = entries[k][1]
        e = ["-"] * 4 if f is None else ["%.1e" % v for v in errs(f(X, T, L))]
        lines.append(f"| {k} | {med[k]:.1f} | {med[k] / npf:.2f} | {med[k] / jf:.2f} | "
                     f"{paired[k]:.2f} | " + " | ".join(e) + " |")
    print("\n".join(lines))
    if a.md:
        with open(a.md, "w") as fh:
            fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
