"""Start schedules beyond the default: is a third start (a short isotropic warm-up) worth it?

    python benchmarks/starts_schedules.py                 # face50 (needs ../shared/data)

Each schedule is a tuple of warm-up limits, one per start (0 = cold start, k = isotropic
warm-up of at most k iterations, then the anisotropic model); the start with the lowest final
objective wins (``select="objective"`` in the ``aniso_cpd_jax.em.StartPlan`` given to the
compiled program; the public ``register(starts=...)`` names limits 0 and
``Starts(warm_iters=...)``).  Data: CPD's face50 -- the face X.txt registered onto each of the
50 real deformations Y_k observed under rotated anisotropic noise (std 0.005, 0.005, 0.05 of
the RMS radius along random axes), the points shuffled.  Faces 1-25 choose, 26-50 are held out.
Reports the mean RMSE to the noise-free face, the worst per-face ratio to CPD and the mean total
number of EM iterations (all starts), per half.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import rmse  # noqa: E402

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets, diff, em  # noqa: E402
from aniso_cpd_jax.api import Config, _register_impl  # noqa: E402

FACE50 = Path(__file__).resolve().parents[2] / "shared" / "data" / "cpd" / "face50"
CAP = 75  # max_iter // 2 for the default max_iter = 150


def run(X, Y, noise, limits):
    """register(X, Y, noise=noise) with one start per warm-up limit (the compiled program, called
    with a start plan that ``register(starts=...)`` cannot spell: several warm-up limits)."""
    one_x, one_y = jnp.ones(X.shape[0]), jnp.ones(Y.shape[0])
    f = lambda v: jnp.asarray(v, jnp.float64)  # noqa: E731
    plan = em.StartPlan(names=tuple(f"start{i}" for i in range(len(limits))), warm_limits=limits,
                        inits=(0,) * len(limits), strategy="map", select="objective")
    config = Config(transform="nonrigid", noise=noise, max_iter=150, normalize=True, low_rank=None,
                    order="cpd", grad_mode=diff.as_grad_mode("implicit"), scale=True, plan=plan,
                    downsample=None, estep=acpd.EStep())
    r = _register_impl(jnp.asarray(X), jnp.asarray(Y), one_x, one_y, f(2.0), f(2.0), f(0.0), f(1e-5),
                       config=config)
    return np.asarray(r.moved), int(np.sum(np.asarray(r.start_iters)))


def main():
    if not (FACE50 / "X.txt").exists():
        print(f"face50 not found under {FACE50}: nothing to do")
        return
    Y = np.loadtxt(FACE50 / "X.txt")
    schedules = {"cold only (paper)": (0,), "isotropic only": (CAP,),
                 "default: cold + isotropic": (0, CAP), "cold + 5-iteration warm-up + isotropic": (0, 5, CAP),
                 "cold + 10-iteration warm-up + isotropic": (0, 10, CAP)}
    rm = {k: [] for k in schedules}
    it = {k: [] for k in schedules}
    cpd = []
    for k in range(1, 51):
        T = np.loadtxt(FACE50 / f"Y_{k:02d}.txt")
        rng = np.random.default_rng(k)
        R = datasets.random_rotation(3, rng)
        X = T + datasets.anisotropic_noise(len(T), (0.005, 0.005, 0.05), R, seed=1000 + k)
        X = X[rng.permutation(len(X))]
        err = lambda m: rmse(m, T)  # noqa: E731
        cpd.append(err(run(X, Y, "isotropic", (0,))[0]))
        for name, lim in schedules.items():
            m, n = run(X, Y, "anisotropic", lim)
            rm[name].append(err(m))
            it[name].append(n)
    cpd = np.array(cpd)
    for half, sl in (("faces 1-25 (choose)", slice(0, 25)), ("faces 26-50 (held out)", slice(25, 50))):
        print(f"\n{half}: CPD mean RMSE {cpd[sl].mean():.4f}")
        print(f"  {'schedule':42s} {'mean RMSE':>9s} {'vs CPD':>7s} {'worst ratio':>11s} {'iterations':>10s}")
        for name in schedules:
            a = np.array(rm[name])[sl]
            print(f"  {name:42s} {a.mean():9.4f} {100 * (a.mean() / cpd[sl].mean() - 1):+6.1f}% "
                  f"{np.max(a / cpd[sl]):11.2f} {np.mean(np.array(it[name])[sl]):10.1f}")


if __name__ == "__main__":
    import argparse

    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()
    main()
