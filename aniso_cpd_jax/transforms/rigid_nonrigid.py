"""Similarity + non-rigid in one model: T(y) = s R (y + v(y)) + t, v = G W.

The deformation v lives in the model's own frame (before the motion), as in BCPD: a large
rotation is the similarity's job, and the kernel only has to explain the shape change, which its
penalty lam/2 tr(W^T G W) keeps smooth.  Plain non-rigid CPD must express a rotation through v
itself, which the penalty resists, so it fails once the rotation is large.

M-step: two exact conditional minimisations of the surrogate (an ECM sweep, so E never
increases), each reusing a closed-form solver of the single models:

1. (R, s, t) given W: the rigid M-step (:class:`~.rigid.Rigid`, Procrustes for isotropic Sigma,
   the rotation solver for a full Sigma) on the deformed model points Y + G W;
2. W given (R, s, t): with x^_n = R^T (x_n - t) / s the residual is
   x_n - T(y_m) = s R (x^_n - y_m - v_m), so the data term is the non-rigid one for the
   observations x^ (statistics P1 and P^X = (PX - P1 t^T) R / s) under the noise
   Sigma^ = R^T Sigma R / s^2, and :class:`~.nonrigid.Nonrigid`'s Sylvester solve applies
   unchanged (landmarks: targets x^_k with weights s^2 w_k).  Sigma^ is a full matrix even when
   Sigma is diagonal, so this step uses the full-Sigma eigen-decomposition then.

Why this composition: with the deformation inside the similarity both conditional steps are
the existing closed forms; the other order, s R y + t + v(y), makes the W-step the same but the
similarity step a Procrustes problem against a moving target and gives v the job of following
the rotation.  The two blocks are not minimised jointly within one iteration, so an iteration is
an ECM sweep rather than an exact joint M-step; the EM fixed point is the same.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..landmarks import fold_landmarks
from ..noise import NOISE_MODELS
from .base import TransformModel
from .nonrigid import Nonrigid, NonrigidFitted, NonrigidParams
from .rigid import Rigid, RigidParams, pose_candidates

__all__ = ["RigidNonrigid", "RigidNonrigidParams", "RigidNonrigidFitted"]


class RigidNonrigidParams(NamedTuple):
    R: jax.Array  # (d, d) rotation
    s: jax.Array  # () scale
    t: jax.Array  # (d,) translation
    W: jax.Array  # (M, d) kernel coefficients of the deformation (model frame)


class RigidNonrigidFitted(NamedTuple):
    motion: RigidParams
    field: NonrigidFitted


@dataclass(frozen=True)
class RigidNonrigid(TransformModel):
    """T(y) = s R (y + G W) + t.  ``low_rank``: the kernel as in :class:`~.nonrigid.Nonrigid`.

    The scale s is not a free EM parameter here: with the penalty on the deformation in the
    model's frame, a larger s makes the deformation's detail cheaper (a residual e in the model
    frame is s e in X's), so EM inflates s while E decreases without
    converging.  ``scale=True`` (default) sets s to the ratio of the sets' RMS radii about their
    (weighted) means -- the moment estimate of the size change, which any remaining size
    difference leaves to the deformation; ``scale=False`` keeps s = 1 in the original units."""

    name: str = "rigid+nonrigid"
    low_rank: int | None = None
    scale: bool = True
    n_inner: int = 8

    kernel = True
    scale_option = True
    rotation_init = True
    saved_types = (RigidNonrigidParams, RigidNonrigidFitted)

    @classmethod
    def build(cls, *, low_rank=None, scale=True):
        return cls(low_rank=low_rank, scale=bool(scale))

    @classmethod
    def default_starts(cls, noise):
        """Both starts whatever the noise model: the ``"isotropic"`` start runs the similarity
        alone (rigid CPD) first, then the joint model, which brings a large rotation into the
        deformation's basin; both starts were never worse than either alone in the
        large-rotation study (docs/benchmarks.md)."""
        return ("cold", "isotropic")

    @property
    def _rigid(self):
        # the scale is held (see the class doc): the similarity step updates R and t
        return Rigid(scale=False, n_inner=self.n_inner)

    @property
    def _field(self):
        return Nonrigid(low_rank=self.low_rank)

    def prepare(self, Y, y_weights, hyper):
        s = hyper["rms_ratio"] if self.scale else hyper.get("scale_ratio", 1.0)
        return {"field": self._field.prepare(Y, y_weights, hyper),
                "motion": {"s_fixed": jnp.asarray(s, Y.dtype)}}

    def init(self, Y, aux):
        m = self._rigid.init(Y, aux["motion"])
        return RigidNonrigidParams(R=m.R, s=m.s, t=m.t, W=jnp.zeros_like(Y))

    def init_candidates(self, params0, X, Y, x_weights, y_weights, kind="pca"):
        # the scale is held (the class doc): a placement moves t only
        return pose_candidates(kind, params0, X, Y, x_weights, y_weights, scale=False)

    def _deformed(self, params, aux, Y):
        return self._field.apply(NonrigidParams(W=params.W), aux["field"], Y)

    def apply(self, params, aux, Y):
        return params.s * (self._deformed(params, aux, Y) @ params.R.T) + params.t

    def penalty(self, params, aux, hyper):
        return self._field.penalty(NonrigidParams(W=params.W), aux["field"], hyper)

    def _motion_step(self, params, aux, Y, X, stats, Sigma, noise, hyper):
        """The similarity's M-step on the deformed model points Y + G W."""
        return self._rigid.update(RigidParams(R=params.R, s=params.s, t=params.t),
                                  aux["motion"], self._deformed(params, aux, Y), X, stats,
                                  Sigma, noise, hyper)

    def update(self, params, aux, Y, X, stats, Sigma, noise, hyper):
        if stats.PA is not None:
            return self._update_percov(params, aux, Y, X, stats, Sigma, noise, hyper)
        # 1. the similarity, on the deformed model points
        m = self._motion_step(params, aux, Y, X, stats, Sigma, noise, hyper)
        # 2. the deformation, in the model's frame: x^ = R^T (x - t) / s
        s_safe = jnp.where(m.s > 0, m.s, 1.0)
        PXh = ((stats.PX - stats.P1[:, None] * m.t[None, :]) @ m.R) / s_safe
        Sh = (m.R.T @ Sigma @ m.R) / (s_safe * s_safe)
        hyper_h = dict(hyper)
        lm = hyper.get("lm")
        if lm is not None:
            hyper_h["lm"] = lm._replace(x=((lm.x - m.t[None, :]) @ m.R) / s_safe,
                                        w=lm.w * s_safe * s_safe)
        wnoise = noise if noise.shared_shift else NOISE_MODELS["anisotropic"]
        f = self._field.update(NonrigidParams(W=params.W), aux["field"], Y, X,
                               stats._replace(PX=PXh), 0.5 * (Sh + Sh.T), wnoise, hyper_h)
        return RigidNonrigidParams(R=m.R, s=m.s, t=m.t, W=f.W)

    def _update_percov(self, params, aux, Y, X, stats, Sigma, noise, hyper):
        """The same ECM sweep with per-point metrics (known per-point covariances, landmarks
        folded in): the similarity step on Y + G W, then the W-step in the model's frame, where
        t_m = s R u_m + t turns 1/2 t^T PA t - t^T PAX into 1/2 u^T (s^2 R^T PA R) u
        - u^T s R^T (PAX - PA t) + const: the non-rigid per-point step for those metrics."""
        PA, PAX = fold_landmarks(stats.PA, stats.PAX, hyper.get("lm"))
        st = stats._replace(PA=PA, PAX=PAX)
        h = {k: v for k, v in hyper.items() if k != "lm"}
        m = self._motion_step(params, aux, Y, X, st, Sigma, noise, h)
        PAh = m.s * m.s * jnp.einsum("ai,mab,bj->mij", m.R, PA, m.R)
        PAXh = m.s * ((PAX - jnp.einsum("mij,j->mi", PA, m.t)) @ m.R)
        f = self._field.update(NonrigidParams(W=params.W), aux["field"], Y, X,
                               st._replace(PA=PAh, PAX=PAXh), Sigma, noise, h)
        return RigidNonrigidParams(R=m.R, s=m.s, t=m.t, W=f.W)

    def warm_update(self, params, aux, Y, X, stats, Sigma, noise, hyper):
        """The warm-up phase's step (the ``"isotropic"`` start): the similarity alone (W stays
        as it is: 0), i.e. rigid CPD first, then the joint model -- the rigid phase brings a
        large rotation into the deformation's basin before the deformation can absorb part of
        it.  Each phase's step is an exact conditional minimisation, so E still never
        increases."""
        m = self._motion_step(params, aux, Y, X, stats, Sigma, noise, hyper)
        return RigidNonrigidParams(R=m.R, s=m.s, t=m.t, W=params.W)

    def embed(self, params, aux, index, M: int):
        f = self._field.embed(NonrigidParams(W=params.W), aux["field"], index, M)
        return params._replace(W=f.W)

    def export(self, params, aux, Y, hyper):
        return RigidNonrigidFitted(
            motion=RigidParams(R=params.R, s=params.s, t=params.t),
            field=self._field.export(NonrigidParams(W=params.W), aux["field"], Y, hyper))

    def apply_new(self, fitted, Z):
        m = fitted.motion
        return m.s * (self._field.apply_new(fitted.field, Z) @ m.R.T) + m.t

    def inverse_new(self, fitted, Z, iters: int = 20):
        m = fitted.motion
        Zh = ((Z - m.t) @ m.R) / m.s
        Yi, res = self._field.inverse_new(fitted.field, Zh, iters)
        return Yi, res * m.s

    def parameters(self, fitted, frame):
        """R, s, t in the original frames and V, the deformation's kernel coefficients in Y's
        units: T(y) = s R (y + v(y)) + t with v(y) = sum_m exp(-|y - y_m|^2 / (2 b^2)) V_m,
        b = beta * y_scale (the kernel width in Y's units)."""
        p = self._rigid.parameters(fitted.motion, frame)
        p["V"] = self._field.parameters(fitted.field, frame)["V"]
        return p
