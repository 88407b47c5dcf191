"""Padding to size buckets against the unpadded run: ``register(pad_to="bucket")``.

    python benchmarks/padding.py            # 300 fixed, 290 moving points, float64
    python benchmarks/padding.py --n 1000

Prints, per model, the padded sizes and the largest differences from the unpadded run: moved
points, Sigma, the posterior sums P1 and the objective (relative), and whether the iteration
counts agree.  Weight-0 points change nothing in the model; what differs is the rounding of
differently shaped sums, carried through EM's iterations.
"""

from __future__ import annotations

import argparse

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets  # noqa: E402
from aniso_cpd_jax.api import bucket_size  # noqa: E402

MODELS = {
    "nonrigid, anisotropic": {},
    "rigid": {"transform": "rigid"},
    "affine, diagonal": {"transform": "affine", "noise": "diagonal"},
    "nonrigid, rank 20": {"low_rank": 20},
    "rigid+nonrigid": {"transform": "rigid+nonrigid"},
    "x_cov (isotropic 1e-4)": {"x_cov": "iso"},
}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=300)
    a = ap.parse_args()
    case = datasets.synthetic_case(a.n, stds=(0.01, 0.01, 0.05), seed=0)
    X, Y = case.X, case.Y[: a.n - a.n // 30]
    print(f"N = {len(X)} -> {bucket_size(len(X))}, M = {len(Y)} -> {bucket_size(len(Y))}; float64")
    print(f"{'model':24s} {'moved':>9s} {'Sigma':>9s} {'P1':>9s} {'E (rel)':>9s} iterations")
    for name, kw in MODELS.items():
        kw = dict(kw)
        if kw.get("x_cov") == "iso":
            kw["x_cov"] = np.full(len(X), 1e-4)
        r0 = acpd.register(X, Y, **kw)
        r1 = acpd.register(X, Y, pad_to="bucket", **kw)
        d = lambda f: float(np.max(np.abs(np.asarray(getattr(r1, f)) - np.asarray(getattr(r0, f)))))  # noqa: E731
        dE = abs(float(r1.objective) - float(r0.objective)) / abs(float(r0.objective))
        same = "same" if int(r1.n_iter) == int(r0.n_iter) else f"{int(r0.n_iter)} vs {int(r1.n_iter)}"
        print(f"{name:24s} {d('moved'):9.1e} {d('cov'):9.1e} {d('P1'):9.1e} {dE:9.1e} {same}")


if __name__ == "__main__":
    main()
