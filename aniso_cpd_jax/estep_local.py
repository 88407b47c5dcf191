"""A local E-step: only the pairs in neighbouring cells of a grid in whitened space.

Once Sigma is small relative to the shape, almost every posterior p_mn is zero to rounding:
the kernel exp(-d2_mn / 2) of a pair at whitened distance d_mn >= r is at most exp(-r^2 / 2)
(r = 8: 1.3e-14).  This module computes the E-step statistics of :mod:`aniso_cpd_jax.estep`
(P1, Pt1, PX, Np, nll) from the pairs that are close, with static shapes under ``jit``:

1. **Grid.**  Both sets are whitened as in the dense E-step (x~ = L^-1 (x - c), c the weighted
   mean of X) and binned into cubic cells of side h >= r (h = r unless the grid would have more
   than 2^31 cells; one empty margin cell on every side).  Cell ids are linear, the last axis
   fastest, so the 3 cells (i, j, k-1..k+1) of one column are contiguous in id order: the
   3^d neighbouring cells of a point are 3^(d-1) *ranges* of the points sorted by cell id.
   Their ends come from a table of cell starts (a histogram of the sorted ids and its prefix
   sum) while the grid has <= 16 (M + N) cells, else from binary searches.  Indices, counts
   and the grid are computed under ``stop_gradient``.
2. **Pass 1 (columns).**  For every observed point its ranges of sorted model points are
   compacted into chunks of CHUNK = 8 consecutive slots (a range of n points takes
   ceil(n / 8) chunks); slots past a range's end are masked.  The observed points (sorted by
   cell, so neighbours need similar numbers of chunks) go in blocks of 1024; a block runs
   ceil(its most chunks / STEP) steps of STEP = 16 chunks each, so the work follows the local
   density rather than the densest point of the whole set.  The coordinates are gathered one
   feature at a time.  This gives s_n = sum over the candidates of
   exp(-d2_mn / 2) (differences taken directly, no GEMM form: exact for far-from-centre
   points), hence den_n = s_n + exp(log c), Pt1, the log-likelihood and c_n = w_n / den_n.
3. **Pass 2 (rows).**  The same for every model point over its ranges of sorted observed points:
   P1_m = sum k_mn c_n, PX_m = sum k_mn c_n x_n.  The neighbourhood relation of cells is
   symmetric, so both passes sum over the same set of pairs: the statistics are exactly those
   of the truncated posterior q (p restricted to the pairs in neighbouring cells and
   renormalised per observed point, outlier term included).

**The neglected mass.**  A model point outside the 3^d cells around x_n lies at whitened
distance >= g_n = h (1 + min_a min(f_a, 1 - f_a)) from it (f: x_n's fractional position in its
cell), so the omitted part of the sum is at most omit_n exp(-g_n^2 / 2), omit_n the number of
valid model points not among the candidates.  With delta_n = omit_n exp(-g_n^2/2) / den_n:

* the local objective exceeds the exact one by at most B = sum_n w_n log(1 + delta_n)
  (0 <= nll_local - nll_exact <= B), and the omitted posterior mass of x_n is at most
  delta_n / (1 + delta_n) <= log(1 + delta_n), so B also bounds the neglected posterior mass;
* q is a valid distribution, so an M-step on its statistics increases EM's lower bound
  F(q, theta): E_exact(theta_k+1) <= E_local(theta_k), hence
  E_local(theta_k+1) <= E_local(theta_k) + B_k+1.  The recorded history is monotone to within
  the bound of each iteration.

**When the dense E-step runs instead** (inside ``jit``, ``lax.cond``, decided for a whole batch
under ``vmap``): when some point of either pass needs more chunks than the capacity
(:func:`local_capacity`: 1/5 of the smaller set's size in slots; always the case while Sigma is
large and every pair is within reach), or when B > ``bound`` * (number of observed points),
default 1e-7 nats per point (a point with no candidate at all and w = 0 has delta_n = inf).
So every iteration's objective is within 1e-7 N of the exact one, far below the stopping
test's resolution tol |E|.

**One compiled body.**  A block's chunk loop is a ``lax.scan`` over the capacity's steps whose
body is a ``lax.cond``: the steps a block does not need cost a predicate each, so one compiled
body serves every density (one static capacity per density level would each be compiled;
figures on the benchmarks page).

Gradients: the gathered computation is differentiable in X, T and L (hence Sigma); only the
integer indices are constant.  jit, vmap, float32 and float64 work.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .estep import EStats, estep, whitened_frame
from .linalg import batch_all

__all__ = ["LocalInfo", "estep_local", "local_capacity", "resolve_estep", "resolve_nystrom",
           "ESTEPS", "RADIUS", "BOUND", "AUTO_MIN_POINTS", "CHUNK", "STEP"]

#: the E-step choices of ``register(estep=...)``
ESTEPS = ("dense", "local", "auto")
#: ``"auto"`` uses the local E-step when both sets have at least this many points and d <= 3:
#: there the iterations it makes cheaper outweigh its extra compilation (the crossover:
#: benchmarks/estep_local.py, results in benchmarks/results/estep_local.md)
AUTO_MIN_POINTS = 8000

#: truncation radius in whitened units: an omitted pair's kernel is <= exp(-RADIUS^2 / 2)
RADIUS = 8.0
#: largest accepted bound on the objective's error, nats per observed point (else: dense)
BOUND = 1e-7
#: slots per chunk of a candidate list (the innermost, vectorised axis)
CHUNK = 8
#: chunks per step of a block's chunk loop: a block of queries runs ceil(its most chunks /
#: STEP) steps
STEP = 16
_SENTINEL = 2**31 - 1  # cell id of invalid points: sorts after every real cell
#: diagnostics: None, or a host function f(info: LocalInfo of NumPy values) called (through
#: ``jax.debug.callback``) by every local E-step traced while it is set (benchmarks count the
#: local and dense iterations with it); None adds nothing to the program
PROBE = None


class LocalInfo(NamedTuple):
    """What the local E-step did (all traced scalars)."""

    local: jax.Array  # bool: the local statistics were used (False: the dense fallback)
    bound: jax.Array  # bound B on nll_local - nll_exact (0 when dense); inf if not computed
    max_count: jax.Array  # int: the most chunks any point of either pass needs
    capacity: jax.Array  # int: the most chunks a point may need (beyond it: dense)


@jax.custom_batching.custom_vmap
def _batch_max(i):
    """``i`` itself; under ``vmap`` the unbatched max over the batch (a real switch for all)."""
    return i


@_batch_max.def_vmap
def _batch_max_vmap(axis_size, in_batched, i):
    (b,) = in_batched
    return (jnp.max(i, axis=0) if b else i), False


# --------------------------------------------------------------------------------------------
# grid
# --------------------------------------------------------------------------------------------

def _axis_cap(d: int) -> int:
    """Most cells per axis (margins excluded) so that the grid has < 2^31 cells."""
    return max(1, int(math.floor(2.0 ** (30.9 / d))) - 3)


def _grid(Xw, Tw, xv, tv, radius):
    """(lo, h, dims, strides) of the cell grid covering the valid points of both sets."""
    d = Xw.shape[1]
    big = jnp.asarray(jnp.finfo(Xw.dtype).max, Xw.dtype)
    lo = jnp.minimum(jnp.min(jnp.where(xv[:, None], Xw, big), axis=0),
                     jnp.min(jnp.where(tv[:, None], Tw, big), axis=0))
    hi = jnp.maximum(jnp.max(jnp.where(xv[:, None], Xw, -big), axis=0),
                     jnp.max(jnp.where(tv[:, None], Tw, -big), axis=0))
    ext = hi - lo
    h = jnp.maximum(jnp.asarray(radius, Xw.dtype), jnp.max(ext) / _axis_cap(d) * 1.0001)
    dims = jnp.floor(ext / h).astype(jnp.int32) + 3
    st = [jnp.ones((), jnp.int32)]
    for a in range(d - 1, 0, -1):  # last axis fastest
        st.insert(0, st[0] * dims[a])
    return lo, h, dims, jnp.stack(st)


def _cells(Z, valid, lo, h, dims, strides):
    """Integer cell coordinates (K, d) (margin 1), linear ids (K,) (sentinel if invalid) and
    the gap g (K,): the whitened distance beyond which no point lies outside the 3^d block."""
    u = (Z - lo) / h
    fl = jnp.floor(u)
    coord = jnp.clip(fl.astype(jnp.int32) + 1, 1, dims - 2)
    f = u - fl
    gap = h * (1.0 + jnp.min(jnp.minimum(f, 1.0 - f), axis=1))
    ids = jnp.where(valid, jnp.sum(coord * strides, axis=1), _SENTINEL)
    return coord, ids, gap


def _offsets(d: int):
    """The 3^(d-1) offsets of the columns on the leading d-1 axes (the last axis is a range)."""
    offs = [[]]
    for _ in range(d - 1):
        offs = [o + [k] for o in offs for k in (-1, 0, 1)]
    return jnp.asarray(offs, jnp.int32).reshape(len(offs), d - 1)


def _range_ids(coord, strides):
    """First cell id and one past the last of each neighbour column of each point (2, K, R):
    the columns are contiguous id ranges (i, j, k-1 .. k+1)."""
    d = coord.shape[1]
    offs = _offsets(d)  # (R, d-1)
    lead = (jnp.sum(coord[:, :-1] * strides[:-1], axis=1)[:, None]
            + jnp.sum(offs * strides[None, :-1], axis=1)[None, :])  # (K, R)
    k = coord[:, -1:]
    return jnp.stack([lead + (k - 1), lead + (k + 2)])


def _ranges(coord, valid, sorted_ids, strides, n_cells, table_cap):
    """Start (K, R) and count (K, R) of each neighbour column of each query point in the
    sorted ids of the other set (count 0 for invalid queries).

    The start of cell id c is the number of ids < c.  While the grid has at most ``table_cap``
    cells (static) that is read from a table of every cell's start (a histogram and its prefix
    sum: O(n + cells), then two gathers per column); otherwise two binary searches per column
    (the table is faster where it fits; architecture page)."""
    q = _range_ids(coord, strides)  # (2, K, R)

    def table():
        cnt = jnp.zeros((table_cap + 1,), jnp.int32).at[jnp.minimum(sorted_ids, table_cap)].add(
            1, indices_are_sorted=True)
        first = jnp.cumsum(cnt) - cnt  # ids < c
        return jnp.take(first, jnp.minimum(q, table_cap), mode="clip")

    def search():
        # ids are integers: the end of cell hi (side "right") is the start of hi + 1, so both
        # ends are one "left" search
        return jnp.searchsorted(sorted_ids, q.reshape(-1), side="left",
                                method="scan").reshape(q.shape).astype(jnp.int32)

    pos = lax.cond(batch_all(n_cells <= table_cap), table, search)
    start, end = pos[0], pos[1]
    cnt = jnp.where(valid[:, None], end - start, 0)
    return start.astype(jnp.int32), cnt.astype(jnp.int32)


# --------------------------------------------------------------------------------------------
# the two passes
# --------------------------------------------------------------------------------------------

def _n_chunks(cnt, c0):
    """Chunks of c0 slots each range needs (K, R) and their total per query (K,)."""
    nch = (cnt + (c0 - 1)) // c0
    return nch, jnp.sum(nch, axis=1)


def _slot_plan(start, cnt, c0):
    """What :func:`_slots_at` needs of a block of queries' R ranges: the exclusive prefix sums
    of their chunk counts (choff, (B, R)), the slot of chunk 0 of each range (shift) and the
    ranges' ends.  Computed once per block, before its chunk loop."""
    nch, _ = _n_chunks(cnt, c0)
    choff = jnp.cumsum(nch, axis=1) - nch  # (B, R)
    return choff, start - choff * c0, start + cnt


def _slots_at(plan, k0, K, c0):
    """The slots of chunks k0 .. k0 + K - 1 of each query of a block: chunk k belongs to the
    range r with choff_r <= k < choff_r+1, its slots are start_r + (k - choff_r) c0 + lane,
    valid while < start_r + cnt_r.  Chunks past the query's total start beyond its last range's
    end, so all their slots are invalid.  Returns the slot indices (B, K, c0) and their
    validity."""
    choff, shift, end = plan
    k = k0 + jnp.arange(K, dtype=jnp.int32)[None, :]
    base = shift[:, :1] + k * c0
    stop = jnp.broadcast_to(end[:, :1], base.shape)
    for r in range(1, choff.shape[1]):  # R - 1 compare-selects per chunk, no gather
        m = k >= choff[:, r:r + 1]
        base = jnp.where(m, shift[:, r:r + 1] + k * c0, base)
        stop = jnp.where(m, end[:, r:r + 1], stop)
    idx = base[..., None] + jnp.arange(c0, dtype=jnp.int32)
    return idx, idx < stop[..., None]


def _gather(cols, idx):
    """cols[f, idx] for each feature row f of the (F, n + pad) structure of arrays: one 1-D
    gather per feature (faster than gathering (d,)-rows and reducing over a trailing axis of
    size d)."""
    return [jnp.take(col, idx, mode="clip") for col in cols]


def _sqdist(cands, q):
    """sum_a (cand_a - q_a)^2 over the gathered (B, K, c0) coordinates and the (B, d) queries."""
    d2 = 0.0
    for a, ca in enumerate(cands):
        diff = ca - q[:, a, None, None]
        d2 = d2 + diff * diff
    return d2


def _block_rows(n: int) -> int:
    """Queries per block: a step's candidate tile (queries x STEP x CHUNK slots) near 2^17
    entries."""
    return int(max(1, min(n, (1 << 17) // (STEP * CHUNK))))


def _block_steps(tot, per: int):
    """Chunk steps each block of ``per`` consecutive (sorted) queries runs: ceil(the block's
    most chunks / STEP), (nb,) int32.  Under ``vmap`` the elementwise max over the batch, so
    every item runs the same steps and the conditional in the chunk loop stays a real one."""
    n = tot.shape[0]
    nb = -(-n // per)
    t = jnp.concatenate([tot, jnp.zeros((nb * per - n,), tot.dtype)]).reshape(nb, per)
    return _batch_max((jnp.max(t, axis=1) + (STEP - 1)) // STEP)


def _chunk_loop(work, init, steps, max_steps: int):
    """acc = work(acc, k0) for k0 = 0, STEP, 2 STEP, ... while below ``steps`` * STEP.

    A ``lax.scan`` of ``max_steps`` (static) steps whose body is a ``lax.cond``: the steps a
    block does not need cost one predicate each.  One compiled body serves every density of
    points (a ``while_loop`` with the traced count would too, but it cannot be differentiated
    in reverse mode).  ``work`` is checkpointed, so reverse mode stores one accumulator per
    step, not the step's candidate tile."""
    wk = jax.checkpoint(work)

    def body(acc, s):
        return lax.cond(s < steps, lambda a: wk(a, s * STEP), lambda a: a, acc), None

    acc, _ = lax.scan(body, init, jnp.arange(max_steps, dtype=jnp.int32))
    return acc


def _blocked(fn, n, per, steps, *arrays):
    """fn(*block_rows, block_steps) over the leading axis of the arrays in blocks of ``per``
    rows (``lax.map`` of a checkpointed body); pads to a multiple of ``per`` with copies of
    row 0 (results dropped)."""
    nb = -(-n // per)
    if nb == 1:
        return fn(*arrays, steps[0])
    pad = nb * per - n

    def padr(a):
        if pad == 0:
            return a.reshape((nb, per) + a.shape[1:])
        a = jnp.concatenate([a, jnp.broadcast_to(a[:1], (pad,) + a.shape[1:])], axis=0)
        return a.reshape((nb, per) + a.shape[1:])

    out = lax.map(lambda xs: jax.checkpoint(fn)(*xs),
                  tuple(padr(a) for a in arrays) + (steps,))
    return jax.tree_util.tree_map(lambda o: o.reshape((nb * per,) + o.shape[2:])[:n], out)


def _local_pass(Qs, start, cnt, tot, cols, max_steps, c0, Wrows=None):
    """One gathered pass over the (sorted) queries Qs and their candidates in the other set.

    ``cols``: the other set's whitened coordinates as feature rows (d, n + pad).  Without
    ``Wrows``: sum_j exp(-d2_qj / 2) per query (pass 1, the observed points' s_n).  With
    ``Wrows`` (n + pad, F) = [c_n, c_n x~_n] (pass 2, the model points): the kernel-weighted
    sums of those rows, as one contraction with the gathered rows (XLA does not fuse F
    separate reductions); returned as (P1, sum_n p_mn x~_n)."""
    per = _block_rows(Qs.shape[0])
    F = 1 if Wrows is None else Wrows.shape[1]

    def body(q, st, ct, steps):
        plan = _slot_plan(st, ct, c0)

        def work(acc, k0):
            idx, ok = _slots_at(plan, k0, STEP, c0)
            cand = _gather(cols, idx)  # d x (B, STEP, c0)
            e = jnp.where(ok, jnp.exp(-0.5 * _sqdist(cand, q)), 0.0)
            B = e.shape[0]
            if Wrows is None:
                return acc + jnp.sum(e, axis=(1, 2))[:, None]
            W = jnp.take(Wrows, idx, axis=0, mode="clip")  # (B, STEP, c0, F)
            return acc + jnp.einsum("bk,bkf->bf", e.reshape(B, -1), W.reshape(B, -1, F))

        return _chunk_loop(work, jnp.zeros((q.shape[0], F), q.dtype), steps, max_steps)

    S = _blocked(body, Qs.shape[0], per, _block_steps(tot, per), Qs, start, cnt)
    return S[:, 0] if Wrows is None else (S[:, 0], S[:, 1:])


# --------------------------------------------------------------------------------------------
# the E-step
# --------------------------------------------------------------------------------------------

def resolve_estep(mode: str, M: int, N: int, d: int) -> str:
    """"dense" or "local" for ``register(estep=mode)`` (static): ``"auto"`` is "local" when
    min(M, N) >= AUTO_MIN_POINTS and d <= 3, else "dense"."""
    if mode not in ESTEPS:
        raise ValueError(f"estep: must be one of {ESTEPS}, got {mode!r}")
    if mode == "auto":
        return "local" if min(M, N) >= AUTO_MIN_POINTS and d <= 3 else "dense"
    return mode


def resolve_nystrom(rank, kind: str, M: int, N: int) -> int:
    """The Nystrom E-step's landmarks for ``EStep(nystrom=rank)`` (static): ``None`` is
    :data:`~aniso_cpd_jax.estep_nystrom.DEFAULT_RANK` where the (resolved) kind is "local" and
    both sets have at least :data:`~aniso_cpd_jax.estep_nystrom.AUTO_MIN_POINTS` points, else
    0; an integer is taken as given."""
    if rank is None:
        from .estep_nystrom import AUTO_MIN_POINTS, DEFAULT_RANK

        return DEFAULT_RANK if kind == "local" and min(M, N) >= AUTO_MIN_POINTS else 0
    return int(rank)


def local_capacity(M: int, N: int, capacity: int | None = None) -> int:
    """The most chunks (of CHUNK slots) a point may need before the dense pass runs instead
    (static): every point then has CHUNK * capacity = 1/5 of the smaller set's size in
    candidate slots (near 1/4 the local E-step is no faster than the dense one), at least one
    step's worth.  An integer ``capacity`` is taken as given."""
    if capacity is not None:
        return max(1, int(capacity))
    return max(STEP, min(M, N) // (5 * CHUNK))


def estep_local(
    X, T, L, w, x_weights, y_weights, block: int | None = None, *,
    radius: float = RADIUS, bound: float = BOUND, capacity: int | None = None, fallback=None,
) -> tuple[EStats, LocalInfo]:
    """E-step statistics from the pairs in neighbouring grid cells, or the dense ones.

    Same arguments and statistics as :func:`aniso_cpd_jax.estep.estep` (``block`` is the dense
    fallback's); ``radius`` (static) the cell side in whitened units, ``bound`` the accepted
    bound on the objective's error per observed point, ``capacity`` the most chunks a point may
    need (static, :func:`local_capacity`),
    ``fallback`` a function of no arguments giving the statistics where the local ones are not
    accepted (default: the dense pass).  Returns (EStats, LocalInfo).
    """
    N, d = X.shape
    M = T.shape[0]
    dtype = X.dtype
    cap_chunks = local_capacity(M, N, capacity)
    max_steps = -(-cap_chunks // STEP)
    sg = lax.stop_gradient

    fr = whitened_frame(X, T, L, w, x_weights, y_weights)
    xv, tv, Meff, Neff = fr["xv"], fr["tv"], fr["Meff"], fr["Neff"]
    logc, logdetS, center, Xw, Tw = fr["logc"], fr["logdetS"], fr["center"], fr["Xw"], fr["Tw"]

    # --- grid, sort, ranges (integers, no gradient) ---
    lo, h, dims, strides = _grid(sg(Xw), sg(Tw), xv, tv, radius)
    cX, idX, gapX = _cells(sg(Xw), xv, lo, h, dims, strides)
    cT, idT, _ = _cells(sg(Tw), tv, lo, h, dims, strides)
    pX = jnp.argsort(idX)
    pT = jnp.argsort(idT)
    sidX, sidT = idX[pX], idT[pT]
    # a table of cell starts while the grid has <= 16 (M + N) cells (it grows with the
    # extent / sigma, not with the number of points)
    n_cells = jnp.prod(dims.astype(jnp.float32))
    cap = 16 * (M + N)
    # model ranges of the sorted X points, observed ranges of the sorted T points
    startX, cntX = _ranges(cX[pX], xv[pX], sidT, strides, n_cells, cap)
    startT, cntT = _ranges(cT[pT], tv[pT], sidX, strides, n_cells, cap)
    c0 = CHUNK
    totX = _n_chunks(cntX, c0)[1]
    totT = _n_chunks(cntT, c0)[1]
    cmax = jnp.maximum(jnp.max(totX), jnp.max(totT))
    fits = _batch_max(sg(cmax)) <= cap_chunks

    Xws, xws = Xw[pX], x_weights[pX]
    Tws = Tw[pT]
    n_valid_T = jnp.sum(tv).astype(dtype)
    omit = n_valid_T - jnp.sum(cntX, axis=1).astype(dtype)  # per sorted X point
    gapXs = gapX[pX]

    invX = jnp.zeros((N,), jnp.int32).at[pX].set(jnp.arange(N, dtype=jnp.int32))
    invT = jnp.zeros((M,), jnp.int32).at[pT].set(jnp.arange(M, dtype=jnp.int32))
    xvs = xv[pX]

    def local():
        Tcols = jnp.concatenate([Tws, jnp.zeros((c0, d), dtype)], axis=0).T
        s = _local_pass(Xws, startX, cntX, totX, Tcols, max_steps, c0)
        den = s + jnp.exp(logc)
        okden = den > 0
        dens = jnp.where(okden, den, 1.0)
        c = jnp.where(xvs & okden, xws / dens, 0.0)
        delta = jnp.where(omit > 0, omit * jnp.exp(-0.5 * gapXs * gapXs), 0.0) / dens
        delta = jnp.where(okden | ~xvs, delta, jnp.inf)
        Bn = jnp.sum(jnp.where(xvs, xws * jnp.log1p(delta), 0.0))
        ll = jnp.sum(jnp.where(xvs, xws * jnp.log(dens), 0.0))
        Xcols = jnp.concatenate([Xws, jnp.zeros((c0, d), dtype)], axis=0).T
        Wrows = jnp.concatenate([jnp.concatenate([c[:, None], c[:, None] * Xws], axis=1),
                                 jnp.zeros((c0, d + 1), dtype)], axis=0)
        P1s, PXws = _local_pass(Tws, startT, cntT, totT, Xcols, max_steps, c0, Wrows)
        P1 = P1s[invT]
        # x = L x~ + center: PX_m = L sum_n p_mn x~_n + center P1_m
        PX = PXws[invT] @ jnp.tril(L).T + P1[:, None] * center[None, :]
        Pt1 = (s * c)[invX]
        return (P1, Pt1, PX, ll), sg(Bn)

    def none():
        z = jnp.zeros((), dtype)
        return ((jnp.zeros((M,), dtype), jnp.zeros((N,), dtype), jnp.zeros((M, d), dtype), z),
                z + jnp.inf)

    (P1, Pt1, PX, ll), Bn = lax.cond(fits, local, none)
    const = jnp.log1p(-w) - jnp.log(Meff) - 0.5 * d * math.log(2.0 * math.pi) - 0.5 * logdetS
    st_local = EStats(P1=P1, Pt1=Pt1, PX=PX, Np=jnp.sum(P1), nll=-(Neff * const + ll))
    ok = Bn <= bound * sg(Neff)
    use = batch_all(ok)

    def dense():
        return estep(X, T, L, w, x_weights, y_weights, block)

    st = lax.cond(use, lambda: st_local, dense if fallback is None else fallback)
    info = LocalInfo(local=use, bound=jnp.where(use, Bn, 0.0), max_count=cmax,
                     capacity=jnp.asarray(cap_chunks, jnp.int32))
    if PROBE is not None:
        probe = PROBE
        jax.debug.callback(lambda *a: probe(LocalInfo(*a)), *sg(tuple(info)))
    return st, info
