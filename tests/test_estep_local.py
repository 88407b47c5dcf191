"""The local E-step (aniso_cpd_jax.estep_local): equal to the dense one within its reported
bound, dense fallback on overflow / a large bound, jit / vmap / grad, float32, register."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets, estep_local
from aniso_cpd_jax.estep import estep, whiten
from aniso_cpd_jax.estep_local import estep_local as local_estep
from aniso_cpd_jax.estep_local import local_capacity, resolve_estep


def _problem(M=500, N=450, d=3, seed=0, scale=0.02, n_out=0, pad_x=0, pad_y=0):
    """Model points on a random cloud, observations = a subset + N(0, Sigma) noise (anisotropic,
    rotated), n_out uniform outliers, pad_x / pad_y weight-0 points at arbitrary places."""
    rng = np.random.default_rng(seed)
    T = rng.uniform(-1, 1, (M, d))
    A = rng.standard_normal((d, d)) * scale * 0.5 + np.diag(scale * np.linspace(0.5, 2.0, d))
    Sig = A @ A.T
    X = T[rng.choice(M, N, replace=N > M)] + rng.multivariate_normal(np.zeros(d), Sig, N)
    if n_out:
        X[:n_out] = rng.uniform(-1.5, 1.5, (n_out, d))
    xw = np.ones(N)
    yw = np.ones(M)
    if pad_x:
        X = np.concatenate([X, rng.uniform(-50, 50, (pad_x, d))])
        xw = np.concatenate([xw, np.zeros(pad_x)])
    if pad_y:
        T = np.concatenate([T, rng.uniform(-50, 50, (pad_y, d))])
        yw = np.concatenate([yw, np.zeros(pad_y)])
    j = jnp.asarray
    return j(X), j(T), jnp.linalg.cholesky(j(Sig)), j(xw), j(yw)


def _check_within_bound(st, sd, bound, X, L, xw):
    """The truncated posterior's statistics against the exact ones: 0 <= nll_l - nll_d <= B;
    every column's total variation is <= 2 delta_n/(1+delta_n), summed <= 2B.  Plus the dense
    E-step's own rounding: its GEMM form loses eps |x~|^2 in every exponent."""
    Xw = whiten(X, L, jnp.sum(X * xw[:, None], 0) / jnp.sum(xw))
    z2 = float(jnp.max(jnp.where(xw[:, None] > 0, Xw * Xw, 0.0))) * X.shape[1]
    rnd = 50 * float(jnp.finfo(X.dtype).eps) * (1.0 + z2) * float(jnp.sum(xw))
    rt = 1e-9 * (1.0 + abs(float(sd.nll))) + rnd
    dnll = float(st.nll - sd.nll)
    assert -rt <= dnll <= float(bound) + rt
    slack = 2 * float(bound) + rnd
    assert float(jnp.sum(jnp.abs(st.P1 - sd.P1))) <= slack
    assert float(jnp.sum(jnp.abs(st.Pt1 - sd.Pt1))) <= slack
    assert abs(float(st.Np - sd.Np)) <= slack
    xmax = float(jnp.max(jnp.abs(X)))
    assert float(jnp.sum(jnp.abs(st.PX - sd.PX))) <= slack * xmax * X.shape[1]


# the quick d = 3 cases share one shape (padding slots included), so one compilation serves them
PAD = dict(pad_x=30, pad_y=25)
_local = jax.jit(local_estep)
_dense = jax.jit(estep)


@pytest.mark.parametrize("kw", [
    dict(w=0.0, **PAD),
    dict(w=0.2, n_out=40, seed=1, **PAD),
    dict(w=0.1, seed=2, **PAD),
    # sigma ~ 1e-4 of the extent: more than 2^31 cells of side 8 sigma, so the cells grow and
    # the ranges come from binary searches (the grid exceeds the table of cell starts)
    dict(w=0.1, seed=3, scale=1e-4, **PAD),
    pytest.param(dict(w=0.0, d=2, M=300, N=320, scale=0.01), marks=pytest.mark.slow),
    pytest.param(dict(w=0.05, d=1, M=200, N=150, scale=0.002), marks=pytest.mark.slow),
    pytest.param(dict(w=0.1, M=2000, N=1800, scale=0.01, n_out=20), marks=pytest.mark.slow),
])
def test_local_equals_dense_within_bound(kw):
    kw = dict(kw)
    w = kw.pop("w")
    X, T, L, xw, yw = _problem(**kw)
    st, info = _local(X, T, L, w, xw, yw)
    sd = _dense(X, T, L, w, xw, yw)
    assert bool(info.local)
    assert 0.0 <= float(info.bound) <= estep_local.BOUND * float(jnp.sum(xw))
    _check_within_bound(st, sd, info.bound, X, L, xw)
    # padding contributes nothing
    assert float(jnp.max(jnp.abs(jnp.where(yw > 0, 0.0, st.P1)))) == 0.0
    assert float(jnp.max(jnp.abs(jnp.where(xw > 0, 0.0, st.Pt1)))) == 0.0


def _assert_same(st, sd):
    for f in ("P1", "Pt1", "PX", "Np", "nll"):
        np.testing.assert_allclose(getattr(st, f), getattr(sd, f), rtol=1e-12, atol=1e-12)


def test_large_sigma_overflows_to_dense():
    X, T, L, xw, yw = _problem(**PAD)
    # a large Sigma puts most pairs within reach: the columns overflow the largest capacity
    st, info = _local(X, T, L * 10, 0.1, xw, yw)
    assert not bool(info.local)
    assert int(info.max_count) > local_capacity(T.shape[0], X.shape[0]) == int(info.capacity)
    assert float(info.bound) == 0.0
    _assert_same(st, _dense(X, T, L * 10, 0.1, xw, yw))


@pytest.mark.slow
def test_capacity_overflow_falls_back_to_dense():
    X, T, L, xw, yw = _problem()
    st, info = jax.jit(lambda *a: local_estep(*a, capacity=1))(X, T, L, 0.1, xw, yw)
    assert not bool(info.local) and int(info.max_count) > 1
    _assert_same(st, _dense(X, T, L, 0.1, xw, yw))


def test_isolated_point_without_outlier_term_falls_back():
    X, T, L, xw, yw = _problem(**PAD)
    X = X.at[0].set(jnp.array([5.0, 5.0, 5.0]))  # far from every model point, w = 0
    st, info = _local(X, T, L, 0.0, xw, yw)
    assert not bool(info.local)
    _assert_same(st, _dense(X, T, L, 0.0, xw, yw))
    # with an outlier term the same point is covered, its neglected mass inside the bound
    st, info = _local(X, T, L, 0.1, xw, yw)
    assert bool(info.local)
    _check_within_bound(st, _dense(X, T, L, 0.1, xw, yw), info.bound, X, L, xw)


@pytest.mark.slow
def test_uneven_density_runs_several_steps_per_block():
    """A dense clump beside a sparse cloud: the clump's blocks of queries run several chunk
    steps, the sparse ones one.  The statistics and their gradient equal the dense pass's
    within the bound, in both passes and across blocks."""
    rng = np.random.default_rng(7)
    M, N = 1400, 1300
    T = rng.uniform(-1, 1, (M, 3))
    T[:500] = rng.normal(0.0, 0.02, (500, 3))  # the clump
    X = T[rng.choice(M, N, replace=False)] + rng.normal(0.0, 0.004, (N, 3))
    L = jnp.linalg.cholesky(jnp.diag(jnp.asarray([1.0, 2.0, 1.5])) * 0.005 ** 2)
    X, T = jnp.asarray(X), jnp.asarray(T)
    xw, yw = jnp.ones(N), jnp.ones(M)
    loc = functools.partial(local_estep, capacity=6 * estep_local.STEP)  # the default: 32
    st, info = jax.jit(loc)(X, T, L, 0.1, xw, yw)
    assert bool(info.local)
    assert int(info.max_count) > 2 * estep_local.STEP  # the clump's points need 3+ steps
    sd = estep(X, T, L, 0.1, xw, yw)
    _check_within_bound(st, sd, info.bound, X, L, xw)
    gl = jax.jit(jax.grad(lambda t: _scalar(loc(X, t, L, 0.1, xw, yw)[0], X, t)))(T)
    gd = jax.grad(lambda t: _scalar(estep(X, t, L, 0.1, xw, yw), X, t))(T)
    np.testing.assert_allclose(gl, gd, rtol=1e-7, atol=1e-7 * float(jnp.max(jnp.abs(gd))))


def _scalar(st, X, T):
    return st.nll + jnp.sum(st.PX * T) + jnp.sum(st.Pt1 * X[:, 0]) + jnp.sum(st.P1 ** 2)


@pytest.mark.slow
def test_grad_matches_dense():
    X, T, L, xw, yw = _problem(M=300, N=280, scale=0.01)
    w = 0.1

    def f_loc(X, T, L, w):
        st, info = local_estep(X, T, L, w, xw, yw)
        return _scalar(st, X, T), info.local

    def f_den(X, T, L, w):
        return _scalar(estep(X, T, L, w, xw, yw), X, T)

    assert bool(jax.jit(f_loc)(X, T, L, w)[1])
    gl = jax.jit(jax.grad(lambda *a: f_loc(*a)[0], argnums=(0, 1, 2, 3)))(X, T, L, w)
    gd = jax.jit(jax.grad(f_den, argnums=(0, 1, 2, 3)))(X, T, L, w)
    for a, b in zip(gl, gd):
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-7 * float(jnp.max(jnp.abs(b))))


@pytest.mark.slow
def test_jvp_matches_dense():
    X, T, L, xw, yw = _problem(M=300, N=280, scale=0.01)
    w = 0.1

    def f_loc(X, T, L, w):
        return _scalar(local_estep(X, T, L, w, xw, yw)[0], X, T)

    def f_den(X, T, L, w):
        return _scalar(estep(X, T, L, w, xw, yw), X, T)

    v = jnp.ones_like(T)
    tl = jax.jit(lambda t: jax.jvp(lambda t: f_loc(X, t, L, w), (t,), (v,))[1])(T)
    td = jax.jit(lambda t: jax.jvp(lambda t: f_den(X, t, L, w), (t,), (v,))[1])(T)
    np.testing.assert_allclose(tl, td, rtol=1e-8)


@pytest.mark.slow
def test_vmap_batch_decides_together():
    X, T, L, xw, yw = _problem(M=300, N=280, scale=0.01)
    Xs = jnp.stack([X, X, X])
    Ts = jnp.stack([T, T + 0.001, T * 1.01])
    Ls = jnp.stack([L, L, L * 10])  # the third item needs the dense E-step

    def one(X, T, L):
        st, info = local_estep(X, T, L, 0.1, xw, yw)
        return _scalar(st, X, T), info.local

    vals, used = jax.jit(jax.vmap(one))(Xs, Ts, Ls)
    assert not bool(jnp.any(used))  # one dense item: the whole batch runs dense
    ref = jnp.stack([_scalar(estep(x, t, l, 0.1, xw, yw), x, t) for x, t, l in zip(Xs, Ts, Ls)])
    np.testing.assert_allclose(vals, ref, rtol=1e-12)
    vals, used = jax.vmap(one)(Xs[:2], Ts[:2], Ls[:2])
    assert bool(jnp.all(used))
    np.testing.assert_allclose(vals, ref[:2], rtol=1e-9)
    g = jax.grad(lambda ts: jnp.sum(jax.vmap(one)(Xs[:2], ts, Ls[:2])[0]))(Ts[:2])
    gd = jax.grad(lambda ts: sum(_scalar(estep(Xs[i], ts[i], L, 0.1, xw, yw), Xs[i], ts[i])
                                 for i in range(2)))(Ts[:2])
    np.testing.assert_allclose(g, gd, rtol=1e-7, atol=1e-7 * float(jnp.max(jnp.abs(gd))))


@pytest.mark.slow
def test_float32():
    X, T, L, xw, yw = _problem()
    c = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    st, info = jax.jit(local_estep)(c(X), c(T), c(L), c(0.1), c(xw), c(yw))
    sd = estep(X, T, L, 0.1, xw, yw)
    assert bool(info.local) and st.P1.dtype == jnp.float32
    np.testing.assert_allclose(st.P1, sd.P1, rtol=2e-4, atol=2e-5)
    np.testing.assert_allclose(st.PX, sd.PX, rtol=2e-4, atol=2e-5)
    np.testing.assert_allclose(st.nll, sd.nll, rtol=2e-5)


def test_capacity_and_modes():
    assert local_capacity(20000, 20000) == 500
    assert local_capacity(100000, 80000) == 2000
    assert local_capacity(300, 300) == 16  # at least one step
    assert local_capacity(10, 10, capacity=3) == 3
    assert resolve_estep("auto", 10000, 9000, 3) == "local"
    assert resolve_estep("auto", 5000, 20000, 3) == "dense"
    assert resolve_estep("auto", 10000, 10000, 4) == "dense"
    assert resolve_estep("local", 10, 10, 5) == "local"
    with pytest.raises(ValueError, match="estep"):
        resolve_estep("fast", 10, 10, 3)
    X = np.random.default_rng(0).standard_normal((20, 3))
    with pytest.raises(ValueError, match="estep: must be one of"):
        acpd.register(X, X, estep="sparse")


def test_register_local_equals_dense_and_history_within_bound():
    case = datasets.synthetic_case(400, stds=(0.005, 0.005, 0.03), seed=0)
    kw = dict(max_iter=60, starts=("cold",))
    log = []
    estep_local.PROBE = lambda info: log.append(info)
    try:
        rl = acpd.register(case.X, case.Y, estep="local", **kw)
        jax.block_until_ready(rl.moved)
    finally:
        estep_local.PROBE = None
    rd = acpd.register(case.X, case.Y, **kw)
    n_local = sum(bool(i.local) for i in log)
    assert n_local >= 5  # the late iterations ran locally
    assert int(rl.n_iter) == int(rd.n_iter)
    np.testing.assert_allclose(rl.moved, rd.moved, atol=1e-7)
    np.testing.assert_allclose(rl.cov, rd.cov, rtol=1e-6)
    h = np.asarray(rl.history)
    h = h[np.isfinite(h)]
    B = estep_local.BOUND * case.X.shape[0]  # the largest bound any local iteration accepts
    assert np.all(np.diff(h) <= B + 1e-10 * np.abs(h[1:]))
    assert max(float(i.bound) for i in log) <= B


@pytest.mark.slow
@pytest.mark.parametrize("kw", [
    dict(transform="rigid"),
    dict(transform="affine", w=0.1),
    dict(transform="rigid+nonrigid"),
    dict(transform="nonrigid", low_rank=50, grad=True, grad_mode="unrolled", max_iter=40),
])
def test_register_transforms_and_unrolled_grad(kw):
    kw = dict(kw)
    grad = kw.pop("grad", False)
    case = datasets.synthetic_case(400, stds=(0.005, 0.005, 0.03), seed=1)
    kw.setdefault("max_iter", 60)
    X, Y = jnp.asarray(case.X), jnp.asarray(case.Y)
    log = []
    estep_local.PROBE = lambda info: log.append(bool(info.local))
    try:
        rl = acpd.register(X, Y, estep="local", **kw)
        jax.block_until_ready(rl.moved)
    finally:
        estep_local.PROBE = None
    assert sum(log) > 0  # some iterations ran locally (4 of 62 for rigid, up to 44 of 83)
    rd = acpd.register(X, Y, **kw)
    np.testing.assert_allclose(rl.moved, rd.moved, atol=1e-6)
    np.testing.assert_allclose(rl.objective, rd.objective, rtol=1e-9)
    if grad:
        def loss(X, mode):
            return jnp.sum(acpd.register(X, Y, estep=mode, **kw).moved ** 2)

        gl = jax.grad(loss)(X, "local")
        gd = jax.grad(loss)(X, "dense")
        np.testing.assert_allclose(gl, gd, rtol=1e-6, atol=1e-6 * float(jnp.max(jnp.abs(gd))))


@pytest.mark.slow
def test_register_batch_vmap_local():
    from aniso_cpd_jax.batch import register_batch

    cases = [datasets.synthetic_case(300, stds=(0.005, 0.005, 0.03), seed=s) for s in (0, 1)]
    Xs = [c.X for c in cases]
    Ys = [c.Y for c in cases]
    kw = dict(max_iter=40, starts=("cold",), strategy="vmap")
    bl = register_batch(Xs, Ys, estep="local", **kw)
    bd = register_batch(Xs, Ys, **kw)
    np.testing.assert_allclose(bl.result.moved, bd.result.moved, atol=1e-6)
