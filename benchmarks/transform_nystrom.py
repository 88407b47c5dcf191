"""Mapping every model point through a downsampled low-rank fit: the Nystrom extension through
the factor's pivots (what ``transform`` uses) against the exact-kernel sum G(Z, Y) V over all
kept model points (what it used before), both timed in one process on the same fit.

    python benchmarks/transform_nystrom.py [--n 100000] [--downsample 5000] [--low-rank 100]

Prints the number of pivots, the largest difference of the two maps (normalised frame), the RMSE
of each to the noise-free truth and the warm time of each (three interleaved repetitions).
The case is ``benchmarks/large.py``'s (float64, beta = lambda = 2, at most 50 iterations).
"""

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import large  # noqa: E402

import aniso_cpd_jax as acpd  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--downsample", type=int, default=5000)
    ap.add_argument("--low-rank", type=int, default=100)
    a = ap.parse_args()
    c = large.make_case(a.n)
    r = acpd.register(c.X, c.Y, beta=large.BETA, lam=large.LAM, max_iter=large.MAX_ITER,
                      tol=large.TOL, low_rank=a.low_rank, downsample=a.downsample)
    nys = r.fitted
    if nys.A is None:
        sys.exit("this fit has no Nystrom extension (exact kernel, or M <= 512)")
    gform = nys._replace(Yp=None, A=None)
    Yn = (jnp.asarray(c.Y) - r.frame.y_mean) / r.frame.y_scale
    app = jax.jit(r.tmodel.apply_new)
    a1 = app(nys, Yn).block_until_ready()
    a2 = app(gform, Yn).block_until_ready()

    def rmse(T):
        m = np.asarray(T * r.frame.x_scale + r.frame.x_mean)
        return float(np.sqrt(np.mean(np.sum((m - c.X_clean) ** 2, 1))))

    print(f"M = N = {a.n}, downsample = {a.downsample}, low_rank = {a.low_rank}: "
          f"{nys.Yp.shape[0]} pivots")
    print(f"max |Nystrom - G(Z, Y) V| = {float(jnp.abs(a1 - a2).max()):.2e} (normalised frame)")
    print(f"RMSE to the truth: Nystrom {rmse(a1):.6f}, G(Z, Y) V {rmse(a2):.6f}")
    times = {"nystrom": [], "gform": []}
    for _ in range(3):
        for tag, f in (("nystrom", nys), ("gform", gform)):
            t = time.perf_counter()
            app(f, Yn).block_until_ready()
            times[tag].append(time.perf_counter() - t)
    tn, tg = min(times["nystrom"]), min(times["gform"])
    print(f"transform of {a.n} points: Nystrom {tn:.3f} s, G(Z, Y) V {tg:.3f} s, "
          f"ratio {tg / tn:.1f}x")


if __name__ == "__main__":
    main()
