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

__all__ = ["pad_points", "register_batch", "BatchResult", "batch_mesh", "unpad_result"]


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


def _pad_landmarks(landmarks, B, n_x, n_y, dt):
    """Per-item landmark lists -> (B, K) y indices, x indices and confidences (padding: index 0,
    confidence 0), validated against each item's real sizes; None without landmarks."""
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
        if lm is not None and (not isinstance(lm, (tuple, list)) or len(lm) not in (2, 3)):
            raise ValueError(f"landmarks {i}: expected (y_index, x_index[, confidence])")
        # register's own validation, against this item's real sizes
        try:
            chk = None if lm is None or np.size(lm[0]) == 0 else \
                check_landmarks(tuple(lm), int(n_y[i]), int(n_x[i]), 1.0)
        except ValueError as e:
            raise ValueError(f"landmarks {i}: {e}") from None
        if chk is None:
            items.append((np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0)))
            continue
        yi, xi, c = (np.asarray(v) for v in (chk[0], chk[1],
                                             np.ones(len(chk[0])) if chk[2] is None else chk[2]))
        items.append((yi, xi, c))
    K = max(len(t[0]) for t in items)
    if K == 0:
        return None
    ys, xs, cs = (np.zeros((B, K), np.int32), np.zeros((B, K), np.int32), np.zeros((B, K)))
    for i, (yi, xi, c) in enumerate(items):
        ys[i, :len(yi)], xs[i, :len(xi)], cs[i, :len(c)] = yi, xi, c
    return jnp.asarray(ys), jnp.asarray(xs), jnp.asarray(cs, dt)


def _pad_covariances(x_cov, B, n_x, N, d, dt):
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
            raise ValueError(f"x_cov {i}: {e}") from None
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
    shared_y = hasattr(Ys, "ndim") and Ys.ndim == 2
    if hasattr(Xs, "ndim") and Xs.ndim == 3:
        X = jnp.asarray(Xs)
        xw = jnp.ones(X.shape[:2], X.dtype) if x_weights is None else jnp.asarray(x_weights, X.dtype)
        n_x = np.full(X.shape[0], X.shape[1])
    else:
        X, xw, n_x = pad_points(Xs, weights=x_weights)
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
        Y, yw, n_y = pad_points(Ys, weights=y_weights, dtype=dt)
    if not shared_y and Y.shape[0] != B:
        raise ValueError(f"Xs and Ys: {B} fixed sets but {Y.shape[0]} moving sets")
    X, xw = jnp.asarray(X, dt), jnp.asarray(xw, dt)
    Y, yw = jnp.asarray(Y, dt), jnp.asarray(yw, dt)
    hy = [_hyper(v, B, n, dt) for n, v in (("beta", beta), ("lam", lam), ("w", w), ("tol", tol))]
    hvals = [h[0] for h in hy]
    haxes = tuple(h[1] for h in hy)

    lm_args = _pad_landmarks(landmarks, B, n_x, n_y, dt)
    if lm_args is not None:
        la, la_ax = _hyper(landmark_alpha, B, "landmark_alpha", dt)
        if np.any(np.asarray(la) <= 0) or not np.all(np.isfinite(np.asarray(la))):
            raise ValueError("landmark_alpha: must be finite and > 0")
        haxes = haxes + (la_ax,)
        hvals = hvals + list(lm_args) + [la]

    xc = _pad_covariances(x_cov, B, n_x, X.shape[1], X.shape[2], dt)
    if xc is not None:
        if lm_args is None:  # keep the positional layout of _batched
            hvals = hvals + [None, None, None, None]
        hvals = hvals + [xc]

    devs = list(jax.devices() if devices is None else devices)
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy: must be one of {STRATEGIES}, got {strategy!r}")
    if strategy == "auto":
        strategy = "map" if all(dv.platform == "cpu" for dv in devs) else "vmap"
    if shard is None:
        shard = len(devs) > 1
    n_dev = len(devs) if shard else 1
    Bp = -(-B // n_dev) * n_dev
    args = [X, Y, xw, yw] + hvals
    batched = [True, not shared_y, True, not shared_y] + [a == 0 for a in haxes[:4]]
    if lm_args is not None:
        batched = batched + [True, True, True, haxes[4] == 0]
    elif xc is not None:
        batched = batched + [False] * 4
    if xc is not None:
        batched = batched + [True]
    if Bp != B:  # pad the batch with copies of item 0 (finite, cheap, dropped below)
        args = [jnp.concatenate([a, jnp.broadcast_to(a[:1], (Bp - B,) + a.shape[1:])]) if b else a
                for a, b in zip(args, batched)]
    if shard and n_dev > 1:
        mesh = batch_mesh(devs)
        sh = NamedSharding(mesh, P("batch"))
        rep = NamedSharding(mesh, P())
        args = [jax.device_put(a, sh if b else rep) for a, b in zip(args, batched)]
    opts = tuple(sorted(options.items()))
    res = _batched(*args, opts=opts, shared_y=bool(shared_y), hyper_axes=haxes, strategy=strategy,
                   n_dev=n_dev)
    if Bp != B:
        res = jax.tree_util.tree_map(lambda a: a[:B], res)
    return BatchResult(result=res, n_x=tuple(int(v) for v in n_x), n_y=tuple(int(v) for v in n_y))
