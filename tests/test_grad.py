"""Gradients through register: implicit (default) and unrolled, against central finite differences.

Float64, small 2-D problem; finite differences along random directions.  Every check of one mode
reuses one jitted value-and-grad (compilation dominates the runtime).  The single cold start is
pinned here (the gradient machinery is the subject); tests/test_starts.py differentiates through
the default multi-start registration.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets, diff

H = 1e-5


@pytest.fixture(scope="module")
def problem():
    c = datasets.synthetic_case(50, stds=(0.02, 0.06), seed=3, shape="fish", amplitude=0.08)
    rng = np.random.default_rng(0)
    X, Y = jnp.asarray(c.X), jnp.asarray(c.Y)
    V = jnp.asarray(rng.standard_normal(Y.shape))
    C = jnp.asarray(rng.standard_normal((2, 2)))
    dirs = dict(X=jnp.asarray(rng.standard_normal(X.shape)), Y=jnp.asarray(rng.standard_normal(Y.shape)))
    return X, Y, V, C, dirs


TRACES = {"n": 0}


def make_loss(V, C, **opts):
    def loss(X, Y, beta, lam):
        TRACES["n"] += 1
        r = acpd.register(X, Y, beta=beta, lam=lam, w=0.1, starts=("cold",), **opts)
        return jnp.sum(r.moved * V) + 10.0 * jnp.sum(r.cov * C) + 1e-3 * r.objective

    return loss


def fd_check(vg, X, Y, dirs, beta=1.5, lam=1.0):
    """Directional derivatives: (autodiff, central FD) for X, Y, beta, lam."""
    _, (gX, gY, gb, gl) = vg(X, Y, beta, lam)
    f = lambda *a: float(vg(*a)[0])  # noqa: E731
    out = {}
    out["X"] = (float(jnp.vdot(gX, dirs["X"])),
                (f(X + H * dirs["X"], Y, beta, lam) - f(X - H * dirs["X"], Y, beta, lam)) / (2 * H))
    out["Y"] = (float(jnp.vdot(gY, dirs["Y"])),
                (f(X, Y + H * dirs["Y"], beta, lam) - f(X, Y - H * dirs["Y"], beta, lam)) / (2 * H))
    out["beta"] = (float(gb), (f(X, Y, beta + H, lam) - f(X, Y, beta - H, lam)) / (2 * H))
    out["lam"] = (float(gl), (f(X, Y, beta, lam + H) - f(X, Y, beta, lam - H)) / (2 * H))
    return out


def rel(a, b):
    return abs(a - b) / max(abs(b), 1e-12)


@pytest.fixture(scope="module")
def implicit(problem):
    X, Y, V, C, dirs = problem
    loss = make_loss(V, C, tol=0.0, max_iter=80)  # tol=0: run to the fixed point (machine precision)
    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3)))
    return loss, vg


@pytest.mark.slow
def test_implicit_matches_finite_differences(problem, implicit):
    X, Y, V, C, dirs = problem
    loss, vg = implicit
    res = acpd.register(X, Y, beta=1.5, lam=1.0, w=0.1, tol=0.0, max_iter=80)
    assert np.isfinite(res.objective)
    for name, (ad, fd) in fd_check(vg, X, Y, dirs).items():
        assert rel(ad, fd) < 1e-5, (name, ad, fd)


def test_jit_grad_compiles_once(problem, implicit):
    X, Y, V, C, dirs = problem
    loss, vg = implicit
    vg(X, Y, 1.5, 1.0)
    n = TRACES["n"]
    for k in range(3):  # new data, same shapes: no retrace
        vg(X + 0.01 * k * dirs["X"], Y, 1.5 + 0.1 * k, 1.0)
    assert TRACES["n"] == n
    assert vg._cache_size() == 1


@pytest.mark.slow
def test_forward_mode_equals_reverse(problem, implicit):
    X, Y, V, C, dirs = problem
    loss, vg = implicit
    _, (gX, gY, gb, gl) = vg(X, Y, 1.5, 1.0)
    f = jax.jit(lambda X, Y, b, l: loss(X, Y, b, l))
    _, tan = jax.jvp(f, (X, Y, 1.5, 1.0), (dirs["X"], dirs["Y"], 1.0, -0.5))
    want = jnp.vdot(gX, dirs["X"]) + jnp.vdot(gY, dirs["Y"]) + gb - 0.5 * gl
    assert rel(float(tan), float(want)) < 2e-6  # two GMRES solves (tangent, adjoint) at tol 1e-8


@pytest.mark.slow
def test_vjp_rule_equals_default(problem, implicit):
    X, Y, V, C, dirs = problem
    _, vg = implicit
    loss = make_loss(V, C, tol=0.0, max_iter=80, grad_mode=diff.Implicit(rule="vjp"))
    g1 = vg(X, Y, 1.5, 1.0)[1]
    g2 = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(X, Y, 1.5, 1.0)
    for a, b in zip(g1, g2):  # the same formula; two GMRES solves at relative tol 1e-8
        assert float(jnp.linalg.norm(a - b) / jnp.linalg.norm(a)) < 1e-5


@pytest.mark.slow
def test_unrolled_K_steps_and_agreement(problem, implicit):
    """K-step unrolled gradient matches FD of exactly K iterations, and approaches the implicit
    gradient as K grows.  One compilation: the scan has 120 steps; ``tol`` (traced) freezes the
    iteration after K steps: a huge tol gives K = 2, tol = 1e-9 about 30, tol = 0 all 120."""
    X, Y, V, C, dirs = problem
    _, vg_imp = implicit
    g_imp = vg_imp(X, Y, 1.5, 1.0)[1]

    def loss(X, Y, beta, lam, tol):
        r = acpd.register(X, Y, beta=beta, lam=lam, w=0.1, tol=tol, max_iter=120, grad_mode="unrolled",
                          starts=("cold",))
        return jnp.sum(r.moved * V) + 10.0 * jnp.sum(r.cov * C) + 1e-3 * r.objective, r.n_iter

    vg_t = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3), has_aux=True))
    errs = []
    for tol in (1e30, 1e-9, 0.0):
        (_, K), g = vg_t(X, Y, 1.5, 1.0, tol)
        K = int(K)
        if tol == 1e30:
            assert K == 2
            vg = lambda *a: (vg_t(*a, tol)[0][0], vg_t(*a, tol)[1])  # noqa: E731
            # measured at H = 1e-5: 2.0e-9 (X), 2.5e-10 (Y), 7.8e-9 (beta), 6.7e-10 (lam); with
            # XLA's optimisations on 1.8e-9, 2.4e-10, 1.1e-9, 1.1e-9 (docs/benchmarks.md: 1.5e-9,
            # 2.5e-10, 3.3e-9, 2.4e-10); truncation (X) and rounding (beta) limited.  Bound
            # 5e-8, ~6x above the largest
            for name, (ad, fd) in fd_check(vg, X, Y, dirs).items():
                assert rel(ad, fd) < 5e-8, (K, name, ad, fd)
        errs.append((K, max(float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b)) for a, b in zip(g, g_imp))))
    (K0, e0), (K1, e1), (K2, e2) = errs
    assert K0 < K1 < K2 == 120
    assert e0 > 1e-2 and e0 > e1 > e2  # unrolled -> implicit as K grows
    # measured 3.0e-7 at K = 120 (GMRES's relative tol is 1e-8); bound 3e-6, 10x above it
    assert e2 < 3e-6, errs


def test_bad_grad_mode():
    with pytest.raises(ValueError, match="grad_mode"):
        acpd.register(np.zeros((5, 2)) + np.arange(5)[:, None], np.ones((4, 2)) + np.arange(4)[:, None],
                      grad_mode="adjoint")


@pytest.mark.slow
def test_second_order_raises_clearly(problem):
    """Second-order derivatives are not supported: a clear error, not a NaN or a wrong number
    (both of which jax.hessian returned before, through custom_root / the unrolled scan)."""
    X, Y, *_ = problem
    for mode in ("implicit", "unrolled"):
        f = lambda b: jnp.sum(acpd.register(X, Y, beta=b, max_iter=5, tol=0.0,  # noqa: E731
                                            grad_mode=mode).moved ** 2)
        with pytest.raises(NotImplementedError, match="not differentiable"):
            jax.hessian(f)(1.5)


@pytest.mark.parametrize("rule", ["jvp", pytest.param("vjp", marks=pytest.mark.slow)])
def test_grad_through_the_result_statistics(problem, rule):
    """The objective and the posterior sums come from the loop's last E-step and carry the
    E-step's derivative at the solution (jvp rule: its JVP; vjp rule: its VJP added to the
    adjoint's right side): d/dX of objective + a weighted P1 + |moved|^2 against central
    finite differences, and the two rules against each other."""
    X, Y, _, _, dirs = problem
    wts = jnp.linspace(0.0, 1.0, Y.shape[0])

    def loss(Xv, mode):
        # tol=0: run to the fixed point (machine precision), as the other checks here
        r = acpd.register(Xv, Y, grad_mode=mode, tol=0.0, max_iter=80, w=0.1, starts=("cold",))
        return r.objective + jnp.sum(r.P1 * wts) + jnp.sum(r.moved ** 2)

    g = jax.jit(jax.grad(lambda Xv: loss(Xv, diff.Implicit(rule=rule))))(X)
    v = dirs["X"]
    f = jax.jit(lambda Xv: loss(Xv, "implicit"))
    fd = central_difference(f, X, v, H)
    assert rel(float(jnp.vdot(g, v)), float(fd)) < 1e-5
    if rule == "vjp":
        g_jvp = jax.jit(jax.grad(lambda Xv: loss(Xv, diff.Implicit(rule="jvp"))))(X)
        assert float(jnp.max(jnp.abs(g - g_jvp))) <= 1e-7 * float(jnp.max(jnp.abs(g_jvp)))
