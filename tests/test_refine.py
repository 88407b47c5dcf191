"""``register(downsample=Downsample(K, refine=n))``: a fit on K points of each set, then n
full-resolution EM iterations from it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference, rmse

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax.kernels import gaussian_kernel
from aniso_cpd_jax.transforms import make_transform


@pytest.fixture(scope="module")
def case():
    return datasets.synthetic_case(400, stds=(0.005, 0.005, 0.03), seed=0)


@pytest.mark.parametrize("low_rank", [None, 20])
@pytest.mark.parametrize("transform", ["nonrigid", "rigid+nonrigid"])
def test_embed_reproduces_the_kept_points_field(low_rank, transform):
    """The full-resolution start is the same field: sum_m G(y, y_m) W_m over all M model
    points equals the fitted field of the kept points (``apply_new``) at every y, and for the
    exact kernel the penalty W^T G W is the kept points' one."""
    rng = np.random.default_rng(0)
    Y = jnp.asarray(rng.normal(size=(60, 3)))
    idx = jnp.asarray(np.sort(rng.choice(60, 25, replace=False)))
    tm = make_transform(transform, low_rank=low_rank)
    hyper = {"beta": jnp.asarray(1.5), "lam": jnp.asarray(2.0), "rms_ratio": jnp.asarray(1.0)}
    aux = tm.prepare(Y[idx], jnp.ones(25), hyper)
    p = tm.init(Y[idx], aux)
    p = p._replace(W=jnp.asarray(rng.normal(size=(25, 3))))
    if transform == "rigid+nonrigid":
        p = p._replace(t=jnp.asarray([0.1, -0.2, 0.3]))
    full = tm.embed(p, aux, idx, 60)
    assert full.W.shape == (60, 3)
    assert np.all(np.asarray(full.W)[np.setdiff1d(np.arange(60), np.asarray(idx))] == 0)
    field = np.asarray(gaussian_kernel(Y, Y, 1.5) @ full.W)
    fitted = tm.export(p, aux, Y[idx], hyper)
    moved = np.asarray(tm.apply_new(fitted, Y))
    if transform == "nonrigid":
        np.testing.assert_allclose(Y + field, moved, atol=1e-12)
    else:
        np.testing.assert_allclose(p.s * (Y + field) @ np.asarray(p.R).T + p.t, moved, atol=1e-12)
    if low_rank is None:
        pen_full = float(jnp.sum(full.W * (gaussian_kernel(Y, Y, 1.5) @ full.W)))
        Gk = gaussian_kernel(Y[idx], Y[idx], 1.5)
        np.testing.assert_allclose(pen_full, float(jnp.sum(p.W * (Gk @ p.W))), rtol=1e-12)


def _objective_np(X, T, Sigma, W, G, lam):
    """E = -sum_n log(1/M sum_m N(x_n; t_m, Sigma)) + lam/2 tr(W^T G W) (w = 0), dense NumPy."""
    Li = np.linalg.inv(np.linalg.cholesky(Sigma))
    D = (X[None, :, :] - T[:, None, :]) @ Li.T
    q = -0.5 * np.sum(D * D, axis=2)
    mx = q.max(0)
    lse = mx + np.log(np.exp(q - mx).sum(0))
    d = X.shape[1]
    logn = -0.5 * d * np.log(2 * np.pi) - 0.5 * np.linalg.slogdet(Sigma)[1] - np.log(len(T))
    return -np.sum(lse + logn) + 0.5 * lam * np.sum(W * (G @ W))


@pytest.mark.slow
def test_refine_starts_at_the_kept_points_fit_and_descends(case):
    """The first full-resolution objective is E(all points) at the coarse fit (field and Sigma
    carried over, checked against a dense NumPy objective); the stage is monotone EM on all
    points and ends with all-point statistics."""
    kw = dict(max_iter=40, tol=0.0)
    c = acpd.register(case.X, case.Y, downsample=300, **kw)
    r = acpd.register(case.X, case.Y, downsample=acpd.Downsample(300, refine=25), **kw)
    f = c.frame
    Xn = (np.asarray(case.X) - np.asarray(f.x_mean)) / float(f.x_scale)
    Tn = (np.asarray(c.moved) - np.asarray(f.x_mean)) / float(f.x_scale)
    Yk = (np.asarray(case.Y)[np.asarray(c.y_index)] - np.asarray(f.y_mean)) / float(f.y_scale)
    Sig = np.asarray(c.cov) / float(f.x_scale) ** 2
    E0 = _objective_np(Xn, Tn, Sig, np.asarray(c.params.W), np.asarray(
        gaussian_kernel(jnp.asarray(Yk), jnp.asarray(Yk), 2.0)), 2.0)
    h = np.asarray(r.history)
    np.testing.assert_allclose(h[0], E0, rtol=1e-10)
    assert int(r.coarse_n_iter) == 40 and int(r.n_iter) == 25
    np.testing.assert_allclose(float(r.coarse_objective), float(c.objective), rtol=1e-12)
    assert np.all(np.diff(h[:25]) <= 1e-9 * np.abs(h[1:25]))
    assert float(r.objective) < h[0]
    M, N = case.Y.shape[0], case.X.shape[0]
    assert r.P1.shape == (M,) and r.Pt1.shape == (N,) and r.params.W.shape == (M, 3)
    np.testing.assert_allclose(float(jnp.sum(r.P1)), float(jnp.sum(r.Pt1)), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(r.moved), np.asarray(r.transform(case.Y)), atol=1e-10)
    # what it is for: closer to the truth than the kept points' fit, and no further than the
    # full-resolution run of the same length
    full = acpd.register(case.X, case.Y, max_iter=65, tol=0.0)
    e_c, e_r, e_f = (rmse(x.moved, case.X_clean) for x in (c, r, full))
    assert e_r < 0.5 * e_c and e_r < 1.3 * e_f, (e_c, e_r, e_f)


@pytest.mark.slow
def test_refine_rigid_lands_on_the_full_resolution_fit(case):
    """From a coarse fit in the full fit's basin the full-resolution stage converges to the
    full-resolution fit, on several draws of the kept points.  The kept set must be dense
    enough for that: this rigid model cannot follow the case's deformation, and on 100 of the
    400 points its coarse fit was off by 0.1-0.27 in R on 3 of 6 draws, from where refine
    converged to a worse optimum (E = 167-201 against -441.8; 200 points: 1 of 6 draws;
    300 points: 0 of 8; measured 2026-12-22)."""
    full = acpd.register(case.X, case.Y, transform="rigid", tol=1e-10, max_iter=300)
    for seed in (0, 1, 2):
        r = acpd.register(case.X, case.Y, transform="rigid", tol=1e-10,
                          downsample=acpd.Downsample(300, seed=seed, refine=300))
        assert bool(r.converged)
        np.testing.assert_allclose(np.asarray(r.R), np.asarray(full.R), atol=1e-5)
        np.testing.assert_allclose(np.asarray(r.moved), np.asarray(full.moved), atol=1e-5)
        np.testing.assert_allclose(np.asarray(r.cov), np.asarray(full.cov), rtol=1e-4)


def test_refine_options(case):
    # refine without downsample has no spelling in the option objects (Downsample needs K): the
    # check is of the earlier keyword, which warns
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="refine"):
        acpd.register(case.X, case.Y, refine=5)
    for bad in (-1, 1.5, True, "3"):
        with pytest.raises(ValueError, match="refine"):
            acpd.register(case.X, case.Y, downsample=acpd.Downsample(100, refine=bad))
    # nothing was subsampled: the run already is at full resolution, refine adds nothing
    a = acpd.register(case.X, case.Y, max_iter=20)
    b = acpd.register(case.X, case.Y, max_iter=20, downsample=acpd.Downsample(400, refine=10))
    assert b.coarse_n_iter is None
    np.testing.assert_array_equal(np.asarray(a.moved), np.asarray(b.moved))


@pytest.mark.slow
def test_refine_rigid_nonrigid_and_landmarks(case):
    """The joint model refines monotonically (its scale is the all-point RMS ratio in both
    stages); landmarks keep their full-resolution indices in the second stage."""
    r = acpd.register(case.X, case.Y, transform="rigid+nonrigid", starts=("cold",),
                      downsample=acpd.Downsample(300, refine=15), max_iter=20, tol=0.0)
    h = np.asarray(r.history)[:15]
    assert np.all(np.isfinite(h)) and np.all(np.diff(h) <= 1e-9 * np.abs(h[1:]))
    assert r.params.W.shape == case.Y.shape
    # a landmark pair on model points the subsample may drop: y 7 -> its true partner x
    X = np.asarray(case.X)
    j = int(np.argmin(np.sum((X - case.X_clean[7]) ** 2, 1)))
    lm = (np.array([7]), np.array([j]))
    a = acpd.register(case.X, case.Y, downsample=acpd.Downsample(300, refine=10), max_iter=20,
                      landmarks=acpd.Landmarks(*lm, alpha=1e-6))
    assert np.linalg.norm(np.asarray(a.moved)[7] - X[j]) < 1e-2


@pytest.mark.slow
def test_refine_local_estep_equals_dense_and_grad(case):
    from aniso_cpd_jax import estep_local

    kw = dict(downsample=acpd.Downsample(150, refine=20), max_iter=30, low_rank=30)
    d = acpd.register(case.X, case.Y, estep="dense", **kw)
    seen = []
    estep_local.PROBE = lambda info: seen.append(bool(info.local))
    try:
        lo = acpd.register(case.X, case.Y, estep="local", **kw)
        jax.block_until_ready(lo.moved)
    finally:
        estep_local.PROBE = None
    assert any(seen), "the local E-step never ran locally: the comparison would prove nothing"
    np.testing.assert_allclose(np.asarray(lo.moved), np.asarray(d.moved), atol=1e-6)
    np.testing.assert_allclose(float(lo.objective), float(d.objective), rtol=1e-8)
    # the implicit gradient is the full problem's (a fixed point of all-point EM): where the
    # refined fit lands on the plain full-resolution optimum (300 of 400 points kept), its
    # gradient is that optimum's, and both match central differences along one direction of X
    X = jnp.asarray(case.X)
    V = jnp.asarray(np.random.default_rng(1).normal(size=X.shape))
    wts = jnp.asarray(np.random.default_rng(2).normal(size=case.Y.shape))
    base = dict(low_rank=30, tol=1e-12)
    ref = dict(base, downsample=acpd.Downsample(300, refine=600), max_iter=30)
    plain = dict(base, max_iter=2000, starts=("cold",))
    np.testing.assert_allclose(np.asarray(acpd.register(X, case.Y, **ref).moved),
                               np.asarray(acpd.register(X, case.Y, **plain).moved), atol=1e-5)

    def f(X, kw):
        return jnp.sum(wts * acpd.register(X, case.Y, **kw).moved)

    g_ref = float(jnp.sum(jax.grad(f)(X, ref) * V))
    g_plain = float(jnp.sum(jax.grad(f)(X, plain) * V))
    eps = 1e-5
    fd = float(central_difference(lambda X: f(X, ref), X, V, eps))
    np.testing.assert_allclose(g_ref, g_plain, rtol=1e-5)
    np.testing.assert_allclose(g_ref, fd, rtol=1e-4)
