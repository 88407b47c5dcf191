"""surface.surface_covariances / local_geometry: normals and spacing on known shapes, the
covariance's structure, input validation, invariance to point order and rigid motion."""

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

from aniso_cpd_jax import datasets, surface  # noqa: E402


def _tilted_plane(n=400, seed=0):
    rng = np.random.default_rng(seed)
    R = datasets.random_rotation(3, rng)
    uv = rng.uniform(0.0, 20.0, (n, 2))  # 1 point per unit area
    P = np.c_[uv, np.zeros(n)] @ R.T + np.array([0.3, -1.0, 2.0])
    return P, R[:, 2], uv


def test_plane_normals_and_structure():
    P, normal, uv = _tilted_plane()
    ts, nv = 0.4, 1e-3
    C = np.asarray(surface.surface_covariances(P, k=12, tangent_scale=ts, normal_var=nv))
    nrm, rho = (np.asarray(a) for a in surface.local_geometry(P, k=12))
    assert C.shape == (len(P), 3, 3)
    np.testing.assert_allclose(np.abs(nrm @ normal), 1.0, atol=1e-9)
    # C_n n = normal_var n
    np.testing.assert_allclose(C @ normal, nv * np.broadcast_to(normal, P.shape), atol=1e-9)
    # the tangent part: PSD, both eigenvalues tangent_scale * rho^2
    T = C - nv * np.outer(normal, normal)[None]
    ev = np.linalg.eigvalsh(T)
    np.testing.assert_allclose(ev[:, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(ev[:, 1:], ts * rho[:, None] ** 2 * np.ones((1, 2)), rtol=1e-9)
    np.testing.assert_allclose(C, np.swapaxes(C, 1, 2), atol=0)
    # spacing = sqrt(area per point) = 1 away from the border (measured 1.0 +- a few %)
    inner = np.all((uv > 4) & (uv < 16), axis=1)
    assert 0.85 < np.mean(rho[inner]) < 1.15


def test_sphere_normals_radial():
    P = 2.0 * datasets.fibonacci_sphere(600)
    nrm, rho = (np.asarray(a) for a in surface.local_geometry(P, k=10))
    assert np.min(np.abs(np.sum(nrm * P / 2.0, axis=1))) > 0.995
    # area per point 4 pi r^2 / n
    np.testing.assert_allclose(np.median(rho), np.sqrt(4 * np.pi * 4.0 / 600), rtol=0.15)
    C = np.asarray(surface.surface_covariances(P, k=10, tangent_scale=1.0, normal_var=0.0))
    assert np.min(np.linalg.eigvalsh(C)) > -1e-12
    radial = np.einsum("nij,nj->ni", C, P / 2.0)
    assert np.max(np.linalg.norm(radial, axis=1)) < 0.1 * np.min(rho) ** 2


def test_circle_2d():
    t = np.sort(np.random.default_rng(1).uniform(0, 2 * np.pi, 300))
    P = np.c_[np.cos(t), np.sin(t)]
    nrm, rho = (np.asarray(a) for a in surface.local_geometry(P, k=6))
    assert np.min(np.abs(np.sum(nrm * P, axis=1))) > 0.99
    np.testing.assert_allclose(np.mean(rho), 2 * np.pi / 300, rtol=0.2)


def test_order_and_rigid_invariance():
    P = datasets.blob(300, seed=2)
    C = np.asarray(surface.surface_covariances(P, k=12, tangent_scale=0.3, normal_var=1e-4))
    perm = np.random.default_rng(3).permutation(len(P))
    Cp = np.asarray(surface.surface_covariances(P[perm], k=12, tangent_scale=0.3,
                                                normal_var=1e-4))
    np.testing.assert_allclose(Cp, C[perm], atol=1e-12)
    R = datasets.random_rotation(3, 4)
    Cr = np.asarray(surface.surface_covariances(P @ R.T + 5.0, k=12, tangent_scale=0.3,
                                                normal_var=1e-4))
    np.testing.assert_allclose(Cr, np.einsum("ij,njk,lk->nil", R, C, R), atol=1e-10)


def test_knn_matches_numpy_and_blocks():
    P = np.random.default_rng(5).standard_normal((707, 3))  # 12 column chunks, one padded
    idx, dist = (np.asarray(a) for a in surface.knn(P, 5, block=100))
    D = np.linalg.norm(P[:, None] - P[None], axis=-1)
    np.fill_diagonal(D, np.inf)
    ref = np.argsort(D, axis=1)[:, :5]
    np.testing.assert_array_equal(idx, ref)
    np.testing.assert_allclose(dist, np.take_along_axis(D, ref, 1), rtol=1e-12)


@pytest.mark.parametrize("kwargs, match", [
    (dict(P=np.zeros(10)), "P: expected an \\(n, d\\) array"),
    (dict(P=np.zeros((10, 1))), "P: points must have d >= 2"),
    (dict(P=np.full((20, 3), np.nan)), "P: contains NaN"),
    (dict(P=np.zeros((20, 3), complex)), "P: expected real numbers"),
    (dict(k=2), "k: need at least d=3"),
    (dict(k=20), "k: must be <= n - 1 = 19"),
    (dict(k=4.0), "k: must be an integer"),
    (dict(k=True), "k: must be an integer"),
    (dict(tangent_scale=-1.0), "tangent_scale: must be finite and >= 0"),
    (dict(tangent_scale=float("nan")), "tangent_scale: must be finite"),
    (dict(tangent_scale="big"), "tangent_scale: must be a real number"),
    (dict(normal_var=-1e-3), "normal_var: must be finite and >= 0"),
    (dict(block=0), "block: must be None or a positive integer"),
])
def test_validation(kwargs, match):
    args = dict(P=np.random.default_rng(0).standard_normal((20, 3)), k=6)
    args.update(kwargs)
    P = args.pop("P")
    with pytest.raises(ValueError, match=match):
        surface.surface_covariances(P, **args)
