"""Affine transform: T = B Y + t (row m of T is B y_m + t).

M-step at fixed posteriors: with mu_x, mu_y, A = sum_mn p_mn (x_n - mu_x)(y_m - mu_y)^T and
Syy = sum_m P1_m (y_m - mu_y)(y_m - mu_y)^T (centred, see ``rigid_moments``),

    grad_B Q = Omega (B Syy - A) = 0,   grad_t Q = Omega (Np (B mu_y + t - mu_x)) = 0,

so for every SPD Sigma the minimiser is B = A Syy^-1, t = mu_x - B mu_y: Sigma drops out of the
(B, t) update (it still matters through the E-step and its own update).  With isotropic noise this
is CPD's affine step (pycpd's AffineRegistration, B_pycpd = B^T).

With per-point metrics (``stats.PA`` / ``stats.PAX``: known per-point covariances) the step solves
sum_m PA_m [B, t'] y~_m y~_m^T = sum_m PAX_m y~_m^T exactly (:func:`_metric_solve`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..landmarks import fold_landmarks
from .base import TransformModel
from .rigid import _precision, _sym, _trace_mean, rigid_moments

__all__ = ["Affine", "AffineParams"]


class AffineParams(NamedTuple):
    B: jax.Array  # (d, d)
    t: jax.Array  # (d,)


def _landmark_solve(Y, Np, Om, lm, mux, muy, A, Syy):
    """(B, t') minimising the surrogate plus the landmark term (centred coordinates,
    t' = t - mu_x + B mu_y).  With theta = [B, t'] (d x (d+1)) and y~ = [y; 1], the stationarity
    conditions are the linear system Omega theta S_D + theta S_L = Omega A_D + A_L, with
    S_D = blockdiag(Syy, Np), A_D = [A, 0] and the landmarks' S_L = sum_k w_k y~_k y~_k^T,
    A_L = sum_k w_k x_k y~_k^T; solved exactly in Kronecker form,
    (S_D (x) Omega + S_L (x) I) vec(theta) = vec(Omega A_D + A_L), a d(d+1)-square system.
    The landmark metric (I / alpha) differs from the data's (Omega), so Sigma no longer drops
    out as it does without landmarks."""
    d = Y.shape[1]
    dt = Y.dtype
    w = lm.w
    yt = jnp.concatenate([Y[lm.idx] - muy, jnp.ones((w.shape[0], 1), dt)], axis=1)
    xL = lm.x - mux
    SL = (w[:, None] * yt).T @ yt
    AL = (w[:, None] * xL).T @ yt
    SD = jnp.zeros((d + 1, d + 1), dt).at[:d, :d].set(Syy).at[d, d].set(Np)
    AD = jnp.concatenate([A, jnp.zeros((d, 1), dt)], axis=1)
    K = jnp.kron(SD, Om) + jnp.kron(SL, jnp.eye(d, dtype=dt))
    rhs = (Om @ AD + AL).T.reshape(-1)  # column-major vec
    theta = jnp.linalg.solve(0.5 * (K + K.T), rhs).reshape(d + 1, d).T
    return theta[:, :d], theta[:, d]


def _metric_solve(PA, PAX, Y):
    """(B, t) minimising 1/2 sum_m t_m^T PA_m t_m - t_m^T PAX_m, t_m = B y_m + t (per-point
    metrics PA_m).  With y~_m = [y_m - c; 1] (c: the tr(PA_m)-weighted mean of Y, for
    conditioning) and theta = [B, B c + t] (d x (d+1)), stationarity is
    sum_m PA_m theta y~_m y~_m^T = sum_m PAX_m y~_m^T, i.e. in row-major vec
    (sum_m PA_m (x) y~_m y~_m^T) vec(theta) = vec(sum_m PAX_m y~_m^T): a d(d+1)-square SPD
    system, solved exactly."""
    M, d = Y.shape
    PA = _sym(PA)
    c = _trace_mean(PA, Y)
    Yt = jnp.concatenate([Y - c, jnp.ones((M, 1), Y.dtype)], axis=1)
    n = d * (d + 1)
    K = jnp.einsum("mij,mk,ml->ikjl", PA, Yt, Yt).reshape(n, n)
    rhs = (PAX.T @ Yt).reshape(-1)
    theta = jnp.linalg.solve(_sym(K), rhs).reshape(d, d + 1)
    B = theta[:, :d]
    return B, theta[:, d] - B @ c


@dataclass(frozen=True)
class Affine(TransformModel):
    name: str = "affine"

    saved_types = (AffineParams,)

    @classmethod
    def default_starts(cls, noise):
        """The isotropic warm-up alone (one start under isotropic noise): anisotropy from the
        first iteration shrinks an affine or rigid fit's basin of convergence, and a cold start
        beside it changed no result in the starts study (docs/benchmarks.md) at twice the cost."""
        return ("cold",) if noise == "isotropic" else ("isotropic",)

    def init(self, Y, aux):
        d = Y.shape[1]
        return AffineParams(B=jnp.eye(d, dtype=Y.dtype), t=jnp.zeros((d,), Y.dtype))

    def apply(self, params, aux, Y):
        return Y @ params.B.T + params.t

    def penalty(self, params, aux, hyper):
        return jnp.zeros((), params.B.dtype)

    def update(self, params, aux, Y, X, stats, Sigma, noise, hyper):
        if stats.PA is not None:  # per-point metrics (per-point covariances): Sigma is in PA
            PA, PAX = fold_landmarks(stats.PA, stats.PAX, hyper.get("lm"))
            return AffineParams(*_metric_solve(PA, PAX, Y))
        mux, muy, A, Syy, _ = rigid_moments(X, Y, stats)
        lm = hyper.get("lm")
        if lm is not None:
            B, tp = _landmark_solve(Y, stats.Np, _precision(Sigma), lm, mux, muy, A, Syy)
            return AffineParams(B=B, t=mux - B @ muy + tp)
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
