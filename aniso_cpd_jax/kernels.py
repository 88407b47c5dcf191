"""Gaussian (coherence) kernel and its low-rank eigen-approximation."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["gaussian_kernel", "sqdist", "low_rank_eig"]


def sqdist(A: Float[Array, "K d"], B: Float[Array, "L d"]) -> Float[Array, "K L"]:
    """Pairwise squared Euclidean distances, explicit differences (exact, O(K L d) memory)."""
    diff = A[:, None, :] - B[None, :, :]
    return jnp.sum(diff * diff, axis=-1)


def gaussian_kernel(A: Float[Array, "K d"], B: Float[Array, "L d"], beta) -> Float[Array, "K L"]:
    """G_ij = exp(-|a_i - b_j|^2 / (2 beta^2))."""
    return jnp.exp(-sqdist(A, B) / (2.0 * beta * beta))


def low_rank_eig(G: Float[Array, "M M"], K: int) -> tuple[Float[Array, "M K"], Float[Array, " K"]]:
    """Top-K eigenpairs of the symmetric PSD kernel matrix G (dense ``eigh``).

    Returns (Q, lam) with G ~= Q diag(lam) Q^T, lam sorted descending and clipped at 0.
    """
    lam, V = jnp.linalg.eigh(0.5 * (G + G.T))
    lam = lam[::-1][:K]
    V = V[:, ::-1][:, :K]
    return V, jnp.maximum(lam, 0.0)
