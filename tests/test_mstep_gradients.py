"""The closed-form M-steps are the exact minimisers of the EM surrogate Q.

Q(W, Sigma) = 1/2 tr(Sigma^-1 S(W)) + 1/2 N_P log|Sigma| + lam/2 tr(W^T G W), with S from
``aniso_cpd_jax.em.scatter`` and G (or its rank-K truncation) built independently here in NumPy.
For random posteriors, ``jax.grad`` of Q vanishes at ``Nonrigid.update`` (w.r.t. W, Sigma fixed)
and at ``NoiseModel.update`` (w.r.t. Sigma in the model's family, W fixed), and Q rises under
random perturbations of either solution.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aniso_cpd_jax.em import scatter
from aniso_cpd_jax.estep import EStats
from aniso_cpd_jax.noise import NOISE_MODELS
from aniso_cpd_jax.transforms.nonrigid import Nonrigid, NonrigidParams

NOISES = ("isotropic", "diagonal", "anisotropic")
RANKS = (None, 5)


def _kernel_np(Y, beta, K=None):
    D2 = np.sum((Y[:, None, :] - Y[None, :, :]) ** 2, -1)
    G = np.exp(-D2 / (2 * beta**2))
    if K is None:
        return G
    lam, V = np.linalg.eigh(G)
    lam, V = lam[::-1][:K], V[:, ::-1][:, :K]
    return (V * lam) @ V.T


def _problem(seed, d=3, M=12, N=15, zero_rows=False):
    """Random points and random (sub-stochastic) posteriors P (M x N)."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((N, d))
    Y = rng.standard_normal((M, d)) * 0.8 + 0.1
    P = rng.uniform(0.0, 1.0, (M, N)) ** 3
    if zero_rows:  # some model points with no posterior mass (P1_m = 0)
        P[:2] = 0.0
    P = P / P.sum(0, keepdims=True) * rng.uniform(0.4, 1.0, N)[None, :]
    stats = EStats(P1=jnp.asarray(P.sum(1)), Pt1=jnp.asarray(P.sum(0)), PX=jnp.asarray(P @ X),
                   Np=jnp.asarray(P.sum()), nll=jnp.asarray(0.0))
    return rng, X, Y, P, stats


def _sigma_in_family(noise, rng, d):
    if noise == "isotropic":
        return 0.3 * np.eye(d)
    if noise == "diagonal":
        return np.diag(rng.uniform(0.1, 0.6, d))
    A = rng.standard_normal((d, d))
    return A @ A.T / d + 0.1 * np.eye(d)


def _Q(X, Y, G, lam, stats):
    X, Y, G = jnp.asarray(X), jnp.asarray(Y), jnp.asarray(G)

    def Q(W, Sigma):
        T = Y + G @ W
        S = scatter(X, T, stats)
        _, logdet = jnp.linalg.slogdet(Sigma)
        return (0.5 * jnp.trace(jnp.linalg.solve(Sigma, S)) + 0.5 * stats.Np * logdet
                + 0.5 * lam * jnp.sum(W * (G @ W)))

    return Q


def _setup(noise, low_rank, seed, d=3, zero_rows=False):
    rng, X, Y, P, stats = _problem(seed, d=d, zero_rows=zero_rows)
    beta, lam = 1.3, 0.7
    hyper = {"beta": jnp.asarray(beta), "lam": jnp.asarray(lam), "w": jnp.asarray(0.0),
             "tol": jnp.asarray(0.0)}
    tm = Nonrigid(low_rank=low_rank)
    aux = tm.prepare(jnp.asarray(Y), jnp.ones(len(Y)), hyper)
    G = _kernel_np(Y, beta, low_rank)
    return rng, X, Y, P, stats, hyper, tm, aux, G, lam


def test_scatter_equals_dense_sum():
    rng, X, Y, P, stats = _problem(0)
    T = Y + 0.1 * rng.standard_normal(Y.shape)
    Z = X[None, :, :] - T[:, None, :]  # (M, N, d)
    S_ref = np.einsum("mn,mni,mnj->ij", P, Z, Z)
    S = np.asarray(scatter(jnp.asarray(X), jnp.asarray(T), stats))
    np.testing.assert_allclose(S, S_ref, rtol=1e-12, atol=1e-12 * np.abs(S_ref).max())


@pytest.mark.parametrize("low_rank", RANKS)
@pytest.mark.parametrize("noise", NOISES)
@pytest.mark.parametrize("seed", [0, 1])
def test_grad_W_vanishes_at_MW_solution(noise, low_rank, seed):
    rng, X, Y, P, stats, hyper, tm, aux, G, lam = _setup(noise, low_rank, seed,
                                                        zero_rows=(seed == 1))
    d = X.shape[1]
    Sigma = jnp.asarray(_sigma_in_family(noise, rng, d))
    nm = NOISE_MODELS[noise]
    W0 = NonrigidParams(W=jnp.zeros_like(jnp.asarray(Y)))
    W = tm.update(W0, aux, jnp.asarray(Y), jnp.asarray(X), stats, Sigma, nm, hyper).W
    # the library's T and penalty agree with the independently built (rank-K) kernel
    np.testing.assert_allclose(np.asarray(tm.apply(NonrigidParams(W), aux, jnp.asarray(Y))),
                               Y + G @ np.asarray(W), rtol=1e-10, atol=1e-10)
    Q = _Q(X, Y, G, lam, stats)
    gW = jax.grad(Q, argnums=0)
    g_star = np.asarray(gW(W, Sigma))
    g_ref = np.asarray(gW(jnp.zeros_like(W), Sigma))  # gradient scale away from the optimum
    assert np.linalg.norm(g_ref) > 1e-3
    assert np.linalg.norm(g_star) <= 1e-9 * np.linalg.norm(g_ref)
    # Sylvester form (paper Alg. 1) on the range of G: G [diag(P1) G W + lam W Sigma - B] = 0
    P1 = np.asarray(stats.P1)
    B = np.asarray(stats.PX) - P1[:, None] * Y
    Wn = np.asarray(W)
    R = G @ (P1[:, None] * (G @ Wn) + lam * Wn @ np.asarray(Sigma) - B)
    assert np.abs(R).max() <= 1e-9 * np.abs(G @ B).max()
    # Q rises along random perturbations (Q is a convex quadratic in W)
    q0 = float(Q(W, Sigma))
    for _ in range(5):
        D = rng.standard_normal(W.shape)
        for eps in (1e-3, 1e-1):
            assert float(Q(W + eps * D, Sigma)) > q0


@pytest.mark.parametrize("low_rank", RANKS)
@pytest.mark.parametrize("noise", NOISES)
@pytest.mark.parametrize("d", [2, 3])
def test_grad_Sigma_vanishes_at_MCov_solution(noise, low_rank, d):
    rng, X, Y, P, stats, hyper, tm, aux, G, lam = _setup(noise, low_rank, 10 + d, d=d)
    W = jnp.asarray(0.2 * rng.standard_normal(Y.shape))
    T = jnp.asarray(Y) + jnp.asarray(G) @ W
    nm = NOISE_MODELS[noise]
    S = scatter(jnp.asarray(X), T, stats)
    Sig = nm.update(S, stats.Np, 0.0)
    Q = _Q(X, Y, G, lam, stats)

    # symmetric parametrisations restricted to the model's family, centred at the solution
    if noise == "isotropic":
        par = lambda a: Sig + a * jnp.eye(d)  # noqa: E731
        a0 = jnp.zeros(())
    elif noise == "diagonal":
        par = lambda a: Sig + jnp.diag(a)  # noqa: E731
        a0 = jnp.zeros((d,))
    else:
        par = lambda A: Sig + 0.5 * (A + A.T)  # noqa: E731
        a0 = jnp.zeros((d, d))
    g = np.asarray(jax.grad(lambda a: Q(W, par(a)))(a0))
    scale = 0.5 * float(stats.Np) * np.linalg.norm(np.linalg.inv(np.asarray(Sig)))
    assert np.linalg.norm(g) <= 1e-10 * scale

    # the same check with a Cholesky parametrisation Sigma = L L^T (full model only)
    if noise == "anisotropic":
        L0 = jnp.linalg.cholesky(Sig)
        gL = np.asarray(jax.grad(lambda L: Q(W, L @ L.T))(L0))
        assert np.linalg.norm(gL) <= 1e-10 * scale * np.linalg.norm(np.asarray(L0))

    # for the restricted families, the unrestricted gradient is NOT zero (S is anisotropic):
    # the check above is specific to the family
    gfull = np.asarray(jax.grad(lambda A: Q(W, Sig + 0.5 * (A + A.T)))(jnp.zeros((d, d))))
    if noise != "anisotropic":
        assert np.linalg.norm(gfull) > 1e-4 * scale

    # Q rises under random perturbations within the family (kept SPD)
    q0 = float(Q(W, Sig))
    lmin = float(np.linalg.eigvalsh(np.asarray(Sig)).min())
    for _ in range(5):
        if noise == "isotropic":
            dirs = [jnp.asarray(rng.choice([-1.0, 1.0]))]
        elif noise == "diagonal":
            dirs = [jnp.asarray(rng.standard_normal(d))]
        else:
            dirs = [jnp.asarray(rng.standard_normal((d, d)))]
        for Dd in dirs:
            nrm = float(jnp.linalg.norm(Dd))
            for eps in (1e-3, 0.3):
                assert float(Q(W, par(eps * lmin / nrm * Dd))) > q0


def test_anisotropic_floor_is_constrained_minimiser():
    """With the eigenvalue floor active, the clipped Sigma satisfies the KKT conditions of
    min Q over {Sigma >= f I}: zero gradient on free eigen-directions, dQ/dlam > 0 on clipped."""
    rng, X, Y, P, stats = _problem(3)
    # make the data nearly planar so one eigenvalue of S/N_P is tiny
    X = X.copy()
    X[:, 2] *= 1e-3
    Y = Y.copy()
    Y[:, 2] *= 1e-3
    stats = stats._replace(PX=jnp.asarray(P @ X))
    T = jnp.asarray(Y)
    S = scatter(jnp.asarray(X), T, stats)
    ev_free = np.linalg.eigvalsh(np.asarray(S) / float(stats.Np))
    f = 10 * ev_free[0]
    assert f < ev_free[1]
    Sig = np.asarray(NOISE_MODELS["anisotropic"].update(S, stats.Np, f))
    lam, U = np.linalg.eigh(Sig)
    np.testing.assert_allclose(lam[0], f, rtol=1e-12)
    Q = _Q(X, Y, np.zeros((len(Y), len(Y))), 0.0, stats)
    W = jnp.zeros_like(T)
    Uj = jnp.asarray(U)
    gl = np.asarray(jax.grad(lambda l: Q(W, (Uj * l) @ Uj.T))(jnp.asarray(lam)))
    scale = float(stats.Np) / lam
    assert abs(gl[1]) <= 1e-10 * scale[1] and abs(gl[2]) <= 1e-10 * scale[2]
    assert gl[0] > 0.1 * scale[0]  # raising the clipped eigenvalue further increases Q
