"""Known per-point covariances (register(x_cov=...)): E-step against a dense reference, the
reductions to today's model (C = 0) and to CPD (C = c I), the M-steps' stationarity by autodiff,
monotone EM, jit / vmap / grad, float32, validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import rmse

import aniso_cpd_jax as ac
from aniso_cpd_jax import datasets
from aniso_cpd_jax.estep import EStats, estep
from aniso_cpd_jax.kernels import gaussian_kernel, pivoted_cholesky
from aniso_cpd_jax.landmarks import Landmarks
from aniso_cpd_jax.noise import NOISE_MODELS
from aniso_cpd_jax.percov import estep_cov, inv_logdet_small, percov_objective
from aniso_cpd_jax.transforms import nonrigid as nr

#: the per-point E-step, compiled (eager dispatch of its many small ops is slow)
ecov = jax.jit(estep_cov, static_argnames=("block", "rows", "cols"))


def _spd_batch(rng, n, d, scale=0.2):
    B = rng.normal(size=(n, d, d))
    return np.einsum("nij,nkj->nik", B, B) * scale * rng.uniform(0.1, 2.0, n)[:, None, None]


def _dense_reference(X, T, Sig, C, w, xw, yw, T2=None, Sig2=None):
    d = X.shape[1]
    S = Sig[None] + C
    Ai = np.linalg.inv(S)
    ld = np.linalg.slogdet(S)[1]
    z = X[None] - T[:, None]
    d2 = np.einsum("mni,nij,mnj->mn", z, Ai, z)
    K = np.exp(-0.5 * d2) * yw[:, None]
    cn = (2 * np.pi) ** (d / 2) * np.exp(0.5 * ld) * w / (1 - w) * yw.sum() / xw.sum()
    den = K.sum(0) + cn
    P = K / den * xw
    Ar = Ai if Sig2 is None else np.linalg.inv(Sig2[None] + C)
    z2 = z if T2 is None else X[None] - T2[:, None]
    nll = -np.sum(xw * (np.log((1 - w) / yw.sum()) - d / 2 * np.log(2 * np.pi) - 0.5 * ld
                        + np.log(den)))
    return dict(P1=P.sum(1), Pt1=P.sum(0), PX=P @ X, nll=nll,
                PA=np.einsum("mn,nij->mij", P, Ar), PAX=np.einsum("mn,nij,nj->mi", P, Ar, X),
                Sn=np.einsum("mn,mni,mnj->nij", P, z2, z2))


@pytest.mark.parametrize("block,d", [(7, 3), pytest.param(None, 2, marks=pytest.mark.slow)])
def test_estep_matches_dense_reference(block, d):
    rng = np.random.default_rng(d)
    M, N = 23, 31
    X, T = rng.normal(size=(N, d)), rng.normal(size=(M, d))
    A = rng.normal(size=(d, d))
    Sig = A @ A.T * 0.3 + 0.1 * np.eye(d)
    C = _spd_batch(rng, N, d)
    xw, yw = np.ones(N), np.ones(M)
    xw[4] = 0.0
    yw[2] = 0.0
    T2 = T + 0.1 * rng.normal(size=T.shape)
    Sig2 = 1.3 * Sig
    for w in (0.0, 0.2):
        ref = _dense_reference(X, T, Sig, C, w, xw, yw)
        st = ecov(X, T, Sig, C, w, xw, yw, block, rows=True, cols=True)
        for k in ("P1", "Pt1", "PX", "PA", "PAX", "Sn"):
            np.testing.assert_allclose(getattr(st, k), ref[k], atol=1e-12, err_msg=k)
        assert abs(float(st.nll) - ref["nll"]) < 1e-10 * abs(ref["nll"])
        # posteriors at (T, Sigma), statistics with another T (columns) / Sigma (rows)
        ref2 = _dense_reference(X, T, Sig, C, w, xw, yw, T2=T2, Sig2=Sig2)
        st2 = ecov(X, T, Sig, C, w, xw, yw, block, rows=True, cols=True, T_stats=T2,
                   Sigma_rows=Sig2)
        np.testing.assert_allclose(st2.PA, ref2["PA"], atol=1e-12)
        np.testing.assert_allclose(st2.PAX, ref2["PAX"], atol=1e-12)
        np.testing.assert_allclose(st2.Sn, ref2["Sn"], atol=1e-12)


@pytest.mark.slow
def test_estep_zero_covariance_is_the_one_sigma_estep():
    rng = np.random.default_rng(0)
    M, N, d = 40, 50, 3
    X, T = rng.normal(size=(N, d)), rng.normal(size=(M, d))
    Sig = np.diag([0.2, 0.5, 0.1])
    xw, yw = np.ones(N), np.ones(M)
    st0 = estep(X, T, jnp.linalg.cholesky(Sig), 0.1, xw, yw)
    st = ecov(X, T, Sig, np.zeros((N, d, d)), 0.1, xw, yw, rows=True)
    for k in ("P1", "Pt1", "PX"):
        np.testing.assert_allclose(getattr(st, k), getattr(st0, k), atol=1e-13)
    assert abs(float(st.nll - st0.nll)) < 1e-11 * abs(float(st0.nll))
    Om = np.linalg.inv(Sig)
    np.testing.assert_allclose(st.PA, np.asarray(st0.P1)[:, None, None] * Om, atol=1e-12)
    np.testing.assert_allclose(st.PAX, np.asarray(st0.PX) @ Om, atol=1e-12)


def test_small_matrix_algebra():
    rng = np.random.default_rng(3)
    for d in (1, 2, 3, 4):
        A = _spd_batch(rng, 20, d) + 0.05 * np.eye(d)
        inv, ld = inv_logdet_small(jnp.asarray(A))
        np.testing.assert_allclose(inv, np.linalg.inv(A), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(ld, np.linalg.slogdet(A)[1], atol=1e-12)


#: the options of the quick end-to-end tests (shared, so that they share compilations)
QUICK = dict(tol=1e-9, max_iter=120, starts=("cold",))


@pytest.mark.parametrize("noise,order", [
    ("anisotropic", "cpd"), pytest.param("isotropic", "cpd", marks=pytest.mark.slow),
    pytest.param("anisotropic", "paper", marks=pytest.mark.slow)])
def test_zero_covariance_equals_the_plain_model(noise, order):
    c = datasets.synthetic_case(n=120, seed=1)
    kw = dict(QUICK, noise=noise, order=order)
    r0 = ac.register(c.X, c.Y, **kw)
    r1 = ac.register(c.X, c.Y, x_cov=np.zeros(len(c.X)), **kw)
    assert int(r0.n_iter) == int(r1.n_iter)
    np.testing.assert_allclose(r1.moved, r0.moved, atol=1e-9)
    np.testing.assert_allclose(r1.cov, r0.cov, atol=1e-10 * float(jnp.trace(r0.cov)))
    np.testing.assert_allclose(r1.history, r0.history, rtol=1e-10)


def test_constant_isotropic_covariance_is_cpd_with_a_larger_sigma2():
    """C_n = c I with isotropic Sigma: the model is CPD with sigma^2 + c, so the fit is CPD's and
    the learned sigma^2 is CPD's less c."""
    c = datasets.synthetic_case(n=150, seed=2, stds=(0.05, 0.05, 0.05))
    kw = dict(noise="isotropic", tol=1e-10, max_iter=200, normalize=False)
    r0 = ac.register(c.X, c.Y, **kw)
    s2 = float(r0.cov[0, 0])
    cc = 0.5 * s2
    r1 = ac.register(c.X, c.Y, x_cov=np.full(len(c.X), cc), **kw)
    np.testing.assert_allclose(r1.moved, r0.moved, atol=1e-7)
    assert abs(float(r1.cov[0, 0]) + cc - s2) < 1e-8 * s2


def _quad_stats(rng, M, d, N=None):
    PA = _spd_batch(rng, M, d, 1.0) + 0.01 * np.eye(d)
    PA[3] = 0.0  # a model point with no posterior mass
    PAX = rng.normal(size=(M, d))
    PAX[3] = 0.0
    return PA, PAX


def _q_nonrigid(W, Y, G, PA, PAX, lam, lm=None):
    T = Y + G @ W
    q = 0.5 * jnp.einsum("mi,mij,mj->", T, PA, T) - jnp.sum(T * PAX) + 0.5 * lam * jnp.sum(W * (G @ W))
    if lm is not None:
        r = lm.x - T[lm.idx]
        q = q + 0.5 * jnp.sum(lm.w * jnp.sum(r * r, 1))
    return q


@pytest.mark.parametrize("solver,with_lm", [
    ("dense", True), pytest.param("low_rank", False, marks=pytest.mark.slow),
    pytest.param("factored", True, marks=pytest.mark.slow),
    pytest.param("dense", False, marks=pytest.mark.slow),
    pytest.param("low_rank", True, marks=pytest.mark.slow)])
def test_nonrigid_percov_step_zeroes_the_gradient(solver, with_lm):
    rng = np.random.default_rng(7)
    M, d = 60, 3
    Y = jnp.asarray(rng.normal(size=(M, d)))
    PA, PAX = _quad_stats(rng, M, d)
    lam, beta = 0.7, 1.5
    G = gaussian_kernel(Y, Y, beta)
    lm = Landmarks(idx=jnp.array([0, 5, 5]), x=jnp.asarray(rng.normal(size=(3, d))),
                   w=jnp.array([2.0, 1.0, 0.5])) if with_lm else None
    hyper = {"lam": lam, "beta": beta, "lm": lm}
    st = EStats(P1=jnp.zeros(M), Pt1=jnp.zeros(4), PX=jnp.zeros((M, d)), Np=1.0, nll=0.0,
                PA=jnp.asarray(PA), PAX=jnp.asarray(PAX))
    if solver == "dense":
        model, aux = nr.Nonrigid(), {"G": G}
    elif solver == "factored":
        F, err = pivoted_cholesky(Y, beta, M, nr.EXACT_TOL)
        assert err <= nr.EXACT_TOL
        model, aux = nr.Nonrigid(), {"G": G, "F": F, "F_ok": err <= nr.EXACT_TOL}
    else:
        model = nr.Nonrigid(low_rank=20)
        aux = model.prepare(Y, jnp.ones(M), hyper)
        G = model._GW(aux, jnp.eye(M))  # the rank-20 kernel the model uses throughout
    W = model._update_percov(aux, Y, st, hyper).W
    g = jax.grad(_q_nonrigid)(W, Y, G, jnp.asarray(PA), jnp.asarray(PAX), lam, lm)
    scale = float(jnp.max(jnp.abs(jax.grad(_q_nonrigid)(jnp.zeros_like(W), Y, G, jnp.asarray(PA),
                                                         jnp.asarray(PAX), lam, lm))))
    assert float(jnp.max(jnp.abs(g))) < 1e-9 * scale


@pytest.mark.slow
def test_factored_and_dense_percov_solves_agree_and_differentiate():
    rng = np.random.default_rng(8)
    M, d = 50, 3
    Y = jnp.asarray(rng.normal(size=(M, d)))
    PA, PAX = _quad_stats(rng, M, d)
    PA, PAX = jnp.asarray(PA), jnp.asarray(PAX)
    beta = 1.5
    G = gaussian_kernel(Y, Y, beta)
    F, err = pivoted_cholesky(Y, beta, M, nr.EXACT_TOL)
    r = PAX - jnp.einsum("mij,mj->mi", PA, Y)
    Wd = nr._percov_dense(G, PA, r, 0.5)
    Wf = nr._percov_exact(G, F, err <= nr.EXACT_TOL, PA, r, 0.5)
    np.testing.assert_allclose(Wf, Wd, atol=1e-9 * float(jnp.max(jnp.abs(Wd))))
    # the custom_jvp of the exact system against central differences in beta and lam
    def f(b, lam):  # as the model does: the factor is recomputed, not differentiated
        Gb = gaussian_kernel(Y, Y, b)
        Fb, eb = pivoted_cholesky(Y, jax.lax.stop_gradient(b), M, nr.EXACT_TOL)
        return jnp.sum(jnp.sin(nr._percov_exact(Gb, Fb, eb <= nr.EXACT_TOL, PA, r, lam)))
    g = jax.grad(f, argnums=(0, 1))(beta, 0.5)
    h = 1e-5
    fd_b = (f(beta + h, 0.5) - f(beta - h, 0.5)) / (2 * h)
    fd_l = (f(beta, 0.5 + h) - f(beta, 0.5 - h)) / (2 * h)
    assert abs(float(g[0] - fd_b)) < 1e-6 * (1 + abs(float(fd_b)))
    assert abs(float(g[1] - fd_l)) < 1e-6 * (1 + abs(float(fd_l)))


@pytest.mark.parametrize("noise", ["anisotropic", pytest.param("isotropic", marks=pytest.mark.slow),
                                   pytest.param("diagonal", marks=pytest.mark.slow)])
def test_noise_step_descends_and_reaches_the_minimum(noise):
    rng = np.random.default_rng(11)
    N, d = 150, 3
    Z = rng.normal(size=(N, 4, d)) * np.array([0.3, 0.1, 0.05])
    Pt1 = rng.uniform(0.5, 1.5, N)
    Sn = np.einsum("nki,nkj->nij", Z, Z) / 4 * Pt1[:, None, None]
    C = _spd_batch(rng, N, d, 0.01)
    nm = NOISE_MODELS[noise]
    S = jnp.eye(d) * 0.3
    f = lambda S: float(percov_objective(S, Sn, Pt1, C))
    one = jax.jit(lambda S: nm.update_percov(S, Sn, Pt1, C, Pt1.sum(), 1e-10, n_inner=1))
    vals = [f(S)]
    for _ in range(12):
        S = one(S)
        vals.append(f(S))
    assert np.all(np.diff(vals) <= 1e-12 * abs(vals[0]))
    # stationary in the family's parameters
    g = jax.grad(lambda p: percov_objective(nm.from_params(p, d), Sn, Pt1, C))(nm.to_params(S))
    assert float(jnp.max(jnp.abs(g))) < 1e-8 * Pt1.sum()
    # C = 0: the EM candidate is the closed form S / Np in one step
    S0 = nm.update_percov(jnp.eye(d), Sn, Pt1, 0 * C, Pt1.sum(), 1e-10, n_inner=1)
    np.testing.assert_allclose(S0, nm.update(jnp.asarray(Sn.sum(0)), Pt1.sum(), 1e-10),
                               atol=1e-12)


@pytest.mark.parametrize("noise,order", [
    ("anisotropic", "cpd"), pytest.param("isotropic", "paper", marks=pytest.mark.slow),
    pytest.param("anisotropic", "paper", marks=pytest.mark.slow)])
def test_heteroscedastic_registration_is_monotone_and_better(noise, order):
    """Known per-point ellipsoids: E never increases, the result's statistics are the final
    E-step's, and the fit is far closer to the truth than one global Sigma's."""
    c = datasets.heteroscedastic_case(n=120, seed=3)
    kw = dict(QUICK, noise=noise, order=order)
    r = ac.register(c.X, c.Y, x_cov=c.x_cov, **kw)
    h = np.asarray(r.history)
    h = h[np.isfinite(h)]
    assert np.all(np.diff(h) <= 1e-10 * np.abs(h[:-1]))
    # w = 0: every point's posterior sums to 1
    np.testing.assert_allclose(float(jnp.sum(r.P1)), len(c.X), rtol=1e-9)
    np.testing.assert_allclose(r.Pt1, np.ones(len(c.X)), rtol=1e-9)
    assert float(jnp.max(jnp.abs(r.PX))) > 0.1
    r0 = ac.register(c.X, c.Y, **kw)
    assert rmse(r.moved, c.truth) < 0.6 * rmse(r0.moved, c.truth)


@pytest.mark.slow
def test_x_cov_forms_and_units():
    """(N,), (N, d) and (N, d, d) forms agree; the covariance is in X's units (X scaled by 10
    with C by 100 gives the same registration, scaled)."""
    c = datasets.heteroscedastic_case(n=80, seed=4)
    v = np.full(len(c.X), 1e-3)
    kw = dict(noise="anisotropic", max_iter=40)
    r1 = ac.register(c.X, c.Y, x_cov=v, **kw)
    r2 = ac.register(c.X, c.Y, x_cov=np.repeat(v[:, None], 3, 1), **kw)
    r3 = ac.register(c.X, c.Y, x_cov=v[:, None, None] * np.eye(3), **kw)
    np.testing.assert_allclose(r2.moved, r1.moved, atol=1e-12)
    np.testing.assert_allclose(r3.moved, r1.moved, atol=1e-12)
    r4 = ac.register(10 * c.X, c.Y, x_cov=100 * c.x_cov, **kw)
    r5 = ac.register(c.X, c.Y, x_cov=c.x_cov, **kw)
    np.testing.assert_allclose(r4.moved, 10 * r5.moved, atol=1e-8)
    np.testing.assert_allclose(r4.cov, 100 * r5.cov, atol=1e-10)


def test_x_cov_validation():
    c = datasets.heteroscedastic_case(n=30, seed=0)
    N = len(c.X)
    bad = [np.ones((N + 1,)), np.ones((N, 2)), np.ones((N, 3, 2)), -np.ones(N),
           np.full(N, np.nan), np.array([[[1.0, 2.0, 0], [0, 1.0, 0], [0, 0, 1.0]]] * N),
           np.array([[[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]]] * N)]
    msgs = ["shape", "shape", "shape", "non-negative", "NaN", "symmetric", "semi-definite"]
    for C, m in zip(bad, msgs):
        with pytest.raises(ValueError, match=m):
            ac.register(c.X, c.Y, x_cov=C)
    with pytest.raises(ValueError, match="x_cov 1"):
        ac.register_batch([c.X, c.X], [c.Y, c.Y], x_cov=[c.x_cov, c.x_cov[:-1]])


@pytest.mark.slow
def test_x_cov_check_at_the_inputs_precision():
    """float32 covariances built as U diag(l) U^T (surface_covariances in float32) are PSD to
    float32 rounding: accepted (their smallest eigenvalue was -4e-7 of the largest entry here,
    a few eps32); a clearly indefinite one is still refused in float32, and the float64 check
    stays at 1e-8 of the largest entry."""
    c = datasets.synthetic_case(200, stds=(0.01, 0.01, 0.05), seed=0)
    X32 = np.asarray(c.X, np.float32)
    C32 = np.asarray(ac.surface_covariances(X32, tangent_scale=0.5))
    assert C32.dtype == np.float32
    r = ac.register(X32, np.asarray(c.Y, np.float32), x_cov=C32, max_iter=3)
    assert r.moved.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(r.moved)))
    scale = float(np.abs(C32).max())
    bad = C32.copy()
    bad[0] -= 1e-3 * scale * np.eye(3, dtype=np.float32)  # eigenvalues pushed below zero
    with pytest.raises(ValueError, match="semi-definite"):
        ac.register(X32, np.asarray(c.Y, np.float32), x_cov=bad)
    C64 = C32.astype(np.float64)
    C64[0] -= 1e-6 * scale * np.eye(3)  # 1e-6 of the scale: refused in float64
    with pytest.raises(ValueError, match="semi-definite"):
        ac.register(c.X, c.Y, x_cov=C64)


@pytest.mark.slow
def test_float32_and_downsample():
    c = datasets.heteroscedastic_case(n=200, seed=5)
    r64 = ac.register(c.X, c.Y, x_cov=c.x_cov, noise="anisotropic")
    r32 = ac.register(c.X.astype(np.float32), c.Y.astype(np.float32),
                      x_cov=c.x_cov.astype(np.float32), noise="anisotropic")
    assert r32.moved.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(r32.moved)))
    assert rmse(r32.moved, c.truth) < 1.2 * rmse(r64.moved, c.truth)
    rd = ac.register(c.X, c.Y, x_cov=c.x_cov, downsample=120)
    assert rd.moved.shape == c.Y.shape and np.all(np.isfinite(np.asarray(rd.moved)))
    np.testing.assert_allclose(np.asarray(rd.moved), np.asarray(rd.transform(c.Y)), atol=1e-10)
    # the downsampled fit is the per-point registration of the kept points alone, each kept
    # observed point with its own covariance (normalize=False: both runs share the frame; one
    # start and 30 iterations keep it quick).  Measured: the kept moved points (size ~1.3) agree
    # to 2.1e-14, Sigma bit for bit; bounds 1e-12 (~50x) and 1e-12 relative.  (Registering
    # them with the x_cov of 120 other points instead moves them 0.096 away.)
    kw = dict(normalize=False, max_iter=30, starts=("cold",))
    rn = ac.register(c.X, c.Y, x_cov=c.x_cov, downsample=120, **kw)
    yk, xk = np.asarray(rn.y_index), np.asarray(rn.x_index)
    direct = ac.register(c.X[xk], c.Y[yk], x_cov=c.x_cov[xk], **kw)
    assert int(rn.n_iter) == int(direct.n_iter)
    np.testing.assert_allclose(np.asarray(rn.moved)[yk], np.asarray(direct.moved), rtol=0,
                               atol=1e-12)
    np.testing.assert_allclose(np.asarray(rn.cov), np.asarray(direct.cov), rtol=1e-12)
    assert np.abs(np.asarray(direct.moved) - c.Y[yk]).max() > 0.1  # the kept points moved


@pytest.mark.slow
def test_jit_vmap_grad_with_x_cov():
    c = datasets.heteroscedastic_case(n=60, seed=6)
    kw = dict(noise="anisotropic", max_iter=30, tol=1e-10)
    f = jax.jit(lambda X, C: ac.register(X, c.Y, x_cov=C, **kw).moved)
    r = ac.register(c.X, c.Y, x_cov=c.x_cov, **kw)
    np.testing.assert_allclose(f(c.X, c.x_cov), r.moved, atol=1e-10)
    Xs = jnp.stack([c.X, c.X + 0.01])
    Cs = jnp.stack([c.x_cov, 2 * c.x_cov])
    mv = jax.vmap(f)(Xs, Cs)
    np.testing.assert_allclose(mv[0], r.moved, atol=1e-9)
    # d/dC of a scalar of the result (implicit gradient) against central differences
    dirn = jnp.asarray(datasets.random_ellipsoids(len(c.X), 3, seed=9))
    loss = lambda t: jnp.sum(jnp.sin(3 * ac.register(c.X, c.Y, x_cov=c.x_cov + t * dirn,
                                                       **kw).moved))
    g = jax.grad(loss)(0.0)
    h = 1e-4
    fd = (loss(h) - loss(-h)) / (2 * h)
    assert abs(float(g - fd)) < 2e-3 * (abs(float(fd)) + 1e-3)


@pytest.mark.parametrize("transform", [pytest.param("rigid", marks=pytest.mark.slow),
                                       pytest.param("affine", marks=pytest.mark.slow),
                                       pytest.param("rigid+nonrigid", marks=pytest.mark.slow)])
def test_zero_covariance_equals_the_plain_model_for_every_transform(transform):
    c = datasets.rotated_case(seed=0, angle=40, n=120)
    kw = dict(transform=transform, noise="anisotropic", tol=1e-9, max_iter=80, starts=("cold",))
    r0 = ac.register(c.X, c.Y, **kw)
    r1 = ac.register(c.X, c.Y, x_cov=np.zeros((len(c.X), 3)), **kw)
    assert int(r0.n_iter) == int(r1.n_iter)
    np.testing.assert_allclose(r1.moved, r0.moved, atol=1e-9)
    h0 = np.asarray(r0.history)
    np.testing.assert_allclose(r1.history, h0, atol=1e-10 * np.nanmax(np.abs(h0)))


@pytest.mark.slow
def test_rigid_heteroscedastic_rotation_is_better_and_monotone():
    """A rigidly moved observation with per-point error ellipsoids: the known covariances give a
    more accurate rotation than CPD on most seeds, and E never increases."""
    wins = 0
    for seed in range(5):
        rng = np.random.default_rng(seed)
        Y = datasets.blob(150, seed=seed)
        R = datasets.random_rotation(3, rng)
        if np.degrees(np.arccos((np.trace(R) - 1) / 2)) > 60:
            R = datasets.rotation_from_euler(0.3, -0.2, 0.4)
        C = datasets.random_ellipsoids(150, 3, (0.01, 0.15), 6.0, seed=seed)
        X = Y @ R.T + np.einsum("nij,nj->ni", np.linalg.cholesky(C), rng.standard_normal((150, 3)))
        ang = lambda r: np.degrees(np.arccos(np.clip((np.trace(np.asarray(r.R).T @ R) - 1) / 2,
                                                     -1, 1)))
        r0 = ac.register(X, Y, transform="rigid", noise="isotropic")
        r1 = ac.register(X, Y, transform="rigid", noise="isotropic", x_cov=C)
        h = np.asarray(r1.history)
        h = h[np.isfinite(h)]
        assert np.all(np.diff(h) <= 1e-10 * np.abs(h[:-1]))
        wins += ang(r1) < ang(r0)
    assert wins >= 4
