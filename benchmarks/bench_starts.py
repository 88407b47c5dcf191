"""Cost of several starts: ``register(starts=...)`` against one isotropic (CPD) registration.

    python benchmarks/bench_starts.py                       # M = N = 1500, exact kernel
    python benchmarks/bench_starts.py --n 3000 --iters 15 --repeats 5

Every configuration runs the same number of EM iterations (``tol=0``, ``max_iter=--iters``), so
the ratio measures the cost of the schedule, not of convergence:

* ``isotropic``: CPD (one start) -- the reference, ratio 1;
* ``cold``: the anisotropic model, one start;
* ``isotropic start``: the anisotropic model after an isotropic warm-up (one start);
* ``default (map)``: both starts, one after the other inside one compiled program;
* ``default (vmap)``: both starts as one vectorised loop.

A 3-D blob with a smooth deformation and rotated anisotropic noise, float64, non-rigid,
beta = lam = 2.  Times are warm (the compiled function's second and later calls), medians of
interleaved repeats; the first call is reported separately (compilation included).  Compare the
ratios within one run: the machine is shared.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1500, help="M = N")
    ap.add_argument("--iters", type=int, default=15, help="EM iterations (tol = 0)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--low-rank", type=int, default=None)
    a = ap.parse_args()
    case = datasets.synthetic_case(a.n, stds=(0.01, 0.01, 0.05), seed=0)
    X, Y = case.X, case.Y
    common = dict(max_iter=a.iters, tol=0.0, low_rank=a.low_rank)
    warm = a.iters // 2
    configs = {
        "isotropic": dict(noise="isotropic"),
        "cold": dict(starts=("cold",)),
        "isotropic start": dict(starts=acpd.Starts(("isotropic",), warm_iters=warm)),
        "default (map)": dict(starts=acpd.Starts(("cold", "isotropic"), warm_iters=warm,
                                                 strategy="map")),
        "default (vmap)": dict(starts=acpd.Starts(("cold", "isotropic"), warm_iters=warm,
                                                  strategy="vmap")),
    }
    first, times, moved = {}, {k: [] for k in configs}, {}
    for k, c in configs.items():
        t0 = time.perf_counter()
        r = acpd.register(X, Y, **common, **c)
        r.moved.block_until_ready()
        first[k] = time.perf_counter() - t0
        moved[k] = np.asarray(r.moved)
    for _ in range(a.repeats):
        for k, c in configs.items():
            t0 = time.perf_counter()
            acpd.register(X, Y, **common, **c).moved.block_until_ready()
            times[k].append(time.perf_counter() - t0)
    base = np.median(times["isotropic"])
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}; M = N = {a.n}, "
          f"{'exact kernel' if a.low_rank is None else f'rank {a.low_rank}'}, {a.iters} iterations "
          f"(tol 0), float64, median of {a.repeats}")
    print(f"{'configuration':18s} {'warm s':>8s} {'ratio':>7s} {'first s':>8s}")
    for k in configs:
        med = np.median(times[k])
        print(f"{k:18s} {med:8.3f} {med / base:7.2f} {first[k]:8.2f}")
    print("max |moved(map) - moved(vmap)|:",
          float(np.max(np.abs(moved["default (map)"] - moved["default (vmap)"]))))


if __name__ == "__main__":
    main()
