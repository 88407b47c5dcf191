"""The Nystrom E-step (aniso_cpd_jax.estep_nystrom): accurate where it is used, the exact pass
everywhere else.

* While Sigma is large its statistics match an independent dense NumPy E-step to the accepted
  error (float64), and it reports that it was used.
* Where the landmarks cannot represent the kernel (small Sigma), or the accepted error is tiny,
  it returns the exact pass itself.
* Padded (weight-0) points change nothing; under vmap the choice is made for the whole batch.
* register with it: the same objective to 1e-6 relative and the same moved points as without it,
  in float64 and float32; gradients agree.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax import estep_nystrom as en
from aniso_cpd_jax.estep import estep
from aniso_cpd_jax.estep_nystrom import estep_nystrom, landmarks_fps

jax.config.update("jax_enable_x64", True)


def numpy_estep(X, T, Sigma, w):
    """Dense E-step in NumPy (log-sum-exp over the model points, outlier term included)."""
    M, d = T.shape
    N = X.shape[0]
    Si = np.linalg.inv(Sigma)
    D = X[None, :, :] - T[:, None, :]
    q = np.einsum("mni,ij,mnj->mn", D, Si, D)
    logdet = np.linalg.slogdet(Sigma)[1]
    logk = -0.5 * q - 0.5 * d * np.log(2 * np.pi) - 0.5 * logdet + np.log((1 - w) / M)
    lo = np.log(w / N) if w > 0 else -np.inf
    mx = np.maximum(logk.max(0), lo)
    den = np.exp(logk - mx).sum(0) + np.exp(lo - mx)
    P = np.exp(logk - mx) / den
    return dict(P1=P.sum(1), Pt1=P.sum(0), PX=P @ X, nll=-np.sum(mx + np.log(den)))


@pytest.fixture(scope="module")
def case():
    c = datasets.synthetic_case(1500, seed=1)
    X, Y = np.asarray(c.X, float), np.asarray(c.Y, float)
    mu, s = X.mean(0), np.sqrt(((X - X.mean(0)) ** 2).sum(1).mean())
    return (X - mu) / s, (Y - mu) / s


def _run(X, Y, Sigma, w, **kw):
    L = jnp.linalg.cholesky(jnp.asarray(Sigma))
    ones = lambda n: jnp.ones(n)  # noqa: E731
    f = jax.jit(lambda X, Y, L, w: estep_nystrom(X, Y, L, w, ones(len(X)), ones(len(Y)), **kw))
    return f(jnp.asarray(X), jnp.asarray(Y), L, jnp.asarray(w))


@pytest.mark.parametrize("w", [0.0, 0.1])
def test_large_sigma_matches_a_dense_numpy_estep(case, w):
    X, Y = case
    Sigma = np.diag([1.0, 0.8, 0.7]) ** 2
    st, info = _run(X, Y, Sigma, w, rank=256)
    assert bool(info.used) and float(info.error) <= 1e-7
    ref = numpy_estep(X, Y, Sigma, w)
    # the accepted error is 1e-7 per point in log den: relative errors of that order
    np.testing.assert_allclose(st.P1, ref["P1"], rtol=1e-6)
    np.testing.assert_allclose(st.Pt1, ref["Pt1"], rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(st.PX, ref["PX"], rtol=1e-6, atol=1e-9)
    assert abs(float(st.nll) - ref["nll"]) <= 1e-7 * len(X)


def test_small_sigma_is_the_exact_pass(case):
    X, Y = case
    Sigma = np.diag([0.02, 0.03, 0.05]) ** 2
    st, info = _run(X, Y, Sigma, 0.1, rank=256)
    assert not bool(info.used) and float(info.cover) > 0.4
    L = jnp.linalg.cholesky(jnp.asarray(Sigma))
    ex = jax.jit(estep)(jnp.asarray(X), jnp.asarray(Y), L, 0.1, jnp.ones(len(X)), jnp.ones(len(Y)))
    for a, b in zip(st[:5], ex[:5]):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_tiny_bound_forces_the_exact_pass(case):
    X, Y = case
    Sigma = np.diag([1.0, 0.8, 0.7]) ** 2
    st, info = _run(X, Y, Sigma, 0.0, rank=64, bound=1e-30)
    assert not bool(info.used)  # rank 64 is accurate to ~1e-4 here, far above 64 ulps
    ref = numpy_estep(X, Y, Sigma, 0.0)
    np.testing.assert_allclose(st.P1, ref["P1"], rtol=1e-10)


def test_weight_zero_points_change_nothing(case):
    X, Y = case
    Sigma = np.diag([1.0, 0.8, 0.7]) ** 2
    L = jnp.linalg.cholesky(jnp.asarray(Sigma))
    st, info = _run(X, Y, Sigma, 0.1, rank=256)
    rng = np.random.default_rng(0)
    Xp = np.concatenate([X, rng.normal(size=(37, 3)) * 5])
    Yp = np.concatenate([Y, rng.normal(size=(21, 3)) * 5])
    xw = np.r_[np.ones(len(X)), np.zeros(37)]
    yw = np.r_[np.ones(len(Y)), np.zeros(21)]
    sp, ip = jax.jit(lambda *a: estep_nystrom(*a, rank=256))(
        jnp.asarray(Xp), jnp.asarray(Yp), L, 0.1, jnp.asarray(xw), jnp.asarray(yw))
    assert bool(ip.used)
    # other landmarks (the strided subset differs), the same statistics to the accepted error
    np.testing.assert_allclose(sp.P1[:len(Y)], st.P1, rtol=1e-6)
    np.testing.assert_allclose(sp.Pt1[:len(X)], st.Pt1, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(sp.nll, st.nll, rtol=1e-9)
    np.testing.assert_array_equal(np.asarray(sp.P1[len(Y):]), 0.0)


def test_vmap_decides_for_the_batch(case):
    X, Y = case
    Ls = jnp.stack([jnp.diag(jnp.array([1.0, 0.8, 0.7])), jnp.diag(jnp.array([0.02, 0.03, 0.05]))])
    f = jax.vmap(lambda L: estep_nystrom(jnp.asarray(X), jnp.asarray(Y), L, 0.1,
                                         jnp.ones(len(X)), jnp.ones(len(Y)), rank=256))
    st, info = jax.jit(f)(Ls)
    assert not np.any(np.asarray(info.used))  # one member cannot: the batch takes the exact pass
    for k in range(2):
        ref = numpy_estep(X, Y, np.asarray(Ls[k] @ Ls[k].T), 0.1)
        np.testing.assert_allclose(st.P1[k], ref["P1"], rtol=1e-10)


def test_farthest_point_sampling_covers_and_skips_invalid():
    rng = np.random.default_rng(3)
    P = jnp.asarray(rng.uniform(size=(400, 2)))
    valid = jnp.asarray(np.arange(400) < 300)
    idx, cover = landmarks_fps(P, valid, 40)
    idx = np.asarray(idx)
    assert np.all(idx < 300) and len(set(idx.tolist())) == 40
    D = np.sqrt(((np.asarray(P)[:300, None] - np.asarray(P)[idx][None]) ** 2).sum(-1)).min(1)
    np.testing.assert_allclose(float(cover), D.max(), rtol=1e-12)


@pytest.mark.slow
def test_register_history_matches_without_it():
    """25 iterations (tol = 0: a fixed count) from the same start: the approximation is used in
    the first iterations and then no more, and the objective of every iteration is within 1e-6
    relative of the run without it (the accepted error is 1e-7 nats per point)."""
    c = datasets.synthetic_case(1200, stds=(0.01, 0.01, 0.05), seed=2)
    X, Y = np.asarray(c.X, float), np.asarray(c.Y, float)
    kw = dict(max_iter=25, tol=0.0, starts=("cold",))
    seen = []
    jax.clear_caches()  # the probe is read when the program is traced
    en.PROBE = lambda info: seen.append(bool(info.used))
    try:
        a = acpd.register(X, Y, estep=acpd.EStep(kind="dense", nystrom=256), **kw)
    finally:
        en.PROBE = None
        jax.clear_caches()
    # used while Sigma is large (the first iterations), then the exact pass
    assert seen[0] and any(seen) and not all(seen)
    assert seen == sorted(seen, reverse=True)
    b = acpd.register(X, Y, estep=acpd.EStep(kind="dense", nystrom=0), **kw)
    ha, hb = np.asarray(a.history)[:25], np.asarray(b.history)[:25]
    assert np.all(np.isfinite(ha))
    np.testing.assert_allclose(ha, hb, rtol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_register_converges_as_without_it(dtype):
    """Run to convergence in each dtype: both converge, to the same accuracy (5 %; the two
    runs differ by rounding-sized amounts early on, which EM's slow final phase can grow)."""
    c = datasets.synthetic_case(500, stds=(0.01, 0.01, 0.05), seed=2)
    X, Y = np.asarray(c.X, dtype), np.asarray(c.Y, dtype)
    kw = dict(max_iter=500, starts=("cold",))
    a = acpd.register(X, Y, estep=acpd.EStep(kind="dense", nystrom=128), **kw)
    b = acpd.register(X, Y, estep=acpd.EStep(kind="dense", nystrom=0), **kw)
    assert int(a.status) == int(b.status) == 0
    rms = lambda r: float(np.sqrt(np.mean(np.sum((np.asarray(r.moved) - c.X_clean) ** 2, 1))))  # noqa: E731
    assert 0.95 < rms(a) / rms(b) < 1.05
    assert abs(float(a.objective) / float(b.objective) - 1) < (1e-3 if dtype == "float32" else 1e-5)


@pytest.mark.slow
def test_gradient_agrees():
    c = datasets.synthetic_case(300, seed=4)
    X, Y = jnp.asarray(c.X, float), jnp.asarray(c.Y, float)

    def loss(Yv, ny):
        r = acpd.register(X, Yv, max_iter=40, starts=("cold",),
                          estep=acpd.EStep(kind="dense", nystrom=ny))
        return jnp.mean((r.moved - X) ** 2)

    ga = jax.grad(lambda y: loss(y, 128))(Y)
    gb = jax.grad(lambda y: loss(y, 0))(Y)
    assert np.all(np.isfinite(ga))
    np.testing.assert_allclose(ga, gb, rtol=1e-4, atol=1e-8 * float(jnp.max(jnp.abs(gb))))


@pytest.mark.parametrize("bad", [1, -1, 2.5, "many", True])
def test_option_is_checked(bad):
    with pytest.raises(ValueError, match="nystrom"):
        acpd.EStep(nystrom=bad)


def test_default_rank():
    from aniso_cpd_jax.estep_local import resolve_nystrom

    assert resolve_nystrom(None, "local", 20000, 16000) == en.DEFAULT_RANK == 512
    assert resolve_nystrom(None, "local", 10000, 10000) == 0  # not faster than the dense pass
    assert resolve_nystrom(None, "dense", 20000, 20000) == 0  # "dense" means exact
    assert resolve_nystrom(64, "dense", 10, 10) == 64  # explicit: as given
    assert resolve_nystrom(0, "local", 20000, 20000) == 0
