"""Affine transform: T = B Y + t (row m of T is B y_m + t).

M-step at fixed posteriors: with mu_x, mu_y, A = sum_mn p_mn (x_n - mu_x)(y_m - mu_y)^T and
Syy = sum_m P1_m (y_m - mu_y)(y_m - mu_y)^T (centred, see ``rigid_moments``),

    grad_B Q = Omega (B Syy - A) = 0,   grad_t Q = Omega (Np (B mu_y + t - mu_x)) = 0,

so for every SPD Sigma the minimiser is B = A Syy^-1, t = mu_x - B mu_y: Sigma drops out of the
(B, t) update (it still matters through the E-step and its own update).  With isotropic noise this
is CPD's affine step (pycpd's AffineRegistration, B_pycpd = B^T).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .base import TransformModel
from .rigid import rigid_moments

__all__ = ["Affine", "AffineParams"]


class AffineParams(NamedTuple):
    B: jax.Array  # (d, d)
    t: jax.Array  # (d,)


@dataclass(frozen=True)
class Affine(TransformModel):
    name: str = "affine"

    def init(self, Y, aux):
        d = Y.shape[1]
        return AffineParams(B=jnp.eye(d, dtype=Y.dtype), t=jnp.zeros((d,), Y.dtype))

    def apply(self, params, aux, Y):
        return Y @ params.B.T + params.t

    def penalty(self, params, aux, hyper):
        return jnp.zeros((), params.B.dtype)

    def update(self, params, aux, Y, X, stats, Sigma, noise, hyper):
        mux, muy, A, Syy, _ = rigid_moments(X, Y, stats)
        B = jnp.linalg.solve(Syy, A.T).T  # A Syy^-1 (Syy symmetric)
        t = mux - B @ muy
        return AffineParams(B=B, t=t)

    def export(self, params, aux, Y, hyper):
        return params

    def apply_new(self, fitted, Z):
        return Z @ fitted.B.T + fitted.t

    def inverse_new(self, fitted, Z, iters: int = 20):
        Y = jnp.linalg.solve(fitted.B, (Z - fitted.t).T).T
        return Y, jnp.linalg.norm(self.apply_new(fitted, Y) - Z, axis=1)

    def parameters(self, fitted, frame):
        """B, t in the original frames: T(y) = B y + t maps Y's frame to X's frame."""
        ratio = frame.x_scale / frame.y_scale
        B = fitted.B * ratio[..., None, None]
        t = (frame.x_scale[..., None] * fitted.t + frame.x_mean
             - jnp.einsum("...ij,...j->...i", B, frame.y_mean))
        return {"B": B, "t": t}
