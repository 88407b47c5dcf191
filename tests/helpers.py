"""Checks and measures shared by the test files (``from helpers import ...``).

* :func:`assert_nonincreasing`: the objective history of a registration never rises (to
  rounding); applied to every EM run the tests make;
* :func:`assert_estep_matches_reference`: E-step statistics equal a reference computed
  independently of the library;
* :func:`rmse`: the root mean square distance between corresponding points;
* :func:`central_difference` and :func:`grad_and_fd`: derivatives by central finite
  differences, to check autodiff against.
"""

import jax
import jax.numpy as jnp
import numpy as np


def assert_nonincreasing(res, rtol=None):
    """The objective E never increases over an EM run, to rounding.

    Checks the recorded history E_0..E_{n-1} and then the final objective E_n; the history must
    be finite up to ``n_iter`` and NaN after it.  ``rtol`` is relative to max |E| (default 1e-9
    in float64; 1e-3 in float32, where the GEMM-form squared distances on whitened coordinates
    carry an error of ~eps * |x~|^2 per pair: measured jitter of E near convergence
    ~2e-4 relative on a 60-point 3-D case).
    """
    n = int(res.n_iter)
    hist = np.asarray(res.history, dtype=np.float64)
    assert n >= 1
    assert np.all(np.isfinite(hist[:n])), hist[:n]
    assert np.all(np.isnan(hist[n:]))
    h = np.append(hist[:n], float(res.objective))
    assert np.isfinite(h[-1])
    if rtol is None:
        rtol = 1e-9 if np.asarray(res.history).dtype == np.float64 else 1e-3
    tol = rtol * max(np.abs(h).max(), 1e-300)
    rises = np.diff(h)
    assert np.all(rises <= tol), (f"objective rose by {rises.max():.3e} (tolerance {tol:.3e}) at "
                                  f"iteration {int(np.argmax(rises))}: {h}")


def assert_estep_matches_reference(st, ref, rtol=1e-11):
    """E-step statistics ``st`` (P1, Pt1, PX, Np, nll) equal the reference dict ``ref`` to
    ``rtol`` (the arrays also to ``rtol`` times their largest entry, absolutely)."""
    for k in ("P1", "Pt1", "PX"):
        a, b = np.asarray(getattr(st, k)), ref[k]
        np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * np.abs(b).max(), err_msg=k)
    np.testing.assert_allclose(float(st.Np), ref["Np"], rtol=rtol)
    np.testing.assert_allclose(float(st.nll), ref["nll"], rtol=rtol, atol=rtol)


def rmse(A, B):
    """Root mean square Euclidean distance between the rows of A and B (n, d), in float64."""
    A, B = np.asarray(A, np.float64), np.asarray(B, np.float64)
    return float(np.sqrt(np.mean(np.sum((A - B) ** 2, axis=1))))


def central_difference(f, x, v, h):
    """(f(x + h v) - f(x - h v)) / 2h: the derivative of f at x along v, to O(h^2)."""
    return (f(x + h * v) - f(x - h * v)) / (2 * h)


def grad_and_fd(loss, x, seed, h=1e-5):
    """(autodiff, central finite difference) of loss along a random unit direction at x."""
    g = jax.grad(loss)(x)
    v = jax.random.normal(jax.random.PRNGKey(seed), x.shape)
    v = v / jnp.linalg.norm(v)
    return float(jnp.vdot(g, v)), float(central_difference(loss, x, v, h))
