"""Refactoring check: the results of a fixed set of configurations, saved before a change of the
code's structure and compared after it.

    python benchmarks/equivalence.py --save /tmp/before.npz      # on the old code
    python benchmarks/equivalence.py --check /tmp/before.npz     # on the new code

Each configuration (every transform x noise model, the starts and their options, downsample and
refine, landmarks, per-point covariances, low rank, the local E-step, padding, a batch, the
progress callback and both gradient modes) runs in float64 on a small generated case; the saved
arrays are the moved points, Sigma, the objective, the iteration count, the posterior sums, the
chosen start, new points through ``transform`` and (for the gradient rows) a loss and its
gradient.  ``--check`` prints the largest difference of every configuration and fails (exit 1)
when one exceeds ``--atol`` (default 1e-12) or a configuration is missing.  A configuration may
give the new spelling of its options (``new``): ``--check`` then runs both spellings.

Results depend on the machine's floating-point kernels: save and check on the same machine.
"""

from __future__ import annotations

import argparse
import sys
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets  # noqa: E402

N = 120


def _case(seed=0, n=N):
    return datasets.synthetic_case(n, stds=(0.01, 0.02, 0.05), seed=seed)


def _rotated(seed=0):
    return datasets.rotated_case(seed=seed, angle=120.0, n=N)


def _arrays(res, Z):
    out = {"moved": res.moved, "cov": res.cov, "objective": res.objective,
           "n_iter": res.n_iter, "P1": res.P1, "Pt1": res.Pt1, "start": res.start,
           "start_objectives": res.start_objectives, "T(Z)": res.transform(Z)}
    return {k: np.asarray(v, float) for k, v in out.items()}


def _options():
    """name -> (case builder, keyword options of today's spelling)."""
    lm = (np.array([0, 7, 19, 33]), np.array([0, 7, 19, 33]))
    lmc = (np.array([0, 7, 19]), np.array([0, 7, 19]), np.array([1.0, 0.5, 2.0]))
    rng = np.random.default_rng(0)
    A = rng.normal(size=(N, 3, 3)) * 0.02
    covs = np.einsum("nij,nkj->nik", A, A)
    cfg = {}
    for t in acpd.TRANSFORMS:
        for nz in acpd.NOISES:
            cfg[f"{t}/{nz}"] = (_case, dict(transform=t, noise=nz))
    cfg.update({
        "starts=cold": (_case, dict(starts=("cold",))),
        "starts=isotropic,iso_iters=5": (_case, dict(starts=("isotropic",), iso_iters=5)),
        "iso_iters=0": (_case, dict(iso_iters=0)),
        "select=objective": (_case, dict(select="objective")),
        "starts_strategy=vmap": (_case, dict(starts_strategy="vmap")),
        "rigid init=pca": (_rotated, dict(transform="rigid", init="pca")),
        "rigid+nonrigid init=pca isotropic": (_rotated, dict(transform="rigid+nonrigid",
                                                             noise="isotropic", init="pca")),
        "downsample=80": (_case, dict(downsample=80, seed=3)),
        "downsample=80 refine=5": (_case, dict(downsample=80, refine=5)),
        "downsample=80 landmarks": (_case, dict(downsample=80, landmarks=lm)),
        "landmarks nonrigid": (_case, dict(landmarks=lm)),
        "landmarks rigid confidence alpha": (_case, dict(transform="rigid", landmarks=lmc,
                                                         landmark_alpha=1e-4)),
        "x_cov (N,) nonrigid": (_case, dict(x_cov=np.full(N, 1e-4))),
        "x_cov (N,d,d) rigid": (_case, dict(transform="rigid", x_cov=covs)),
        "x_cov landmarks low_rank": (_case, dict(x_cov=np.full(N, 1e-4), landmarks=lm,
                                                 low_rank=20)),
        "low_rank=20": (_case, dict(low_rank=20)),
        "rigid+nonrigid low_rank=20": (_case, dict(transform="rigid+nonrigid", low_rank=20)),
        "estep=local": (_case, dict(estep="local")),
        "estep=local block=32": (_case, dict(estep="local", block=32)),
        "w=0.1": (_case, dict(w=0.1)),
        "order=paper": (_case, dict(order="paper")),
        "rigid scale=False": (_case, dict(transform="rigid", scale=False)),
        "normalize=False": (_case, dict(normalize=False)),
        "block=32": (_case, dict(block=32)),
        "pad_to=bucket": (_case, dict(pad_to="bucket")),
        "max_iter=20 tol=0": (_case, dict(max_iter=20, tol=0.0)),
    })
    assert len(cfg) >= 30
    return cfg


def _new_spelling():
    """The configurations whose options have a newer spelling (option objects): name -> the
    new keywords.  Empty on code that predates them."""
    if not hasattr(acpd, "Starts"):
        return {}
    S, D, E, L = acpd.Starts, acpd.Downsample, acpd.EStep, acpd.Landmarks
    lm = (np.array([0, 7, 19, 33]), np.array([0, 7, 19, 33]))
    return {
        "starts=isotropic,iso_iters=5": dict(starts=S(names="isotropic", warm_iters=5)),
        "iso_iters=0": dict(starts=S(warm_iters=0)),
        "select=objective": dict(starts=S(select="objective")),
        "starts_strategy=vmap": dict(starts=S(strategy="vmap")),
        "rigid init=pca": dict(transform="rigid", starts=S(init="pca")),
        "rigid+nonrigid init=pca isotropic": dict(transform="rigid+nonrigid", noise="isotropic",
                                                  starts=S(init="pca")),
        "downsample=80": dict(downsample=D(80, seed=3)),
        "downsample=80 refine=5": dict(downsample=D(80, refine=5)),
        "downsample=80 landmarks": dict(downsample=D(80), landmarks=L(*lm)),
        "landmarks rigid confidence alpha": dict(
            transform="rigid", landmarks=L(np.array([0, 7, 19]), np.array([0, 7, 19]),
                                           np.array([1.0, 0.5, 2.0]), alpha=1e-4)),
        "estep=local block=32": dict(estep=E("local", block=32)),
        "block=32": dict(estep=E(block=32)),
    }


def run_all(only=None):
    out = {}
    Z = np.asarray(_case().Y[:9]) + 0.01
    new = _new_spelling()
    for name, (mk, kw) in _options().items():
        if only and only not in name:
            continue
        c = mk()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            res = acpd.register(c.X, c.Y, **kw)
        out[name] = _arrays(res, Z)
        if name in new:  # the same configuration in the new spelling, against the same baseline
            with warnings.catch_warnings():
                warnings.simplefilter("error", DeprecationWarning)
                out[name + " [new spelling]"] = _arrays(acpd.register(c.X, c.Y, **new[name]), Z)
        print(f"ran {name}", flush=True)
    if only is None or "callback" in only:
        c = _case()
        res = acpd.register(c.X, c.Y, callback=lambda *a: None)
        out["callback (chunked programs)"] = _arrays(res, Z)
    if only is None or "batch" in only:
        cs = [_case(seed=s, n=n) for s, n in ((0, 100), (1, 120), (2, 110))]
        br = acpd.register_batch([c.X for c in cs], [c.Y for c in cs], max_iter=60)
        for i in range(3):
            out[f"batch item {i}"] = _arrays(br[i], Z)
    if only is None or "grad" in only:
        c = _case(n=80)
        for mode in ("implicit", "unrolled"):
            for t in ("nonrigid", "rigid"):
                def loss(X, beta):
                    r = acpd.register(X, c.Y, transform=t, beta=beta, max_iter=40,
                                      grad_mode=mode)
                    return jnp.sum(r.moved ** 2) + jnp.trace(r.cov)
                v, (gX, gb) = jax.value_and_grad(loss, argnums=(0, 1))(jnp.asarray(c.X), 2.0)
                out[f"grad {mode} {t}"] = {"loss": np.asarray(v), "dX": np.asarray(gX),
                                           "dbeta": np.asarray(gb)}
    return out


def _flat(out):
    return {f"{k}::{f}": v for k, d in out.items() for f, v in d.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", metavar="FILE.npz", help="run every configuration and save")
    g.add_argument("--check", metavar="FILE.npz", help="run every configuration and compare")
    ap.add_argument("--atol", type=float, default=1e-12, help="largest difference allowed")
    ap.add_argument("--only", default=None, help="run the configurations whose name has this")
    a = ap.parse_args(argv)
    out = _flat(run_all(a.only))
    if a.save:
        np.savez(a.save, **out)
        print(f"saved {len({k.split('::')[0] for k in out})} configurations to {a.save}")
        return 0
    ref = dict(np.load(a.check))
    names = sorted({k.split("::")[0] for k in ref} | {k.split("::")[0] for k in out})
    bad = 0
    for n in names:
        base = n.replace(" [new spelling]", "")
        keys = [k for k in ref if k.startswith(base + "::")]
        if a.only and a.only not in n:
            continue
        mine = [k.replace(base + "::", n + "::", 1) for k in keys]
        if not keys or any(k not in out for k in mine):
            print(f"MISSING  {n}")
            bad += 1
            continue
        diff = max(float(np.max(np.abs(out[m] - ref[k]), initial=0.0))
                   for k, m in zip(keys, mine))
        ok = diff <= a.atol
        bad += not ok
        print(f"{'ok     ' if ok else 'DIFFERS'}  {diff:9.2e}  {n}")
    print(f"{len(names) - bad}/{len(names)} configurations equal to {a.atol:g}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
