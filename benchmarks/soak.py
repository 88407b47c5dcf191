"""Soak test: one long-lived process (a training pipeline, a notebook) running many
registrations over many configurations -- sizes, transforms, noise models, gradients, vmap --
without crashing, with its memory reported.

    python benchmarks/soak.py                    # 4 transforms x 3 noise models x 4 sizes, x5 seeds
    python benchmarks/soak.py --clear-every 12   # jax.clear_caches() every 12 configurations
    python benchmarks/soak.py --quick            # a smaller run (CI smoke)

Prints, per group of configurations, the registrations run, the resident memory (RSS) now and
its peak, the compiled programs held by register's jit cache, the process's memory mappings and
the elapsed time; at the end the RSS growth after the first group (the process's fixed start-up
cost excluded).  Every compiled program keeps ~300 (forward) to ~1000 (gradient) mappings
alive, against Linux's default limit of 65530 per process: a process that keeps compiling new
programs crashes inside XLA's compiler once it is reached ("LLVM compilation error: Cannot
allocate memory", then a segfault).  ``--clear-every`` shows the remedy (``jax.clear_caches()``).  Every
result is checked for finiteness and convergence status, so a silent failure is counted too.
"""

from __future__ import annotations

import argparse
import itertools
import os
import resource
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import api, datasets  # noqa: E402


def rss_mib() -> float:
    """Current resident set size (MiB), from /proc (Linux); the peak where /proc is absent."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return peak_mib()


def n_maps() -> int:
    """Memory mappings of this process (Linux; -1 elsewhere).  Each compiled XLA:CPU program
    keeps its kernels' code mapped, and Linux allows 65530 mappings per process
    (vm.max_map_count): past it, XLA's LLVM JIT fails and the process crashes."""
    try:
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)
    except OSError:
        return -1


def peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def configurations(quick: bool):
    transforms = ("nonrigid", "rigid", "affine", "rigid+nonrigid")
    noises = ("isotropic", "diagonal", "anisotropic")
    sizes = (80, 150) if quick else (80, 120, 160, 240)
    for t, nz, n in itertools.product(transforms, noises, sizes):
        yield ("register", n, {"transform": t, "noise": nz})
    grads = [("grad", 100, {}), ("grad", 100, {"transform": "rigid"}),
             ("grad", 100, {"transform": "affine", "noise": "diagonal"}),
             ("grad", 100, {"grad_mode": "unrolled", "max_iter": 30})]
    vmaps = [("vmap", 100, {"max_iter": 40}), ("vmap", 100, {"transform": "rigid", "max_iter": 40})]
    extras = [("register", 150, {"low_rank": 30}), ("register", 150, {"x_cov": True}),
              ("register", 150, {"downsample": acpd.Downsample(100, refine=5)}),
              ("register", 150, {"estep": "local"}), ("register", 150, {"pad_to": "bucket"}),
              ("callback", 150, {})]
    yield from grads[: 2 if quick else None]
    yield from vmaps[: 1 if quick else None]
    yield from extras[: 2 if quick else None]


_JITTED = {}  # one jitted function per configuration, reused by its seeds (as a pipeline would)


def run_one(kind, n, kw, seed):
    case = datasets.synthetic_case(n, stds=(0.01, 0.01, 0.05), seed=seed)
    kw = dict(kw)
    if kw.get("x_cov") is True:
        kw["x_cov"] = np.full(n, 1e-4)
    if kind in ("register", "callback"):
        cb = (lambda *a: None) if kind == "callback" else None
        r = acpd.register(case.X, case.Y, callback=cb, **kw)
        out = np.asarray(r.moved)
        ok = np.all(np.isfinite(out)) and int(r.status) in (0, 1)
    elif kind == "grad":
        X, Y = jnp.asarray(case.X), jnp.asarray(case.Y)
        key = (kind, n, repr(sorted(kw.items())))
        if key not in _JITTED:
            _JITTED[key] = jax.jit(jax.value_and_grad(
                lambda Yv, Xv: jnp.mean((acpd.register(Xv, Yv, **kw).moved - Xv) ** 2)))
        v, g = _JITTED[key](Y, X)
        ok = bool(np.isfinite(float(v)) and np.all(np.isfinite(np.asarray(g))))
    else:  # vmap of 4 pairs
        cs = [datasets.synthetic_case(n, seed=seed + k) for k in range(4)]
        Xs = jnp.stack([jnp.asarray(c.X) for c in cs])
        Ys = jnp.stack([jnp.asarray(c.Y) for c in cs])
        key = (kind, n, repr(sorted(kw.items())))
        if key not in _JITTED:
            _JITTED[key] = jax.jit(jax.vmap(lambda x, y: acpd.register(x, y, **kw).moved))
        out = _JITTED[key](Xs, Ys)
        ok = bool(np.all(np.isfinite(np.asarray(out))))
    return ok


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5, help="registrations per configuration")
    ap.add_argument("--clear-every", type=int, default=0,
                    help="jax.clear_caches() after every K configurations (0: never)")
    ap.add_argument("--quick", action="store_true", help="fewer configurations and seeds")
    a = ap.parse_args()
    seeds = 2 if a.quick and a.seeds == 5 else a.seeds
    cfgs = list(configurations(a.quick))
    print(f"soak: {len(cfgs)} configurations x {seeds} seeds; jax {jax.__version__}; "
          f"clear every {a.clear_every or 'never'}")
    print(f"{'configs':>7} {'runs':>5} {'failed':>6} {'RSS MiB':>8} {'peak MiB':>8} "
          f"{'jit cache':>9} {'mappings':>8} {'s':>7}")
    t0 = time.perf_counter()
    runs = failed = 0
    first_rss = None
    group = max(1, len(cfgs) // 8)
    for i, (kind, n, kw) in enumerate(cfgs, 1):
        for s in range(seeds):
            runs += 1
            failed += not run_one(kind, n, kw, s)
        if a.clear_every and i % a.clear_every == 0:
            jax.clear_caches()
            _JITTED.clear()
        if i % group == 0 or i == len(cfgs):
            r = rss_mib()
            first_rss = r if first_rss is None else first_rss
            print(f"{i:>7d} {runs:>5d} {failed:>6d} {r:>8.0f} {peak_mib():>8.0f} "
                  f"{api._register_impl._cache_size():>9d} {n_maps():>8d} "
                  f"{time.perf_counter() - t0:>7.1f}",
                  flush=True)
    print(f"done: {runs} registrations over {len(cfgs)} configurations, {failed} failed; RSS grew "
          f"{rss_mib() - first_rss:.0f} MiB after the first group (peak {peak_mib():.0f} MiB); "
          f"{n_maps()} memory mappings (the limit: vm.max_map_count)")
    raise SystemExit(1 if failed else 0)


if __name__ == "__main__":
    main()
