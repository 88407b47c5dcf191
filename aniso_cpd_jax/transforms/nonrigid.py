"""Non-rigid (Gaussian-kernel displacement field) transform: T = Y + G W (DESIGN §5).

The M-W step solves the Sylvester equation diag(P1) G W + lam W Sigma = PX - diag(P1) Y by
rotating into Sigma's eigenbasis (Sigma = U Lam U^T): column j of W' = W U solves the CPD-like
system (diag(P1) G + lam Lam_jj I) w'_j = b'_j.  It is solved in the symmetric form
(D^1/2 G D^1/2 + s_j I) u_j = D^-1/2 b'_j, w'_j = D^1/2 u_j, which is SPD with eigenvalues >= s_j
(Cholesky-safe) and never forms D^-1.  With an isotropic Sigma all shifts are equal and one
factorisation serves all d columns (CPD itself).

Low rank (``low_rank=K``): G ~ Q_K Lam_K Q_K^T, used consistently in T, in the penalty and in the
solve, which is then the Woodbury identity in a symmetric, well-conditioned form
w_j = (1/s_j) [b_j - D Q L^1/2 (s_j I + L^1/2 Q^T D Q L^1/2)^-1 L^1/2 Q^T b_j]  (O(M K^2 + d K^3)).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_factor, cho_solve

from ..kernels import gaussian_kernel, low_rank_eig
from .base import TransformModel

__all__ = ["Nonrigid", "NonrigidParams", "NonrigidFitted"]


class NonrigidParams(NamedTuple):
    W: jax.Array  # (M, d) kernel coefficients, normalised frame


class NonrigidFitted(NamedTuple):
    Y: jax.Array  # (M, d) model points the kernel is centred on
    W: jax.Array  # (M, d)
    beta: jax.Array
    Q: jax.Array | None  # (M, K) kernel eigenvectors (low rank) or None


@dataclass(frozen=True)
class Nonrigid(TransformModel):
    name: str = "nonrigid"
    low_rank: int | None = None

    # --- constants ---------------------------------------------------------------------------
    def prepare(self, Y, y_weights, hyper):
        G = gaussian_kernel(Y, Y, hyper["beta"])
        # padded (weight-0) model points must not couple to the real ones
        valid = (y_weights > 0).astype(G.dtype)
        G = G * valid[:, None] * valid[None, :]
        if self.low_rank is None:
            return {"G": G}
        Q, lam = low_rank_eig(G, self.low_rank)
        return {"Q": Q, "lam": lam}

    def init(self, Y, aux):
        return NonrigidParams(W=jnp.zeros_like(Y))

    def _GW(self, aux, W):
        if self.low_rank is None:
            return aux["G"] @ W
        return aux["Q"] @ (aux["lam"][:, None] * (aux["Q"].T @ W))

    def apply(self, params, aux, Y):
        return Y + self._GW(aux, params.W)

    def penalty(self, params, aux, hyper):
        return 0.5 * hyper["lam"] * jnp.sum(params.W * self._GW(aux, params.W))

    # --- M-W step ----------------------------------------------------------------------------
    def update(self, params, aux, Y, X, stats, Sigma, noise, hyper):
        P1 = stats.P1
        lamS, U = noise.eig(Sigma)
        shifts = hyper["lam"] * lamS  # (d,)
        B = (stats.PX - P1[:, None] * Y) @ U  # b' = (PX - diag(P1) Y) U
        if self.low_rank is None:
            Wp = self._solve_full(aux["G"], P1, B, shifts, noise.shared_shift)
        else:
            Wp = self._solve_low_rank(aux["Q"], aux["lam"], P1, B, shifts)
        return NonrigidParams(W=Wp @ U.T)

    @staticmethod
    def _solve_full(G, P1, B, shifts, shared):
        M = G.shape[0]
        pos = P1 > 0
        sq = jnp.sqrt(jnp.where(pos, P1, 0.0))
        K = sq[:, None] * G * sq[None, :]
        rhs = jnp.where(pos[:, None], B / jnp.where(pos, sq, 1.0)[:, None], 0.0)
        eye = jnp.eye(M, dtype=G.dtype)
        if shared:
            c = cho_factor(K + shifts[0] * eye, lower=True)
            U = cho_solve(c, rhs)
        else:
            def one(s, r):
                c = cho_factor(K + s * eye, lower=True)
                return cho_solve(c, r)

            U = jax.vmap(one, in_axes=(0, 1), out_axes=1)(shifts, rhs)
        return sq[:, None] * U

    @staticmethod
    def _solve_low_rank(Q, lam, P1, B, shifts):
        K = Q.shape[1]
        rl = jnp.sqrt(lam)
        Qs = Q * rl[None, :]  # Q L^1/2
        C = Qs.T @ (P1[:, None] * Qs)  # L^1/2 Q^T D Q L^1/2, shared by all axes
        eye = jnp.eye(K, dtype=Q.dtype)
        QtB = Qs.T @ B  # (K, d)

        def one(s, qb, b):
            c = cho_factor(C + s * eye, lower=True)
            z = cho_solve(c, qb)
            return (b - P1 * (Qs @ z)) / s

        return jax.vmap(one, in_axes=(0, 1, 1), out_axes=1)(shifts, QtB, B)

    # --- new points --------------------------------------------------------------------------
    def export(self, params, aux, Y, hyper):
        return NonrigidFitted(Y=Y, W=params.W, beta=hyper["beta"], Q=aux.get("Q"))

    def apply_new(self, fitted, Z):
        Gz = gaussian_kernel(Z, fitted.Y, fitted.beta)
        if fitted.Q is None:
            return Z + Gz @ fitted.W
        return Z + (Gz @ fitted.Q) @ (fitted.Q.T @ fitted.W)
