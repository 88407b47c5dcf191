"""E-step statistics and the objective against a plain dense NumPy computation; EM is monotone
(``helpers.assert_nonincreasing``, the check every test file applies to the EM runs it makes)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_estep_matches_reference, assert_nonincreasing

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax.estep import estep

# ----------------------------------------------------------------------------------------------
# dense reference, written independently of the library
# ----------------------------------------------------------------------------------------------

def dense_estep(X, T, Sigma, w, x_weights=None, y_weights=None):
    """p(x) = w/N + (1-w)/M sum_m N(x; t_m, Sigma); posteriors p_mn; nll = -sum_n log p(x_n).

    0/1 weights select the points that exist (counts M, N taken over them).
    """
    X = np.asarray(X, np.float64)
    T = np.asarray(T, np.float64)
    N, d = X.shape
    M = T.shape[0]
    xv = np.ones(N, bool) if x_weights is None else np.asarray(x_weights) > 0
    yv = np.ones(M, bool) if y_weights is None else np.asarray(y_weights) > 0
    Xs, Ts = X[xv], T[yv]
    Nv, Mv = len(Xs), len(Ts)
    Om = np.linalg.inv(Sigma)
    Z = Xs[None, :, :] - Ts[:, None, :]
    q = np.einsum("mni,ij,mnj->mn", Z, Om, Z)
    g = np.exp(-0.5 * q) / np.sqrt((2 * np.pi) ** d * np.linalg.det(Sigma))
    px = w / Nv + (1 - w) / Mv * g.sum(0)
    Psub = (1 - w) / Mv * g / px[None, :]
    P = np.zeros((M, N))
    P[np.ix_(yv, xv)] = Psub
    return dict(P1=P.sum(1), Pt1=P.sum(0), PX=P @ X, Np=P.sum(), nll=-np.sum(np.log(px)), P=P)


def _spd(rng, d, scale):
    A = rng.standard_normal((d, d))
    return scale * (A @ A.T / d + 0.2 * np.eye(d))


_estep_jit = jax.jit(estep, static_argnames=("block",))

BLOCKS = (None, 1, 7)  # dense, one point per block, padded remainder (23 = 3*7 + 2)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("w", [0.0, 0.2])
def test_estep_matches_dense(d, w):
    rng = np.random.default_rng(d * 10 + int(w * 10))
    N, M = 23, 17
    X = rng.standard_normal((N, d))
    T = rng.standard_normal((M, d)) * 0.9
    Sigma = _spd(rng, d, 0.3)
    ref = dense_estep(X, T, Sigma, w)
    L = jnp.linalg.cholesky(jnp.asarray(Sigma))
    ones_x, ones_y = jnp.ones(N), jnp.ones(M)
    for block in BLOCKS:
        st = _estep_jit(jnp.asarray(X), jnp.asarray(T), L, jnp.asarray(w), ones_x, ones_y,
                        block=block)
        assert_estep_matches_reference(st, ref)
    # sanity of the reference itself: columns of P sum to 1 - (outlier posterior)
    assert np.all(ref["Pt1"] <= 1 + 1e-12)
    if w == 0.0:
        np.testing.assert_allclose(ref["Pt1"], 1.0, rtol=1e-12)


@pytest.mark.parametrize("w", [0.0, 0.3])
def test_estep_matches_dense_with_01_weights(w):
    rng = np.random.default_rng(5)
    N, M, d = 23, 17, 3
    X = rng.standard_normal((N, d))
    T = rng.standard_normal((M, d))
    Sigma = _spd(rng, d, 0.5)
    xw = (rng.uniform(size=N) > 0.3).astype(float)
    yw = (rng.uniform(size=M) > 0.3).astype(float)
    # padded points carry garbage coordinates: they must not matter at all
    X[xw == 0] = 50.0
    T[yw == 0] = -80.0
    ref = dense_estep(X, T, Sigma, w, xw, yw)
    L = jnp.linalg.cholesky(jnp.asarray(Sigma))
    for block in BLOCKS:
        st = _estep_jit(jnp.asarray(X), jnp.asarray(T), L, jnp.asarray(w), jnp.asarray(xw),
                        jnp.asarray(yw), block=block)
        assert_estep_matches_reference(st, ref)
        assert np.all(np.asarray(st.P1)[yw == 0] == 0.0)
        assert np.all(np.asarray(st.Pt1)[xw == 0] == 0.0)
    # weights 0/1 == dropping the points
    st_sub = _estep_jit(jnp.asarray(X[xw > 0]), jnp.asarray(T[yw > 0]), L, jnp.asarray(w),
                        jnp.ones(int(xw.sum())), jnp.ones(int(yw.sum())), block=None)
    np.testing.assert_allclose(float(st_sub.nll), ref["nll"], rtol=1e-11)


def test_estep_large_offset_and_small_sigma():
    """GEMM-form distances on centred whitened coordinates: exact even with a +1e4 offset."""
    rng = np.random.default_rng(7)
    N, M, d = 23, 17, 3
    X = rng.standard_normal((N, d)) * 0.1 + 1e4
    T = X[rng.choice(N, M, replace=False)] + 0.01 * rng.standard_normal((M, d))
    Sigma = _spd(rng, d, 1e-3)
    # the reference uses explicit differences (no cancellation)
    ref = dense_estep(X, T, Sigma, 0.1)
    L = jnp.linalg.cholesky(jnp.asarray(Sigma))
    for block in (None, 7):
        st = _estep_jit(jnp.asarray(X), jnp.asarray(T), L, jnp.asarray(0.1), jnp.ones(N),
                        jnp.ones(M), block=block)
        assert_estep_matches_reference(st, ref, rtol=1e-8)


def _nonrigid_penalty(Y, W, beta, lam):
    D2 = np.sum((Y[:, None] - Y[None]) ** 2, -1)
    G = np.exp(-D2 / (2 * beta**2))
    return 0.5 * lam * np.sum(W * (G @ W))


def test_register_objective_and_stats_match_dense():
    """res.objective is E = dense nll + penalty at the returned (moved, cov, W); res.P1/Pt1/PX are
    the E-step statistics there."""
    c = datasets.synthetic_case(n=60, seed=3, amplitude=0.05)
    beta, lam, w = 2.0, 2.0, 0.1
    res = acpd.register(c.X, c.Y, noise="anisotropic", beta=beta, lam=lam, w=w, max_iter=30,
                        tol=0.0, normalize=False)
    assert_nonincreasing(res)
    ref = dense_estep(c.X, np.asarray(res.moved), np.asarray(res.cov), w)
    E = ref["nll"] + _nonrigid_penalty(c.Y, np.asarray(res.params.W), beta, lam)
    np.testing.assert_allclose(float(res.objective), E, rtol=1e-10)
    for k in ("P1", "Pt1", "PX"):
        np.testing.assert_allclose(np.asarray(getattr(res, k)), ref[k], rtol=1e-9,
                                   atol=1e-9 * np.abs(ref[k]).max(), err_msg=k)


@pytest.mark.parametrize("noise,low_rank", [("isotropic", None), ("diagonal", None),
                                            ("anisotropic", None), ("anisotropic", 8)])
def test_em_objective_nonincreasing(noise, low_rank):
    c = datasets.synthetic_case(n=60, seed=1, amplitude=0.08)
    for w in (0.0, 0.2):  # w is traced: one compilation for both
        res = acpd.register(c.X, c.Y, noise=noise, low_rank=low_rank, w=w, max_iter=30, tol=0.0)
        assert int(res.n_iter) >= 10  # tol=0 may stop early only at an exact fixed point
        assert_nonincreasing(res)
        # EM made progress
        assert float(res.objective) < float(res.history[0]) - 10.0
        # the fitted transform applied to the model points reproduces moved (low rank too)
        np.testing.assert_allclose(np.asarray(res.transform(c.Y)), np.asarray(res.moved),
                                   rtol=0, atol=1e-9)


@pytest.mark.slow
def test_em_objective_nonincreasing_paper_order_and_blocks():
    c = datasets.synthetic_case(n=60, seed=2, amplitude=0.08)
    r_paper = acpd.register(c.X, c.Y, order="paper", max_iter=30, tol=0.0)
    assert_nonincreasing(r_paper)
    r_dense = acpd.register(c.X, c.Y, max_iter=30, tol=0.0)
    r_block = acpd.register(c.X, c.Y, max_iter=30, tol=0.0, estep=acpd.EStep(block=7))
    assert_nonincreasing(r_dense)
    assert_nonincreasing(r_block)
    # the streamed E-step gives the same registration as the dense one
    np.testing.assert_allclose(np.asarray(r_block.moved), np.asarray(r_dense.moved), rtol=0,
                               atol=1e-9)
    np.testing.assert_allclose(np.asarray(r_block.history), np.asarray(r_dense.history),
                               rtol=1e-10)


def test_assert_nonincreasing_detects_a_rise():
    """The helper itself can fail."""
    class R:
        n_iter = 3
        history = np.array([5.0, 4.0, 4.5, np.nan])
        objective = 4.4

    with pytest.raises(AssertionError):
        assert_nonincreasing(R())


# ----------------------------------------------------------------------------------------------
# the tile's exp (estep.poly_exp, the float64 E-step's exponential)
# ----------------------------------------------------------------------------------------------

def _ulps(y, x, dtype):
    """|y - exp(x)| in units of the spacing at exp(x) rounded to ``dtype`` (exact: float64 exp
    of the float64 argument; np.exp itself is within ~0.5 ulp)."""
    ref = np.exp(np.asarray(x, np.float64))
    sp = np.spacing(ref.astype(dtype)).astype(np.float64)
    return np.abs(np.asarray(y, np.float64) - ref) / sp


@pytest.mark.parametrize("dtype,x_min,x_max", [(np.float64, -708.3964, 709.0),
                                               (np.float32, -87.3365, 88.0)])
def test_poly_exp_ulp_and_edges(dtype, x_min, x_max):
    from aniso_cpd_jax.estep import poly_exp

    rng = np.random.default_rng(0)
    x = np.concatenate([-rng.uniform(0, 1, 20000), -rng.uniform(0, -x_min, 20000),
                        rng.uniform(0, x_max, 2000), np.linspace(x_min, 0, 4001),
                        [0.0, -0.0, x_min, -1e-300, -0.5 * np.log(2), 0.5 * np.log(2)]]).astype(dtype)
    y = np.asarray(jax.jit(poly_exp)(jnp.asarray(x)))
    assert y.dtype == dtype
    assert np.max(_ulps(y, x, dtype)) <= 2.0
    # edges: 1 at 0; exactly 0 below the smallest normal result (subnormals flushed), at -inf and
    # at the E-step's padding value; NaN stays NaN
    big = -1e300 if dtype == np.float64 else -1e30
    sub = np.linspace(x_min - 37.0, x_min - 1e-3, 101)  # where exp is subnormal (or 0)
    edge = np.concatenate([[0.0, big, -745.2, -746.0, -1e5, -np.inf], sub]).astype(dtype)
    ye = np.asarray(jax.jit(poly_exp)(jnp.asarray(edge)))
    assert ye[0] == 1.0
    assert np.all(ye[1:] == 0.0)
    assert np.all(np.exp(sub.astype(np.float64)) < np.finfo(dtype).tiny)
    assert np.isnan(float(poly_exp(jnp.asarray(np.nan, dtype))))


def test_poly_exp_jvp_grad_vmap():
    from aniso_cpd_jax.estep import poly_exp

    x = jnp.linspace(-30.0, 0.0, 7)
    t = jnp.linspace(0.5, 2.0, 7)

    @jax.jit
    def derivs(x, t):
        y, dy = jax.jvp(poly_exp, (x,), (t,))
        g = jax.grad(lambda v: jnp.sum(poly_exp(v)))(x)
        gv = jax.vmap(jax.grad(poly_exp))(x)
        g2 = jax.vmap(jax.grad(jax.grad(poly_exp)))(x)  # second order: the rule calls poly_exp
        return y, dy, g, gv, g2

    y, dy, g, gv, g2 = derivs(x, t)
    np.testing.assert_array_equal(np.asarray(dy), np.asarray(y * t))
    for v in (y, g, gv, g2):
        np.testing.assert_allclose(np.asarray(v), np.exp(np.asarray(x)), rtol=1e-15)


def test_estep_poly_exp_equals_jnp_exp():
    """The float64 E-step (poly_exp on the tile) against the same E-step with jnp.exp: values
    (dense and streamed) and a gradient (streamed) agree to 1e-13 relative."""
    import importlib
    from functools import partial

    es = importlib.import_module("aniso_cpd_jax.estep")
    rng = np.random.default_rng(11)
    N, M, d = 200, 150, 3
    X = jnp.asarray(rng.standard_normal((N, d)))
    T = jnp.asarray(rng.standard_normal((M, d)) * 0.9)
    L = jnp.linalg.cholesky(jnp.asarray(_spd(rng, d, 0.05)))
    yw = jnp.asarray((rng.uniform(size=M) > 0.1).astype(float))  # padded model points too

    def run(T, block):
        return es.estep(X, T, L, jnp.asarray(0.1), jnp.ones(N), yw, block=block)

    def stats(T):
        return run(T, None), run(T, 48), jax.grad(lambda T: run(T, 48).nll)(T)

    new = jax.jit(stats)(T)
    orig = es._block_stats
    es._block_stats = partial(orig, exp=jnp.exp)
    try:
        old = jax.jit(stats)(T)
    finally:
        es._block_stats = orig
    for st, st0 in zip(new[:2], old[:2]):
        for k in ("P1", "Pt1", "PX"):
            a, b = np.asarray(getattr(st, k)), np.asarray(getattr(st0, k))
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13 * np.abs(b).max(), err_msg=k)
        np.testing.assert_allclose(float(st.nll), float(st0.nll), rtol=1e-13)
    g, g0 = np.asarray(new[2]), np.asarray(old[2])
    np.testing.assert_allclose(g, g0, rtol=1e-13, atol=1e-13 * np.abs(g0).max())
