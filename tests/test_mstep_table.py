"""Every closed-form M-step zeroes the gradient of the EM objective Q: one table over the
registries, every transform model (the shape-model prior and the geodesic kernel included) x
noise model x {plain, landmarks, x_cov}, and every noise model x {plain, x_cov}.

The parameter lists are built from ``SAVED_MODELS`` and ``NOISE_MODELS``, so a model added
to a registry is in the table at once; a transform model also needs its directions of descent
(``DIRECTIONS`` below: how its parameters move while staying valid, e.g. a rotation on SO(d)),
and the table fails for a model without them.

The statistics are a real E-step's (:func:`aniso_cpd_jax.estep.estep`, or
:func:`aniso_cpd_jax.percov.estep_cov` with per-point covariances) at a perturbed transform of
Y, and Q is written out independently of the models' solvers:

  Q_T(params) = 1/2 sum_m P1_m t_m' Sigma^-1 t_m - sum_m t_m' Sigma^-1 PX_m + penalty + landmarks
  (x_cov: 1/2 sum_m t_m' PA_m t_m - t_m' PAX_m + penalty + landmarks),
  Q_Sigma(Sigma) = 1/2 [Np log|Sigma| + tr(Sigma^-1 S)]
  (x_cov: 1/2 sum_n [tr((Sigma + C_n)^-1 S_n) + Pt1_n log|Sigma + C_n|]),

with t_m = T(params)_m.  The gradient of Q along each direction at the M-step's result must be
~0 relative to its size at the starting point (float64).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aniso_cpd_jax.em import scatter
from aniso_cpd_jax.estep import estep
from aniso_cpd_jax.landmarks import landmark_energy, make_landmarks
from aniso_cpd_jax.noise import NOISE_MODELS, relative_floor
from aniso_cpd_jax.percov import estep_cov, percov_objective
from aniso_cpd_jax.transforms import (
    SAVED_MODELS,
    GeodesicNonrigid,
    GeodesicRigidNonrigid,
    ShapePrior,
    ShapePriorData,
)

M, N, D = 14, 17, 3


def _skew(v):
    a, b, c = v[0], v[1], v[2]
    return jnp.array([[0.0, a, b], [-a, 0.0, c], [-b, -c, 0.0]])


def _rot(R, v):
    return R @ jax.scipy.linalg.expm(_skew(v))


# how each transform model's parameters move: name -> [(label, size, f(params, p_before, v))];
# the M-step's result must be stationary along every direction listed.  rigid+nonrigid's step is
# an ECM sweep (the similarity at the W it was given, then W): the similarity's directions are
# taken at the previous W, W's at the result.
DIRECTIONS = {
    "nonrigid": [("W", M * D, lambda p, p0, v: p._replace(W=p.W + v.reshape(M, D)))],
    "affine": [("B", D * D, lambda p, p0, v: p._replace(B=p.B + v.reshape(D, D))),
               ("t", D, lambda p, p0, v: p._replace(t=p.t + v))],
    "rigid": [("R", 3, lambda p, p0, v: p._replace(R=_rot(p.R, v))),
              ("s", 1, lambda p, p0, v: p._replace(s=p.s + v[0])),
              ("t", D, lambda p, p0, v: p._replace(t=p.t + v))],
    "rigid+nonrigid": [("R", 3, lambda p, p0, v: p._replace(R=_rot(p.R, v), W=p0.W)),
                       ("t", D, lambda p, p0, v: p._replace(t=p.t + v, W=p0.W)),
                       ("W", M * D, lambda p, p0, v: p._replace(W=p.W + v.reshape(M, D)))],
    "nonrigid-geodesic": [("W", M * D, lambda p, p0, v: p._replace(W=p.W + v.reshape(M, D)))],
    "rigid+nonrigid-geodesic": [
        ("R", 3, lambda p, p0, v: p._replace(R=_rot(p.R, v), W=p0.W)),
        ("t", D, lambda p, p0, v: p._replace(t=p.t + v, W=p0.W)),
        ("W", M * D, lambda p, p0, v: p._replace(W=p.W + v.reshape(M, D)))],
    # the shape-model prior's sweep: the similarity at the previous b, then b
    "shape_model": [("R", 3, lambda p, p0, v: p._replace(R=_rot(p.R, v), b=p0.b)),
                    ("s", 1, lambda p, p0, v: p._replace(s=p.s + v[0], b=p0.b)),
                    ("t", D, lambda p, p0, v: p._replace(t=p.t + v, b=p0.b)),
                    ("b", 4, lambda p, p0, v: p._replace(b=p.b + v))],
}

#: every transform model: the named ones and those built from arrays (the shape-model prior)
MODELS = SAVED_MODELS
N_MODES = 4


def _sigma(noise, rng):
    A = rng.normal(size=(D, D))
    U, _ = np.linalg.qr(A)
    if noise == "isotropic":
        return 0.04 * np.eye(D)
    if noise == "diagonal":
        return np.diag([0.02, 0.05, 0.09])
    return U @ np.diag([0.02, 0.05, 0.09]) @ U.T


def _problem(name, noise, variant, seed=0):
    rng = np.random.default_rng(seed)
    Y = rng.normal(size=(M, D)) * 0.5
    R0 = np.asarray(_rot(jnp.eye(D), jnp.asarray(rng.normal(size=3) * 0.3)))
    X = (Y[rng.integers(0, M, N)] @ R0.T * 1.1 + 0.1 + rng.normal(size=(N, D)) * 0.08)
    X, Y = jnp.asarray(X), jnp.asarray(Y)
    Sigma = jnp.asarray(_sigma(noise, rng))
    hyper = {"beta": jnp.asarray(1.5), "lam": jnp.asarray(0.7), "w": jnp.asarray(0.1),
             "tol": jnp.asarray(1e-8), "rms_ratio": jnp.asarray(1.1),
             "scale_ratio": jnp.asarray(1.0), "x_scale": jnp.asarray(1.0)}
    if variant == "landmarks":
        hyper["lm"] = make_landmarks(jnp.array([0, 3, 8]), jnp.array([1, 5, 9]),
                                     jnp.array([1.0, 0.5, 2.0]), X, jnp.asarray(0.01), M)
    C = None
    if variant == "x_cov":
        B = rng.normal(size=(N, D, D)) * 0.1
        C = jnp.asarray(np.einsum("nij,nkj->nik", B, B))
        hyper["x_cov"] = C
    cls = MODELS[name]
    tm = cls.build()
    if cls is ShapePrior:  # random orthonormal modes and their prior variances, as data
        Q, _ = np.linalg.qr(rng.normal(size=(M * D, N_MODES)))
        hyper["transform_data"] = ShapePriorData(
            modes=jnp.asarray(Q.T.reshape(N_MODES, M, D)),
            variances=jnp.asarray([0.3, 0.1, 0.05, 0.01]))
        hyper["y_scale"] = jnp.asarray(1.3)
        tm = ShapePrior(n_modes=N_MODES)
    if cls is GeodesicNonrigid:  # the geodesic kernel of Y's 4-nearest-neighbour graph
        tm = GeodesicNonrigid(neighbors=4)
    if cls is GeodesicRigidNonrigid:  # the joint model with that kernel
        tm = GeodesicRigidNonrigid(neighbors=4)
    if any(f.name == "n_inner" for f in dataclasses.fields(tm)):
        tm = dataclasses.replace(tm, n_inner=40)  # the rotation's Newton iterations converge
    ones_x, ones_y = jnp.ones(N), jnp.ones(M)
    aux = tm.prepare(Y, ones_y, hyper)
    p_init = tm.init(Y, aux)
    T0 = Y + 0.05 * jnp.asarray(rng.normal(size=(M, D)))  # where the posteriors are taken
    if C is None:
        st = estep(X, T0, jnp.linalg.cholesky(Sigma), hyper["w"], ones_x, ones_y, None)
    else:
        st = estep_cov(X, T0, Sigma, C, hyper["w"], ones_x, ones_y, None, rows=True,
                       cols=True)
    return X, Y, Sigma, hyper, tm, aux, p_init, st


def _q_transform(tm, aux, Y, Sigma, st, hyper):
    Si = jnp.linalg.inv(Sigma)

    def Q(params):
        T = tm.apply(params, aux, Y)
        if st.PA is None:
            data = 0.5 * jnp.sum(st.P1 * jnp.einsum("mi,ij,mj->m", T, Si, T)) - \
                jnp.sum(jnp.einsum("mi,ij,mj->m", T, Si, st.PX))
        else:
            data = 0.5 * jnp.einsum("mi,mij,mj->", T, st.PA, T) - jnp.sum(T * st.PAX)
        return data + tm.penalty(params, aux, hyper) + landmark_energy(T, hyper.get("lm"))

    return Q


def _transform_cases():
    """Every combination; the quick suite keeps the anisotropic noise model's (every transform
    and variant; for the joint model with the geodesic field, whose two steps are the joint
    model's and the geodesic field's, the plain variant), the rest run with the slow tests."""
    def quick(t, n, v):
        return n == "anisotropic" and (t != "rigid+nonrigid-geodesic" or v == "plain")

    return [(t, n, v) if quick(t, n, v) else pytest.param(t, n, v, marks=pytest.mark.slow)
            for t in MODELS for n in NOISE_MODELS for v in ("plain", "landmarks", "x_cov")]


def test_every_registered_transform_has_its_directions():
    """A transform model added to the registry must say how its parameters move here."""
    assert set(DIRECTIONS) == set(MODELS), \
        f"add the directions of {sorted(set(MODELS) - set(DIRECTIONS))} to DIRECTIONS"


@pytest.mark.parametrize("name,noise,variant", _transform_cases())
def test_transform_mstep_zeroes_grad_Q(name, noise, variant):
    X, Y, Sigma, hyper, tm, aux, p_init, st = _problem(name, noise, variant)
    nm = NOISE_MODELS[noise]
    # start from a perturbed transform (not the identity: some steps are exact from anywhere)
    p0 = tm.update(p_init, aux, Y, X, st, Sigma, nm, hyper)
    p0 = jax.tree_util.tree_map(lambda a: a + 0.03 * jnp.sin(jnp.arange(a.size).reshape(a.shape)
                                                             + 1.0), p0)
    if name in ("rigid", "rigid+nonrigid", "rigid+nonrigid-geodesic", "shape_model"):
        p0 = p0._replace(R=_rot(jnp.eye(D), jnp.array([0.2, -0.1, 0.15])))
    if name.startswith("rigid+nonrigid"):
        p0 = p0._replace(s=p_init.s)  # held (aux's s_fixed)
    p1 = tm.update(p0, aux, Y, X, st, Sigma, nm, hyper)
    Q = _q_transform(tm, aux, Y, Sigma, st, hyper)
    assert float(Q(p1)) <= float(Q(p0)) + 1e-12 * abs(float(Q(p0)))
    for label, size, move in DIRECTIONS[name]:
        v0 = jnp.zeros(size)
        g1 = jax.grad(lambda v: Q(move(p1, p0, v)))(v0)
        g0 = jax.grad(lambda v: Q(move(p0, p0, v)))(v0)
        scale = max(float(jnp.linalg.norm(g0)), 1e-3)
        assert float(jnp.linalg.norm(g1)) <= 1e-7 * scale, (label, float(jnp.linalg.norm(g1)),
                                                            scale)


@pytest.mark.parametrize("noise,variant", [(n, v) for n in NOISE_MODELS
                                           for v in ("plain", "x_cov")])
def test_noise_mstep_zeroes_grad_Q(noise, variant):
    """The noise model's step minimises Q_Sigma over its family: the gradient in the family's
    coordinates (``basis``) vanishes at the result (no eigenvalue at the floor here)."""
    X, Y, Sigma, hyper, tm, aux, p_init, st = _problem("nonrigid", noise, variant)
    nm = NOISE_MODELS[noise]
    T = Y + 0.02
    floor = 1e-8 * relative_floor(X.dtype)
    Bs = nm.basis(D, X.dtype)
    if variant == "plain":
        st = estep(X, T, jnp.linalg.cholesky(Sigma), hyper["w"], jnp.ones(N), jnp.ones(M), None)
        S = scatter(X, T, st)
        Sig1 = nm.update(S, st.Np, floor)

        def Qs(Sg):
            return 0.5 * (st.Np * jnp.linalg.slogdet(Sg)[1] + jnp.trace(jnp.linalg.solve(Sg, S)))
    else:
        C = hyper["x_cov"]
        st = estep_cov(X, T, Sigma, C, hyper["w"], jnp.ones(N), jnp.ones(M), None, rows=False,
                       cols=True)
        Sig1 = nm.update_percov(Sigma, st.Sn, st.Pt1, C, st.Np, floor, n_inner=40)

        def Qs(Sg):
            return percov_objective(Sg, st.Sn, st.Pt1, C)
    p1 = nm.to_params(Sig1)
    np.testing.assert_allclose(np.asarray(nm.from_params(p1, D)), np.asarray(Sig1), atol=1e-14)
    g1 = jax.grad(lambda p: Qs(jnp.einsum("k,kij->ij", p, Bs)))(p1)
    g0 = jax.grad(lambda p: Qs(jnp.einsum("k,kij->ij", p, Bs)))(nm.to_params(Sigma))
    assert float(jnp.linalg.norm(g1)) <= 1e-7 * max(float(jnp.linalg.norm(g0)), 1e-3), \
        (float(jnp.linalg.norm(g1)), float(jnp.linalg.norm(g0)))


@pytest.mark.parametrize("variant", ["plain", "landmarks", "x_cov"])
def test_shape_prior_with_a_known_pose_steps_b_alone(variant):
    """``ShapePrior(pose=False)``: the similarity is the fixed identity of the original units
    (from the frames' means and scales), and the step's b zeroes grad_b Q there."""
    X, Y, Sigma, hyper, tm, aux, p_init, st = _problem("shape_model", "anisotropic", variant)
    hyper = dict(hyper, x_mean=jnp.array([0.1, -0.2, 0.3]), y_mean=jnp.array([0.4, 0.0, -0.1]),
                 x_scale=jnp.asarray(0.8))
    tm = dataclasses.replace(tm, pose=False)
    aux = tm.prepare(Y, jnp.ones(M), hyper)
    p0 = tm.init(Y, aux)
    np.testing.assert_allclose(p0.R, np.eye(D))
    assert float(p0.s) == pytest.approx(1.3 / 0.8)  # y_scale / x_scale
    np.testing.assert_allclose(p0.t, (np.array([0.3, 0.2, -0.4])) / 0.8, rtol=1e-12)
    p0 = p0._replace(b=0.03 * jnp.sin(jnp.arange(N_MODES) + 1.0))
    p1 = tm.update(p0, aux, Y, X, st, Sigma, NOISE_MODELS["anisotropic"], hyper)
    for a, b in zip(p1[:3], p0[:3]):  # R, s, t held exactly
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    Q = _q_transform(tm, aux, Y, Sigma, st, hyper)
    assert float(Q(p1)) <= float(Q(p0))
    g1 = jax.grad(lambda b: Q(p1._replace(b=b)))(p1.b)
    g0 = jax.grad(lambda b: Q(p0._replace(b=b)))(p0.b)
    assert float(jnp.linalg.norm(g1)) <= 1e-7 * max(float(jnp.linalg.norm(g0)), 1e-3)
