"""Dense SPD solves and symmetric eigendecompositions that call LAPACK one matrix at a time.

Why this module exists (jaxlib 0.10.2, CPU).  jaxlib's LAPACK kernels (``potrf``, ``trsm``,
``syevd``, ...) split a *batched* call into chunks, schedule the chunks on XLA's intra-op thread
pool and block a pool thread until they finish (``jax::ParallelBatchMap`` ->
``absl::BlockingCounter::Wait``).  XLA's CPU runtime also runs independent thunks concurrently on
that same pool.  So when two or more large batched LAPACK calls are ready at the same time -- the
d per-axis factorisations of the anisotropic M-W step under ``jax.vmap`` are exactly that -- every
pool thread can end up waiting for chunks that no free thread is left to run: a deadlock (seen
with gdb on a 2-thread pool: both threads parked in ``lapack_dpotrf_ffi`` ->
``ParallelBatchMap``; vmapped batch of 2 face50 registrations at M = N = 131).  A call with a
batch of one matrix runs inline and never waits, so it cannot take part.

The primitives here keep every O(n^3) LAPACK call of the library at one matrix per call on CPU:
under vmap they carry the batch as leading dimensions, and their CPU lowering loops
(``lax.map``) over it instead of issuing one batched call.  Other platforms lower to the one
batched call (GPU solvers batch natively and have no such thread-pool wait).
Independent calls (the d axes, the items of a vmapped batch inside one loop step) still run
concurrently on the pool; nothing is serialised that the runtime could otherwise overlap except
the chunks of one batched call.  A batched right-hand side with a shared matrix is folded into
the columns of one solve (no loop at all).

* :func:`spd_solve` (A, b) -> A^-1 b for symmetric positive definite A: Cholesky, differentiable
  in A and b in forward and reverse mode (``custom_jvp``: dx = A^-1 (db - dA x); the tangent
  solve reuses the primal factor and is transposed as the same solve, A being symmetric).
* :func:`sym_eigh` (A) -> (w, V), ascending, differentiable like ``jnp.linalg.eigh`` (same
  first-order formulas, evaluated with matmuls only).
* :func:`batch_all` -- ``all()`` over a vmapped axis: lets a branch choice that depends on the
  data be made once for a whole batch, so ``lax.cond`` stays a conditional under ``vmap``
  instead of becoming a ``select`` that evaluates both branches.

Small d x d factorisations (Sigma, 3 x 3) are left to jnp: their batched cost stays below
jaxlib's chunking threshold (2e5 flops per call) for any realistic batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir

__all__ = ["spd_solve", "sym_eigh", "batch_all", "cholesky1", "cho_solve1"]


def _moveaxis0(x, d):
    return x if d == 0 else jnp.moveaxis(x, d, 0)


# --- primitives with leading batch dimensions, lowered per platform ----------------------------
def _per_matrix(fn, n_out, *arrays):
    """fn applied one matrix at a time over the common leading batch dims (CPU lowering)."""
    batch = arrays[0].shape[:-2]
    if not batch:
        return fn(*arrays)
    flat = [a.reshape((-1,) + a.shape[-2:]) for a in arrays]  # every operand is (..., n, m)
    out = lax.map(lambda xs: fn(*xs), tuple(flat))
    if n_out == 1:
        return out.reshape(batch + out.shape[1:])
    return tuple(o.reshape(batch + o.shape[1:]) for o in out)


def _register(prim, dense_fn, n_out):
    """Lowering: CPU loops over the batch (one LAPACK call per matrix); other platforms make the
    one batched call (GPU solvers batch natively and have no such thread-pool hazard)."""
    multi = n_out > 1

    def cpu(*a):
        out = _per_matrix(dense_fn, n_out, *a)
        return list(out) if multi else out

    def other(*a):
        out = dense_fn(*a)
        return list(out) if multi else out

    mlir.register_lowering(prim, mlir.lower_fun(other, multiple_results=multi))
    mlir.register_lowering(prim, mlir.lower_fun(cpu, multiple_results=multi), platform="cpu")
    prim.def_impl(jax.jit(prim.bind))


# Cholesky factor: A (..., n, n) -> lower L (..., n, n)
_chol_p = Primitive("acpd_cholesky")
_chol_p.def_abstract_eval(lambda A: jax.core.ShapedArray(A.shape, A.dtype))
_register(_chol_p, jnp.linalg.cholesky, 1)


def _chol_batch(args, dims):
    (A,), (d,) = args, dims
    return _chol_p.bind(_moveaxis0(A, d)), 0


batching.primitive_batchers[_chol_p] = _chol_batch


def _chol_jvp(primals, tangents):
    raise NotImplementedError(
        "aniso_cpd_jax.linalg.cholesky1 is not differentiable; differentiate spd_solve instead")


ad.primitive_jvps[_chol_p] = _chol_jvp


def cholesky1(A: jax.Array) -> jax.Array:
    """Lower Cholesky factor of one SPD (n, n) matrix; on CPU a loop of single calls under vmap."""
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"cholesky1: expected a square (n, n) matrix, got {A.shape}")
    return _chol_p.bind(A)


# solve with a Cholesky factor, linear in b: L (..., n, n), b (..., n, k) -> (..., n, k)
_cho_solve_p = Primitive("acpd_cho_solve")
_cho_solve_p.def_abstract_eval(lambda L, b: jax.core.ShapedArray(b.shape, b.dtype))


def _cho_solve_dense(L, b):
    return jax.scipy.linalg.cho_solve((L, True), b)


_register(_cho_solve_p, _cho_solve_dense, 1)


def _cho_solve_batch(args, dims):
    L, b = args
    dL, db = dims
    if dL is None:  # shared factor: fold the batch into the right-hand side's columns
        bb = _moveaxis0(b, db)  # (B, ..., n, k)
        Bsz = bb.shape[0]
        n, k = bb.shape[-2:]
        cols = jnp.moveaxis(bb, 0, -2)  # (..., n, B, k)
        x = _cho_solve_p.bind(L, cols.reshape(cols.shape[:-2] + (Bsz * k,)))
        return jnp.moveaxis(x.reshape(cols.shape), -2, 0), 0
    Lb = _moveaxis0(L, dL)
    bb = _moveaxis0(b, db) if db is not None else b
    bb = jnp.broadcast_to(bb, Lb.shape[:-2] + bb.shape[bb.ndim - 2:])
    return _cho_solve_p.bind(Lb, bb), 0


batching.primitive_batchers[_cho_solve_p] = _cho_solve_batch


def _cho_solve_jvp(primals, tangents):
    L, b = primals
    dL, db = tangents
    if type(dL) is not ad.Zero:
        raise NotImplementedError(
            "aniso_cpd_jax.linalg.cho_solve1 is linear in b only; differentiate spd_solve instead")
    x = _cho_solve_p.bind(L, b)
    if type(db) is ad.Zero:
        return x, ad.Zero.from_primal_value(x)
    return x, _cho_solve_p.bind(L, db)


ad.primitive_jvps[_cho_solve_p] = _cho_solve_jvp


def _cho_solve_transpose(ct, L, b):
    if ad.is_undefined_primal(L):
        raise NotImplementedError("cho_solve1 is not linear in the factor")
    if type(ct) is ad.Zero:
        return None, ad.Zero(b.aval)
    # x = (L L^T)^-1 b with a symmetric inverse: the transpose is the same solve
    return None, _cho_solve_p.bind(L, ct)


ad.primitive_transposes[_cho_solve_p] = _cho_solve_transpose


def cho_solve1(L: jax.Array, b: jax.Array) -> jax.Array:
    """(L L^T)^-1 b for one lower factor L (n, n) and b (n,) or (n, k); linear in b."""
    vec = b.ndim == 1
    x = _cho_solve_p.bind(L, b[:, None] if vec else b)
    return x[:, 0] if vec else x


# --- differentiable SPD solve ------------------------------------------------------------------
@jax.custom_jvp
def spd_solve(A: jax.Array, b: jax.Array) -> jax.Array:
    """x = A^-1 b for a symmetric positive definite A (n, n), b (n,) or (n, k).

    Cholesky, one LAPACK call per matrix also under ``vmap`` (see the module docstring).
    Differentiable in A and b (forward and reverse mode); the derivative assumes A symmetric.
    A non-positive-definite A gives NaN (as ``jax.scipy.linalg.cho_factor`` does).
    """
    return cho_solve1(cholesky1(A), b)


@spd_solve.defjvp
def _spd_solve_jvp(primals, tangents):
    A, b = primals
    dA, db = tangents
    L = cholesky1(A)
    x = cho_solve1(L, b)
    # d(A x) = db  =>  A dx = db - dA x; the factor L is a primal value, so under linearize the
    # tangent solve is linear in its right-hand side and transposes to the same solve
    return x, cho_solve1(L, db - dA @ x)


# --- symmetric eigendecomposition: A (..., n, n) -> w (..., n), V (..., n, n) --------------------
_eigh_p = Primitive("acpd_eigh")
_eigh_p.multiple_results = True
_eigh_p.def_abstract_eval(lambda A: [jax.core.ShapedArray(A.shape[:-1], A.dtype),
                                     jax.core.ShapedArray(A.shape, A.dtype)])
_register(_eigh_p, lambda A: tuple(jnp.linalg.eigh(A)), 2)


def _eigh_batch(args, dims):
    (A,), (d,) = args, dims
    return _eigh_p.bind(_moveaxis0(A, d)), [0, 0]


batching.primitive_batchers[_eigh_p] = _eigh_batch


def _eigh_p_jvp(primals, tangents):
    raise NotImplementedError("differentiate aniso_cpd_jax.linalg.sym_eigh instead")


ad.primitive_jvps[_eigh_p] = _eigh_p_jvp


@jax.custom_jvp
def sym_eigh(A: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(w, V) of a symmetric (n, n) matrix, eigenvalues ascending (``jnp.linalg.eigh``).

    One LAPACK call per matrix also under ``vmap``.  The derivative is eigh's first-order one
    (dw = diag(V^T dA V), dV = V (F o V^T dA V), F_ij = 1 / (w_j - w_i)); like eigh's, it is
    not finite where eigenvalues coincide.
    """
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"sym_eigh: expected a square (n, n) matrix, got {A.shape}")
    w, V = _eigh_p.bind(A)
    return w, V


@sym_eigh.defjvp
def _sym_eigh_jvp(primals, tangents):
    (A,), (dA,) = primals, tangents
    w, V = sym_eigh(A)
    dAs = 0.5 * (dA + dA.T)
    S = V.T @ dAs @ V
    n = w.shape[0]
    eye = jnp.eye(n, dtype=w.dtype)
    Fm = 1.0 / (w[None, :] - w[:, None] + eye) - eye
    return (w, V), (jnp.diagonal(S), V @ (Fm * S))


# --- batch-uniform predicate -------------------------------------------------------------------
@jax.custom_batching.custom_vmap
def batch_all(pred: jax.Array) -> jax.Array:
    """``pred`` itself; under ``vmap`` the unbatched ``all`` of the batch of predicates.

    Used for a ``lax.cond`` whose predicate depends on the data: both branches must compute the
    same thing (to rounding) and the cheap one is valid only when ``pred`` holds.  Reducing the
    predicate over the batch keeps the conditional a real one (one branch evaluated) instead of
    the ``select`` of both branches that ``vmap`` makes of a batched predicate.
    """
    return pred


@batch_all.def_vmap
def _batch_all_vmap(axis_size, in_batched, pred):
    (b,) = in_batched
    return (jnp.all(pred, axis=0) if b else pred), False
