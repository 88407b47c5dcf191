"""Registration under a shape-model prior on held-out partial faces (face50).

A shape model is built (``shape_model.build_shape_model``: batched registration of the template,
Procrustes, PCA) from 40 of the 50 CPD faces; each of the other 10 is seen only partially -- the
points on one side of a random plane, a ``--visible`` fraction of the face -- with rotated
anisotropic noise.  Methods, each scored by the RMSE over *every* vertex of the held-out face
(the unseen part included) against the noise-free face:

* ``before``: the template itself (no registration);
* ``nonrigid``: ``register(X, template)`` with defaults (non-rigid CPD, anisotropic noise);
* ``mean``: the model's mean placed in the template's frame (no registration);
* ``prior``: ``register(X, model.mean, transform=ShapeModelTransform(model, n_modes=k))``,
  defaults (anisotropic noise);
* ``prior-iso``: the same with ``noise="isotropic"``;
* ``partial``, ``partial-iso``: ``prior`` / ``prior-iso`` with ``Starts(init="partial")`` (also
  starting from placements of the scan over parts of the mean);
* oracles, for scale: the mean at the truth's best similarity (``mean@pose``) and the truth's
  best k-mode approximation (``k-modes@pose``), both computed from the full noise-free face;
* ``nonrigid+3lm``, ``prior+3lm``, ``prior-iso+3lm``: the same registrations with three
  landmarks, scan points spread over the visible part with their model points (as a user
  marks them), variance ``--landmark-alpha``;
* the pose known: a second model from the same registrations of the 40 faces, in the frame
  they share (``model_from_correspondences(br.result.moved, template, frame="shared")``, as
  ``build_shape_model(..., frame="shared")`` builds it: no Procrustes, so the modes carry the
  faces' own pose variation), ``mean-shared`` its mean (no registration), ``known-pose`` /
  ``known-pose-iso``: ``ShapeModelTransform(shared, n_modes=k, pose=False)`` with anisotropic
  / isotropic noise -- only b is fitted, the scan being in the faces' frame.

Prints one row per case, then the medians and the ratios the issue's targets name
(prior / nonrigid, prior / mean, prior / prior-iso), for the pose estimated and known.

    python benchmarks/shape_prior.py                 # 10 faces x 3 views, 40 % visible
    python benchmarks/shape_prior.py --visible 0.3 0.4 0.5 --views 2

Needs ../shared/data/cpd/face50 (the CPD face set); exits with a message without it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets  # noqa: E402
from aniso_cpd_jax import shape_model as sm  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "cpd" / "face50"


def rms(A, B):
    return float(np.sqrt(np.mean(np.sum((np.asarray(A) - np.asarray(B)) ** 2, axis=1))))


def partial_view(face, visible, rng, stds):
    """The points of ``face`` on one side of a random plane (a ``visible`` fraction), with
    anisotropic noise of ``stds`` along random axes; returns (points, their vertex indices)."""
    v = rng.standard_normal(3)
    v /= np.linalg.norm(v)
    proj = (face - face.mean(0)) @ v
    keep = np.argsort(-proj)[: max(8, int(round(visible * len(face))))]
    R = datasets.random_rotation(3, rng)
    noise = datasets.anisotropic_noise(len(keep), stds, rotation=R, seed=int(rng.integers(1 << 30)))
    return face[keep] + noise, keep


def three_landmarks(X, keep, alpha):
    """Three scan points spread over the visible part (farthest-point picks) with their model
    points (the template's vertex order is the faces'), as a user marks them."""
    pick = [0]
    for _ in range(2):
        d = np.min(np.linalg.norm(X[:, None] - X[pick][None], axis=2), axis=1)
        pick.append(int(np.argmax(d)))
    return acpd.Landmarks(keep[pick], pick, alpha=alpha)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--visible", type=float, nargs="+", default=[0.4],
                    help="visible fractions of each held-out face (default 0.4)")
    ap.add_argument("--views", type=int, default=3, help="random views per face and fraction")
    ap.add_argument("--n-modes", type=int, default=20, help="modes of the prior (default 20)")
    ap.add_argument("--noise", type=float, nargs=3, default=[0.01, 0.01, 0.05],
                    help="noise standard deviations along random axes (face RMS radius ~1.05)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--landmark-alpha", type=float, default=1e-3,
                    help="the landmarks' variance (the faces' squared units; default 1e-3)")
    a = ap.parse_args(argv)
    if not (DATA / "X.txt").exists():
        print(f"needs the CPD face set at {DATA} (not found)")
        return 0
    template = np.loadtxt(DATA / "X.txt")
    faces = [np.loadtxt(DATA / f"Y_{k:02d}.txt") for k in range(1, 51)]
    rng = np.random.default_rng(a.seed)
    train = [f[rng.permutation(len(f))] for f in faces[:40]]  # raw scans: no point order
    t0 = time.perf_counter()
    model, br = sm.build_shape_model(train, template, beta=2.0, lam=2.0, max_iter=80, tol=1e-6)
    print(f"shape model from 40 faces: {model.n_modes} modes, first 5 explain "
          f"{float(jnp.sum(model.explained_variance_ratio[:5])):.3f}; built in "
          f"{time.perf_counter() - t0:.1f} s (converged {int(np.sum(br.converged))}/40)")
    # the same registrations' correspondences, kept in the faces' shared frame
    shared = sm.model_from_correspondences(br.result.moved, template, frame="shared",
                                           register_options=model.register_options)
    known = sm.ShapeModelTransform(shared, n_modes=a.n_modes, pose=False)
    # the mean in the template's frame: the similarity taking it onto the template
    s0, R0, t0_ = sm.procrustes(model.mean, jnp.asarray(template))
    mean_tf = np.asarray(s0 * model.mean @ R0.T + t0_)
    spec = sm.ShapeModelTransform(model, n_modes=a.n_modes)
    partial = acpd.Starts(init="partial")
    cols = ["before", "nonrigid", "mean", "prior", "prior-iso", "partial", "partial-iso",
            "mean@pose", "k-modes@pose",
            "nonrigid+3lm", "prior+3lm", "prior-iso+3lm", "mean-shared", "known-pose",
            "known-pose-iso"]
    rows = []
    print(f"{'face':>4} {'vis':>4} {'view':>4} " + " ".join(f"{c:>13}" for c in cols)
          + f" {'b_maha':>7} {'s':>6}")
    times = {"nonrigid": [], "prior": [], "prior-iso": [], "partial": [], "known-pose": []}
    for i in range(40, 50):
        truth = faces[i]
        s1, R1, t1 = sm.procrustes(model.mean, jnp.asarray(truth))
        oracle_mean = np.asarray(s1 * model.mean @ R1.T + t1)
        oracle_k = np.asarray(model.approximate(jnp.asarray(truth), a.n_modes))
        for vis in a.visible:
            for v in range(a.views):
                X, keep = partial_view(truth, vis, rng, np.asarray(a.noise))
                lm = three_landmarks(X, keep, a.landmark_alpha)
                tt = time.perf_counter()
                r_nr = acpd.register(X, template)
                r_nr.moved.block_until_ready()
                times["nonrigid"].append(time.perf_counter() - tt)
                tt = time.perf_counter()
                r_p = acpd.register(X, model.mean, transform=spec)
                r_p.moved.block_until_ready()
                times["prior"].append(time.perf_counter() - tt)
                tt = time.perf_counter()
                r_i = acpd.register(X, model.mean, transform=spec, noise="isotropic")
                r_i.moved.block_until_ready()
                times["prior-iso"].append(time.perf_counter() - tt)
                tt = time.perf_counter()
                r_pp = acpd.register(X, model.mean, transform=spec, starts=partial)
                r_pp.moved.block_until_ready()
                times["partial"].append(time.perf_counter() - tt)
                r_pi = acpd.register(X, model.mean, transform=spec, noise="isotropic",
                                     starts=partial)
                tt = time.perf_counter()
                r_k = acpd.register(X, shared.mean, transform=known)
                r_k.moved.block_until_ready()
                times["known-pose"].append(time.perf_counter() - tt)
                r_ki = acpd.register(X, shared.mean, transform=known, noise="isotropic")
                with_lm = [acpd.register(X, template, landmarks=lm),
                           acpd.register(X, model.mean, transform=spec, landmarks=lm),
                           acpd.register(X, model.mean, transform=spec, noise="isotropic",
                                         landmarks=lm)]
                row = [rms(template, truth), rms(r_nr.moved, truth), rms(mean_tf, truth),
                       rms(r_p.moved, truth), rms(r_i.moved, truth), rms(r_pp.moved, truth),
                       rms(r_pi.moved, truth), rms(oracle_mean, truth),
                       rms(oracle_k, truth)] + [rms(r.moved, truth) for r in with_lm] + \
                    [rms(shared.mean, truth), rms(r_k.moved, truth), rms(r_ki.moved, truth)]
                rows.append(row)
                print(f"{i + 1:>4} {vis:>4.2f} {v:>4} " + " ".join(f"{x:>13.4f}" for x in row)
                      + f" {float(r_p.mahalanobis):>7.2f} {float(r_p.s):>6.3f}")
                sys.stdout.flush()
    R = np.asarray(rows)
    fr = np.repeat(np.tile(np.asarray(a.visible, float), 10), a.views)
    for vis in a.visible:
        S = R[fr == vis]
        med = np.median(S, axis=0)
        print(f"median {vis:>4.2f}    " + " ".join(f"{x:>13.4f}" for x in med))
        c = {k: med[j] for j, k in enumerate(cols)}
        j = {k: i for i, k in enumerate(cols)}
        print(f"  {vis:.0%} visible, ratios of medians: prior / nonrigid "
              f"{c['prior'] / c['nonrigid']:.3f}, prior / mean {c['prior'] / c['mean']:.3f}, "
              f"prior / prior-iso {c['prior'] / c['prior-iso']:.3f}; prior better than nonrigid "
              f"in {int(np.sum(S[:, j['prior']] < S[:, j['nonrigid']]))} of {len(S)}, than the "
              f"mean in {int(np.sum(S[:, j['prior']] < S[:, j['mean']]))}")
        print(f"  init='partial': partial / nonrigid {c['partial'] / c['nonrigid']:.3f}, / mean "
              f"{c['partial'] / c['mean']:.3f}, / partial-iso "
              f"{c['partial'] / c['partial-iso']:.3f}, partial-iso / mean "
              f"{c['partial-iso'] / c['mean']:.3f}; partial better than the mean in "
              f"{int(np.sum(S[:, j['partial']] < S[:, j['mean']]))}, partial-iso in "
              f"{int(np.sum(S[:, j['partial-iso']] < S[:, j['mean']]))} of {len(S)}")
        print(f"  with 3 landmarks: prior+3lm / nonrigid {c['prior+3lm'] / c['nonrigid']:.3f}, "
              f"/ nonrigid+3lm {c['prior+3lm'] / c['nonrigid+3lm']:.3f}, / mean "
              f"{c['prior+3lm'] / c['mean']:.3f}, / prior-iso+3lm "
              f"{c['prior+3lm'] / c['prior-iso+3lm']:.3f}; better than the mean in "
              f"{int(np.sum(S[:, j['prior+3lm']] < S[:, j['mean']]))} of {len(S)}")
        print(f"  pose known (shared-frame model): known-pose / nonrigid "
              f"{c['known-pose'] / c['nonrigid']:.3f}, / mean {c['known-pose'] / c['mean']:.3f}, "
              f"/ mean-shared {c['known-pose'] / c['mean-shared']:.3f}, / known-pose-iso "
              f"{c['known-pose'] / c['known-pose-iso']:.3f}; better than the mean in "
              f"{int(np.sum(S[:, j['known-pose']] < S[:, j['mean']]))} and than mean-shared in "
              f"{int(np.sum(S[:, j['known-pose']] < S[:, j['mean-shared']]))} of {len(S)}")
    print("seconds per registration (median, warm after the first): "
          + ", ".join(f"{k} {np.median(v[1:] if len(v) > 1 else v):.3f}" for k, v in times.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
