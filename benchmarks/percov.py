"""Known per-point covariances (``register(x_cov=...)``): accuracy against CPD and one global
Sigma on heteroscedastic data, and the cost of the per-point E-step.

    python benchmarks/percov.py                      # accuracy (20 seeds) + cost
    python benchmarks/percov.py --part accuracy --seeds 20 --rigid
    python benchmarks/percov.py --part cost --cost-n 5000
    python benchmarks/percov.py --quick              # 4 seeds, small cost problem

Accuracy.  Data: ``datasets.heteroscedastic_case(n, seed)``: a bumpy blob (RMS radius 1),
M = N = n, a smooth deformation (0.06 of the radius), and every observed point drawn from its
own error ellipsoid (sizes log-uniform in 0.005-0.08, one long axis 4x the other two, random
orientations); X shuffled.  Non-rigid: RMSE of the moved model to the noise-free deformed
positions.  Rigid (``--rigid``): the same draw without deformation (amplitude 0), then X, the
truth and each C_n rotated by 20-40 degrees about a random axis (C_n -> R C_n R^T) and shifted;
rotation error in degrees (angle of R_est R_true^T) and RMSE.  Methods: CPD (isotropic noise),
one global anisotropic Sigma (the default starts), x_cov with isotropic extra noise, x_cov with
anisotropic extra noise.  Paired tests over seeds: Wilcoxon signed-rank (two-sided, scipy) and
an exact two-sided sign test.

Cost.  (1) One E-step pass at M = N = ``--cost-n``, d = 3, jitted, median of interleaved
repeats: ``estep.estep`` (one Sigma) against ``percov.estep_cov`` with ``rows=True`` (the
transform's statistics) and with ``rows=False, cols=True`` (the noise step's per-point scatter).
(2) One full EM iteration of ``register`` (non-rigid, anisotropic noise, one cold start) with and
without x_cov: the registration's wall time at ``tol=0`` for two iteration counts after a
compile warm-up; per iteration = difference / difference in iterations (setup cost removed), and
also wall / n_iter of the longer run.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import axis_rotation, rmse, rotation_angle_deg, sign_test, wilcoxon  # noqa: E402

import aniso_cpd_jax as acpd  # noqa: E402
import aniso_cpd_jax.estep  # noqa: E402
from aniso_cpd_jax import datasets, percov  # noqa: E402

estep_mod = sys.modules["aniso_cpd_jax.estep"]  # the module (the package's `estep` is the function)

METHODS = ("CPD (isotropic)", "global anisotropic Sigma", "x_cov + isotropic", "x_cov + anisotropic")


def rigid_case(n, seed):
    """A heteroscedastic rigid problem: (X, Y, truth, x_cov, R_true)."""
    c = datasets.heteroscedastic_case(n, seed, amplitude=0.0)
    rng = np.random.default_rng(7000 + seed)
    R = axis_rotation(rng, rng.uniform(20.0, 40.0))
    t = rng.uniform(-0.2, 0.2, 3)
    X = c.X @ R.T + t
    truth = c.truth @ R.T + t
    C = np.einsum("ij,njk,lk->nil", R, c.x_cov, R)
    return X, c.Y, truth, C, R


def run(method, X, Y, C, transform):
    kw = dict(transform=transform)
    if method == "CPD (isotropic)":
        return acpd.register(X, Y, noise="isotropic", **kw)
    if method == "global anisotropic Sigma":
        return acpd.register(X, Y, noise="anisotropic", **kw)
    if method == "x_cov + isotropic":
        return acpd.register(X, Y, noise="isotropic", x_cov=C, **kw)
    return acpd.register(X, Y, noise="anisotropic", x_cov=C, **kw)


def table(errs, unit, ref_names):
    lines = [f"| method | mean {unit} | median {unit} | "
             + " | ".join(f"ratio to {r} (mean / median of per-seed ratios)" for r in ref_names)
             + " | " + " | ".join(f"p vs {r} (Wilcoxon; sign)" for r in ref_names) + " |",
             "|---|---|---|" + "---|" * (2 * len(ref_names))]
    for m in METHODS:
        e = np.asarray(errs[m])
        cells = [f"{np.mean(e):.5f}", f"{np.median(e):.5f}"]
        for r in ref_names:
            q = e / np.asarray(errs[r])
            cells.append(f"{np.mean(e) / np.mean(errs[r]):.3f} / {np.median(q):.3f}")
        for r in ref_names:
            if r == m:
                cells.append("-")
            else:
                cells.append(f"{wilcoxon(e, errs[r]):.2g}; {sign_test(e, errs[r]):.2g}")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return lines


def accuracy(n, seeds, rigid):
    out = []
    refs = ("CPD (isotropic)", "global anisotropic Sigma")
    cases = [("nonrigid", "RMSE")] + ([("rigid", "rotation error (deg)"), ("rigid", "RMSE")]
                                      if rigid else [])
    done = {}
    for transform, _ in cases:
        if transform in done:
            continue
        errs = {m: [] for m in METHODS}
        rot = {m: [] for m in METHODS}
        wins = {m: 0 for m in METHODS}
        t0 = time.perf_counter()
        for s in seeds:
            if transform == "nonrigid":
                c = datasets.heteroscedastic_case(n, s)
                X, Y, truth, C, R = c.X, c.Y, c.truth, c.x_cov, None
            else:
                X, Y, truth, C, R = rigid_case(n, s)
            for m in METHODS:
                res = run(m, X, Y, C, transform)
                errs[m].append(rmse(res.moved, truth))
                if R is not None:
                    rot[m].append(rotation_angle_deg(res.R, R))
            best = min(METHODS, key=lambda m: errs[m][-1])
            wins[best] += 1
        print(f"{transform}: {len(seeds)} seeds in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        done[transform] = (errs, rot)
    for transform, unit in cases:
        errs, rot = done[transform]
        vals = rot if unit.startswith("rotation") else errs
        out += ["", f"**{transform}, {unit}** ({len(seeds)} seeds, M = N = {n})", ""]
        out += table(vals, unit, refs)
    return out


def _median_interleaved(fns, repeats):
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(f())
            times[k].append(time.perf_counter() - t)
    return {k: float(np.median(v)) for k, v in times.items()}


def cost(n, repeats, iter_n, low_rank, iters):
    d = 3
    rng = np.random.default_rng(0)
    P = datasets.blob(n, seed=0)
    P = P / np.sqrt(np.mean(np.sum((P - P.mean(0)) ** 2, 1)))
    X = jnp.asarray(P + 0.01 * rng.standard_normal((n, d)))
    T = jnp.asarray(P + 0.01 * rng.standard_normal((n, d)))
    Sigma = jnp.asarray(np.diag([1e-3, 2e-3, 4e-3]))
    L = jnp.linalg.cholesky(Sigma)
    C = jnp.asarray(datasets.random_ellipsoids(n, d, seed=1))
    w = jnp.asarray(0.0)
    xw = jnp.ones((n,))
    yw = jnp.ones((n,))
    f_one = jax.jit(lambda X, T, L: estep_mod.estep(X, T, L, w, xw, yw))
    f_rows = jax.jit(lambda X, T, S, C: percov.estep_cov(X, T, S, C, w, xw, yw, rows=True))
    f_cols = jax.jit(lambda X, T, S, C: percov.estep_cov(X, T, S, C, w, xw, yw, rows=False,
                                                         cols=True))
    fns = {"one Sigma (estep.estep)": lambda: f_one(X, T, L),
           "x_cov rows=True": lambda: f_rows(X, T, Sigma, C),
           "x_cov rows=False, cols=True": lambda: f_cols(X, T, Sigma, C)}
    for f in fns.values():
        jax.block_until_ready(f())
    med = _median_interleaved(fns, repeats)
    base = med["one Sigma (estep.estep)"]
    lines = ["", f"**E-step pass**, M = N = {n}, d = 3, float64, jitted, median of {repeats} "
             "interleaved repeats", "", "| pass | time (s) | ratio to one-Sigma pass |",
             "|---|---|---|"]
    for k, v in med.items():
        lines.append(f"| {k} | {v:.4f} | {v / base:.2f} |")
    tot = med["x_cov rows=True"] + med["x_cov rows=False, cols=True"]
    lines.append(f"| x_cov both passes (rows + cols) | {tot:.4f} | {tot / base:.2f} |")

    # full EM iterations
    c = datasets.heteroscedastic_case(iter_n, 0)
    k1, k2 = iters
    kw = dict(transform="nonrigid", noise="anisotropic", starts=("cold",), tol=0.0,
              low_rank=low_rank)

    def reg(k, with_cov):
        r = acpd.register(c.X, c.Y, max_iter=k, x_cov=c.x_cov if with_cov else None, **kw)
        jax.block_until_ready(r.moved)
        return r

    for k in (k1, k2):  # compile warm-up
        for wc in (False, True):
            reg(k, wc)
    wall = {(k, wc): [] for k in (k1, k2) for wc in (False, True)}
    nit = {}
    for _ in range(max(1, repeats // 4)):
        for k in (k1, k2):
            for wc in (False, True):
                t = time.perf_counter()
                r = reg(k, wc)
                wall[(k, wc)].append(time.perf_counter() - t)
                nit[(k, wc)] = int(r.n_iter)
    wall = {key: float(np.median(v)) for key, v in wall.items()}
    lr = "exact kernel" if low_rank is None else f"low_rank={low_rank}"
    lines += ["", f"**Full EM iteration**, register(nonrigid, noise='anisotropic', "
              f"starts=('cold',), tol=0, {lr}), M = N = {iter_n} "
              "(heteroscedastic_case, seed 0), median of "
              f"{max(1, repeats // 4)} interleaved runs after a compile warm-up", "",
              "| | per iteration, (wall(k2) - wall(k1)) / (k2 - k1) (s) | wall / n_iter at "
              f"k2 = {k2} (s) |", "|---|---|---|"]
    per = {}
    for wc in (False, True):
        dk = nit[(k2, wc)] - nit[(k1, wc)]
        per[wc] = (wall[(k2, wc)] - wall[(k1, wc)]) / max(dk, 1)
        lines.append(f"| {'x_cov' if wc else 'one Sigma'} | {per[wc]:.4f} | "
                     f"{wall[(k2, wc)] / nit[(k2, wc)]:.4f} |")
    lines.append(f"| ratio x_cov / one Sigma | {per[True] / per[False]:.2f} | "
                 f"{(wall[(k2, True)] / nit[(k2, True)]) / (wall[(k2, False)] / nit[(k2, False)]):.2f} |")
    return lines


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=("all", "accuracy", "cost"), default="all")
    ap.add_argument("--quick", action="store_true", help="4 seeds, cost at M = N = 1000")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--n", type=int, default=300, help="points per set (accuracy)")
    ap.add_argument("--rigid", action="store_true", help="also the rigid problem")
    ap.add_argument("--cost-n", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=12)
    ap.add_argument("--iter-n", type=int, default=5000, help="points per set (EM iteration)")
    ap.add_argument("--low-rank", type=int, default=100, help="0: exact kernel")
    ap.add_argument("--iters", type=int, nargs=2, default=(5, 15))
    a = ap.parse_args(argv)
    seeds = range(4 if a.quick else a.seeds)
    lines = [f"`python benchmarks/percov.py {' '.join(sys.argv[1:] if argv is None else argv)}`"]
    t0 = time.perf_counter()
    if a.part in ("all", "accuracy"):
        lines += accuracy(a.n, seeds, a.rigid)
    if a.part in ("all", "cost"):
        n = 1000 if a.quick else a.cost_n
        lines += cost(n, a.repeats, 1000 if a.quick else a.iter_n,
                      None if a.low_rank == 0 else a.low_rank, tuple(a.iters))
    lines += ["", f"total {time.perf_counter() - t0:.0f} s"]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
