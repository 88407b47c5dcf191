"""Gradients through ``register`` against central finite differences, for every transform
(non-rigid, rigid with and without scale, affine, rigid+nonrigid) in both gradient modes, and
with per-point covariances, landmarks and downsampling.

float64; a small 2-D case run to its fixed point (``tol=0``), one jitted value-and-grad per
configuration, directional derivatives along random directions in X and Y and the derivative in
w (every transform has w; beta and lam only the kernel models, checked in tests/test_grad.py).
The implicit rule differentiates the fixed point, the unrolled mode exactly the iterations run;
both are checked against differences of the loss, and against each other (tighter: the
differences are limited by the loss's smoothness, see ``BOUND``).  One quick representative per
transform for non-rigid and rigid (affine and rigid+nonrigid share their machinery and are
checked by the slow set, with every other combination).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets

H = 1e-4
#: relative bound of the finite-difference checks: the loop stops where E stops changing in
#: float64, where the iterate is still ~sqrt(eps) from the fixed point (EM converges linearly),
#: so the loss is smooth only to ~1e-9 of its size; h = 1e-4 (1e-3 for w) with Richardson
#: extrapolation then leaves up to ~3e-5 (measured over these cases)
BOUND = 1e-4
#: implicit against unrolled at the fixed point: the unrolled derivative converges with the
#: iterates, linearly, and the loop stops ~sqrt(eps) from the fixed point (measured: up to 2e-7
#: with XLA's optimisations mostly off, 2.8e-6 for rigid with them on)
UNROLLED_BOUND = 1e-5
#: the rigid fit with a stiff landmark term (alpha = 1e-3) converges more slowly, its loss is
#: smooth to ~1e-7 only (finite differences at h = 1e-4 ... 4e-3 scatter by 1e-4 relative):
#: measured 3.3e-4 (w) and 3.5e-6 (implicit against unrolled)
#: the scale-free rigid fit, compiled with XLA's full optimisation (as .ci/run's slow tests are):
#: measured 1.08e-4 (w) and 9.4e-6 (implicit against unrolled); 6e-6 / 2e-7 with it mostly off
LOOSE = {"rigid-landmarks": (1e-3, 1e-5), "rigid-scale-free": (3e-4, 3e-5)}
#: the finite-difference step in w (Richardson at h and 2h; default 1e-3).  With per-point
#: covariances the loss has a kink within 2e-3 of w = 0.05 on a 2-core AMD EPYC host with XLA's
#: full optimisation: central differences at h = 1e-5 ... 3e-4 agree with the derivative to
#: 2e-8 relative, while the 2h = 2e-3 point is 1e-3 off and Richardson lands 3.1e-4 away
W_STEP = {"nonrigid-x_cov": 1e-4}
#: ... and at that step the loss's own roughness shows: the loop stops at the rounding level,
#: ~1e-9 of the loss (~3e-9) from the fixed point, at an iteration that varies with w (66 to 400
#: here), which divided by 4h = 4e-4 is up to ~1e-4 relative of dloss/dw.  Measured with XLA's
#: optimisations mostly off (the README's slow command): 2.3e-4 for w, 1.7e-7 for Y, 6.5e-9
#: for X; so w's bound is 1e-3 for this case, X's and Y's stay at BOUND
W_BOUND = {"nonrigid-x_cov": 1e-3}


@pytest.fixture(scope="module")
def case():
    # N = 60 observed points for M = 30 model points and a noise well above the shape's detail:
    # Sigma stays away from its floor and EM reaches a fixed point (on a M = N case with small
    # noise Sigma drifts towards the floor and the objective keeps falling: no fixed point)
    c = datasets.synthetic_case(60, stds=(0.03, 0.08), seed=5, shape="fish", amplitude=0.06)
    rng = np.random.default_rng(1)
    X, Y = jnp.asarray(c.X), jnp.asarray(c.Y[::2])
    V = jnp.asarray(rng.standard_normal(Y.shape))
    C = jnp.asarray(rng.standard_normal((2, 2)))
    dirs = (jnp.asarray(rng.standard_normal(X.shape)), jnp.asarray(rng.standard_normal(Y.shape)))
    return X, Y, V, C, dirs


def _fd_errors(case, w_step=1e-3, **opts):
    X, Y, V, C, (dX, dY) = case

    def loss(X, Y, w):
        r = acpd.register(X, Y, w=w, tol=0.0, starts=("cold",), **opts)
        return jnp.sum(r.moved * V) + 10.0 * jnp.sum(r.cov * C) + 1e-3 * r.objective

    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))
    w = 0.05
    _, (gX, gY, gw) = vg(X, Y, w)
    f = lambda *a: float(vg(*a)[0])  # noqa: E731

    def richardson(g, h):  # central differences at h and 2h, extrapolated: O(h^4) truncation
        d1 = (g(h) - g(-h)) / (2 * h)
        d2 = (g(2 * h) - g(-2 * h)) / (4 * h)
        return (4.0 * d1 - d2) / 3.0

    pairs = {
        "X": (float(jnp.vdot(gX, dX)), richardson(lambda h: f(X + h * dX, Y, w), H)),
        "Y": (float(jnp.vdot(gY, dY)), richardson(lambda h: f(X, Y + h * dY, w), H)),
        "w": (float(gw), richardson(lambda h: f(X, Y, w + h), w_step)),
    }
    return {k: abs(a - b) / max(abs(b), 1e-8) for k, (a, b) in pairs.items()}, pairs, \
        (gX, gY, gw)


CASES = [
    # (id, options, quick, modes)
    ("nonrigid", dict(transform="nonrigid", max_iter=400), True, ("implicit", "unrolled")),
    ("rigid", dict(transform="rigid", max_iter=400), False, ("implicit", "unrolled")),
    ("rigid-scale-free", dict(transform="rigid", scale=False, max_iter=400), False,
     ("implicit", "unrolled")),
    ("affine", dict(transform="affine", max_iter=400), False, ("implicit", "unrolled")),
    # rigid+nonrigid: on this case its EM has no fixed point within reach (the objective still
    # falls by ~1e-5 per iteration after 1500 iterations: the rotation and the deformation trade
    # slowly), so the implicit rule, which differentiates a fixed point, cannot be checked
    # against differences of the loop here; the unrolled mode differentiates the iterations run
    ("rigid+nonrigid", dict(transform="rigid+nonrigid", max_iter=60), False, ("unrolled",)),
    ("nonrigid-x_cov", dict(x_cov=np.full(60, 4e-4), max_iter=400), False,
     ("implicit", "unrolled")),
    ("rigid-landmarks", dict(transform="rigid", max_iter=400,
                             landmarks=acpd.Landmarks([0, 9, 20], [0, 18, 40], alpha=1e-3)),
     False, ("implicit", "unrolled")),
    ("nonrigid-downsample", dict(downsample=24, max_iter=400), False, ("implicit", "unrolled")),
]


def _params():
    out = []
    for cid, opts, quick, modes in CASES:
        for mode in modes:
            marks = () if (quick and mode == modes[0]) else (pytest.mark.slow,)
            bound = LOOSE.get(cid, (BOUND,))[0]
            out.append(pytest.param(mode, opts, bound, W_STEP.get(cid, 1e-3),
                                    W_BOUND.get(cid, bound), id=f"{mode}-{cid}", marks=marks))
    return out


@pytest.mark.parametrize("mode,opts,bound,w_step,w_bound", _params())
def test_gradient_matches_finite_differences(case, mode, opts, bound, w_step, w_bound):
    errs, pairs, _ = _fd_errors(case, grad_mode=mode, w_step=w_step, **opts)
    assert max(errs["X"], errs["Y"]) < bound and errs["w"] < w_bound, (errs, pairs)
    assert all(abs(a) > 1e-6 for a, _ in pairs.values()), pairs  # the check is not vacuous


@pytest.mark.slow
@pytest.mark.parametrize("cid,opts", [pytest.param(c, o, id=c) for c, o, _, m in CASES
                                      if len(m) == 2])
def test_implicit_equals_unrolled_at_the_fixed_point(case, cid, opts):
    """The two rules are independent computations of the same derivative once EM has reached
    its fixed point: the implicit function theorem at theta*, and reverse mode through every
    iteration run (whose derivative converges to the fixed point's with the iterates)."""
    g = [_fd_errors(case, grad_mode=m, **opts)[2] for m in ("implicit", "unrolled")]
    for a, b, name in zip(*g, ("X", "Y", "w")):
        err = float(jnp.linalg.norm(a - b)) / float(jnp.linalg.norm(b))
        assert err < LOOSE.get(cid, (None, UNROLLED_BOUND))[1], (name, err)
