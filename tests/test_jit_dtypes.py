"""``register`` under jax.jit equals eager, one compilation serves new data and hyper-parameters,
vmap over a stack works, and float32 runs and stays close to float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_nonincreasing

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets

STATIC = ("transform", "noise", "max_iter", "normalize", "low_rank", "order", "starts",
          "downsample", "estep")
OPTS = dict(noise="anisotropic", max_iter=30)


@pytest.fixture(scope="module")
def case():
    return datasets.synthetic_case(n=60, seed=4, amplitude=0.08)


def _close(a, b, atol=1e-10):
    for k in ("moved", "cov", "P1", "Pt1"):
        np.testing.assert_allclose(np.asarray(getattr(a, k)), np.asarray(getattr(b, k)),
                                   rtol=0, atol=atol, err_msg=k)
    np.testing.assert_allclose(float(a.objective), float(b.objective), rtol=1e-10)
    assert int(a.n_iter) == int(b.n_iter)


def test_a_users_jit_of_register_equals_register(case):
    """``jax.jit(register)`` (traced inputs: the boundary checks are skipped, the options are the
    user's static arguments, everything runs inside the user's program) equals a plain call,
    which runs the library's own compiled program on concrete inputs; and new values of the
    traced arguments reuse the user's one compilation.  (There is no eager path to compare
    with: ``register`` always runs compiled programs; the chunked progress path, another set
    of programs, is compared with the one program in tests/test_compile_progress.py.)"""
    jreg = jax.jit(acpd.register, static_argnames=STATIC)
    r_eager = acpd.register(case.X, case.Y, beta=2.0, lam=2.0, w=0.05, tol=1e-5, **OPTS)
    r_jit = jreg(jnp.asarray(case.X), jnp.asarray(case.Y), beta=2.0, lam=2.0, w=0.05, tol=1e-5,
                 **OPTS)
    assert_nonincreasing(r_eager)
    assert_nonincreasing(r_jit)
    _close(r_jit, r_eager)
    np.testing.assert_allclose(np.asarray(r_jit.history), np.asarray(r_eager.history),
                               rtol=1e-10)
    # the fitted transform works on the jitted result too
    Z = case.Y[:5] + 0.01
    np.testing.assert_allclose(np.asarray(r_jit.transform(Z)), np.asarray(r_eager.transform(Z)),
                               rtol=0, atol=1e-10)

    # arrays and beta, lam, w, tol are traced: new values reuse the one compilation
    n0 = jreg._cache_size()
    c2 = datasets.synthetic_case(n=60, seed=9, amplitude=0.1)
    r2 = jreg(jnp.asarray(c2.X), jnp.asarray(c2.Y), beta=1.5, lam=3.0, w=0.1, tol=1e-6, **OPTS)
    assert jreg._cache_size() == n0
    r2_eager = acpd.register(c2.X, c2.Y, beta=1.5, lam=3.0, w=0.1, tol=1e-6, **OPTS)
    _close(r2, r2_eager)
    assert_nonincreasing(r2)
    assert np.abs(np.asarray(r2.moved) - np.asarray(r_jit.moved)).max() > 1e-2


def test_vmap_over_a_stack(case):
    cases = [datasets.synthetic_case(n=60, seed=s, amplitude=0.08) for s in (4, 5, 6)]
    Xs = jnp.stack([jnp.asarray(c.X) for c in cases])
    Ys = jnp.stack([jnp.asarray(c.Y) for c in cases])
    betas = jnp.asarray([2.0, 1.5, 2.5])
    batched = jax.vmap(lambda X, Y, b: acpd.register(X, Y, beta=b, **OPTS))(Xs, Ys, betas)
    assert batched.moved.shape == (3, 60, 3)
    assert batched.cov.shape == (3, 3, 3)
    for i, c in enumerate(cases):
        ri = acpd.register(c.X, c.Y, beta=float(betas[i]), **OPTS)
        one = jax.tree_util.tree_map(lambda a: a[i], batched)
        _close(one, ri, atol=1e-9)
        assert_nonincreasing(one)


def test_float32_close_to_float64(case):
    X, Y = case.X, case.Y
    r64 = acpd.register(X, Y, **OPTS)
    r32 = acpd.register(X.astype(np.float32), Y.astype(np.float32), **OPTS)
    assert r32.moved.dtype == jnp.float32 and r64.moved.dtype == jnp.float64
    assert_nonincreasing(r64)
    assert_nonincreasing(r32)
    scale = np.sqrt(np.mean(np.sum((Y - Y.mean(0)) ** 2, 1)))
    dm = np.abs(np.asarray(r32.moved, np.float64) - np.asarray(r64.moved)).max() / scale
    # measured ~1.3e-4: a few percent of the smallest noise std (0.01 of the shape scale)
    assert dm < 5e-4, dm
    c64 = np.asarray(r64.cov)
    dc = np.abs(np.asarray(r32.cov, np.float64) - c64).max() / np.abs(c64).max()
    assert dc < 2e-3, dc
    # and both solved the problem (the comparison is not between two non-registrations)
    assert np.abs(np.asarray(r64.moved) - Y).max() > 0.05
