"""``transform(Z)`` streams the kernel product: equal to the dense formula, differentiable, and
its compiled memory does not grow with |Z| x M."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax.kernels import gaussian_kernel, kernel_matmul
from aniso_cpd_jax.transforms.nonrigid import Nonrigid, NonrigidFitted


@pytest.mark.parametrize("block,block_b", [(7, 11), (64, 1000), (1000, 5)])
def test_kernel_matmul_tiles_equal_dense_and_grad(block, block_b):
    rng = np.random.default_rng(0)
    A, B = jnp.asarray(rng.standard_normal((53, 3))), jnp.asarray(rng.standard_normal((41, 3)))
    V = jnp.asarray(rng.standard_normal((41, 2)))
    got = kernel_matmul(A, B, 1.3, V, block=block, block_b=block_b)
    ref = gaussian_kernel(A, B, 1.3) @ V
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-12, atol=1e-13)
    C = jnp.asarray(rng.standard_normal((53, 2)))
    f = lambda fn: jax.grad(lambda A, B, b, V: jnp.sum(fn(A, B, b, V) * C), argnums=(0, 1, 2, 3))  # noqa: E731
    g1 = f(lambda A, B, b, V: kernel_matmul(A, B, b, V, block=block, block_b=block_b))(A, B, 1.3, V)
    g2 = f(lambda A, B, b, V: gaussian_kernel(A, B, b) @ V)(A, B, 1.3, V)
    for a, b in zip(g1, g2):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("low_rank", [None, 20])
def test_transform_equals_dense_formula(low_rank):
    case = datasets.synthetic_case(80, seed=1)
    res = acpd.register(case.X, case.Y, low_rank=low_rank, max_iter=30, starts=("cold",))
    Z = np.random.default_rng(2).standard_normal((37, 3))
    f = res.frame
    Zn = (Z - np.asarray(f.y_mean)) / float(f.y_scale)
    Yn = (np.asarray(case.Y) - np.asarray(f.y_mean)) / float(f.y_scale)
    G = np.asarray(gaussian_kernel(jnp.asarray(Zn), jnp.asarray(Yn), 2.0))
    W = np.asarray(res.params.W)
    if low_rank is not None:
        Q = np.asarray(res.fitted.Q)
        W = Q @ (Q.T @ W)
    ref = (Zn + G @ W) * float(f.x_scale) + np.asarray(f.x_mean)
    np.testing.assert_allclose(np.asarray(res.transform(Z)), ref, rtol=1e-11, atol=1e-12)
    # the model points themselves are moved exactly as `moved`
    np.testing.assert_allclose(np.asarray(res.transform(case.Y)), np.asarray(res.moved),
                               atol=1e-10)
    # jit and grad through transform
    tr = jax.jit(lambda r, Z: r.transform(Z))
    loss = lambda Z: jnp.sum(tr(res, Z) ** 2)  # noqa: E731
    Z = jnp.asarray(Z)
    g = jax.grad(loss)(Z)
    # against central differences along a random direction, h = 1e-4 (rounding-limited: measured
    # 1.2e-9 relative exact, 7e-11 low-rank, up to 2e-9 over h = 1e-3 ... 1e-5 and three
    # directions); bound 2e-8, 10x above
    v = np.random.default_rng(10).standard_normal(Z.shape)
    v = jnp.asarray(v / np.linalg.norm(v))
    fd = float(central_difference(loss, Z, v, 1e-4))
    np.testing.assert_allclose(float(jnp.vdot(g, v)), fd, rtol=2e-8)


def test_transform_memory_does_not_grow_with_Z_times_M():
    """Compiled for |Z| = 100 000 new points and M = 20 000 model points (nothing allocated):
    the dense kernel would be 16 GB; the streamed product's temporaries stay below 64 MiB."""
    M, K = 20_000, 100_000
    sds = jax.ShapeDtypeStruct
    fitted = NonrigidFitted(Y=sds((M, 3), jnp.float64), W=sds((M, 3), jnp.float64),
                            beta=sds((), jnp.float64), Q=None)
    compiled = jax.jit(Nonrigid().apply_new).lower(fitted, sds((K, 3), jnp.float64)).compile()
    stats = compiled.memory_analysis()
    if stats is None:
        pytest.skip("this backend reports no memory analysis")
    assert stats.temp_size_in_bytes < 64 * 2**20, stats


@pytest.mark.parametrize("opts", [dict(), pytest.param(dict(low_rank=30), marks=pytest.mark.slow),
                                  dict(transform="rigid"),
                                  pytest.param(dict(transform="affine"), marks=pytest.mark.slow)])
def test_inverse_transform_round_trip(opts):
    case = datasets.synthetic_case(150, seed=1, amplitude=0.15)
    res = acpd.register(case.X, case.Y, max_iter=60, **opts)
    P = case.Y + 0.05 * np.random.default_rng(0).standard_normal(case.Y.shape)
    Z = res.transform(P)
    back, resid = res.inverse_transform(Z, return_residual=True)
    np.testing.assert_allclose(np.asarray(back), P, atol=1e-9)
    assert resid.shape == (len(P),) and float(np.max(np.asarray(resid))) < 1e-9
    # the residual is honest: one Newton step from z - v(z) is not converged yet
    if opts.get("transform", "nonrigid") == "nonrigid":
        _, r1 = res.inverse_transform(Z, iters=1, return_residual=True)
        assert float(np.max(np.asarray(r1))) > 1e3 * float(np.max(np.asarray(resid)))


def test_inverse_transform_gradient_and_validation():
    case = datasets.synthetic_case(120, seed=2, amplitude=0.15)
    res = acpd.register(case.X, case.Y, max_iter=60)
    Z = jnp.asarray(res.transform(case.Y))
    c = jax.random.normal(jax.random.PRNGKey(0), Z.shape)
    f = jax.jit(lambda Z: jnp.sum(res.inverse_transform(Z) * c))  # one compilation for grad/FD
    g = jax.grad(f)(Z)
    v = jax.random.normal(jax.random.PRNGKey(1), Z.shape)
    h = 1e-6
    fd = central_difference(f, Z, v, h)
    assert float(jnp.vdot(g, v)) == pytest.approx(float(fd), rel=1e-6)
    with pytest.raises(ValueError, match="iters"):
        res.inverse_transform(Z, iters=0)
    with pytest.raises(ValueError, match="Z"):
        res.inverse_transform(Z[:, :2])


@pytest.mark.slow
def test_nystrom_extension_is_the_factor_s_own_field(tmp_path):
    """A matrix-free rank-K kernel (M > 512) maps new points through its pivoted Cholesky
    factor's pivots: v(z) = G(z, Yp) A equals the Nystrom formula G(z, P) G(P, P)^-1 G(P, Y) V
    (dense NumPy), reproduces the fitted field at every model point, agrees with the exact
    kernel sum G(z, Y) V to the factor's truncation, and the inverse maps back."""
    case = datasets.synthetic_case(700, seed=4)
    res = acpd.register(case.X, case.Y, low_rank=15, max_iter=25, starts=("cold",))
    fit = res.fitted
    assert fit.A is not None and fit.Yp.shape == (64 + 15, 3)
    f = res.frame
    Yn = (np.asarray(case.Y) - np.asarray(f.y_mean)) / float(f.y_scale)
    Z = Yn[:200] + 0.05 * np.random.default_rng(3).standard_normal((200, 3))
    P = np.asarray(fit.Yp)
    gk = lambda a, b: np.asarray(gaussian_kernel(jnp.asarray(a), jnp.asarray(b), 2.0))  # noqa: E731
    Q, W = np.asarray(fit.Q), np.asarray(fit.W)
    V = Q @ (Q.T @ W)
    # dense Nystrom formula on the pivots (the solve in long double would not change it: the
    # pivots' kernel is well conditioned at this rank, cond < 1e9)
    ref = Z + gk(Z, P) @ np.linalg.solve(gk(P, P), gk(P, Yn) @ V)
    got = np.asarray(res.tmodel.apply_new(fit, jnp.asarray(Z)))
    np.testing.assert_allclose(got, ref, atol=1e-7)
    # at the model points it is the fitted field Q Lambda Q^T W (res.moved), to rounding
    np.testing.assert_allclose(np.asarray(res.transform(case.Y)), np.asarray(res.moved),
                               atol=1e-10)
    # the exact kernel sum differs from it only by the factor's truncation
    assert np.abs(got - (Z + gk(Z, Yn) @ V)).max() < 1e-5
    back, r = res.tmodel.inverse_new(fit, jnp.asarray(got))
    np.testing.assert_allclose(np.asarray(back), Z, atol=1e-9)
    assert float(jnp.max(r)) < 1e-10
    # a saved fit keeps its pivots and maps new points the same way
    res.save(tmp_path / "fit.npz")
    again = acpd.load_result(tmp_path / "fit.npz")
    assert again.fitted.A is not None
    Zy = np.asarray(case.Y)[:50] + 0.01
    np.testing.assert_array_equal(np.asarray(again.transform(Zy)), np.asarray(res.transform(Zy)))


def test_nystrom_factor_that_stopped_early_is_neutral_past_its_rank():
    """A wide kernel is resolved by few pivots: the factor stops before its width r, and the
    unused columns get coefficient 0 (their pivot index, 0, would otherwise count twice)."""
    from aniso_cpd_jax.kernels import nystrom_coefficients, nystrom_factor, pivoted_cholesky

    rng = np.random.default_rng(0)
    Y = jnp.asarray(rng.uniform(-0.5, 0.5, (600, 3)))
    F, err, piv, n = pivoted_cholesky(Y, 4.0, 80, 1e-13, pivots=True)
    assert int(n) < 80 and float(err) <= 1e-13
    Q = jnp.linalg.qr(F[:, : int(n)])[0][:, :5]
    L, FQ = nystrom_factor(F, piv, n, Q)
    A = nystrom_coefficients(L, FQ, jnp.ones((5, 3)))
    assert np.all(np.asarray(A)[int(n):] == 0.0) and np.all(np.isfinite(np.asarray(A)))
    # on the model points the expansion is F F^T Q 1 (the low-rank field)
    got = np.asarray(kernel_matmul(Y, Y[piv], 4.0, A))
    np.testing.assert_allclose(got, np.asarray(F @ (F.T @ (Q @ jnp.ones((5, 3))))), atol=1e-8)
