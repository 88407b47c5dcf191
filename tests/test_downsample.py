"""``register(downsample=K)``: register K random points of each set, map all model points."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax.api import subsample_indices


@pytest.fixture(scope="module")
def case():
    return datasets.synthetic_case(300, stds=(0.005, 0.005, 0.03), seed=0)


def test_downsample_maps_every_model_point_through_the_fit(case):
    r = acpd.register(case.X, case.Y, downsample=120, max_iter=40)
    yi, xi = np.asarray(r.y_index), np.asarray(r.x_index)
    assert r.moved.shape == case.Y.shape and r.P1.shape == (120,) and r.Pt1.shape == (120,)
    assert len(np.unique(yi)) == 120 and np.all(np.diff(yi) > 0) and np.all(np.diff(xi) > 0)
    # moved is the fitted field applied to all of Y; on the kept points it is the fit's T(Y_K)
    np.testing.assert_allclose(np.asarray(r.moved), np.asarray(r.transform(case.Y)), atol=1e-10)
    assert np.isfinite(float(r.objective))
    # different seeds keep different points; the same seed the same ones
    r2 = acpd.register(case.X, case.Y, downsample=acpd.Downsample(120, seed=1), max_iter=40)
    assert not np.array_equal(np.asarray(r2.y_index), yi)
    np.testing.assert_array_equal(np.asarray(acpd.register(case.X, case.Y, downsample=120,
                                                           max_iter=40).y_index), yi)
    # it registers: the moved full set lands much closer to the truth than Y was (at 250 of 300
    # points; at 120 of 300 the independent subsamples are too sparse for this deformation and
    # the point RMSE, 0.20, exceeds the unregistered 0.10 -- see the README)
    r = acpd.register(case.X, case.Y, downsample=250)
    before = np.sqrt(np.mean(np.sum((case.Y - case.X_clean) ** 2, 1)))
    after = np.sqrt(np.mean(np.sum((np.asarray(r.moved) - case.X_clean) ** 2, 1)))
    assert after < 0.5 * before


def test_downsample_at_least_the_size_changes_nothing(case):
    a = acpd.register(case.X, case.Y, max_iter=30)
    b = acpd.register(case.X, case.Y, max_iter=30, downsample=300)
    assert b.y_index is None and b.x_index is None
    np.testing.assert_array_equal(np.asarray(a.moved), np.asarray(b.moved))


def test_subsample_skips_weight_zero_points():
    w = jnp.asarray(np.r_[np.zeros(50), np.ones(30), np.zeros(20)])
    idx = np.asarray(subsample_indices(jax.random.PRNGKey(0), w, 25))
    assert np.all((idx >= 50) & (idx < 80)) and len(np.unique(idx)) == 25
    idx = np.asarray(subsample_indices(jax.random.PRNGKey(0), w, 40))  # more than the real 30
    assert set(range(50, 80)) <= set(idx.tolist())


@pytest.mark.slow
def test_downsample_under_jit_vmap_and_rigid(case):
    Xs = jnp.stack([jnp.asarray(case.X), jnp.asarray(case.X[::-1])])
    f = jax.jit(jax.vmap(lambda X: acpd.register(X, case.Y, downsample=100, max_iter=20).moved))
    out = f(Xs)
    assert out.shape == (2,) + case.Y.shape and np.all(np.isfinite(np.asarray(out)))
    r = acpd.register(case.X, case.Y, transform="rigid", downsample=100, max_iter=30)
    np.testing.assert_allclose(np.asarray(r.moved),
                               float(r.s) * case.Y @ np.asarray(r.R).T + np.asarray(r.t),
                               atol=1e-10)


def test_downsample_validation(case):
    for bad in (1, 0, 2.5, True):
        with pytest.raises(ValueError, match="downsample"):
            acpd.register(case.X, case.Y, downsample=bad)
    with pytest.raises(ValueError, match="seed"):
        acpd.register(case.X, case.Y, downsample=acpd.Downsample(50, seed=1.5))
    with pytest.raises(ValueError, match="low_rank"):
        acpd.register(case.X, case.Y, downsample=50, low_rank=60)
