"""Equivariance: a rigid motion applied to X and Y together moves ``moved`` the same way and
rotates ``cov`` (Sigma -> R Sigma R^T); permuting X changes nothing (normalize True and False)."""

import numpy as np
import pytest
from helpers import assert_nonincreasing

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets

OPTS = dict(noise="anisotropic", max_iter=30, tol=0.0)


@pytest.fixture(scope="module")
def case():
    return datasets.synthetic_case(n=60, seed=4, amplitude=0.08)


def _reg(X, Y, normalize):
    res = acpd.register(X, Y, normalize=normalize, **OPTS)
    assert_nonincreasing(res)
    return res


@pytest.mark.parametrize("normalize", [True, False])
def test_rigid_motion_equivariance(case, normalize):
    X, Y = case.X, case.Y
    rng = np.random.default_rng(11)
    R = datasets.random_rotation(3, rng)
    t = np.array([3.0, -2.0, 5.0])
    r0 = _reg(X, Y, normalize)
    r1 = _reg(X @ R.T + t, Y @ R.T + t, normalize)
    assert int(r0.n_iter) == int(r1.n_iter)
    m0, m1 = np.asarray(r0.moved), np.asarray(r1.moved)
    c0, c1 = np.asarray(r0.cov), np.asarray(r1.cov)
    # the test is not vacuous: the registration moved the points and the noise is anisotropic
    assert np.abs(m0 - Y).max() > 0.05
    ev = np.linalg.eigvalsh(c0)
    assert ev[-1] > 3 * ev[0]
    np.testing.assert_allclose(m1, m0 @ R.T + t, rtol=0, atol=1e-8)
    np.testing.assert_allclose(c1, R @ c0 @ R.T, rtol=0, atol=1e-8 * np.abs(c0).max())
    np.testing.assert_allclose(float(r1.objective), float(r0.objective), rtol=1e-9)
    # and the fitted transform carries over to new points
    Z = Y[:7] + 0.05 * rng.standard_normal((7, 3))
    np.testing.assert_allclose(np.asarray(r1.transform(Z @ R.T + t)),
                               np.asarray(r0.transform(Z)) @ R.T + t, rtol=0, atol=1e-8)
    # an improper orthogonal map (a reflection) is a symmetry too
    Rm = R @ np.diag([1.0, 1.0, -1.0])
    r3 = _reg(X @ Rm.T - t, Y @ Rm.T - t, normalize)
    np.testing.assert_allclose(np.asarray(r3.moved), m0 @ Rm.T - t, rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.asarray(r3.cov), Rm @ c0 @ Rm.T, rtol=0,
                               atol=1e-8 * np.abs(c0).max())
    # a rotation of X alone is NOT a symmetry (guards against a test that always passes)
    r2 = _reg(X @ R.T, Y, normalize)
    assert np.abs(np.asarray(r2.moved) - m0 @ R.T).max() > 1e-3


def test_common_scaling_with_normalize(case):
    """normalize=True: scaling both sets by s scales moved by s and cov by s^2."""
    X, Y = case.X, case.Y
    s = 37.0
    r0 = _reg(X, Y, True)
    r1 = _reg(s * X, s * Y, True)
    np.testing.assert_allclose(np.asarray(r1.moved), s * np.asarray(r0.moved), rtol=0,
                               atol=1e-8 * s)
    np.testing.assert_allclose(np.asarray(r1.cov), s**2 * np.asarray(r0.cov), rtol=1e-7)


@pytest.mark.parametrize("normalize", [True, False])
def test_permuting_X_changes_nothing(case, normalize):
    X, Y = case.X, case.Y
    perm = np.random.default_rng(2).permutation(len(X))
    r0 = _reg(X, Y, normalize)
    r1 = _reg(X[perm], Y, normalize)
    assert int(r0.n_iter) == int(r1.n_iter)
    np.testing.assert_allclose(np.asarray(r1.moved), np.asarray(r0.moved), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(r1.cov), np.asarray(r0.cov), rtol=1e-8,
                               atol=1e-12)
    np.testing.assert_allclose(float(r1.objective), float(r0.objective), rtol=1e-10)
    # per-observation statistics follow the points
    np.testing.assert_allclose(np.asarray(r1.Pt1), np.asarray(r0.Pt1)[perm], rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(r1.P1), np.asarray(r0.P1), rtol=0, atol=1e-9)


@pytest.mark.parametrize("normalize", [True, False])
def test_permuting_Y_permutes_moved(case, normalize):
    X, Y = case.X, case.Y
    perm = np.random.default_rng(3).permutation(len(Y))
    r0 = _reg(X, Y, normalize)
    r1 = _reg(X, Y[perm], normalize)
    assert int(r0.n_iter) == int(r1.n_iter)
    np.testing.assert_allclose(np.asarray(r1.moved), np.asarray(r0.moved)[perm], rtol=0,
                               atol=1e-9)
    np.testing.assert_allclose(np.asarray(r1.cov), np.asarray(r0.cov), rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(np.asarray(r1.P1), np.asarray(r0.P1)[perm], rtol=0, atol=1e-9)
