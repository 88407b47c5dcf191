"""An approximate E-step for the phase of EM in which Sigma is large: Nystrom on the kernel.

While Sigma is large relative to the shape, every pair of points is within reach, so the local
E-step (``aniso_cpd_jax.estep_local``) has nothing to skip and the dense pass touches all
M x N pairs.  But then the kernel k(a, b) = exp(-|a - b|^2 / 2) between whitened points is
smooth over the whole cloud, and a few hundred landmark points z_1..z_r represent it well:

    K ~ K_TZ K_ZZ^+ K_ZX        (T: moved model points, X: observed points, all whitened)

Every statistic the M-steps consume is a product of K with a vector, so it costs O((M + N) r d)
instead of O(M N d):

* s_n = sum_m k(t_m, x_n) = [K_XZ (K_ZZ^+ (K_ZT 1))]_n, den_n = s_n + c (the outlier term),
  Pt1_n = s_n / den_n (times the weight), the log-likelihood from log den_n;
* with c_n = w_n / den_n: P1 = K_TZ (K_ZZ^+ (K_ZX c)) and PX = K_TZ (K_ZZ^+ (K_ZX (c x))).

Each product with the kernel columns K_TZ, K_XZ is streamed in cache-sized tiles
(``kernels.kernel_matmul``, the dense E-step's polynomial exp in float64 on CPU) and never
stored: formed in memory, the (M + N) x r columns make the pass memory-bound (figures on the
benchmarks page).

**Landmarks.**  Farthest-point sampling over the union of both whitened sets (under
``stop_gradient``), over an evenly strided subset of at most ``FPS_POINTS`` of them: each new
landmark is the point farthest from those already taken, so after r picks every sampled point
lies within the *cover radius* h of a landmark.  The approximation error is governed by h in
whitened units: as Sigma
shrinks, h grows and the approximation fails, which is what the checks below detect.  K_ZZ^+
is applied as a regularised solve (a Cholesky factor of K_ZZ + eps I, see
``_regularised_solver``) and held constant under differentiation (the gradient flows
through K_TZ and K_ZX).

**The error, and when the exact pass runs instead.**  There is no cheap rigorous bound for the
Nystrom error, so it is *estimated* in every iteration against the exact pass on a fixed,
strided sample of ``PROBES`` observed points (their column sums over all M model points) and
the same number of model points (their P1 over all N observed points, with the approximate
c_n).  The iteration keeps the approximation only when

* the cover radius is at most ``COVER_MAX`` (else nothing but the farthest-point sampling runs),
* every den_n is positive and finite, and
* the largest sampled error of log den_n and of log P1_m (over the sampled model points with
  at least 1e-3 of the largest P1; at least one of each set must be sampled) is at most
  ``bound`` (the E-step
  option's accepted error, 1e-7 by default; at least ``ROUNDING_ULPS`` ulps of the dtype, so
  that float32 runs can use it).

Otherwise the exact pass runs (``lax.cond``, decided for a whole batch under ``vmap``).  As the
error of log den_n is the error of observed point n's term of the objective, the recorded
objective is within about ``bound`` per observed point of the exact one where the sample is
representative; the sample is spread over the whole cloud (strided in the point order) and the
error varies smoothly with position, but it is an estimate, not a bound.

The approximate statistics are not those of a normalised posterior, so the EM monotonicity
argument holds only to within their error: a recorded increase of E by more than the run's
rounding level can occur in an iteration that used them.  The approximation is used only
while Sigma is large, far from the fixed point, so the result (and its implicit gradient, taken
at the fixed point) comes from exact or local E-steps.

Per-point covariances (``x_cov``) make the kernel differ per observed point, so they keep
their exact E-step.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .estep import EStats, estep, tile_exp, whitened_frame
from .kernels import kernel_matmul
from .linalg import batch_all

__all__ = ["NystromInfo", "estep_nystrom", "landmarks_fps", "COVER_MAX", "PROBES",
           "DEFAULT_RANK", "AUTO_MIN_POINTS"]

#: the approximation is not tried when the landmarks leave a point farther than this from every
#: landmark (whitened units): beyond it the approximation is too coarse to pass the check
COVER_MAX = 0.4
#: observed points and model points whose statistics are computed exactly as the error check
PROBES = 256
#: relative shift of the landmarks' kernel matrix before its Cholesky factor, per dtype
JITTER = {"float64": 1e-10, "float32": 1e-5}
#: the check accepts a sampled error of at least this many ulps of the dtype, whatever
#: ``bound`` is: the exact float32 statistics themselves differ by that much between two
#: summation orders (float64: 64 ulps = 1.4e-14, far below the default bound)
ROUNDING_ULPS = 64
#: the farthest-point sampling runs over at most this many points (half from each set)
FPS_POINTS = 2048
#: landmarks of ``EStep(nystrom=...)``'s automatic choice
DEFAULT_RANK = 512
#: the automatic choice uses it where both sets have at least this many points: below, the
#: landmarks' fixed cost (sampling, kernel columns, factor, check) is not won back against the
#: dense pass
AUTO_MIN_POINTS = 16000


#: diagnostics: None, or a host function f(info: NystromInfo of NumPy values) called (through
#: ``jax.debug.callback``) by every Nystrom E-step traced while it is set (benchmarks count the
#: approximate iterations with it); None adds nothing to the program
PROBE = None


class NystromInfo(NamedTuple):
    """What the Nystrom E-step did (traced scalars)."""

    used: jax.Array  # bool: the approximate statistics were used (False: the exact pass)
    cover: jax.Array  # the landmarks' cover radius, whitened units
    error: jax.Array  # largest sampled error of log den_n and log P1_m (inf: not computed)


def _kernel(A, B):
    """exp(-|a - b|^2 / 2) for every row pair, in the GEMM form (the sets are centred and, in
    the phase this E-step serves, within a few whitened units of the centre, so the form loses
    nothing that matters; the check below would see it).  Only the landmarks' own r x r
    matrix is formed this way; the products with the kernel columns are streamed."""
    d2 = jnp.sum(A * A, axis=1)[:, None] + jnp.sum(B * B, axis=1)[None, :] - 2.0 * (A @ B.T)
    return jnp.exp(-0.5 * jnp.maximum(d2, 0.0))


def landmarks_fps(P, valid, r: int, give_up: float = jnp.inf):
    """Farthest-point sampling of ``r`` rows of P among the valid ones.

    Starts from the valid point farthest from the origin (the sets are centred), then takes the
    point farthest from every landmark so far.  Returns (indices (r,), cover radius: the
    largest distance of a valid point to its nearest landmark).  Invalid points are never taken
    (if fewer than r are valid, valid points repeat and the cover radius is 0).

    ``give_up``: after r/4 picks, stop when the cover radius is still above it (the radius of a
    surface's cover shrinks about as 1/sqrt(picks), so the last 3r/4 picks could at best halve
    it); the cover radius returned is then the one reached, and the remaining indices are 0.
    """
    neg = jnp.asarray(-jnp.inf, P.dtype)
    d0 = jnp.where(valid, jnp.sum(P * P, axis=1), neg)
    i0 = jnp.argmax(d0).astype(jnp.int32)
    dmin = jnp.where(valid, jnp.sum((P - P[i0]) ** 2, axis=1), neg)
    quarter = max(1, r // 4)
    limit2 = jnp.asarray(give_up, P.dtype) ** 2

    def cond(carry):
        k, _, dmin = carry
        return (k < r) & ((k < quarter) | (jnp.max(dmin) <= limit2))

    def body(carry):
        k, idx, dmin = carry
        i = jnp.argmax(dmin).astype(jnp.int32)
        dmin = jnp.minimum(dmin, jnp.where(valid, jnp.sum((P - P[i]) ** 2, axis=1), neg))
        return k + 1, idx.at[k].set(i), dmin

    idx = jnp.zeros((r,), jnp.int32).at[0].set(i0)
    _, idx, dmin = lax.while_loop(cond, body, (jnp.asarray(1, jnp.int32), idx, dmin))
    cover = jnp.sqrt(jnp.maximum(jnp.max(dmin), 0.0))
    return idx, cover


def _regularised_solver(K):
    """v -> (K + eps I)^-1 v for the landmarks' kernel matrix K, by one Cholesky factor.

    K is PSD but numerically singular (landmarks a fraction of a kernel width apart); the shift
    eps = JITTER * mean(diag K) makes it factorable at an error no larger than an exact
    pseudo-inverse's, in a fraction of an eigendecomposition's time.  The inverse is never
    formed: that would mix the amplified rounding of the small eigenvalues into every entry."""
    r = K.shape[0]
    eps = JITTER[K.dtype.name] * jnp.trace(K) / r
    C = jnp.linalg.cholesky(K + eps * jnp.eye(r, dtype=K.dtype))

    def solve(v):
        u = jax.scipy.linalg.solve_triangular(C, v, lower=True)
        return jax.scipy.linalg.solve_triangular(C.T, u, lower=False)
    return solve


def _probe_index(n: int, p: int):
    """``p`` indices spread evenly over range(n) (all of them when n <= p)."""
    if n <= p:
        return jnp.arange(n)
    return jnp.asarray([int(round(i * (n - 1) / (p - 1))) for i in range(p)], jnp.int32)


def estep_nystrom(
    X, T, L, w, x_weights, y_weights, block: int | None = None, *,
    rank: int = DEFAULT_RANK, bound: float = 1e-7, fallback=None,
) -> tuple[EStats, NystromInfo]:
    """E-step statistics from a Nystrom approximation of the kernel, or from ``fallback``.

    Same arguments and statistics as :func:`aniso_cpd_jax.estep.estep`; ``rank`` (static) the
    number of landmarks, ``bound`` the largest accepted sampled error (see the module
    docstring), ``fallback`` a function of no arguments returning the exact EStats (default:
    the dense pass with ``block``).  Returns (EStats, NystromInfo).
    """
    N, d = X.shape
    M = T.shape[0]
    dtype = X.dtype
    sg = lax.stop_gradient
    if fallback is None:
        def fallback():
            return estep(X, T, L, w, x_weights, y_weights, block)
    r = int(min(rank, min(M, FPS_POINTS // 2) + min(N, FPS_POINTS // 2)))

    fr = whitened_frame(X, T, L, w, x_weights, y_weights)
    xv, tv, Meff, Neff = fr["xv"], fr["tv"], fr["Meff"], fr["Neff"]
    logc, logdetS, Xw, Tw = fr["logc"], fr["logdetS"], fr["Xw"], fr["Tw"]

    # the landmarks: farthest-point sampling over an evenly strided subset of both sets (at most
    # FPS_POINTS; the probes check the points outside it)
    jt, jx = _probe_index(M, FPS_POINTS // 2), _probe_index(N, FPS_POINTS // 2)
    Pall = sg(jnp.concatenate([Tw[jt], Xw[jx]], axis=0))
    idx, cover = landmarks_fps(Pall, jnp.concatenate([tv[jt], xv[jx]]), r,
                               give_up=2.0 * COVER_MAX)
    try_it = batch_all(cover <= COVER_MAX)

    def approx():
        # every kernel product is streamed in cache-sized tiles, never materialised (module doc)
        Z = Pall[idx]
        solve = _regularised_solver(sg(_kernel(Z, Z)))
        tvf = tv.astype(dtype)  # padded model points: 0
        exp = tile_exp(dtype)  # the dense E-step's

        def kmm(A, B, V):  # K(A, B) @ V, streamed
            return kernel_matmul(A, B, 1.0, V, exp=exp)

        a = solve(kmm(Z, Tw, tvf[:, None]))  # (r, 1): K_ZZ^+ K_ZT 1
        s = kmm(Xw, Z, a)[:, 0]
        den = s + jnp.exp(logc)
        okden = jnp.all(jnp.where(xv, (den > 0) & jnp.isfinite(den), True))
        dens = jnp.where(xv & (den > 0), den, 1.0)
        c = jnp.where(xv, x_weights / dens, 0.0)
        V = kmm(Z, Xw, jnp.concatenate([c[:, None], c[:, None] * X], axis=1))
        R = kmm(Tw, Z, solve(V)) * tvf[:, None]  # (M, d+1): [P1, PX]
        P1, PX = R[:, 0], R[:, 1:]
        Pt1 = s * c
        ll = jnp.sum(jnp.where(xv, x_weights * jnp.log(dens), 0.0))
        const = (jnp.log1p(-w) - jnp.log(Meff) - 0.5 * d * math.log(2.0 * math.pi)
                 - 0.5 * logdetS)
        st = EStats(P1=P1, Pt1=Pt1, PX=PX, Np=jnp.sum(P1), nll=-(Neff * const + ll))
        # the check: exact column sums of sampled observed points, exact P1 of sampled model
        # points (with the approximate c), against the approximation
        jn = _probe_index(N, PROBES)
        s_ex = kmm(Xw[jn], Tw, tvf[:, None])[:, 0]
        den_ex = s_ex + jnp.exp(logc)
        e_col = jnp.where(xv[jn] & (den_ex > 0),
                          jnp.abs(jnp.log(jnp.where(den[jn] > 0, den[jn], 1.0) / den_ex)), 0.0)
        e_col = jnp.where(xv[jn] & (den[jn] <= 0), jnp.inf, e_col)
        jm = _probe_index(M, PROBES)
        p1_ex = kmm(Tw[jm], Xw, c[:, None])[:, 0]
        big = tv[jm] & (p1_ex > 1e-3 * jnp.max(p1_ex))  # rows with posterior mass
        e_row = jnp.where(big, jnp.abs(jnp.log(jnp.maximum(P1[jm], jnp.finfo(dtype).tiny) / jnp.where(
            big, p1_ex, 1.0))), 0.0)
        err = sg(jnp.maximum(jnp.max(e_col), jnp.max(e_row)))
        # no valid sampled point (a set mostly of padding) checks nothing: not accepted
        sampled = jnp.any(xv[jn]) & jnp.any(big)
        err = jnp.where(okden & sampled & jnp.isfinite(err), err, jnp.inf)
        return st, err

    def skip():
        z = jnp.zeros((), dtype)
        st = EStats(P1=jnp.zeros((M,), dtype), Pt1=jnp.zeros((N,), dtype),
                    PX=jnp.zeros((M, d), dtype), Np=z, nll=z)
        return st, z + jnp.inf

    st_a, err = lax.cond(try_it, approx, skip)
    # float32's own rounding of a column sum is ~1e-7 relative: accept a few ulps at least
    tol = max(float(bound), ROUNDING_ULPS * float(jnp.finfo(dtype).eps))
    use = batch_all(err <= tol)
    st = lax.cond(use, lambda: st_a, fallback)
    info = NystromInfo(used=use, cover=cover, error=err)
    if PROBE is not None:
        probe = PROBE
        jax.debug.callback(lambda *a: probe(NystromInfo(*a)), *sg(tuple(info)))
    return st, info
