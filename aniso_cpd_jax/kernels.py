"""Gaussian (coherence) kernel, matrix-free kernel products and low-rank factorisations.

Three ways to get a factor of the M x M kernel G (G_ij = exp(-|y_i - y_j|^2 / (2 beta^2))):

* ``low_rank_eig(G, K)``: dense ``eigh`` of a formed G, top-K eigenpairs (exact; O(M^3), only for
  moderate M);
* ``pivoted_cholesky(Y, beta, rank, tol)``: greedy (diagonally pivoted) partial Cholesky
  G ~= F F^T, computed column by column from the points -- it never forms G (O(M r) kernel
  evaluations and O(M r^2) flops for rank r).  It stops when the largest diagonal entry of the
  PSD residual G - F F^T falls below ``tol``; since ||G - F F^T||_2 <= trace(G - F F^T) <= M * tol
  that is an exact, checkable error bound.  The Gaussian kernel's spectrum decays very fast, so
  a small r resolves G to rounding level;
* ``factor_eig(F, K)``: top-K eigenpairs of F F^T from a thin QR of F (O(M r^2)); with a pivoted
  Cholesky factor of rank r > K this is the matrix-free low-rank eigen-solver (a Nystrom
  approximation on greedily chosen landmarks, refined to the exact eigenpairs of F F^T).

``kernel_matmul`` computes G(A, B) @ V in tiles (memory O(tile), whatever the sizes), never the full
kernel.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.linalg import solve_triangular
from jaxtyping import Array, Float

from .linalg import sym_eigh

__all__ = ["gaussian_kernel", "sqdist", "low_rank_eig", "kernel_matmul", "pivoted_cholesky",
           "factor_eig", "limit_lapack_threads", "rounding_floor", "nystrom_factor",
           "nystrom_coefficients"]

_LAPACK_LIMITED = False


def limit_lapack_threads(n: int = 1) -> bool:
    """Run the LAPACK that jaxlib's CPU linear algebra calls (SciPy's bundled OpenBLAS) on n threads.

    jaxlib's CPU ``cholesky`` / ``eigh`` / triangular solves call SciPy's OpenBLAS, whose own
    thread pool competes with XLA's for the same cores and, under load, makes the small
    factorisations of the M-step many times slower (architecture page).  Called once (at trace time) by
    the non-rigid transform; only SciPy's OpenBLAS is touched (NumPy's own BLAS is a separate
    library and is left alone).  Set ``ACPD_LAPACK_THREADS=0`` to leave it alone too.  Returns
    whether a limit was applied.
    """
    global _LAPACK_LIMITED
    if _LAPACK_LIMITED:
        return True
    import ctypes
    import os

    env = os.environ.get("ACPD_LAPACK_THREADS")
    if env is not None:
        if int(env) <= 0:
            _LAPACK_LIMITED = True
            return False
        n = int(env)
    try:  # jaxlib takes its LAPACK from scipy.linalg.cython_lapack, loaded lazily: load it now
        import scipy.linalg.cython_lapack  # noqa: F401
    except ImportError:
        pass
    try:
        with open("/proc/self/maps") as fh:
            libs = {ln.split()[-1] for ln in fh if "scipy.libs" in ln and "openblas" in ln}
    except OSError:  # not Linux
        libs = set()
    done = False
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
            fn = getattr(lib, "scipy_openblas_set_num_threads", None) or getattr(
                lib, "openblas_set_num_threads", None)
            if fn is not None:
                fn(ctypes.c_int(n))
                done = True
        except OSError:
            pass
    _LAPACK_LIMITED = True
    return done


def sqdist(A: Float[Array, "K d"], B: Float[Array, "L d"]) -> Float[Array, "K L"]:
    """Pairwise squared Euclidean distances, explicit differences (exact, O(K L d) memory)."""
    diff = A[:, None, :] - B[None, :, :]
    return jnp.sum(diff * diff, axis=-1)


def gaussian_kernel(A: Float[Array, "K d"], B: Float[Array, "L d"], beta) -> Float[Array, "K L"]:
    """G_ij = exp(-|a_i - b_j|^2 / (2 beta^2))."""
    return jnp.exp(-sqdist(A, B) / (2.0 * beta * beta))


def low_rank_eig(G: Float[Array, "M M"], K: int) -> tuple[Float[Array, "M K"], Float[Array, " K"]]:
    """Top-K eigenpairs of the symmetric PSD kernel matrix G (dense ``eigh``).

    Returns (Q, lam) with G ~= Q diag(lam) Q^T, lam sorted descending and clipped at 0.
    """
    lam, V = sym_eigh(0.5 * (G + G.T))  # one LAPACK call per matrix under vmap
    lam = lam[::-1][:K]
    V = V[:, ::-1][:, :K]
    return V, jnp.maximum(lam, 0.0)


def kernel_matmul(A: Float[Array, "K d"], B: Float[Array, "L d"], beta, V: Float[Array, "L p"],
                  block: int = 512, block_b: int = 1024, exp=jnp.exp) -> Float[Array, "K p"]:
    """G(A, B) @ V streamed in tiles of ``block`` rows of A by ``block_b`` rows of B.

    ``exp`` evaluates the tiles' exponentials (the Nystrom E-step passes ``estep.poly_exp`` in
    float64 on CPU, as the dense E-step does).

    Never forms the K x L kernel: memory O((K + L)(d + p) + block * block_b), whatever K and L
    are (a ``lax.map`` over A's blocks of a ``lax.scan`` over B's, each tile rematerialised in
    reverse mode).  Differentiable in A, B, beta and V.  Padding rows of B carry V = 0 and so
    contribute nothing.

    In float64 each tile's exponent is one GEMM, as in the E-step: with both sets centred on B's mean,
    -|a - b|^2 / (2 beta^2) = [a, 1] . [b, -|b|^2 / 2] / beta^2 - |a|^2 / (2 beta^2), clamped
    at 0 (its exact maximum; rounding can push it above).  The error in the exponent is about
    eps |a|^2 / beta^2, relative error ~1e-15 of the product in float64; it is several times faster
    than explicit differences (a (block, block_b, d) tensor per tile), and 512 x 1024 tiles (about
    4 MiB) were the fastest shape tried (architecture page).  float32 keeps the explicit
    differences (see ``gemm_form`` below).
    """
    K, d = A.shape
    L, p = V.shape
    dtype = jnp.result_type(A.dtype, B.dtype, V.dtype)
    block = int(max(1, min(block, K)))
    block_b = int(max(1, min(block_b, L)))
    nblk, nb = -(-K // block), -(-L // block_b)
    pad_a, pad_b = nblk * block - K, nb * block_b - L
    c = lax.stop_gradient(jnp.mean(B, axis=0))
    A = A - c
    B = B - c
    ib = 1.0 / (beta * beta)
    Ap = jnp.concatenate([A, jnp.broadcast_to(A[:1], (pad_a, d))], axis=0) if pad_a else A
    Bp = jnp.concatenate([B, jnp.broadcast_to(B[:1], (pad_b, d))], axis=0) if pad_b else B
    Vp = jnp.concatenate([V, jnp.zeros((pad_b, p), V.dtype)], axis=0) if pad_b else V
    # the GEMM form in float64 only: its exponent error eps |a|^2 / beta^2 is 1e-5-1e-4 relative
    # in float32 at beta = 0.05-0.2 (measured; the differences keep ~eps)
    gemm_form = dtype == jnp.float64
    if gemm_form:
        Ba = jnp.concatenate([Bp * ib, -0.5 * ib * jnp.sum(Bp * Bp, axis=1, keepdims=True)],
                             axis=1)
    else:
        Ba = Bp
    Bs = Ba.reshape(nb, Ba.shape[0] // nb, Ba.shape[1])
    Vs = Vp.reshape(nb, block_b, p)

    def tile(acc, bv):
        Ab, Bb, Vb = bv
        if gemm_form:
            half_a2 = 0.5 * ib * jnp.sum(Ab * Ab, axis=1)
            Aa = jnp.concatenate([Ab, jnp.ones_like(Ab[:, :1])], axis=1)
            g = jnp.minimum(Aa @ Bb.T - half_a2[:, None], 0.0)
        else:  # float32: explicit differences (Bb holds the raw points then)
            g = -0.5 * ib * sqdist(Ab, Bb)
        return acc + exp(g) @ Vb

    tile = jax.checkpoint(tile)

    def one(Ab):
        acc0 = jnp.zeros((block, p), dtype)
        if nb == 1:
            return tile(acc0, (Ab, Bs[0], Vs[0]))
        acc, _ = lax.scan(lambda acc, bv: (tile(acc, (Ab,) + bv), None), acc0, (Bs, Vs))
        return acc

    out = lax.map(one, Ap.reshape(nblk, block, d))
    return out.reshape(nblk * block, p)[:K]


def pivoted_cholesky(Y: Float[Array, "M d"], beta, rank: int, tol, valid=None,
                     pivots: bool = False):
    """Greedy pivoted partial Cholesky G ~= F F^T of the Gaussian kernel of Y, matrix-free.

    Args:
      Y: (M, d) points; beta: kernel width; rank: maximum rank r (static, the width of F);
      tol: stop once the largest residual diagonal entry is <= tol (G_ii = 1, so tol is
      relative to the diagonal); valid: optional (M,) bool, invalid (padded) points get zero rows.

    Returns:
      (F, err): F (M, rank) with trailing zero columns when it stopped early, and
      err = max(max_i (G - F F^T)_ii, ``rounding_floor(dtype)``) >= 0 (an upper bound on
      ||G - F F^T||_2 / M down to the rounding level).  With ``pivots=True``:
      (F, err, piv, n): also the (rank,) int32 pivot rows in the order chosen (0 past n) and
      the number n of columns computed.  F[piv[:n], :n] is then lower triangular up to
      rounding: the Cholesky factor of G[piv, piv] (see :func:`nystrom_factor`).

    Rounding: each new column is (G_:p - F F_p^T) / sqrt(d_p) and the residual diagonal is kept by
    updates d_i -= F_ip^2, so both carry an absolute error of ~eps (|F_i| <= 1).  Once d_p nears
    eps the column is rounding noise: F F^T then gains an indefinite error (the PSD bound above
    stops holding) and the updates drive d to the clamp at 0, so the factor looked exact.
    In float32 that happened well above the true error (the exact solve then trusted a factor
    that was not exact, and the result lost accuracy).  So the loop stops once max d falls to
    ``rounding_floor`` (16 eps: 1.9e-6 in float32, 3.6e-15 in float64, below the 1e-14 the exact
    solve asks for, so float64 is unchanged) and err is never reported below it.
    """
    M, d = Y.shape
    dtype = Y.dtype
    rank = int(min(rank, M))
    v = jnp.ones((M,), dtype) if valid is None else valid.astype(dtype)
    inv2b2 = 1.0 / (2.0 * beta * beta)
    F0 = jnp.zeros((M, rank), dtype)
    diag0 = v * 1.0
    floor = rounding_floor(dtype)
    stop = jnp.maximum(jnp.asarray(tol, dtype), floor)

    def cond(c):
        j, F, dg, _ = c
        return (j < rank) & (jnp.max(dg) > stop)

    def body(c):
        j, F, dg, piv = c
        p = jnp.argmax(dg)
        dp = dg[p]
        yp = Y[p]
        g = jnp.exp(-jnp.sum((Y - yp) ** 2, axis=1) * inv2b2) * v
        g = g - F @ F[p]
        col = g / jnp.sqrt(dp)
        col = col.at[p].set(jnp.sqrt(dp))
        F = lax.dynamic_update_slice_in_dim(F, col[:, None], j, axis=1)
        dg = jnp.maximum(dg - col * col, 0.0).at[p].set(0.0)
        return j + 1, F, dg, piv.at[j].set(p.astype(jnp.int32))

    n, F, dg, piv = lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), F0, diag0,
                                                jnp.zeros((rank,), jnp.int32)))
    err = jnp.maximum(jnp.max(dg), floor)
    return (F, err, piv, n) if pivots else (F, err)


def nystrom_factor(F: Float[Array, "M r"], piv, n, Q: Float[Array, "M K"]):
    """The small pieces of the Nystrom extension of a rank-K field Q Q^T W built on a pivoted
    Cholesky factor F (see :func:`nystrom_coefficients`): (L, FQ), L (r, r) the Cholesky factor
    of G[piv, piv] in pivot order (F[piv], lower triangular up to rounding) and FQ = F^T Q
    (r, K).  Columns past ``n`` (the factor stopped early) are neutral: L = I, FQ = 0 there."""
    r = F.shape[1]
    used = jnp.arange(r) < n
    L = jnp.where(used[:, None] & used[None, :], jnp.tril(F[piv]), jnp.eye(r, dtype=F.dtype))
    return L, jnp.where(used[:, None], F.T @ Q, 0.0)


def nystrom_coefficients(L: Float[Array, "r r"], FQ: Float[Array, "r K"],
                         QtW: Float[Array, "K p"]) -> Float[Array, "r p"]:
    """Coefficients A on the pivot points y_piv of the field F F^T V, V = Q Q^T W (Q the top-K
    eigenvectors of F F^T): v(z) = sum_j G(z, y_piv_j) A_j for any point z.

    The pivoted Cholesky row of a new point is f(z) = L^-1 G(piv, z), so
    f(z) . (F^T V) = G(z, piv) L^-T F^T V: the factor's own extension.  At every model point it
    is F F^T V = Q Lambda Q^T W, the fitted field, up to rounding (the exact-kernel sum
    G(z, Y) V differs from it by the factor's truncation, (G - F F^T) V), and it costs |Z| r
    kernel evaluations instead of |Z| M.  Rounding: the triangular solve amplifies by up to
    1 / L_min, L_min^2 being the last pivot's residual (>= the factor's tolerance)."""
    return solve_triangular(L, FQ @ QtW, lower=True, trans="T")


def rounding_floor(dtype) -> float:
    """16 eps of ``dtype``: the level below which a residual of the unit-diagonal kernel
    (G_ii = 1), computed by cancellation, is rounding noise (``pivoted_cholesky``)."""
    return 16.0 * float(jnp.finfo(dtype).eps)


def factor_eig(F: Float[Array, "M r"], K: int) -> tuple[Float[Array, "M K"], Float[Array, " K"]]:
    """Top-K eigenpairs of F F^T (F: M x r, r >= K) via a thin QR of F; O(M r^2).

    Eigenvalues at or below the rounding level eps * lam_max are set to 0: QR + eigh resolve
    F F^T's spectrum only to ~eps ||F||^2 absolute, so such pairs are noise (their vectors rough).
    In float64 that is ~1e-12 at M = 5000 (pairs that carry nothing); in float32 it is 4.7e-4
    there, where the factor had spurious pairs (lam_50 = 4.7e-5 against a true 4.3e-6) that the
    M-step fits almost unregularised once lam * Sigma is that small.
    """
    Qf, R = jnp.linalg.qr(F, mode="reduced")
    lam, V = sym_eigh(R @ R.T)
    lam = lam[::-1][:K]
    V = V[:, ::-1][:, :K]
    noise = jnp.finfo(F.dtype).eps * jnp.maximum(lam[0], 0.0)
    return Qf @ V, jnp.where(lam > noise, lam, 0.0)


# --- displacements known at the model points only, carried to new points ---------------------
#: model points whose displacements a new point's displacement interpolates
NEIGHBOURS = 8


def _over_blocks(fn, Z, block: int):
    """``fn`` over blocks of ``block`` rows of Z (``lax.map``; the last block padded with zero
    rows, cut off again): memory O(block M) for a function of a block against all M points."""
    n, d = Z.shape
    nb = -(-n // block)
    Zp = jnp.concatenate([Z, jnp.zeros((nb * block - n, d), Z.dtype)]) if nb * block != n else Z
    out = lax.map(fn, Zp.reshape(nb, block, d))
    return out.reshape(nb * block, -1)[:n]


def shape_interpolate(Yc, U, Z, k: int = NEIGHBOURS, block: int = 256):
    """The displacement at points Z (n, d) interpolated from the model points' displacements U:
    inverse-distance weights 1 / |z - y_m|^4 over the k nearest model points, so a point equal
    to a model point gets that point's displacement (to rounding) and others a smooth local
    average.  Streamed over blocks of Z (memory O(block M))."""
    k = int(min(k, Yc.shape[0]))
    floor = idw_floor(Yc, Z.dtype)

    def one(Zb):
        D2 = jnp.sum((Zb[:, None, :] - Yc[None, :, :]) ** 2, -1)
        negd, idx = lax.top_k(-D2, k)
        return idw_average(jnp.maximum(-negd, 0.0), U[idx], floor)

    return _over_blocks(one, Z, block)


def idw_floor(Yc, dtype):
    """The squared distance added in :func:`idw_average`'s weights: eps^2 times the mean squared
    spread of the points Yc, so a query equal to a point gets that point's value to rounding and
    the weights stay finite."""
    scale2 = jnp.mean(jnp.sum((Yc - jnp.mean(Yc, 0)) ** 2, 1)) + jnp.finfo(dtype).tiny
    return (jnp.finfo(dtype).eps ** 2) * scale2


def idw_average(d2, values, floor, use=None):
    """Inverse-distance average over each query's neighbours: weights 1 / (d2 + floor)^2
    (1 / |z - y|^4), normalised per query.  d2 (n, k) squared distances, values (n, k, d) the
    neighbours' values, ``use`` (n, k) optional bool of the neighbours that count (each query
    needs at least one)."""
    wgt = 1.0 / (d2 + floor) ** 2
    if use is not None:
        wgt = jnp.where(use, wgt, 0.0)
    wgt = wgt / jnp.sum(wgt, axis=1, keepdims=True)
    return jnp.einsum("nk,nkd->nd", wgt, values)


#: the damped steps of :func:`interpolate_inverse`, tried in this order
STEPS = (1.0, 0.5, 0.25, 0.125, 0.0625)


def interpolate_inverse(Yc, U, Z, iters: int = 20, block: int = 256):
    """Y with Y + u(Y) = Z for the interpolated displacement u of :func:`shape_interpolate`.

    Each point starts at the model point whose moved position y_m + U_m is nearest to z,
    shifted by the remaining offset (exact for z a moved model point), then takes steps
    y <- y + h (z - y - u(y)), h halved (down to 1/16) wherever a step would not lower the
    residual.  A point whose residual is at rounding level (8 eps times the sets' scale) takes
    no more steps, and a step size is evaluated only while some point still looks for one, so
    converged points cost nothing (each evaluation is a pass over all model points).  Returns
    (Y, residual |Y + u(Y) - Z|)."""
    Tm = Yc + U

    def nearest(Zb):
        D2 = jnp.sum((Zb[:, None, :] - Tm[None, :, :]) ** 2, -1)
        m = jnp.argmin(D2, axis=1)
        return Yc[m] + (Zb - Tm[m])

    Y0 = _over_blocks(nearest, Z, block)
    eps = jnp.finfo(Z.dtype).eps
    floor = 8.0 * eps * (jnp.sqrt(jnp.mean(jnp.sum((Yc - jnp.mean(Yc, 0)) ** 2, 1)))
                         + jnp.max(jnp.abs(Z)))
    steps = jnp.asarray(STEPS, Z.dtype)

    def res(Yi):
        return Z - Yi - shape_interpolate(Yc, U, Yi, block=block)

    def body(_, carry):
        Yi, r = carry
        rn = jnp.linalg.norm(r, axis=1)

        def level(j, c):
            def step(c):
                best, best_r, done = c
                Yt = Yi + steps[j] * r
                rt = res(Yt)
                better = (~done) & (jnp.linalg.norm(rt, axis=1) < rn)
                return (jnp.where(better[:, None], Yt, best),
                        jnp.where(better[:, None], rt, best_r), done | better)

            return lax.cond(jnp.all(c[2]), lambda c: c, step, c)

        best, best_r, _ = lax.fori_loop(0, len(STEPS), level, (Yi, r, rn <= floor))
        return best, best_r

    Yi, r = lax.fori_loop(0, iters, body, (Y0, res(Y0)))
    return Yi, jnp.linalg.norm(r, axis=1)
