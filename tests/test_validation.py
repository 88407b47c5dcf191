"""Bad input raises ValueError naming the argument; degenerate but valid input gives finite output."""

import re

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_nonincreasing

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets

OPTS = dict(noise="anisotropic", max_iter=30)


@pytest.fixture(scope="module")
def case():
    c = datasets.synthetic_case(n=60, seed=4, amplitude=0.08)
    return c.X, c.Y


def _raises(name, X, Y, **kw):
    with pytest.raises(ValueError) as ei:
        acpd.register(X, Y, **kw)
    msg = str(ei.value)
    assert re.search(rf"(?<![A-Za-z_]){re.escape(name)}(?![A-Za-z_])", msg), \
        f"message does not name {name!r}: {msg!r}"
    return msg


def _with(A, i, j, v):
    A = np.array(A, float)
    A[i, j] = v
    return A


# ----------------------------------------------------------------------------------------------
# bad input
# ----------------------------------------------------------------------------------------------

def test_point_arrays(case):
    X, Y = case
    _raises("X", X[:, 0], Y)  # 1-D
    _raises("Y", X, Y[:, 0])
    _raises("X", X[None], Y)  # 3-D
    _raises("Y", X, Y[None])
    _raises("X", np.zeros((0, 3)), Y)  # empty
    _raises("Y", X, np.zeros((0, 3)))
    _raises("X", np.zeros((5, 0)), np.zeros((5, 0)))  # d = 0
    msg = _raises("X", X, Y[:, :2])  # dimension mismatch names both
    assert "Y" in msg
    _raises("X", "not an array", Y)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_points(case, bad):
    X, Y = case
    assert _raises("X", _with(X, 3, 1, bad), Y).startswith("X")
    assert _raises("Y", X, _with(Y, 0, 2, bad)).startswith("Y")
    # also through jax arrays
    _raises("X", jnp.asarray(_with(X, 5, 0, bad)), jnp.asarray(Y))


@pytest.mark.parametrize("name,values", [
    ("w", [-0.1, 1.0, 1.5, np.nan]),
    ("beta", [0.0, -1.0, np.inf, np.nan]),
    ("lam", [0.0, -2.0, np.nan]),
    ("max_iter", [0, -3, 2.5, "10", True, None]),
    ("low_rank", [0, -1, 2.5, 61, True]),  # M = 60
    ("transform", ["bogus", "Nonrigid", None, 3]),
    ("noise", ["bogus", "iso", None]),
])
def test_bad_options(case, name, values):
    X, Y = case
    for v in values:
        _raises(name, X, Y, **{name: v})


def test_valid_edge_options_pass_validation(case):
    """The boundaries that are allowed (w = 0, low_rank = M) do not raise."""
    X, Y = case
    r = acpd.register(X, Y, w=0.0, low_rank=60, max_iter=2)
    assert np.all(np.isfinite(np.asarray(r.moved)))
    assert_nonincreasing(r)


# ----------------------------------------------------------------------------------------------
# degenerate but valid input
# ----------------------------------------------------------------------------------------------

def _finite(res):
    for k in ("moved", "cov", "objective", "P1", "Pt1"):
        a = np.asarray(getattr(res, k))
        assert np.all(np.isfinite(a)), k
    assert int(res.status) != acpd.STATUS_NONFINITE
    assert_nonincreasing(res)


def test_planar_points_in_3d(case):
    X, Y = (A.copy() for A in case)
    X[:, 2] = 0.0
    Y[:, 2] = 0.0
    res = acpd.register(X, Y, **OPTS)
    _finite(res)
    moved, cov = np.asarray(res.moved), np.asarray(res.cov)
    assert np.abs(moved[:, 2]).max() <= 1e-10  # stays in the plane
    ev = np.linalg.eigvalsh(cov)
    assert ev[0] >= 0.0 and ev[0] <= 1e-6 * ev[-1]  # zero out-of-plane variance, floored
    assert np.abs(cov[2, :2]).max() <= 1e-10
    # in-plane the registration still works: it moved the points towards X
    assert np.sqrt(np.mean(np.sum((moved[:, :2] - Y[:, :2]) ** 2, 1))) > 0.02


def test_duplicated_model_points(case):
    X, Y = case
    Yd = np.concatenate([Y[:30], Y[:30]])  # singular kernel matrix, M = 60 as before
    res = acpd.register(X, Yd, **OPTS)
    _finite(res)
    moved = np.asarray(res.moved)
    np.testing.assert_allclose(moved[:30], moved[30:], rtol=0, atol=1e-8)
    # identical points share the posterior mass equally
    np.testing.assert_allclose(np.asarray(res.P1)[:30], np.asarray(res.P1)[30:], rtol=1e-8)


@pytest.mark.parametrize("normalize", [True, False])
def test_large_common_offset(case, normalize):
    X, Y = case
    off = np.array([1e4, -1e4, 1e4])
    r0 = acpd.register(X, Y, normalize=normalize, **OPTS)
    r1 = acpd.register(X + off, Y + off, normalize=normalize, **OPTS)
    assert_nonincreasing(r0)
    _finite(r1)
    assert int(r1.n_iter) == int(r0.n_iter)
    np.testing.assert_allclose(np.asarray(r1.moved) - off, np.asarray(r0.moved), rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.asarray(r1.cov), np.asarray(r0.cov), rtol=1e-6,
                               atol=1e-10)


def test_float32_input_stays_float32(case):
    X, Y = case
    X32, Y32 = X.astype(np.float32), Y.astype(np.float32)
    res = acpd.register(X32, Y32, **OPTS)  # x64 is on in the tests: no silent upcast
    for k in ("moved", "cov", "objective", "history", "P1", "Pt1", "PX"):
        assert getattr(res, k).dtype == jnp.float32, (k, getattr(res, k).dtype)
    assert res.transform(Y32[:3]).dtype == jnp.float32
    _finite(res)
    # and jax float32 arrays too
    res2 = acpd.register(jnp.asarray(X32), jnp.asarray(Y32), **OPTS)
    assert res2.moved.dtype == jnp.float32
    assert_nonincreasing(res2)
    np.testing.assert_array_equal(np.asarray(res2.moved), np.asarray(res.moved))


def test_integer_input_is_promoted_to_float(case):
    X, Y = (np.round(100 * A).astype(np.int64) for A in case)  # integer coordinates
    res = acpd.register(X, Y, **OPTS)
    assert res.moved.dtype == jnp.float64  # default float (x64 on in the tests)
    _finite(res)
    ref = acpd.register(X.astype(np.float64), Y.astype(np.float64), **OPTS)
    np.testing.assert_allclose(np.asarray(res.moved), np.asarray(ref.moved), rtol=0, atol=1e-9)


def test_register_batch_options(case):
    X, Y = case
    for call, name in ((lambda: acpd.register_batch([X, X], [Y, Y], strategy="parallel"), "strategy"),
                       (lambda: acpd.register_batch([X, X], [Y], max_iter=5), "Xs and Ys"),
                       (lambda: acpd.register_batch([X, X], Y, beta=[1.0, 2.0, 3.0]), "beta")):
        with pytest.raises(ValueError, match=name):
            call()


def test_exact_kernel_that_does_not_fit_is_refused(monkeypatch):
    """M = 200 000 with the exact kernel would allocate ~350 GB: a clear error naming low_rank,
    raised before anything is allocated; the budget is configurable."""
    import aniso_cpd_jax.api as api

    monkeypatch.delenv("ACPD_MEMORY_BUDGET_GB", raising=False)
    Y = np.zeros((200_000, 3)) + np.arange(200_000)[:, None] * 1e-5
    X = Y[:10] + 0.1
    with pytest.raises(ValueError, match="low_rank"):
        acpd.register(X, Y)
    assert api.exact_kernel_bytes(200_000, 8) > 300e9
    monkeypatch.setenv("ACPD_MEMORY_BUDGET_GB", "0.001")  # 1 MiB: even M = 400 is refused
    with pytest.raises(ValueError, match="ACPD_MEMORY_BUDGET_GB"):
        acpd.register(X[:5], Y[:400])
    acpd.register(X[:5], Y[:400], low_rank=10, max_iter=2)  # low rank is not limited by it


def test_exact_kernel_with_x_cov_counts_its_dense_fallback(monkeypatch):
    """With per-point covariances the exact kernel's M-step compiles an (M d)^2 fallback: at
    M = 20 000 (3-D) that is ~26 GB more than the kernel itself -- refused with low_rank named,
    before anything is allocated; low rank is accepted."""
    monkeypatch.setenv("ACPD_MEMORY_BUDGET_GB", "16")
    Y = np.zeros((20_000, 3)) + np.arange(20_000)[:, None] * 1e-4
    X = Y[:10] + 0.1
    acpd.api._check_memory("nonrigid", None, 20_000, np.float64)  # the kernel alone fits
    with pytest.raises(ValueError, match="x_cov.*low_rank|low_rank.*x_cov"):
        acpd.register(X, Y, x_cov=np.full(10, 0.01))
