"""Success rate against the rotation angle: plain non-rigid, rigid then non-rigid (chained), the
joint ``transform="rigid+nonrigid"`` model (also started from the principal-axes alignments,
``starts=Starts(init="pca")``), and landmarks as a rescue.

    python benchmarks/large_rotations.py              # 7 angles x 12 seeds (about 20 minutes)
    python benchmarks/large_rotations.py --quick      # 4 angles x 3 seeds

Data (generated here): a 3-D blob (a bumpy sphere stretched to axes 1 : 0.7 : 0.45, so that
no rotation maps it onto itself), M = N = 300, deformed by a smooth random field (amplitude
0.15 of its RMS radius), rotated by the angle about a random axis, plus rotated anisotropic noise
(standard deviations 0.01, 0.01, 0.03).  A registration succeeds when the RMSE of the moved
model to the noise-free truth is below 0.05 (the deformation alone is 0.15; a converged success
sits at the noise level, about 0.01).  Landmarks: 4 model points chosen at random with their
true partners, ``Landmarks(..., alpha=1e-4)`` (X's units^2).  Default options otherwise
(anisotropic noise, beta = lam = 2).  Writes benchmarks/results/large_rotations.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import rmse  # noqa: E402

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets  # noqa: E402

THRESH = 0.05


def case(seed: int, angle: float, n: int = 300):
    c = datasets.rotated_case(seed, angle, n)
    rng = np.random.default_rng(1000 + seed)
    rng.standard_normal(3)  # the draw of the rotation axis inside rotated_case
    lm = np.sort(rng.choice(n, 4, replace=False))
    return c.X, c.Y, c.truth, lm


METHODS = ("nonrigid", "rigid, then nonrigid", "rigid+nonrigid", "rigid+nonrigid, init='pca'",
           "nonrigid + 4 landmarks", "rigid+nonrigid + 4 landmarks")


def run(method, X, Y, lm):
    lmk = dict(landmarks=acpd.Landmarks(lm, lm, alpha=1e-4))
    if method == "nonrigid":
        return acpd.register(X, Y).moved
    if method == "rigid, then nonrigid":
        r = acpd.register(X, Y, transform="rigid")
        return acpd.register(X, np.asarray(r.moved)).moved
    if method == "rigid+nonrigid":
        return acpd.register(X, Y, transform="rigid+nonrigid").moved
    if method == "rigid+nonrigid, init='pca'":
        return acpd.register(X, Y, transform="rigid+nonrigid",
                             starts=acpd.Starts(init="pca")).moved
    if method == "nonrigid + 4 landmarks":
        return acpd.register(X, Y, **lmk).moved
    return acpd.register(X, Y, transform="rigid+nonrigid", **lmk).moved


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 angles x 3 seeds")
    ap.add_argument("--seeds", type=int, default=12)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "large_rotations.md"))
    a = ap.parse_args(argv)
    angles = (0, 60, 120, 180) if a.quick else (0, 30, 60, 90, 120, 150, 180)
    seeds = range(3 if a.quick else a.seeds)
    t0 = time.perf_counter()
    errs = {m: {ang: [] for ang in angles} for m in METHODS}
    secs = {m: 0.0 for m in METHODS}
    for ang in angles:
        for s in seeds:
            X, Y, truth, lm = case(s, ang)
            for m in METHODS:
                t = time.perf_counter()
                errs[m][ang].append(rmse(run(m, X, Y, lm), truth))
                secs[m] += time.perf_counter() - t
        print(f"angle {ang:3d} done ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    n = len(seeds)
    lines = [f"Success rate (RMSE to the truth < {THRESH}) over {n} seeds per angle; median RMSE "
             "in brackets.  `python benchmarks/large_rotations.py"
             f"{' --quick' if a.quick else ''}`, {time.perf_counter() - t0:.0f} s.", "",
             "| method | " + " | ".join(f"{ang}°" for ang in angles) + " | s / registration |",
             "|---|" + "---|" * len(angles) + "---|"]
    for m in METHODS:
        cells = []
        for ang in angles:
            e = np.asarray(errs[m][ang])
            cells.append(f"{int(np.sum(e < THRESH))}/{n} ({np.median(e):.3f})")
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {secs[m] / (n * len(angles)):.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(text)


if __name__ == "__main__":
    main()
