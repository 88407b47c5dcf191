"""Statistical shape models (point distribution models) built by batched registration.

Pipeline (:func:`build_shape_model`):

1. **correspondence** -- register one template (M points) non-rigidly, with the anisotropic noise
   model, to every shape in the batch (:func:`aniso_cpd_jax.register_batch`: padded, vmapped,
   sharded over devices).  Point m of every shape is then the template's point m moved onto it
   (``"moved"``: T(y_m), smooth and always defined) or its posterior-mean target on the shape
   (``"posterior"``: (PX)_m / P1_m, on the data, noisier);
2. **alignment** -- generalised Procrustes analysis (:func:`generalized_procrustes`): remove
   translation, rotation and (optionally) scale, iterating alignment to the running mean; or
   none (``frame="shared"``), for shapes that share a frame, whose pose variation then stays in
   the modes;
3. **PCA** of the aligned, corresponded shapes: mean shape, orthonormal modes and their variances.

:class:`ShapeModel` projects a corresponded shape onto the modes (after aligning it to the
mean) and reconstructs it in its own frame; :meth:`ShapeModel.fit` does registration, projection
and reconstruction for a raw point set.  Everything is JAX (jit/vmap/grad-friendly).
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .api import register
from .batch import register_batch
from .transforms.shape_prior import ShapeModelTransform

__all__ = ["procrustes", "generalized_procrustes", "ShapeModel", "build_shape_model",
           "model_from_correspondences", "pca", "correspondences", "ShapeModelTransform"]


def procrustes(A: Float[Array, "M d"], B: Float[Array, "M d"], scale: bool = True):
    """Similarity (or rigid) transform mapping A onto B in the least-squares sense (Umeyama).

    Returns (s, R, t) with B ~ s A R^T + t, R a proper rotation (det +1).
    """
    # NumPy inputs become JAX arrays of the default float type (float32 unless x64 is on)
    A, B = jnp.asarray(A), jnp.asarray(B)
    ma, mb = A.mean(0), B.mean(0)
    Ac, Bc = A - ma, B - mb
    H = Ac.T @ Bc  # d x d
    U, S, Vt = jnp.linalg.svd(H)
    d = A.shape[1]
    sgn = jnp.sign(jnp.linalg.det(U @ Vt))
    D = jnp.ones((d,), A.dtype).at[-1].set(sgn)
    R = (Vt.T * D[None, :]) @ U.T  # R maps a -> b:  b = R a
    s = jnp.sum(S * D) / jnp.sum(Ac * Ac) if scale else jnp.ones((), A.dtype)
    t = mb - s * ma @ R.T
    return s, R, t


def _apply(A, s, R, t):
    return s * A @ R.T + t


def _to_tangent(a, mean, s, t):
    """Project a unit-size aligned shape onto the tangent plane at the (unit) mean: a / <a, mean>.

    Scaling every shape to unit size is non-linear: a mode orthogonal to the mean changes the size
    at second order, and PCA then reports a spurious extra mode (figure on the benchmarks
    page).  The tangent projection removes it (Cootes et al.'s standard step).
    Folded into the alignment: (s, t) -> (k s, k t).
    """
    k = 1.0 / jnp.vdot(a, mean)
    return k * a, k * s, k * t


def generalized_procrustes(shapes: Float[Array, "S M d"], *, scale: bool = True, iters: int = 20,
                           tol: float = 1e-10, tangent: bool = True):
    """Generalised Procrustes analysis of corresponded shapes.

    Every shape is aligned (similarity with ``scale=True``, else rigid) to the running mean,
    which is re-estimated and normalised to unit centroid size each round, until the mean moves
    less than ``tol`` (relative) or ``iters`` rounds.  With ``scale`` and ``tangent`` the aligned
    shapes are finally projected onto the tangent plane at the mean (see ``_to_tangent``).
    Returns (aligned (S, M, d), mean (M, d), (s, R, t) per shape mapping the original shape onto
    the aligned one: aligned = s * shape @ R.T + t).
    """
    shapes = jnp.asarray(shapes)

    def unit(m):
        m = m - m.mean(0)
        return m / jnp.sqrt(jnp.sum(m * m))

    mean = unit(shapes[0])

    def align_all(mean):
        s, R, t = jax.vmap(lambda A: procrustes(A, mean, scale))(shapes)
        aligned = jax.vmap(_apply)(shapes, s, R, t)
        return aligned, (s, R, t)

    def body(carry):
        mean, _, k = carry
        aligned, _ = align_all(mean)
        new = aligned.mean(0)
        # keep the mean's orientation fixed to the previous one, unit size
        s, R, t = procrustes(new, mean, scale=False)
        new = unit(_apply(new, s, R, t))
        return new, jnp.linalg.norm(new - mean), k + 1

    def cond(carry):
        _, delta, k = carry
        return (k < iters) & (delta > tol)

    zero = jnp.zeros((), shapes.dtype) * shapes[0, 0, 0]
    mean, _, _ = jax.lax.while_loop(cond, body, (mean, zero + jnp.inf, jnp.zeros((), jnp.int32)))
    aligned, sRt = align_all(mean)
    if scale and tangent:
        aligned, s_, t_ = jax.vmap(_to_tangent, in_axes=(0, None, 0, 0))(aligned, mean, sRt[0], sRt[2])
        sRt = (s_, sRt[1], t_)
    if not scale:  # rigid GPA: keep the shapes' size; the mean is then their average
        mean = aligned.mean(0)
    return aligned, mean, sRt


def pca(aligned: Float[Array, "S M d"], n_modes: int | None = None):
    """PCA of aligned shapes: (mean (M, d), modes (K, M, d) orthonormal, variances (K,), total)."""
    S, M, d = aligned.shape
    flat = aligned.reshape(S, M * d)
    mean = flat.mean(0)
    Z = flat - mean
    _, sv, Vt = jnp.linalg.svd(Z, full_matrices=False)
    var = sv**2 / max(S - 1, 1)
    K = min(S - 1, M * d) if n_modes is None else int(n_modes)
    return mean.reshape(M, d), Vt[:K].reshape(K, M, d), var[:K], jnp.sum(var)


class ShapeModel(eqx.Module):
    """A point distribution model: shape ~ mean + sum_k b_k modes_k (aligned frame).

    Attributes:
      mean: (M, d) mean shape (aligned frame: centred, unit centroid size with ``scale=True``).
      modes: (K, M, d) orthonormal modes of variation (as flattened (M d) vectors).
      variances: (K,) variance of the training shapes along each mode (descending).
      total_variance: total variance of the training shapes (all modes).
      template: (M, d) the template registered to every shape (its points define the order).
      scores: (S, K) coefficients of the training shapes.
      aligned: (S, M, d) the aligned training shapes.
      frame: ``"procrustes"``: the training shapes were aligned by generalised Procrustes;
        ``"shared"``: they were kept in the frame they share (the mean and modes are in that
        frame, the modes carry the training set's pose variation, :meth:`align` is the
        identity).
    """

    mean: Float[Array, "M d"]
    modes: Float[Array, "K M d"]
    variances: Float[Array, " K"]
    total_variance: Array
    template: Float[Array, "M d"]
    scores: Float[Array, "S K"]
    aligned: Float[Array, "S M d"]
    scale: bool = eqx.field(static=True, default=True)
    tangent: bool = eqx.field(static=True, default=True)
    register_options: Any = eqx.field(static=True, default=())
    frame: str = eqx.field(static=True, default="procrustes")

    @property
    def n_modes(self) -> int:
        return self.modes.shape[0]

    @property
    def explained_variance_ratio(self):
        """Fraction of the total variance along each mode."""
        return self.variances / self.total_variance

    def align(self, shape: Float[Array, "M d"]):
        """(aligned shape, (s, R, t)) mapping a corresponded shape onto the mean's frame (the
        identity for a model built with ``frame="shared"``)."""
        shape = jnp.asarray(shape, self.mean.dtype)
        if self.frame == "shared":
            d = shape.shape[1]
            return shape, (jnp.ones((), shape.dtype), jnp.eye(d, dtype=shape.dtype),
                           jnp.zeros((d,), shape.dtype))
        s, R, t = procrustes(shape, self.mean, self.scale)
        a = _apply(shape, s, R, t)
        if self.scale and self.tangent:
            a, s, t = _to_tangent(a, self.mean, s, t)
        return a, (s, R, t)

    def project(self, shape: Float[Array, "M d"], n_modes: int | None = None):
        """Mode coefficients b (n_modes,) of a corresponded (M, d) shape (aligned first)."""
        K = self.n_modes if n_modes is None else int(n_modes)
        a, _ = self.align(shape)
        return jnp.einsum("kmd,md->k", self.modes[:K], a - self.mean)

    def reconstruct(self, b, sRt=None):
        """mean + sum_k b_k modes_k (aligned frame), or mapped to a shape's frame with ``sRt``
        (the alignment returned by :meth:`align`)."""
        b = jnp.asarray(b)
        K = b.shape[0]
        A = self.mean + jnp.einsum("k,kmd->md", b, self.modes[:K])
        if sRt is None:
            return A
        s, R, t = sRt
        return ((A - t) @ R) / s  # inverse of a -> s a R^T + t

    def approximate(self, shape: Float[Array, "M d"], n_modes: int | None = None):
        """Best n_modes-mode approximation of a corresponded shape, in the shape's own frame."""
        b = self.project(shape, n_modes)
        _, sRt = self.align(shape)
        return self.reconstruct(b, sRt)

    def correspond(self, X: Float[Array, "N d"], **options):
        """Register the template to a raw point set X (the model's own options, overridable);
        returns the (M, d) corresponded shape (template points moved onto X)."""
        opts = dict(self.register_options)
        how = opts.pop("correspondence", "moved")
        opts.update(options)
        return correspondences(register(X, self.template, **opts), how)

    def fit(self, X: Float[Array, "N d"], n_modes: int | None = None, **options):
        """Register, project and reconstruct a raw point set: (coefficients, reconstruction in
        X's frame, corresponded shape)."""
        C = self.correspond(X, **options)
        b = self.project(C, n_modes)
        return b, self.approximate(C, n_modes), C


def correspondences(res, how: str = "moved"):
    """Corresponded points from a registration result: ``"moved"`` (T(Y)) or ``"posterior"``
    ((PX)_m / P1_m; rows without posterior mass fall back to T(y_m))."""
    if how == "moved":
        return res.moved
    if how == "posterior":
        c = res.correspondences()
        return jnp.where(jnp.isfinite(c), c, res.moved)
    raise ValueError(f"correspondence: must be 'moved' or 'posterior', got {how!r}")


def build_shape_model(shapes, template, *, n_modes: int | None = None, correspondence: str = "moved",
                      scale: bool = True, tangent: bool = True, procrustes_iters: int = 20,
                      frame: str = "procrustes", transform: str = "nonrigid",
                      noise: str = "anisotropic", **options):
    """Build a :class:`ShapeModel` from raw point sets by registering ``template`` to each.

    Args:
      shapes: list of (N_i, d) point sets (ragged is fine) or a (S, N, d) array.
      template: (M, d) template; the model's points are the template's, in its order.
      n_modes: modes kept (default: all, S - 1).
      correspondence: ``"moved"`` (T(y_m), default) or ``"posterior"`` ((PX)_m / P1_m).
      scale: similarity (True) or rigid (False) generalised Procrustes alignment.
      tangent: with ``scale``, project the aligned shapes onto the tangent plane at the mean.
      frame: ``"procrustes"`` (default): align the corresponded shapes by generalised
        Procrustes before the PCA.  ``"shared"``: keep them in the frame they share (scans in
        one scanner's or atlas's coordinates); the training set's pose variation becomes part
        of the modes, under the prior, and ``scale``, ``tangent`` do not apply.  Fit such a
        model to a scan in the same frame with ``ShapeModelTransform(model, pose=False)``.
      transform, noise, **options: passed to :func:`aniso_cpd_jax.register_batch`, which
        registers all shapes in one compiled call (beta, lam, w, max_iter, low_rank, ...;
        ``strategy=`` picks vectorised or mapped items, ``shard``/``devices`` the devices).

    Returns:
      (model, batch_result): the :class:`ShapeModel` and the :class:`BatchResult` of the
      registrations (check ``batch_result.converged``).
    """
    _check_frame(frame)
    template = jnp.asarray(template)
    br = register_batch(shapes, template, transform=transform, noise=noise, **options)
    C = jax.vmap(lambda r: correspondences(r, correspondence))(br.result)
    reg_opts = dict(options, transform=transform, noise=noise, correspondence=correspondence)
    for k in ("shard", "devices", "strategy"):
        reg_opts.pop(k, None)
    model = model_from_correspondences(C, template, n_modes=n_modes, scale=scale,
                                       tangent=tangent, procrustes_iters=procrustes_iters,
                                       frame=frame,
                                       register_options=tuple(sorted(reg_opts.items())))
    return model, br


def _check_frame(frame):
    if frame not in ("procrustes", "shared"):
        raise ValueError(f"frame: must be 'procrustes' or 'shared', got {frame!r}")


def model_from_correspondences(C: Float[Array, "S M d"], template: Float[Array, "M d"], *,
                               n_modes: int | None = None, scale: bool = True,
                               tangent: bool = True, procrustes_iters: int = 20,
                               frame: str = "procrustes", register_options=()) -> ShapeModel:
    """A :class:`ShapeModel` from shapes already in correspondence (point m of every shape is
    the template's point m): the alignment and PCA steps of :func:`build_shape_model`, with
    its arguments.  For known correspondences, or to build a second model (another ``frame``)
    from the same registrations (``br.result.moved`` of :func:`build_shape_model`).
    ``register_options``: the options :meth:`ShapeModel.correspond` registers new scans with."""
    _check_frame(frame)
    C = jnp.asarray(C)
    if frame == "procrustes":
        aligned, _, _ = generalized_procrustes(C, scale=scale, iters=procrustes_iters,
                                               tangent=tangent)
    else:
        aligned = C
    mean, modes, var, total = pca(aligned, n_modes)
    scores = jnp.einsum("kmd,smd->sk", modes, aligned - mean)
    return ShapeModel(mean=mean, modes=modes, variances=var, total_variance=total,
                      template=jnp.asarray(template), scores=scores, aligned=aligned,
                      scale=scale, tangent=tangent, register_options=tuple(register_options),
                      frame=frame)
