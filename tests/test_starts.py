"""Several starts chosen by the objective (``register(starts=...)``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import grad_and_fd, rmse

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets


@pytest.fixture(scope="module")
def trap():
    """A generated 2-D case under anisotropic noise where the cold start falls into a far worse
    optimum (measured: RMSE 0.0400 against 0.0136 for the isotropic start and 0.0256 for CPD)."""
    return datasets.synthetic_case(90, stds=(0.003, 0.04), seed=2, shape="fish", amplitude=0.15)


@pytest.fixture(scope="module")
def small():
    return datasets.synthetic_case(60, stds=(0.01, 0.01, 0.05), seed=3)


def test_cold_trap_is_rescued(trap):
    cold = acpd.register(trap.X, trap.Y, starts=("cold",))
    res = acpd.register(trap.X, trap.Y)  # default starts
    cpd = acpd.register(trap.X, trap.Y, noise="isotropic")
    assert res.starts == ("cold", "isotropic")
    assert res.start_name == "isotropic"
    e_cold, e_def, e_cpd = (rmse(r.moved, trap.X_clean) for r in (cold, res, cpd))
    # measured ratios (the same with XLA's optimisations on or off, to 1e-11): cold / default
    # 2.945, cold / CPD 1.561, default / CPD 0.530; bounds 5 % inside them
    assert e_cold > 2.8 * e_def and e_cold > 1.48 * e_cpd  # the trap is real
    assert e_def <= 0.56 * e_cpd
    assert not bool(res.isotropic_fallback)
    # the chosen start has the lowest objective, and the result is that start's
    objs = np.asarray(res.start_objectives)
    assert float(res.objective) <= objs.min() + 1e-9 * abs(objs.min())
    assert float(res.objective) == pytest.approx(objs[int(res.start)], rel=1e-12)
    assert objs[0] == pytest.approx(float(cold.objective), rel=1e-12)
    assert int(res.start_iters[0]) == int(cold.n_iter)


def test_single_cold_start_is_the_plain_engine(small):
    """starts=("cold",) is the single-start run: the plain EM loop with no warm-up machinery,
    the same as Starts(warm_iters=0), and the cold entry of a multi-start run."""
    from aniso_cpd_jax import em, noise
    from aniso_cpd_jax.api import _normalize_frame
    from aniso_cpd_jax.transforms import make_transform

    X, Y = jnp.asarray(small.X), jnp.asarray(small.Y)
    r1 = acpd.register(X, Y, starts=("cold",))
    r0 = acpd.register(X, Y, starts=acpd.Starts(warm_iters=0))
    both = acpd.register(X, Y, starts=("cold", "isotropic"))
    assert r1.starts == ("cold",) and r0.starts == ("cold",)
    np.testing.assert_array_equal(np.asarray(r1.moved), np.asarray(r0.moved))
    assert float(both.start_objectives[0]) == float(r1.objective)
    # the engine directly, in the normalised frame
    ones_x, ones_y = jnp.ones(X.shape[0]), jnp.ones(Y.shape[0])
    f = _normalize_frame(X, Y, ones_x, ones_y, True)
    Xn, Yn = (X - f.x_mean) / f.x_scale, (Y - f.y_mean) / f.y_scale
    hyper = {"beta": 2.0, "lam": 2.0, "w": 0.0, "tol": 1e-5, "scale_ratio": f.y_scale / f.x_scale}
    out = em.run_em(Xn, Yn, ones_x, ones_y, make_transform("nonrigid"), noise.Anisotropic(), hyper,
                    max_iter=150)
    np.testing.assert_allclose(np.asarray(r1.moved), np.asarray(out.T * f.x_scale + f.x_mean),
                               rtol=0, atol=1e-12)
    assert int(r1.n_iter) == int(out.n_iter)


def test_defaults_per_model(small):
    from aniso_cpd_jax.options import _plan
    from aniso_cpd_jax.transforms import transform_class

    def resolve(transform, noise, starts=None, warm_iters=None, max_iter=40):
        p = _plan(acpd.Starts(names=starts, warm_iters=warm_iters), transform_class(transform),
                  noise, max_iter, 3)
        return p.names, p.warm_limits, p.warm_iters  # the cap: the largest start limit

    assert resolve("nonrigid", "anisotropic") == (("cold", "isotropic"), (0, 20), 20)
    assert resolve("nonrigid", "diagonal", warm_iters=7) == (("cold", "isotropic"), (0, 7), 7)
    assert resolve("affine", "anisotropic") == (("isotropic",), (20,), 20)
    assert resolve("rigid", "anisotropic") == (("isotropic",), (20,), 20)
    assert resolve("rigid", "anisotropic", warm_iters=0) == (("cold",), (0,), 0)
    assert resolve("nonrigid", "isotropic") == (("cold",), (0,), 0)
    r = acpd.register(small.X, small.Y, noise="isotropic", starts=("isotropic", "cold"),
                      max_iter=20)
    # isotropic noise: every schedule is the same run, so only one runs
    assert r.starts == ("isotropic",) and r.start_objectives.shape == (1,)


def test_map_and_vmap_of_starts_agree(trap):
    a = acpd.register(trap.X, trap.Y, starts=acpd.Starts(strategy="map"))
    b = acpd.register(trap.X, trap.Y, starts=acpd.Starts(strategy="vmap"))
    np.testing.assert_allclose(np.asarray(a.moved), np.asarray(b.moved), atol=1e-11)
    np.testing.assert_array_equal(np.asarray(a.start_iters), np.asarray(b.start_iters))
    assert int(a.start) == int(b.start)


def test_history_is_the_chosen_starts(trap):
    res = acpd.register(trap.X, trap.Y)
    h = np.asarray(res.history)
    n = int(res.n_iter)
    assert np.all(np.isfinite(h[:n])) and np.all(np.isnan(h[n:]))
    assert np.all(np.diff(h[:n]) <= 1e-9 * np.abs(h[1:n]))  # monotone, also across the switch
    assert float(res.objective) <= h[n - 1] + 1e-9 * abs(h[n - 1])


@pytest.mark.slow
def test_vmap_equals_loop_and_register_batch(trap, small):
    """Batches of multi-start registrations: vmap, and register_batch's two strategies, equal a
    loop over register (the trap item picks the isotropic start, the others the cold one)."""
    cases = [datasets.synthetic_case(90, stds=(0.003, 0.04), seed=s, shape="fish", amplitude=0.15)
             for s in (2, 0, 1)]
    Xs = jnp.stack([jnp.asarray(c.X) for c in cases])
    Ys = jnp.stack([jnp.asarray(c.Y) for c in cases])
    loop = [acpd.register(c.X, c.Y) for c in cases]
    vm = jax.vmap(lambda X, Y: acpd.register(X, Y))(Xs, Ys)
    names = {loop[i].start_name for i in range(3)}
    assert names == {"cold", "isotropic"}  # both branches are exercised
    for strategy in ("vmap", "map"):
        br = acpd.register_batch([c.X for c in cases], [c.Y for c in cases], strategy=strategy)
        for i in range(3):
            np.testing.assert_allclose(np.asarray(br[i].moved), np.asarray(loop[i].moved),
                                       atol=1e-10)
            assert int(br[i].start) == int(loop[i].start)
    for i in range(3):
        np.testing.assert_allclose(np.asarray(vm.moved[i]), np.asarray(loop[i].moved), atol=1e-10)
        np.testing.assert_allclose(np.asarray(vm.start_objectives[i]),
                                   np.asarray(loop[i].start_objectives), rtol=1e-11)
        assert int(vm.start[i]) == int(loop[i].start)


def test_compiles_once_for_both_starts(small):
    f = jax.jit(lambda X, Y, beta: acpd.register(X, Y, beta=beta).moved)
    X, Y = jnp.asarray(small.X), jnp.asarray(small.Y)
    f(X, Y, 2.0)
    f(X + 0.01, Y, 1.5)
    assert f._cache_size() == 1


@pytest.mark.slow
@pytest.mark.parametrize("grad_mode", ["implicit", "unrolled"])
def test_gradient_through_the_chosen_start_matches_fd(trap, grad_mode):
    """The gradient is the chosen start's (the selection is piecewise constant): central finite
    differences of the default two-start registration along a random direction.  tol = 0: the
    implicit gradient needs the fixed point to machine precision (300 iterations), the unrolled
    one is the gradient of exactly max_iter iterations."""
    X, Y = jnp.asarray(trap.X), jnp.asarray(trap.Y)
    c = jax.random.normal(jax.random.PRNGKey(1), Y.shape)
    kw = dict(tol=0.0, max_iter=300 if grad_mode == "implicit" else 40, w=0.05,
              grad_mode=grad_mode)

    def loss(Yv):
        return jnp.sum(acpd.register(X, Yv, **kw).moved * c)

    r = acpd.register(X, Y, **kw)
    assert r.start_name == "isotropic"
    ad, fd = grad_and_fd(loss, Y, 0)
    assert ad == pytest.approx(fd, rel=1e-5)


def test_float32_and_weights(trap):
    X32, Y32 = np.asarray(trap.X, np.float32), np.asarray(trap.Y, np.float32)
    r = acpd.register(X32, Y32)
    assert r.moved.dtype == jnp.float32 and r.start_objectives.dtype == jnp.float32
    assert r.start_name == "isotropic" and np.all(np.isfinite(np.asarray(r.moved)))
    # weight-0 padding rows change nothing, also the choice of start
    Xp = np.vstack([trap.X, trap.X[:7] + 0.3])
    wx = np.r_[np.ones(len(trap.X)), np.zeros(7)]
    a = acpd.register(trap.X, trap.Y)
    b = acpd.register(Xp, trap.Y, x_weights=wx)
    assert int(a.start) == int(b.start)
    np.testing.assert_allclose(np.asarray(a.moved), np.asarray(b.moved), atol=1e-11)


def test_low_rank_with_starts(trap):
    r = acpd.register(trap.X, trap.Y, low_rank=30)
    objs = np.asarray(r.start_objectives)
    assert r.start_objectives.shape == (2,) and float(r.objective) == pytest.approx(objs.min(), rel=1e-12)


def test_starts_validation(small):
    X, Y = small.X, small.Y
    for bad, msg in [(("warm",), "unknown start"), ((), "at least one"),
                     (("cold", "cold"), "duplicate"), (3, "start names from")]:
        with pytest.raises(ValueError, match=msg):
            acpd.register(X, Y, starts=bad)
    with pytest.raises(ValueError, match="warm_iters"):
        acpd.register(X, Y, starts=acpd.Starts(names=("isotropic",), warm_iters=0))
    with pytest.raises(ValueError, match="strategy"):
        acpd.register(X, Y, starts=acpd.Starts(strategy="pmap"))
    assert acpd.register(X, Y, starts="cold", max_iter=5).starts == ("cold",)


def test_select_start_rule():
    """Lowest objective wins; ties within max(tol, 1000 eps)|E| go to the earlier start;
    non-finite objectives never win."""
    from aniso_cpd_jax.em import select_start

    sel = lambda objs, tol=0.0: int(select_start(jnp.asarray(objs, jnp.float64), tol))  # noqa: E731
    assert sel([-10.0, -12.0]) == 1
    assert sel([-12.0, -10.0]) == 0
    assert sel([-12.0, -12.0 * (1 + 1e-14)]) == 0  # a rounding-level tie: the first
    assert sel([-12.0, -12.0 * (1 + 1e-9)]) == 1
    assert sel([-12.0, -12.0 * (1 + 1e-9)], tol=1e-5) == 0  # below the stopping tolerance
    assert sel([np.nan, -1.0]) == 1 and sel([np.inf, np.nan]) == 0


def test_warm_up_ends_at_its_own_tolerance_when_tol_is_zero(small):
    """With tol = 0 the isotropic phase still ends once its relative change of E is <= 1e-5
    (WARM_TOL), long before its cap; the loop then runs the anisotropic model."""
    from aniso_cpd_jax import em, noise
    from aniso_cpd_jax.transforms import make_transform

    X, Y = jnp.asarray(small.X), jnp.asarray(small.Y)
    one_x, one_y = jnp.ones(X.shape[0]), jnp.ones(Y.shape[0])
    hyper = {"beta": 2.0, "lam": 2.0, "w": 0.0, "tol": 0.0, "scale_ratio": 1.0}
    prob = em.make_problem(X, Y, one_x, one_y, make_transform("nonrigid"), noise.Anisotropic(),
                           hyper, warm_iters=200)
    step = jax.jit(lambda s: em.em_step(prob, s))
    s = em.init_state(prob, prob.theta0(), 300, warm_limit=200)
    assert bool(s.warm)
    while bool(s.warm) and int(s.it) < 200:
        s = step(s)
    k = int(s.it)
    assert 3 < k < 100, k
    h = np.asarray(s.history)
    assert abs(h[k - 1] - h[k - 2]) <= 1e-5 * abs(h[k - 1])  # the warm phase's own test
    assert abs(h[k - 2] - h[k - 3]) > 1e-5 * abs(h[k - 2])
    ev = np.linalg.eigvalsh(np.asarray(s.Sigma))
    assert ev[-1] / ev[0] > 1.5  # the switching iteration's M-step was anisotropic


@pytest.fixture(scope="module")
def iso_case():
    """Isotropic noise: the full Sigma has nothing real to fit."""
    return datasets.synthetic_case(120, stds=(0.03, 0.03, 0.03), seed=4)


@pytest.mark.slow
def test_bic_falls_back_to_cpd_under_isotropic_noise(iso_case, small):
    X, Y = iso_case.X, iso_case.Y
    res = acpd.register(X, Y)
    cpd = acpd.register(X, Y, noise="isotropic")
    assert bool(res.isotropic_fallback) and res.start_name == "isotropic"
    # the fit is CPD's (its warm-up converged at relative change 1e-5) and Sigma is isotropic
    assert rmse(res.moved, cpd.moved) < 1e-3 * rmse(cpd.moved, iso_case.X_clean) + 1e-6
    ev = np.linalg.eigvalsh(np.asarray(res.cov))
    assert ev[-1] / ev[0] == pytest.approx(1.0, abs=1e-12)
    assert float(res.objective) == pytest.approx(float(res.fallback_objective), rel=1e-12)
    # why: the anisotropic starts lower E by less than the BIC price of 5 parameters
    n = X.shape[0]
    gain = float(res.fallback_objective) - float(np.min(np.asarray(res.start_objectives)))
    assert 0 <= gain < 2.5 * np.log(n)
    h = np.asarray(res.history)
    assert np.all(np.isnan(h[int(res.n_iter):])) and np.all(np.isfinite(h[:int(res.n_iter)]))
    # select="objective" keeps the anisotropic fit; anisotropic noise never falls back
    obj = acpd.register(X, Y, starts=acpd.Starts(select="objective"))
    assert not bool(obj.isotropic_fallback)
    assert float(obj.objective) == pytest.approx(float(np.min(np.asarray(res.start_objectives))),
                                                 rel=1e-12)
    assert not bool(acpd.register(small.X, small.Y).isotropic_fallback)
    with pytest.raises(ValueError, match="select"):
        acpd.register(X, Y, starts=acpd.Starts(select="aic"))


@pytest.mark.slow
@pytest.mark.parametrize("grad_mode", ["implicit", "unrolled"])
def test_gradient_through_the_isotropic_fallback_matches_fd(iso_case, grad_mode):
    """At the fallback the implicit derivative is that of the isotropic EM map's fixed point."""
    X, Y = jnp.asarray(iso_case.X), jnp.asarray(iso_case.Y)
    c = jax.random.normal(jax.random.PRNGKey(2), Y.shape)
    kw = dict(w=0.05, grad_mode=grad_mode,
              **(dict(tol=1e-12, max_iter=400, starts=acpd.Starts(warm_iters=300))
                 if grad_mode == "implicit" else dict(tol=1e-5, max_iter=60)))

    def loss(Xv):
        return jnp.sum(acpd.register(Xv, Y, **kw).moved * c)

    assert bool(acpd.register(X, Y, **kw).isotropic_fallback)
    ad, fd = grad_and_fd(loss, X, 3)
    assert ad == pytest.approx(fd, rel=2e-4)
