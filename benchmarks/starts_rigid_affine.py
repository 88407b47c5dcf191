"""Which starts should rigid and affine registration use?  (The measurements behind
``default_starts``.)

    python benchmarks/starts_rigid_affine.py

Rigid: 3-D blobs (150 points, unit RMS radius), rotated by 60 and 90 degrees about random axes,
noise std 0.01, 0.01, 0.15 along random axes, 12 seeds per angle; success = rotation error < 1
degree.  Affine: 200-point blobs mapped by B = I + s N(0, 1) (s = 0.1 and 0.25), noise std
0.005, 0.005, 0.05, 16 seeds; RMSE of the moved model to the noise-free truth.  Methods: CPD
(isotropic noise), the anisotropic model with the cold start, with the isotropic warm-up start,
and with both (the lower final objective wins).  Default tol and max_iter, float64.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import rmse, rotation_angle_deg  # noqa: E402

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets  # noqa: E402

CONFIGS = {"CPD": dict(noise="isotropic"), "cold": dict(starts=("cold",)),
           "isotropic start": dict(starts=("isotropic",)),
           "both starts": dict(starts=("cold", "isotropic"))}


def axis_rotation(axis, angle):
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def rigid():
    ok = {k: 0 for k in CONFIGS}
    err = {k: [] for k in CONFIGS}
    for ang in (60, 90):
        for seed in range(12):
            rng = np.random.default_rng(1000 * ang + seed)
            Y = datasets.blob(150, seed=seed)
            Y = (Y - Y.mean(0)) / np.sqrt(np.mean(np.sum((Y - Y.mean(0)) ** 2, 1)))
            R = axis_rotation(rng.standard_normal(3), np.radians(ang))
            X = Y @ R.T + datasets.anisotropic_noise(150, (0.01, 0.01, 0.15),
                                                     datasets.random_rotation(3, rng), seed=seed)
            for k, c in CONFIGS.items():
                R_est = np.asarray(acpd.register(X, Y, transform="rigid", **c).R)
                # the angle of R_est^T R, with the products summed as the recorded figures were
                e = rotation_angle_deg(R_est.T, R.T)
                ok[k] += e < 1.0
                err[k].append(e)
    print("rigid, 24 registrations: found (< 1 deg) / median rotation error")
    for k in CONFIGS:
        print(f"  {k:16s} {ok[k]:2d}/24  {np.median(err[k]):7.2f} deg")


def affine():
    print("affine, 16 seeds: mean RMSE / worst ratio to CPD")
    for s in (0.1, 0.25):
        res = {k: [] for k in CONFIGS}
        for seed in range(16):
            rng = np.random.default_rng(seed)
            case = datasets.synthetic_case(200, stds=(0.005, 0.005, 0.05), seed=seed, amplitude=0.0)
            B = np.eye(3) + s * rng.standard_normal((3, 3))
            X, truth = case.X @ B.T, case.X_clean @ B.T
            for k, c in CONFIGS.items():
                moved = np.asarray(acpd.register(X, case.Y, transform="affine", **c).moved)
                res[k].append(rmse(moved, truth))
        a = {k: np.array(v) for k, v in res.items()}
        for k in CONFIGS:
            print(f"  s = {s:4.2f} {k:16s} {a[k].mean():.4f}  {np.max(a[k] / a['CPD']):7.2f}")


if __name__ == "__main__":
    import argparse

    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()
    rigid()
    affine()
