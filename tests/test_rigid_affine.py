"""Rigid (T = s R Y + t) and affine (T = B Y + t) registration, isotropic and anisotropic (issue 5)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_shared
from pycpd import AffineRegistration, RigidRegistration
from scipy.linalg import expm

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax.em import run_em, scatter
from aniso_cpd_jax.estep import estep
from aniso_cpd_jax.noise import Anisotropic, Diagonal, Isotropic
from aniso_cpd_jax.transforms import Affine, Rigid
from aniso_cpd_jax.transforms.rigid import procrustes, rigid_moments, rigid_rotation_step


def rot_deg(Ra, Rb):
    """Angle (degrees) of the rotation Ra^T Rb, d = 2 or 3."""
    Ra, Rb = np.asarray(Ra), np.asarray(Rb)
    d = Ra.shape[0]
    c = (np.trace(Ra.T @ Rb) - (d - 2)) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def rot2(a):
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def assert_monotone(res, rtol=1e-11):
    h = np.asarray(res.history)
    h = h[np.isfinite(h)]
    assert len(h) == int(res.n_iter)
    assert np.all(np.diff(h) <= rtol * np.abs(h[1:]) + 1e-11), np.max(np.diff(h))


# jitted once per static configuration (eager fori_loop / hessian would re-trace every call)
_step = jax.jit(rigid_rotation_step, static_argnames=("scale", "n_inner"))
_update = jax.jit(lambda tm, noise, p0, aux, Y, X, st, Sigma: tm.update(p0, aux, Y, X, st, Sigma,
                                                                        noise, {}),
                  static_argnums=(0, 1))


def spd(d, rng, spread=3.0):
    Q = datasets.random_rotation(d, rng)
    return Q @ np.diag(np.exp(rng.uniform(-spread, spread, d))) @ Q.T


# --------------------------------------------------------------------------------------------
# isotropic rigid / affine == pycpd
# --------------------------------------------------------------------------------------------

def _bunny_case():
    X = load_shared("pycpd/bunny_target.txt")
    Y0 = load_shared("pycpd/bunny_source.txt")  # = target + (1, 1, 1): rotate, scale, perturb
    rng = np.random.default_rng(0)
    R = datasets.rotation_from_euler(0.3, -0.2, 0.4)
    c = Y0.mean(0)
    Y = 1.2 * (Y0 - c) @ R.T + c + 0.01 * rng.standard_normal(Y0.shape)
    return X, Y


def _fish_case():
    rng = np.random.default_rng(1)
    Y = datasets.fish2d(80)
    X = 1.1 * datasets.fish2d(90) @ rot2(0.5).T + np.array([0.3, -0.2])
    X = X + 0.02 * rng.standard_normal(X.shape)
    X = np.concatenate([X, rng.uniform(-1.5, 1.5, (10, 2))])  # some outliers
    return X, Y


@pytest.mark.parametrize("case", ["bunny", "fish2d"])
@pytest.mark.parametrize("w", [0.0, 0.1])
def test_rigid_and_affine_equal_pycpd(case, w):
    X, Y = _bunny_case() if case == "bunny" else _fish_case()
    n = 40
    reg = RigidRegistration(X=X, Y=Y, max_iterations=n, tolerance=0.0, w=w)
    TY, (s, Rp, t) = reg.register()
    res = acpd.register(X, Y, transform="rigid", noise="isotropic", normalize=False, max_iter=n,
                        tol=0.0, w=w)
    assert int(res.n_iter) == n
    errs = [rel(res.moved, TY), rel(res.R, Rp.T), rel(res.s, s), rel(res.t, t.ravel()),
            rel(res.cov[0, 0], reg.sigma2), rel(res.cov, reg.sigma2 * np.eye(X.shape[1]))]
    assert max(errs) < 1e-8, errs
    assert np.linalg.det(np.asarray(res.R)) == pytest.approx(1.0, abs=1e-12)
    assert_monotone(res)

    reg = AffineRegistration(X=X, Y=Y, max_iterations=n, tolerance=0.0, w=w)
    TY, (B, t) = reg.register()
    res = acpd.register(X, Y, transform="affine", noise="isotropic", normalize=False, max_iter=n,
                        tol=0.0, w=w)
    errs = [rel(res.moved, TY), rel(res.B, B.T), rel(res.t, t.ravel()),
            rel(res.cov[0, 0], reg.sigma2)]
    assert max(errs) < 1e-8, errs
    assert_monotone(res)


# --------------------------------------------------------------------------------------------
# M-step optimality: jax.grad of Q is ~0 at the M-step's solution
# --------------------------------------------------------------------------------------------

def _mstep_problem(d, seed):
    """Realistic E-step statistics (partial overlap, outliers) and a random SPD Sigma."""
    rng = np.random.default_rng(seed)
    M, N = 40, 50
    Y = rng.standard_normal((M, d))
    R0 = datasets.random_rotation(d, rng)
    X = np.concatenate([1.3 * Y[:35] @ R0.T + 0.5 + 0.1 * rng.standard_normal((35, d)),
                        rng.standard_normal((N - 35, d))])
    Sigma = jnp.asarray(0.3 * spd(d, rng))
    X, Y = jnp.asarray(X), jnp.asarray(Y)
    T = Y @ jnp.asarray(datasets.random_rotation(d, rng)).T
    ones = lambda n: jnp.ones((n,))  # noqa: E731
    st = estep(X, T, jnp.linalg.cholesky(Sigma), jnp.asarray(0.1), ones(N), ones(M))
    return X, Y, st, Sigma, rng


def _Q(X, Y, st, Sigma, T):
    """Q up to terms constant in the transform: 1/2 tr(Sigma^-1 S(T))."""
    return 0.5 * jnp.sum(jnp.linalg.inv(Sigma) * scatter(X, T, st))


@jax.jit
def _Q_rigid(X, Y, st, Sigma, R, s, t):
    return _Q(X, Y, st, Sigma, s * (Y @ R.T) + t)


@jax.jit
def _Q_affine(X, Y, st, Sigma, B, t):
    return _Q(X, Y, st, Sigma, Y @ B.T + t)


_grad_rigid = jax.jit(jax.grad(_Q_rigid, argnums=(4, 5, 6)))
_grad_affine = jax.jit(jax.grad(_Q_affine, argnums=(4, 5)))


@pytest.mark.parametrize("d,scale", [(2, True), (3, True), (3, False)])
@pytest.mark.parametrize("kind", ["full", "diagonal", "isotropic"])
def test_rigid_mstep_is_stationary_and_monotone(d, scale, kind):
    # full and diagonal Sigma take the same (general) path, the Diagonal model's too
    noise = Isotropic() if kind == "isotropic" else Anisotropic()
    assert Diagonal().shared_shift == noise.shared_shift or kind == "isotropic"
    for seed in range(3):
        X, Y, st, Sigma, rng = _mstep_problem(d, seed)
        if kind == "diagonal":
            Sigma = jnp.diag(jnp.diag(Sigma))
        elif kind == "isotropic":
            Sigma = jnp.trace(Sigma) / d * jnp.eye(d)
        tm = Rigid(scale=scale)
        aux = {"s_fixed": jnp.asarray(0.9)}
        p0 = tm.init(Y, aux)._replace(R=jnp.asarray(datasets.random_rotation(d, rng)))  # far start
        p = _update(tm, noise, p0, aux, Y, X, st, Sigma)
        assert float(jnp.linalg.det(p.R)) == pytest.approx(1.0, abs=1e-12)
        assert float(jnp.max(jnp.abs(p.R.T @ p.R - jnp.eye(d)))) < 1e-13

        Q = lambda R, s, t: _Q_rigid(X, Y, st, Sigma, R, s, t)  # noqa: E731
        gR, gs, gt = _grad_rigid(X, Y, st, Sigma, p.R, p.s, p.t)
        scale_g = float(jnp.max(jnp.abs(gR)))  # Euclidean gradient: O(1), not ~0
        riem = p.R.T @ gR
        riem = 0.5 * (riem - riem.T)  # Riemannian gradient on SO(d) (body frame)
        assert scale_g > 1e-3
        assert float(jnp.max(jnp.abs(riem))) < 1e-9 * scale_g
        assert float(jnp.max(jnp.abs(gt))) < 1e-9 * scale_g
        if scale:
            assert abs(float(gs)) < 1e-9 * scale_g
        else:
            assert float(p.s) == 0.9
        # perturbing R along SO(d) (or s, t) never lowers Q: a minimum, not a saddle
        q0 = Q(p.R, p.s, p.t)
        for _ in range(5):
            K = rng.standard_normal((d, d)) * 1e-3
            Rk = p.R @ jnp.asarray(expm(K - K.T))
            assert Q(Rk, p.s, p.t) >= q0 - 1e-12 * abs(q0)

        if kind != "isotropic":
            # the inner solver: q never increases, and its trace is Q itself (up to a constant)
            Om = jnp.linalg.inv(Sigma)
            _, _, A, Syy, Sxx = rigid_moments(X, Y, st)
            R, s, trace = _step(p0.R, Om, A, Syy, scale=scale, s_fixed=0.9, n_inner=8)
            trace = np.asarray(trace)
            assert np.all(np.diff(trace) <= 0.0), np.diff(trace)
            mux, muy = (st.Pt1 @ X) / st.Np, (st.P1 @ Y) / st.Np
            Qend = Q(R, s, mux - s * (R @ muy))
            assert float(Qend) == pytest.approx(trace[-1] + 0.5 * float(jnp.sum(Om * Sxx)),
                                                rel=1e-10)


@pytest.mark.parametrize("d", [2, 3])
def test_rigid_inner_solver_monotone_hard_cases(d):
    """Strongly anisotropic Omega (condition up to e^10), random far starts: q never increases."""
    rng = np.random.default_rng(7)
    for _ in range(10):
        A = jnp.asarray(rng.standard_normal((d, d)))
        G = rng.standard_normal((d, d))
        Syy = jnp.asarray(G @ G.T + 0.1 * np.eye(d))
        Om = jnp.asarray(spd(d, rng, spread=5.0))
        R0 = jnp.asarray(datasets.random_rotation(d, rng))
        for scale in (True, False) if d == 3 else (True,):
            R, s, trace = _step(R0, Om, A, Syy, scale=scale, s_fixed=1.0, n_inner=8)
            assert np.all(np.diff(np.asarray(trace)) <= 0.0)
            assert float(jnp.linalg.det(R)) == pytest.approx(1.0, abs=1e-12)
            assert float(s) >= 0.0


def test_isotropic_omega_gives_procrustes():
    """With Omega = c I the general solver returns CPD's closed form (Procrustes of A)."""
    rng = np.random.default_rng(3)
    for d in (2, 3):
        A = jnp.asarray(rng.standard_normal((d, d)))
        Syy = jnp.eye(d) * 2.0
        R, s, _ = _step(jnp.eye(d), 3.0 * jnp.eye(d), A, Syy, scale=True, s_fixed=1.0, n_inner=8)
        Rp = procrustes(A)
        assert float(jnp.max(jnp.abs(R - Rp))) < 1e-12
        assert float(s) == pytest.approx(float(jnp.sum(A * Rp)) / 2.0 / d, rel=1e-12)


@pytest.mark.parametrize("d", [2, 3])
def test_affine_update_is_sigma_free_and_stationary(d):
    """Sigma drops out of the (B, t) update: grad of Q vanishes there for random SPD Sigma."""
    for seed in range(3):
        X, Y, st, Sigma, rng = _mstep_problem(d, seed)
        tm = Affine()
        p0 = tm.init(Y, ())
        p = _update(tm, Anisotropic(), p0, (), Y, X, st, Sigma)
        p_iso = _update(tm, Anisotropic(), p0, (), Y, X, st, jnp.eye(d))  # (noise is unused)
        assert float(jnp.max(jnp.abs(p.B - p_iso.B))) == 0.0
        for Sig in (Sigma, jnp.asarray(spd(d, rng, 4.0)), jnp.eye(d) * 0.01):
            gB, gt = _grad_affine(X, Y, st, Sig, p.B, p.t)
            g0 = _grad_affine(X, Y, st, Sig, p0.B, p0.t)[0]  # not ~0 elsewhere
            tol = 1e-10 * float(jnp.max(jnp.abs(g0)))
            assert float(jnp.max(jnp.abs(gB))) < tol and float(jnp.max(jnp.abs(gt))) < tol


# --------------------------------------------------------------------------------------------
# end to end: recovery, anisotropic advantage, equivariance, reflections, warm-up
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("noise", ["isotropic", pytest.param("anisotropic", marks=pytest.mark.slow)])
def test_recovers_known_similarity_from_clean_data(noise):
    # noise-free data drive Sigma to its floor (1e-10 sigma_0^2), where E-step rounding limits the
    # accuracy to ~1e-8 (relative): rotations to 1e-5 degrees
    rng = np.random.default_rng(2)
    # 3-D, with scale
    Y = datasets.blob(150, seed=3)
    R = datasets.rotation_from_euler(0.5, -0.3, 0.6)
    s, t = 1.3, np.array([0.5, -1.0, 2.0])
    X = (s * Y @ R.T + t)[rng.permutation(150)]
    res = acpd.register(X, Y, transform="rigid", noise=noise, max_iter=150, tol=1e-12)
    assert rot_deg(res.R, R) < 1e-5
    assert abs(float(res.s) - s) < 1e-8 and np.max(np.abs(np.asarray(res.t) - t)) < 1e-8
    Z = rng.standard_normal((7, 3))
    assert np.max(np.abs(np.asarray(res.transform(Z)) - (s * Z @ R.T + t))) < 1e-7
    assert np.max(np.abs(np.asarray(res.moved) - (s * Y @ R.T + t))) < 1e-7
    # (noise-free: Sigma reaches its floor, 1e-10 sigma_0^2, where E carries rounding ~1e-8 |E|;
    # monotonicity is checked on the noisy problems)
    if noise == "isotropic":
        return  # (the isotropic 2-D step is pycpd's, tested above)
    # 2-D, with scale
    Y2 = datasets.fish2d(80)
    X2 = (0.8 * Y2 @ rot2(1.0).T + np.array([0.3, -0.2]))[rng.permutation(80)]
    res = acpd.register(X2, Y2, transform="rigid", noise=noise, max_iter=150, tol=1e-12)
    assert rot_deg(res.R, rot2(1.0)) < 1e-5 and abs(float(res.s) - 0.8) < 1e-8
    assert np.max(np.abs(np.asarray(res.t) - [0.3, -0.2])) < 1e-8
    # 3-D, scale fixed (rotation within the basin of the scale-free model)
    R1 = datasets.rotation_from_euler(0.3, -0.15, 0.3)
    X1 = (Y @ R1.T + t)[rng.permutation(150)]
    res = acpd.register(X1, Y, transform="rigid", noise=noise, scale=False, max_iter=150,
                        tol=1e-12)
    assert rot_deg(res.R, R1) < 1e-5 and float(res.s) == pytest.approx(1.0, abs=1e-12)
    assert np.max(np.abs(np.asarray(res.t) - t)) < 1e-8
    # 2-D affine
    res = acpd.register(X2, Y2, transform="affine", noise=noise, max_iter=150, tol=1e-12)
    assert np.max(np.abs(np.asarray(res.B) - 0.8 * rot2(1.0))) < 1e-8
    assert np.max(np.abs(np.asarray(res.t) - [0.3, -0.2])) < 1e-8


def test_anisotropic_rigid_recovers_rotation_better(capsys):
    """Rotated anisotropic noise (std 0.005, 0.005, 0.08 of the RMS radius): rotation error."""
    rows = []
    for seed in range(5):
        rng = np.random.default_rng(seed)
        Y = datasets.blob(150, seed=seed)
        Y = Y - Y.mean(0)
        Y = Y / np.sqrt(np.mean(np.sum(Y**2, 1)))
        R = datasets.rotation_from_euler(*rng.uniform(-0.5, 0.5, 3))
        t = 0.3 * rng.standard_normal(3)
        noise_axes = datasets.random_rotation(3, rng)
        X = Y @ R.T + t + datasets.anisotropic_noise(150, (0.005, 0.005, 0.08), noise_axes,
                                                     seed=seed + 10)
        X = X[rng.permutation(150)]
        errs = []
        for noise in ("isotropic", "anisotropic"):
            res = acpd.register(X, Y, transform="rigid", noise=noise, max_iter=150, tol=1e-10)
            assert_monotone(res)
            errs.append(rot_deg(res.R, R))
        rows.append(errs)
    rows = np.array(rows)
    with capsys.disabled():
        print("\nrotation error (deg)  seed: isotropic  anisotropic")
        for i, (a, b) in enumerate(rows):
            print(f"  {i}: {a:.4f}  {b:.4f}")
        print(f"  mean: {rows[:, 0].mean():.4f}  {rows[:, 1].mean():.4f}")
    assert np.all(rows[:, 1] < rows[:, 0])
    assert rows[:, 1].mean() < 0.5 * rows[:, 0].mean()


@pytest.mark.parametrize("transform,noise", [("rigid", "isotropic"), ("rigid", "anisotropic"),
                                             ("affine", "anisotropic")])
def test_equivariant_under_rigid_motion_of_both_sets(transform, noise):
    rng = np.random.default_rng(5)
    Y = datasets.blob(150, seed=1)
    R = datasets.rotation_from_euler(0.2, 0.3, -0.4)
    X = 1.1 * Y @ R.T + 0.2 + datasets.anisotropic_noise(150, (0.01, 0.02, 0.06),
                                                         datasets.random_rotation(3, rng), seed=4)
    G, c = datasets.random_rotation(3, rng), rng.standard_normal(3)
    g = lambda Z: Z @ G.T + c  # noqa: E731
    kw = dict(transform=transform, noise=noise, max_iter=150, tol=1e-12)
    r1 = acpd.register(X, Y, **kw)
    r2 = acpd.register(g(X), g(Y), **kw)
    assert np.max(np.abs(np.asarray(r2.moved) - g(np.asarray(r1.moved)))) < 1e-7
    assert np.max(np.abs(np.asarray(r2.cov) - G @ np.asarray(r1.cov) @ G.T)) < 1e-9
    if transform == "rigid":
        assert np.max(np.abs(np.asarray(r2.R) - G @ np.asarray(r1.R) @ G.T)) < 1e-7
        assert float(r2.s) == pytest.approx(float(r1.s), rel=1e-9)
    else:
        assert np.max(np.abs(np.asarray(r2.B) - G @ np.asarray(r1.B) @ G.T)) < 1e-7


@pytest.mark.parametrize("noise,d", [("isotropic", 3), ("anisotropic", 3), ("anisotropic", 2)])
def test_mirror_image_never_gives_a_reflection(noise, d):
    """X is a mirror image of Y: the best orthogonal map is a reflection; R must stay in SO(d)."""
    rng = np.random.default_rng(4)
    Y = datasets.blob(150, seed=2) if d == 3 else datasets.fish2d(80)
    F = np.diag([1.0] * (d - 1) + [-1.0])
    X = Y @ F.T + 0.01 * rng.standard_normal(Y.shape)
    res = acpd.register(X, Y, transform="rigid", noise=noise, max_iter=150, tol=1e-12)
    assert np.linalg.det(np.asarray(res.R)) == pytest.approx(1.0, abs=1e-12)
    assert float(res.s) > 0
    assert_monotone(res)


def test_isotropic_warm_up():
    rng = np.random.default_rng(6)
    Y = datasets.blob(150, seed=1)
    X = Y @ datasets.rotation_from_euler(0.2, 0.1, 0.3).T + datasets.anisotropic_noise(
        150, (0.01, 0.01, 0.08), datasets.random_rotation(3, rng), seed=2)
    kw = dict(transform="rigid", noise="anisotropic", max_iter=150)
    # the engine hook: within 6 iterations the warm-up phase does not reach its convergence
    # test (relative change <= 1e-5 when tol = 0), so it lasts warm_iters
    Xj, Yj, one = jnp.asarray(X), jnp.asarray(Y), jnp.ones((150,))
    hyper = {"beta": 1.0, "lam": 1.0, "w": 0.0, "tol": 0.0}
    for warm_iters, iso in ((6, True), (3, False)):
        out = jax.jit(lambda X, Y: run_em(X, Y, one, one, Affine(), Anisotropic(), hyper,
                                          max_iter=6, warm_iters=warm_iters))(Xj, Yj)
        ev = np.linalg.eigvalsh(np.asarray(out.Sigma))
        assert (ev[-1] / ev[0] == pytest.approx(1.0, abs=1e-12)) == iso
        assert_monotone(out)
    # default: isotropic until that phase converges, then anisotropic; monotone across the switch
    r = acpd.register(X, Y, tol=1e-12, **kw)
    ev = np.linalg.eigvalsh(np.asarray(r.cov))
    assert ev[-1] / ev[0] > 10.0
    assert_monotone(r)
    # convergence is never declared during the warm-up: even a loose tol ends anisotropic
    r = acpd.register(X, Y, tol=1e-2, **kw)
    ev = np.linalg.eigvalsh(np.asarray(r.cov))
    assert bool(r.converged) and ev[-1] / ev[0] > 10.0


def test_warm_up_keeps_the_isotropic_basin():
    """90 degree rotations: without the warm-up the anisotropic model falls into wrong minima."""
    n_ok = {0: 0, None: 0}
    for seed in range(3):
        rng = np.random.default_rng(100 + seed)
        Y = datasets.blob(150, seed=seed)
        Y = (Y - Y.mean(0)) / np.sqrt(np.mean(np.sum((Y - Y.mean(0)) ** 2, 1)))
        ax = rng.standard_normal(3)
        R = expm(np.pi / 2 * np.cross(np.eye(3), ax / np.linalg.norm(ax)))
        X = Y @ R.T + datasets.anisotropic_noise(150, (0.01, 0.01, 0.15),
                                                 datasets.random_rotation(3, rng), seed=seed)
        for warm_iters in n_ok:
            r = acpd.register(X, Y, transform="rigid", noise="anisotropic", max_iter=150,
                              tol=1e-6, starts=acpd.Starts(warm_iters=warm_iters))
            n_ok[warm_iters] += rot_deg(r.R, R) < 1.0
    assert n_ok[None] == 3 and n_ok[0] <= 1, n_ok


def test_options_and_parameter_errors():
    Y = datasets.fish2d(80)
    X = Y + 0.1
    with pytest.raises(ValueError, match="scale"):
        acpd.register(X, Y, transform="affine", scale=False)
    with pytest.raises(ValueError, match="warm_iters"):
        acpd.register(X, Y, transform="rigid", starts=acpd.Starts(warm_iters=-1))
    res = acpd.register(X, Y, transform="affine", max_iter=150)
    with pytest.raises(AttributeError, match="R"):
        _ = res.R
    assert res.t.shape == (2,)
    assert set(acpd.TRANSFORMS) >= {"rigid", "affine", "nonrigid"}


def _rigid_param_sum(PX, Sig, X, Y, st, c):
    tm = Rigid()
    aux = {"s_fixed": jnp.ones((), X.dtype)}
    p = tm.update(tm.init(Y, aux), aux, Y, X, st._replace(PX=PX), Sig, Anisotropic(), {})
    return jnp.sum(p.R * c) + p.s + jnp.sum(p.t)


_rigid_param_sum_jit = jax.jit(_rigid_param_sum)
_rigid_param_sum_grad = jax.jit(jax.grad(_rigid_param_sum, argnums=(0, 1)))


@pytest.mark.parametrize("iso_sigma", [False, True])
def test_rigid_mstep_derivative_matches_finite_differences(iso_sigma):
    """The anisotropic rotation step's derivative (one Newton step at the solution, i.e. the
    implicit-function derivative of the argmin) is finite and matches central differences of the
    full inner solve -- also at an isotropic Sigma (the warm-up), where eigh / SVD derivatives
    would be degenerate."""
    X, Y, st, Sigma, rng = _mstep_problem(3, 0)
    if iso_sigma:
        Sigma = 0.2 * jnp.eye(3)
    c = jnp.asarray(rng.standard_normal((3, 3)))
    gP, gS = _rigid_param_sum_grad(st.PX, Sigma, X, Y, st, c)
    assert bool(jnp.all(jnp.isfinite(gP))) and bool(jnp.all(jnp.isfinite(gS)))
    V = jnp.asarray(rng.standard_normal(st.PX.shape))
    W = jnp.asarray(rng.standard_normal((3, 3)))
    W = W + W.T
    eps = 1e-6
    fp = _rigid_param_sum_jit(st.PX + eps * V, Sigma + eps * W, X, Y, st, c)
    fm = _rigid_param_sum_jit(st.PX - eps * V, Sigma - eps * W, X, Y, st, c)
    fd = (fp - fm) / (2 * eps)
    assert float(jnp.sum(gP * V) + jnp.sum(gS * W)) == pytest.approx(float(fd), rel=1e-6, abs=1e-8)
