"""Landmarks: known correspondences as a second, fixed data term (Extended CPD).

A landmark pair k says that model point ``y_index[k]`` should land on observed point
``x_index[k]``.  Following the Extended CPD of Golyanik et al. (2016), each pair adds a Gaussian
prior on its residual r_k = x_{n_k} - T(y_{m_k}) with a *fixed* isotropic variance alpha
(``register(landmark_alpha=...)``, small = trusted), independent of the learned noise Sigma:

    E = -sum_n log p(x_n) + penalty + 1/2 sum_k c_k |r_k|^2 / alpha,

with c_k the pair's confidence (1 by default; 0 drops a pair, e.g. padding in a batch).  The
term is a function of the transform only, so

* the noise M-step is unchanged (Sigma never sees the landmarks: a landmark is a separate
  measurement with its own error alpha, not a sample of the localisation noise);
* each transform M-step minimises its surrogate plus the landmark term, in closed form, using
  the statistics below (fixed for the whole registration, next to the E-step's P1 and PX):
  P~1_m = sum_{k: m_k = m} c_k / alpha and P~X_m = sum_{k: m_k = m} c_k x_{n_k} / alpha.

With isotropic noise Sigma = sigma^2 I the non-rigid M-step is exactly ECPD's system
(d(P1 + sigma^2 P~1) G + lam sigma^2 I) W = PX - d(P1) Y + sigma^2 (P~X - d(P~1) Y) (the
1/alpha is inside P~ here).  With a full Sigma = U diag(l) U^T the same derivation gives one
system per principal axis j, with the landmark weight scaled by that axis' variance l_j:
(d(P1 + l_j P~1) G + lam l_j I) w'_j = b'_j + l_j c'_j, where ' denotes rotation into U.
A noisy axis (large l_j) leans on the landmarks more, a precise one on the data.

Duplicate pairs (the same (y, x) index pair twice) count once, as in ECPD's binary
correspondence matrix, with the confidence of their first entry of positive confidence; a model
point may have several different landmark targets.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Landmarks", "landmark_energy", "landmark_stats", "make_landmarks", "fold_landmarks",
           "check_landmarks"]


class Landmarks(NamedTuple):
    """Landmark pairs in the normalised frame (a pytree; K pairs)."""

    idx: jax.Array  # (K,) int: model point index of each pair
    x: jax.Array  # (K, d) the pair's target (observed point), normalised frame
    w: jax.Array  # (K,) weight c_k / alpha (normalised frame); 0 for dropped / duplicate pairs


def landmark_energy(T, lm: Landmarks | None):
    """1/2 sum_k w_k |x_k - T_{m_k}|^2 (0 without landmarks)."""
    if lm is None:
        return 0.0
    r = lm.x - T[lm.idx]
    return 0.5 * jnp.sum(lm.w * jnp.sum(r * r, axis=1))


def landmark_stats(lm: Landmarks, M: int):
    """(P~1 (M,), P~X (M, d)): the landmarks' fixed sufficient statistics on the model points."""
    P1 = jnp.zeros((M,), lm.x.dtype).at[lm.idx].add(lm.w)
    PX = jnp.zeros((M, lm.x.shape[1]), lm.x.dtype).at[lm.idx].add(lm.w[:, None] * lm.x)
    return P1, PX


def _first_occurrence(y_idx, x_idx, conf):
    """(K,) bool: pair k is not a repeat of an earlier pair of positive confidence (O(K^2),
    jittable); so a repeated pair counts once, with the confidence of its first such entry."""
    K = y_idx.shape[0]
    same = (y_idx[:, None] == y_idx[None, :]) & (x_idx[:, None] == x_idx[None, :])
    earlier = jnp.tril(jnp.ones((K, K), bool), k=-1) & (conf[None, :] > 0)
    return ~jnp.any(same & earlier, axis=1)


def make_landmarks(y_idx, x_idx, conf, Xn, alpha_n, M: int) -> Landmarks:
    """Landmarks in the normalised frame: targets gathered from the (normalised) X, weights
    conf / alpha_n with duplicate pairs counted once.  Under jit the indices and confidences are
    not checked at the boundary: a pair with an index out of range or a negative confidence gets
    weight 0 (it is dropped, never wrapped or clamped onto another point)."""
    N = Xn.shape[0]
    ok = (y_idx >= 0) & (y_idx < M) & (x_idx >= 0) & (x_idx < N) & (conf > 0)
    conf = jnp.where(ok, conf, 0.0)
    keep = _first_occurrence(y_idx, x_idx, conf)
    w = jnp.where(keep & ok, conf, 0.0) / alpha_n
    yi = jnp.clip(y_idx, 0, M - 1)
    xi = jnp.clip(x_idx, 0, N - 1)
    return Landmarks(idx=yi, x=Xn[xi], w=w.astype(Xn.dtype))


def _index_array(name, a, n):
    if isinstance(a, (list, tuple)):
        a = np.asarray(a)
    if not hasattr(a, "ndim") or a.ndim != 1:
        raise ValueError(f"landmarks: {name} must be a 1-D array of integer indices, "
                         f"got {getattr(a, 'shape', type(a).__name__)}")
    dt = np.dtype(a.dtype)
    if not np.issubdtype(dt, np.integer) or dt == np.bool_:
        raise ValueError(f"landmarks: {name} must hold integer indices, got dtype {dt}")
    if not isinstance(a, jax.core.Tracer):
        v = np.asarray(a)
        if v.size and (v.min() < 0 or v.max() >= n):
            raise ValueError(f"landmarks: {name} must hold indices in [0, {n}), got values in "
                             f"[{v.min()}, {v.max()}]")
    return a


def check_landmarks(landmarks, M: int, N: int, alpha):
    """Validate ``register(landmarks=...)`` at the Python boundary.

    ``landmarks``: None, ``(y_index, x_index)`` or ``(y_index, x_index, confidence)``.  Returns
    None (no landmarks, also for K = 0) or (y_index int32, x_index int32, confidence or None).
    """
    if landmarks is None:
        return None
    if not isinstance(landmarks, (tuple, list)) or len(landmarks) not in (2, 3):
        raise ValueError("landmarks: expected (y_index, x_index) or (y_index, x_index, "
                         f"confidence), got {type(landmarks).__name__}")
    yi = _index_array("y_index", landmarks[0], M)
    xi = _index_array("x_index", landmarks[1], N)
    if yi.shape != xi.shape:
        raise ValueError(f"landmarks: y_index and x_index must have the same length, got "
                         f"{yi.shape[0]} and {xi.shape[0]}")
    conf = None
    if len(landmarks) == 3 and landmarks[2] is not None:
        conf = landmarks[2]
        if isinstance(conf, (list, tuple)):
            conf = np.asarray(conf, float)
        if jnp.ndim(conf) != 1 or jnp.shape(conf)[0] != yi.shape[0]:
            raise ValueError(f"landmarks: confidence must have shape ({yi.shape[0]},), got "
                             f"{jnp.shape(conf)}")
        if not isinstance(conf, jax.core.Tracer):
            c = np.asarray(conf, float)
            if not np.all(np.isfinite(c)) or np.any(c < 0):
                raise ValueError("landmarks: confidence must be finite and non-negative")
    if not isinstance(alpha, jax.core.Tracer):
        a = np.asarray(alpha)
        if a.ndim != 0 or not np.isfinite(a) or float(a) <= 0:
            raise ValueError(f"landmark_alpha: must be a finite scalar > 0, got {alpha!r}")
    elif jnp.ndim(alpha) != 0:
        raise ValueError("landmark_alpha: expected a scalar")
    if yi.shape[0] == 0:
        return None  # no pairs: the same run as landmarks=None
    return (jnp.asarray(yi, jnp.int32), jnp.asarray(xi, jnp.int32),
            None if conf is None else jnp.asarray(conf))


def n_landmark_points(y_index) -> int | None:
    """Number of distinct model points with a landmark (None when the indices are traced)."""
    if isinstance(y_index, jax.core.Tracer):
        return None
    return int(np.unique(np.asarray(y_index)).size)



def fold_landmarks(PA, PAX, lm: Landmarks | None):
    """The per-point-metric form of the transform M-step's data (see :class:`~.estep.EStats`'s
    PA, PAX) with the landmark term folded in: the step minimises
    1/2 sum_m t_m^T PA_m t_m - t_m^T PAX_m, and each pair adds w_k I to PA at its model point
    and w_k x_k to PAX (1/2 w_k |x_k - t_m|^2 up to a constant)."""
    if lm is None:
        return PA, PAX
    Pl, PXl = landmark_stats(lm, PA.shape[0])
    d = PA.shape[-1]
    return PA + Pl[:, None, None] * jnp.eye(d, dtype=PA.dtype), PAX + PXl
