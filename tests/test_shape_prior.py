"""Registration under a shape-model prior (``shape_model.ShapeModelTransform``).

The closed-form M-steps' stationarity (grad Q = 0 for every noise model, with landmarks and
per-point covariances) is in ``test_mstep_table.py``; here: the fit itself against known
shapes, the limits that reduce it to another model (no variance: the similarity of the mean,
i.e. rigid CPD), new points, saving, padding, jit/vmap/grad, and the boundary's errors.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import assert_nonincreasing, central_difference, rmse

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax import shape_model as sm
from aniso_cpd_jax.datasets import rotation_about_axis
from aniso_cpd_jax.result import describe_result


def _model(n_train=24, n=70, seed=3):
    """A shape model from the noise-free shapes of a generated family (exact correspondence),
    and the family (the shapes after ``n_train`` are held out)."""
    fam = datasets.shape_family(n_shapes=n_train + 4, n=n, n_modes=3, stds=(0.2, 0.12, 0.06),
                                seed=seed)
    model = sm.model_from_correspondences(jnp.asarray(fam.truth[:n_train]), fam.template,
                                          n_modes=6)
    return model, fam


def _scan(truth, seed, angle=8.0, scale=1.7, noise=(0.004, 0.004, 0.02)):
    rng = np.random.default_rng(seed)
    R = rotation_about_axis(rng.standard_normal(3), angle)
    target = scale * truth @ R.T + np.array([0.2, -0.1, 0.3])
    Rn = datasets.random_rotation(3, rng)
    X = target + datasets.anisotropic_noise(len(truth), np.asarray(noise) * scale, rotation=Rn,
                                            seed=seed)
    return X[rng.permutation(len(X))], target


@pytest.fixture(scope="module")
def model_fam():
    return _model()


def test_fits_held_out_shapes_near_the_models_best(model_fam):
    """A held-out shape, posed and scanned with anisotropic noise: the fitted shape is within
    1.6x of the model's best 3-mode approximation of the truth (an oracle that sees the
    noise-free points in order), and far better than the mean at its best pose."""
    model, fam = model_fam
    spec = sm.ShapeModelTransform(model, n_modes=3)
    for i, seed in ((24, 0), (25, 1)):
        X, target = _scan(fam.truth[i], seed)
        res = acpd.register(X, model.mean, transform=spec)
        assert_nonincreasing(res)
        assert int(res.status) == 0
        oracle = np.asarray(model.approximate(jnp.asarray(target), 3))
        s, R, t = sm.procrustes(model.mean, jnp.asarray(target))
        mean_posed = np.asarray(s * model.mean @ R.T + t)
        e, e_k, e_mean = (rmse(res.moved, target), rmse(oracle, target),
                          rmse(mean_posed, target))
        assert e < 1.6 * e_k + 0.01 and e < 0.5 * e_mean, (i, e, e_k, e_mean)
        # the coefficients: those of the truth's projection (the same modes, the same units)
        b_true = np.asarray(model.project(jnp.asarray(target), 3))
        np.testing.assert_allclose(np.asarray(res.b), b_true, atol=0.15 * np.abs(b_true).max())
        assert float(res.mahalanobis) == pytest.approx(
            float(np.sqrt(np.sum(np.asarray(res.b) ** 2 / np.asarray(model.variances[:3])))),
            rel=1e-12)
        # the pose: the scan's scale in the original frames (mean unit size -> target's)
        assert float(res.s) == pytest.approx(float(s), rel=0.05)


@pytest.mark.slow  # compile-heavy; the quick suite's time
def test_without_variance_it_is_rigid_cpd_on_the_mean(model_fam):
    """Prior variances -> 0 hold b at 0: the result is the similarity of the mean that
    ``transform="rigid"`` finds (an independent model and M-step), to rounding."""
    model, fam = model_fam
    X, _ = _scan(fam.truth[24], 2)
    frozen = sm.ShapeModel(mean=model.mean, modes=model.modes, variances=model.variances * 1e-40,
                           total_variance=model.total_variance, template=model.template,
                           scores=model.scores, aligned=model.aligned)
    spec = sm.ShapeModelTransform(frozen, n_modes=3)
    for noise in ("isotropic", "anisotropic"):
        a = acpd.register(X, model.mean, transform=spec, noise=noise, starts=("cold",))
        b = acpd.register(X, model.mean, transform="rigid", noise=noise, starts=("cold",))
        assert np.abs(np.asarray(a.b)).max() < 1e-15
        np.testing.assert_allclose(np.asarray(a.moved), np.asarray(b.moved), atol=1e-10)
        np.testing.assert_allclose(np.asarray(a.cov), np.asarray(b.cov), rtol=1e-8, atol=1e-14)
        assert int(a.n_iter) == int(b.n_iter)


@pytest.mark.slow
def test_new_points_inverse_save_and_padding(model_fam, tmp_path):
    model, fam = model_fam
    X, _ = _scan(fam.truth[25], 3)
    spec = sm.ShapeModelTransform(model, n_modes=3)
    res = acpd.register(X, model.mean, transform=spec, starts=("cold",))
    # the model's own points move exactly as the fit; new points by the interpolated field
    np.testing.assert_allclose(np.asarray(res.transform(model.mean)), np.asarray(res.moved),
                               atol=1e-12)
    Y_back, r = res.inverse_transform(res.moved, return_residual=True)
    np.testing.assert_allclose(np.asarray(Y_back), np.asarray(model.mean), atol=1e-9)
    assert float(jnp.max(r)) < 1e-9
    # off the model points (by 1/10 of the mean's RMS radius): the similarity of the point
    # plus a displacement close to its neighbours'
    off = 0.1 * float(jnp.sqrt(jnp.mean(jnp.sum(model.mean**2, 1)))) * np.ones(3) / np.sqrt(3)
    Z = np.asarray(model.mean)[:10] + off
    TZ = np.asarray(res.transform(Z))
    moved_off = np.asarray(res.moved)[:10] + float(res.s) * np.asarray(res.R) @ off
    step = float(res.s) * np.linalg.norm(off)
    assert np.all(np.isfinite(TZ)) and rmse(TZ, moved_off) < 0.3 * step, (rmse(TZ, moved_off),
                                                                           step)
    # saved and loaded: the same transform, coefficients and parameters
    res.save(tmp_path / "fit.npz")
    back = acpd.load_result(tmp_path / "fit.npz")
    np.testing.assert_array_equal(np.asarray(back.transform(Z)), TZ)
    np.testing.assert_array_equal(np.asarray(back.b), np.asarray(res.b))
    assert "shape_model" in describe_result(tmp_path / "fit.npz")
    # padded model and observed sets: the same registration to rounding
    pad = acpd.register(X, model.mean, transform=spec, starts=("cold",), pad_to=96)
    np.testing.assert_allclose(np.asarray(pad.moved), np.asarray(res.moved), atol=1e-12)
    np.testing.assert_allclose(np.asarray(pad.b), np.asarray(res.b), atol=1e-12)


@pytest.mark.slow
def test_landmarks_and_point_covariances_run_monotone(model_fam):
    model, fam = model_fam
    X, target = _scan(fam.truth[24], 4)
    spec = sm.ShapeModelTransform(model, n_modes=3)
    # X is shuffled: landmarks by nearest target point to three model points' truth
    t_idx = [np.argmin(np.sum((X - target[m]) ** 2, 1)) for m in (0, 20, 40)]
    r_lm = acpd.register(X, model.mean, transform=spec, starts=("cold",),
                         landmarks=acpd.Landmarks([0, 20, 40], t_idx, alpha=1e-4))
    assert_nonincreasing(r_lm)
    np.testing.assert_allclose(np.asarray(r_lm.moved)[[0, 20, 40]], X[t_idx], atol=0.05)
    r_cov = acpd.register(X, model.mean, transform=spec, starts=("cold",),
                          x_cov=np.full((len(X),), 1e-5))
    assert_nonincreasing(r_cov)
    assert rmse(r_cov.moved, target) < 0.05


@pytest.mark.slow
@pytest.mark.parametrize("pose", [True, False])
def test_jit_vmap_and_gradient(model_fam, pose):
    """A jitted, vmapped fit equals the loop of single fits; the (implicit) gradient of a loss
    of the fitted coefficients with respect to the scan equals central differences; with the
    pose estimated and held (``pose=False``: the scans unrotated, at the model's scale)."""
    model, fam = model_fam
    spec = sm.ShapeModelTransform(model, n_modes=2, pose=pose)
    kw = {} if pose else {"angle": 0.0, "scale": 1.0}
    Xs = np.stack([_scan(fam.truth[24 + k], 10 + k, **kw)[0] for k in range(2)])

    def fit(X):
        return acpd.register(X, model.mean, transform=spec, starts=("cold",), tol=1e-10,
                             max_iter=400)

    batched = jax.jit(jax.vmap(fit))(jnp.asarray(Xs))
    for k in range(2):
        one = fit(jnp.asarray(Xs[k]))
        np.testing.assert_allclose(np.asarray(batched.b[k]), np.asarray(one.b), atol=1e-9)
        np.testing.assert_allclose(np.asarray(batched.moved[k]), np.asarray(one.moved),
                                   atol=1e-9)

    def loss(X):
        return jnp.sum(fit(X).b ** 2)

    X0 = jnp.asarray(Xs[0])
    g = jax.grad(loss)(X0)
    v = jax.random.normal(jax.random.PRNGKey(0), X0.shape)
    v = v / jnp.linalg.norm(v)
    fd = float(central_difference(loss, X0, v, 1e-5))
    assert float(jnp.vdot(g, v)) == pytest.approx(fd, rel=1e-4, abs=1e-8)


def test_boundary_errors(model_fam):
    model, fam = model_fam
    X, _ = _scan(fam.truth[24], 5)
    with pytest.raises(ValueError, match="n_modes"):
        sm.ShapeModelTransform(model, n_modes=7)
    with pytest.raises(ValueError, match="n_modes"):
        sm.ShapeModelTransform(model, n_modes=0)
    with pytest.raises(ValueError, match="model"):
        sm.ShapeModelTransform(object())
    spec = sm.ShapeModelTransform(model, n_modes=2)
    with pytest.raises(ValueError, match="Y: a shape-model transform"):
        acpd.register(X, model.mean[:-1], transform=spec)
    with pytest.raises(ValueError, match="downsample"):
        acpd.register(X, model.mean, transform=spec, downsample=30)
    with pytest.raises(ValueError, match="low_rank"):
        acpd.register(X, model.mean, transform=spec, low_rank=5)
    with pytest.raises(ValueError, match="transform"):
        acpd.register(X, model.mean, transform=spec.transform_model())


def test_known_pose_fits_the_shape_in_the_models_frame(model_fam):
    """``pose=False``: the scan is in the model's frame and only b is fitted.  The similarity
    stays the identity of the original units (with register's normalisation, which moves and
    scales the two sets differently); a full view is fitted near the model's best; a partial
    view (half the points, one side) far better than the mean, which is already in place."""
    model, fam = model_fam
    truth = np.asarray(fam.truth[25])
    s1, R1, t1 = sm.procrustes(jnp.asarray(truth), model.mean)  # the truth in the model's frame
    target = np.asarray(s1 * truth @ R1.T + t1)
    rng = np.random.default_rng(7)
    X = target + datasets.anisotropic_noise(len(target), (0.004, 0.004, 0.02),
                                            rotation=datasets.random_rotation(3, rng), seed=7)
    spec = sm.ShapeModelTransform(model, n_modes=3, pose=False)
    e_k = rmse(model.approximate(jnp.asarray(target), 3), target)
    e_mean = rmse(model.mean, target)
    full = acpd.register(X[rng.permutation(len(X))], model.mean, transform=spec)
    assert_nonincreasing(full)
    np.testing.assert_allclose(np.asarray(full.R), np.eye(3), atol=1e-12)
    assert abs(float(full.s) - 1.0) < 1e-12 and float(jnp.max(jnp.abs(full.t))) < 1e-12
    assert rmse(full.moved, target) < 1.6 * e_k + 0.01, (rmse(full.moved, target), e_k)
    side = np.argsort(-(target - target.mean(0)) @ np.array([0.6, 0.8, 0.0]))[: len(X) // 2]
    part = acpd.register(X[side], model.mean, transform=spec)
    assert_nonincreasing(part)
    e_part = rmse(part.moved, target)  # over every point, the unseen half included
    assert e_part < 0.5 * e_mean and e_part < 2 * e_k + 0.01, (e_part, e_mean, e_k)


@pytest.mark.slow
def test_partial_placements_fit_a_third_of_a_shape(model_fam):
    """``Starts(init="partial")`` with the pose estimated: a third of a held-out shape, posed and
    scanned with anisotropic noise.  The placements' starts run beside the identity's (one
    program).  From the identity alone the fit slides onto the seen part and ends worse than
    the mean at its best pose; with the placements the error over every point, the unseen two
    thirds included, is a fraction of the mean's."""
    model, fam = model_fam
    spec = sm.ShapeModelTransform(model, n_modes=3)
    X, target = _scan(fam.truth[26], 3)
    side = np.argsort(-(X - X.mean(0)) @ np.array([0.8, 0.0, 0.6]))[: len(X) // 3]
    s, R, t = sm.procrustes(model.mean, jnp.asarray(target))
    e_mean = rmse(s * model.mean @ R.T + t, target)
    plain = acpd.register(X[side], model.mean, transform=spec)
    res = acpd.register(X[side], model.mean, transform=spec,
                        starts=acpd.Starts(init="partial"))
    assert len(res.starts) == 2 * 9 and "+part" in res.start_name
    assert_nonincreasing(res)
    assert rmse(plain.moved, target) > e_mean, (rmse(plain.moved, target), e_mean)
    assert rmse(res.moved, target) < 0.25 * e_mean, (rmse(res.moved, target), e_mean)


def test_known_pose_boundary(model_fam):
    model, fam = model_fam
    X, _ = _scan(fam.truth[24], 5)
    with pytest.raises(ValueError, match="pose"):
        sm.ShapeModelTransform(model, n_modes=2, pose="no")
    spec = sm.ShapeModelTransform(model, n_modes=2, pose=False)
    for init in ("pca", "partial"):
        with pytest.raises(ValueError, match="init"):
            acpd.register(X, model.mean, transform=spec, starts=acpd.Starts(init=init))


def test_shared_frame_model_boundary_and_alignment(model_fam):
    """``frame="shared"``: checked before any registration runs; such a model's alignment is
    the identity (its shapes keep the frame they share)."""
    model, fam = model_fam
    with pytest.raises(ValueError, match="frame"):
        sm.build_shape_model([fam.shapes[0]], fam.template, frame="gpa")
    shared = sm.ShapeModel(mean=model.mean, modes=model.modes, variances=model.variances,
                           total_variance=model.total_variance, template=model.template,
                           scores=model.scores, aligned=model.aligned, frame="shared")
    C = 1.3 * model.mean + 0.2
    a, (s, R, t) = shared.align(C)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(C))
    assert float(s) == 1.0 and float(jnp.abs(R - jnp.eye(3)).max()) == 0.0
    np.testing.assert_allclose(shared.approximate(C, 0), model.mean)


@pytest.mark.slow
def test_shared_frame_model_fits_partial_scans_with_a_known_pose():
    """A model built in the frame its training shapes share (no Procrustes; shuffled raw scans,
    small rotations): its mean is the average of the corresponded shapes, and held-out half
    scans in that frame are fitted with ``pose=False`` over every point far better than the
    mean, and than the same model with the pose estimated."""
    fam = datasets.shape_family(n_shapes=24, n=70, n_modes=3, stds=(0.2, 0.12, 0.06),
                                rotate=0.05, noise=0.002, seed=4)
    model, br = sm.build_shape_model(fam.shapes[:20], fam.template, frame="shared", beta=2.0,
                                     lam=2.0, max_iter=100)
    assert model.frame == "shared"
    C = np.asarray(br.result.moved)
    np.testing.assert_allclose(np.asarray(model.mean), C.mean(0), atol=1e-12)
    np.testing.assert_allclose(np.asarray(model.aligned), C, atol=1e-12)
    known = sm.ShapeModelTransform(model, n_modes=6, pose=False)
    free = sm.ShapeModelTransform(model, n_modes=6)
    e = {"known": [], "free": [], "mean": []}
    for i in range(20, 24):
        truth = np.asarray(fam.truth[i])  # point m of the truth is the template's point m
        side = np.argsort(-(truth - truth.mean(0)) @ np.array([0.0, 0.6, 0.8]))[:35]
        X = truth[side] + datasets.anisotropic_noise(35, (0.003, 0.003, 0.015), seed=i)
        e["known"].append(rmse(acpd.register(X, model.mean, transform=known).moved, truth))
        e["free"].append(rmse(acpd.register(X, model.mean, transform=free).moved, truth))
        e["mean"].append(rmse(model.mean, truth))
    med = {k: float(np.median(v)) for k, v in e.items()}
    assert med["known"] < 0.5 * med["mean"] and med["known"] < 0.5 * med["free"], e
