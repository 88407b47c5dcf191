"""Registration under a statistical shape-model prior: T(y_m) = s R (y_m + Phi_m b) + t.

The moving set is a shape model's reference shape (its mean, M points in the model's aligned
frame); the moved shape is a similarity (R, s, t) of the mean deformed along the model's first
K modes, Phi_m (d x K) the modes at point m, with the coefficients under the model's Gaussian
prior b ~ N(0, diag(lambda)) (lambda: the model's PCA variances).  The EM objective is the
usual one plus the prior's negative log density, 1/2 sum_k b_k^2 / lambda_k, so EM computes the
maximum a posteriori shape: where X says little (a partial scan, only part of the shape seen)
the unseen part follows the model's correlations between points, and where it says nothing b
stays at the mean.

M-step: an ECM sweep of two exact conditional minimisations, so the objective never increases:

1. (R, s, t) given b: the rigid M-step (:class:`~.rigid.Rigid`, Procrustes for isotropic Sigma,
   the rotation solver for a full Sigma, landmarks and per-point metrics included) on the
   deformed mean Y + Phi b;
2. b given (R, s, t): Q is quadratic in b.  With per-point metrics PA_m (P1_m Sigma^-1 without
   per-point covariances; landmarks folded in) and PAX_m (Sigma^-1 PX_m), c_m = s R y_m + t and
   Psi_m = R Phi_m,

       (s^2 sum_m Psi_m^T PA_m Psi_m + diag(1/lambda)) b = s sum_m Psi_m^T (PAX_m - PA_m c_m),

   a K x K SPD system, solved exactly (O(M d K^2 + K^3)).

Frames: ``register`` centres and scales Y to unit RMS radius; a mode displacement scales with it,
so the modes enter as Phi / y_scale and b keeps the model's own units (the prior is unchanged).
The modes arrive as data (``hyper["transform_data"]``, see :class:`ShapePriorData`), not as
static options: one compiled program serves every model of the same size.

Warm-up: the ``"isotropic"`` start fits the similarity alone first (b = 0: rigid CPD on the
mean shape), which brings a large pose difference into reach before the modes can absorb part
of it; like rigid+nonrigid the model is *staged* and runs both starts by default.

Known pose (``pose=False``): the scan is already in the model's frame, so the similarity is
held at the identity in the original units -- in ``register``'s normalised frame the fixed map
s = y_scale / x_scale, R = I, t = (y_mean - x_mean) / x_scale -- and the M-step is the b step
alone.  This is the case of a partial scan: with the similarity free, the large-Sigma phase of
EM moves the mean's centroid onto the seen part's centroid (every posterior is nearly uniform
then) and the fit can settle there; with the pose known, only the shape is estimated.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..kernels import interpolate_inverse, shape_interpolate
from ..landmarks import fold_landmarks
from .base import TransformModel, TransformSpec
from .rigid import Rigid, RigidParams, _precision, pose_candidates

__all__ = ["ShapeModelTransform", "ShapePrior", "ShapePriorParams", "ShapePriorFitted",
           "ShapePriorData"]

class ShapePriorData(NamedTuple):
    """The model's arrays, traced data of the compiled program: ``modes`` (K, M, d) orthonormal
    as flattened vectors (the model's aligned frame), ``variances`` (K,) their prior variances."""

    modes: jax.Array
    variances: jax.Array


class ShapePriorParams(NamedTuple):
    R: jax.Array  # (d, d) rotation
    s: jax.Array  # () scale
    t: jax.Array  # (d,) translation
    b: jax.Array  # (K,) mode coefficients (the model's units)


class ShapePriorFitted(NamedTuple):
    motion: RigidParams
    b: jax.Array  # (K,)
    Y: jax.Array  # (M, d) the mean shape's points (normalised frame)
    U: jax.Array  # (M, d) their displacement Phi b (normalised frame)
    prec: jax.Array  # (K,) the prior precisions 1 / lambda (for the Mahalanobis distance)


@dataclass(frozen=True)
class ShapePrior(TransformModel):
    """T(y_m) = s R (y_m + Phi_m b) + t under the prior b ~ N(0, diag(variances)).

    Built by :class:`aniso_cpd_jax.shape_model.ShapeModelTransform` (which carries the model's
    arrays); ``n_modes`` is K, ``scale`` estimates s (True) or keeps s = 1 in the original units,
    ``pose`` estimates the similarity (True) or holds it at the identity of the original units
    (False: the scan is in the model's frame; the module doc).
    """

    name: str = "shape_model"
    n_modes: int = 1
    scale: bool = True
    pose: bool = True
    #: inner iterations of the anisotropic rotation solver (as :class:`~.rigid.Rigid`)
    n_inner: int = 8

    @property
    def rotation_init(self) -> bool:
        """``init="pca"``'s rotations and ``init="partial"``'s placements: only where the pose
        is estimated."""
        return self.pose

    saved_types = (ShapePriorParams, ShapePriorFitted, RigidParams)

    @classmethod
    def default_starts(cls, noise):
        """Both starts whatever the noise model (the ``"isotropic"`` one fits the pose alone
        first, see the module doc); the lower final objective wins."""
        return ("cold", "isotropic")

    @property
    def _rigid(self):
        return Rigid(scale=self.scale, n_inner=self.n_inner)

    def prepare(self, Y, y_weights, hyper):
        data = hyper["transform_data"]
        M, d = Y.shape
        K = self.n_modes
        modes = jnp.asarray(data.modes, Y.dtype)[:K]
        if modes.shape[1] < M:  # register(pad_to=...): padded model points do not move
            modes = jnp.concatenate(
                [modes, jnp.zeros((K, M - modes.shape[1], d), Y.dtype)], axis=1)
        y_scale = jnp.asarray(hyper.get("y_scale", 1.0), Y.dtype)
        Phi = jnp.moveaxis(modes, 0, -1) / y_scale  # (M, d, K), normalised frame
        var = jnp.asarray(data.variances, Y.dtype)[:K]
        # a mode without variance is held at 0 (its prior precision is huge, not infinite)
        prec = 1.0 / jnp.maximum(var, jnp.finfo(Y.dtype).tiny ** 0.5)
        aux = {"Phi": Phi, "prec": prec, "motion": self._rigid.prepare(Y, y_weights, hyper)}
        if not self.pose:  # the identity of the original units, in the normalised frame
            x_scale = jnp.asarray(hyper.get("x_scale", 1.0), Y.dtype)
            shift = jnp.asarray(hyper.get("y_mean", 0.0), Y.dtype) - \
                jnp.asarray(hyper.get("x_mean", 0.0), Y.dtype)
            aux["fixed"] = RigidParams(R=jnp.eye(d, dtype=Y.dtype), s=y_scale / x_scale,
                                       t=shift / x_scale + jnp.zeros((d,), Y.dtype))
        return aux

    def init(self, Y, aux):
        m = self._rigid.init(Y, aux["motion"]) if self.pose else aux["fixed"]
        return ShapePriorParams(R=m.R, s=m.s, t=m.t,
                                b=jnp.zeros((self.n_modes,), Y.dtype))

    def init_candidates(self, params0, X, Y, x_weights, y_weights, kind="pca"):
        return pose_candidates(kind, params0, X, Y, x_weights, y_weights, scale=self.scale)

    def _deformed(self, params, aux, Y):
        return Y + jnp.einsum("mdk,k->md", aux["Phi"], params.b)

    def apply(self, params, aux, Y):
        return params.s * (self._deformed(params, aux, Y) @ params.R.T) + params.t

    def penalty(self, params, aux, hyper):
        return 0.5 * jnp.sum(aux["prec"] * params.b * params.b)

    def _motion_step(self, params, aux, Y, X, stats, Sigma, noise, hyper):
        """The similarity's M-step on the deformed mean Y + Phi b (held with a known pose)."""
        if not self.pose:
            return aux["fixed"]
        return self._rigid.update(RigidParams(R=params.R, s=params.s, t=params.t),
                                  aux["motion"], self._deformed(params, aux, Y), X, stats,
                                  Sigma, noise, hyper)

    def _b_step(self, m: RigidParams, aux, Y, stats, Sigma, hyper):
        """b minimising Q at the similarity m (the module doc's K x K system)."""
        Phi = aux["Phi"]
        Psi = jnp.einsum("ij,mjk->mik", m.R, Phi)  # (M, d, K)
        c = m.s * (Y @ m.R.T) + m.t
        if stats.PA is None:
            Om = _precision(Sigma)
            OPsi = jnp.einsum("ij,mjk->mik", Om, Psi)
            H = jnp.einsum("m,mik,mil->kl", stats.P1, Psi, OPsi)
            r = stats.PX - stats.P1[:, None] * c  # Omega applied through OPsi
            g = jnp.einsum("mik,mi->k", OPsi, r)
            lm = hyper.get("lm")
            if lm is not None:  # 1/2 sum_j w_j |x_j - t_{m_j}|^2 (identity metric)
                Pj = Psi[lm.idx]
                H = H + jnp.einsum("j,jik,jil->kl", lm.w, Pj, Pj)
                g = g + jnp.einsum("j,jik,ji->k", lm.w, Pj, lm.x - c[lm.idx])
        else:
            PA, PAX = fold_landmarks(stats.PA, stats.PAX, hyper.get("lm"))
            PAPsi = jnp.einsum("mij,mjk->mik", PA, Psi)
            H = jnp.einsum("mik,mil->kl", Psi, PAPsi)
            g = jnp.einsum("mik,mi->k", Psi, PAX - jnp.einsum("mij,mj->mi", PA, c))
        H = m.s * m.s * H
        H = 0.5 * (H + H.T) + jnp.diag(aux["prec"])
        return jnp.linalg.solve(H, m.s * g)

    def update(self, params, aux, Y, X, stats, Sigma, noise, hyper):
        m = self._motion_step(params, aux, Y, X, stats, Sigma, noise, hyper)
        b = self._b_step(m, aux, Y, stats, Sigma, hyper)
        return ShapePriorParams(R=m.R, s=m.s, t=m.t, b=b)

    def warm_update(self, params, aux, Y, X, stats, Sigma, noise, hyper):
        """The warm-up phase's step: the similarity alone on the mean shape (b stays 0)."""
        m = self._motion_step(params, aux, Y, X, stats, Sigma, noise, hyper)
        return ShapePriorParams(R=m.R, s=m.s, t=m.t, b=params.b)

    def export(self, params, aux, Y, hyper):
        U = jnp.einsum("mdk,k->md", aux["Phi"], params.b)
        return ShapePriorFitted(motion=RigidParams(R=params.R, s=params.s, t=params.t),
                                b=params.b, Y=Y, U=U, prec=aux["prec"])

    def apply_new(self, fitted, Z):
        """New points: the similarity of Z plus the displacement interpolated from the model
        points' (:func:`~aniso_cpd_jax.kernels.shape_interpolate`; exact at the model points themselves)."""
        m = fitted.motion
        Zd = Z + shape_interpolate(fitted.Y, fitted.U, Z)
        return m.s * (Zd @ m.R.T) + m.t

    def inverse_new(self, fitted, Z, iters: int = 20):
        """Y with T(Y) = Z: undo the similarity, then
        :func:`~aniso_cpd_jax.kernels.interpolate_inverse` (from the nearest moved model point,
        damped steps); returns the residual |T(Y) - Z|."""
        m = fitted.motion
        Zh = ((Z - m.t) @ m.R) / m.s
        Yi, _ = interpolate_inverse(fitted.Y, fitted.U, Zh, iters)
        return Yi, jnp.linalg.norm(self.apply_new(fitted, Yi) - Z, axis=1)

    def parameters(self, fitted, frame):
        """R, s, t in the original frames (T(y) = s R (y + Phi b) + t maps the mean, in Y's
        frame, to X's frame), the coefficients b and the shape's Mahalanobis distance
        sqrt(sum_k b_k^2 / lambda_k) under the prior."""
        p = self._rigid.parameters(fitted.motion, frame)
        b = fitted.b
        p["b"] = b
        p["mahalanobis"] = jnp.sqrt(jnp.sum(b * b * fitted.prec, axis=-1))
        return p


class ShapeModelTransform(eqx.Module, TransformSpec):
    """``register(X, model.mean, transform=ShapeModelTransform(model, n_modes=k))``: fit a shape
    model to X -- a similarity of the mean deformed along the first k modes, the coefficients
    under the model's Gaussian prior (:class:`ShapePrior`).

    Args:
      model: a :class:`aniso_cpd_jax.shape_model.ShapeModel` (or any object with ``mean``
        (M, d), ``modes`` (K, M, d) orthonormal as flattened vectors, ``variances`` (K,)).
      n_modes: modes used, 1 <= n_modes <= the model's (default: all).
      scale: estimate the similarity's scale (True, default: a model built with
        ``scale=True`` has unit size) or keep s = 1 in the original units.
      pose: estimate the similarity (True, default) or hold it at the identity (False): the
        scan X is already in the frame of the model passed here (its mean and modes in X's
        units and position), and only the coefficients b are fitted.  For partial scans whose
        pose is known (a scanner's or a tracker's frame, or an earlier rigid registration),
        where estimating the pose as well lets the fit slide onto the seen part.  ``scale``
        then has no effect, and ``init="pca"`` is refused.

    The moving set given to ``register`` must be the model's mean, or a shape in the model's
    frame with its points in the model's order (the modes are displacements of those points).
    A pytree (its arrays are leaves): pass it into a jitted function as an argument, or close
    over it.
    """

    mean: Float[Array, "M d"]
    modes: Float[Array, "K M d"]
    variances: Float[Array, " K"]
    n_modes: int = eqx.field(static=True)
    scale: bool = eqx.field(static=True)
    pose: bool = eqx.field(static=True)

    def __init__(self, model, n_modes: int | None = None, *, scale: bool = True,
                 pose: bool = True):
        for name in ("mean", "modes", "variances"):
            if not hasattr(model, name):
                raise ValueError(f"model: expected a ShapeModel (with mean, modes and "
                                 f"variances), got {type(model).__name__}")
        mean, modes, var = model.mean, model.modes, model.variances
        if jnp.ndim(mean) != 2 or jnp.ndim(modes) != 3 or jnp.ndim(var) != 1 or \
                jnp.shape(modes)[1:] != jnp.shape(mean) or jnp.shape(var)[0] != jnp.shape(modes)[0]:
            raise ValueError(f"model: mean (M, d), modes (K, M, d) and variances (K,) expected, "
                             f"got {jnp.shape(mean)}, {jnp.shape(modes)}, {jnp.shape(var)}")
        K_all = int(jnp.shape(modes)[0])
        if K_all < 1:
            raise ValueError("model: has no modes")
        if n_modes is None:
            n_modes = K_all
        if isinstance(n_modes, bool) or not isinstance(n_modes, numbers.Integral) or \
                not 1 <= n_modes <= K_all:
            raise ValueError(f"n_modes: must be an integer in [1, {K_all}] (the model's modes), "
                             f"got {n_modes!r}")
        if not isinstance(scale, (bool, np.bool_)):
            raise ValueError(f"scale: must be True or False, got {scale!r}")
        if not isinstance(pose, (bool, np.bool_)):
            raise ValueError(f"pose: must be True or False, got {pose!r}")
        if not isinstance(var, jax.core.Tracer):
            v = np.asarray(var)[:n_modes]
            if not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError("model: variances must be finite and non-negative")
        self.mean = jnp.asarray(mean)
        self.modes = jnp.asarray(modes)[:n_modes]
        self.variances = jnp.asarray(var)[:n_modes]
        self.n_modes = int(n_modes)
        self.scale = bool(scale)
        self.pose = bool(pose)

    def transform_model(self) -> ShapePrior:
        return ShapePrior(n_modes=self.n_modes, scale=self.scale, pose=self.pose)

    def transform_data(self, Y) -> ShapePriorData:
        if tuple(jnp.shape(Y)) != tuple(self.mean.shape):
            raise ValueError(f"Y: a shape-model transform moves the model's own points: expected "
                             f"the model's mean, shape {tuple(self.mean.shape)}, got "
                             f"{tuple(jnp.shape(Y))}")
        return ShapePriorData(modes=self.modes, variances=self.variances)
