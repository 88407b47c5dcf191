"""Rigid and affine M-steps with per-point metrics (per-point covariances: EStats.PA, PAX).

* on PA_m = P1_m Omega, PAX_m = Omega PX_m (a single Sigma) the new path reproduces the existing
  M-step, with and without landmarks, anisotropic and isotropic Sigma;
* for general PA_m (from a dense E-step with per-point covariances) the gradient of
  Q = 1/2 sum_m t_m^T PA_m t_m - t_m^T PAX_m (+ landmarks) vanishes at the returned parameters,
  and Q there is below Q at random rotations (each with its best s, t) and at the start;
* the rotation solver on a general quadratic form H: the reduced problem equals Q up to a
  constant, the MM bound holds, gradient / Hessian match autodiff, the trace never increases;
* jit, vmap, and the custom_jvp tangent against central differences.
"""

import itertools
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aniso_cpd_jax import datasets
from aniso_cpd_jax.estep import EStats, estep
from aniso_cpd_jax.landmarks import Landmarks, landmark_energy
from aniso_cpd_jax.noise import Anisotropic, Isotropic
from aniso_cpd_jax.transforms import Affine, Rigid
from aniso_cpd_jax.transforms import rigid as rg


def _cases(quick, *axes):
    """The product of the parameter axes; the combinations not in ``quick`` run with the slow
    tests (the quick suite keeps one representative per test, d = 3)."""
    one = len(axes) == 1  # a single parameter name takes bare values, not 1-tuples
    return [(c[0] if one else c) if c in quick else pytest.param(*c, marks=pytest.mark.slow)
            for c in itertools.product(*axes)]


def spd(d, rng, spread=2.0):
    Q = datasets.random_rotation(d, rng)
    return Q @ np.diag(np.exp(rng.uniform(-spread, spread, d))) @ Q.T


def _points(d, seed, M=40, N=50):
    rng = np.random.default_rng(seed)
    Y = rng.standard_normal((M, d))
    R0 = datasets.random_rotation(d, rng)
    n_in = M - 5
    X = np.concatenate([1.3 * Y[:n_in] @ R0.T + 0.5 + 0.1 * rng.standard_normal((n_in, d)),
                        rng.standard_normal((N - n_in, d))])
    return X, Y, rng


def _single_sigma_problem(d, seed, iso=False):
    """A real E-step, and its single-Sigma per-point form PA = P1 Omega, PAX = PX Omega."""
    X, Y, rng = _points(d, seed)
    Sigma = 0.3 * (np.eye(d) if iso else spd(d, rng))
    X, Y, Sigma = jnp.asarray(X), jnp.asarray(Y), jnp.asarray(Sigma)
    T = Y @ jnp.asarray(datasets.random_rotation(d, rng)).T
    st = estep(X, T, jnp.linalg.cholesky(Sigma), jnp.asarray(0.1), jnp.ones(X.shape[0]),
               jnp.ones(Y.shape[0]))
    Om = jnp.linalg.inv(Sigma)
    st_pc = st._replace(PA=st.P1[:, None, None] * Om, PAX=st.PX @ Om)
    return X, Y, st, st_pc, Sigma, rng


def _percov_problem(d, seed, M=40, N=50):
    """Dense E-step with per-point covariances C_n: p_mn from N(x_n; t_m, Sigma + C_n) (plus an
    outlier term), PA_m = sum_n p_mn A_n, PAX_m = sum_n p_mn A_n x_n, A_n = (Sigma + C_n)^-1."""
    X, Y, rng = _points(d, seed, M, N)
    Sigma = 0.05 * spd(d, rng)
    C = np.stack([0.2 * spd(d, rng, 3.0) for _ in range(N)])
    A = np.linalg.inv(Sigma + C)
    T = Y @ datasets.random_rotation(d, rng).T * 1.1 + 0.3
    r = X[None, :, :] - T[:, None, :]
    logp = (-0.5 * np.einsum("mni,nij,mnj->mn", r, A, r) + 0.5 * np.linalg.slogdet(A)[1][None])
    logp = logp - 0.5 * d * np.log(2 * np.pi) - np.log(M)
    lse = np.logaddexp(np.logaddexp.reduce(logp, axis=0), np.log(0.1 / 9.0))  # outlier term
    P = np.exp(logp - lse[None])
    PA = np.einsum("mn,nij->mij", P, A)
    PAX = np.einsum("mn,nij,nj->mi", P, A, X)
    st = EStats(P1=jnp.asarray(P.sum(1)), Pt1=jnp.asarray(P.sum(0)), PX=jnp.asarray(P @ X),
                Np=jnp.asarray(P.sum()), nll=jnp.zeros(()), PA=jnp.asarray(PA),
                PAX=jnp.asarray(PAX))
    return jnp.asarray(X), jnp.asarray(Y), st, jnp.asarray(Sigma), rng


def _landmarks(X, Y, rng, K=4):
    idx = jnp.asarray(rng.choice(Y.shape[0], K, replace=False))
    return Landmarks(idx=idx, x=X[np.asarray(idx)] + 0.05, w=jnp.asarray(rng.uniform(0.5, 3, K)))


def _Q(PA, PAX, lm, T):
    """The per-point-metric surrogate: 1/2 sum_m t_m^T PA_m t_m - t_m^T PAX_m + landmark term."""
    return (0.5 * jnp.einsum("mi,mij,mj->", T, PA, T) - jnp.sum(T * PAX)
            + landmark_energy(T, lm))


def _skew(w, d):
    iu = np.triu_indices(d, 1)
    K = jnp.zeros((d, d), w.dtype).at[iu].set(w)
    return K - K.T


def _Q_best_st(PA, PAX, lm, Y, R, scale, s_fixed):
    """min over (s, t) (or t) of Q at a fixed rotation R: a small quadratic, solved directly."""
    d = Y.shape[1]
    n = d + 1 if scale else d

    def T_of(phi):
        s = phi[0] if scale else s_fixed
        return s * (Y @ R.T) + phi[n - d:]

    f = lambda phi: _Q(PA, PAX, lm, T_of(phi))  # noqa: E731
    z = jnp.zeros((n,))
    phi = -jnp.linalg.solve(jax.hessian(f)(z), jax.grad(f)(z))
    return f(phi)


_Q_best_st_jit = jax.jit(_Q_best_st, static_argnums=(5,))


@partial(jax.jit, static_argnums=(0,))
def _rigid_Q_local(scale, PA, PAX, lm, Y, p, v):
    """Q at (R expm(K(w)), s e^ls, t + dt) for v = (w, ls, dt), and its gradient in v."""
    d = Y.shape[1]
    k = d * (d - 1) // 2

    def Q_of(v):
        w, ls, t = v[:k], v[k], v[k + 1:]
        R = p.R @ jax.scipy.linalg.expm(_skew(w, d))
        s = p.s * jnp.exp(ls) if scale else p.s
        return _Q(PA, PAX, lm, s * (Y @ R.T) + p.t + t)

    return jax.value_and_grad(Q_of)(v)


_update = jax.jit(lambda tm, noise, p0, aux, Y, X, st, Sigma, hyper: tm.update(
    p0, aux, Y, X, st, Sigma, noise, hyper), static_argnums=(0, 1))


def _far_start(tm, Y, aux, d, rng):
    p0 = tm.init(Y, aux)
    if isinstance(tm, Rigid):
        p0 = p0._replace(R=jnp.asarray(datasets.random_rotation(d, rng)))
    return p0


# --------------------------------------------------------------------------------------------
# 1. the single-Sigma special case reproduces the existing M-steps
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("d,tm,with_lm", _cases(
    [],
    [2, 3], [Rigid(scale=True), Rigid(scale=False), Affine()], [False, True]))
def test_single_sigma_reproduces_existing_mstep(d, tm, with_lm):
    for seed, iso in [(0, False), (1, False), (2, True)]:
        X, Y, st, st_pc, Sigma, rng = _single_sigma_problem(d, seed, iso)
        noise = Isotropic() if iso else Anisotropic()
        hyper = {"lm": _landmarks(X, Y, rng) if with_lm else None}
        aux = {"s_fixed": jnp.asarray(0.9)} if isinstance(tm, Rigid) else ()
        p0 = _far_start(tm, Y, aux, d, rng)
        p_old = _update(tm, noise, p0, aux, Y, X, st, Sigma, hyper)
        # (the new path does not look at the noise model: one compilation for both)
        p_new = _update(tm, Anisotropic(), p0, aux, Y, X, st_pc, Sigma, hyper)
        # the new path uses neither Sigma nor P1 / PX
        p_new2 = _update(tm, Anisotropic(), p0, aux, Y, X,
                         st_pc._replace(P1=0 * st.P1, PX=0 * st.PX), jnp.eye(d), hyper)
        for a, b, c in zip(p_old, p_new, p_new2):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-9)
            np.testing.assert_array_equal(np.asarray(c), np.asarray(b))
        if isinstance(tm, Rigid) and not tm.scale:
            assert float(p_new.s) == 0.9


# --------------------------------------------------------------------------------------------
# 2. general per-point metrics: stationarity and a global-ish check
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("d,with_lm", _cases([(3, True)], [2, 3], [False, True]))
def test_affine_metric_mstep_zeroes_grad_Q(d, with_lm):
    for seed in range(3):
        X, Y, st, Sigma, rng = _percov_problem(d, seed)
        lm = _landmarks(X, Y, rng) if with_lm else None
        tm = Affine()
        p0 = tm.init(Y, ())
        p = _update(tm, Anisotropic(), p0, (), Y, X, st, Sigma, {"lm": lm})
        Qf = lambda B, t: _Q(st.PA, st.PAX, lm, Y @ B.T + t)  # noqa: E731
        g0 = max(float(jnp.max(jnp.abs(g))) for g in jax.grad(Qf, (0, 1))(p0.B, p0.t))
        gB, gt = jax.grad(Qf, (0, 1))(p.B, p.t)
        assert g0 > 1e-2
        assert float(jnp.max(jnp.abs(gB))) < 1e-10 * g0
        assert float(jnp.max(jnp.abs(gt))) < 1e-10 * g0
        # a strictly convex quadratic: any perturbation increases Q
        q0 = float(Qf(p.B, p.t))
        for _ in range(3):
            dB, dt = rng.standard_normal((d, d)) * 1e-2, rng.standard_normal(d) * 1e-2
            assert float(Qf(p.B + dB, p.t + dt)) > q0


@pytest.mark.parametrize("d,scale,with_lm", _cases([(3, True, True)], [2, 3], [True, False],
                                                   [False, True]))
def test_rigid_metric_mstep_zeroes_grad_Q(d, scale, with_lm):
    k = d * (d - 1) // 2
    for seed in range(3):
        X, Y, st, Sigma, rng = _percov_problem(d, seed)
        lm = _landmarks(X, Y, rng) if with_lm else None
        tm = Rigid(scale=scale)
        aux = {"s_fixed": jnp.asarray(1.1)}
        p0 = _far_start(tm, Y, aux, d, rng)
        p = _update(tm, Anisotropic(), p0, aux, Y, X, st, Sigma, {"lm": lm})
        if not with_lm:  # the noise model does not matter (Isotropic: Procrustes on the old path)
            p_i = _update(tm, Isotropic(), p0, aux, Y, X, st, Sigma, {"lm": lm})
            for a, b in zip(p, p_i):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert float(jnp.linalg.det(p.R)) == pytest.approx(1.0, abs=1e-12)
        assert float(jnp.max(jnp.abs(p.R.T @ p.R - jnp.eye(d)))) < 1e-13

        # gradient in (rotation increment, log s, t) around the result
        Q_of = lambda v, p=p: _rigid_Q_local(scale, st.PA, st.PAX, lm, Y, p, v)  # noqa: E731
        zero = jnp.zeros(k + 1 + d)
        q, g = Q_of(zero)
        q0, g0 = Q_of(zero, p0)
        g0 = float(jnp.max(jnp.abs(g0)))
        assert g0 > 1e-2
        assert float(jnp.max(jnp.abs(g))) < 1e-9 * g0, g
        if not scale:
            assert float(p.s) == 1.1
        # a minimum, and below the start and random rotations (each with its best s, t)
        q = float(q)
        assert q <= float(q0)
        for _ in range(3):
            v = jnp.asarray(np.concatenate([1e-3 * rng.standard_normal(k), np.zeros(1 + d)]))
            assert float(Q_of(v)[0]) >= q - 1e-12 * abs(q)
        for _ in range(20):
            Rr = jnp.asarray(datasets.random_rotation(d, rng))
            qr = float(_Q_best_st_jit(st.PA, st.PAX, lm, Y, Rr, scale, p.s))
            assert q <= qr + 1e-10 * abs(q)


# --------------------------------------------------------------------------------------------
# 3. the rotation solver on a general quadratic form
# --------------------------------------------------------------------------------------------

def _random_R(d, rng):
    return jnp.asarray(datasets.random_rotation(d, rng))


@pytest.mark.parametrize("d", _cases([(3,)], [2, 3]))
def test_metric_quad_is_Q_up_to_a_constant(d):
    """q(R, s) + const = Q(R, s, t(R, s)) = min_t Q(R, s, t): the translation elimination and
    the row-major vec conventions of J, H, At."""
    X, Y, st, _, rng = _percov_problem(d, 0)
    md = rg._metric_quad(st.PA, st.PAX, Y)
    diffs = []
    for _ in range(5):
        R, s = _random_R(d, rng), float(rng.uniform(0.5, 2.0))
        a, b = rg._ab(R, md.q)
        t = md.tb - s * (md.Jt @ R.reshape(-1)) - s * (R @ md.c)
        T = s * (Y @ R.T) + t
        Qt = lambda t, s=s, R=R: _Q(st.PA, st.PAX, None, s * (Y @ R.T) + t)  # noqa: E731
        assert float(jnp.max(jnp.abs(jax.grad(Qt)(t)))) < 1e-10  # t(R, s) is the argmin
        diffs.append(float(_Q(st.PA, st.PAX, None, T)) - float(-s * a + 0.5 * s * s * b))
    np.testing.assert_allclose(diffs, diffs[0], rtol=0, atol=1e-10 * abs(diffs[0]))
    assert np.all(np.linalg.eigvalsh(np.asarray(md.q.H)) > -1e-10)


def _general_quads(d, rng):
    """A per-point-metric quad, a single-Sigma (pair) quad and a random PSD H with G = lam I."""
    _, Y, st, _, _ = _percov_problem(d, int(rng.integers(100)))
    out = [rg._metric_quad(st.PA, st.PAX, Y).q]
    G = rng.standard_normal((d, d))
    out.append(rg._pair_quad(jnp.asarray(rng.standard_normal((d, d))),
                             [jnp.asarray(spd(d, rng, 3.0))], [jnp.asarray(G @ G.T)], 0.0))
    F = rng.standard_normal((d * d, d * d))
    H = jnp.asarray(F @ F.T)
    out.append(rg._Quad(At=jnp.asarray(rng.standard_normal((d, d))), H=H,
                        G=jnp.linalg.eigvalsh(H)[-1] * jnp.eye(d * d), c=jnp.zeros(())))
    return out


@partial(jax.jit, static_argnums=(0,))
def _quad_checks(scale, q, R, R1):
    """(b(R1), the MM bound at R, _dq, q(R1) - q(R), _grad_hess, autodiff grad / Hessian)."""
    d = R.shape[0]
    k = d * (d - 1) // 2
    v, v1 = R.reshape(-1), R1.reshape(-1)
    b, b1 = rg._ab(R, q)[1], rg._ab(R1, q)[1]
    bound = b - 2.0 * v @ ((q.G - q.H) @ (v1 - v))
    qR = lambda R: rg._q_of(*rg._ab(R, q), scale, 0.8)  # noqa: E731

    def f(w):  # q(R J(w)), J = I + K + K^2/2
        K = _skew(w, d)
        return qR(R @ (jnp.eye(d) + K + 0.5 * K @ K))

    g, Hs = rg._grad_hess(R, q, scale, jnp.asarray(0.8))
    z = jnp.zeros(k)
    return (b1, bound, rg._dq(R, R1 - R, q, scale, 0.8), qR(R1) - qR(R), g, Hs,
            jax.grad(f)(z), jax.hessian(f)(z))


@pytest.mark.parametrize("d", _cases([(3,)], [2, 3]))
def test_mm_bound_and_derivatives_general_H(d):
    rng = np.random.default_rng(11 + d)
    for q in _general_quads(d, rng):
        for _ in range(4):
            R, R1 = _random_R(d, rng), _random_R(d, rng)
            for scale in (True, False):
                b1, bound, dq, dq_ref, g, Hs, g_ref, H_ref = _quad_checks(scale, q, R, R1)
                # b(R1) <= b(R) - 2 v^T (G - H) (v1 - v)  (the majoriser the MM step minimises)
                assert float(b1) <= float(bound) + 1e-10 * abs(float(bound))
                # _dq is q(R1) - q(R)
                assert float(dq) == pytest.approx(float(dq_ref), rel=1e-9, abs=1e-12)
                # gradient and Hessian of w -> q(R J(w))
                np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=1e-10,
                                           atol=1e-10)
                np.testing.assert_allclose(np.asarray(Hs), np.asarray(H_ref), rtol=1e-9,
                                           atol=1e-9)


_rot = jax.jit(rg._rotation_step, static_argnames=("scale", "n_inner"))


@partial(jax.jit, static_argnums=(0,))
def _q_rot_local(scale, q, R, w):
    d = R.shape[0]
    f = lambda w: rg._q_of(*rg._ab(R @ jax.scipy.linalg.expm(_skew(w, d)), q), scale, 0.8)  # noqa: E731
    return f(w), jax.grad(f)(w), jax.hessian(f)(w)


@pytest.mark.parametrize("d", _cases([(3,)], [2, 3]))
def test_rotation_solver_monotone_and_converged_general_H(d):
    rng = np.random.default_rng(5 + d)
    k = d * (d - 1) // 2
    for _ in range(3):
        for q in _general_quads(d, rng):
            for scale in (True, False):
                # a far start; with scale, one of a(R0) > 0 (where a <= 0, s(R) = 0 and q = 0
                # is flat: the M-step's Procrustes start, a >= 0, keeps it off that plateau)
                R0 = _random_R(d, rng)
                while scale and float(jnp.sum(R0 * q.At)) <= 0:
                    R0 = _random_R(d, rng)
                R, s, trace = _rot(R0, q, [R0], scale=scale, s_fixed=0.8, n_inner=40)
                trace = np.asarray(trace)
                assert np.all(np.diff(trace) <= 0.0), np.diff(trace)
                assert trace[-1] < trace[0] - 1e-3 * abs(trace[0])  # it does move
                assert float(jnp.linalg.det(R)) == pytest.approx(1.0, abs=1e-12)
                # converged: the Riemannian gradient of q(R expm(K(w)), s(.)) vanishes
                # and a local minimum (these synthetic problems may have several: a random
                # H or Omega adds cos 2 theta terms; the global check is in the M-step tests)
                qv, g, Hw = _q_rot_local(scale, q, R, jnp.zeros(k))
                assert float(jnp.max(jnp.abs(g))) < 1e-9 * max(1.0, abs(trace[0])), g
                assert trace[-1] == pytest.approx(float(qv), rel=1e-9, abs=1e-12)
                assert float(jnp.linalg.eigvalsh(Hw)[0]) > -1e-8 * max(1.0, abs(trace[0]))


# --------------------------------------------------------------------------------------------
# 4. jit, vmap, derivatives
# --------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_rigid_metric_update_vmaps():
    d = 3
    tm = Rigid()
    aux = {"s_fixed": jnp.asarray(1.0)}
    probs = [_percov_problem(d, seed) for seed in range(3)]
    sts = [p[2] for p in probs]
    Ys = jnp.stack([p[1] for p in probs])
    Xs = jnp.stack([p[0] for p in probs])
    PA = jnp.stack([s.PA for s in sts])
    PAX = jnp.stack([s.PAX for s in sts])
    rng = np.random.default_rng(0)
    R0 = jnp.stack([_random_R(d, rng) for _ in probs])

    def one(R0, Y, X, PA, PAX, st):
        p0 = tm.init(Y, aux)._replace(R=R0)
        return tm.update(p0, aux, Y, X, st._replace(PA=PA, PAX=PAX), jnp.eye(d), Anisotropic(),
                         {})

    st_b = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[s._replace(PA=None, PAX=None)
                                                           for s in sts])
    pb = jax.jit(jax.vmap(one))(R0, Ys, Xs, PA, PAX, st_b)
    for i, st in enumerate(sts):
        pi = jax.jit(one)(R0[i], Ys[i], Xs[i], PA[i], PAX[i], st)
        for a, b in zip(pi, pb):
            np.testing.assert_allclose(np.asarray(b[i]), np.asarray(a), rtol=0, atol=1e-11)


@pytest.mark.slow
@pytest.mark.parametrize("d", [2, 3])
def test_rigid_metric_jvp_matches_finite_differences(d):
    X, Y, st, Sigma, rng = _percov_problem(d, 4)
    tm = Rigid(n_inner=20)
    aux = {"s_fixed": jnp.asarray(1.0)}
    p0 = tm.init(Y, aux)
    c = jnp.asarray(rng.standard_normal((d, d)))

    @jax.jit
    def f(PAX, PA):
        p = tm.update(p0, aux, Y, X, st._replace(PA=PA, PAX=PAX), Sigma, Anisotropic(), {})
        return jnp.concatenate([(p.R * c).reshape(-1), p.s[None], p.t])

    V = jnp.asarray(rng.standard_normal(st.PAX.shape))
    W = jnp.asarray(rng.standard_normal(st.PA.shape))
    W = 0.1 * (W + jnp.swapaxes(W, 1, 2)) * st.PA  # keeps PA + eps W SPD
    _, jv = jax.jvp(f, (st.PAX, st.PA), (V, W))
    eps = 1e-6
    fd = (f(st.PAX + eps * V, st.PA + eps * W) - f(st.PAX - eps * V, st.PA - eps * W)) / (2 * eps)
    assert float(jnp.max(jnp.abs(jv))) > 1e-3
    np.testing.assert_allclose(np.asarray(jv), np.asarray(fd), rtol=1e-6, atol=1e-7)
    if d == 2:
        return
    # reverse mode (transposed jvp) agrees with it
    u = jnp.asarray(rng.standard_normal(jv.shape))
    gV, gW = jax.grad(lambda a, b: f(a, b) @ u, (0, 1))(st.PAX, st.PA)
    assert float(jnp.sum(gV * V) + jnp.sum(gW * W)) == pytest.approx(float(jv @ u), rel=1e-9)
