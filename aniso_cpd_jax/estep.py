"""E-step: whitened Mahalanobis distances -> posterior statistics P1, Pt1, PX and the objective.

The E-step is the only place that touches all M x N pairs.  It produces the sufficient
statistics that every M-step consumes:

* ``P1``  (M,)   row sums of the posterior matrix P,
* ``Pt1`` (N,)   column sums of P,
* ``PX``  (M, d) P @ X,
* ``Np``  scalar  sum of P,
* ``nll`` scalar  -sum_n log p(x_n) at the parameters the posteriors were computed at.

Everything is done in log space (log-sum-exp per column, outlier constant folded in as one
more "component"), so no 0/0 can occur.  Per-point weights (0/1 masks for padded batches, or
any non-negative weights) are honoured exactly: a point of weight 0 contributes nothing.

X is processed in column blocks inside a ``lax.scan`` so that the M x N posterior is never
materialised for large problems (memory O((M + N) d + M * block)); the block body is wrapped
in ``jax.checkpoint`` so reverse-mode differentiation does not store M x N either.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Float

__all__ = ["EStats", "estep", "choose_block", "whiten"]


class EStats(NamedTuple):
    """Posterior sufficient statistics of one E-step."""

    P1: Float[Array, " M"]
    Pt1: Float[Array, " N"]
    PX: Float[Array, "M d"]
    Np: Float[Array, ""]
    nll: Float[Array, ""]
    #: with per-point covariances (``register(x_cov=...)``, :mod:`aniso_cpd_jax.percov`) the
    #: transform M-steps consume these instead of (P1, PX, Sigma): PA_m = sum_n p_mn A_n and
    #: PAX_m = sum_n p_mn A_n x_n with A_n = (Sigma + C_n)^-1; None otherwise
    PA: Float[Array, "M d d"] | None = None
    PAX: Float[Array, "M d"] | None = None
    #: per-point scatter S_n = sum_m p_mn (x_n - t_m)(x_n - t_m)^T (per-point covariances, the
    #: noise M-step's input); None otherwise
    Sn: Float[Array, "N d d"] | None = None


def choose_block(M: int, N: int) -> int:
    """Block size (number of X points per block) for the streamed E-step.

    Each M x B tile is streamed through ~4 passes (GEMM, column max, exp + column sum, GEMM), so
    the block keeps the tile near 2^18-2^19 entries (cache resident) and at least 32 columns,
    which amortises the block loop's fixed cost per step; one dense block while M * N <= 2^18
    (the scan would only add overhead).  Timings: the documentation's architecture page.
    """
    if M * N <= (1 << 18):
        return N
    b = max(32, min(1024, (1 << 19) // max(M, 1)))
    return int(min(b, N))


def whiten(Z: Float[Array, "K d"], L: Float[Array, "d d"], center: Float[Array, " d"]):
    """Return L^{-1} (z - center) for every row z (rows of the result are whitened points).

    The d x d inverse is formed (one tiny triangular solve) and applied as a GEMM: a
    triangular solve with all K points as right-hand sides would be a LAPACK call whose batched
    form (under vmap) jaxlib splits over the thread pool -- see ``aniso_cpd_jax.linalg``.
    """
    d = L.shape[0]
    Linv = jax.scipy.linalg.solve_triangular(L, jnp.eye(d, dtype=L.dtype), lower=True)
    return (Z - center) @ Linv.T


# exp(r) on |r| <= ln2/2: the degree-11 (float64) / degree-6 (float32) polynomial interpolating
# exp at the Chebyshev nodes of that interval, in the monomial basis (computed in 50-digit
# arithmetic and rounded; the interpolation error is 4.2e-18 / 2.5e-9 relative, far below one
# ulp, so the evaluation's rounding dominates)
_EXP_COEF = {
    "float64": (1.0, 1.0, 0.5000000000000019, 0.1666666666666668, 0.0416666666664881,
                0.008333333333319601, 0.0013888888952314775, 0.00019841269890047113,
                2.4801485482328494e-05, 2.755724091857897e-06, 2.763263963904103e-07,
                2.5110037605963777e-08),
    "float32": (1.0, 1.0, 0.5, 0.16666415333747864, 0.04166635125875473, 0.00837512593716383,
                0.0013941108481958508),
}
# per dtype: ln2 split in a high part with trailing zero bits (k * hi is exact) and the rest;
# the flush threshold (just above the log of the smallest normal number); the clamp above; the mantissa width;
# the exponent bias; the integer type of the bit pattern
_EXP_CONST = {
    "float64": (6.93147180369123816490e-01, 1.90821492927058770002e-10, -708.3964, 709.0, 52, 1023,
                jnp.int64),
    "float32": (0.693359375, -2.12194440e-4, -87.3365, 88.0, 23, 127, jnp.int32),
}


@jax.custom_jvp
def poly_exp(x):
    """exp(x) as a vectorisable polynomial (plain jnp ops, fused by XLA into the loop around it).

    Cody-Waite range reduction x = k ln2 + r (k = round(x / ln2), ln2 split in hi + lo so
    r is exact to a few ulp), a polynomial for exp(r) on |r| <= ln2/2 (``_EXP_COEF``), and 2^k
    built from its bit pattern: the integer k + bias sits in the low mantissa bits of the float
    k + (1.5 * 2^m + bias) and is shifted into the exponent field.  Within 2 ulp of the exact
    exp in float64 and float32 (tests/test_estep.py checks it).

    Domain: meant for x <= 0 (the E-step's arguments).  Below -708.3964 in float64 / -87.3365 in
    float32 (just above the log of the smallest normal number) the result is exactly 0: subnormal
    results are flushed, and -inf and huge negative values (the -1e300 / -1e30 of padded model
    points) give 0 with no garbage from the bit pattern; NaN stays NaN; above 709 / 88 the
    result is inf.  Differentiable through its custom JVP (d exp = exp * t).

    Used for the float64 tile of the dense E-step on CPU (``_block_stats``), where XLA's exp is a
    rational approximation with a vector division and this polynomial is faster; float32 keeps
    ``jnp.exp``, which is already a polynomial there (figures: ``benchmarks/estep_floor.py`` and
    the architecture page).
    """
    dt = jnp.result_type(x)
    hi, lo, x_min, x_max, m, bias, itype = _EXP_CONST[jnp.dtype(dt).name]
    coef = _EXP_COEF[jnp.dtype(dt).name]
    xc = jnp.clip(x, x_min, x_max)
    k = lax.round(xc * (1.0 / math.log(2.0)), lax.RoundingMethod.TO_NEAREST_EVEN)
    r = (xc - k * hi) - k * lo
    p = jnp.full_like(r, coef[-1])
    for cj in coef[-2::-1]:
        p = p * r + cj
    shifted = k + (1.5 * 2.0**m + bias)  # exact: an integer below 2^(m+1)
    scale = lax.bitcast_convert_type(lax.bitcast_convert_type(shifted, itype) << m, dt)
    y = p * scale
    y = jnp.where(x < x_min, jnp.zeros_like(y), y)
    return jnp.where(x > x_max, jnp.full_like(y, jnp.inf), y)


@poly_exp.defjvp
def _poly_exp_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    y = poly_exp(x)
    return y, y * t


def tile_exp(dtype):
    """The exp of the E-steps' kernel tiles: ``poly_exp`` in float64 on CPU (XLA's float64 exp
    divides there), ``jnp.exp`` otherwise."""
    cpu = jax.default_backend() == "cpu"
    return poly_exp if (jnp.dtype(dtype) == jnp.float64 and cpu) else jnp.exp


def column_posteriors(g, lc, half_q, xb_w, exp=jnp.exp):
    """The log-sum-exp over the model points of one block's tile, shared by every E-step.

    g (M, B): log-kernels without the per-column term -half_q (= -x^T A x / 2); lc (B,): the
    log outlier constant in the same shifted frame (-inf when w = 0); xb_w (B,): weights.
    Returns (ek, s, c, lse): ek = exp(g - column max), s its column sums, c = w_n / den_n (the
    factor that turns ek's column n into posteriors) and lse = log(sum_m exp(-d2_mn/2) + c_n).
    ``exp`` evaluates the tile's exponentials (``_block_stats`` passes ``poly_exp`` in float64).
    """
    mx = jnp.maximum(jnp.max(g, axis=0), lc)  # finite: every column has a valid model point
    ek = exp(g - mx[None, :])
    s = jnp.sum(ek, axis=0)
    den = s + jnp.exp(lc - mx)
    # weight-0 (padded) columns may sit anywhere, den can underflow there: keep them out exactly
    den = jnp.where(xb_w > 0, den, 1.0)
    lse = mx - half_q + jnp.log(den)
    return ek, s, xb_w / den, lse


def _block_stats(A, logc, Xb, Xwb, xb_w, exp=None):
    """Statistics of one block of X (the only O(M * B) work of the E-step).

    A: (M, d+1) = [t~_m, -|t~_m|^2 / 2] for valid model points (a huge negative last entry for
    padded ones); Xb: (B, d) raw X block (for PX); Xwb: (B, d) whitened centred X block;
    xb_w: (B,) weights.

    One GEMM gives g_mn = t~_m . x~_n - |t~_m|^2/2 = -d2_mn/2 + |x~_n|^2/2 (the GEMM form of
    the squared Mahalanobis distance on centred whitened coordinates); the |x~_n|^2/2 term is
    carried in the log-sum-exp shift, so the M x B tile needs no elementwise pre-pass.  A second
    GEMM with the (B, d+1) matrix [x_n c_n, c_n], c_n = w_n / den_n, gives PX and P1 together;
    Pt1 is the column sum of the exponentials times c_n.  Each exp is evaluated once, by
    ``exp`` (None: ``poly_exp`` in float64 on CPU, ``jnp.exp`` otherwise; see ``poly_exp`` for
    the measurement).

    The shift is the exact column max (stable for far outliers too).  A cheaper bound shift with
    a ``lax.cond`` fallback saved no time and its cond, batched into a select under ``vmap``,
    broke reverse mode through a vmapped ``register`` (architecture page).
    """
    B, d = Xwb.shape
    if exp is None:
        exp = tile_exp(Xwb.dtype)
    half_x2 = 0.5 * jnp.sum(Xwb * Xwb, axis=1)
    Xa = jnp.concatenate([Xwb, jnp.ones_like(Xwb[:, :1])], axis=1)  # (B, d+1)
    g = A @ Xa.T  # (M, B)
    lc = logc + half_x2  # outlier term in the same shifted frame, -inf when w = 0
    ek, s, c, lse = column_posteriors(g, lc, half_x2, xb_w, exp)
    V = jnp.concatenate([Xb * c[:, None], c[:, None]], axis=1)  # (B, d+1)
    R = ek @ V  # (M, d+1): [PX, P1]
    Pt1 = s * c
    ll = jnp.sum(jnp.where(xb_w > 0, xb_w * lse, 0.0))
    return R[:, d], Pt1, R[:, :d], ll


def outlier_logc(d: int, L, w, Meff, Neff, dtype):
    """The uniform outlier term's log constant and log|Sigma|, shared by every E-step kind.

    log c = (d/2) log 2 pi + 1/2 log|Sigma| + log(w/(1-w)) + log(M/N) with M, N the weighted
    counts; -inf when w = 0 (no outlier term).  ``L`` is Sigma's Cholesky factor.
    """
    logdetS = 2.0 * jnp.sum(jnp.log(jnp.diag(L)))
    logw = jnp.where(w > 0, jnp.log(jnp.where(w > 0, w, 1.0)), -jnp.inf)
    logc = (0.5 * d * math.log(2.0 * math.pi) + 0.5 * logdetS + logw - jnp.log1p(-w)
            + jnp.log(Meff) - jnp.log(Neff)).astype(dtype)
    return logc, logdetS


def whitened_frame(X, T, L, w, x_weights, y_weights):
    """What the sparse E-steps (local, Nystrom) start from: the real points' masks (xv, tv),
    the weighted counts (Meff, Neff), the outlier constant and log|Sigma|
    (:func:`outlier_logc`), the centre (weighted mean of X, no gradient) and both sets
    whitened about it.  Returns a dict."""
    d = X.shape[1]
    Meff = jnp.sum(y_weights)
    Neff = jnp.sum(x_weights)
    logc, logdetS = outlier_logc(d, L, w, Meff, Neff, X.dtype)
    center = lax.stop_gradient(jnp.sum(X * x_weights[:, None], axis=0) / Neff)
    return dict(xv=x_weights > 0, tv=y_weights > 0, Meff=Meff, Neff=Neff, logc=logc,
                logdetS=logdetS, center=center, Xw=whiten(X, L, center),
                Tw=whiten(T, L, center))


def estep(
    X: Float[Array, "N d"],
    T: Float[Array, "M d"],
    L: Float[Array, "d d"],
    w: Float[Array, ""],
    x_weights: Float[Array, " N"],
    y_weights: Float[Array, " M"],
    block: int | None = None,
) -> EStats:
    """Posterior statistics for the mixture of Gaussians N(t_m, Sigma) plus a uniform outlier term.

    Args:
      X: (N, d) observed points.  T: (M, d) transformed model points.
      L: lower Cholesky factor of Sigma (Sigma = L L^T).
      w: outlier weight in [0, 1).
      x_weights, y_weights: non-negative point weights (1 for a real point, 0 for padding).
      block: number of X points per block (static); ``None`` picks automatically.

    Returns:
      EStats with P1, Pt1, PX, Np and nll = -sum_n x_w[n] log p(x_n).
    """
    N, d = X.shape
    M = T.shape[0]
    dtype = X.dtype
    if block is None:
        block = choose_block(M, N)
    block = int(max(1, min(block, N)))

    Meff = jnp.sum(y_weights)
    Neff = jnp.sum(x_weights)
    logc, logdetS = outlier_logc(d, L, w, Meff, Neff, dtype)

    # centre on a common point (weighted mean of X) before whitening: keeps the GEMM form exact
    center = jnp.sum(X * x_weights[:, None], axis=0) / Neff
    center = lax.stop_gradient(center)
    Tw = whiten(T, L, center)
    # padded model points: a huge finite (not infinite: 0 * inf inside a GEMM kernel is NaN)
    # negative log-kernel, so exp underflows to exactly 0
    masked = -1e300 if dtype == jnp.float64 else -1e30
    neg_half_t2 = jnp.where(y_weights > 0, -0.5 * jnp.sum(Tw * Tw, axis=1), masked)
    A = jnp.concatenate([Tw, neg_half_t2[:, None]], axis=1)  # (M, d+1)

    nblk = -(-N // block)
    Npad = nblk * block
    if Npad != N:
        pad = Npad - N
        Xp = jnp.concatenate([X, jnp.broadcast_to(center, (pad, d)).astype(dtype)], axis=0)
        xwp = jnp.concatenate([x_weights, jnp.zeros((pad,), dtype)])
    else:
        Xp, xwp = X, x_weights
    Xw = whiten(Xp, L, center)

    if nblk == 1:
        P1, Pt1, PX, ll = _block_stats(A, logc, Xp, Xw, xwp)
    else:
        body_fn = jax.checkpoint(_block_stats)

        def body(carry, xs):
            P1a, PXa, lla = carry
            Xb, Xwb, xb_w = xs
            P1b, Pt1b, PXb, llb = body_fn(A, logc, Xb, Xwb, xb_w)
            return (P1a + P1b, PXa + PXb, lla + llb), Pt1b

        # every carry built from the data, none from logc (= -inf at w = 0)
        init = (jnp.zeros_like(T[:, 0]), jnp.zeros_like(T), jnp.zeros_like(A[0, 0]))
        (P1, PX, ll), Pt1 = lax.scan(
            body, init,
            (Xp.reshape(nblk, block, d), Xw.reshape(nblk, block, d), xwp.reshape(nblk, block)))
        Pt1 = Pt1.reshape(Npad)
    Pt1 = Pt1[:N]
    Np = jnp.sum(P1)
    # -log p(x_n) = -[log((1-w)/M) - (d/2) log 2pi - 1/2 log|Sigma| + lse_n]
    const = jnp.log1p(-w) - jnp.log(Meff) - 0.5 * d * math.log(2.0 * math.pi) - 0.5 * logdetS
    nll = -(Neff * const + ll)
    return EStats(P1=P1, Pt1=Pt1, PX=PX, Np=Np, nll=nll)
