"""Matrix-free kernel factorisations and the fast exact M-W solve against dense references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax.kernels import factor_eig, gaussian_kernel, kernel_matmul, low_rank_eig, pivoted_cholesky
from aniso_cpd_jax.transforms import nonrigid as nr


def _unit(A):
    A = A - A.mean(0)
    return A / np.sqrt((A * A).sum(1).mean())


def _points(n=300, seed=0):
    return jnp.asarray(_unit(datasets.synthetic_case(n=n, seed=seed).Y))


def test_kernel_matmul_blocked():
    rng = np.random.default_rng(0)
    A, B = jnp.asarray(rng.standard_normal((37, 3))), jnp.asarray(rng.standard_normal((23, 3)))
    V = jnp.asarray(rng.standard_normal((23, 4)))
    ref = np.asarray(gaussian_kernel(A, B, 1.3)) @ np.asarray(V)
    for block in (1, 5, 37, 100):
        np.testing.assert_allclose(np.asarray(kernel_matmul(A, B, 1.3, V, block=block)), ref,
                                   rtol=1e-13, atol=1e-13)


def test_pivoted_cholesky_error_bound_and_padding():
    Y = _points(300)
    G = np.asarray(gaussian_kernel(Y, Y, 2.0))
    lmax = np.linalg.eigvalsh(G)[-1]
    F, err = pivoted_cholesky(Y, 2.0, 250, 1e-14)
    R = G - np.asarray(F) @ np.asarray(F).T
    assert float(err) <= 1e-14
    assert np.abs(R).max() <= 1e-12
    assert np.linalg.norm(R, 2) <= 1e-14 * lmax
    # rank cap reached: err reports the (larger) residual honestly
    F5, err5 = pivoted_cholesky(Y, 2.0, 5, 1e-14)
    R5 = G - np.asarray(F5) @ np.asarray(F5).T
    assert float(err5) > 1e-6
    np.testing.assert_allclose(float(err5), np.diag(R5).max(), rtol=1e-8)
    # invalid (padded) points get zero rows and do not change the others
    valid = jnp.arange(300) % 7 != 3
    Fv, _ = pivoted_cholesky(Y, 2.0, 250, 1e-14, valid=valid)
    assert np.all(np.asarray(Fv)[~np.asarray(valid)] == 0)
    v = np.asarray(valid)
    Gv = G[np.ix_(v, v)]
    Fvv = np.asarray(Fv)[v]
    assert np.abs(Gv - Fvv @ Fvv.T).max() <= 1e-12


def test_factor_eig_matches_dense_eigh():
    Y = _points(300)
    G = gaussian_kernel(Y, Y, 2.0)
    K = 20
    Qd, ld = low_rank_eig(G, K)
    F, _ = pivoted_cholesky(Y, 2.0, 2 * K + 64, 1e-14)
    Qf, lf = factor_eig(F, K)
    np.testing.assert_allclose(np.asarray(lf), np.asarray(ld), rtol=1e-10, atol=1e-12 * float(ld[0]))
    Gd = np.asarray(Qd * ld) @ np.asarray(Qd).T
    Gf = np.asarray(Qf * lf) @ np.asarray(Qf).T
    assert np.abs(Gd - Gf).max() <= 1e-9 * float(ld[0])
    np.testing.assert_allclose(np.asarray(Qf).T @ np.asarray(Qf), np.eye(K), atol=1e-12)


@pytest.mark.parametrize("shared", [False, True])
def test_factored_solve_equals_dense_solve(shared):
    """Woodbury on the resolved factor == a dense solve of (diag(P1) G + s_j I) w_j = b_j."""
    rng = np.random.default_rng(3)
    Y = _points(300, seed=2)
    M = Y.shape[0]
    G = gaussian_kernel(Y, Y, 2.0)
    F, err = pivoted_cholesky(Y, 2.0, 250, 1e-14)
    P1 = rng.uniform(0.0, 1.5, M)
    P1[::17] = 0.0  # model points with no posterior mass
    B = rng.standard_normal((M, 3)) * P1[:, None]
    shifts = np.array([3e-3, 3e-3, 3e-3]) if shared else np.array([2e-4, 1e-3, 5e-3])
    D = nr._Diag(jnp.asarray(P1), None, None)
    W = nr._solve_factored(F, D, jnp.asarray(B), jnp.asarray(shifts), shared)
    Gn = np.asarray(G)
    for j in range(3):
        ref = np.linalg.solve(P1[:, None] * Gn + shifts[j] * np.eye(M), B[:, j])
        # the dense system's own conditioning sets the scale of agreement
        np.testing.assert_allclose(np.asarray(W[:, j]), ref, rtol=0,
                                   atol=1e-9 * np.abs(ref).max())
    Wc = nr.Nonrigid._solve_full(G, D, jnp.asarray(B), jnp.asarray(shifts), shared)
    np.testing.assert_allclose(np.asarray(W), np.asarray(Wc), rtol=0,
                               atol=1e-9 * float(jnp.abs(Wc).max()))


@pytest.mark.slow
def test_exact_solve_fallback_and_derivative():
    """F not resolving G (ok=False) falls back to Cholesky; the JVP is that of the exact system."""
    rng = np.random.default_rng(4)
    Y = _points(200, seed=3)
    M = Y.shape[0]
    P1 = jnp.asarray(rng.uniform(0.2, 1.2, M))
    B = jnp.asarray(rng.standard_normal((M, 3)))
    s = jnp.asarray([1e-2, 2e-2, 4e-2])
    G = gaussian_kernel(Y, Y, 2.0)
    F_bad, err = pivoted_cholesky(Y, 2.0, 3, 1e-14)
    assert float(err) > 1e-14
    Wc = nr.Nonrigid._solve_full(G, nr._Diag(P1, None, None), B, s, False)
    Wb = nr._solve_exact(G, F_bad, err <= 1e-14, nr._Diag(P1, None, None), B, s, False)
    np.testing.assert_allclose(np.asarray(Wb), np.asarray(Wc), rtol=0, atol=1e-11 * float(jnp.abs(Wc).max()))
    F, err = pivoted_cholesky(Y, 2.0, 250, 1e-14)
    ok = err <= 1e-14
    assert bool(ok)
    # derivative w.r.t. beta (through G), P1, B and the shifts, against the dense Cholesky solve
    dP1 = jnp.asarray(rng.standard_normal(M))
    dB = jnp.asarray(rng.standard_normal((M, 3)))
    ds = jnp.asarray([1e-3, -2e-3, 1e-3])

    def exact(beta, P1, B, s):
        return nr._solve_exact(gaussian_kernel(Y, Y, beta), F, ok, nr._Diag(P1, None, None), B, s, False)

    def dense(beta, P1, B, s):
        return nr.Nonrigid._solve_full(gaussian_kernel(Y, Y, beta), nr._Diag(P1, None, None), B, s, False)

    args, tans = (2.0, P1, B, s), (0.1, dP1, dB, ds)
    _, t1 = jax.jvp(exact, args, tans)
    _, t2 = jax.jvp(dense, args, tans)
    np.testing.assert_allclose(np.asarray(t1), np.asarray(t2), rtol=0,
                               atol=1e-8 * float(jnp.abs(t2).max()))
    # reverse mode works through the custom_jvp (transposed tangent solve)
    g = jax.grad(lambda b: jnp.sum(exact(b, P1, B, s) ** 2))(2.0)
    gd = jax.grad(lambda b: jnp.sum(dense(b, P1, B, s) ** 2))(2.0)
    np.testing.assert_allclose(float(g), float(gd), rtol=1e-7)


def test_register_factored_path_matches_cholesky_path():
    """M = 600 >= FACTORED_MIN_M: register (factored exact solve) equals the same EM run with the
    d-Cholesky solve to well below the EM tolerance."""
    c = datasets.synthetic_case(n=600, seed=5, amplitude=0.06)
    X, Y = jnp.asarray(c.X), jnp.asarray(c.Y)
    from aniso_cpd_jax.em import run_em
    from aniso_cpd_jax.noise import NOISE_MODELS

    ones = jnp.ones(600)
    hyper = {k: jnp.asarray(v) for k, v in dict(beta=2.0, lam=2.0, w=0.0, tol=0.0).items()}

    class Dense(nr.Nonrigid):  # same model, prepare without the factor -> Cholesky every step
        def prepare(self, Y, y_weights, hyper):
            return {"G": nr.gaussian_kernel(Y, Y, hyper["beta"])}

    run = jax.jit(lambda X, Y, tm: run_em(X, Y, ones, ones, tm, NOISE_MODELS["anisotropic"],
                                         hyper, max_iter=15), static_argnums=2)
    a = run(X, Y, nr.Nonrigid())
    b = run(X, Y, Dense())
    assert "F" in a.aux and bool(a.aux["F_ok"])
    np.testing.assert_allclose(np.asarray(a.T), np.asarray(b.T), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(a.Sigma), np.asarray(b.Sigma), rtol=1e-8)
    np.testing.assert_allclose(np.asarray(a.history), np.asarray(b.history), rtol=1e-11)


@pytest.mark.slow
def test_low_rank_matrix_free_switch(monkeypatch):
    """Above DENSE_EIG_MAX_M, low_rank=K never forms G (pivoted Cholesky + QR) and gives the same
    registration as the dense eigh path (to the accuracy of the top-K eigenpairs)."""
    c = datasets.synthetic_case(n=300, seed=6, amplitude=0.06)
    r_dense = acpd.register(c.X, c.Y, low_rank=30, max_iter=20, tol=0.0)
    monkeypatch.setattr(nr, "DENSE_EIG_MAX_M", 100)
    jax.clear_caches()  # the transform model is a static option: drop the cached compilation
    r_free = acpd.register(c.X, c.Y, low_rank=30, max_iter=20, tol=0.0)
    jax.clear_caches()
    np.testing.assert_allclose(np.asarray(r_free.moved), np.asarray(r_dense.moved), rtol=0,
                               atol=1e-7 * np.abs(np.asarray(r_dense.moved)).max())
    np.testing.assert_allclose(np.asarray(r_free.history), np.asarray(r_dense.history), rtol=1e-9)


@pytest.mark.parametrize("w", [0.0, 0.1])
def test_estep_far_outlier_uses_exact_shift(w):
    """A point ~60 sigma from every model point: the column-max log-sum-exp keeps it finite and
    equal to the dense log-space reference (a |x|^2/2 bound shift would underflow here)."""
    from helpers import assert_estep_matches_reference
    from scipy.special import logsumexp

    from aniso_cpd_jax.estep import estep

    rng = np.random.default_rng(8)
    N, M, d = 23, 17, 3
    X = rng.standard_normal((N, d)) * 0.1
    T = X[:M] + 0.01 * rng.standard_normal((M, d))
    X[5] = [3.0, 0.0, 0.0]  # ~ 60 sigma away from every t_m
    Sigma = np.eye(d) * 0.0025
    # log-space dense reference (a plain one underflows to 0/0 for this point at w = 0)
    q = np.einsum("mni,ij,mnj->mn", X[None] - T[:, None], np.linalg.inv(Sigma), X[None] - T[:, None])
    logg = -0.5 * q - 0.5 * np.log((2 * np.pi) ** d * np.linalg.det(Sigma)) + np.log((1 - w) / M)
    terms = np.vstack([logg, np.full((1, N), np.log(w / N) if w > 0 else -np.inf)])
    lpx = logsumexp(terms, axis=0)
    P = np.exp(logg - lpx[None])
    ref = dict(P1=P.sum(1), Pt1=P.sum(0), PX=P @ X, Np=P.sum(), nll=-lpx.sum())
    L = jnp.linalg.cholesky(jnp.asarray(Sigma))
    for block in (None, 7):
        st = jax.jit(estep, static_argnames="block")(jnp.asarray(X), jnp.asarray(T), L,
                                                    jnp.asarray(w), jnp.ones(N), jnp.ones(M),
                                                    block=block)
        assert_estep_matches_reference(st, ref, rtol=1e-10)
