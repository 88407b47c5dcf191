"""Landmarks: the isotropic non-rigid run against an independent NumPy Extended CPD (ECPD)
iteration (the configurations of ``tests/test_landmarks.py::test_nonrigid_isotropic_equals_ecpd``).

    python benchmarks/landmarks_ecpd.py
    python benchmarks/landmarks_ecpd.py --alphas 1e-8,1e-4,1e-2 --iters 50

The data: the package's 2-D fish (60 points), a smooth deformation and anisotropic noise (the
test's ``_pair``); landmark pairs (0,0), (5,5), (17,17), (30,30), (5,5) again (counted once) and
(44,41) (a mismatched pair).  Both sides run ``iters`` EM iterations with w = 0.1,
β = λ = 2, no normalisation, float64.  Prints, for each landmark variance α, the largest
difference of the moved points, the relative difference of σ², and (to show the landmarks
matter) how far the run without landmarks lands from the ECPD answer.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import aniso_cpd_jax as acpd  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_landmarks import _pair, ecpd_reference  # noqa: E402  (the test's NumPy reference)

YI = np.array([0, 5, 17, 30, 5, 44])
XI = np.array([0, 5, 17, 30, 5, 41])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--alphas", default="1e-8,1e-2", help="landmark variances (default: the test's)")
    ap.add_argument("--iters", type=int, default=30, help="EM iterations (default 30)")
    a = ap.parse_args()
    X, Y, _, _ = _pair()
    kw = dict(noise="isotropic", normalize=False, tol=0.0, max_iter=a.iters, w=0.1)
    r0 = acpd.register(X, Y, **kw)
    print(f"{X.shape[0]} points, d = {X.shape[1]}, {a.iters} iterations, float64")
    print(f"{'alpha':>8s} {'max |moved - ECPD|':>19s} {'|sigma2 / ECPD - 1|':>20s} "
          f"{'no landmarks: max |moved - ECPD|':>33s}")
    for alpha in map(float, a.alphas.split(",")):
        T, s2 = ecpd_reference(X, Y, YI, XI, alpha, 2.0, 2.0, 0.1, a.iters)
        r = acpd.register(X, Y, landmarks=acpd.Landmarks(YI, XI, alpha=alpha), **kw)
        assert int(r.n_iter) == a.iters
        print(f"{alpha:8.0e} {np.abs(np.asarray(r.moved) - T).max():19.1e} "
              f"{abs(float(r.cov[0, 0]) / s2 - 1):20.1e} "
              f"{np.abs(np.asarray(r0.moved) - T).max():33.1e}")


if __name__ == "__main__":
    main()
