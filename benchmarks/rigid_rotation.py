"""Rigid rotation error under rotated anisotropic noise: CPD's isotropic model against the
anisotropic one (the setup of
``tests/test_rigid_affine.py::test_anisotropic_rigid_recovers_rotation_better``).

    python benchmarks/rigid_rotation.py              # 5 seeds (the figures in the docs)
    python benchmarks/rigid_rotation.py --seeds 20

Each seed: the package's 3-D blob (150 points, centred, unit RMS radius), a random rotation
(Euler angles uniform in ±0.5 rad) and translation (0.3 N(0, 1) per axis), then noise of std
0.005, 0.005, 0.08 along random axes; X's rows shuffled.  Rigid registration with scale,
``max_iter=150, tol=1e-10``, float64.  Prints the angle of R_est R_trueᵀ per seed and the means.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import rotation_angle_deg  # noqa: E402

STDS = (0.005, 0.005, 0.08)
N = 150


def case(seed: int):
    """(X, Y, true rotation) exactly as the test draws them."""
    rng = np.random.default_rng(seed)
    Y = datasets.blob(N, seed=seed)
    Y = Y - Y.mean(0)
    Y = Y / np.sqrt(np.mean(np.sum(Y**2, 1)))
    R = datasets.rotation_from_euler(*rng.uniform(-0.5, 0.5, 3))
    t = 0.3 * rng.standard_normal(3)
    axes = datasets.random_rotation(3, rng)
    X = Y @ R.T + t + datasets.anisotropic_noise(N, STDS, axes, seed=seed + 10)
    return X[rng.permutation(N)], Y, R


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5, help="seeds 0..SEEDS-1 (default 5)")
    a = ap.parse_args()
    rows = []
    print("| seed | isotropic (CPD) | anisotropic |\n|---:|---:|---:|")
    for seed in range(a.seeds):
        X, Y, R = case(seed)
        errs = [rotation_angle_deg(acpd.register(X, Y, transform="rigid", noise=noise,
                                                 max_iter=150, tol=1e-10).R, R)
                for noise in ("isotropic", "anisotropic")]
        rows.append(errs)
        print(f"| {seed} | {errs[0]:.3f}° | {errs[1]:.3f}° |", flush=True)
    m = np.mean(rows, 0)
    print(f"| mean | {m[0]:.3f}° | {m[1]:.3f}° |")
    print(f"anisotropic better on {int(np.sum(np.diff(rows, axis=1) < 0))} of {len(rows)} seeds; "
          f"mean ratio anisotropic / isotropic {m[1] / m[0]:.2f}")


if __name__ == "__main__":
    main()
