"""Known per-point covariances: the E-step passes and the small-matrix algebra they need.

With ``register(x_cov=C)`` the component density of an observed point is N(x_n; t_m, Sigma + C_n):
C_n (d x d, PSD) is the point's known localisation error (from the sensor), Sigma the learned
error common to all points (the paper's anisotropic Sigma).  With A_n = (Sigma + C_n)^-1,

    p_mn = exp(-d2_mn / 2) / (sum_k exp(-d2_kn / 2) + c_n),   d2_mn = (x_n - t_m)^T A_n (x_n - t_m),
    c_n = (2 pi)^(d/2) |Sigma + C_n|^(1/2) w / (1 - w) M / N.

**E-step in GEMM form, no M x N x d x d arrays.**  d2_mn = x^T A x - 2 t^T A x + t^T A t, and
t^T A_n t = sum_ij (A_n)_ij t_i t_j, so with d + d(d+1)/2 features per point,
f(t) = [t, -t_i^2 / 2, -t_i t_j (i < j)] and h(x) = [A x, A_ii, A_ij (i < j)], the M x B tile of
log-kernels is one GEMM f(T) h(X_b)^T (the x^T A x / 2 term is a per-column shift, carried in the
log-sum-exp as in :mod:`aniso_cpd_jax.estep`).  Both sets are centred on the weighted mean of X
first (the quadratic form is translation invariant; centring keeps the expansion exact on
normalised data, as whitening does for one Sigma).  The statistics are a second GEMM:

* *rows* (what the transform M-steps consume): PA_m = sum_n p_mn A_n (as d(d+1)/2 unique
  entries), PAX_m = sum_n p_mn A_n x_n, PX and P1 -- the tile times [c_n vech(A_n), c_n A_n x_n,
  c_n x_n, c_n];
* *columns* (what the noise M-step consumes): the per-point scatter
  S_n = sum_m p_mn (x_n - t_m)(x_n - t_m)^T from the tile's transpose times [t_m, t_m t_m^T]:
  S_n = Pt1_n x_n x_n^T - x_n u_n^T - u_n x_n^T + V_n with u_n = sum_m p_mn t_m,
  V_n = sum_m p_mn t_m t_m^T.

The posteriors can be taken at one (T, Sigma) and the statistics formed with another T (columns)
or another Sigma (rows' A_n): an ECM iteration needs exactly that (the second conditional step
uses the posteriors of the iteration's E-step with the first step's result), see
:meth:`aniso_cpd_jax.em.EMProblem.m_step`.

X is streamed in blocks inside a ``lax.scan`` whose body is checkpointed, as the one-Sigma E-step.
The d x d factorisations of Sigma + C_n are written out elementwise (:func:`chol_small`): one
vectorised expression per entry over all N points, no batched LAPACK call (see
:mod:`aniso_cpd_jax.linalg` for why batched LAPACK calls are avoided).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax

from .estep import EStats, choose_block, column_posteriors

__all__ = ["chol_small", "chol_inv_small", "inv_logdet_small", "estep_cov", "vech_pairs", "percov_objective"]


def vech_pairs(d: int):
    """(i, j) index pairs of the unique entries of a symmetric d x d matrix: the diagonal first,
    then the strict upper triangle row by row."""
    return [(i, i) for i in range(d)] + [(i, j) for i in range(d) for j in range(i + 1, d)]


def chol_small(A):
    """Lower Cholesky factors of a batch (..., d, d) of SPD matrices, written out entry by entry
    (vectorised over the batch; d is small).  Diagonal pivots are kept >= the smallest normal
    number, so a singular input gives a huge finite inverse, never NaN."""
    d = A.shape[-1]
    tiny = jnp.finfo(A.dtype).tiny
    L = [[None] * d for _ in range(d)]
    for j in range(d):
        s = A[..., j, j] - sum(L[j][k] * L[j][k] for k in range(j))
        L[j][j] = jnp.sqrt(jnp.maximum(s, tiny))
        for i in range(j + 1, d):
            s = A[..., i, j] - sum(L[i][k] * L[j][k] for k in range(j))
            L[i][j] = s / L[j][j]
    zero = jnp.zeros_like(A[..., 0, 0])
    rows = [jnp.stack([L[i][j] if j <= i else zero for j in range(d)], axis=-1)
            for i in range(d)]
    return jnp.stack(rows, axis=-2)


def chol_inv_small(A):
    """(L, L^-1, log|A|) for a batch (..., d, d) of SPD matrices, A = L L^T (:func:`chol_small`;
    L^-1 by forward substitution, entry by entry)."""
    d = A.shape[-1]
    L = chol_small(A)
    diag = [L[..., i, i] for i in range(d)]
    logdet = 2.0 * sum(jnp.log(x) for x in diag)
    K = [[None] * d for _ in range(d)]
    for i in range(d):
        K[i][i] = 1.0 / diag[i]
        for j in range(i):
            s = sum(L[..., i, k] * K[k][j] for k in range(j, i))
            K[i][j] = -s / diag[i]
    zero = jnp.zeros_like(A[..., 0, 0])
    Km = jnp.stack([jnp.stack([K[i][j] if j <= i else zero for j in range(d)], axis=-1)
                    for i in range(d)], axis=-2)
    return L, Km, logdet


def inv_logdet_small(A):
    """(A^-1, log|A|) for a batch (..., d, d) of SPD matrices via :func:`chol_inv_small`."""
    _, Km, logdet = chol_inv_small(A)
    inv = jnp.einsum("...ki,...kj->...ij", Km, Km)
    return 0.5 * (inv + jnp.swapaxes(inv, -1, -2)), logdet


def _vech(A, pairs):
    return jnp.stack([A[..., i, j] for i, j in pairs], axis=-1)


def _unvech(v, pairs, d):
    out = jnp.zeros(v.shape[:-1] + (d, d), v.dtype)
    for k, (i, j) in enumerate(pairs):
        out = out.at[..., i, j].set(v[..., k])
        if i != j:
            out = out.at[..., j, i].set(v[..., k])
    return out


def _block(Tf, Ts, logc0, Xb, Cb, xb_w, Sigma, Sigma_rows, rows: bool, cols: bool):
    """Statistics of one block of X (centred coordinates).

    Tf: (M, d + p + 1) model features [t, -t_i^2/2, -t_i t_j, mask]; Ts: (M, d + p) features
    [t, t_i^2, t_i t_j] of the statistics' T (columns only); logc0: log of the outlier constant
    without its |Sigma + C_n|^1/2 factor (-inf when w = 0).
    """
    B, d = Xb.shape
    pairs = vech_pairs(d)
    An, logdet = inv_logdet_small(Sigma[None] + Cb)
    Ax = jnp.einsum("bij,bj->bi", An, Xb)
    h = jnp.concatenate([Ax, _vech(An, pairs), jnp.ones((B, 1), Xb.dtype)], axis=1)
    half_xAx = 0.5 * jnp.sum(Xb * Ax, axis=1)
    g = Tf @ h.T  # (M, B): t^T A x - t^T A t / 2 (masked rows: hugely negative)
    lc = logc0 + 0.5 * logdet + half_xAx
    ek, s, c, lse = column_posteriors(g, lc, half_xAx, xb_w)  # lse: log(sum_m e^(-d2/2) + c_n)
    ll = jnp.sum(jnp.where(xb_w > 0, xb_w * (lse - 0.5 * logdet), 0.0))
    Pt1 = s * c
    out = {"Pt1": Pt1, "ll": ll}
    if rows:
        Ar = An if Sigma_rows is None else inv_logdet_small(Sigma_rows[None] + Cb)[0]
        Arx = Ax if Sigma_rows is None else jnp.einsum("bij,bj->bi", Ar, Xb)
        V = jnp.concatenate([_vech(Ar, pairs), Arx, Xb, jnp.ones((B, 1), Xb.dtype)], axis=1)
        out["R"] = ek @ (V * c[:, None])  # (M, p + 2d + 1)
    if cols:
        U = (ek.T @ Ts) * c[:, None]  # (B, d + p): [sum_m p t, sum_m p t_i t_j]
        u = U[:, :d]
        Vn = _unvech(U[:, d:], pairs, d)
        Sn = (Pt1[:, None, None] * Xb[:, :, None] * Xb[:, None, :]
              - Xb[:, :, None] * u[:, None, :] - u[:, :, None] * Xb[:, None, :] + Vn)
        out["Sn"] = 0.5 * (Sn + jnp.swapaxes(Sn, 1, 2))
    return out


def estep_cov(X, T, Sigma, C, w, x_weights, y_weights, block=None, *, rows: bool = True,
              cols: bool = False, T_stats=None, Sigma_rows=None) -> EStats:
    """Posterior statistics of the mixture N(t_m, Sigma + C_n) plus a uniform outlier term.

    Posteriors (and ``nll`` = -sum_n x_w[n] log p(x_n)) at (T, Sigma).  ``rows``: PA, PAX, PX,
    P1 with A_n = (Sigma_rows + C_n)^-1 (``Sigma_rows`` None: Sigma).  ``cols``: the per-point
    scatter ``Sn`` (N, d, d) about T_stats (None: T).  Returns :class:`~aniso_cpd_jax.estep.EStats`
    (fields a pass did not compute are None, except P1/PX, zeros without ``rows``).
    """
    N, d = X.shape
    M = T.shape[0]
    dt = X.dtype
    pairs = vech_pairs(d)
    p = len(pairs)
    if block is None:
        block = choose_block(M, N)
    block = int(max(1, min(block, N)))
    Meff = jnp.sum(y_weights)
    Neff = jnp.sum(x_weights)
    logw = jnp.where(w > 0, jnp.log(jnp.where(w > 0, w, 1.0)), -jnp.inf)
    logc0 = (0.5 * d * math.log(2.0 * math.pi) + logw - jnp.log1p(-w) + jnp.log(Meff)
             - jnp.log(Neff)).astype(dt)
    center = lax.stop_gradient(jnp.sum(X * x_weights[:, None], axis=0) / Neff)
    Tc = T - center
    masked = -1e300 if dt == jnp.float64 else -1e30
    quad = jnp.stack([-0.5 * Tc[:, i] * Tc[:, j] if i == j else -Tc[:, i] * Tc[:, j]
                      for i, j in pairs], axis=1)
    mask = jnp.where(y_weights > 0, 0.0, masked).astype(dt)
    Tf = jnp.concatenate([Tc, quad, mask[:, None]], axis=1)
    Ts = None
    if cols:
        Tsc = (T if T_stats is None else T_stats) - center
        Ts = jnp.concatenate([Tsc, jnp.stack([Tsc[:, i] * Tsc[:, j] for i, j in pairs],
                                             axis=1)], axis=1)
    nblk = -(-N // block)
    Npad = nblk * block
    Xc = X - center
    if Npad != N:
        pad = Npad - N
        Xc = jnp.concatenate([Xc, jnp.zeros((pad, d), dt)], axis=0)
        C = jnp.concatenate([C, jnp.broadcast_to(jnp.eye(d, dtype=dt), (pad, d, d))], axis=0)
        xw = jnp.concatenate([x_weights, jnp.zeros((pad,), dt)])
    else:
        xw = x_weights

    def blk(Xb, Cb, xb_w):
        return _block(Tf, Ts, logc0, Xb, Cb, xb_w, Sigma, Sigma_rows, rows, cols)

    if nblk == 1:
        out = blk(Xc, C, xw)
        R = out.get("R")
        ll = out["ll"]
        Pt1 = out["Pt1"]
        Sn = out.get("Sn")
    else:
        body_fn = jax.checkpoint(blk)
        width = p + 2 * d + 1

        def body(carry, xs):
            Ra, lla = carry
            o = body_fn(*xs)
            Ra = Ra + o["R"] if rows else Ra
            return (Ra, lla + o["ll"]), (o["Pt1"], o.get("Sn", o["Pt1"][:, None, None] * 0.0))

        init = (jnp.zeros((M, width if rows else 1), dt) + 0.0 * T[:1, :1],
                jnp.zeros((), dt) + 0.0 * T[0, 0])
        (R, ll), (Pt1, Sn) = lax.scan(
            body, init, (Xc.reshape(nblk, block, d), C.reshape(nblk, block, d, d),
                         xw.reshape(nblk, block)))
        Pt1 = Pt1.reshape(Npad)
        Sn = Sn.reshape((Npad,) + Sn.shape[2:]) if cols else None
        R = R if rows else None
    Pt1 = Pt1[:N]
    if cols:
        Sn = Sn[:N]
    const = jnp.log1p(-w) - jnp.log(Meff) - 0.5 * d * math.log(2.0 * math.pi)
    nll = -(Neff * const + ll)
    Np = jnp.sum(Pt1)
    if rows:
        PA = _unvech(R[:, :p], pairs, d)
        PAX = R[:, p:p + d]
        PX = R[:, p + d:p + 2 * d] + R[:, -1:] * center[None, :]
        P1 = R[:, -1]
        # PAX about the origin of the caller's frame: sum_n p A_n x_n = PAX_c + PA center
        PAX = PAX + jnp.einsum("mij,j->mi", PA, center)
    else:
        PA = PAX = None
        P1 = jnp.zeros((M,), dt)
        PX = jnp.zeros((M, d), dt)
    return EStats(P1=P1, Pt1=Pt1, PX=PX, Np=Np, nll=nll, PA=PA, PAX=PAX, Sn=Sn)


def percov_objective(Sigma, Sn, Pt1, C):
    """The noise M-step's objective at fixed posteriors and transform,
    f(Sigma) = 1/2 sum_n [tr((Sigma + C_n)^-1 S_n) + Pt1_n log|Sigma + C_n|]."""
    An, logdet = inv_logdet_small(Sigma[None] + C)
    return 0.5 * (jnp.sum(An * Sn) + jnp.sum(Pt1 * logdet))
