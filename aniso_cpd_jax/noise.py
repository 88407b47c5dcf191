"""Noise models: isotropic (sigma^2 I), diagonal and full (anisotropic) covariance Sigma.

Each model supplies an initial Sigma, the closed-form M-Cov update (DESIGN §4) with an
eigenvalue floor (DESIGN §6) and the eigen-decomposition the non-rigid M-W step uses to decouple
its Sylvester equation (DESIGN §5).  Sigma is always stored as a full (d, d) matrix so that every
model has the same pytree shape; the models differ only in their update rule.

A model is a frozen (hashable) dataclass: it is a static option of the jitted engine.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = [
    "NoiseModel",
    "Isotropic",
    "Diagonal",
    "Anisotropic",
    "NOISE_MODELS",
    "initial_sigma2",
    "relative_floor",
]


def relative_floor(dtype) -> float:
    """Eigenvalue floor of Sigma relative to the initial sigma_0^2 (fixed per registration).

    float64: 1e-10 (a condition number cap of ~1e10 against the starting scale); float32: 1e-6,
    because squared distances carry a rounding error of ~eps * |x|^2 on centred unit-scale data.
    """
    return 1e-10 if jnp.dtype(dtype) == jnp.float64 else 1e-6


def initial_sigma2(X, Y, x_weights, y_weights):
    """CPD's sigma_0^2 = sum_mn |x_n - y_m|^2 / (d M N), computed about a common centre."""
    d = X.shape[1]
    Neff = jnp.sum(x_weights)
    Meff = jnp.sum(y_weights)
    c = jnp.sum(X * x_weights[:, None], axis=0) / Neff
    Xc = X - c
    Yc = Y - c
    sx = jnp.sum(x_weights * jnp.sum(Xc * Xc, axis=1))
    sy = jnp.sum(y_weights * jnp.sum(Yc * Yc, axis=1))
    mx = jnp.sum(Xc * x_weights[:, None], axis=0)
    my = jnp.sum(Yc * y_weights[:, None], axis=0)
    total = Meff * sx + Neff * sy - 2.0 * jnp.dot(mx, my)
    return total / (d * Meff * Neff)


@dataclass(frozen=True)
class NoiseModel:
    """Base class.  Subclasses implement :meth:`update` and :meth:`eig`."""

    name: str = "base"
    #: True when every principal axis has the same variance (one shift in the M-W step)
    shared_shift: bool = False

    def init(self, X, Y, x_weights, y_weights) -> tuple[Float[Array, "d d"], Float[Array, ""]]:
        """Initial Sigma_0 = sigma_0^2 I (DESIGN §6: the isotropic start is the better default)."""
        s2 = initial_sigma2(X, Y, x_weights, y_weights)
        d = X.shape[1]
        return s2 * jnp.eye(d, dtype=X.dtype), s2

    def update(self, S: Float[Array, "d d"], Np: Float[Array, ""], floor) -> Float[Array, "d d"]:
        raise NotImplementedError

    def eig(self, Sigma: Float[Array, "d d"]) -> tuple[Float[Array, " d"], Float[Array, "d d"]]:
        """Sigma = U diag(lam) U^T."""
        raise NotImplementedError


@dataclass(frozen=True)
class Isotropic(NoiseModel):
    """Sigma = sigma^2 I: CPD's noise model. sigma^2 = tr(S) / (d N_P)."""

    name: str = "isotropic"
    shared_shift: bool = True

    def update(self, S, Np, floor):
        d = S.shape[0]
        s2 = jnp.maximum(jnp.trace(S) / (d * Np), floor)
        return s2 * jnp.eye(d, dtype=S.dtype)

    def eig(self, Sigma):
        d = Sigma.shape[0]
        return jnp.full((d,), Sigma[0, 0]), jnp.eye(d, dtype=Sigma.dtype)


@dataclass(frozen=True)
class Diagonal(NoiseModel):
    """Axis-aligned anisotropic noise: Sigma = diag(S) / N_P."""

    name: str = "diagonal"

    def update(self, S, Np, floor):
        return jnp.diag(jnp.maximum(jnp.diag(S) / Np, floor))

    def eig(self, Sigma):
        d = Sigma.shape[0]
        return jnp.diag(Sigma), jnp.eye(d, dtype=Sigma.dtype)


@dataclass(frozen=True)
class Anisotropic(NoiseModel):
    """Full covariance: Sigma = S / N_P, eigenvalues clipped at the floor.

    For a fixed floor f the clipped matrix is the exact minimiser of Q over {Sigma >= f I}
    (the problem is spectral in the eigenbasis of S), so EM stays monotone.
    """

    name: str = "anisotropic"

    def update(self, S, Np, floor):
        C = S / Np
        C = 0.5 * (C + C.T)
        lam, U = jnp.linalg.eigh(C)
        lam = jnp.maximum(lam, floor)
        Sig = (U * lam[None, :]) @ U.T
        return 0.5 * (Sig + Sig.T)

    def eig(self, Sigma):
        lam, U = jnp.linalg.eigh(0.5 * (Sigma + Sigma.T))
        return lam, U


NOISE_MODELS = {
    "isotropic": Isotropic(),
    "diagonal": Diagonal(),
    "anisotropic": Anisotropic(),
}
