"""Non-rigid CPD with the geodesic (heat) kernel of the model's mesh or graph: T = Y + G W.

The same model and M-W step as :class:`~.nonrigid.Nonrigid`; only the kernel G differs -- the
heat kernel of :mod:`aniso_cpd_jax.geodesic`, built once per registration from the model points
in the normalised frame (its eigendecomposition is the whole cost).  ``low_rank=K`` keeps the
K smoothest modes (the same low-rank M-W solve as the Gaussian kernel's), None the exact kernel
(solved, as the Gaussian's, through its leading modes when they resolve it to rounding, else by
d Cholesky factorisations of M x M per iteration).

New points: the kernel is defined on the model's points only (a point off the mesh has no
geodesic distance), so ``transform(Z)`` adds the displacement interpolated from the model
points' (:func:`~aniso_cpd_jax.kernels.shape_interpolate`: inverse-distance weights over the 8 nearest,
exact at the model points), and ``inverse_transform`` inverts that
(:func:`~aniso_cpd_jax.kernels.interpolate_inverse`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from ..geodesic import (
    adjacency_operator,
    distance_kernel,
    graph_distances,
    graph_interpolate,
    graph_operator,
    heat_kernel,
    kept_adjacency,
    knn_adjacency,
    mesh_edges,
    mesh_operator,
    nearest_index,
    nearest_sources,
)
from ..kernels import interpolate_inverse, shape_interpolate
from .nonrigid import EXACT_TOL, FACTORED_MIN_M, Nonrigid, NonrigidParams, _exact_rank
from .rigid_nonrigid import RigidNonrigid, RigidNonrigidFitted, RigidNonrigidParams

__all__ = ["GeodesicNonrigid", "GeodesicFitted", "GeodesicRigidNonrigid"]


class GeodesicFitted(NamedTuple):
    Y: jax.Array  # (M, d) model points (normalised frame)
    U: jax.Array  # (M, d) their fitted displacement G W


@dataclass(frozen=True)
class GeodesicNonrigid(Nonrigid):
    """T = Y + G W with G the heat kernel of Y's mesh (``neighbors`` 0: the faces arrive as
    ``hyper["transform_data"]``) or of its ``neighbors``-nearest-neighbour graph (intrinsic
    dimension ``dim``)."""

    name: str = "nonrigid-geodesic"
    low_rank: int | None = None
    neighbors: int = 0
    dim: int = 2
    method: str = "distance"

    saved_types = (NonrigidParams, GeodesicFitted)

    def prepare(self, Y, y_weights, hyper):
        valid = y_weights > 0
        Ys = lax.stop_gradient(Y)
        td = hyper.get("transform_data")
        if isinstance(td, dict):  # the kept points of a downsampled set: their graph
            adj = td["adj"] & valid[:, None] & valid[None, :]
            if self.method == "heat":
                k = self.neighbors or jnp.maximum(
                    jnp.sum(adj) / jnp.maximum(jnp.sum(valid), 1), 1.0)  # mean degree
                C, a, adj = adjacency_operator(Ys, adj, self.dim, k)
        elif self.neighbors:
            C, a, adj = graph_operator(Ys, self.neighbors, self.dim, valid)
        else:
            C, a, adj = mesh_operator(Ys, td, valid)
        beta = lax.stop_gradient(hyper["beta"])
        if self.method == "heat":
            out = heat_kernel(C, a, beta, valid, self.low_rank)
        else:
            out = distance_kernel(graph_distances(Ys, adj), beta, valid, self.low_rank)
        if self.low_rank is None:
            # the exact kernel, and for the factored exact solve its leading modes (the heat
            # kernel's spectrum decays as exp(-t lambda)): used when they resolve G to rounding
            # (the tail's largest diagonal <= EXACT_TOL), else the d Cholesky factorisations
            G = out @ out.T
            M = Y.shape[0]
            if M < FACTORED_MIN_M:
                return {"G": G}
            F = out[:, :_exact_rank(M)]
            tail = jnp.max(jnp.diag(G) - jnp.sum(F * F, axis=1))
            return {"G": G, "F": F, "F_ok": tail <= EXACT_TOL}
        Q, lam = out
        return {"Q": Q, "lam": lam}

    def keep_points(self, tdata, Y, y_weights, index):
        """``downsample=K``: the kept points' graph -- on a mesh the dual of the geodesic
        Voronoi regions of the kept points over the whole mesh (:func:`kept_adjacency`), for
        ``neighbors=k`` the k-nearest-neighbour graph of the kept points -- and every model
        point's geodesically nearest kept point (-1 off the mesh's kept components, or with a
        graph), for :meth:`carry`."""
        valid = y_weights > 0
        if self.neighbors:
            A = knn_adjacency(Y[index], self.neighbors, valid[index])
            src = jnp.full((Y.shape[0],), -1, jnp.int32)
        else:
            u, v = mesh_edges(tdata)
            src, _ = nearest_sources(Y, u, v, index, valid)
            A = kept_adjacency(u, v, src, index.shape[0])
        return {"adj": A, "src": src}

    def carry(self, fitted, Y, index, hyper):
        """The kept points' displacement carried to every model point along the kept points'
        graph (:func:`~aniso_cpd_jax.geodesic.graph_interpolate`), from each point's
        geodesically nearest kept point on a mesh (the straight-line nearest with a graph, or
        for a point no kept point reaches along the mesh)."""
        td = hyper["transform_data"]
        anchor = nearest_index(Y, fitted.Y)
        anchor = jnp.where(td["src"] >= 0, td["src"], anchor)
        U = graph_interpolate(fitted.Y, fitted.U, td["adj"], anchor, Y)
        U = U.at[index].set(fitted.U)  # the kept points keep theirs exactly
        return GeodesicFitted(Y=Y, U=U), Y + U

    def export(self, params, aux, Y, hyper):
        return GeodesicFitted(Y=Y, U=self._GW(aux, params.W))

    def apply_new(self, fitted, Z):
        return Z + shape_interpolate(fitted.Y, fitted.U, Z)

    def inverse_new(self, fitted, Z, iters: int = 20):
        Yi, _ = interpolate_inverse(fitted.Y, fitted.U, Z, iters)
        return Yi, jnp.linalg.norm(self.apply_new(fitted, Yi) - Z, axis=1)

    def parameters(self, fitted, frame):
        """U, the fitted displacement of every model point in Y's units (moved = y + U before
        the change of frame to X's)."""
        return {"U": fitted.U * frame.y_scale[..., None, None]}


@dataclass(frozen=True)
class GeodesicRigidNonrigid(RigidNonrigid):
    """T = s R (y + G W) + t (``transform="rigid+nonrigid"``) with G the geodesic kernel of
    :class:`GeodesicNonrigid` (Y's mesh, or its ``neighbors``-nearest-neighbour graph): the
    similarity and its ECM sweep are :class:`~.rigid_nonrigid.RigidNonrigid`'s, which reaches
    the field only through its ``_field`` model, so the deformation, its M-W step, new points
    (interpolated from the model points) and saved fits are the geodesic field's."""

    name: str = "rigid+nonrigid-geodesic"
    neighbors: int = 0
    dim: int = 2
    method: str = "distance"

    saved_types = (RigidNonrigidParams, RigidNonrigidFitted, GeodesicFitted)

    @property
    def _field(self):
        return GeodesicNonrigid(low_rank=self.low_rank, neighbors=self.neighbors, dim=self.dim,
                                method=self.method)

    def keep_points(self, tdata, Y, y_weights, index):
        return self._field.keep_points(tdata, Y, y_weights, index)

    def carry(self, fitted, Y, index, hyper):
        """The deformation carried as :meth:`GeodesicNonrigid.carry` does, then the motion."""
        field, Yd = self._field.carry(fitted.field, Y, index, hyper)
        m = fitted.motion
        return fitted._replace(field=field), m.s * (Yd @ m.R.T) + m.t

    def parameters(self, fitted, frame):
        """R, s, t in the original frames and U, the deformation's displacement of every model
        point in Y's units (T(y_m) = s R (y_m + U_m) + t in the original frames)."""
        p = self._rigid.parameters(fitted.motion, frame)
        p.update(self._field.parameters(fitted.field, frame))
        return p
