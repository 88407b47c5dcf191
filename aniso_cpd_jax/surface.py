"""Surface-aware per-point covariances from the geometry of a point set.

When X and Y are two independent samplings of one surface there is no one-to-one
correspondence: the residual of an observed point to the nearest model point is not sensor noise
but the sampling offset, which lies *along* the surface (tangentially) and is about the local
sampling spacing in size, while across the surface (along the normal) only the real noise is
left.  One global Sigma cannot express this on a curved surface (the tangent plane turns from
point to point); a per-point covariance can:

    C_n = tangent_scale * rho_n^2 * (I - n_n n_n^T) + normal_var * n_n n_n^T,

with n_n the local unit normal and rho_n the local spacing (see :func:`local_geometry`).  Passed
as ``register(X, Y, x_cov=surface_covariances(X))`` the mixture's component density becomes
N(x_n; T(y_m), Sigma + C_n): the learned Sigma then models what is left (the noise across the
surface), and the fit weighs residuals roughly as a point-to-plane distance (as in
point-to-plane ICP / generalised ICP) instead of a point-to-point one.

Everything is jax.numpy (no SciPy): nearest neighbours by brute force in blocks of rows, O(n^2)
distance evaluations and O(block * n) memory.
"""

from __future__ import annotations

import functools
import math
import numbers

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["knn", "local_geometry", "surface_covariances"]


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_points(name, P):
    if isinstance(P, (list, tuple)):
        P = np.asarray(P, float)
    shape = tuple(jnp.shape(P))
    if len(shape) != 2:
        raise ValueError(f"{name}: expected an (n, d) array of points, got shape {shape}")
    n, d = shape
    if d < 2:
        raise ValueError(f"{name}: points must have d >= 2 coordinates (a surface of dimension "
                         f"d - 1 >= 1), got d={d}")
    dt = jnp.result_type(P)
    if not jnp.issubdtype(dt, jnp.floating) and not jnp.issubdtype(dt, jnp.integer):
        raise ValueError(f"{name}: expected real numbers, got dtype {dt}")
    if _is_concrete(P) and not np.all(np.isfinite(np.asarray(P, float))):
        raise ValueError(f"{name}: contains NaN or inf")
    if not jnp.issubdtype(dt, jnp.floating):
        P = jnp.asarray(P, jnp.result_type(float))
    return jnp.asarray(P)


def _check_k(k, n, d):
    if isinstance(k, bool) or not isinstance(k, numbers.Integral):
        raise ValueError(f"k: must be an integer, got {k!r}")
    if k < d:
        raise ValueError(f"k: need at least d={d} neighbours to fit a local tangent plane, "
                         f"got k={k}")
    if k > n - 1:
        raise ValueError(f"k: must be <= n - 1 = {n - 1} (each point's neighbours exclude "
                         f"itself), got k={k}")
    return int(k)


def _check_block(block):
    if block is None:
        return None
    if isinstance(block, bool) or not isinstance(block, numbers.Integral) or block < 1:
        raise ValueError(f"block: must be None or a positive integer, got {block!r}")
    return int(block)


def _check_nonneg(name, v):
    if isinstance(v, jax.core.Tracer):
        return v  # traced: not checked
    if isinstance(v, bool):
        raise ValueError(f"{name}: must be a real number, got {v!r}")
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be a real number, got {v!r}") from None
    if not math.isfinite(f) or f < 0:
        raise ValueError(f"{name}: must be finite and >= 0, got {v!r}")
    return v


def knn(P, k: int, block: int | None = None):
    """Indices (n, k) and distances (n, k) of each point's k nearest other points (itself
    excluded), ascending by distance.  Brute force: rows of P in blocks of ``block`` (None: about
    2^20 distance entries per block), squared distances by one GEMM per block, an exact
    two-stage top-k (over the minima of 64-column chunks, then over the k best chunks' entries:
    much faster than one ``lax.top_k`` across all n columns on CPU), then the
    k chosen distances recomputed from the coordinates (no cancellation error)."""
    P = _check_points("P", P)
    n, d = P.shape
    k = _check_k(k, n, d)
    block = _check_block(block)
    return _knn(P, k, block)


@functools.partial(jax.jit, static_argnames=("k", "block"))
def _knn(P, k, block):
    n, d = P.shape
    if block is None:
        block = max(1, min(n, (1 << 20) // max(n, 1)))
    block = int(min(block, n))
    Pc = P - jnp.mean(P, axis=0)
    sq = jnp.sum(Pc * Pc, axis=1)
    nblk = -(-n // block)
    rows = jnp.arange(nblk * block).reshape(nblk, block)

    chunk = 64
    nc = -(-n // chunk)
    kc = min(k, nc)

    def one(r):
        rc = jnp.minimum(r, n - 1)
        Q = Pc[rc]
        d2 = sq[rc][:, None] + sq[None, :] - 2.0 * (Q @ Pc.T)
        d2 = jnp.where(jnp.arange(n)[None, :] == rc[:, None], jnp.inf, d2)
        if nc * chunk != n:
            d2 = jnp.concatenate([d2, jnp.full((d2.shape[0], nc * chunk - n), jnp.inf, d2.dtype)], 1)
        # exact two-stage selection: the k nearest lie in the k column chunks with the smallest
        # minima (each such point's chunk has a minimum <= the k-th distance), so a top-k over
        # the chunk minima, then over those k chunks' entries (cheaper than one wide top-k)
        d2c = d2.reshape(d2.shape[0], nc, chunk)
        _, ci = lax.top_k(-jnp.min(d2c, axis=2), kc)
        cand = jnp.take_along_axis(d2c, ci[:, :, None], 1).reshape(d2.shape[0], kc * chunk)
        cidx = (ci[:, :, None] * chunk + jnp.arange(chunk)[None, None, :]).reshape(cand.shape)
        _, j = lax.top_k(-cand, k)
        return jnp.take_along_axis(cidx, j, 1)

    idx = lax.map(one, rows).reshape(nblk * block, k)[:n]
    dist = jnp.sqrt(jnp.sum((Pc[idx] - Pc[:, None, :]) ** 2, axis=-1))
    order = jnp.argsort(dist, axis=1)
    return jnp.take_along_axis(idx, order, 1), jnp.take_along_axis(dist, order, 1)


def local_geometry(P, k: int = 12, block: int | None = None):
    """Unit normals (n, d) and local spacings rho (n,) of a point set sampling a surface
    (a (d-1)-dimensional manifold: a curve in 2-D, a surface in 3-D).

    For each point, its k nearest neighbours (:func:`knn`) and the point itself are fitted by
    local PCA: the normal is the eigenvector of the smallest eigenvalue of their covariance (its
    sign is arbitrary; only n n^T is used).  The spacing is rho = (volume of the (d-1)-ball
    holding the k neighbours / k)^(1/(d-1)) -- the square root of the area per point on a surface,
    the length per point on a curve -- with the ball's radius estimated from the mean
    neighbour distance (for points spread uniformly over a q-ball of radius r the mean distance
    to its centre is q r / (q + 1)), which does not depend on how ties among equidistant
    neighbours are broken.  Measured with k = 12: rho = 1.0 (mean over interior points) for
    uniform random points in a plane at one point per unit area, 1.13 h on a square grid of
    spacing h.
    """
    P = _check_points("P", P)
    n, d = P.shape
    k = _check_k(k, n, d)
    block = _check_block(block)
    return _local_geometry(P, k, block)


@functools.partial(jax.jit, static_argnames=("k", "block"))
def _local_geometry(P, k, block):
    n, d = P.shape
    idx, dist = _knn(P, k, block)
    Q = jnp.concatenate([P[:, None, :], P[idx]], axis=1)  # (n, k + 1, d)
    Qc = Q - jnp.mean(Q, axis=1, keepdims=True)
    S = jnp.einsum("nki,nkj->nij", Qc, Qc) / (k + 1)
    _, vecs = jnp.linalg.eigh(S)
    normal = vecs[:, :, 0]
    q = d - 1
    radius = (q + 1) / q * jnp.mean(dist, axis=1)
    ball = math.pi ** (q / 2) / math.gamma(q / 2 + 1)  # volume of the unit q-ball
    rho = (ball * radius**q / k) ** (1.0 / q)
    return normal, rho


def surface_covariances(P, k: int = 12, tangent_scale: float = 0.25, normal_var: float = 0.0,
                        block: int | None = None):
    """Per-point covariances (n, d, d) for a point set sampling a surface:
    C_n = tangent_scale * rho_n^2 * (I - n_n n_n^T) + normal_var * n_n n_n^T.

    Why: two independent samplings of one surface have no one-to-one correspondence; an
    observed point's offset from the nearest model point lies along the surface and is about
    the sampling spacing rho in size (uniformly spread over a square cell of side h: per-axis
    variance h^2 / 12; the mixture's Gaussians also need to overlap along the surface so that
    it looks continuous, hence the tunable ``tangent_scale``).  Giving each point this
    tangential uncertainty (``register(..., x_cov=surface_covariances(X))``) lets the learned
    Sigma model only the noise across the surface, so residuals are weighed about as
    point-to-plane distances.

    When to use it: for *independently sampled* surfaces (no one-to-one correspondence) it makes
    rigid and non-rigid results markedly better; where X and Y hold the same points it makes
    them worse, so it is not a default (figures: the benchmarks page, ``python
    benchmarks/surface_noise.py``).  Smaller tangent_scale fits the surface tighter, larger
    lets the model slide less along it.

    Args:
      P: (n, d) points, d >= 2, sampling a (d-1)-dimensional surface (normally X).
      k: neighbours per point for the local plane fit and spacing (d <= k <= n - 1).
      tangent_scale: tangential variance in units of rho^2 (>= 0).
      normal_var: variance along the normal, in P's squared units (>= 0; 0 leaves the normal
        direction to the learned Sigma).
      block: rows per block of the brute-force neighbour search (None: automatic).

    Returns:
      (n, d, d) symmetric PSD matrices in P's dtype, in P's squared units.  Equivariant: for
      P -> P R^T + t, C_n -> R C_n R^T; independent of the order of the points.

    Raises:
      ValueError: naming the argument, for a malformed P (not (n, d), d < 2, NaN / inf), k out
        of range, or a negative / non-finite tangent_scale or normal_var.
    """
    P = _check_points("P", P)
    n, d = P.shape
    k = _check_k(k, n, d)
    block = _check_block(block)
    _check_nonneg("tangent_scale", tangent_scale)
    _check_nonneg("normal_var", normal_var)
    return _covariances(P, k, block, jnp.asarray(tangent_scale, P.dtype),
                        jnp.asarray(normal_var, P.dtype))


@functools.partial(jax.jit, static_argnames=("k", "block"))
def _covariances(P, k, block, ts, nv):
    d = P.shape[1]
    normal, rho = _local_geometry(P, k, block)
    nn = normal[:, :, None] * normal[:, None, :]
    eye = jnp.eye(d, dtype=P.dtype)[None]
    C = (ts * rho**2)[:, None, None] * (eye - nn) + nv * nn
    return 0.5 * (C + jnp.swapaxes(C, 1, 2))
