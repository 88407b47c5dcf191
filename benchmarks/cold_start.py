"""Cold start of one registration: import, trace, lower, compile and the first run, timed apart.

    python benchmarks/cold_start.py                   # M = N = 1000, anisotropic, default options
    python benchmarks/cold_start.py --noise isotropic --n 2000

Run it in a fresh process each time (the point is the first call); float64.
"""

from __future__ import annotations

import argparse
import time

t_start = time.perf_counter()
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets  # noqa: E402

t_import = time.perf_counter() - t_start


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--noise", default="anisotropic")
    a = ap.parse_args()
    c = datasets.synthetic_case(a.n, seed=0)
    X, Y = jnp.asarray(c.X), jnp.asarray(c.Y)
    f = jax.jit(lambda X, Y: acpd.register(X, Y, noise=a.noise))
    t = [time.perf_counter()]
    traced = f.trace(X, Y)
    t.append(time.perf_counter())
    lowered = traced.lower()
    t.append(time.perf_counter())
    compiled = lowered.compile()
    t.append(time.perf_counter())
    r = compiled(X, Y)
    r.moved.block_until_ready()
    t.append(time.perf_counter())
    r = compiled(X, Y)
    r.moved.block_until_ready()
    t.append(time.perf_counter())
    d = [t[i + 1] - t[i] for i in range(5)]
    print(f"M = N = {a.n}, {a.noise}: import {t_import:.2f} s | trace {d[0]:.2f} lower {d[1]:.2f} "
          f"compile {d[2]:.2f} first run {d[3]:.2f} -> cold {sum(d[:4]):.2f} s | warm run {d[4]:.2f} s "
          f"({int(r.n_iter)} iterations)")


if __name__ == "__main__":
    main()
