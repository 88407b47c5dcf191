"""Motion coherence along a surface or a graph: the heat (diffusion) kernel of the model's mesh.

CPD's Gaussian kernel couples model points by their straight-line distance, so parts that are
close in space but far apart along the surface (fingers that nearly touch, lips, folded
tissue) are forced to move together.  :class:`GeodesicKernel` replaces it by the heat kernel of
the model set's own connectivity -- its triangle mesh (``faces=``) or a k-nearest-neighbour
graph (``neighbors=``):

    H = exp(-t L),   t = beta^2 / 2,   G_ij = H_ij / sqrt(H_ii H_jj),

with L the Laplace-Beltrami operator discretised on the mesh (cotangent weights, lumped
triangle areas as the mass) or on the graph (weights 2 m / (k l_ij^2) for edge length l_ij,
m the intrinsic dimension ``dim``, k the neighbours: the scale at which the graph Laplacian of
|y - y_i|^2 at y_i is -2 m, as the continuous operator's).  For small t the heat kernel of a
surface is (4 pi t)^-1 exp(-d_g^2 / (4 t)) to leading order, d_g the geodesic distance, so G is
the Gaussian of the *geodesic* distance with the same beta (a length in the normalised frame,
as for the Gaussian kernel); on a flat sheet it is the Gaussian kernel itself, up to the
discretisation (O(h^2 / beta^2) for edge length h) and the sheet's boundary.  Unlike the
Gaussian of geodesic distances, which is not positive semi-definite on most surfaces, the
heat kernel is PSD by construction, and its low-rank form is the smoothest eigenvectors of L
(the mesh's own "Fourier" basis).

Cost: one dense symmetric eigendecomposition of the M x M operator per registration (O(M^3);
a few seconds at M = 3000 on 2 cores), then the non-rigid M-step's usual cost at rank K.
"""

from __future__ import annotations

import numbers

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Int

from .linalg import sym_eigh

__all__ = ["GeodesicKernel", "mesh_operator", "graph_operator", "heat_kernel",
           "MAX_POINTS"]

#: the largest model set the geodesic kernel accepts (a dense M x M eigendecomposition)
MAX_POINTS = 6000


class GeodesicKernel(eqx.Module):
    """``register(X, Y, kernel=GeodesicKernel(faces=F))``: the non-rigid field's kernel follows
    the model's surface (its triangle faces F, (n_faces, 3) indices into Y) or, with
    ``neighbors=k``, a k-nearest-neighbour graph of Y (``dim``: the points' intrinsic
    dimension, 2 for samples of a surface or an area, 1 for a curve).  See the module doc for
    what the kernel is exactly."""

    faces: Int[Array, "F 3"] | None
    neighbors: int | None = eqx.field(static=True)
    dim: int = eqx.field(static=True)

    def __init__(self, faces=None, *, neighbors: int | None = None, dim: int = 2):
        if (faces is None) == (neighbors is None):
            raise ValueError("GeodesicKernel: give exactly one of faces= (a triangle mesh of Y) "
                             "and neighbors= (a k-nearest-neighbour graph of Y)")
        if faces is not None:
            F = np.asarray(faces)
            if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] == 0:
                raise ValueError(f"faces: expected an (n_faces, 3) array of vertex indices, got "
                                 f"shape {F.shape}")
            if not np.issubdtype(F.dtype, np.integer):
                if not np.all(np.isfinite(F)) or np.any(F != np.round(F)):
                    raise ValueError("faces: vertex indices must be integers")
            if F.min() < 0:
                raise ValueError(f"faces: vertex indices must be >= 0, got {int(F.min())}")
            faces = jnp.asarray(F.astype(np.int32))
        else:
            if isinstance(neighbors, bool) or not isinstance(neighbors, numbers.Integral) or \
                    neighbors < 2:
                raise ValueError(f"neighbors: must be an integer >= 2, got {neighbors!r}")
            neighbors = int(neighbors)
        if isinstance(dim, bool) or not isinstance(dim, numbers.Integral) or dim < 1:
            raise ValueError(f"dim: must be a positive integer, got {dim!r}")
        self.faces = faces
        self.neighbors = neighbors
        self.dim = int(dim)

    def check(self, M: int):
        """Validate against a model set of M points (``register`` calls it)."""
        if M > MAX_POINTS:
            raise ValueError(f"kernel: the geodesic kernel takes at most {MAX_POINTS} model "
                             f"points (a dense M x M eigendecomposition), got {M}; register a "
                             f"subsample of the mesh")
        if self.faces is not None:
            top = int(np.asarray(self.faces).max())
            if top >= M:
                raise ValueError(f"faces: index {top} out of range for {M} model points")
        elif self.neighbors >= M:
            raise ValueError(f"neighbors: must be < the {M} model points, got {self.neighbors}")


def mesh_operator(Y, faces, valid):
    """(stiffness C (M, M), mass a (M,)) of the cotangent Laplacian of a triangle mesh: L v =
    lambda a v discretises -Delta v = lambda v.  Degenerate triangles contribute nothing; a
    vertex in no triangle (or padding) gets mass 1 and no edges (its own constant mode)."""
    M = Y.shape[0]
    dt = Y.dtype
    P = Y[faces]  # (F, 3, d)
    C = jnp.zeros((M, M), dt)
    area = jnp.zeros((M,), dt)
    tiny = jnp.finfo(dt).tiny
    for k in range(3):  # the angle at vertex k, opposite edge (i, j)
        i, j = (k + 1) % 3, (k + 2) % 3
        u = P[:, i] - P[:, k]
        v = P[:, j] - P[:, k]
        dot = jnp.sum(u * v, axis=1)
        cr = jnp.sqrt(jnp.maximum(jnp.sum(u * u, 1) * jnp.sum(v * v, 1) - dot * dot, 0.0))
        cot = jnp.where(cr > tiny, dot / jnp.where(cr > tiny, cr, 1.0), 0.0)
        w = 0.5 * cot
        fi, fj = faces[:, i], faces[:, j]
        C = C.at[fi, fj].add(-w).at[fj, fi].add(-w)
        area = area.at[faces[:, k]].add(cr / 6.0)  # a third of the triangle's area |u x v| / 2
    C = C - jnp.diag(jnp.diag(C))
    C = C - jnp.diag(jnp.sum(C, axis=1))  # rows sum to 0: C = D - W
    keep = valid & (area > 0)
    C = jnp.where(keep[:, None] & keep[None, :], C, 0.0)
    return C, jnp.where(keep, area, 1.0)


def graph_operator(Y, k: int, dim: int, valid):
    """(C, mass 1) of the k-nearest-neighbour graph Laplacian with weights 2 m / (k l^2),
    symmetrised (an edge in either direction counts); padding has no edges."""
    M = Y.shape[0]
    dt = Y.dtype
    D2 = jnp.sum((Y[:, None, :] - Y[None, :, :]) ** 2, -1)
    big = jnp.asarray(jnp.finfo(dt).max / 4, dt)
    D2m = jnp.where(valid[:, None] & valid[None, :], D2, big)
    D2m = D2m + jnp.diag(jnp.full((M,), big, dt))
    _, idx = jax.lax.top_k(-jax.lax.stop_gradient(D2m), k)
    A = jnp.zeros((M, M), bool).at[jnp.arange(M)[:, None], idx].set(True)
    A = (A | A.T) & valid[:, None] & valid[None, :]
    A = A & ~jnp.eye(M, dtype=bool)
    floor = jnp.finfo(dt).tiny ** 0.5
    Wt = jnp.where(A, (2.0 * dim / k) / jnp.maximum(D2, floor), 0.0)
    C = jnp.diag(jnp.sum(Wt, axis=1)) - Wt
    return C, jnp.ones((M,), dt)


def heat_kernel(C, a, beta, valid, rank: int | None):
    """The unit-diagonal heat kernel of (C, a) at t = beta^2 / 2: its factor F (M, M), smoothest
    modes first, with G = F F^T (``rank`` None), or (Q (M, K) orthonormal, lam (K,)) with
    G ~ Q diag(lam) Q^T from the K smoothest modes.  Padding (``valid`` False) is decoupled:
    rows and columns 0."""
    t = 0.5 * beta * beta
    ra = jax.lax.rsqrt(a)
    B = ra[:, None] * C * ra[None, :]
    # padding is isolated (its own zero modes): move those modes to the far end of the spectrum,
    # so that the K smoothest modes are the real points' whether or not the set is padded
    top = jnp.max(jnp.abs(jnp.diag(B))) + 1.0
    B = B + jnp.diag(jnp.where(valid, 0.0, 1e3 * top))
    lam, U = sym_eigh(0.5 * (B + B.T))  # ascending: the smoothest modes first
    lam = jnp.maximum(lam, 0.0)
    Phi = ra[:, None] * U  # a-orthonormal eigenvectors of C v = lambda a v
    K = Phi.shape[1] if rank is None else int(rank)
    F = Phi[:, :K] * jnp.exp(-0.5 * t * lam[:K])[None, :]
    diag = jnp.sum(F * F, axis=1)
    vf = valid.astype(C.dtype)
    s = jnp.where(valid & (diag > 0), jax.lax.rsqrt(jnp.where(diag > 0, diag, 1.0)), 0.0)
    F = F * (s * vf)[:, None]
    if rank is None:
        return F
    Qf, R = jnp.linalg.qr(F, mode="reduced")
    ev, V = sym_eigh(R @ R.T)
    ev, V = ev[::-1], V[:, ::-1]
    return Qf @ V, jnp.maximum(ev, 0.0)
