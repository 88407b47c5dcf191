"""The joint similarity + deformation model T(y) = s R (y + G W) + t (transform="rigid+nonrigid").

* each of its two conditional M-steps zeroes the gradient of the EM surrogate Q (autodiff), for
  isotropic, diagonal and full Sigma, with landmarks too;
* EM is monotone; ``transform``, ``inverse_transform`` and the exported R, s, t, V reproduce
  ``moved``; with a stiff field (huge lam) it is the rigid model;
* it recovers a large rotation where plain non-rigid CPD fails;
* jit / vmap / grad.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference, rmse

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax.em import scatter
from aniso_cpd_jax.estep import EStats
from aniso_cpd_jax.landmarks import Landmarks, landmark_energy
from aniso_cpd_jax.noise import NOISE_MODELS
from aniso_cpd_jax.transforms import RigidNonrigid


def _case(seed=1, angle=90.0, n=120):
    c = datasets.rotated_case(seed, angle, n, scale=1.7, shift=(0.3, -0.5, 2.0))
    return c.X, c.Y, c.truth, c.rotation


def _random_problem(noise, rng, M=12, N=15, d=3):
    """Random points, sub-stochastic posteriors (their statistics), a Sigma of the noise
    model's family and the hyper-parameters of a joint-model M-step."""
    X = jnp.asarray(rng.standard_normal((N, d)))
    Y = jnp.asarray(rng.standard_normal((M, d)) * 0.8)
    P = rng.uniform(0, 1, (M, N)) ** 3
    P = P / P.sum(0, keepdims=True) * 0.8
    st = EStats(P1=jnp.asarray(P.sum(1)), Pt1=jnp.asarray(P.sum(0)), PX=jnp.asarray(P @ np.asarray(X)),
                Np=jnp.asarray(P.sum()), nll=jnp.asarray(0.0))
    A = rng.standard_normal((d, d))
    S = {"isotropic": 0.3 * np.eye(d), "diagonal": np.diag(rng.uniform(0.1, 0.6, d)),
         "anisotropic": A @ A.T / d + 0.1 * np.eye(d)}[noise]
    hyper = {"beta": jnp.asarray(1.3), "lam": jnp.asarray(0.7), "scale_ratio": jnp.asarray(1.0),
             "rms_ratio": jnp.asarray(1.1)}
    return X, Y, st, jnp.asarray(S), hyper


def _mstep_problem(noise, seed=0, landmarks=False):
    rng = np.random.default_rng(seed)
    M, d = 12, 3
    X, Y, st, S, hyper = _random_problem(noise, rng)
    if landmarks:
        hyper["lm"] = Landmarks(idx=jnp.array([1, 4, 9]), x=jnp.asarray(rng.standard_normal((3, d))),
                                w=jnp.array([2.0, 0.5, 1.0]))
    tm = RigidNonrigid(n_inner=30)
    aux = tm.prepare(Y, jnp.ones(M), hyper)
    p0 = tm.init(Y, aux)._replace(W=jnp.asarray(rng.standard_normal((M, d)) * 0.1))
    p = tm.update(p0, aux, Y, X, st, jnp.asarray(S), NOISE_MODELS[noise], hyper)

    def Q(q):
        T = tm.apply(q, aux, Y)
        return (0.5 * jnp.trace(jnp.linalg.solve(jnp.asarray(S), scatter(X, T, st)))
                + tm.penalty(q, aux, hyper) + landmark_energy(T, hyper.get("lm")))

    return p, Q


@pytest.mark.parametrize("noise", ["isotropic", "diagonal", "anisotropic"])
@pytest.mark.parametrize("landmarks", [False, True])
def test_w_step_zeroes_grad_Q(noise, landmarks):
    p, Q = _mstep_problem(noise, landmarks=landmarks)
    g = jax.grad(lambda W: Q(p._replace(W=W)))(p.W)
    assert np.abs(np.asarray(g)).max() < 1e-10


@pytest.mark.parametrize("noise", ["isotropic", "anisotropic"])
def test_similarity_step_is_stationary_given_the_w_it_saw(noise):
    """The similarity step minimises Q at the W it was given (before the W-step ran)."""
    rng = np.random.default_rng(2)
    M, d = 12, 3
    X, Y, st, S, hyper = _random_problem(noise, rng)
    tm = RigidNonrigid(n_inner=30)
    aux = tm.prepare(Y, jnp.ones(M), hyper)
    p0 = tm.init(Y, aux)._replace(W=jnp.asarray(rng.standard_normal((M, d)) * 0.1))
    # warm=True: the similarity alone (the warm-up step), W unchanged
    p = tm.step(p0, aux, Y, X, st, S, NOISE_MODELS[noise], hyper, warm=jnp.asarray(True))
    np.testing.assert_array_equal(np.asarray(p.W), np.asarray(p0.W))

    def Qv(v):  # (R, t) at the held scale
        w, t = v[:3], v[3:]
        K = jnp.array([[0, w[0], w[1]], [-w[0], 0, w[2]], [-w[1], -w[2], 0]])
        q = p._replace(R=p.R @ jax.scipy.linalg.expm(K), t=p.t + t)
        return 0.5 * jnp.trace(jnp.linalg.solve(S, scatter(X, tm.apply(q, aux, Y), st)))

    assert np.abs(np.asarray(jax.grad(Qv)(jnp.zeros(6)))).max() < 1e-8
    assert np.isclose(float(p.s), 1.1)


@pytest.mark.slow
def test_large_rotation_parameters_transform_inverse():
    X, Y, truth, R = _case()
    plain = acpd.register(X, Y)
    r = acpd.register(X, Y, transform="rigid+nonrigid")
    assert rmse(plain.moved, truth) > 0.3  # plain non-rigid CPD fails at 90 degrees
    assert rmse(r.moved, truth) < 0.03  # the joint model does not
    h = np.asarray(r.history)[: int(r.n_iter)]
    assert np.all(np.diff(h) <= 1e-9 * np.abs(h[0]))
    assert r.starts == ("cold", "isotropic")
    # transform(Y) is moved; the parameters reproduce it; the inverse maps moved back to Y
    np.testing.assert_allclose(np.asarray(r.transform(Y)), np.asarray(r.moved), atol=1e-10)
    b = 2.0 * float(r.frame.y_scale)
    G = np.exp(-((Y[:, None] - Y[None]) ** 2).sum(-1) / (2 * b * b))
    v = G @ np.asarray(r.V)
    moved = float(r.s) * (Y + v) @ np.asarray(r.R).T + np.asarray(r.t)
    np.testing.assert_allclose(moved, np.asarray(r.moved), atol=1e-9)
    assert np.isclose(np.linalg.det(np.asarray(r.R)), 1.0)
    Yi, res = r.inverse_transform(np.asarray(r.moved), return_residual=True)
    assert np.abs(np.asarray(Yi) - Y).max() < 1e-8 and float(res.max()) < 1e-8


@pytest.mark.slow
def test_stiff_field_is_the_rigid_model():
    X, Y, _, _ = _case(angle=40.0)
    kw = dict(noise="isotropic", max_iter=60, tol=0.0)
    a = acpd.register(X, Y, transform="rigid", scale=False, **kw)
    b = acpd.register(X, Y, transform="rigid+nonrigid", scale=False, lam=1e9, starts=("cold",),
                      **kw)
    np.testing.assert_allclose(np.asarray(b.moved), np.asarray(a.moved), atol=1e-6)
    np.testing.assert_allclose(np.asarray(b.R), np.asarray(a.R), atol=1e-6)


def test_validation():
    X, Y, _, _ = _case(angle=60.0, n=30)
    with pytest.raises(ValueError, match="transform"):
        acpd.register(X, Y, transform="rigid-nonrigid")
    with pytest.raises(ValueError, match="init"):
        # non-rigid has no rotation to start from
        acpd.register(X, Y, starts=acpd.Starts(init="pca"))
    with pytest.raises(ValueError, match="init"):
        acpd.register(X, Y, transform="rigid", starts=acpd.Starts(init="random"))
    with pytest.raises(ValueError, match="low_rank"):
        acpd.register(X, Y, transform="rigid", low_rank=5)


@pytest.mark.slow
def test_options_low_rank_scale():
    X, Y, truth, _ = _case(angle=60.0)
    r = acpd.register(X, Y, transform="rigid+nonrigid", low_rank=40, scale=False, max_iter=80)
    assert np.isfinite(r.objective)
    assert np.isclose(float(r.s), 1.0)  # scale=False: s = 1 in the original units
    r = acpd.register(X, Y, transform="rigid+nonrigid", low_rank=40)
    assert rmse(r.moved, truth) < 0.05
    rms = lambda A: np.sqrt(np.mean(np.sum((A - A.mean(0)) ** 2, 1)))  # noqa: E731
    assert np.isclose(float(r.s), rms(X) / rms(Y))  # the RMS radii's ratio


@pytest.mark.slow
def test_jit_vmap_grad():
    X, Y, _, _ = _case(angle=30.0, n=60)
    # 40 EM iterations as a layer (the joint model's EM converges slowly along the direction
    # where a small rotation and the deformation trade, so the FD check differentiates the
    # iterations themselves)
    kw = dict(transform="rigid+nonrigid", tol=0.0, max_iter=40, grad_mode="unrolled")
    ref = acpd.register(X, Y, **kw)
    f = jax.jit(lambda X: acpd.register(X, Y, **kw).moved)
    np.testing.assert_allclose(np.asarray(f(jnp.asarray(X))), np.asarray(ref.moved), atol=1e-9)
    Xs = jnp.stack([jnp.asarray(X), jnp.asarray(X) * 1.1])
    out = jax.vmap(lambda X: acpd.register(X, Y, **kw).moved)(Xs)
    np.testing.assert_allclose(np.asarray(out[1]), np.asarray(acpd.register(X * 1.1, Y, **kw).moved),
                               atol=1e-8)
    loss = lambda X: jnp.sum(acpd.register(X, Y, **kw).moved[:4] ** 2)  # noqa: E731
    g = jax.grad(loss)(jnp.asarray(X))
    h = 1e-5
    E = np.zeros_like(X)
    E[3, 1] = 1.0
    fd = central_difference(loss, jnp.asarray(X), E, h)
    np.testing.assert_allclose(float(g[3, 1]), float(fd), rtol=1e-4, atol=1e-8)


def test_principal_alignments():
    from aniso_cpd_jax.transforms.rigid import principal_alignments

    rng = np.random.default_rng(0)
    Y = rng.standard_normal((200, 3)) * np.array([3.0, 2.0, 1.0])
    X, _, _, R0 = _case(angle=150.0)  # only for a rotation
    Xr = Y @ R0.T + 1.0
    w = jnp.ones(200)
    mx, my, Rs = principal_alignments(jnp.asarray(Xr), jnp.asarray(Y), w, w)
    assert len(Rs) == 4
    for R in Rs:
        R = np.asarray(R)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(R), 1.0)
    # the true rotation is one of the sign choices (distinct principal variances)
    assert min(np.abs(np.asarray(R) - R0).max() for R in Rs) < 1e-10


@pytest.mark.slow
def test_init_pca_rescues_large_rotations():
    X, Y, truth, _ = _case(seed=1, angle=150.0)
    r0 = acpd.register(X, Y, transform="rigid+nonrigid")
    r = acpd.register(X, Y, transform="rigid+nonrigid", starts=acpd.Starts(init="pca"))
    assert rmse(r0.moved, truth) > 0.3 and rmse(r.moved, truth) < 0.03
    assert len(r.starts) == 10 and "+pca" in r.start_name
    assert float(r.objective) <= float(np.min(np.asarray(r.start_objectives))) + 1e-9


@pytest.mark.slow
def test_default_gradient_with_a_held_parameter():
    """The implicit (jvp-rule) gradient with respect to a hyper-parameter works when the EM map
    holds a parameter constant (rigid+nonrigid's scale; rigid with scale=False): it used to fail
    to transpose.  Both are checked against finite differences where EM reaches its fixed point.

    rigid+nonrigid: on small cases its EM often has no fixed point within reach (the objective
    keeps falling ~1e-5 per iteration while rotation and deformation trade), and the implicit
    rule differentiates a fixed point.  This case converges (status 0: E stops changing, at
    tol=0): a 3-D blob, 60 observed points for 30 model points, noise well above the shape's
    detail and a stiff field (lam = 200): ~145 iterations (at lam = 2 and 10 E still falls
    after 3000)."""
    c = datasets.synthetic_case(60, stds=(0.05, 0.05, 0.05), seed=0, amplitude=0.06)
    X3, Y3 = jnp.asarray(c.X), jnp.asarray(c.Y[::2])

    def f(b):
        r = acpd.register(X3, Y3, transform="rigid+nonrigid", beta=b, lam=200.0, tol=0.0,
                          max_iter=400)
        return jnp.sum(r.moved[:3] ** 2), r.status

    vg = jax.jit(jax.value_and_grad(f, has_aux=True))  # one program for the gradient and FD
    (_, status), ad = vg(2.0)
    assert int(status) == 0
    fv = lambda b: vg(b)[0]  # noqa: E731
    # central differences at h and 2h, Richardson-extrapolated (O(h^4) truncation).  The loss is
    # smooth only to ~1e-9 of its size (EM stops where E stops changing in float64, ~sqrt(eps)
    # from the fixed point), so a large h.  Measured relative error at h = 2e-2: 2.9e-7 (1.3e-6
    # with XLA's optimisations on, ACPD_TEST_XLA_OPT=1); at other h 3.7e-7 (4e-2), 5.6e-7
    # (5e-3), 2.6e-6 (1e-2), 2e-5 (1e-3), 3e-4 (1e-4): noise-limited, not truncation.  Bound
    # 1e-5, ~8x above the worst at this h
    h = 2e-2
    vals = {k: fv(2.0 + k * h) for k in (-2, -1, 1, 2)}
    assert all(int(st) == 0 for _, st in vals.values())  # every difference point converged too
    v = {k: float(val) for k, (val, _) in vals.items()}
    d1, d2 = (v[1] - v[-1]) / (2 * h), (v[2] - v[-2]) / (4 * h)
    fd = (4.0 * d1 - d2) / 3.0
    assert abs(fd) > 1e-2  # the check is not vacuous (d/dbeta = 0.064)
    np.testing.assert_allclose(float(ad), fd, rtol=1e-5)
    X, Y, _, _ = _case(angle=30.0, n=40)
    g = lambda w: jnp.sum(acpd.register(X, Y, transform="rigid", scale=False, w=w,  # noqa: E731
                                        tol=1e-12, max_iter=500).moved[:3] ** 2)
    h = 1e-5
    fd = (g(0.1 + h) - g(0.1 - h)) / (2 * h)
    # measured: 1.60e-4 relative, the same at h = 1e-4, 1e-5, 1e-6 and with Richardson
    # extrapolation, so not the difference's error: the scale-free rotation M-step is an inner
    # iteration, and the implicit rule differentiates its fixed point, not the finite
    # sequence EM ran (tests/test_grad_transforms.py measures the same 1e-4 level).  Bound
    # 5e-4, ~3x above it
    np.testing.assert_allclose(float(jax.grad(g)(0.1)), float(fd), rtol=5e-4, atol=1e-8)
