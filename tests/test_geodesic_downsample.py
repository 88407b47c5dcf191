"""The geodesic kernel on a downsampled mesh: the kept points' graph (geodesic Voronoi regions
over the whole mesh), the field carried to every model point along it, and registration with
``downsample=K`` (the kernel on K kept points of a mesh larger than it may be built on)."""

import heapq

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax.geodesic import (
    MAX_POINTS,
    graph_interpolate,
    kept_adjacency,
    mesh_edges,
    nearest_index,
    nearest_sources,
)
from aniso_cpd_jax.kernels import shape_interpolate


def _dijkstra(P, F, sources):
    """Multi-source Dijkstra over the mesh edges (an independent reference): (label, dist)."""
    nbr = [set() for _ in range(len(P))]
    for a, b, c in F:
        nbr[a] |= {b, c}
        nbr[b] |= {a, c}
        nbr[c] |= {a, b}
    dist = np.full(len(P), np.inf)
    lab = np.full(len(P), -1)
    heap = [(0.0, int(s), k) for k, s in enumerate(sources)]
    while heap:
        d, v, k = heapq.heappop(heap)
        if d >= dist[v]:
            continue
        dist[v], lab[v] = d, k
        for w in nbr[v]:
            nd = d + float(np.linalg.norm(P[v] - P[w]))
            if nd < dist[w]:
                heapq.heappush(heap, (nd, w, k))
    return lab, dist


def _kept(n_all, K, seed=0):
    return np.sort(np.random.default_rng(seed).choice(n_all, K, replace=False))


def test_nearest_sources_are_the_shortest_paths():
    P, part, F = datasets.hand2d(spacing=0.07, mesh=True)
    idx = _kept(len(P), 40)
    u, v = mesh_edges(jnp.asarray(F))
    src, dist = nearest_sources(jnp.asarray(P), u, v, jnp.asarray(idx),
                                jnp.ones(len(P), bool))
    lab, ref = _dijkstra(P, F, idx)
    reach = np.isfinite(ref)
    assert reach.sum() > 0.95 * len(P)
    np.testing.assert_allclose(np.asarray(dist)[reach], ref[reach], rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(np.asarray(src)[reach], lab[reach])
    assert np.all(np.asarray(src)[~reach] == -1) and np.all(np.isinf(np.asarray(dist)[~reach]))
    # a point of weight 0 (padding) is cut off: neither reached nor a way through
    valid = np.ones(len(P), bool)
    cut = np.setdiff1d(np.arange(len(P)), idx)[:5]
    valid[cut] = False
    src2, _ = nearest_sources(jnp.asarray(P), u, v, jnp.asarray(idx), jnp.asarray(valid))
    assert np.all(np.asarray(src2)[cut] == -1)


def test_kept_graph_joins_neighbours_along_the_surface_only():
    """The kept points' graph of the hand mesh (fingers 0.08 apart, kept points ~0.1 apart):
    no edge between two fingers, and connected; the straight-line 6-nearest-neighbour graph of
    the same kept points does bridge fingers (so the check can fail)."""
    P, part, F = datasets.hand2d(spacing=0.035, mesh=True)
    idx = _kept(len(P), 250)
    u, v = mesh_edges(jnp.asarray(F))
    src, _ = nearest_sources(jnp.asarray(P), u, v, jnp.asarray(idx), jnp.ones(len(P), bool))
    A = np.asarray(kept_adjacency(u, v, src, len(idx)))
    np.testing.assert_array_equal(A, A.T)
    pk = part[idx]
    a, b = np.nonzero(A)
    assert not np.any((pk[a] > 0) & (pk[b] > 0) & (pk[a] != pk[b]))
    on_mesh = np.isin(idx, F)  # connected, as the mesh is (a point in no triangle has no edge)
    start = int(np.argmax(on_mesh))
    seen, todo = {start}, [start]
    while todo:
        for w in np.nonzero(A[todo.pop()])[0]:
            if w not in seen:
                seen.add(int(w))
                todo.append(int(w))
    assert seen == set(np.nonzero(on_mesh)[0].tolist())
    Yk = P[idx]
    D2 = np.sum((Yk[:, None] - Yk[None]) ** 2, -1) + np.diag(np.full(len(idx), np.inf))
    nn = np.argsort(D2, axis=1)[:, :6]
    bridged = (pk[:, None] > 0) & (pk[nn] > 0) & (pk[:, None] != pk[nn])
    assert bridged.any()


def test_carried_field_stays_on_its_finger():
    """A field constant on each part, known at the kept points, carried to every point along
    the kept graph: every mesh point of a finger away from the palm gets its finger's value,
    the kept points keep theirs; straight-line interpolation (8 nearest kept points) mixes
    neighbouring fingers."""
    P, part, F = datasets.hand2d(spacing=0.035, mesh=True)
    idx = _kept(len(P), 300, seed=1)
    u, v = mesh_edges(jnp.asarray(F))
    Pj = jnp.asarray(P)
    src, _ = nearest_sources(Pj, u, v, jnp.asarray(idx), jnp.ones(len(P), bool))
    A = kept_adjacency(u, v, src, len(idx)) & ~jnp.eye(len(idx), dtype=bool)
    value = np.stack([part, -2.0 * part], 1).astype(float)
    Uk = jnp.asarray(value[idx])
    anchor = jnp.where(src >= 0, src, nearest_index(Pj, Pj[idx]))
    U = np.asarray(graph_interpolate(Pj[idx], Uk, A, anchor, Pj))
    # (a point in no triangle is anchored at its straight-line nearest kept point instead)
    far = (part > 0) & (P[:, 1] > 1.3) & np.isin(np.arange(len(P)), F)
    np.testing.assert_allclose(U[far], value[far], atol=1e-12)
    np.testing.assert_allclose(U[idx], value[idx], atol=1e-9)
    Ue = np.asarray(shape_interpolate(Pj[idx], Uk, Pj))
    assert np.abs(Ue[far] - value[far]).max() > 0.05


@pytest.mark.slow
@pytest.mark.parametrize("transform", ["nonrigid", "rigid+nonrigid"])
def test_register_a_downsampled_mesh(transform):
    """register(kernel=GeodesicKernel(faces=F), downsample=K): every model point moved, the fit
    (``res.U``, ``res.transform``) on every model point and consistent with ``moved``, the
    geodesic kernel's bent finger closer to the truth than the Gaussian kernel's under the same
    downsample, jit equal to eager."""
    c = datasets.articulated_case(2, mesh=True)
    f = c.part == c.bent
    kw = dict(downsample=500, low_rank=60, beta=1.0, max_iter=80, transform=transform)
    geo = acpd.GeodesicKernel(faces=c.faces)
    r = acpd.register(c.X, c.Y, kernel=geo, **kw)
    g = acpd.register(c.X, c.Y, **kw)
    M = len(c.Y)
    assert r.moved.shape == (M, 2) and r.y_index.shape == (500,)
    assert r.U.shape == (M, 2)
    np.testing.assert_allclose(r.transform(c.Y), r.moved, atol=1e-9)
    Yn = (c.Y - np.asarray(r.frame.y_mean)) + np.asarray(r.U)
    if transform == "nonrigid":
        Ym = Yn / np.asarray(r.frame.y_scale) * np.asarray(r.frame.x_scale) \
            + np.asarray(r.frame.x_mean)
    else:
        Ym = (Yn + np.asarray(r.frame.y_mean)) @ np.asarray(r.R).T * np.asarray(r.s) \
            + np.asarray(r.t)
    np.testing.assert_allclose(Ym, r.moved, atol=1e-9)
    err = lambda m: float(np.sqrt(np.mean(np.sum((np.asarray(m)[f] - c.truth[f]) ** 2, 1))))  # noqa: E731
    assert err(r.moved) < 0.7 * err(g.moved), (err(r.moved), err(g.moved))
    if transform == "nonrigid":
        j = jax.jit(lambda X: acpd.register(X, c.Y, kernel=geo, **kw).moved)(c.X)
        np.testing.assert_allclose(j, r.moved, atol=1e-9)


@pytest.mark.slow
def test_downsampled_mesh_vmap_grad_and_float32():
    """vmap equals one registration at a time; the unrolled gradient equals central
    differences; float32 keeps the same points and lands within 2e-2 of float64 (measured:
    1e-3 RMS, 4e-3 max on the articulated case)."""
    P, part, F = datasets.hand2d(spacing=0.07, mesh=True)
    rng = np.random.default_rng(0)
    X = P + 0.02 * np.sin(P[:, ::-1]) + 0.005 * rng.standard_normal(P.shape)
    kw = dict(kernel=acpd.GeodesicKernel(faces=F), downsample=150, max_iter=20, low_rank=40)
    Xs = jnp.stack([jnp.asarray(X), jnp.asarray(X) + 0.01])
    mv = jax.vmap(lambda X: acpd.register(X, P, **kw).moved)(Xs)
    np.testing.assert_allclose(mv[1], acpd.register(Xs[1], P, **kw).moved, atol=1e-10)
    f = lambda X: jnp.sum(acpd.register(X, P, grad_mode="unrolled", **kw).moved ** 2)  # noqa: E731
    g = jax.grad(f)(jnp.asarray(X))
    v = jnp.asarray(rng.standard_normal(X.shape))
    h = 1e-5
    fd = (f(X + h * v) - f(X - h * v)) / (2 * h)
    assert float(jnp.vdot(g, v)) == pytest.approx(float(fd), rel=1e-5)
    r32 = acpd.register(X.astype(np.float32), P.astype(np.float32), **kw)
    r64 = acpd.register(X, P, **kw)
    np.testing.assert_array_equal(np.asarray(r32.y_index), np.asarray(r64.y_index))
    assert r32.moved.dtype == np.float32
    np.testing.assert_allclose(np.asarray(r32.moved), np.asarray(r64.moved), atol=2e-2)


def test_downsample_boundary():
    P, part, F = datasets.hand2d(spacing=0.07, mesh=True)
    geo = acpd.GeodesicKernel(faces=F)
    with pytest.raises(ValueError, match="refine"):
        acpd.register(P + 0.01, P, kernel=geo, downsample=acpd.Downsample(50, refine=5))
    with pytest.raises(ValueError, match="neighbors"):
        acpd.register(P + 0.01, P, kernel=acpd.GeodesicKernel(neighbors=40), downsample=40)
    big = np.random.default_rng(0).normal(size=(MAX_POINTS + 1, 2))
    with pytest.raises(ValueError, match="downsample=K"):
        acpd.register(big, big, kernel=acpd.GeodesicKernel(neighbors=6))
    with pytest.raises(ValueError, match=f"at most {MAX_POINTS}"):
        acpd.register(big, big, kernel=acpd.GeodesicKernel(neighbors=6),
                      downsample=MAX_POINTS + 1)
