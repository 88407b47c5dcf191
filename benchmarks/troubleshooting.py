"""The measured examples of the guide's "Choosing parameters and troubleshooting" page.

    python benchmarks/troubleshooting.py [--figure docs/guide/beta.png]

Each section registers generated data (the package's own shapes) and prints RMSE to the truth
(the shape's units, RMS radius 1), iterations and status, float64:

1. beta and lam on a 2-D fish with a large smooth deformation (and a figure at three betas);
2. w against 20 % uniform outliers added to X;
3. partial overlap: X covers 70 % or half of the shape (M != N);
4. large rotations: nonrigid, rigid+nonrigid and rigid+nonrigid with Starts(init="pca");
5. when the anisotropic model helps: isotropic and anisotropic noise of the same size;
6. converged=False: max_iter reached, and what more iterations or a looser tol give.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import rmse  # noqa: E402

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets  # noqa: E402


def row(label, res, truth, extra=""):
    print(f"  {label:<34} RMSE {rmse(res.moved, truth):.4f}  iterations {int(res.n_iter):>3}  "
          f"status {int(res.status)}{extra}")


def fish_case(seed=0, amplitude=0.35, std=0.01):
    Y = datasets.fish2d(200)
    Y = (Y - Y.mean(0)) / np.sqrt(np.mean(np.sum((Y - Y.mean(0)) ** 2, 1)))
    truth = datasets.smooth_deformation(Y, amplitude=amplitude, width=0.6, seed=seed + 1)
    X = truth + np.random.default_rng(seed).normal(0, std, truth.shape)
    return X, Y, truth


def beta_lam(figure=None):
    print("1. beta (kernel width, normalised frame) and lam (smoothness weight): 2-D fish, "
          "large smooth deformation, noise std 0.01")
    X, Y, truth = fish_case()
    out = {}
    for beta in (0.3, 1.0, 2.0, 8.0):
        for lam in (0.2, 2.0, 20.0):
            res = acpd.register(X, Y, beta=beta, lam=lam, noise="isotropic")
            out[beta, lam] = res
            row(f"beta {beta:<4} lam {lam:<5}", res, truth)
    if figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        betas = (0.3, 2.0, 8.0)
        fig, axs = plt.subplots(1, 3, figsize=(10.5, 3.4))
        for ax, beta in zip(axs, betas):
            r = out[beta, 2.0]
            ax.scatter(*X.T, s=6, c="tab:blue", label="X (fixed)")
            ax.scatter(*np.asarray(r.moved).T, s=6, c="tab:red", label="T(Y), moved")
            ax.set_title(f"beta = {beta}, lam = 2: RMSE {rmse(r.moved, truth):.3f}", fontsize=9)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
        axs[0].legend(fontsize=7, loc="lower left", frameon=False)
        fig.suptitle("the same pair at three kernel widths (too local, the default, too stiff)",
                     fontsize=10)
        fig.tight_layout()
        fig.savefig(figure, dpi=100)
        print(f"  figure written to {figure}")


def outliers():
    print("2. w (outlier weight) with 20 % uniform outliers added to X (3-D blob, 400 points)")
    case = datasets.synthetic_case(400, stds=(0.01, 0.01, 0.01), seed=3)
    rng = np.random.default_rng(4)
    lo, hi = case.X.min(0), case.X.max(0)
    X = np.concatenate([case.X, rng.uniform(lo, hi, (80, 3))])
    for w in (0.0, 0.1, 0.2, 0.4):
        res = acpd.register(X, case.Y, w=w)
        row(f"w {w}", res, case.X_clean)


def partial():
    print("3. partial overlap: X keeps the points of the shape with x > c (3-D blob, M = 400; "
          "RMSE over the model points whose true position is inside X's part)")
    case = datasets.synthetic_case(400, stds=(0.01, 0.01, 0.01), seed=5)
    for c in (-0.5, 0.0):
        X = case.X[case.X[:, 0] > c]
        seen = case.X_clean[:, 0] > c + 0.05
        for kw in (dict(), dict(lam=20.0), dict(lam=100.0), dict(lam=20.0, w=0.1)):
            res = acpd.register(X, case.Y, **kw)
            e = rmse(np.asarray(res.moved)[seen], case.X_clean[seen])
            print(f"  x > {c:<5} N = {len(X)}  {str(kw) or 'defaults':<24} RMSE on the overlap "
                  f"{e:.4f}  iterations {int(res.n_iter):>3}  status {int(res.status)}")


def rotations():
    print("4. large rotations (3-D blob, 300 points, smooth deformation)")
    for angle in (30.0, 90.0, 150.0):
        case = datasets.rotated_case(seed=1, angle=angle)
        for transform, init in (("nonrigid", "identity"), ("rigid+nonrigid", "identity"),
                                ("rigid+nonrigid", "pca")):
            res = acpd.register(case.X, case.Y, transform=transform,
                                starts=acpd.Starts(init=init))
            row(f"{angle:>5.0f} deg  {transform:<15} {init:<8}", res, case.truth)


def anisotropy():
    print("5. when the anisotropic model helps: isotropic or elongated noise (3-D blob, "
          "500 points)")
    for stds in ((0.02, 0.02, 0.02), (0.01, 0.01, 0.05), (0.005, 0.005, 0.08)):
        case = datasets.synthetic_case(500, stds=stds, seed=7)
        for noise in ("isotropic", "anisotropic"):
            res = acpd.register(case.X, case.Y, noise=noise)
            fb = "  (isotropic fallback)" if bool(res.isotropic_fallback) else ""
            row(f"noise std {stds}  {noise}", res, case.X_clean, fb)


def convergence():
    print("6. converged=False: the iteration limit reached (3-D blob, 500 points)")
    case = datasets.synthetic_case(500, seed=9)
    for max_iter, tol in ((10, 1e-5), (30, 1e-5), (150, 1e-5), (150, 1e-3)):
        res = acpd.register(case.X, case.Y, max_iter=max_iter, tol=tol)
        row(f"max_iter {max_iter:<4} tol {tol:g}", res, case.X_clean,
            f"  converged {bool(res.converged)}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--figure", default=None, help="write the beta figure here (PNG)")
    args = ap.parse_args()
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}, float64")
    beta_lam(args.figure)
    outliers()
    partial()
    rotations()
    anisotropy()
    convergence()


if __name__ == "__main__":
    main()
