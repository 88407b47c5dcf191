"""Batched registration: ragged point sets padded with 0/1 weights, vmapped, sharded over devices.

``register`` is a pure jittable function of the data (options static), so equal-shape batches
need nothing but ``jax.vmap``::

    f = jax.vmap(lambda X, Y: acpd.register(X, Y, beta=2.0, lam=2.0))
    res = f(Xs, Ys)                 # Xs (B, N, d), Ys (B, M, d); res.moved (B, M, d)

:func:`register_batch` handles ragged lists: every set is padded to the largest size with weight-0
points (the E-step masks them in log space, the kernel decouples them, every count and the
normalisation use the weights), so a padded registration equals the unpadded one (to ~1e-14 in
float64, tested).  The items run vectorised (``strategy="vmap"``: one EM loop for the batch, for
accelerators) or mapped (``"map"``: ``lax.map``, each loop stopping at its own convergence; the
CPU default).  With more than one device the batch is sharded over a 1-D mesh ("batch" axis); XLA
partitions the computation, each device registering its share of the batch.

:func:`register_batch_distributed` spreads a batch over the processes of a ``jax.distributed``
run (several hosts): each process registers its contiguous share on its own devices, padded to
the global sizes, and the results are gathered to every process or kept sharded over a global
mesh of all processes' devices.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from functools import partial
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, NamedSharding
from jax.sharding import PartitionSpec as P

from .api import DEPRECATED, _fold_deprecated, check_cov, pad_set, register
from .landmarks import check_landmarks
from .options import Landmarks
from .result import RegistrationResult, unpad_result

__all__ = ["pad_points", "register_batch", "BatchResult", "batch_mesh", "unpad_result",
           "register_batch_distributed", "DistributedBatchResult"]


def pad_points(sets: Sequence, size: int | None = None, weights: Sequence | None = None, dtype=None):
    """Stack ragged (n_i, d) point sets into (B, size, d) with (B, size) weights.

    Padding rows are copies of the set's weighted mean (finite, inside the data's range) with
    weight 0.  Returns (stacked points, weights, sizes (B,) numpy ints).
    """
    arrs = [np.asarray(a) for a in sets]
    if not arrs:
        raise ValueError("pad_points: empty list of point sets")
    d = arrs[0].shape[1] if arrs[0].ndim == 2 else None
    for i, a in enumerate(arrs):
        if a.ndim != 2 or a.shape[1] != d or a.shape[0] == 0:
            raise ValueError(f"point set {i}: expected shape (n, {d}) with n > 0, got {a.shape}")
    sizes = np.array([a.shape[0] for a in arrs])
    size = int(sizes.max()) if size is None else int(size)
    if size < sizes.max():
        raise ValueError(f"pad size {size} is smaller than the largest set ({sizes.max()})")
    # the inputs' floating type as JAX will run it (float32 unless x64 is on), without JAX's
    # "float64 requested ... truncated" warning that jnp.result_type would print
    dtype = dtype or jax.dtypes.canonicalize_dtype(np.result_type(*[a.dtype for a in arrs], float))
    out, wts = [], []
    for i, a in enumerate(arrs):
        wi = np.ones(len(a)) if weights is None or weights[i] is None else np.asarray(weights[i], float)
        if wi.shape != (len(a),):
            raise ValueError(f"weights {i}: expected shape ({len(a)},), got {wi.shape}")
        P, w = pad_set(jnp.asarray(a, dtype), jnp.asarray(wi, dtype), size)
        out.append(np.asarray(P))
        wts.append(np.asarray(w))
    return np.stack(out), np.stack(wts), sizes


def batch_mesh(devices=None):
    """The 1-D mesh ("batch" axis, Auto sharding) register_batch shards over."""
    devices = list(jax.devices() if devices is None else devices)
    return jax.make_mesh((len(devices),), ("batch",), axis_types=(AxisType.Auto,), devices=devices)


STRATEGIES = ("auto", "vmap", "map")


@partial(jax.jit, static_argnames=("opts", "shared_y", "hyper_axes", "strategy", "n_dev"))
def _batched(X, Y, xw, yw, beta, lam, w, tol, lmy=None, lmx=None, lmc=None, la=None, xc=None,
             *, opts, shared_y, hyper_axes, strategy="vmap", n_dev=1):
    kw = dict(opts)
    ya = None if shared_y else 0
    has_lm = lmy is not None
    in_axes = (0, ya, 0, ya) + hyper_axes[:4]
    args = (X, Y, xw, yw, beta, lam, w, tol)
    if has_lm:  # per-item landmark lists, padded with confidence-0 pairs
        in_axes = in_axes + (0, 0, 0, hyper_axes[4])
        args = args + (lmy, lmx, lmc, la)
    if xc is not None:  # per-point covariances, padded with zeros (padded points weigh 0)
        in_axes = in_axes + (0,)
        args = args + (xc,)

    def one(X, Y, xw, yw, beta, lam, w, tol, *rest):
        kw_lm = {}
        if has_lm:
            kw_lm = dict(landmarks=Landmarks(*rest[:3], alpha=rest[3]))
            rest = rest[4:]
        if rest:
            kw_lm["x_cov"] = rest[0]
        return register(X, Y, x_weights=xw, y_weights=yw, beta=beta, lam=lam, w=w, tol=tol,
                        **kw_lm, **kw)

    if strategy == "vmap":
        return jax.vmap(one, in_axes=in_axes)(*args)

    # "map": items one after the other inside the compiled program (lax.map), each EM loop
    # stopping at its own convergence; with several devices, vmap over a device axis of the
    # (n_dev, B / n_dev) reshaped batch and map over the items each device holds
    def seq(*a):
        mapped = [x for x, ax in zip(a, in_axes) if ax == 0]

        def body(m):
            it = iter(m)
            full = [next(it) if ax == 0 else x for x, ax in zip(a, in_axes)]
            return one(*full)

        return jax.lax.map(body, mapped)

    if n_dev == 1:
        return seq(*args)
    split = [x.reshape((n_dev, x.shape[0] // n_dev) + x.shape[1:]) if ax == 0 else x
             for x, ax in zip(args, in_axes)]
    out = jax.vmap(seq, in_axes=in_axes)(*split)
    return jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), out)


class BatchResult(eqx.Module):
    """Result of :func:`register_batch`.

    ``result`` is a :class:`RegistrationResult` whose every array has a leading batch axis and the
    padded sizes (``result.moved`` is (B, M_max, d)); ``n_x``/``n_y`` are the real sizes.
    ``res[i]`` (or ``res.items()``) gives item i as an ordinary unpadded RegistrationResult.
    """

    result: RegistrationResult
    n_x: tuple = eqx.field(static=True)
    n_y: tuple = eqx.field(static=True)

    def __len__(self):
        return len(self.n_x)

    def __getitem__(self, i: int) -> RegistrationResult:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        i = i % len(self)
        item = jax.tree_util.tree_map(lambda a: a[i], self.result)
        return unpad_result(item, int(self.n_x[i]), int(self.n_y[i]))

    def items(self) -> list[RegistrationResult]:
        return [self[i] for i in range(len(self))]

    # convenient batched views (padded rows included; mask with the sizes)
    @property
    def moved(self):
        return self.result.moved

    @property
    def cov(self):
        return self.result.cov

    @property
    def converged(self):
        return self.result.converged

    @property
    def n_iter(self):
        return self.result.n_iter

    @property
    def objective(self):
        return self.result.objective

    def y_mask(self):
        """(B, M_max) bool: True for real (non-padding) model points."""
        return np.arange(self.result.moved.shape[1])[None, :] < np.asarray(self.n_y)[:, None]


def _hyper(v, B, name, dt):
    a = np.asarray(v, dtype=dt)
    if a.ndim == 0:
        return jnp.asarray(a), None
    if a.shape != (B,):
        raise ValueError(f"{name}: expected a scalar or shape ({B},), got {a.shape}")
    return jnp.asarray(a), 0


def _landmark_alphas(landmarks, B, alpha):
    """The per-item alpha of ``register_batch(landmarks=...)``: from :class:`Landmarks` entries
    (one shared object, or one per item), else ``alpha`` (scalar or (B,))."""
    if isinstance(landmarks, Landmarks):
        return landmarks.alpha
    if isinstance(landmarks, (list, tuple)) and landmarks and \
            any(isinstance(lm, Landmarks) for lm in landmarks):
        if not all(isinstance(lm, Landmarks) or lm is None for lm in landmarks):
            raise ValueError("landmarks: give every item as a Landmarks (or None), or every "
                             "item as a tuple")
        return np.asarray([1e-8 if lm is None else float(lm.alpha) for lm in landmarks])
    return alpha


def _pad_landmarks(landmarks, B, n_x, n_y, dt, K_min=0, ids=None):
    """Per-item landmark lists -> (B, K) y indices, x indices and confidences (padding: index 0,
    confidence 0), validated against each item's real sizes; None without landmarks.  ``K_min``:
    pad to at least that many pairs (a distributed batch's global count); ``ids``: the items'
    names in error messages (default 0..B-1)."""
    if landmarks is None:
        return None
    if isinstance(landmarks, Landmarks):
        landmarks = landmarks.as_tuple()
    if isinstance(landmarks, tuple) and len(landmarks) in (2, 3) and np.ndim(landmarks[0]) == 1:
        landmarks = [landmarks] * B
    if len(landmarks) != B:
        raise ValueError(f"landmarks: expected one entry per item ({B}), got {len(landmarks)}")
    landmarks = [lm.as_tuple() if isinstance(lm, Landmarks) else lm for lm in landmarks]
    items = []
    for i, lm in enumerate(landmarks):
        name = i if ids is None else ids[i]
        if lm is not None and (not isinstance(lm, (tuple, list)) or len(lm) not in (2, 3)):
            raise ValueError(f"landmarks {name}: expected (y_index, x_index[, confidence])")
        # register's own validation, against this item's real sizes
        try:
            chk = None if lm is None or np.size(lm[0]) == 0 else \
                check_landmarks(tuple(lm), int(n_y[i]), int(n_x[i]), 1.0)
        except ValueError as e:
            raise ValueError(f"landmarks {name}: {e}") from None
        if chk is None:
            items.append((np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0)))
            continue
        yi, xi, c = (np.asarray(v) for v in (chk[0], chk[1],
                                             np.ones(len(chk[0])) if chk[2] is None else chk[2]))
        items.append((yi, xi, c))
    K = max(max(len(t[0]) for t in items), K_min)
    if K == 0:
        return None
    ys, xs, cs = (np.zeros((B, K), np.int32), np.zeros((B, K), np.int32), np.zeros((B, K)))
    for i, (yi, xi, c) in enumerate(items):
        ys[i, :len(yi)], xs[i, :len(xi)], cs[i, :len(c)] = yi, xi, c
    return jnp.asarray(ys), jnp.asarray(xs), jnp.asarray(cs, dt)


def _pad_covariances(x_cov, B, n_x, N, d, dt, ids=None):
    """Per-item per-point covariances -> (B, N, d, d), validated against each item's size
    (``register``'s checks); padding rows are zero.  None without covariances."""
    if x_cov is None:
        return None
    if hasattr(x_cov, "ndim") and x_cov.ndim == 4:
        if x_cov.shape[:2] != (B, N) or x_cov.shape[2:] != (d, d):
            raise ValueError(f"x_cov: expected shape ({B}, {N}, {d}, {d}), got {x_cov.shape}")
        return check_cov("x_cov", x_cov.reshape(B * N, d, d), B * N, d, dt).reshape(B, N, d, d)
    if len(x_cov) != B:
        raise ValueError(f"x_cov: expected one entry per item ({B}), got {len(x_cov)}")
    out = np.zeros((B, N, d, d))
    for i, c in enumerate(x_cov):
        try:
            out[i, :int(n_x[i])] = np.asarray(check_cov("x_cov", c, int(n_x[i]), d, dt))
        except ValueError as e:
            raise ValueError(f"x_cov {i if ids is None else ids[i]}: {e}") from None
    return jnp.asarray(out, dt)


def register_batch(
    Xs: Sequence | Any,
    Ys: Sequence | Any,
    *,
    beta=2.0,
    lam=2.0,
    w=0.0,
    tol=1e-5,
    x_weights: Sequence | None = None,
    y_weights: Sequence | None = None,
    shard: bool | None = None,
    devices=None,
    strategy: str = "auto",
    landmarks=None,
    x_cov=None,
    **options,
) -> BatchResult:
    """Register B pairs (X_i, Y_i) in one compiled call: pad, vmap or map, and shard.

    Args:
      Xs: a list of (N_i, d) fixed sets, or a stacked (B, N, d) array.
      Ys: a list of (M_i, d) moving sets, a stacked (B, M, d) array, or one (M, d) array registered
        to every X_i (a shared template, e.g. for a shape model; not copied B times).
      beta, lam, w, tol: scalars, or (B,) arrays of per-item values.
      x_weights, y_weights: optional lists of per-point weights (as ``register``'s).
      shard: shard the batch over ``devices`` (default: all devices) along a "batch" mesh axis;
        None (default) shards when more than one device is present.  The batch is padded to a
        multiple of the device count with copies of item 0, which are dropped again.
      strategy: how the items run inside the one compiled program.  ``"vmap"``: vectorised, one
        EM loop for the whole batch that runs until the slowest item converges (converged items
        are frozen), best on accelerators.  ``"map"``: ``lax.map`` over the items, each EM loop
        stopping at its own convergence, best on CPU (a vectorised loop runs the slowest item's
        iterations for every item; figures in docs/benchmarks.md).  ``"auto"``
        (default): "map" when the devices are CPUs, else "vmap".  Results agree to rounding;
        with sharding, "map" maps over the items of each device.
      landmarks: None, one :class:`~aniso_cpd_jax.Landmarks` (or ``(y_index, x_index[,
        confidence])`` tuple) for every item, or a list of B of them (or None entries) of any
        lengths: padded to the longest with confidence-0 pairs, which change nothing (see
        ``register(landmarks=...)``); each item's ``alpha`` is its own.
      x_cov: None, or per-point covariances of every X_i (see ``register(x_cov=...)``): a list
        of B arrays ((N_i,), (N_i, d) or (N_i, d, d)) or a stacked (B, N, d, d) array; padded
        points get zero covariance (they weigh 0).
      **options: ``register``'s static options (transform, noise, max_iter, normalize, low_rank,
        order, grad_mode, starts, downsample, estep, ...), as ``register`` takes them.

    Returns:
      :class:`BatchResult` (``res[i]`` is the unpadded result of item i).  Everything stays a
      traced JAX computation: ``jax.grad`` through ``register_batch(...).result`` works with the
      stacked-array form (lists are converted with NumPy and so are not traced).
    """
    legacy = {k: options.pop(k) for k in list(options) if k in DEPRECATED}
    landmark_alpha = 1e-8
    if "landmark_alpha" in legacy:
        warnings.warn("register_batch(landmark_alpha=...) is deprecated: pass landmarks="
                      "aniso_cpd_jax.Landmarks(y_index, x_index, alpha=...) (one per item for "
                      "per-item values)", DeprecationWarning, stacklevel=2)
        landmark_alpha = legacy.pop("landmark_alpha")
        if _landmark_alphas(landmarks, None, None) is not None:
            raise ValueError("landmark_alpha: give it inside the Landmarks objects, not beside")
    landmark_alpha = _landmark_alphas(landmarks, None, landmark_alpha)
    st, ds, es, _ = _fold_deprecated(legacy, options.get("starts"), options.get("downsample"),
                                     options.get("estep", "auto"), None,
                                     where="register_batch")
    for k, v in (("starts", st), ("downsample", ds), ("estep", es)):
        if v is not None and (k != "estep" or v != "auto"):
            options[k] = v
    prep = _prepare_batch(Xs, Ys, beta=beta, lam=lam, w=w, tol=tol, x_weights=x_weights,
                          y_weights=y_weights, landmarks=landmarks, x_cov=x_cov,
                          landmark_alpha=landmark_alpha, options=options)
    return _run_batch(prep, shard=shard, devices=devices, strategy=strategy)


def _check_static_options(options):
    """Options that carry arrays (a shape-model transform, a geodesic kernel with faces) cannot
    be static options of the batch's one compiled program."""
    for k, v in options.items():
        if any(isinstance(leaf, (jax.Array, np.ndarray))
               for leaf in jax.tree_util.tree_leaves(v)):
            raise ValueError(f"{k}: {type(v).__name__} carries arrays and cannot be a batch "
                             f"option; batch with jax.vmap over register with it closed over "
                             f"(as the batching guide shows), or for a graph kernel use "
                             f"GeodesicKernel(neighbors=k)")


def _prepare_batch(Xs, Ys, *, beta, lam, w, tol, x_weights, y_weights, landmarks, x_cov,
                   landmark_alpha, options, pad_x=None, pad_y=None, pad_landmarks=0, ids=None):
    """register_batch's Python side (deprecated spellings already folded into ``options`` and
    ``landmark_alpha``): validate, pad and stack.  Returns a dict for _run_batch.
    ``pad_x``/``pad_y``/``pad_landmarks``: pad list inputs to at least these sizes (a distributed
    batch pads every process's share to the global sizes); ``ids``: item names in messages."""
    _check_static_options(options)
    shared_y = hasattr(Ys, "ndim") and Ys.ndim == 2
    if hasattr(Xs, "ndim") and Xs.ndim == 3:
        X = jnp.asarray(Xs)
        xw = jnp.ones(X.shape[:2], X.dtype) if x_weights is None else jnp.asarray(x_weights, X.dtype)
        n_x = np.full(X.shape[0], X.shape[1])
    else:
        X, xw, n_x = pad_points(Xs, weights=x_weights, size=_pad_size(Xs, pad_x))
    B = X.shape[0]
    dt = jnp.result_type(X.dtype, float)
    if shared_y:
        Y = jnp.asarray(Ys, dt)
        yw = jnp.ones((Y.shape[0],), dt) if y_weights is None else jnp.asarray(y_weights, dt)
        n_y = np.full(B, Y.shape[0])
    elif hasattr(Ys, "ndim") and Ys.ndim == 3:
        Y = jnp.asarray(Ys, dt)
        yw = jnp.ones(Y.shape[:2], dt) if y_weights is None else jnp.asarray(y_weights, dt)
        n_y = np.full(Y.shape[0], Y.shape[1])
    else:
        Y, yw, n_y = pad_points(Ys, weights=y_weights, dtype=dt, size=_pad_size(Ys, pad_y))
    if not shared_y and Y.shape[0] != B:
        raise ValueError(f"Xs and Ys: {B} fixed sets but {Y.shape[0]} moving sets")
    X, xw = jnp.asarray(X, dt), jnp.asarray(xw, dt)
    Y, yw = jnp.asarray(Y, dt), jnp.asarray(yw, dt)
    hy = [_hyper(v, B, n, dt) for n, v in (("beta", beta), ("lam", lam), ("w", w), ("tol", tol))]
    hvals = [h[0] for h in hy]
    haxes = tuple(h[1] for h in hy)

    lm_args = _pad_landmarks(landmarks, B, n_x, n_y, dt, K_min=pad_landmarks, ids=ids)
    if lm_args is not None:
        la, la_ax = _hyper(landmark_alpha, B, "landmark_alpha", dt)
        if np.any(np.asarray(la) <= 0) or not np.all(np.isfinite(np.asarray(la))):
            raise ValueError("landmark_alpha: must be finite and > 0")
        haxes = haxes + (la_ax,)
        hvals = hvals + list(lm_args) + [la]

    xc = _pad_covariances(x_cov, B, n_x, X.shape[1], X.shape[2], dt, ids=ids)
    if xc is not None:
        if lm_args is None:  # keep the positional layout of _batched
            hvals = hvals + [None, None, None, None]
        hvals = hvals + [xc]

    args = [X, Y, xw, yw] + hvals
    batched = [True, not shared_y, True, not shared_y] + [a == 0 for a in haxes[:4]]
    if lm_args is not None:
        batched = batched + [True, True, True, haxes[4] == 0]
    elif xc is not None:
        batched = batched + [False] * 4
    if xc is not None:
        batched = batched + [True]
    return dict(args=args, batched=batched, haxes=haxes, shared_y=bool(shared_y), B=B, n_x=n_x,
                n_y=n_y, opts=tuple(sorted(options.items())))


def _pad_size(sets, size):
    """The pad size of a list of point sets: its largest set, or ``size`` when that is larger."""
    if size is None:
        return None
    return max([int(size)] + [int(np.shape(a)[0]) for a in sets])


def _run_batch(prep, *, shard, devices, strategy):
    """register_batch's device side: batch padding, sharding over ``devices``, the compiled call
    and un-padding of the batch."""
    args, batched, haxes, B = prep["args"], prep["batched"], prep["haxes"], prep["B"]
    n_x, n_y = prep["n_x"], prep["n_y"]
    devs = list(jax.devices() if devices is None else devices)
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy: must be one of {STRATEGIES}, got {strategy!r}")
    if strategy == "auto":
        strategy = "map" if all(dv.platform == "cpu" for dv in devs) else "vmap"
    if shard is None:
        shard = len(devs) > 1
    n_dev = len(devs) if shard else 1
    Bp = -(-B // n_dev) * n_dev
    if Bp != B:  # pad the batch with copies of item 0 (finite, cheap, dropped below)
        args = [jnp.concatenate([a, jnp.broadcast_to(a[:1], (Bp - B,) + a.shape[1:])]) if b else a
                for a, b in zip(args, batched)]
    if shard and n_dev > 1:
        mesh = batch_mesh(devs)
        sh = NamedSharding(mesh, P("batch"))
        rep = NamedSharding(mesh, P())
        args = [jax.device_put(a, sh if b else rep) for a, b in zip(args, batched)]
    res = _batched(*args, opts=prep["opts"], shared_y=prep["shared_y"], hyper_axes=haxes,
                   strategy=strategy, n_dev=n_dev)
    if Bp != B:
        res = jax.tree_util.tree_map(lambda a: a[:B], res)
    return BatchResult(result=res, n_x=tuple(int(v) for v in n_x), n_y=tuple(int(v) for v in n_y))


# -- batches across processes and hosts (jax.distributed) -----------------------------------------


class DistributedBatchResult(eqx.Module):
    """Result of :func:`register_batch_distributed` with ``gather=False``.

    ``result`` is a :class:`RegistrationResult` of *global* ``jax.Array`` s: every array has a
    leading axis of ``n_rows`` (the B items, then copies of item 0 that even out the processes'
    shares) sharded over all processes' devices (a 1-D "batch" mesh, processes in order), so
    process p holds rows ``p * rows_per_process`` to ``(p + 1) * rows_per_process - 1``; jitted
    code over that mesh can reduce across the batch without gathering it.  ``local`` is this
    process's real items as an ordinary :class:`BatchResult` (``local[j]`` is item
    ``indices[j]``).  :meth:`gather` (every process must call it) returns what
    ``gather=True`` returns.  ``n_x``/``n_y``: the real sizes of all B items.
    """

    result: RegistrationResult
    local: BatchResult
    n_x: tuple = eqx.field(static=True)
    n_y: tuple = eqx.field(static=True)
    indices: tuple = eqx.field(static=True)
    rows_per_process: int = eqx.field(static=True)

    def __len__(self):
        return len(self.n_x)

    @property
    def n_rows(self) -> int:
        return int(jax.tree_util.tree_leaves(self.result)[0].shape[0])

    def gather(self) -> BatchResult:
        """All B items on every process, as the :class:`BatchResult` that ``register_batch`` on
        the same items returns (a collective: every process must call it)."""
        mesh = _global_mesh()
        full = jax.jit(_identity, out_shardings=NamedSharding(mesh, P()))(self.result)
        B = len(self)
        res = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a.addressable_data(0))[:B]),
                                     full)
        return BatchResult(result=res, n_x=self.n_x, n_y=self.n_y)


def _identity(tree):  # module level: gather's jit is compiled once per shape
    return tree


def _global_mesh():
    """All processes' devices on a 1-D "batch" mesh, process by process (each process's devices
    one contiguous block, as jax.make_array_from_process_local_data's batch split needs)."""
    devs = sorted(jax.devices(), key=lambda dv: (dv.process_index, dv.id))
    return jax.sharding.Mesh(np.array(devs), ("batch",), axis_types=(AxisType.Auto,))


def _n_items(v, name):
    if hasattr(v, "ndim") and not isinstance(v, (list, tuple)):
        if v.ndim == 0:
            raise ValueError(f"{name}: expected a list of arrays or a stacked array, got a scalar")
        return int(v.shape[0])
    return len(v)


def _take(v, idx):
    """Items ``idx`` of a per-item argument: a stacked array's rows or a list's entries."""
    if hasattr(v, "ndim") and not isinstance(v, (list, tuple)):
        return v[np.asarray(idx)]
    return [v[i] for i in idx]


def _check_sets(name, sets, d=None):
    """Shapes of every point set of a list (only the shapes are read): (sizes, d)."""
    sizes = []
    for i, a in enumerate(sets):
        sh = np.shape(a)
        if len(sh) != 2 or sh[0] == 0 or (d is not None and sh[1] != d):
            want = "d" if d is None else d
            raise ValueError(f"{name} {i}: expected shape (n, {want}) with n > 0, got {sh}")
        d = sh[1]
        sizes.append(sh[0])
    return sizes, d


def _check_weights(name, weights, sizes):
    if weights is None:
        return
    if hasattr(weights, "ndim") and not isinstance(weights, (list, tuple)):
        if weights.ndim != 2 or weights.shape[0] != len(sizes):
            raise ValueError(f"{name}: expected shape ({len(sizes)}, n), got {weights.shape}")
        return
    if len(weights) != len(sizes):
        raise ValueError(f"{name}: expected one entry per item ({len(sizes)}), got {len(weights)}")
    for i, (wi, n) in enumerate(zip(weights, sizes)):
        if wi is not None and np.shape(wi) != (n,):
            raise ValueError(f"{name} {i}: expected shape ({n},), got {np.shape(wi)}")


def _landmark_count(landmarks, B):
    """The largest number of landmark pairs of any item (the batch's padded landmark count)."""
    if landmarks is None:
        return 0
    if isinstance(landmarks, Landmarks):
        return int(np.size(landmarks.as_tuple()[0]))
    if isinstance(landmarks, tuple) and len(landmarks) in (2, 3) and np.ndim(landmarks[0]) == 1:
        return int(np.size(landmarks[0]))
    if len(landmarks) != B:
        raise ValueError(f"landmarks: expected one entry per item ({B}), got {len(landmarks)}")
    K = 0
    for i, lm in enumerate(landmarks):
        if isinstance(lm, Landmarks):
            lm = lm.as_tuple()
        if lm is None:
            continue
        if not isinstance(lm, (tuple, list)) or len(lm) not in (2, 3):
            raise ValueError(f"landmarks {i}: expected (y_index, x_index[, confidence])")
        K = max(K, int(np.size(lm[0])))
    return K


def register_batch_distributed(
    Xs: Sequence | Any,
    Ys: Sequence | Any,
    *,
    beta=2.0,
    lam=2.0,
    w=0.0,
    tol=1e-5,
    x_weights: Sequence | None = None,
    y_weights: Sequence | None = None,
    shard: bool | None = None,
    strategy: str = "auto",
    landmarks=None,
    x_cov=None,
    gather: bool = True,
    **options,
) -> BatchResult | DistributedBatchResult:
    """:func:`register_batch` over the processes of a ``jax.distributed`` run.

    Every process calls it with the same arguments: the *full* lists of B items (of any other
    item only the shapes of ``Xs``/``Ys`` and the landmark counts are read, so lazily loaded
    arrays are loaded by their own process only).  The items are split into contiguous shares
    by ``jax.process_index()``: process p registers items ``p * s`` to ``(p + 1) * s - 1`` with
    s = ceil(ceil(B / P) / L) * L (P processes of L local devices each; the last shares are
    filled up with copies of item 0, which are dropped).  Every share is padded to the global
    largest sizes, so every process runs the same compiled program, on its local devices only
    (sharded over them as ``register_batch`` does): no communication during EM, one small
    all-gather beforehand (checking that the processes agree on the batch, and passing a
    ValueError of one process on to all) and, with ``gather=True``, one after.

    The caller initialises the distributed system (``jax.distributed.initialize(...)``, before
    any JAX computation); this function never does.  With one process it runs the whole batch
    locally.  Not differentiable (use ``register_batch`` inside a gradient).

    Args:
      Xs, Ys, beta, lam, w, tol, x_weights, y_weights, landmarks, x_cov, strategy, **options: as
        :func:`register_batch` (the deprecated spellings of options are not taken).
      shard: shard each process's share over its local devices (None: when it has several).
      gather: True (default): return every item on every process, as the :class:`BatchResult`
        ``register_batch`` returns for the same items (equal to 1e-12, tested with 2 CPU
        processes).  False: keep the result sharded over the processes and return a
        :class:`DistributedBatchResult` (this process's items in ``.local``, their global
        indices in ``.indices``, ``.gather()`` to collect them later).
    """
    from jax.experimental import multihost_utils

    legacy = sorted(k for k in options if k in DEPRECATED)
    if legacy:
        raise ValueError(f"{legacy[0]}: deprecated spelling, not taken by "
                         f"register_batch_distributed; pass {DEPRECATED[legacy[0]][0]}="
                         f"aniso_cpd_jax.{DEPRECATED[legacy[0]][1].__name__}("
                         f"{DEPRECATED[legacy[0]][2]}=...) instead")
    if not isinstance(gather, (bool, np.bool_)):
        raise ValueError(f"gather: expected True or False, got {gather!r}")
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy: must be one of {STRATEGIES}, got {strategy!r}")
    n_proc, rank = jax.process_count(), jax.process_index()
    n_local = jax.local_device_count()
    err, summary = None, [0] * 7
    try:
        B = _n_items(Xs, "Xs")
        if B == 0:
            raise ValueError("Xs: empty batch")
        shared_y = hasattr(Ys, "ndim") and Ys.ndim == 2
        if hasattr(Xs, "ndim") and not isinstance(Xs, (list, tuple)):
            if Xs.ndim != 3:
                raise ValueError(f"Xs: expected a list of (n, d) arrays or a (B, N, d) array, got "
                                 f"shape {Xs.shape}")
            n_x, d = [Xs.shape[1]] * B, Xs.shape[2]
        else:
            n_x, d = _check_sets("Xs", Xs)
        if shared_y:
            n_y, dy = [Ys.shape[0]] * B, Ys.shape[1]
        elif hasattr(Ys, "ndim") and not isinstance(Ys, (list, tuple)):
            if Ys.ndim != 3:
                raise ValueError(f"Ys: expected a list of (m, d) arrays, a (B, M, d) array or one "
                                 f"(M, d) template, got shape {Ys.shape}")
            n_y, dy = [Ys.shape[1]] * Ys.shape[0], Ys.shape[2]
        else:
            n_y, dy = _check_sets("Ys", Ys, d)
        if len(n_y) != B:
            raise ValueError(f"Xs and Ys: {B} fixed sets but {len(n_y)} moving sets")
        if dy != d:
            raise ValueError(f"Xs and Ys: fixed sets of dimension {d} but moving sets of {dy}")
        _check_weights("x_weights", x_weights, n_x)
        if not shared_y:
            _check_weights("y_weights", y_weights, n_y)
        for name, v in (("beta", beta), ("lam", lam), ("w", w), ("tol", tol)):
            if np.ndim(v) != 0 and np.shape(v) != (B,):
                raise ValueError(f"{name}: expected a scalar or shape ({B},), got {np.shape(v)}")
        K = _landmark_count(landmarks, B)
        if x_cov is not None and _n_items(x_cov, "x_cov") != B:
            raise ValueError(f"x_cov: expected one entry per item ({B}), got "
                             f"{_n_items(x_cov, 'x_cov')}")

        per_process = -(-B // n_proc)
        s = -(-per_process // n_local) * n_local  # rows per process: a multiple of its devices
        rows = range(rank * s, (rank + 1) * s)
        idx = [i if i < B else 0 for i in rows]  # filled up with copies of item 0

        def per_item(v):
            return None if v is None else _take(v, idx)

        def hyper(v):
            return v if np.ndim(v) == 0 else np.asarray(v)[np.asarray(idx)]

        lms = landmarks
        if not (lms is None or isinstance(lms, Landmarks) or (
                isinstance(lms, tuple) and len(lms) in (2, 3) and np.ndim(lms[0]) == 1)):
            lms = _take(lms, idx)
        landmark_alpha = _landmark_alphas(lms, None, 1e-8)
        prep = _prepare_batch(
            per_item(Xs), Ys if shared_y else per_item(Ys), beta=hyper(beta), lam=hyper(lam),
            w=hyper(w), tol=hyper(tol), x_weights=per_item(x_weights),
            y_weights=y_weights if shared_y else per_item(y_weights), landmarks=lms,
            x_cov=per_item(x_cov), landmark_alpha=landmark_alpha, options=options,
            pad_x=max(n_x), pad_y=max(n_y), pad_landmarks=K, ids=idx)
        summary = [1, B, max(n_x), max(n_y), K, d, s]
    except Exception as e:  # re-raised below, after the other processes have heard of it
        err = e
    # one collective before the registrations: the processes agree on the batch, and a process
    # whose arguments were rejected makes every process raise (instead of the others waiting)
    table = np.asarray(multihost_utils.process_allgather(np.asarray(summary + [n_local], np.int32)))
    table = table.reshape(n_proc, -1)
    if err is not None:
        raise err
    failed = [p for p in range(n_proc) if table[p, 0] == 0]
    if failed:
        raise ValueError(f"register_batch_distributed: process(es) {failed} rejected their "
                         "arguments (their ValueError says why); every process must pass the same "
                         "arguments")
    if not np.all(table == table[:1]):
        raise ValueError("register_batch_distributed: the processes disagree on (batch size, N, M, "
                         f"landmarks, d, rows per process, local devices): {table[:, 1:].tolist()}; "
                         "every process must pass the same full lists and hold as many devices")

    local = _run_batch(prep, shard=shard, devices=jax.local_devices(), strategy=strategy)
    mesh = _global_mesh()
    sh = NamedSharding(mesh, P("batch"))
    glob = jax.tree_util.tree_map(
        lambda a: jax.make_array_from_process_local_data(sh, a, (n_proc * s,) + a.shape[1:]),
        local.result)
    real = [i for i in rows if i < B]
    mine = BatchResult(result=jax.tree_util.tree_map(lambda a: a[:len(real)], local.result),
                       n_x=local.n_x[:len(real)], n_y=local.n_y[:len(real)])
    out = DistributedBatchResult(result=glob, local=mine, n_x=tuple(int(v) for v in n_x),
                                 n_y=tuple(int(v) for v in n_y), indices=tuple(real),
                                 rows_per_process=s)
    return out.gather() if gather else out
