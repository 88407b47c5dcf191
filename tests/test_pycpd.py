"""Isotropic non-rigid registration is CPD itself: it equals pycpd's DeformableRegistration.

Same model (alpha = lam, beta, w), normalize=False, tol=0 and the same iteration count: the moved
points agree to float64 rounding (RTOL_MOVED, relative to their largest coordinate) and sigma^2
to rounding amplified by its cancelling sums (RTOL_SIGMA2).
"""

import numpy as np
import pytest
from conftest import SHARED, load_shared
from helpers import assert_nonincreasing
from pycpd import DeformableRegistration

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets

#: measured max |moved - pycpd| / max |pycpd|: 2.9e-12 (face), 4.3e-13 (fish), 1.5e-13 (blob),
#: with XLA's optimisations on or off; bound ~7x above the largest
RTOL_MOVED = 2e-11
#: measured relative sigma^2 difference: 3.2e-10 (face: its final sigma^2, 1.2e-6, is the
#: difference of sums 3e5 times larger, so eps * 3e5 ~ 7e-11 per evaluation), 3.6e-11 (fish),
#: 6.3e-13 (blob); bound ~6x above the largest
RTOL_SIGMA2 = 2e-9


def _fish():
    px, py = SHARED / "cpd" / "fish_X.txt", SHARED / "cpd" / "fish_Y.txt"
    if px.exists() and py.exists():
        return np.loadtxt(px), np.loadtxt(py)
    Y = datasets.fish2d(91)
    X = datasets.smooth_deformation(Y, amplitude=0.15, seed=4)
    return X, Y


def _blob3d():
    c = datasets.synthetic_case(n=80, seed=5, amplitude=0.1, stds=(0.02, 0.02, 0.02))
    return c.X, c.Y


def _compare(X, Y, *, lam, beta, w, K):
    ref = DeformableRegistration(X=X, Y=Y, alpha=lam, beta=beta, w=w, max_iterations=K,
                                 tolerance=0.0)
    TY, _ = ref.register()
    assert ref.iteration == K
    res = acpd.register(X, Y, transform="nonrigid", noise="isotropic", beta=beta, lam=lam, w=w,
                        normalize=False, tol=0.0, max_iter=K)
    assert int(res.n_iter) == K
    assert_nonincreasing(res)
    moved = np.asarray(res.moved)
    cov = np.asarray(res.cov)
    d = X.shape[1]
    np.testing.assert_array_equal(cov - np.diag(np.diag(cov)), np.zeros((d, d)))
    dm = np.abs(moved - TY).max() / np.abs(TY).max()
    ds = abs(cov[0, 0] - ref.sigma2) / ref.sigma2
    assert dm <= RTOL_MOVED, f"moved differs from pycpd by {dm:.2e} (relative)"
    assert ds <= RTOL_SIGMA2, f"sigma2 differs from pycpd by {ds:.2e} (relative)"
    # the registration did something: the points moved, sigma2 shrank from its start
    assert np.abs(TY - Y).max() > 1e-2 * np.abs(Y).max()
    return dm, ds


@pytest.mark.parametrize("w", [0.0, 0.1])
def test_fish_2d_equals_pycpd(w):
    X, Y = _fish()
    _compare(X, Y, lam=2.0, beta=2.0, w=w, K=40)


@pytest.mark.parametrize("w", [0.0, 0.1])
def test_blob_3d_equals_pycpd(w):
    X, Y = _blob3d()
    _compare(X, Y, lam=1.5, beta=1.0, w=w, K=30)


def test_face_3d_equals_pycpd():
    X = load_shared("cpd/face_X.txt")
    Y = load_shared("cpd/face_Y.txt")
    _compare(X, Y, lam=2.0, beta=2.0, w=0.1, K=25)
