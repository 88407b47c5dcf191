"""``init="partial"``: starts from placements of X over parts of Y, for an X that covers only
part of Y (a partial scan).

* the regions: K anchors spread over Y, each region the anchor's n nearest model points (n
  the smaller set's size), and a candidate puts its region's centroid and RMS radius onto X's;
* a scan of a third of a shape, rotated and shifted: the identity start slides onto the sets'
  centroids and misses the pose, the placements recover it;
* the option is refused where the transform has no pose, and names its starts.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax.options import PARTIAL_ANCHORS, PARTIAL_SIGMA
from aniso_cpd_jax.transforms.rigid import RigidParams, partial_candidates, partial_regions

PARTIAL = acpd.Starts(init="partial")


def _partial_scan(seed=0, n=400, keep=140, angle=25.0, noise=0.005):
    """Y a blob, X its ``keep`` points on one side of a random plane, rotated about a random
    axis, shifted and perturbed: (X, Y, R, t)."""
    rng = np.random.default_rng(seed)
    Y = datasets.make_shape("blob", n, seed=seed)
    v = rng.standard_normal(3)
    side = np.argsort(-(Y - Y.mean(0)) @ (v / np.linalg.norm(v)))[:keep]
    R = datasets.rotation_about_axis(rng.standard_normal(3), angle)
    t = np.array([0.3, -0.2, 0.1])
    X = Y[side] @ R.T + t + noise * rng.standard_normal((keep, 3))
    return X, Y, R, t


def test_regions_and_placements():
    rng = np.random.default_rng(3)
    Y = jnp.asarray(rng.standard_normal((60, 3)))
    yw = jnp.ones(60).at[7].set(0.0)  # a weight-0 (padded) point is never an anchor or counted
    # X: exactly the region of Y's point nearest its mean (the first anchor), scaled and moved
    my = jnp.mean(Y, axis=0)
    first = int(jnp.argmin(jnp.where(yw > 0, jnp.sum((Y - my) ** 2, 1), jnp.inf)))
    d2 = np.asarray(jnp.where(yw > 0, jnp.sum((Y - Y[first]) ** 2, 1), jnp.inf))
    near = np.argsort(d2)[:20]
    X = 0.5 * Y[near] + jnp.asarray([1.0, 2.0, -1.0])
    xw = jnp.ones(20)
    mx, rx, cs, rs = partial_regions(X, Y, xw, yw, 5)
    assert cs.shape == (5, 3) and rs.shape == (5,)
    np.testing.assert_allclose(cs[0], jnp.mean(Y[near], axis=0), atol=1e-12)
    np.testing.assert_allclose(mx, jnp.mean(X, axis=0), atol=1e-12)
    # the anchors are spread out: each region's centre differs from the others'
    D = np.linalg.norm(np.asarray(cs)[:, None] - np.asarray(cs)[None], axis=2)
    assert np.min(D[~np.eye(5, dtype=bool)]) > 0.1
    p0 = RigidParams(R=jnp.eye(3), s=jnp.ones(()), t=jnp.zeros(3))
    cands = partial_candidates(p0, X, Y, xw, yw, scale=True)
    assert len(cands) == 1 + PARTIAL_ANCHORS and cands[0] is p0
    c1 = cands[1]  # the first anchor's region lands exactly on X (centroid and size)
    moved = c1.s * (Y[near] @ c1.R.T) + c1.t
    np.testing.assert_allclose(moved, X, atol=1e-12)
    held = partial_candidates(p0, X, Y, xw, yw, scale=False)[1]  # s held: the centroid only
    assert float(held.s) == 1.0
    np.testing.assert_allclose(jnp.mean(Y[near], 0) + held.t, jnp.mean(X, 0), atol=1e-12)
    assert 0 < PARTIAL_SIGMA < 1


@pytest.mark.slow
@pytest.mark.parametrize("scale", [True, False])
def test_partial_scan_pose_recovered(scale):
    X, Y, R, t = _partial_scan()
    base = acpd.register(X, Y, transform="rigid", scale=scale)
    res = acpd.register(X, Y, transform="rigid", scale=scale, starts=PARTIAL)
    err = lambda r: (float(np.abs(np.asarray(r.R) - R).max()),  # noqa: E731
                     float(np.abs(np.asarray(r.t) - t).max()))
    assert min(err(base)) > 0.05, err(base)  # the identity start misses the pose
    assert max(err(res)) < 5e-3, err(res)
    assert abs(float(res.s) - 1.0) < 5e-3
    assert len(res.starts) == 1 + PARTIAL_ANCHORS and "+part" in res.start_name
    assert float(res.objective) <= float(np.min(np.asarray(res.start_objectives))) + 1e-9
    assert float(res.objective) < float(base.objective)


@pytest.mark.slow
def test_partial_under_jit_matches_eager():
    X, Y, _, _ = _partial_scan(seed=0, n=200, keep=70)
    kw = dict(transform="rigid", starts=PARTIAL, max_iter=40)
    eager = acpd.register(X, Y, **kw)
    jitted = jax.jit(lambda X, Y: acpd.register(X, Y, **kw).moved)(jnp.asarray(X), jnp.asarray(Y))
    np.testing.assert_allclose(jitted, eager.moved, atol=1e-9)


@pytest.mark.slow
def test_partial_with_padding_equals_unpadded():
    """Weight-0 padding points (``pad_to``, the command line's default) are never anchors nor
    counted in a region, so the placements and the result are the unpadded run's."""
    X, Y, _, _ = _partial_scan(seed=0, n=150, keep=53)
    kw = dict(transform="rigid", starts=PARTIAL, max_iter=40)
    a = acpd.register(X, Y, **kw)
    b = acpd.register(X, Y, pad_to="bucket", **kw)
    assert b.start_name == a.start_name
    np.testing.assert_allclose(b.R, a.R, atol=1e-9)
    np.testing.assert_allclose(b.t, a.t, atol=1e-9)
    np.testing.assert_allclose(b.moved, a.moved, atol=1e-9)


def test_the_command_line_offers_it():
    from aniso_cpd_jax.cli import build_parser

    args = build_parser().parse_args([
        "register", "a.txt", "b.txt", "-o", "c.txt", "--init", "partial"])
    assert args.init == "partial"


def test_partial_refused_without_a_pose():
    X, Y, _, _ = _partial_scan(n=60, keep=20)
    with pytest.raises(ValueError, match="init"):
        acpd.register(X, Y, starts=PARTIAL)  # non-rigid: no pose to place
    with pytest.raises(ValueError, match="init"):
        acpd.register(X, Y, transform="affine", starts=PARTIAL)
