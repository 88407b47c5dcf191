"""Statistical test: under rotated anisotropic noise the anisotropic model recovers the noise axes
and registers more accurately than isotropic CPD."""

import numpy as np
import pytest
from helpers import assert_nonincreasing, rmse
from scipy import stats

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets

N_POINTS = 200
SEEDS = range(8)
STDS = (0.01, 0.01, 0.05)
OPTS = dict(max_iter=60)  # default beta, lam, tol; converges in ~20-25 iterations


def _axis_angle_deg(u, v):
    return float(np.degrees(np.arccos(min(1.0, abs(float(u @ v)) / np.linalg.norm(u)
                                          / np.linalg.norm(v)))))


@pytest.fixture(scope="module")
def runs():
    out = []
    for seed in SEEDS:
        c = datasets.synthetic_case(n=N_POINTS, seed=seed, stds=STDS, amplitude=0.05)
        r_iso = acpd.register(c.X, c.Y, noise="isotropic", **OPTS)
        r_ani = acpd.register(c.X, c.Y, noise="anisotropic", **OPTS)
        out.append((c, r_iso, r_ani))
    return out


def test_runs_are_monotone_and_converged(runs):
    for _, r_iso, r_ani in runs:
        for r in (r_iso, r_ani):
            assert_nonincreasing(r)
            assert bool(r.converged)


def test_recovers_principal_noise_axis(runs):
    angles, majors, minors = [], [], []
    for c, _, r in runs:
        sd, U = np.linalg.eigh(np.asarray(r.cov))
        sd = np.sqrt(sd)
        angles.append(_axis_angle_deg(U[:, -1], c.rotation[:, 2]))
        majors.append(sd[-1])
        minors.extend(sd[:2])
    angles = np.array(angles)
    assert angles.max() < 5.0, angles
    assert angles.mean() < 3.0, angles
    # noise magnitudes: the major std near 0.05 and the two minor ones near 0.01
    np.testing.assert_allclose(majors, STDS[2], rtol=0.25)
    np.testing.assert_allclose(minors, STDS[0], rtol=0.25)


def test_isotropic_model_cannot_see_the_axis(runs):
    """Control: CPD's sigma^2 sits between the minor and major variances."""
    for _c, r, _ in runs:
        cov = np.asarray(r.cov)
        np.testing.assert_allclose(cov, cov[0, 0] * np.eye(3), rtol=0, atol=0)
        assert STDS[0] ** 2 < cov[0, 0] < STDS[2] ** 2


def test_anisotropic_beats_isotropic_rmse(runs):
    iso = np.array([rmse(r.moved, c.X_clean) for c, r, _ in runs])
    ani = np.array([rmse(r.moved, c.X_clean) for c, _, r in runs])
    wins = int(np.sum(ani < iso))
    assert wins >= 7, (iso, ani)
    # paired one-sided t-test on log RMSE: the anisotropic model is more accurate
    p = stats.ttest_rel(np.log(ani), np.log(iso), alternative="less").pvalue
    assert p < 0.01, (p, iso, ani)
    # and the gain is material (mean log-ratio below -5 %)
    assert np.mean(np.log(ani / iso)) < np.log(0.95)


def test_isotropic_noise_no_loss():
    """Under isotropic noise the anisotropic model is as good as CPD (same shapes: no compile)."""
    for seed in (0, 1):
        c = datasets.synthetic_case(n=N_POINTS, seed=100 + seed, stds=(0.02, 0.02, 0.02),
                                    amplitude=0.05)
        r_iso = acpd.register(c.X, c.Y, noise="isotropic", **OPTS)
        r_ani = acpd.register(c.X, c.Y, noise="anisotropic", **OPTS)
        assert_nonincreasing(r_iso)
        assert_nonincreasing(r_ani)
        assert rmse(r_ani.moved, c.X_clean) < 1.1 * rmse(r_iso.moved, c.X_clean)
        sd = np.sqrt(np.linalg.eigvalsh(np.asarray(r_ani.cov)))
        assert sd[-1] / sd[0] < 1.5
