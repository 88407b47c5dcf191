"""Landmarks (known correspondences, the Extended CPD prior) for every transform and noise model.

* the non-rigid isotropic run equals an independent NumPy ECPD iteration (the M-step system
  (d(P1 + s2/a P~1) G + lam s2 I) W = PX - d(P1) Y + s2/a (P~X - d(P~1) Y), duplicate pairs
  once, the standard sigma^2 update) to float64 rounding;
* each M-step with landmarks zeroes the gradient of Q + the landmark term (autodiff), for the
  non-rigid (exact, factored and low-rank solves), rigid and affine models, isotropic and full Sigma;
* validation, duplicates, K = 0, confidence 0, downsample, jit / vmap / register_batch / grad.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax.em import scatter
from aniso_cpd_jax.estep import EStats
from aniso_cpd_jax.landmarks import Landmarks, landmark_energy
from aniso_cpd_jax.noise import NOISE_MODELS
from aniso_cpd_jax.transforms import Affine, Nonrigid, Rigid
from aniso_cpd_jax.transforms import nonrigid as nr


def ecpd_reference(X, Y, yi, xi, alpha, beta, lam, w, iters):
    """Extended CPD (isotropic, unnormalised), written out in NumPy."""
    N, d = X.shape
    M = Y.shape[0]
    G = np.exp(-((Y[:, None] - Y[None]) ** 2).sum(-1) / (2 * beta**2))
    s2 = ((X[None] - Y[:, None]) ** 2).sum() / (d * M * N)
    pairs = np.unique(np.stack([yi, xi], 1), axis=0)  # the binary matrix P~: duplicates once
    P1t = np.zeros(M)
    np.add.at(P1t, pairs[:, 0], 1.0)
    PXt = np.zeros((M, d))
    np.add.at(PXt, pairs[:, 0], X[pairs[:, 1]])
    W = np.zeros((M, d))
    for _ in range(iters):
        T = Y + G @ W
        D2 = ((X[None] - T[:, None]) ** 2).sum(-1)
        num = np.exp(-D2 / (2 * s2))
        c = (2 * np.pi * s2) ** (d / 2) * w / (1 - w) * M / N
        P = num / (num.sum(0) + c)
        P1, Pt1, PX = P.sum(1), P.sum(0), P @ X
        Np = P1.sum()
        A = (P1 + s2 / alpha * P1t)[:, None] * G + lam * s2 * np.eye(M)
        rhs = PX - P1[:, None] * Y + s2 / alpha * (PXt - P1t[:, None] * Y)
        W = np.linalg.solve(A, rhs)
        T = Y + G @ W
        s2 = ((Pt1 * (X**2).sum(1)).sum() - 2 * (PX * T).sum()
              + (P1 * (T**2).sum(1)).sum()) / (Np * d)
    return T, s2


def _pair(n=60, seed=1, d=2, rotate=0.0, stds=(0.03, 0.08)):
    """Y, X = deform(Y) (+ rotation) + anisotropic noise, rows of X in Y's order (known truth)."""
    c = datasets.synthetic_case(n, stds=stds, seed=seed, shape="fish" if d == 2 else "blob",
                                amplitude=0.12)
    Y = np.asarray(c.Y)
    rng = np.random.default_rng(seed)
    truth = np.asarray(c.X_clean)
    if rotate:
        th = np.deg2rad(rotate)
        R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]) if d == 2 \
            else datasets.rotation_from_euler(0.0, 0.0, th)
        truth = truth @ R.T
    X = truth + datasets.anisotropic_noise(n, np.asarray(stds)[:d], seed=seed + 5)
    return X, Y, truth, rng


@pytest.mark.parametrize("alpha", [1e-8, 1e-2])
def test_nonrigid_isotropic_equals_ecpd(alpha):
    X, Y, _, _ = _pair()
    yi = np.array([0, 5, 17, 30, 5, 44])
    xi = np.array([0, 5, 17, 30, 5, 41])  # a repeated pair (counted once), a mismatched pair
    T, s2 = ecpd_reference(X, Y, yi, xi, alpha, 2.0, 2.0, 0.1, 30)
    r = acpd.register(X, Y, noise="isotropic", normalize=False, tol=0.0, max_iter=30, w=0.1,
                      landmarks=acpd.Landmarks(yi, xi, alpha=alpha))
    assert int(r.n_iter) == 30
    np.testing.assert_allclose(np.asarray(r.moved), T, atol=1e-11, rtol=0)
    np.testing.assert_allclose(float(r.cov[0, 0]), s2, rtol=1e-10)
    # and the landmarks matter: without them the answer is different
    r0 = acpd.register(X, Y, noise="isotropic", normalize=False, tol=0.0, max_iter=30, w=0.1)
    assert np.abs(np.asarray(r0.moved) - T).max() > 1e-3


@pytest.mark.slow
def test_history_monotone_and_landmarks_met():
    X, Y, truth, _ = _pair(rotate=20.0)
    yi = np.array([3, 20, 40, 55])
    for transform in ("nonrigid", "rigid", "affine"):
        for noise in ("isotropic", "anisotropic"):
            r = acpd.register(X, Y, transform=transform, noise=noise,
                              landmarks=acpd.Landmarks(yi, yi, alpha=1e-6))
            h = np.asarray(r.history)[: int(r.n_iter)]
            assert np.all(np.diff(h) <= 1e-9 * np.abs(h[0])), (transform, noise)
            if transform == "nonrigid":  # enough freedom to meet every landmark
                assert np.abs(np.asarray(r.moved)[yi] - X[yi]).max() < 2e-3, noise


def _stats(rng, M, N, X):
    P = rng.uniform(0.0, 1.0, (M, N)) ** 3
    P = P / P.sum(0, keepdims=True) * rng.uniform(0.4, 1.0, N)[None, :]
    return EStats(P1=jnp.asarray(P.sum(1)), Pt1=jnp.asarray(P.sum(0)), PX=jnp.asarray(P @ X),
                  Np=jnp.asarray(P.sum()), nll=jnp.asarray(0.0))


def _sigma(noise, rng, d):
    if noise == "isotropic":
        return 0.3 * np.eye(d)
    A = rng.standard_normal((d, d))
    return A @ A.T / d + 0.1 * np.eye(d)


def _lm(rng, M, d, K=4):
    idx = jnp.asarray(rng.choice(M, K, replace=False))
    return Landmarks(idx=idx, x=jnp.asarray(rng.standard_normal((K, d))),
                     w=jnp.asarray(rng.uniform(0.5, 3.0, K)))


def _small_problem(noise, seed, M=14, N=16, d=3):
    """Random X, Y, posterior statistics, Sigma and landmarks for the rigid / affine M-steps."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((N, d))
    Y = rng.standard_normal((M, d)) * 0.8 + 0.3
    st = _stats(rng, M, N, X)
    return X, Y, st, _sigma(noise, rng, d), _lm(rng, M, d)


def _Qlm(X, Y, Sigma, stats, lm, T_of, penalty=lambda p: 0.0):
    X, Y, Sigma = jnp.asarray(X), jnp.asarray(Y), jnp.asarray(Sigma)

    def Q(p):
        T = T_of(p)
        S = scatter(X, T, stats)
        return 0.5 * jnp.trace(jnp.linalg.solve(Sigma, S)) + penalty(p) + landmark_energy(T, lm)

    return Q


@pytest.mark.parametrize("noise", ["isotropic", "diagonal", "anisotropic"])
@pytest.mark.parametrize("low_rank", [None, 5])
def test_nonrigid_mstep_zeroes_grad_Q(noise, low_rank):
    rng = np.random.default_rng(3)
    M, N, d = 12, 15, 3
    X = rng.standard_normal((N, d))
    Y = rng.standard_normal((M, d)) * 0.8
    st = _stats(rng, M, N, X)
    Sigma = _sigma(noise, rng, d) if noise != "diagonal" else np.diag(rng.uniform(0.1, 0.6, d))
    lm = _lm(rng, M, d)
    hyper = {"beta": jnp.asarray(1.3), "lam": jnp.asarray(0.7), "lm": lm}
    tm = Nonrigid(low_rank=low_rank)
    aux = tm.prepare(jnp.asarray(Y), jnp.ones(M), hyper)
    p0 = tm.init(jnp.asarray(Y), aux)
    W = tm.update(p0, aux, jnp.asarray(Y), jnp.asarray(X), st, jnp.asarray(Sigma),
                  NOISE_MODELS[noise], hyper).W
    GW = lambda W: tm._GW(aux, W)  # noqa: E731
    Q = _Qlm(X, Y, Sigma, st, lm, lambda W: jnp.asarray(Y) + GW(W),
             lambda W: 0.5 * 0.7 * jnp.sum(W * GW(W)))
    g = jax.grad(Q)(W)
    # the gradient vanishes on the range of G (exactly zero for the exact kernel)
    gn = np.abs(np.asarray(GW(g) if low_rank else g)).max()
    assert gn < 1e-10, gn
    for _ in range(3):  # and Q rises under perturbation
        dW = jnp.asarray(rng.standard_normal(W.shape)) * 1e-3
        assert Q(W + dW) > Q(W)


@pytest.mark.parametrize("shared", [True, False])
def test_factored_solve_with_landmarks_equals_dense(shared):
    rng = np.random.default_rng(4)
    M, d = 40, 3
    Y = rng.standard_normal((M, d))
    G = jnp.asarray(np.exp(-((Y[:, None] - Y[None]) ** 2).sum(-1) / (2 * 1.5**2)))
    lamG, V = np.linalg.eigh(np.asarray(G))
    F = jnp.asarray(V * np.sqrt(np.maximum(lamG, 0)))  # exact factor G = F F^T
    P1 = jnp.asarray(rng.uniform(0.0, 1.0, M))
    Pl = jnp.zeros(M).at[jnp.array([1, 7, 9])].set(jnp.array([50.0, 3.0, 1e4]))
    c = jnp.full((d,), 0.4) if shared else jnp.asarray(rng.uniform(0.1, 1.0, d))
    D = nr._Diag(P1, Pl, c)
    B = jnp.asarray(rng.standard_normal((M, d)))
    s = 0.7 * c
    Wf = nr._solve_factored(F, D, B, s, shared)
    Wd = nr.Nonrigid._solve_full(G, D, B, s, shared)
    for j in range(d):  # and both solve the stated system
        r = (P1 + c[j] * Pl) * (G @ Wd[:, j]) + s[j] * Wd[:, j] - B[:, j]
        assert np.abs(np.asarray(r)).max() < 1e-9
    np.testing.assert_allclose(np.asarray(Wf), np.asarray(Wd), atol=1e-8)


@pytest.mark.parametrize("noise", ["isotropic", "anisotropic"])
@pytest.mark.parametrize("scale", [True, False])
def test_rigid_mstep_zeroes_grad_Q(noise, scale):
    X, Y, st, Sigma, lm = _small_problem(noise, 5)
    M = Y.shape[0]
    hyper = {"lm": lm, "scale_ratio": jnp.asarray(1.2)}
    tm = Rigid(scale=scale, n_inner=30)
    aux = tm.prepare(jnp.asarray(Y), jnp.ones(M), hyper)
    p = tm.update(tm.init(jnp.asarray(Y), aux), aux, jnp.asarray(Y), jnp.asarray(X), st,
                  jnp.asarray(Sigma), NOISE_MODELS[noise], hyper)
    Yj = jnp.asarray(Y)

    def T_of(v):  # (w rotation increment, log s, t) around the solution
        w, ls, t = v[:3], v[3], v[4:]
        K = jnp.array([[0, w[0], w[1]], [-w[0], 0, w[2]], [-w[1], -w[2], 0]])
        R = p.R @ jax.scipy.linalg.expm(K)
        s = p.s * jnp.exp(ls) if scale else p.s
        return s * (Yj @ R.T) + p.t + t

    Q = _Qlm(X, Y, Sigma, st, lm, T_of)
    g = jax.grad(Q)(jnp.zeros(7))
    assert np.abs(np.asarray(g)).max() < 1e-8, g
    assert np.isclose(float(jnp.linalg.det(p.R)), 1.0)


@pytest.mark.parametrize("noise", ["isotropic", "anisotropic"])
def test_affine_mstep_zeroes_grad_Q(noise):
    X, Y, st, Sigma, lm = _small_problem(noise, 6)
    hyper = {"lm": lm}
    tm = Affine()
    p = tm.update(tm.init(jnp.asarray(Y), ()), (), jnp.asarray(Y), jnp.asarray(X), st,
                  jnp.asarray(Sigma), NOISE_MODELS[noise], hyper)
    Yj = jnp.asarray(Y)
    Q = _Qlm(X, Y, Sigma, st, lm, lambda v: Yj @ v[0].T + v[1])
    gB, gt = jax.grad(Q)((p.B, p.t))
    assert max(np.abs(np.asarray(gB)).max(), np.abs(np.asarray(gt)).max()) < 1e-9


def test_validation_errors():
    X, Y, _, _ = _pair(n=30)
    bad = [
        ((np.array([0, 1]), np.array([0])), "same length"),
        ((np.array([0, 30]), np.array([0, 1])), r"\[0, 30\)"),
        ((np.array([-1, 1]), np.array([0, 1])), r"\[0, 30\)"),
        ((np.array([0.0, 1.0]), np.array([0, 1])), "integer"),
        ((np.array([[0, 1]]), np.array([0, 1])), "1-D"),
        ((np.array([0, 1]), np.array([0, 1]), np.array([1.0, -1.0])), "non-negative"),
        ((np.array([0, 1]), np.array([0, 1]), np.array([1.0])), "confidence"),
        (np.array([0, 1]), "expected"),
    ]
    for lms, msg in bad:
        with pytest.raises(ValueError, match=msg):
            acpd.register(X, Y, landmarks=lms, max_iter=3)
    for a in (0.0, -1.0, np.inf):
        with pytest.raises(ValueError, match="landmark_alpha"):
            acpd.register(X, Y, landmarks=acpd.Landmarks([0], [0], alpha=a), max_iter=3)


@pytest.mark.slow
def test_empty_duplicates_and_zero_confidence():
    X, Y, _, _ = _pair(n=30)
    kw = dict(noise="anisotropic", max_iter=5, tol=0.0, starts=("cold",))
    r0 = acpd.register(X, Y, **kw)
    re = acpd.register(X, Y, landmarks=(np.array([], int), np.array([], int)), **kw)
    np.testing.assert_array_equal(np.asarray(r0.moved), np.asarray(re.moved))
    a = acpd.register(X, Y, landmarks=acpd.Landmarks([2, 9], [2, 9], alpha=1e-4), **kw)
    b = acpd.register(X, Y, landmarks=acpd.Landmarks([2, 9, 2, 9, 9], [2, 9, 2, 9, 9], alpha=1e-4),
                      **kw)
    np.testing.assert_allclose(np.asarray(a.moved), np.asarray(b.moved), atol=1e-12)
    # pair order does not matter; a confidence-0 pair is no pair
    c = acpd.register(X, Y, landmarks=acpd.Landmarks([9, 2, 25], [9, 2, 26], [1.0, 1.0, 0.0],
                                                     alpha=1e-4), **kw)
    np.testing.assert_allclose(np.asarray(a.moved), np.asarray(c.moved), atol=1e-12)


@pytest.mark.slow
def test_alpha_is_in_x_units():
    """Scaling the data by k with alpha scaled by k^2 gives the same registration (normalised)."""
    X, Y, _, _ = _pair(n=40)
    lms = ([2, 9, 30], [2, 9, 30])
    kw = dict(transform="rigid", noise="anisotropic", max_iter=40, tol=0.0)
    a = acpd.register(X, Y, landmarks=acpd.Landmarks(*lms, alpha=1e-3), **kw)
    b = acpd.register(10.0 * X, Y, landmarks=acpd.Landmarks(*lms, alpha=1e-1), **kw)
    np.testing.assert_allclose(10.0 * np.asarray(a.moved), np.asarray(b.moved), atol=1e-9)


@pytest.mark.slow
def test_downsample_keeps_landmark_points():
    X, Y, _, _ = _pair(n=200)
    yi = np.array([3, 50, 120, 199])
    r = acpd.register(X, Y, downsample=60, landmarks=acpd.Landmarks(yi, yi, alpha=1e-6),
                      max_iter=40)
    kept = set(np.asarray(r.y_index).tolist())
    assert set(yi.tolist()) <= kept
    assert np.abs(np.asarray(r.moved)[yi] - X[yi]).max() < 5e-3
    with pytest.raises(ValueError, match="downsample"):
        acpd.register(X, Y, downsample=3, landmarks=(yi, yi), max_iter=3)


@pytest.mark.slow
def test_jit_vmap_batch_and_grad():
    X, Y, _, _ = _pair(n=40)
    kw = dict(transform="nonrigid", noise="anisotropic", max_iter=25, tol=0.0)
    yi = jnp.array([2, 9, 30])
    f = jax.jit(lambda X, a: acpd.register(X, Y, landmarks=acpd.Landmarks(yi, yi, alpha=a),
                                           **kw).moved)
    ref = acpd.register(X, Y, landmarks=acpd.Landmarks(yi, yi, alpha=1e-3), **kw)
    np.testing.assert_allclose(np.asarray(f(jnp.asarray(X), 1e-3)), np.asarray(ref.moved),
                               atol=1e-10)
    # vmap over per-item landmark sets (traced indices)
    Xs = jnp.stack([jnp.asarray(X), jnp.asarray(X) + 0.01])
    lms = jnp.array([[2, 9, 30], [5, 9, 11]])
    g = jax.vmap(lambda X, i: acpd.register(X, Y, landmarks=acpd.Landmarks(i, i, alpha=1e-3),
                                            **kw).moved)
    out = g(Xs, lms)
    for b in range(2):
        one = acpd.register(np.asarray(Xs[b]), Y,
                            landmarks=acpd.Landmarks(np.asarray(lms[b]), np.asarray(lms[b]), alpha=1e-3),
                            **kw)
        np.testing.assert_allclose(np.asarray(out[b]), np.asarray(one.moved), atol=1e-10)
    # register_batch: ragged landmark lists are padded with confidence-0 pairs
    items = [acpd.Landmarks([2, 9, 30], [2, 9, 30], alpha=1e-3),
             acpd.Landmarks([5], [7], alpha=1e-3)]
    res = acpd.register_batch([X, X[:35]], [Y, Y[:38]], landmarks=items, **kw)
    for b, (Xb, Yb, l) in enumerate([(X, Y, items[0]), (X[:35], Y[:38], items[1])]):
        one = acpd.register(Xb, Yb, landmarks=l, **kw)
        np.testing.assert_allclose(np.asarray(res[b].moved), np.asarray(one.moved), atol=1e-9)
    # gradient with respect to the data and to alpha (implicit), against finite differences
    # a fixed 300 iterations (far past convergence, which takes ~70) and one start: with a
    # stopping test, rounding moved one finite-difference evaluation across it (69 against 70
    # iterations, measured), a jump the differences divide by 2h; a single start keeps the
    # choice between two starts at the same optimum out of it too
    kwc = dict(kw, tol=0.0, max_iter=300, starts=("cold",))
    loss = lambda X, la: jnp.sum(acpd.register(  # noqa: E731
        X, Y, landmarks=acpd.Landmarks(yi, yi, alpha=jnp.exp(la)), **kwc).moved[:5] ** 2)
    la = float(np.log(1e-2))
    gX, ga = jax.grad(loss, argnums=(0, 1))(jnp.asarray(X), la)
    h = 1e-5
    fd = (loss(jnp.asarray(X), la + h) - loss(jnp.asarray(X), la - h)) / (2 * h)
    np.testing.assert_allclose(float(ga), float(fd), rtol=1e-4, atol=1e-8)
    E = np.zeros_like(X)
    E[2, 0] = 1.0
    fdx = central_difference(lambda X: loss(X, la), jnp.asarray(X), E, h)
    np.testing.assert_allclose(float(gX[2, 0]), float(fdx), rtol=1e-4, atol=1e-8)


@pytest.mark.slow
def test_float32_runs():
    X, Y, _, _ = _pair(n=40)
    r = acpd.register(X.astype(np.float32), Y.astype(np.float32),
                      landmarks=acpd.Landmarks([2, 9], [2, 9], alpha=1e-3), max_iter=30)
    assert r.moved.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(r.moved)))
    r64 = acpd.register(X, Y, landmarks=acpd.Landmarks([2, 9], [2, 9], alpha=1e-3), max_iter=30)
    assert np.abs(np.asarray(r.moved) - np.asarray(r64.moved)).max() < 1e-3


def test_traced_bad_pairs_are_dropped():
    """Under jit the boundary cannot check indices: out-of-range pairs and negative confidences
    get weight 0 (never wrapped or clamped onto another point)."""
    X, Y, _, _ = _pair(n=30)
    kw = dict(noise="anisotropic", max_iter=6, tol=0.0, starts=("cold",))
    ref = acpd.register(X, Y, landmarks=acpd.Landmarks([2, 9], [2, 9], alpha=1e-3), **kw)
    f = jax.jit(lambda yi, xi, c: acpd.register(X, Y, landmarks=acpd.Landmarks(yi, xi, c, alpha=1e-3),
                                                **kw).moved)
    out = f(jnp.array([2, 9, 100, -1, 5]), jnp.array([2, 9, 3, 4, 5]),
            jnp.array([1.0, 1.0, 1.0, 1.0, -5.0]))
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref.moved), atol=1e-12)


@pytest.mark.slow
def test_batch_downsample_with_landmarks_equals_single():
    X, Y, _, _ = _pair(n=60)
    kw = dict(max_iter=15, tol=0.0, downsample=30)
    lms = [acpd.Landmarks([2, 9, 40], [2, 9, 40], alpha=1e-3), acpd.Landmarks([5], [5], alpha=1e-3)]
    res = acpd.register_batch([X, X], [Y, Y], landmarks=lms, **kw)
    for b in range(2):
        one = acpd.register(X, Y, landmarks=lms[b], **kw)
        np.testing.assert_array_equal(np.asarray(res[b].y_index), np.asarray(one.y_index))
        np.testing.assert_allclose(np.asarray(res[b].moved), np.asarray(one.moved), atol=1e-9)
