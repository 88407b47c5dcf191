"""Option objects: they check themselves when built, the plain forms and the option objects give
the same program and result, and the keywords of earlier versions warn, naming the new spelling,
and give the same result."""

from __future__ import annotations

import warnings

import jax
import numpy as np
import pytest

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax.api import DEPRECATED


@pytest.fixture(scope="module")
def case():
    return datasets.synthetic_case(90, stds=(0.01, 0.02, 0.05), seed=4)


@pytest.mark.parametrize("build,field", [
    (lambda: acpd.Starts(names=("cold", "warm")), "starts"),
    (lambda: acpd.Starts(names=()), "starts"),
    (lambda: acpd.Starts(names=("cold", "cold")), "starts"),
    (lambda: acpd.Starts(names=3), "starts"),
    (lambda: acpd.Starts(warm_iters=-1), "warm_iters"),
    (lambda: acpd.Starts(warm_iters=2.5), "warm_iters"),
    (lambda: acpd.Starts(names="isotropic", warm_iters=0), "warm_iters"),
    (lambda: acpd.Starts(strategy="pmap"), "strategy"),
    (lambda: acpd.Starts(select="aic"), "select"),
    (lambda: acpd.Starts(init="random"), "init"),
    (lambda: acpd.Downsample(1), "downsample"),
    (lambda: acpd.Downsample(True), "downsample"),
    (lambda: acpd.Downsample(100, seed=1.5), "seed"),
    (lambda: acpd.Downsample(100, refine=-1), "refine"),
    (lambda: acpd.EStep("sparse"), "estep"),
    (lambda: acpd.EStep(block=0), "block"),
    (lambda: acpd.EStep(bound=0.0), "bound"),
    (lambda: acpd.EStep(bound=float("inf")), "bound"),
    (lambda: acpd.Landmarks([0], [0], alpha=0.0), "alpha"),
    (lambda: acpd.Landmarks([0], [0], alpha=float("nan")), "alpha"),
])
def test_a_bad_value_fails_when_built_naming_its_field(build, field):
    with pytest.raises(ValueError, match=field):
        build()


def test_option_objects_are_static_and_hashable():
    """Starts, Downsample and EStep are static options of the compiled program: equal objects
    hash equal (one compilation serves them); a string is one start."""
    assert acpd.Starts(names="cold") == acpd.Starts(names=("cold",))
    assert hash(acpd.Starts(names=["cold"])) == hash(acpd.Starts(names=("cold",)))
    assert hash(acpd.Downsample(50, seed=1)) == hash(acpd.Downsample(50, seed=1))
    assert acpd.EStep("local", block=64) != acpd.EStep("local")
    lm = acpd.Landmarks(np.array([0, 1]), np.array([2, 3]), alpha=1e-4)
    assert len(jax.tree_util.tree_leaves(lm)) == 3  # a pytree: indices and alpha are traced


def _same(a, b):
    for f in ("moved", "cov", "objective", "n_iter", "start"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))


@pytest.mark.slow  # the deprecated spellings' quick tests below check the same objects
def test_plain_forms_equal_the_objects(case):
    X, Y = case.X, case.Y
    _same(acpd.register(X, Y, starts=("cold",)), acpd.register(X, Y, starts=acpd.Starts("cold")))
    _same(acpd.register(X, Y, downsample=60), acpd.register(X, Y, downsample=acpd.Downsample(60)))
    _same(acpd.register(X, Y, estep="local"), acpd.register(X, Y, estep=acpd.EStep("local")))
    lm = (np.array([0, 5, 9]), np.array([0, 5, 9]))
    _same(acpd.register(X, Y, landmarks=lm), acpd.register(X, Y, landmarks=acpd.Landmarks(*lm)))


@pytest.mark.parametrize("old,new", [
    (dict(iso_iters=4), dict(starts=acpd.Starts(warm_iters=4))),
    (dict(starts=("isotropic",), iso_iters=4, select="objective", starts_strategy="vmap"),
     dict(starts=acpd.Starts(("isotropic",), warm_iters=4, select="objective", strategy="vmap"))),
    (dict(transform="rigid", init="pca", max_iter=30),
     dict(transform="rigid", starts=acpd.Starts(init="pca"), max_iter=30)),
    (dict(downsample=60, seed=2, refine=3), dict(downsample=acpd.Downsample(60, seed=2, refine=3))),
    (dict(block=16), dict(estep=acpd.EStep(block=16))),
    (dict(landmarks=([0, 4], [0, 4]), landmark_alpha=1e-4),
     dict(landmarks=acpd.Landmarks([0, 4], [0, 4], alpha=1e-4))),
])
def test_earlier_keywords_warn_and_equal_the_new_spelling(case, old, new):
    with pytest.warns(DeprecationWarning) as rec:
        a = acpd.register(case.X, case.Y, **old)
    for k in old:
        if k in DEPRECATED:
            arg, cls, field = DEPRECATED[k]
            assert any(f"{k}=" in str(w.message) and f"{arg}=aniso_cpd_jax.{cls.__name__}"
                       f"({field}=" in str(w.message) for w in rec), (k, [str(w.message) for w in rec])
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        b = acpd.register(case.X, case.Y, **new)
    _same(a, b)


def test_earlier_keywords_beside_an_object_and_unknown_keywords_fail(case):
    X, Y = case.X, case.Y
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="iso_iters"):
        acpd.register(X, Y, starts=acpd.Starts(), iso_iters=3)
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="refine"):
        acpd.register(X, Y, refine=3)  # refine without downsample
    with pytest.raises(TypeError, match="unexpected keyword argument 'iso_iter'"):
        acpd.register(X, Y, iso_iter=3)


@pytest.mark.slow
def test_register_batch_takes_the_same_objects(case):
    c2 = datasets.synthetic_case(80, seed=5)
    Xs, Ys = [case.X, c2.X], [case.Y, c2.Y]
    lm = [acpd.Landmarks([0, 3], [0, 3], alpha=1e-4), acpd.Landmarks([1], [1], alpha=1e-3)]
    br = acpd.register_batch(Xs, Ys, starts=acpd.Starts("cold"), landmarks=lm, max_iter=40)
    for i in range(2):
        one = acpd.register(Xs[i], Ys[i], starts=acpd.Starts("cold"), landmarks=lm[i],
                            max_iter=40)
        np.testing.assert_allclose(np.asarray(br[i].moved), np.asarray(one.moved), atol=1e-9)
    with pytest.warns(DeprecationWarning, match="landmark_alpha"):
        old = acpd.register_batch(Xs, Ys, starts=("cold",), max_iter=40,
                                  landmarks=[([0, 3], [0, 3]), ([1], [1])],
                                  landmark_alpha=np.array([1e-4, 1e-3]))
    for i in range(2):
        np.testing.assert_array_equal(np.asarray(old[i].moved), np.asarray(br[i].moved))
