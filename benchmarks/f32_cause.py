"""Scratch (issue 10, item 5): where float32 loses accuracy, measured piece by piece.

    python benchmarks/f32_cause.py 2000          # M = N = 2000, beta = lam = 2, 50 iterations

1. One EM iteration from the float64 solution, in float32 with the same kernel factor: the
   error of the E-step statistics and of the low-rank M-W step (the Woodbury form of
   ``Nonrigid._solve_low_rank``) against float64.
2. End to end, float32 / float64 RMSE to the truth for the exact kernel and for ``low_rank=100``,
   with the library's low-rank solve and with the candidate fix ``solve_z`` patched in (the same
   z, then W = Q (z / sqrt(lam)), so G~ W = Q sqrt(lam) z without the cancellation of
   b - D Qs z).  This patches transforms/nonrigid.py in memory only.
"""
import sys

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import aniso_cpd_jax as acpd  # noqa: E402
import aniso_cpd_jax.transforms.nonrigid as nr  # noqa: E402
from aniso_cpd_jax import datasets, em  # noqa: E402
from aniso_cpd_jax.linalg import spd_solve  # noqa: E402
from aniso_cpd_jax.noise import NOISE_MODELS  # noqa: E402
from aniso_cpd_jax.transforms import make_transform  # noqa: E402

LIBRARY_SOLVE = nr.Nonrigid._solve_low_rank


def solve_z(Q, lam, D, B, shifts):
    """The candidate ``Nonrigid._solve_low_rank``: the same z as the Woodbury form, returned as
    W = Q diag(lam^-1/2) z (zero where lam = 0)."""
    K = Q.shape[1]
    rl = jnp.sqrt(lam)
    Qs = Q * rl[None, :]
    C = Qs.T @ (D.P1[:, None] * Qs)
    Cl = None if D.Pl is None else Qs.T @ (D.Pl[:, None] * Qs)
    eye = jnp.eye(K, dtype=Q.dtype)
    QtB = Qs.T @ B
    inv_rl = jnp.where(rl > 0, 1.0 / jnp.where(rl > 0, rl, 1.0), 0.0)
    cols = []
    for j in range(B.shape[1]):
        Cj = C if Cl is None else C + D.c[j] * Cl
        z = spd_solve(Cj + shifts[j] * eye, QtB[:, j])
        cols.append(Q @ (inv_rl * z))
    return jnp.stack(cols, axis=1)


def one_iteration(case, K=100):
    r = acpd.register(case.X, case.Y, max_iter=50, low_rank=K, starts=("cold",))
    f = r.frame
    Xn = (case.X - np.asarray(f.x_mean)) / np.asarray(f.x_scale)
    Yn = (case.Y - np.asarray(f.y_mean)) / np.asarray(f.y_scale)
    W0, S0 = np.asarray(r.params.W), np.asarray(r.cov) / np.asarray(f.x_scale) ** 2
    tm, nm = make_transform("nonrigid", low_rank=K), NOISE_MODELS["anisotropic"]
    out, aux64 = {}, None
    for dt in (np.float64, np.float32):
        c = lambda a, dt=dt: jnp.asarray(a, dt)  # noqa: E731
        hyper = {"beta": c(2.0), "lam": c(2.0), "w": c(0.0), "tol": c(1e-5)}
        n = len(Xn)
        prob = em.make_problem(c(Xn), c(Yn), jnp.ones(n, dt), jnp.ones(n, dt), tm, nm, hyper)
        aux64 = prob.aux if aux64 is None else aux64
        prob = prob._replace(aux=jax.tree.map(lambda a, dt=dt: a.astype(dt), aux64))
        theta = (type(r.params)(W=c(W0)), c(S0))
        T, st, _ = prob.e_step(theta)
        if dt == np.float32:  # the M-W step from float64 statistics: its own error only
            st = jax.tree.map(lambda a: a.astype(dt), out[np.float64][1])
        p1 = tm.update(theta[0], prob.aux, prob.Y, prob.X, st, theta[1], nm, hyper)
        out[dt] = (T, st, tm.apply(p1, prob.aux, prob.Y))
    (T64, _, T1_64), (T32, _, T1_32) = out[np.float64], out[np.float32]
    print(f"one iteration from the float64 solution (M = N = {len(Xn)}, rank {K}):")
    print(f"  T = Y + Q lam Q^T W in float32: max error {float(jnp.max(jnp.abs(T32 - T64))):.1e}")
    print(f"  M-W step in float32 (float64 statistics): max error of the new T "
          f"{float(jnp.max(jnp.abs(T1_32 - T1_64))):.1e}; the float64 step itself moved T by "
          f"{float(jnp.max(jnp.abs(T1_64 - T64))):.1e}")


def end_to_end(case):
    rm = lambda P: float(np.sqrt(np.mean(np.sum((np.asarray(P, float) - case.X_clean) ** 2, 1))))  # noqa: E731
    for label, kw in (("exact kernel", {}), ("low_rank=100", {"low_rank": 100})):
        for name, fn in (("library solve", LIBRARY_SOLVE), ("solve_z", solve_z)):
            if name == "solve_z" and not kw:
                continue
            nr.Nonrigid._solve_low_rank = staticmethod(fn)
            jax.clear_caches()
            res = [acpd.register(case.X.astype(dt), case.Y.astype(dt), max_iter=50, **kw)
                   for dt in (np.float64, np.float32)]
            a, b = rm(res[0].moved), rm(res[1].moved)
            e = [np.linalg.eigvalsh(np.asarray(r.cov, float))[0] for r in res]
            print(f"  {label:13s} {name:14s}: RMSE float64 {a:.4f} float32 {b:.4f} ({b / a:.2f}x);"
                  f" smallest Sigma eigenvalue float32/float64 {e[1] / e[0]:.2f}", flush=True)
    nr.Nonrigid._solve_low_rank = LIBRARY_SOLVE


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 2000
    case = datasets.synthetic_case(n, stds=(0.005, 0.005, 0.03), seed=0)
    one_iteration(case)
    print("end to end (default starts, 50 iterations):")
    end_to_end(case)
