"""``Starts(coarse=K)``: the starts run on K points of each set, and the chosen fit continues on
all points as one start (with CPD's isotropic phase again when the coarse choice was its
isotropic fallback)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference, rmse

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax.options import COARSE_FROM, COARSE_SIZE, resolve_coarse


@pytest.fixture(scope="module")
def case():
    return datasets.synthetic_case(400, stds=(0.005, 0.005, 0.03), seed=0)


@pytest.fixture(scope="module")
def iso_case():
    """Isotropic noise, and 480 of 500 points kept: the coarse choice is the isotropic (CPD)
    fallback.  (A smaller share breaks so many one-to-one pairs that the sampling spread looks
    anisotropic and the coarse fit keeps the full Sigma; at full resolution that spread is
    gone.)"""
    return datasets.synthetic_case(500, stds=(0.04, 0.04, 0.04), seed=3)


def test_coarse_option_checks_and_resolution():
    for bad in (1, 0, -5, 2.5, True, "big", (300,)):
        with pytest.raises(ValueError, match="coarse"):
            acpd.Starts(coarse=bad)
    auto = acpd.Starts()
    assert auto.coarse == "auto"
    big, small = COARSE_FROM, COARSE_FROM - 1
    assert resolve_coarse(auto, big, big, 2) == COARSE_SIZE
    assert resolve_coarse(auto, 3 * big, big, 2) == COARSE_SIZE
    # "auto" needs several starts, both sets large, no downsample and a model that allows it
    assert resolve_coarse(auto, big, big, 1) is None
    assert resolve_coarse(auto, big, small, 2) is None
    assert resolve_coarse(auto, small, big, 2) is None
    assert resolve_coarse(auto, big, big, 2, downsample=acpd.Downsample(2000)) is None
    assert resolve_coarse(auto, big, big, 2, why_not="with a geodesic kernel") is None
    assert resolve_coarse(auto, big, big, 2, n_landmarks=COARSE_SIZE + 1) is None
    assert resolve_coarse(auto, big, big, 2, low_rank=COARSE_SIZE + 1) is None
    assert resolve_coarse(auto, big, big, 2, low_rank=100) == COARSE_SIZE
    assert resolve_coarse(acpd.Starts(coarse=None), big, big, 2) is None
    # an explicit K runs whenever a set is larger than K, and says why it cannot
    k = acpd.Starts(coarse=300)
    assert resolve_coarse(k, 400, 200, 1) == 300
    assert resolve_coarse(k, 300, 300, 2) is None
    with pytest.raises(ValueError, match="coarse: not with downsample"):
        resolve_coarse(k, 400, 400, 2, downsample=acpd.Downsample(200))
    with pytest.raises(ValueError, match="coarse: not supported with a geodesic kernel"):
        resolve_coarse(k, 400, 400, 2, why_not="with a geodesic kernel")
    with pytest.raises(ValueError, match="landmarks: 301 distinct"):
        resolve_coarse(k, 400, 400, 2, n_landmarks=301)


@pytest.mark.slow
def test_coarse_start_continues_the_chosen_fit_on_all_points(case):
    """The coarse stage is ``downsample=K``'s registration; the full-resolution stage is one
    start from its choice, i.e. ``Downsample(K, refine=max_iter)`` when that choice is an
    anisotropic fit.  Every model point is moved and the statistics are all points'."""
    kw = dict(max_iter=40, low_rank=30)
    ds = acpd.register(case.X, case.Y, downsample=300, **kw)
    assert not bool(ds.isotropic_fallback)  # else the comparison below would not apply
    r = acpd.register(case.X, case.Y, starts=acpd.Starts(coarse=300), **kw)
    ref = acpd.register(case.X, case.Y, downsample=acpd.Downsample(300, refine=40), **kw)
    assert int(r.coarse_n_iter) == int(ds.n_iter) == int(ref.coarse_n_iter)
    np.testing.assert_allclose(float(r.coarse_objective), float(ds.objective), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(r.moved), np.asarray(ref.moved), atol=1e-10)
    assert int(r.n_iter) == int(ref.n_iter)
    np.testing.assert_array_equal(np.asarray(r.start_iters), np.asarray(ds.start_iters))
    M, N = case.Y.shape[0], case.X.shape[0]
    assert r.moved.shape == (M, 3) and r.P1.shape == (M,) and r.Pt1.shape == (N,)
    h = np.asarray(r.history)[: int(r.n_iter)]
    assert np.all(np.diff(h) <= 1e-9 * np.abs(h[1:]))
    np.testing.assert_allclose(np.asarray(r.transform(case.Y)), np.asarray(r.moved), atol=1e-10)
    # closer to the truth than the coarse fit alone
    assert rmse(r.moved, case.X_clean) < rmse(ds.moved, case.X_clean)


@pytest.mark.slow
def test_coarse_fallback_lands_on_full_resolution_cpd(iso_case):
    """When the coarse choice is the isotropic fallback, the full-resolution stage runs CPD's
    isotropic update until it converges and chooses between that fixed point and the
    anisotropic fit after it, as the starts do at full resolution: under isotropic noise the
    result is CPD's full-resolution fit, where a plain ``refine`` would return an anisotropic
    one."""
    X, Y = iso_case.X, iso_case.Y
    kw = dict(tol=1e-7, max_iter=300)
    assert bool(acpd.register(X, Y, downsample=480, **kw).isotropic_fallback)
    r = acpd.register(X, Y, starts=acpd.Starts(coarse=480), **kw)
    cpd = acpd.register(X, Y, noise="isotropic", **kw)
    assert bool(r.isotropic_fallback) and r.coarse_n_iter is not None
    ev = np.linalg.eigvalsh(np.asarray(r.cov))
    assert ev[-1] / ev[0] == pytest.approx(1.0, abs=1e-12)
    assert float(r.objective) == pytest.approx(float(r.fallback_objective), rel=1e-12)
    assert rmse(r.moved, cpd.moved) < 1e-2 * rmse(cpd.moved, iso_case.X_clean)
    plain = acpd.register(X, Y, downsample=acpd.Downsample(480, refine=300), **kw)
    ev_p = np.linalg.eigvalsh(np.asarray(plain.cov))
    assert ev_p[-1] / ev_p[0] > 1.01  # (its isotropic_fallback is the coarse stage's)


@pytest.mark.slow
def test_coarse_start_under_jit_vmap_and_grad(case):
    """The same numbers eagerly, under jit and batched; the implicit gradient is the
    full-resolution fixed point's (central differences)."""
    kw = dict(max_iter=40, low_rank=30, starts=acpd.Starts(coarse=300))
    X, Y = jnp.asarray(case.X), jnp.asarray(case.Y)
    eager = acpd.register(X, Y, **kw)
    jitted = jax.jit(lambda X: acpd.register(X, Y, **kw).moved)(X)
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(eager.moved), atol=1e-10)
    X2 = X + 0.01 * jnp.asarray(np.random.default_rng(5).normal(size=X.shape))
    b = acpd.register_batch(jnp.stack([X, X2]), Y, **kw)
    np.testing.assert_allclose(np.asarray(b[0].moved), np.asarray(eager.moved), atol=1e-9)
    np.testing.assert_allclose(np.asarray(b[1].moved),
                               np.asarray(acpd.register(X2, Y, **kw).moved), atol=1e-9)
    gkw = dict(kw, tol=1e-12, max_iter=600)
    wts = jnp.asarray(np.random.default_rng(2).normal(size=case.Y.shape))
    V = jnp.asarray(np.random.default_rng(1).normal(size=X.shape))

    def f(X):
        return jnp.sum(wts * acpd.register(X, Y, **gkw).moved)

    g = float(jnp.sum(jax.grad(f)(X) * V))
    fd = float(central_difference(f, X, V, 1e-5))
    np.testing.assert_allclose(g, fd, rtol=1e-4)


@pytest.mark.slow
def test_coarse_start_progress_between_chunks(case):
    """register(callback=...) reports the full-resolution stage as its own phase and returns the
    one program's numbers."""
    phases, calls = [], []

    class Rec:
        def __call__(self, it, E, std):
            calls.append((len(phases), it))

        def phase(self, name):
            phases.append(name)

    kw = dict(max_iter=30, low_rank=30, starts=acpd.Starts(coarse=300))
    r1 = acpd.register(case.X, case.Y, callback=Rec(), **kw)
    r0 = acpd.register(case.X, case.Y, **kw)
    for f in ("moved", "cov", "objective", "history", "P1"):
        np.testing.assert_allclose(np.asarray(getattr(r1, f)), np.asarray(getattr(r0, f)),
                                   atol=1e-12, err_msg=f)
    assert int(r1.coarse_n_iter) == int(r0.coarse_n_iter)
    assert phases == ["compiling", "start 1/2 'cold'", "start 2/2 'isotropic'",
                      "compiling the full-resolution stage", "all points", "finishing"]
    fine = [it for k, it in calls if k == 5]
    assert fine and fine == sorted(set(fine)) and fine[-1] == int(r0.n_iter) - 1


def test_padding_keeps_auto_per_stage_unless_it_flips():
    """pad_to: "auto" stays undecided (each stage of a coarse or downsampled run chooses for its
    own sizes) unless the padded sizes would choose otherwise than the real ones."""
    from aniso_cpd_jax.api import _estep_unflipped
    from aniso_cpd_jax.estep_local import resolve_estep, resolve_nystrom

    auto = acpd.EStep()
    assert _estep_unflipped(auto, (12000, 12000), (12288, 12288), 3) == auto
    assert _estep_unflipped(auto, (20000, 20000), (20480, 20480), 3) == auto
    real, padded = (7900, 7900), (8192, 8192)
    assert resolve_estep("auto", *real, 3) != resolve_estep("auto", *padded, 3)  # a flip
    assert _estep_unflipped(auto, real, padded, 3).kind == resolve_estep("auto", *real, 3)
    real, padded = (15900, 15900), (16384, 16384)
    assert resolve_nystrom(None, "local", *real) != resolve_nystrom(None, "local", *padded)
    e = _estep_unflipped(auto, real, padded, 3)
    assert e.kind == "auto" and e.nystrom == resolve_nystrom(None, "local", *real)
    fixed = acpd.EStep(kind="dense")
    assert _estep_unflipped(fixed, real, padded, 3) == fixed


@pytest.mark.slow  # compile-heavy; the quick suite's time
def test_coarse_start_padded_equals_unpadded(case):
    """pad_to with a coarse start (as the command line runs it): the same result to rounding."""
    X, Y = case.X, case.Y[:380]
    kw = dict(max_iter=25, low_rank=30, starts=acpd.Starts(coarse=300))
    r0 = acpd.register(X, Y, **kw)
    r1 = acpd.register(X, Y, pad_to="bucket", **kw)
    assert r1.moved.shape == (380, 3) and r0.coarse_n_iter is not None
    assert int(r1.coarse_n_iter) == int(r0.coarse_n_iter) and int(r1.n_iter) == int(r0.n_iter)
    for f in ("moved", "cov"):
        np.testing.assert_allclose(np.asarray(getattr(r1, f)), np.asarray(getattr(r0, f)),
                                   atol=1e-10, err_msg=f)
