"""Command line: ``python -m aniso_cpd_jax demo`` and ``python -m aniso_cpd_jax register X.txt Y.txt``.

The CLI (unlike the library) may switch JAX to float64: it does so unless ``--float32`` is given.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

__all__ = ["main", "demo"]


def _angle_deg(u, v) -> float:
    c = abs(float(np.dot(u, v)) / (np.linalg.norm(u) * np.linalg.norm(v)))
    return float(np.degrees(np.arccos(min(1.0, c))))


def demo(n: int = 1000, seed: int = 0, out: str | None = "demo.png", stds=(0.01, 0.01, 0.05),
         beta: float = 2.0, lam: float = 2.0, file=sys.stdout) -> dict:
    """Generate a 3-D shape, deform it, add rotated anisotropic noise, register it with the
    isotropic and the anisotropic noise model, print a table and (optionally) write a figure.

    Returns {noise model: RegistrationResult} plus the synthetic case under key "case".
    """
    import jax

    from . import datasets
    from .api import register

    R = datasets.rotation_from_euler(0.6, -0.4, 0.9)
    case = datasets.synthetic_case(n, stds=stds, seed=seed, shape="blob", noise_rotation=R)
    true_std, true_axes = np.linalg.eigh(case.cov)
    true_std = np.sqrt(true_std)
    major_true = true_axes[:, -1]
    p = lambda *a: print(*a, file=file)  # noqa: E731
    dtype = "float64" if jax.config.jax_enable_x64 else "float32"
    p(f"aniso_cpd_jax demo: generated 3-D blob, M = N = {n}, smooth non-rigid deformation,")
    p(f"rotated anisotropic noise with std {tuple(stds)} (x shape RMS radius), {dtype}, "
      f"beta={beta}, lam={lam}")
    p(f"true noise std (ascending): {np.array2string(true_std, precision=4)}")
    p("")
    hdr = (f"{'noise model':<12} {'RMSE to truth':>13} {'est. noise std (ascending)':>28} "
           f"{'major-axis err':>14} {'iters':>5} {'cold s':>7} {'warm s':>7}")
    p(hdr)
    p("-" * len(hdr))
    results = {}
    for noise in ("isotropic", "anisotropic"):
        t0 = time.perf_counter()
        res = register(case.X, case.Y, noise=noise, beta=beta, lam=lam)
        jax.block_until_ready(res.moved)
        cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = register(case.X, case.Y, noise=noise, beta=beta, lam=lam)
        jax.block_until_ready(res.moved)
        warm = time.perf_counter() - t0
        mv = np.asarray(res.moved, dtype=float)
        rmse = float(np.sqrt(np.mean(np.sum((mv - case.X_clean) ** 2, axis=1))))
        est_std, est_axes = res.noise_axes
        est_std = np.asarray(est_std, dtype=float)
        ang = "n/a" if noise == "isotropic" else f"{_angle_deg(np.asarray(est_axes)[:, -1], major_true):.2f} deg"
        p(f"{noise:<12} {rmse:>13.5f} {np.array2string(est_std, precision=4):>28} {ang:>14} "
          f"{int(res.n_iter):>5d} {cold:>7.2f} {warm:>7.2f}")
        results[noise] = res
    r_iso = np.sqrt(np.mean(np.sum((np.asarray(results['isotropic'].moved) - case.X_clean) ** 2, 1)))
    r_an = np.sqrt(np.mean(np.sum((np.asarray(results['anisotropic'].moved) - case.X_clean) ** 2, 1)))
    p("")
    p(f"anisotropic / isotropic RMSE = {r_an / r_iso:.3f}")
    if out:
        try:
            from .plot import plot_registration

            plot_registration(case.X, case.Y, {f"{k} (RMSE {np.sqrt(np.mean(np.sum((np.asarray(v.moved) - case.X_clean) ** 2, 1))):.4f})": v
                                               for k, v in results.items()},
                              path=out, truth=case.X_clean,
                              title="CPD with isotropic vs anisotropic noise (colour: error to truth)")
            p(f"figure written to {out}")
        except ImportError:
            p("matplotlib not installed: no figure (pip install '.[plot]')")
    results["case"] = case
    return results


def _register_files(args) -> int:
    from .api import register

    X = np.loadtxt(args.X, ndmin=2)
    Y = np.loadtxt(args.Y, ndmin=2)
    res = register(X, Y, transform=args.transform, noise=args.noise, beta=args.beta, lam=args.lam,
                   w=args.w, max_iter=args.max_iter, tol=args.tol,
                   normalize=not args.no_normalize, low_rank=args.low_rank)
    np.savetxt(args.out, np.asarray(res.moved))
    print(f"n_iter={int(res.n_iter)} converged={bool(res.converged)} objective={float(res.objective):.6g}")
    print("cov =\n" + np.array2string(np.asarray(res.cov), precision=6))
    print(f"moved points written to {args.out}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="aniso-cpd", description=__doc__)
    ap.add_argument("--float32", action="store_true", help="run in float32 (default float64)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("demo", help="built-in example: isotropic vs anisotropic noise model")
    d.add_argument("--n", type=int, default=1000)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--out", default="demo.png", help="figure path ('' for none)")
    r = sub.add_parser("register", help="register Y.txt onto X.txt (one point per line)")
    r.add_argument("X")
    r.add_argument("Y")
    r.add_argument("--out", default="moved.txt")
    r.add_argument("--transform", default="nonrigid")
    r.add_argument("--noise", default="anisotropic")
    r.add_argument("--beta", type=float, default=2.0)
    r.add_argument("--lam", type=float, default=2.0)
    r.add_argument("--w", type=float, default=0.0)
    r.add_argument("--max-iter", type=int, default=150)
    r.add_argument("--tol", type=float, default=1e-5)
    r.add_argument("--low-rank", type=int, default=None)
    r.add_argument("--no-normalize", action="store_true")
    args = ap.parse_args(argv)

    import jax

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    if args.cmd == "demo":
        demo(n=args.n, seed=args.seed, out=args.out or None)
        return 0
    return _register_files(args)


if __name__ == "__main__":
    raise SystemExit(main())
