"""Noise models: isotropic (sigma^2 I), diagonal and full (anisotropic) covariance Sigma.

Each model supplies an initial Sigma, the closed-form M-Cov update with an
eigenvalue floor and the eigen-decomposition the non-rigid M-W step uses to decouple
its Sylvester equation.  Sigma is always stored as a full (d, d) matrix so that every
model has the same pytree shape; the models differ only in their update rule.

A model is a frozen (hashable) dataclass: it is a static option of the jitted engine.  Required
methods are abstract (a subclass without one cannot be built): ``update`` (the closed-form
M-Cov step with the floor), ``n_params`` (for the BIC of ``select="bic"``), ``eig``, and
``basis`` / ``to_params`` (the family's coordinates, for the per-point-covariance step
:meth:`NoiseModel.update_percov`).  The ``"isotropic"`` start's warm-up is not a noise model:
the engine holds the warm-up's model beside the main one (``EMProblem.warm_noise``).
New models are added to :data:`NOISE_MODELS`.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import jax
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


#: inner iterations of the noise M-step with per-point covariances (:meth:`NoiseModel.update_percov`)
N_INNER_PERCOV = 4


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
class NoiseModel(abc.ABC):
    """Base class of the noise models (see the module doc for what a subclass implements)."""

    name: str = "base"
    #: True when every principal axis has the same variance (one shift in the M-W step)
    shared_shift: bool = False

    def init(self, X, Y, x_weights, y_weights) -> tuple[Float[Array, "d d"], Float[Array, ""]]:
        """Initial Sigma_0 = sigma_0^2 I (the isotropic start is the better default)."""
        s2 = initial_sigma2(X, Y, x_weights, y_weights)
        d = X.shape[1]
        return s2 * jnp.eye(d, dtype=X.dtype), s2

    @abc.abstractmethod
    def update(self, S: Float[Array, "d d"], Np: Float[Array, ""], floor) -> Float[Array, "d d"]:
        ...

    @abc.abstractmethod
    def n_params(self, d: int) -> int:
        """Number of free parameters of Sigma (for model selection)."""
        ...

    @abc.abstractmethod
    def eig(self, Sigma: Float[Array, "d d"]) -> tuple[Float[Array, " d"], Float[Array, "d d"]]:
        """Sigma = U diag(lam) U^T."""
        ...

    # --- per-point covariances (register(x_cov=...)) -----------------------------------------
    @abc.abstractmethod
    def basis(self, d: int, dtype):
        """(K, d, d) symmetric matrices B_k with Sigma = sum_k p_k B_k over this family."""
        ...

    @abc.abstractmethod
    def to_params(self, Sigma):
        """The coordinates p of Sigma in :meth:`basis` (Sigma in the family)."""
        ...

    def from_params(self, p, d):
        return jnp.einsum("k,kij->ij", p, self.basis(d, p.dtype))

    def update_percov(self, Sigma, Sn, Pt1, C, Np, floor, n_inner: int = N_INNER_PERCOV):
        """Noise M-step with known per-point covariances C_n: decrease (to its minimum, in
        practice) f(Sigma) = 1/2 sum_n [tr((Sigma + C_n)^-1 S_n) + Pt1_n log|Sigma + C_n|] over
        this family, Sigma >= floor; there is no closed form.

        ``n_inner`` iterations, each the best (by f, evaluated exactly) of these candidates:

        * the errors-in-variables EM step: with a latent noise-free point s_n = t_m + e_n,
          e_n ~ N(0, Sigma), x_n = s_n + u_n, u_n ~ N(0, C_n), EM for f alone is
          Sigma' = M-step of S^ = sum_n [Sigma A_n S_n A_n Sigma + Pt1_n (Sigma - Sigma A_n Sigma)]
          (the family's closed form with the floor, :meth:`update`): never increases f, but its
          rate is slow where C_n dominates Sigma;
        * the same step over-relaxed (2x, 4x: Sigma + k (Sigma' - Sigma), projected);
        * a Newton step in the family's parameters (Hessian made positive definite by absolute
          eigenvalues; full and half step, projected), quadratically convergent near the minimum.

        So f never increases (the EM candidate alone guarantees it, up to rounding) and each
        iteration is at least an EM step.  With every C_n = 0 the EM step is the closed form
        S / Np in one iteration.  Derivatives follow the chosen candidates (at a fixed point of
        the registration any of them has the fixed point, so the implicit derivative is right).
        """
        from .percov import inv_logdet_small, percov_objective

        dt = Sigma.dtype
        d = Sigma.shape[0]
        Bs = self.basis(d, dt)  # (K, d, d): Sigma = sum_k p_k B_k
        f = lambda S: percov_objective(S, Sn, Pt1, C)  # noqa: E731
        proj = lambda S: self.update(Np * (0.5 * (S + S.T)), Np, floor)  # noqa: E731

        def step(_, S):
            An, _ = inv_logdet_small(S[None] + C)
            SA = jnp.einsum("ij,njk->nik", S, An)
            Shat = (jnp.einsum("nij,njk,nlk->il", SA, Sn, SA)
                    + jnp.einsum("n,nij->ij", Pt1, S[None] - jnp.einsum("nij,jk->nik", SA, S)))
            S1 = self.update(0.5 * (Shat + Shat.T), Np, floor)
            D = S1 - S
            # gradient and Hessian of f in the family's parameters, in closed form: with
            # Q_n = A_n S_n A_n, df = 1/2 sum_n tr(dSigma (Pt1_n A_n - Q_n)) and
            # d2f = 1/2 sum_n [2 tr(dS A dS Q) - Pt1 tr(dS A dS A)]
            Q = jnp.einsum("nab,nbc,ncd->nad", An, Sn, An)
            g = 0.5 * jnp.einsum("kij,nji->k", Bs, Pt1[:, None, None] * An - Q)
            ABQ = jnp.einsum("nab,lbc,ncd->nlad", An, Bs, Q)
            ABA = jnp.einsum("nab,lbc,ncd->nlad", An, Bs, An)
            T1 = jnp.einsum("kda,nlad->kl", Bs, ABQ)
            T2 = jnp.einsum("n,kda,nlad->kl", Pt1, Bs, ABA)
            H = 0.5 * (T1 + T1.T - T2)
            h, V = jnp.linalg.eigh(0.5 * (H + H.T))
            ha = jnp.abs(h)
            ha = jnp.maximum(ha, 1e-12 * jnp.max(ha) + jnp.finfo(dt).tiny)
            delta = jnp.einsum("k,kij->ij", -V @ ((V.T @ g) / ha), Bs)
            cands = [proj(S + delta), proj(S + 0.5 * delta), S1, proj(S + 2.0 * D),
                     proj(S + 4.0 * D)]
            vals = jnp.stack([f(c) for c in cands])
            vals = jnp.where(jnp.isfinite(vals), vals, jnp.inf)
            return jnp.stack(cands)[jnp.argmin(vals)]

        return jax.lax.fori_loop(0, n_inner, step, Sigma)


@dataclass(frozen=True)
class Isotropic(NoiseModel):
    """Sigma = sigma^2 I: CPD's noise model. sigma^2 = tr(S) / (d N_P)."""

    name: str = "isotropic"
    shared_shift: bool = True

    def n_params(self, d):
        return 1

    def update(self, S, Np, floor):
        d = S.shape[0]
        s2 = jnp.maximum(jnp.trace(S) / (d * Np), floor)
        return s2 * jnp.eye(d, dtype=S.dtype)

    def eig(self, Sigma):
        d = Sigma.shape[0]
        return jnp.full((d,), Sigma[0, 0]), jnp.eye(d, dtype=Sigma.dtype)

    def basis(self, d, dtype):
        return jnp.eye(d, dtype=dtype)[None]

    def to_params(self, Sigma):
        return jnp.trace(Sigma)[None] / Sigma.shape[0]


@dataclass(frozen=True)
class Diagonal(NoiseModel):
    """Axis-aligned anisotropic noise: Sigma = diag(S) / N_P."""

    name: str = "diagonal"

    def n_params(self, d):
        return d

    def update(self, S, Np, floor):
        return jnp.diag(jnp.maximum(jnp.diag(S) / Np, floor))

    def eig(self, Sigma):
        d = Sigma.shape[0]
        return jnp.diag(Sigma), jnp.eye(d, dtype=Sigma.dtype)

    def basis(self, d, dtype):
        return jnp.stack([jnp.zeros((d, d), dtype).at[i, i].set(1.0) for i in range(d)])

    def to_params(self, Sigma):
        return jnp.diag(Sigma)


@dataclass(frozen=True)
class Anisotropic(NoiseModel):
    """Full covariance: Sigma = S / N_P, eigenvalues clipped at the floor.

    For a fixed floor f the clipped matrix is the exact minimiser of Q over {Sigma >= f I}
    (the problem is spectral in the eigenbasis of S), so EM stays monotone.
    """

    name: str = "anisotropic"

    def n_params(self, d):
        return d * (d + 1) // 2

    def update(self, S, Np, floor):
        C = S / Np
        C = 0.5 * (C + C.T)
        lam, U = jnp.linalg.eigh(C)
        lam = jnp.maximum(lam, floor)
        Sig = (U * lam[None, :]) @ U.T
        return 0.5 * (Sig + Sig.T)

    def eig(self, Sigma):
        lam, U = eigh_split(0.5 * (Sigma + Sigma.T))
        return lam, U

    def basis(self, d, dtype):
        from .percov import vech_pairs
        return jnp.stack([jnp.zeros((d, d), dtype).at[i, j].set(1.0).at[j, i].set(1.0)
                          for i, j in vech_pairs(d)])

    def to_params(self, Sigma):
        from .percov import vech_pairs
        return jnp.stack([Sigma[i, j] for i, j in vech_pairs(Sigma.shape[0])])


@jax.custom_jvp
def eigh_split(A):
    """``jnp.linalg.eigh`` whose derivative is finite at repeated eigenvalues.

    The eigenvector derivative has terms (u_i^T dA u_j) / (lam_j - lam_i); where lam_i = lam_j
    exactly (e.g. the isotropic start Sigma_0 = sigma_0^2 I) ``eigh``'s own rule gives 0 * inf = NaN.
    Here those pairs get 0, which is exact for every quantity invariant to the choice of basis
    inside the repeated eigenspace when dA does not split it (an isotropic dA) -- what the M-W step
    sees when differentiated through the first EM iteration.  Used only for the M-W step's
    eigenbasis (``Anisotropic.eig``); the derivative elsewhere is eigh's own.
    """
    lam, U = jnp.linalg.eigh(A)
    return lam, U


@eigh_split.defjvp
def _eigh_split_jvp(primals, tangents):
    (A,), (dA,) = primals, tangents
    lam, U = jnp.linalg.eigh(A)
    dA = 0.5 * (dA + dA.T)
    Ad = U.T @ dA @ U
    gap = lam[None, :] - lam[:, None]
    tiny = 64 * jnp.finfo(A.dtype).eps * jnp.max(jnp.abs(lam))
    F = jnp.where(jnp.abs(gap) > tiny, 1.0 / jnp.where(jnp.abs(gap) > tiny, gap, 1.0), 0.0)
    return (lam, U), (jnp.diag(Ad), U @ (F * Ad))


NOISE_MODELS = {
    "isotropic": Isotropic(),
    "diagonal": Diagonal(),
    "anisotropic": Anisotropic(),
}
