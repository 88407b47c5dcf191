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

from .kernels import _over_blocks, factor_eig, idw_average, idw_floor
from .linalg import sym_eigh

__all__ = ["GeodesicKernel", "mesh_operator", "graph_operator", "knn_adjacency",
           "adjacency_operator",
           "heat_kernel", "graph_distances", "distance_kernel", "mesh_edges", "nearest_sources",
           "kept_adjacency", "nearest_index", "graph_interpolate", "METHODS", "MAX_POINTS",
           "CARRY_NEIGHBOURS"]

#: how the kernel is built from the mesh or graph (``GeodesicKernel(method=...)``)
METHODS = ("distance", "heat")

#: the largest model set the geodesic kernel is built on (a dense M x M eigendecomposition); a
#: larger mesh is registered with ``downsample=K`` (the kernel on the K kept points)
MAX_POINTS = 4000

#: with ``downsample``, a model point's displacement is interpolated from its anchor kept point
#: and at most this many of the anchor's neighbours in the kept points' graph
CARRY_NEIGHBOURS = 12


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

    def check(self, M: int, kept: int | None = None):
        """Validate against a model set of M points of which ``kept`` (``downsample``; None:
        all) carry the kernel (``register`` calls it)."""
        n = M if kept is None else kept
        if n > MAX_POINTS:
            raise ValueError(f"kernel: the geodesic kernel is built on at most {MAX_POINTS} "
                             f"model points (a dense eigendecomposition), got {n}; register "
                             f"with downsample=K, K <= {MAX_POINTS} (the kernel on K kept "
                             f"points, the field carried to every model point along the mesh)")
        if self.neighbors is not None and self.neighbors >= n:
            raise ValueError(f"neighbors: must be < the {n} (kept) model points, got "
                             f"{self.neighbors}")
        if self.faces is not None:
            top = int(np.asarray(self.faces).max())
            if top >= M:
                raise ValueError(f"faces: index {top} out of range for {M} model points")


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
    return adjacency_operator(Y, knn_adjacency(Y, k, valid), dim, k)


def knn_adjacency(Y, k: int, valid):
    """(M, M) bool: the symmetrised k-nearest-neighbour graph of Y (an edge in either direction
    counts), no self-loops, no edge touching a point with ``valid`` False (the padding)."""
    M = Y.shape[0]
    dt = Y.dtype
    Ys = jax.lax.stop_gradient(Y)
    D2 = jnp.sum((Ys[:, None, :] - Ys[None, :, :]) ** 2, -1)
    big = jnp.asarray(jnp.finfo(dt).max / 4, dt)
    D2m = jnp.where(valid[:, None] & valid[None, :], D2, big)
    D2m = D2m + jnp.diag(jnp.full((M,), big, dt))
    _, idx = jax.lax.top_k(-D2m, k)
    A = jnp.zeros((M, M), bool).at[jnp.arange(M)[:, None], idx].set(True)
    A = (A | A.T) & valid[:, None] & valid[None, :]
    return A & ~jnp.eye(M, dtype=bool)


def adjacency_operator(Y, A, dim: int, k):
    """(C, mass 1, A) of the graph Laplacian of the edges A (M, M) bool, symmetric, with weights
    2 m / (k l^2) for an edge of length l (m = ``dim``, k the graph's neighbours per point: the
    scale at which the graph Laplacian of |y - y_i|^2 at y_i is -2 m, as the continuous
    operator's)."""
    dt = Y.dtype
    D2 = jnp.sum((Y[:, None, :] - Y[None, :, :]) ** 2, -1)
    floor = jnp.finfo(dt).tiny ** 0.5
    Wt = jnp.where(A, (2.0 * dim / k) / jnp.maximum(D2, floor), 0.0)
    C = jnp.diag(jnp.sum(Wt, axis=1)) - Wt
    return C, jnp.ones((Y.shape[0],), dt), A


# --- downsampled meshes: the kept points' graph and the field carried along the mesh ---------

def mesh_edges(faces):
    """Both directions of every triangle edge, (u, v) each (6 n_faces,): an edge shared by two
    triangles appears twice, which changes nothing below."""
    f0, f1, f2 = faces[:, 0], faces[:, 1], faces[:, 2]
    return (jnp.concatenate([f0, f1, f2, f1, f2, f0]),
            jnp.concatenate([f1, f2, f0, f0, f1, f2]))


def nearest_sources(Y, u, v, index, valid):
    """For every point of Y (M, d), its geodesically nearest source among ``Y[index]`` (K,):
    (source (M,) int, position in ``index``, -1 where no source is reachable; distance (M,),
    inf there), by shortest paths over the edges (u, v) with straight-line lengths --
    Bellman-Ford from all sources at once (each round relaxes every edge; rounds until nothing
    changes, at most as many as the longest shortest path has edges: a few times the radius,
    in edges, of a source's region).  Edges touching an invalid point (``valid`` False, the
    padding) are cut.  Computed without gradient."""
    Y = jax.lax.stop_gradient(Y)
    M, K = Y.shape[0], index.shape[0]
    dt = Y.dtype
    ok = valid[u] & valid[v]
    length = jnp.where(ok, jnp.sqrt(jnp.sum((Y[u] - Y[v]) ** 2, 1)), jnp.inf)
    dist = jnp.full((M,), jnp.inf, dt).at[index].set(jnp.where(valid[index], 0.0, jnp.inf))
    src = jnp.full((M,), -1, jnp.int32).at[index].set(
        jnp.where(valid[index], jnp.arange(K, dtype=jnp.int32), -1))

    def body(c):
        dist, src, _, it = c
        cand = dist[u] + length
        nd = dist.at[v].min(cand)
        better = nd < dist
        won = better[v] & (cand == nd[v])  # the edges that reach v's new distance
        ns = jnp.full((M,), -1, jnp.int32).at[v].max(jnp.where(won, src[u], -1))
        return nd, jnp.where(better, ns, src), jnp.any(better), it + 1

    dist, src, _, _ = jax.lax.while_loop(lambda c: c[2] & (c[3] < M), body,
                                         (dist, src, jnp.asarray(True), jnp.asarray(0)))
    return src, dist


def kept_adjacency(u, v, src, K: int):
    """The kept points' graph of a downsampled mesh: sources a and b are joined where a mesh
    edge joins a point nearest to a to a point nearest to b (the dual of the geodesic Voronoi
    regions: like a Delaunay triangulation of the kept points drawn on the surface, so it joins
    neighbours along the surface and never across a gap the mesh keeps).  (K, K) bool,
    symmetric, no self-loops."""
    a, b = src[u], src[v]
    cross = (a >= 0) & (b >= 0) & (a != b)
    A = jnp.zeros((K, K), bool).at[jnp.where(cross, a, K), jnp.where(cross, b, K)].set(
        True, mode="drop")
    return A | A.T


def nearest_index(Z, P, block: int = 512):
    """The index of each point of Z's nearest point of P (Euclidean), streamed over blocks of
    Z (memory O(block |P|))."""
    Z, P = jax.lax.stop_gradient(Z), jax.lax.stop_gradient(P)

    def one(Zb):
        D2 = jnp.sum((Zb[:, None, :] - P[None, :, :]) ** 2, -1)
        return jnp.argmin(D2, axis=1)[:, None]

    return _over_blocks(one, Z, block)[:, 0]


def graph_interpolate(Yk, U, A, anchor, Z, valid=None):
    """The displacement at points Z (n, d) carried from the kept points Yk (K, d) with
    displacements U along their graph A (K, K): each point z takes inverse-distance weights
    1 / |z - y|^4 over its anchor kept point (``anchor`` (n,), the geodesically nearest one on
    a mesh) and that point's ``CARRY_NEIGHBOURS`` nearest graph neighbours -- so a kept point
    keeps its own displacement (to rounding), and a point never borrows the displacement of a
    part the graph does not join to its anchor (a finger that nearly touches another).  The
    weights change little across the border of two anchors' regions, since both anchors are
    neighbours there and the field is smooth on the scale of the kept points' spacing."""
    K = Yk.shape[0]
    J = int(min(CARRY_NEIGHBOURS, K - 1))
    dt = Yk.dtype
    Ys = jax.lax.stop_gradient(Yk)
    D2 = jnp.sum((Ys[:, None, :] - Ys[None, :, :]) ** 2, -1)
    if valid is not None:
        A = A & valid[:, None] & valid[None, :]
    negd, nbr = jax.lax.top_k(jnp.where(A, -D2, -jnp.inf), J)
    has = jnp.isfinite(negd)  # fewer than J neighbours: the rest are unused
    idx = jnp.concatenate([anchor[:, None], nbr[anchor]], axis=1)  # (n, J + 1)
    use = jnp.concatenate([jnp.ones((Z.shape[0], 1), bool), has[anchor]], axis=1)
    d2 = jnp.sum((jax.lax.stop_gradient(Z)[:, None, :] - Ys[idx]) ** 2, -1)
    return idw_average(d2, U[idx], idw_floor(Ys, dt), use)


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
