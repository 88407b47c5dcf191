"""float32 stays as accurate as float64 (issue 10, item 5).

The case: a 3-D surface, a smooth deformation and rotated anisotropic noise (std 0.005, 0.005,
0.03 of the RMS radius), beta = lam = 2, so lam * Sigma is ~5e-5 while the kernel's top
eigenvalue is ~M: the M-W systems are conditioned ~1e7-1e8, and float32 must not let rounding
noise into them.  Measured before the fix: the exact kernel's float32 RMSE was 2.1x float64's
at M = N = 600, 1.56x at 1000 and 18x at 2000, because the float32 pivoted Cholesky reported a
residual of 0 while max |G - F F^T| was ~1e-5, so the factored solve trusted a noisy factor
(after: 1.00x, 1.02x, 1.14x).
"""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import rmse

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax.kernels import gaussian_kernel, pivoted_cholesky


@pytest.fixture(scope="module")
def case():
    return datasets.synthetic_case(600, stds=(0.005, 0.005, 0.03), seed=0)


def test_float32_pivoted_cholesky_reports_an_honest_residual(case):
    """The reported err bounds the true residual (and is not below float32's rounding level)."""
    Y = case.Y
    G = np.asarray(gaussian_kernel(jnp.asarray(Y), jnp.asarray(Y), 2.0))
    F, err = pivoted_cholesky(jnp.asarray(Y, jnp.float32), jnp.asarray(2.0, jnp.float32), 256,
                              1e-14)
    Fn = np.asarray(F, np.float64)
    R = G - Fn @ Fn.T
    # before: err = 0.0 with max |R| ~ 1e-5 (rounding-noise columns, residual not PSD)
    assert float(err) >= 8 * np.finfo(np.float32).eps
    assert np.abs(R).max() <= 2 * float(err)
    # float64 unchanged: resolved to rounding level, as the exact solve requires
    F64, err64 = pivoted_cholesky(jnp.asarray(Y), 2.0, 256, 1e-14)
    assert float(err64) <= 1e-14
    assert np.abs(G - np.asarray(F64) @ np.asarray(F64).T).max() <= 1e-13


def _pair(case, **kw):
    r64 = acpd.register(case.X, case.Y, max_iter=50, starts=("cold",), **kw)
    r32 = acpd.register(case.X.astype(np.float32), case.Y.astype(np.float32), max_iter=50,
                        starts=("cold",), **kw)
    assert r32.moved.dtype == jnp.float32
    return r64, r32


def _check_sigma(r64, r32):
    """float32's Sigma against float64's.  Its error is relative to Sigma's largest entry, so the
    two small eigenvalues (~2.5e-5 against 8.1e-4) carry most of it.  Measured, exact kernel /
    low_rank=100, with XLA's optimisations off and on: eigenvalues to 8.8e-3 / 1.1e-2 and
    6.1e-3 / 1.9e-2 relative (the largest to 4.8e-4 at most), entries to 8.8e-4 of the largest
    entry at most.  Bounds: 0.05 relative on the eigenvalues (2.6x above) and 3e-3 of the
    largest entry on the entries (3.4x above; this also checks the axes)."""
    C64, C32 = np.asarray(r64.cov), np.asarray(r32.cov, np.float64)
    np.testing.assert_allclose(np.linalg.eigvalsh(C32), np.linalg.eigvalsh(C64), rtol=0.05)
    np.testing.assert_allclose(C32, C64, rtol=0, atol=3e-3 * np.abs(C64).max())


def test_float32_exact_kernel_within_1_2x_of_float64(case):
    r64, r32 = _pair(case)
    a, b = rmse(r64.moved, case.X_clean), rmse(r32.moved, case.X_clean)
    assert a < 0.01  # both registered (unregistered: ~0.1)
    assert b <= 1.2 * a, (a, b)  # before the fix: 2.1x
    _check_sigma(r64, r32)


@pytest.mark.slow
def test_float32_low_rank_within_1_2x_of_float64(case):
    """The low-rank M-W solve in its z-form (W = Q L^-1/2 z): the Woodbury form cancelled to
    ~eps |C| / s ~ 1 in float32 (measured at M = N = 1000: 1.86x float64's RMSE, z-form 1.006x)."""
    r64, r32 = _pair(case, low_rank=100)
    a, b = rmse(r64.moved, case.X_clean), rmse(r32.moved, case.X_clean)
    assert a < 0.01
    assert b <= 1.2 * a, (a, b)
    _check_sigma(r64, r32)

