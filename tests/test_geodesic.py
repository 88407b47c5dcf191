"""The geodesic kernels (graph distances, heat): positive semi-definite, the Gaussian kernel on
a flat sheet, independent motion of parts close in space but far along the shape, and
registration with them (the M-W step's grad Q = 0 is in ``test_mstep_table.py``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_nonincreasing, rmse

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax.geodesic import (
    distance_kernel,
    graph_distances,
    graph_operator,
    heat_kernel,
    mesh_operator,
)


def _sheet(n):
    """A triangulated flat n x n grid on [-1, 1]^2 in the plane z = 0 (3-D points)."""
    xs = np.linspace(-1, 1, n)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    P = np.stack([gx.ravel(), gy.ravel(), 0 * gx.ravel()], 1)
    F = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            F += [[a, a + n, a + 1], [a + 1, a + n, a + n + 1]]
    return P, np.asarray(F)


def _gaussian(P, beta):
    return np.exp(-np.sum((P[:, None] - P[None]) ** 2, -1) / (2 * beta**2))


@pytest.mark.parametrize("graph", ["mesh", pytest.param("knn", marks=pytest.mark.slow)])
def test_flat_sheet_gives_the_gaussian_kernel_and_converges(graph):
    """On a flat sheet geodesic = Euclidean distance: away from the boundary (2 beta) the heat
    kernel equals the Gaussian kernel to the discretisation, which shrinks as the mesh is
    refined (measured max error, mesh / 8-neighbour graph: 0.028 / 0.041 at 21 x 21, 0.011 /
    0.016 at 31 x 31, 0.0064 / 0.0091 at 41 x 41; beta = 0.25).  The kernel is PSD."""
    beta = 0.25
    errs = []
    for n in (21, 31):
        P, F = _sheet(n)
        valid = jnp.ones(len(P), bool)
        C, a, _ = (mesh_operator(jnp.asarray(P), jnp.asarray(F), valid) if graph == "mesh"
                else graph_operator(jnp.asarray(P), 8, 2, valid))
        Fk = np.asarray(heat_kernel(C, a, beta, valid, None))
        G = Fk @ Fk.T
        inner = np.all(np.abs(P[:, :2]) < 1 - 2 * beta, 1)
        errs.append(np.abs(G - _gaussian(P, beta))[np.ix_(inner, inner)].max())
        np.testing.assert_allclose(np.diag(G), 1.0, atol=1e-12)
        np.testing.assert_allclose(G, G.T, atol=1e-14)
        assert np.linalg.eigvalsh(G).min() > -1e-10
    assert errs[1] < 0.02 and errs[1] < 0.6 * errs[0], errs


@pytest.mark.parametrize("graph,bound", [("mesh", 0.09),
                                         pytest.param("knn", 0.045, marks=pytest.mark.slow)])
def test_flat_sheet_distance_kernel(graph, bound):
    """The default kernel, the Gaussian of graph distances over 2-rings: on a flat sheet the
    paths are at most 8 % (mesh) / 3 % (8-neighbour graph) longer than straight lines, and the
    kernel is the Gaussian to (measured at 31 x 31, beta = 0.25) 0.075 / 0.037 away from the
    boundary; PSD and unit-diagonal after the projection."""
    P, F = _sheet(31)
    valid = jnp.ones(len(P), bool)
    C, a, adj = (mesh_operator(jnp.asarray(P), jnp.asarray(F), valid) if graph == "mesh"
                 else graph_operator(jnp.asarray(P), 8, 2, valid))
    D = np.asarray(graph_distances(jnp.asarray(P), adj))
    E = np.sqrt(np.sum((P[:, None] - P[None]) ** 2, -1))
    assert np.all(D >= E - 1e-12) and np.max(D / np.where(E > 0, E, 1.0)) < 1.09
    Fk = np.asarray(distance_kernel(jnp.asarray(D), 0.25, valid, None))
    G = Fk @ Fk.T
    inner = np.all(np.abs(P[:, :2]) < 1 - 2 * 0.25, 1)
    err = np.abs(G - _gaussian(P, 0.25))[np.ix_(inner, inner)].max()
    assert err < bound, err
    np.testing.assert_allclose(np.diag(G), 1.0, atol=1e-12)
    assert np.linalg.eigvalsh(G).min() > -1e-10


def test_low_rank_is_the_smoothest_modes_of_the_exact_kernel():
    P, F = _sheet(21)
    valid = jnp.ones(len(P), bool)
    C, a, _ = mesh_operator(jnp.asarray(P), jnp.asarray(F), valid)
    Fk = np.asarray(heat_kernel(C, a, 0.4, valid, None))
    Q, lam = heat_kernel(C, a, 0.4, valid, 60)
    Q, lam = np.asarray(Q), np.asarray(lam)
    np.testing.assert_allclose(Q.T @ Q, np.eye(60), atol=1e-10)
    assert np.all(lam >= 0) and np.all(np.diff(lam) <= 1e-12)
    assert np.abs((Q * lam) @ Q.T - Fk @ Fk.T).max() < 1e-3


@pytest.mark.slow
def test_parts_close_in_space_are_far_apart_on_the_graph():
    """Two fingers of the generated hand, 0.08 apart: the Gaussian kernel couples their tips
    strongly, the geodesic one hardly at all."""
    Y, part = datasets.hand2d()
    Yn = (Y - Y.mean(0)) / np.sqrt(np.mean(np.sum((Y - Y.mean(0)) ** 2, 1)))
    valid = jnp.ones(len(Y), bool)
    C, a, adj = graph_operator(jnp.asarray(Yn), 8, 2, valid)
    tip1 = np.argmax(np.where(part == 1, Y[:, 1], -np.inf))
    tip2 = np.argmin(np.where(part == 2, np.sum((Y - Y[tip1]) ** 2, 1), np.inf))
    g_euc = float(_gaussian(Yn[[tip1, tip2]], 1.0)[0, 1])
    for Fk in (heat_kernel(C, a, 1.0, valid, None),
               distance_kernel(graph_distances(jnp.asarray(Yn), adj), 1.0, valid, None)):
        Fk = np.asarray(Fk)
        g_geo = float(Fk[tip1] @ Fk[tip2])
        assert g_euc > 0.9 and g_geo < 0.2, (g_euc, g_geo)


@pytest.mark.slow
def test_registration_with_the_geodesic_kernel():
    """The articulated case at beta = 1: the bent finger is registered better than with the
    Gaussian kernel (the benchmark's seeds, measured), EM is monotone, the fit's own points
    map by ``transform`` exactly, and padding changes nothing."""
    c = datasets.articulated_case(2)
    f = c.part == c.bent
    kern = acpd.GeodesicKernel(neighbors=8)
    geo = acpd.register(c.X, c.Y, beta=1.0, low_rank=100, kernel=kern)
    gau = acpd.register(c.X, c.Y, beta=1.0, low_rank=100)
    assert_nonincreasing(geo)
    e_geo, e_gau = rmse(np.asarray(geo.moved)[f], c.truth[f]), rmse(np.asarray(gau.moved)[f],
                                                                     c.truth[f])
    assert e_geo < 0.5 * e_gau, (e_geo, e_gau)
    np.testing.assert_allclose(np.asarray(geo.transform(c.Y)), np.asarray(geo.moved),
                               atol=1e-12)
    # the inverse of the moved model points: the model points (measured residuals <= 1.5e-16)
    Yb, r = geo.inverse_transform(geo.moved, return_residual=True)
    assert float(jnp.max(r)) < 1e-12
    np.testing.assert_allclose(np.asarray(Yb), c.Y, atol=1e-10)
    Zo = c.truth[:50] + 0.01  # off the moved points: still inverted (residual at rounding)
    _, ro = geo.inverse_transform(Zo, return_residual=True)
    assert float(jnp.median(ro)) < 1e-10
    pad = acpd.register(c.X, c.Y, beta=1.0, low_rank=100, kernel=kern, pad_to=1500)
    np.testing.assert_allclose(np.asarray(pad.moved), np.asarray(geo.moved), atol=1e-10)


@pytest.mark.slow
def test_rigid_plus_nonrigid_with_the_geodesic_kernel(tmp_path):
    """transform="rigid+nonrigid" with a geodesic kernel: the articulated hand turned by 70
    degrees, out of the non-rigid model's reach.  The joint model with the geodesic field
    registers the bent finger far better than with the Gaussian field (measured 0.023 against
    0.126 on this seed); EM is monotone; the exported R, s, t and U reproduce ``moved``; new
    points, the saved fit and its reload agree."""
    c = datasets.articulated_case(0)
    th = np.deg2rad(70.0)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    X, truth = c.X @ R.T + [0.4, -0.2], c.truth @ R.T + [0.4, -0.2]
    f = c.part == c.bent
    kw = dict(transform="rigid+nonrigid", beta=1.0, low_rank=100)
    geo = acpd.register(X, c.Y, kernel=acpd.GeodesicKernel(neighbors=6), **kw)
    gau = acpd.register(X, c.Y, **kw)
    assert_nonincreasing(geo)
    e_geo = rmse(np.asarray(geo.moved)[f], truth[f])
    e_gau = rmse(np.asarray(gau.moved)[f], truth[f])
    assert e_geo < 0.5 * e_gau and e_geo < 0.05, (e_geo, e_gau)
    # the rotation: the turn (the field takes up a few degrees of it along with the bend)
    angle = np.degrees(np.arctan2(float(geo.R[1, 0]), float(geo.R[0, 0])))
    assert abs(angle - 70.0) < 8.0, angle
    again = float(geo.s) * (c.Y + np.asarray(geo.U)) @ np.asarray(geo.R).T + np.asarray(geo.t)
    np.testing.assert_allclose(again, np.asarray(geo.moved), atol=1e-10)
    np.testing.assert_allclose(np.asarray(geo.transform(c.Y)), np.asarray(geo.moved),
                               atol=1e-12)
    geo.save(tmp_path / "fit.npz")
    back = acpd.load_result(tmp_path / "fit.npz")
    Z = c.Y[:40] + 0.003
    np.testing.assert_allclose(np.asarray(back.transform(Z)), np.asarray(geo.transform(Z)),
                               atol=1e-12)


@pytest.mark.slow
def test_mesh_kernel_jit_and_gradient():
    """faces=: a jitted registration of a small sheet equals the plain call; the implicit
    gradient of a loss of the result w.r.t. X is finite and matches central differences."""
    P, F = _sheet(9)
    rng = np.random.default_rng(0)
    X = P + np.array([0.0, 0.0, 0.15]) * np.cos(2 * P[:, :1]) + 0.01 * rng.standard_normal(P.shape)
    kern = acpd.GeodesicKernel(faces=F)

    def fit(X):
        return acpd.register(X, P, kernel=kern, noise="isotropic", beta=0.5, tol=1e-11,
                             max_iter=400)

    a, b = fit(jnp.asarray(X)), jax.jit(fit)(jnp.asarray(X))
    np.testing.assert_allclose(np.asarray(a.moved), np.asarray(b.moved), atol=1e-12)
    assert rmse(a.moved, X) < 0.15 * rmse(P, X)

    def loss(X):
        return jnp.sum(fit(X).moved[:, 2] ** 2)

    X0 = jnp.asarray(X)
    g = jax.grad(loss)(X0)
    v = jax.random.normal(jax.random.PRNGKey(1), X0.shape)
    v = v / jnp.linalg.norm(v)
    h = 1e-5
    fd = float((loss(X0 + h * v) - loss(X0 - h * v)) / (2 * h))
    assert float(jnp.vdot(g, v)) == pytest.approx(fd, rel=1e-4, abs=1e-8)


def test_boundary_errors():
    P, F = _sheet(5)
    X = P + 0.01
    with pytest.raises(ValueError, match="exactly one"):
        acpd.GeodesicKernel()
    with pytest.raises(ValueError, match="exactly one"):
        acpd.GeodesicKernel(faces=F, neighbors=4)
    with pytest.raises(ValueError, match="faces"):
        acpd.GeodesicKernel(faces=F[:, :2])
    with pytest.raises(ValueError, match="neighbors"):
        acpd.GeodesicKernel(neighbors=1)
    with pytest.raises(ValueError, match="faces: index"):
        acpd.register(X, P[:10], kernel=acpd.GeodesicKernel(faces=F))
    with pytest.raises(ValueError, match="transform='nonrigid'"):
        acpd.register(X, P, transform="rigid", kernel=acpd.GeodesicKernel(faces=F))
    with pytest.raises(ValueError, match="refine"):
        acpd.register(X, P, downsample=acpd.Downsample(10, refine=3),
                      kernel=acpd.GeodesicKernel(neighbors=4))
    with pytest.raises(ValueError, match="kernel"):
        acpd.register(X, P, kernel="laplace")
    with pytest.raises(ValueError, match="carries arrays"):  # a static batch option cannot
        acpd.register_batch([X, X[:-2]], P, kernel=acpd.GeodesicKernel(faces=F))


def test_load_mesh_reads_the_faces_a_kernel_takes(tmp_path):
    meshio = pytest.importorskip("meshio")
    P, F = _sheet(5)
    meshio.write_points_cells(str(tmp_path / "sheet.obj"), P, [("triangle", F)])
    quads = np.array([[0, 1, 6, 5]])
    meshio.write_points_cells(str(tmp_path / "quad.ply"), P, [("quad", quads.astype(np.int32))])
    P2, F2 = acpd.load_mesh(tmp_path / "sheet.obj")
    np.testing.assert_allclose(P2, P)
    np.testing.assert_array_equal(F2, F)
    _, Fq = acpd.load_mesh(tmp_path / "quad.ply")
    np.testing.assert_array_equal(Fq, [[0, 1, 6], [0, 6, 5]])
    acpd.GeodesicKernel(faces=F2).check(len(P2))
    with pytest.raises(ValueError, match="mesh file"):
        acpd.load_mesh(tmp_path / "sheet.txt")
