"""aniso_cpd_jax.linalg: SPD solve / eigh primitives (values, derivatives, batching rules) and the
batch-uniform predicate."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from aniso_cpd_jax.linalg import batch_all, spd_solve, sym_eigh

rng = np.random.default_rng(0)


def _spd(n, *batch):
    A = rng.standard_normal(batch + (n, n))
    return jnp.asarray(A @ np.swapaxes(A, -1, -2) + n * np.eye(n))


def test_spd_solve_values_and_batching_rules():
    A, b = _spd(6), jnp.asarray(rng.standard_normal((6, 2)))
    np.testing.assert_allclose(spd_solve(A, b), np.linalg.solve(A, b), atol=1e-13)
    np.testing.assert_allclose(spd_solve(A, b[:, 0]), np.linalg.solve(A, b[:, 0]), atol=1e-13)
    As, bs = _spd(6, 3), jnp.asarray(rng.standard_normal((3, 6, 2)))
    ref = np.linalg.solve(As, bs)
    np.testing.assert_allclose(jax.vmap(spd_solve)(As, bs), ref, atol=1e-13)
    np.testing.assert_allclose(jax.vmap(spd_solve, (None, 0))(A, bs), np.linalg.solve(A, bs), atol=1e-13)
    np.testing.assert_allclose(jax.vmap(spd_solve, (0, None))(As, b), np.linalg.solve(As, b), atol=1e-13)
    # batch axis not in front, nested vmap (two batch dims), shared matrix under nested vmap
    np.testing.assert_allclose(jax.vmap(spd_solve, (0, 2), 1)(As, jnp.moveaxis(bs, 0, 2)),
                               np.moveaxis(ref, 0, 1), atol=1e-13)
    A2, b2 = _spd(5, 2, 3), jnp.asarray(rng.standard_normal((2, 3, 5, 1)))
    np.testing.assert_allclose(jax.vmap(jax.vmap(spd_solve))(A2, b2), np.linalg.solve(A2, b2), atol=1e-13)
    np.testing.assert_allclose(jax.vmap(jax.vmap(spd_solve, (None, 0)), (None, 0))(A2[0, 0], b2),
                               np.linalg.solve(A2[0, 0], b2), atol=1e-13)
    np.testing.assert_allclose(jax.jit(jax.vmap(spd_solve))(As, bs), ref, atol=1e-13)


def test_spd_solve_derivatives_equal_generic_solve():
    A, b = _spd(5), jnp.asarray(rng.standard_normal((5, 2)))
    f = lambda A, b: jnp.sum(jnp.sin(spd_solve(A, b)))  # noqa: E731
    g = lambda A, b: jnp.sum(jnp.sin(jnp.linalg.solve(A, b)))  # noqa: E731
    for a, r in zip(jax.grad(f, (0, 1))(A, b), jax.grad(g, (0, 1))(A, b)):
        np.testing.assert_allclose(a, r, atol=1e-13)
    dA = jnp.asarray(rng.standard_normal((5, 5)))
    dA = dA + dA.T
    np.testing.assert_allclose(jax.jvp(f, (A, b), (dA, b))[1], jax.jvp(g, (A, b), (dA, b))[1], atol=1e-13)
    np.testing.assert_allclose(jax.jacfwd(f)(A, b), jax.jacrev(f)(A, b), atol=1e-13)
    # grad of vmap == vmap of grad == per-item
    As, bs = _spd(5, 3), jnp.asarray(rng.standard_normal((3, 5, 2)))
    gv = jax.vmap(jax.grad(f, (0, 1)))(As, bs)
    gs = jax.grad(lambda As, bs: jnp.sum(jax.vmap(f)(As, bs)), (0, 1))(As, bs)
    for i in range(3):
        gi = jax.grad(g, (0, 1))(As[i], bs[i])
        for k in range(2):
            np.testing.assert_allclose(gv[k][i], gi[k], atol=1e-13)
            np.testing.assert_allclose(gs[k][i], gi[k], atol=1e-13)


def test_sym_eigh_values_and_derivative():
    S = _spd(4)
    w, V = sym_eigh(S)
    w2, V2 = jnp.linalg.eigh(S)
    np.testing.assert_allclose(w, w2, atol=1e-12)
    np.testing.assert_allclose(jnp.abs(V), jnp.abs(V2), atol=1e-10)

    def h(S, eig):
        w, V = eig(S)
        return jnp.sum(w ** 3) + jnp.sum(V[:, -1] ** 2 * jnp.arange(4.0))

    np.testing.assert_allclose(jax.grad(h)(S, sym_eigh), jax.grad(h)(S, jnp.linalg.eigh), atol=1e-10)
    Ss = jnp.stack([S, 2 * S + jnp.eye(4)])
    np.testing.assert_allclose(jax.vmap(jax.grad(h), (0, None))(Ss, sym_eigh),
                               jax.vmap(jax.grad(h), (0, None))(Ss, jnp.linalg.eigh), atol=1e-9)


def _lapack_shapes(text):
    out = []
    for line in text.splitlines():
        if re.search(r"custom_call @lapack_", line):
            t = re.search(r"\}\s*:\s*\(tensor<([\dx]+)x(?:f|c)", line)
            out.append(tuple(int(v) for v in t.group(1).split("x")))
    return out


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the per-matrix lowering is CPU's")
def test_cpu_lowering_is_one_matrix_per_lapack_call():
    As, bs = _spd(40, 3), jnp.asarray(rng.standard_normal((3, 40, 2)))
    for f in (jax.vmap(spd_solve), jax.vmap(lambda A, b: sym_eigh(A)[1] @ b),
              jax.vmap(jax.grad(lambda A, b: jnp.sum(spd_solve(A, b) ** 2)))):
        shapes = _lapack_shapes(jax.jit(f).lower(As, bs).as_text())
        assert shapes and all(len(s) == 2 for s in shapes), shapes
    # the plain jnp call, for contrast, is one batched call (what the primitives avoid)
    assert _lapack_shapes(jax.jit(jnp.linalg.cholesky).lower(As).as_text()) == [(3, 40, 40)]


def test_batch_all_keeps_cond_a_conditional():
    def k(x, p):
        return jax.lax.cond(batch_all(p), lambda: 2.0 * x, lambda: 3.0 * x)

    x = jnp.arange(3.0)
    np.testing.assert_allclose(jax.vmap(k)(x, jnp.array([True, True, True])), 2 * x)
    np.testing.assert_allclose(jax.vmap(k)(x, jnp.array([True, False, True])), 3 * x)  # all() is False
    assert float(k(1.0, jnp.array(True))) == 2.0 and float(k(1.0, jnp.array(False))) == 3.0
    jaxpr = str(jax.make_jaxpr(jax.vmap(k))(x, jnp.array([True, False, True])))
    assert "cond[" in jaxpr and "select_n" not in jaxpr
    g = jax.grad(lambda x: jnp.sum(jax.vmap(k)(x, x >= 0)))(x)
    np.testing.assert_allclose(g, 2.0 * np.ones(3))


def test_gpu_lowering_is_one_batched_call():
    """Off CPU the batch is not looped: cross-lowered for CUDA, a vmapped spd_solve is a single
    batched cuSOLVER potrf and contains no loop."""
    As, bs = _spd(40, 3), jnp.asarray(rng.standard_normal((3, 40, 2)))
    traced = jax.jit(jax.vmap(spd_solve)).trace(As, bs)
    # the pinned jaxlib cross-lowers for CUDA on any host; a failure here is a failure
    text = traced.lower(lowering_platforms=("cuda",)).as_text()
    assert re.findall(r"custom_call @(\w+)", text) == ["cusolver_potrf_ffi"]
    assert "stablehlo.while" not in text
    assert "tensor<3x40x40xf" in text
