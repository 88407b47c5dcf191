"""Motion coherence along a surface or a graph: geodesic kernels of the model's mesh or graph.

CPD's Gaussian kernel couples model points by their straight-line distance, so parts that are
close in space but far apart along the surface (fingers that nearly touch, lips, folded
tissue) are forced to move together.  :class:`GeodesicKernel` builds the kernel from the model
set's own connectivity instead -- its triangle mesh (``faces=``) or a k-nearest-neighbour graph
(``neighbors=``) -- in one of two ways (``method=``):

``"distance"`` (default): the Gaussian of the geodesic distance, G_ij = exp(-d_ij^2 /
(2 beta^2)), with d_ij the shortest path between the points over the graph's edges widened to
each vertex's 2-ring (straight segments to the vertices within two edges, which cuts the
zig-zag excess of paths along edges: on a flat regular grid at most 8 % for a mesh and 3 % for
an 8-neighbour graph, against 41 % and 8 % along the edges alone), by Floyd-Warshall.  The
Gaussian of geodesic distances is not positive semi-definite on most surfaces, so G is
projected onto the PSD cone (its negative eigenvalues set to 0) and rescaled to a unit
diagonal.  Same beta as the Gaussian kernel: a length in the normalised frame, now measured
along the shape.

``"heat"``: the heat (diffusion) kernel H = exp(-t L), t = beta^2 / 2, rescaled to a unit
diagonal, G_ij = H_ij / sqrt(H_ii H_jj), with L the Laplace-Beltrami operator discretised on
the mesh (cotangent weights, lumped triangle areas as the mass) or on the graph (weights
2 m / (k l_ij^2) for edge length l_ij, m the intrinsic dimension ``dim``, k the neighbours: the
scale at which the graph Laplacian of |y - y_i|^2 at y_i is -2 m, as the continuous operator's).
For small t a surface's heat kernel is (4 pi t)^-1 exp(-d_g^2 / (4 t)) to leading order, so G is
the Gaussian of the geodesic distance, PSD by construction and closer to it on a flat sheet
than the graph distances.  But once sqrt(2 t) = beta is comparable to the shape's own geodesic
size, diffusion saturates (H tends to a constant), and G becomes far more rigid than the
geodesic Gaussian: with the default beta = 2 it fails on articulated shapes where the
distance kernel succeeds (docs: the benchmarks page).

Both are symmetric PSD and unit-diagonal; padding (weight-0 points) is decoupled.  Low rank:
the K leading modes (``low_rank=K``).  Cost: one M x M eigendecomposition per registration
(O(M^3)), and for ``"distance"`` Floyd-Warshall's M^3 min-plus updates; then the non-rigid
M-step's usual cost at rank K.  The kernel is held fixed under differentiation (no gradient
with respect to Y or beta through it).
"""

from __future__ import annotations

import numbers

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Int

from .kernels import factor_eig
from .linalg import sym_eigh

__all__ = ["GeodesicKernel", "mesh_operator", "graph_operator", "heat_kernel",
           "graph_distances", "distance_kernel", "METHODS", "MAX_POINTS"]

#: how the kernel is built from the mesh or graph (``GeodesicKernel(method=...)``)
METHODS = ("distance", "heat")

#: the largest model set the geodesic kernel accepts (a dense M x M eigendecomposition)
MAX_POINTS = 4000


class GeodesicKernel(eqx.Module):
    """``register(X, Y, kernel=GeodesicKernel(faces=F))``: the non-rigid field's kernel follows
    the model's surface (its triangle faces F, (n_faces, 3) indices into Y) or, with
    ``neighbors=k``, a k-nearest-neighbour graph of Y.  ``method``: ``"distance"`` (default,
    the Gaussian of geodesic distances made PSD) or ``"heat"`` (the heat kernel; ``dim``, the
    points' intrinsic dimension, 2 for a surface or an area, 1 for a curve, scales a graph's
    Laplacian).  See the module doc for what each is exactly.  Choose ``neighbors`` so that the
    graph does not bridge the gaps it should keep (edges reach the k-th nearest point)."""

    faces: Int[Array, "F 3"] | None
    neighbors: int | None = eqx.field(static=True)
    dim: int = eqx.field(static=True)
    method: str = eqx.field(static=True)

    def __init__(self, faces=None, *, neighbors: int | None = None, dim: int = 2,
                 method: str = "distance"):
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
        if method not in METHODS:
            raise ValueError(f"method: must be one of {METHODS}, got {method!r}")
        self.faces = faces
        self.neighbors = neighbors
        self.dim = int(dim)
        self.method = method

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
    """(stiffness C (M, M), mass a (M,), adjacency (M, M) bool) of the cotangent Laplacian of a
    triangle mesh: L v = lambda a v discretises -Delta v = lambda v.  Degenerate triangles
    contribute nothing; a vertex in no triangle (or padding) gets mass 1 and no edges (its own
    constant mode)."""
    M = Y.shape[0]
    dt = Y.dtype
    P = Y[faces]  # (F, 3, d)
    C = jnp.zeros((M, M), dt)
    adj = jnp.zeros((M, M), bool)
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
        adj = adj.at[fi, fj].set(True).at[fj, fi].set(True)
        area = area.at[faces[:, k]].add(cr / 6.0)  # a third of the triangle's area |u x v| / 2
    C = C - jnp.diag(jnp.sum(C, axis=1))  # rows sum to 0: C = D - W
    keep = valid & (area > 0)
    both = keep[:, None] & keep[None, :]
    C = jnp.where(both, C, 0.0)
    return C, jnp.where(keep, area, 1.0), adj & both & ~jnp.eye(M, dtype=bool)


def graph_operator(Y, k: int, dim: int, valid):
    """(C, mass 1, adjacency) of the k-nearest-neighbour graph Laplacian with weights
    2 m / (k l^2), symmetrised (an edge in either direction counts); padding has no edges."""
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
    return C, jnp.ones((M,), dt), A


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
    return factor_eig(F, K)


def graph_distances(Y, adj, rings: int = 2):
    """All-pairs shortest-path lengths over the edges ``adj`` widened to each vertex's
    ``rings``-ring (vertices within that many edges, joined by straight segments), by
    Floyd-Warshall (M rounds of an M x M min-plus update, O(M^3)); inf between components.
    The wider rings cut the zig-zag excess of paths along edges (on a regular grid
    triangulation edge paths are up to sqrt 2 times the straight distance) without adding
    shortcuts between parts the graph does not connect."""
    M = Y.shape[0]
    reach = adj
    a32 = adj.astype(jnp.float32)
    for _ in range(rings - 1):
        reach = reach | ((reach.astype(jnp.float32) @ a32) > 0)
    adj = reach & ~jnp.eye(M, dtype=bool)
    L = jnp.sqrt(jnp.maximum(jnp.sum((Y[:, None, :] - Y[None, :, :]) ** 2, -1), 0.0))
    D = jnp.where(adj, L, jnp.inf)
    D = jnp.where(jnp.eye(M, dtype=bool), 0.0, D)

    def body(k, D):
        return jnp.minimum(D, D[:, k, None] + D[None, k, :])

    return jax.lax.fori_loop(0, M, body, D)


def distance_kernel(D, beta, valid, rank: int | None):
    """The Gaussian of the graph distances D, exp(-D^2 / (2 beta^2)), made positive
    semi-definite (negative eigenvalues set to 0) and unit-diagonal again: its factor F (M, M),
    leading modes first (``rank`` None), or (Q, lam) of its K leading modes."""
    vf = valid & valid[:, None]
    G = jnp.where(vf & jnp.isfinite(D), jnp.exp(-0.5 * (D / beta) ** 2), 0.0)
    G = jnp.where(jnp.eye(G.shape[0], dtype=bool), valid.astype(G.dtype), G)
    lam, U = sym_eigh(0.5 * (G + G.T))
    lam, U = lam[::-1], U[:, ::-1]  # descending
    F = U * jnp.sqrt(jnp.maximum(lam, 0.0))[None, :]
    diag = jnp.sum(F * F, axis=1)
    s = jnp.where(valid & (diag > 0), jax.lax.rsqrt(jnp.where(diag > 0, diag, 1.0)), 0.0)
    F = F * s[:, None]
    if rank is None:
        return F
    return factor_eig(F[:, :int(rank)], int(rank))
