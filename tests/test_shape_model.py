"""Statistical shape model: batched template registration + GPA + PCA.

On a generated family with 3 known modes (datasets.shape_family) and, when present, on the 50
deformed faces of ../shared/data/cpd/face50 (ground-truth correspondences: row i of every Y_k is
row i of X).
"""

import os
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_shared, shared_file

from aniso_cpd_jax import datasets
from aniso_cpd_jax import shape_model as sm


def _rms(A, B):
    return float(jnp.sqrt(jnp.mean(jnp.sum((A - B) ** 2, axis=1))))


def test_procrustes_recovers_similarity():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((30, 3))
    R = datasets.random_rotation(3, rng)
    B = 1.7 * A @ R.T + np.array([0.3, -1.0, 2.0])
    s, Rh, t = sm.procrustes(jnp.asarray(A), jnp.asarray(B))
    np.testing.assert_allclose(s, 1.7, rtol=1e-12)
    np.testing.assert_allclose(Rh, R, atol=1e-12)
    np.testing.assert_allclose(t, [0.3, -1.0, 2.0], atol=1e-12)


def test_model_from_correspondences_is_alignment_then_pca():
    """The alignment and PCA steps alone: the Procrustes frame equals generalised Procrustes
    followed by PCA; the shared frame is PCA of the shapes as given."""
    fam = datasets.shape_family(10, n=40, seed=1, rotate=0.1)
    C = jnp.asarray(fam.truth)
    m = sm.model_from_correspondences(C, fam.template, n_modes=4)
    aligned, _, _ = sm.generalized_procrustes(C)
    mean, modes, var, total = sm.pca(aligned, 4)
    np.testing.assert_allclose(m.mean, mean, atol=1e-12)
    np.testing.assert_allclose(m.variances, var, rtol=1e-12)
    np.testing.assert_allclose(m.scores, jnp.einsum("kmd,smd->sk", modes, aligned - mean),
                               atol=1e-12)
    assert m.frame == "procrustes" and m.n_modes == 4
    sh = sm.model_from_correspondences(C, fam.template, frame="shared")
    np.testing.assert_allclose(sh.mean, C.mean(0), atol=1e-12)
    np.testing.assert_array_equal(np.asarray(sh.aligned), np.asarray(C))
    with pytest.raises(ValueError, match="frame"):
        sm.model_from_correspondences(C, fam.template, frame="none")


def _family_check():
    fam = datasets.shape_family(22, n=80, seed=2, rotate=0.1, stds=(0.15, 0.1, 0.06), noise=0.005)
    train, test = fam.shapes[:18], fam.shapes[18:]
    model, br = sm.build_shape_model(train, fam.template, beta=2.0, lam=2.0, max_iter=100)
    assert bool(np.all(np.asarray(br.converged)))
    evr = np.asarray(model.explained_variance_ratio)
    # the three known modes carry (almost) all the variation, in the right proportions
    assert evr[:3].sum() > 0.99 and evr[3] < 0.005, evr[:5]
    true = fam.stds**2 / np.sum(fam.stds**2)
    assert np.all(np.abs(np.sort(evr[:3])[::-1] - np.sort(true)[::-1]) < 0.12), (evr[:3], true)
    # the first three model scores determine the true coefficients (R^2 of a linear fit)
    A = np.c_[np.asarray(model.scores[:, :3]), np.ones(len(train))]
    Ct = fam.coefficients[:18]
    coef, *_ = np.linalg.lstsq(A, Ct, rcond=None)
    r2 = 1 - ((A @ coef - Ct) ** 2).sum(0) / ((Ct - Ct.mean(0)) ** 2).sum(0)
    assert np.all(r2 > 0.97), r2
    # held-out shapes: reconstruction error falls with the number of modes, to the noise level at 3
    errs = []
    for X in test:
        C = model.correspond(jnp.asarray(X))
        errs.append([_rms(model.approximate(C, k), C) for k in range(5)])
    errs = np.mean(errs, axis=0)
    assert np.all(np.diff(errs) <= 1e-12), errs
    assert errs[3] < 0.2 * errs[0] and errs[3] < 0.01, errs
    # reconstruct from coefficients in the aligned frame, and round-trip the alignment
    b = model.project(C, 3)
    a, sRt = model.align(C)
    np.testing.assert_allclose(model.reconstruct(b, sRt), model.approximate(C, 3), atol=1e-12)


def _face50_check():
    template = load_shared("cpd/face50/X.txt")
    faces = [load_shared(f"cpd/face50/Y_{k:02d}.txt") for k in range(1, 51)]
    sub = np.arange(0, template.shape[0], 3)  # 131 of 392 points: keeps the test quick
    rng = np.random.default_rng(0)
    # the registration sees shuffled faces; the truth for template point m is face[m]
    shuffled = [f[sub][rng.permutation(len(sub))] for f in faces]
    train, test = slice(0, 40), slice(40, 50)
    # one vmapped batch of 40 registrations (this stalled in jaxlib's batched LAPACK before
    # aniso_cpd_jax.linalg; see tests/test_batch.py::test_vmapped_3d_batch_does_not_deadlock)
    model, br = sm.build_shape_model(shuffled[train], template[sub], beta=2.0, lam=2.0, max_iter=80,
                                     tol=1e-6)
    C = np.asarray(br.result.moved)
    corr_err = np.mean([_rms(C[i], faces[i][sub]) for i in range(40)])
    spread = np.mean([_rms(faces[i][sub], template[sub]) for i in range(40)])
    # docs/benchmarks.md: 7.4e-5 against 0.27 RMS between template and face (measured here:
    # 6.9e-5, with XLA's optimisations on or off); bound 1.5e-4, 2x the documented figure
    assert corr_err < 1.5e-4 and spread > 0.25, (corr_err, spread)
    # the model's leading modes carry the variance the true correspondences have
    truth_model = sm.pca(sm.generalized_procrustes(jnp.asarray(np.stack([f[sub] for f in faces[:40]])))[0])
    evr_true = np.asarray(truth_model[2] / truth_model[3])
    evr = np.asarray(model.explained_variance_ratio)
    # docs/benchmarks.md: the first five ratios are identical to three decimals to the truth's
    # (measured: 5.3e-7 at most, 1.2e-6 on the sum of the first three); bound 1e-5 on each of
    # the five, ~20x above (and far inside the documented 5e-4)
    assert np.abs(evr[:5] - evr_true[:5]).max() < 1e-5, (evr[:5], evr_true[:5])
    assert abs(evr[:3].sum() - evr_true[:3].sum()) < 1e-5, (evr[:5], evr_true[:5])
    errs = []
    for X in shuffled[test]:
        Cc = model.correspond(jnp.asarray(X))
        errs.append([_rms(model.approximate(Cc, k), Cc) for k in (0, 1, 3, 10)])
    errs = np.mean(errs, axis=0)
    assert np.all(np.diff(errs) < 0), errs
    assert errs[-1] < 0.5 * errs[0], errs


def _run_isolated(name, timeout=240):
    """Run a check in a fresh process with a time limit: a stall of the batched registrations (as
    jaxlib's batched LAPACK once caused, see aniso_cpd_jax.linalg) fails the test instead of
    hanging the suite."""
    code = ("import sys; sys.path.insert(0, 'tests'); import jax; "
            "jax.config.update('jax_enable_x64', True); import test_shape_model as t; t.%s()" % name)
    root = Path(__file__).resolve().parents[1]
    try:
        p = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True,
                           timeout=timeout, env=dict(os.environ))
    except subprocess.TimeoutExpired:
        pytest.fail(f"{name}: did not finish in {timeout} s (stalled batched registration?)")
    assert p.returncode == 0, p.stderr[-4000:]


@pytest.mark.slow
def test_generated_family_modes_and_reconstruction():
    _run_isolated("_family_check")


@pytest.mark.slow
def test_face50_shape_model():
    shared_file("cpd/face50/X.txt")
    _run_isolated("_face50_check")
