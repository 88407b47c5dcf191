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


@pytest.mark.slow
def test_downsample_maps_every_model_point_through_the_fit(case):
    r = acpd.register(case.X, case.Y, downsample=120, max_iter=40)
    yi, xi = np.asarray(r.y_index), np.asarray(r.x_index)
    assert r.moved.shape == case.Y.shape and r.P1.shape == (120,) and r.Pt1.shape == (120,)
    assert len(np.unique(yi)) == 120 and np.all(np.diff(yi) > 0) and np.all(np.diff(xi) > 0)
    # moved is the fitted field applied to all of Y
    np.testing.assert_allclose(np.asarray(r.moved), np.asarray(r.transform(case.Y)), atol=1e-10)
    # on the kept points it is the fit's T(Y_K): an independent registration of the kept sets
    # alone (normalize=False, so both runs share the frame) moves them to the same places
    rn = acpd.register(case.X, case.Y, downsample=120, max_iter=40, normalize=False)
    yk, xk = np.asarray(rn.y_index), np.asarray(rn.x_index)
    direct = acpd.register(case.X[xk], case.Y[yk], max_iter=40, normalize=False)
    assert int(direct.n_iter) == int(rn.n_iter)
    np.testing.assert_allclose(np.asarray(rn.moved)[yk], np.asarray(direct.moved), atol=1e-10)
    np.testing.assert_allclose(np.asarray(rn.cov), np.asarray(direct.cov), rtol=1e-10)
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


def test_subsample_is_the_same_draw_in_float32_and_float64():
    """The kept points do not depend on the points' type (the draw is made in float32), so a
    float32 registration is comparable with its float64 reference."""
    w = np.ones(500)
    key = jax.random.PRNGKey(3)
    i32 = np.asarray(subsample_indices(key, jnp.asarray(w, jnp.float32), 100))
    i64 = np.asarray(subsample_indices(key, jnp.asarray(w, jnp.float64), 100))
    np.testing.assert_array_equal(i32, i64)
    assert len(np.unique(i64)) == 100


@pytest.mark.slow
def test_downsample_under_jit_vmap_and_rigid(case):
    Xs = jnp.stack([jnp.asarray(case.X), jnp.asarray(case.X[::-1])])
    reg = lambda X: acpd.register(X, case.Y, downsample=100, max_iter=20)  # noqa: E731

    def fields(X):
        r = reg(X)
        return r.moved, r.cov, r.y_index, r.x_index

    out = jax.jit(jax.vmap(fields))(Xs)
    assert out[0].shape == (2,) + case.Y.shape
    # each vmapped item is that registration run alone: the same kept points, moved points and
    # Sigma (measured: moved to 3.8e-14, Sigma to 3.8e-14 of its largest entry; bounds 1e-12,
    # ~25x above)
    for i in range(2):
        r = reg(Xs[i])
        np.testing.assert_array_equal(np.asarray(out[2][i]), np.asarray(r.y_index))
        np.testing.assert_array_equal(np.asarray(out[3][i]), np.asarray(r.x_index))
        np.testing.assert_allclose(np.asarray(out[0][i]), np.asarray(r.moved), rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(out[1][i]), np.asarray(r.cov), rtol=0,
                                   atol=1e-12 * float(np.abs(np.asarray(r.cov)).max()))
    # the two items registered different observed subsets (X reversed, the same indices): the
    # check compares two different runs (their moved points differ by up to 0.33)
    assert np.abs(np.asarray(out[0][0]) - np.asarray(out[0][1])).max() > 1e-2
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
