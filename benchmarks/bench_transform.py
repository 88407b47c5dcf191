"""``RegistrationResult.transform(Z)`` on many new points: the streamed kernel product.

    python benchmarks/bench_transform.py                         # 100 000 points, fit on 5000
    python benchmarks/bench_transform.py --n-full 20000 --dense  # also the dense formula

Registers a random subsample (``--n-fit`` points of each set, anisotropic, ``low_rank=100``)
of a generated 3-D blob with a smooth deformation and rotated anisotropic noise, then maps all
``--n-full`` model points through the fitted field with ``res.transform``; then the same in
one call, ``register(X, Y, downsample=--n-fit)``.  Reports the warm
seconds of the fit and of the transform, the transform's first (compiling) call, the RMSE of
the mapped full set to its noise-free truth, its mean distance to the true surface (scipy's
KD-tree) and the peak RSS of the process.  ``--dense`` also
times the dense formula Z + G(Z, Y) V (the |Z| x M kernel materialised, as before the streamed
product), only sensible for |Z| M up to a few 10^8.  float64 (``--float32`` for float32).
"""

from __future__ import annotations

import argparse
import resource
import time

import jax
import numpy as np


def first_and_warm(fn):
    """(result, seconds of the first call, seconds of a second call) of fn() (blocking)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, first, time.perf_counter() - t0


def surface_distance(P, S):
    """Mean distance from the points P to the nearest point of the (dense) truth S."""
    from scipy.spatial import cKDTree

    return float(np.mean(cKDTree(S).query(P)[0]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-full", type=int, default=100_000)
    ap.add_argument("--n-fit", type=int, default=5000)
    ap.add_argument("--low-rank", type=int, default=100)
    ap.add_argument("--dense", action="store_true")
    ap.add_argument("--float32", action="store_true")
    a = ap.parse_args()
    if not a.float32:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import aniso_cpd_jax as acpd
    from aniso_cpd_jax import datasets
    from aniso_cpd_jax.kernels import gaussian_kernel

    dt = np.float32 if a.float32 else np.float64
    case = datasets.synthetic_case(a.n_full, stds=(0.005, 0.005, 0.03), seed=0)
    rng = np.random.default_rng(1)
    iy = rng.choice(a.n_full, a.n_fit, replace=False)
    ix = rng.choice(a.n_full, a.n_fit, replace=False)
    X, Y = case.X[ix].astype(dt), case.Y[iy].astype(dt)
    res, _, t_fit = first_and_warm(lambda: acpd.register(X, Y, low_rank=a.low_rank))
    Z = jnp.asarray(case.Y.astype(dt))
    tr = jax.jit(lambda r, Z: r.transform(Z))
    out, t_first, t_tr = first_and_warm(lambda: tr(res, Z))
    rmse = float(np.sqrt(np.mean(np.sum((np.asarray(out, float) - case.X_clean) ** 2, 1))))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"jax {jax.__version__}, {'float32' if a.float32 else 'float64'}; fit on {a.n_fit} of "
          f"{a.n_full} points (rank {a.low_rank}); transform of {a.n_full} points")
    print(f"fit {t_fit:.2f} s warm; transform {t_tr:.2f} s warm ({t_first:.2f} s first call); "
          f"RMSE of the mapped full set to the truth {rmse:.4f}; peak RSS {rss:.2f} GiB")
    # the same pipeline in one call: register(..., downsample=K)
    Xf, Yf = case.X.astype(dt), case.Y.astype(dt)
    r, _, t_ds = first_and_warm(lambda: acpd.register(Xf, Yf, low_rank=a.low_rank,
                                                      downsample=a.n_fit))
    mv = np.asarray(r.moved, float)
    rmse_ds = float(np.sqrt(np.mean(np.sum((mv - case.X_clean) ** 2, 1))))
    surf = surface_distance(mv, case.X_clean)
    surf0 = surface_distance(case.Y, case.X_clean)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"register(X, Y, downsample={a.n_fit}, low_rank={a.low_rank}) on {a.n_full} points: "
          f"{t_ds:.2f} s warm; RMSE {rmse_ds:.4f} (unregistered "
          f"{np.sqrt(np.mean(np.sum((case.Y - case.X_clean) ** 2, 1))):.4f}); mean distance to "
          f"the true surface {surf:.4f} (unregistered {surf0:.4f}); peak RSS {rss:.2f} GiB")
    if a.dense:
        f = res.frame
        W = res.fitted.W if res.fitted.Q is None else res.fitted.Q @ (res.fitted.Q.T @ res.fitted.W)

        @jax.jit
        def dense(Z):
            Zn = (Z - f.y_mean) / f.y_scale
            return (Zn + gaussian_kernel(Zn, res.fitted.Y, res.fitted.beta) @ W) * f.x_scale + f.x_mean

        ref, _, t_d = first_and_warm(lambda: dense(Z))
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        print(f"dense formula {t_d:.2f} s warm (streamed / dense time {t_tr / t_d:.2f}); max "
              f"difference {float(jnp.max(jnp.abs(ref - out))):.1e}; peak RSS now {rss:.2f} GiB")


if __name__ == "__main__":
    main()
