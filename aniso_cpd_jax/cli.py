"""Command line ``aniso-cpd`` (also ``python -m aniso_cpd_jax``): demo, register, transform, info.

    aniso-cpd demo                                   # built-in example, writes demo.png
    aniso-cpd register FIXED MOVING -o moved.ply --save-result fit.npz
    aniso-cpd transform fit.npz OTHER.ply -o other_moved.ply
    aniso-cpd info scan.ply

Exit codes: 0 success, 2 usage error, 1 failure (one line on stderr, no traceback).  The CLI
(unlike the library) switches JAX to float64 unless ``--float32`` is given, and turns on JAX's
persistent compilation cache (``ACPD_CACHE_DIR`` moves it; ``ACPD_CACHE_DIR=off`` disables it).
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import numpy as np

from .cache import default_cache_dir as cache_dir  # the command line's cache folder (None: off)
from .cache import enable_compile_cache
from .noise import NOISE_MODELS
from .options import Downsample, EStep, Landmarks, Starts
from .transforms import TRANSFORM_MODELS, transform_class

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
           f"{'major-axis err':>14} {'iters':>5} {'1st run s':>9} {'2nd run s':>9}")
    p(hdr)
    p("-" * len(hdr))
    results = {}
    for noise in ("isotropic", "anisotropic"):
        t0 = time.perf_counter()
        res = register(case.X, case.Y, noise=noise, beta=beta, lam=lam)
        jax.block_until_ready(res.moved)
        first = time.perf_counter() - t0  # compilation included
        t0 = time.perf_counter()
        res = register(case.X, case.Y, noise=noise, beta=beta, lam=lam)
        jax.block_until_ready(res.moved)
        again = time.perf_counter() - t0  # the compiled program reused
        mv = np.asarray(res.moved, dtype=float)
        rmse = float(np.sqrt(np.mean(np.sum((mv - case.X_clean) ** 2, axis=1))))
        est_std, est_axes = res.noise_axes
        est_std = np.asarray(est_std, dtype=float)
        ang = ("n/a" if noise == "isotropic"
               else f"{_angle_deg(np.asarray(est_axes)[:, -1], major_true):.2f} deg")
        p(f"{noise:<12} {rmse:>13.5f} {np.array2string(est_std, precision=4):>28} {ang:>14} "
          f"{int(res.n_iter):>5d} {first:>9.2f} {again:>9.2f}")
        results[noise] = res
    r_iso = np.sqrt(np.mean(np.sum((np.asarray(results['isotropic'].moved) - case.X_clean) ** 2, 1)))
    r_an = np.sqrt(np.mean(np.sum((np.asarray(results['anisotropic'].moved) - case.X_clean) ** 2, 1)))
    p("")
    p(f"anisotropic / isotropic RMSE = {r_an / r_iso:.3f}")
    p("(RMSE and noise std in the shape's units, its RMS radius = 1; 1st run: compilation "
      "included, 2nd run: the compiled program reused)")
    if out:
        try:
            from .plot import plot_registration

            err = {k: np.sqrt(np.mean(np.sum((np.asarray(v.moved) - case.X_clean) ** 2, 1)))
                   for k, v in results.items()}
            plot_registration(case.X, case.Y, {f"{k} noise (RMSE {err[k]:.4f})": v
                                               for k, v in results.items()},
                              path=out, truth=case.X_clean, true_cov=case.cov,
                              units="shape radius = 1",
                              title="CPD's isotropic noise model against the anisotropic one, "
                                    "on rotated anisotropic noise (colour: error to the true "
                                    "position)")
            p(f"figure written to {out}")
        except ImportError:
            p("matplotlib not installed: no figure (pip install '.[plot]')")
    results["case"] = case
    return results


#: above these sizes the command line switches to the rank-K kernel / to a subsample
AUTO_EXACT_MAX_M = 3000
AUTO_RANK = 150
AUTO_DOWNSAMPLE_OVER = 20000
AUTO_DOWNSAMPLE = 5000
#: --geodesic with --downsample auto: a mesh of more model points than the geodesic kernel is
#: built on (MAX_POINTS) is registered on this many kept points
AUTO_GEODESIC_DOWNSAMPLE = 2000


def _setup_jax(float32: bool):
    import jax

    if not float32:
        jax.config.update("jax_enable_x64", True)
    d = cache_dir()  # ACPD_CACHE_DIR moves it, =off disables it
    if d:
        enable_compile_cache(d)  # a read-only home: runs without the cache
    return jax


#: one line per phase of a registration, as the progress display explains them
PHASE_TEXT = {
    "compiling": "XLA builds the programs for these sizes and options; later runs of the "
                 "same or nearby sizes load them from the cache",
    "finishing": "choosing among the starts, mapping every point through the fit",
    "compiling the full-resolution stage": "the programs for all points; cached like the others",
}
#: the phases that iterate (a bar on a terminal): the starts and the full-resolution stage
#: (of --refine, and of the coarse start that large sets get by default)
ALL_POINTS = "all points"
START_TEXT = {"cold": "the noise model from the first iteration",
              "isotropic": "CPD's isotropic noise until that phase converges, then the model's"}


def _start_text(name: str) -> str:
    """What a start's name means (``'cold+pca2'``: the cold start from principal-axes
    alignment 2)."""
    base, _, pca = name.partition("+pca")
    text = START_TEXT.get(base, "")
    return text + (f", from principal-axes alignment {pca}" if pca else "")


class Progress:
    """The registration's progress display: its phases with their times and, per start, the
    iterations (a tqdm bar on a terminal, plain lines otherwise).

    ``register`` calls it between compiled chunks of iterations (so the programs stay in the
    persistent compilation cache) and tells it the phases through :meth:`phase`: "compiling"
    (building or loading the programs), "start k/S 'name'" (EM from one of the robust starts;
    the lower objective wins), with ``--refine`` or a coarse start "compiling the
    full-resolution stage" and "all points" (EM on every point from the chosen fit), and
    "finishing" (choosing among the starts, mapping the points)."""

    def __init__(self, total: int, quiet: bool, stream=None):
        stream = sys.stderr if stream is None else stream  # the current one (may be redirected)
        self.quiet, self.stream, self.total = quiet, stream, total
        self.bar, self.name, self.t0, self.it = None, None, None, 0
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.t_line = 0.0

    def _end_phase(self):
        if self.name is None:
            return
        dt = time.perf_counter() - self.t0
        if self.bar is not None:  # the bar ends at the iterations actually run
            self.bar.total = max(self.bar.n, 1)
            self.bar.refresh()
            self.bar.close()
            self.bar = None
        if not self.quiet:
            what = f" ({PHASE_TEXT[self.name]})" if self.name in PHASE_TEXT else ""
            m = re.match(r"start \d+/\d+ '(.*)'$", self.name)
            if m:
                told = _start_text(m.group(1))
                what = f" ({self.it} iterations{'; ' + told if told else ''})"
            elif self.name == ALL_POINTS:
                what = f" ({self.it} iterations on every point, from the chosen fit)"
            print(f"  {self.name}: {dt:.1f} s{what}", file=self.stream, flush=True)

    def phase(self, name: str):
        self._end_phase()
        m = re.match(r"start 1/(\d+) ", name)
        if m and int(m.group(1)) > 1 and not self.quiet:
            print(f"  EM runs from {m.group(1)} starts, one after the other; the fit with the "
                  f"lower objective is kept", file=self.stream, flush=True)
        self.name, self.t0, self.it = name, time.perf_counter(), 0
        self.t_line = self.t0
        if self.quiet or not (name.startswith("start") or name == ALL_POINTS) or not self.tty:
            return
        try:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, file=self.stream, leave=False, desc=name,
                            unit="it")
        except ImportError:
            self.bar = None

    def __call__(self, it, objective, std):
        """Iterations 0..it of the current start have run; E at the start of the last one."""
        self.it = it + 1
        if self.quiet:
            return
        s = np.array2string(np.asarray(std), precision=4)
        if self.bar is not None:
            self.bar.update(self.it - self.bar.n)
            self.bar.set_postfix_str(f"E={objective:.6g} std={s}")
        elif not self.tty and time.perf_counter() - self.t_line >= 2.0:  # a line per 2 s
            self.t_line = time.perf_counter()
            print(f"  iteration {it:4d}  E = {objective:.8g}  noise std {s}", file=self.stream,
                  flush=True)

    def close(self):
        self._end_phase()
        self.name = None


def _size_arg(words: tuple, minimum: int, what: str):
    """An argparse type: one of ``words`` or an integer >= ``minimum``."""

    def parse(s: str):
        s = s.strip().lower()
        if s in words:
            return s
        try:
            k = int(s)
        except ValueError:
            k = None
        if k is None or k < minimum:
            raise argparse.ArgumentTypeError(f"expected {' or '.join(map(repr, words))} or "
                                             f"{what} (an integer >= {minimum}), got {s!r}")
        return k

    return parse


_rank_arg = _size_arg(("auto", "exact"), 1, "a rank")
_downsample_arg = _size_arg(("auto", "none", "off"), 2, "a number of points")


def _read_landmarks(path):
    """(y_index, x_index[, confidence]) from a text file of 2 or 3 columns."""
    from .io import PointFileError

    try:
        a = np.loadtxt(path, ndmin=2, delimiter=None, comments="#")
    except (OSError, ValueError) as e:
        raise PointFileError(f"{path}: cannot read landmark pairs ({e})") from None
    if a.size == 0 or a.shape[1] not in (2, 3):
        raise PointFileError(f"{path}: expected 2 or 3 columns (moving index, fixed index"
                             f"[, confidence]), got shape {a.shape}")
    idx = a[:, :2]
    if not np.all(idx == np.round(idx)):
        raise PointFileError(f"{path}: the first two columns must be integer indices")
    out = (idx[:, 0].astype(np.int64), idx[:, 1].astype(np.int64))
    return out + ((a[:, 2],) if a.shape[1] == 3 else ())


def _read_covariances(path, N, d):
    """Per-point covariances of the fixed points: a .npy file of shape (N,), (N, d) or
    (N, d, d), or a text file of 1, d or d*d columns (one row per point; d*d: the row-major
    matrix)."""
    from .io import PointFileError

    try:
        a = np.load(path) if str(path).endswith(".npy") else \
            np.loadtxt(path, ndmin=2, delimiter=None, comments="#")
    except (OSError, ValueError) as e:
        raise PointFileError(f"{path}: cannot read per-point covariances ({e})") from None
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    elif a.ndim == 2 and a.shape[1] == d * d and d > 1:
        a = a.reshape(-1, d, d)
    if a.shape[0] != N:
        raise PointFileError(f"{path}: expected one covariance per fixed point ({N} rows), "
                             f"got {a.shape[0]}")
    return a


def _size_rule(M, N, low_rank, downsample):
    """Resolve the command line's 'auto' for --low-rank and --downsample."""
    if downsample == "auto":
        downsample = AUTO_DOWNSAMPLE if max(M, N) > AUTO_DOWNSAMPLE_OVER else None
    elif downsample in ("none", "off"):
        downsample = None
    else:
        downsample = int(downsample)
    m = M if downsample is None else min(M, downsample)
    if low_rank == "auto":
        low_rank = None if m <= AUTO_EXACT_MAX_M else AUTO_RANK
    elif low_rank == "exact":
        low_rank = None
    else:
        low_rank = int(low_rank)
    return low_rank, downsample


def _nonneg_int(v):
    try:
        n = int(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {v!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {v!r}")
    return n


def _register_files(args) -> int:
    from . import io, result
    from .api import register

    _check_outputs(args, [("-o/--output", args.output, "points"),
                          ("--save-result", args.save_result, "result"),
                          ("--plot", args.plot, "figure")],
                   inputs=[args.fixed, args.moving, args.landmarks, args.x_cov],
                   like=args.moving)
    X = io.load_points(args.fixed)
    Y = io.load_points(args.moving)
    if X.shape[1] != Y.shape[1]:
        raise io.PointFileError(f"FIXED {args.fixed} has {X.shape[1]}-D points, MOVING "
                                f"{args.moving} {Y.shape[1]}-D: both sets need the same "
                                f"dimension")
    kernel = "gaussian"
    if args.geodesic is not None:  # the field's kernel along MOVING's mesh or graph
        from .geodesic import GeodesicKernel

        if args.geodesic == 0:
            kernel = GeodesicKernel(faces=io.load_mesh(args.moving)[1])
        else:
            kernel = GeodesicKernel(neighbors=args.geodesic)
        if args.downsample == "auto":  # the kernel on every model point while it may be
            from .geodesic import MAX_POINTS

            args.downsample = "none" if len(Y) <= MAX_POINTS else str(AUTO_GEODESIC_DOWNSAMPLE)
    low_rank, downsample = _size_rule(len(Y), len(X), args.low_rank, args.downsample)
    if not transform_class(args.transform).kernel:
        low_rank = None
    starts = None if args.starts is None else tuple(args.starts.split(","))
    refine = 0
    if args.refine and downsample is not None and max(len(X), len(Y)) > downsample:
        refine = args.refine
    elif args.refine and not args.quiet:
        print("aniso-cpd: note: --refine applies after a downsampled fit; no set was "
              "downsampled here, so every iteration already runs on all points", file=sys.stderr)
    # the same option objects as register's (saved with the fit by --save-result)
    opts = dict(transform=args.transform, noise=args.noise, beta=args.beta, lam=args.lam,
                w=args.w, max_iter=args.max_iter, tol=args.tol, normalize=not args.no_normalize,
                low_rank=low_rank,
                downsample=None if downsample is None else
                Downsample(size=downsample, seed=args.seed, refine=refine),
                starts=Starts(names=starts, init=args.init,
                              coarse=None if args.coarse == "none" else args.coarse),
                estep=EStep(kind=args.estep),
                pad_to=None if args.pad == "none" else "bucket", kernel=kernel)
    if args.landmarks:
        opts["landmarks"] = Landmarks(*_read_landmarks(args.landmarks), alpha=args.landmark_alpha)
    if args.x_cov:
        opts["x_cov"] = _read_covariances(args.x_cov, len(X), X.shape[1])
    if args.surface_cov is not None:  # the sampling spread along FIXED's surface, added
        from .api import check_cov
        from .surface import surface_covariances

        Cs = np.asarray(surface_covariances(X, tangent_scale=args.surface_cov))
        if "x_cov" in opts:
            Cs = Cs + np.asarray(check_cov("x_cov", opts["x_cov"], len(X), X.shape[1],
                                           Cs.dtype))
        opts["x_cov"] = Cs
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))  # noqa: E731
    say(f"fixed {args.fixed}: {len(X)} points; moving {args.moving}: {len(Y)} points; "
        f"{args.transform}, {args.noise} noise, "
        f"{'exact' if low_rank is None else f'rank-{low_rank}'}"
        f"{' geodesic' if args.geodesic is not None else ''} kernel"
        f"{'' if downsample is None else f', {downsample} points of each set'}")
    prog = Progress(args.max_iter, args.quiet)
    t0 = time.perf_counter()
    try:
        res = register(X, Y, callback=None if args.quiet else prog, **opts)
        moved = np.asarray(res.moved)
    finally:
        prog.close()
    dt = time.perf_counter() - t0
    with io.Outputs() as out:  # all outputs or none
        io.save_points(out.stage(args.output), moved, like=_like(args.output, args.moving))
        if args.save_result:
            meta = {"fixed": str(args.fixed), "moving": str(args.moving),
                    "options": {k: _jsonable(v) for k, v in opts.items()
                                if k not in ("landmarks", "x_cov", "kernel")}}
            if args.geodesic is not None:
                meta["options"]["kernel"] = (
                    "geodesic, MOVING's mesh" if args.geodesic == 0 else
                    f"geodesic, {args.geodesic}-nearest-neighbour graph of MOVING")
            if args.landmarks:
                meta["landmarks"] = str(args.landmarks)
            if args.x_cov:
                meta["x_cov"] = str(args.x_cov)
            result.save_result(out.stage(args.save_result), res, meta=meta)
        if args.plot:
            from .plot import plot_registration

            plot_registration(X, Y, {f"{Path(args.moving).name} registered": res},
                              path=out.stage(args.plot),
                              title=f"{Path(args.moving).name} onto {Path(args.fixed).name}, "
                                    f"along the fixed set's principal axes; colour: each moved "
                                    f"point's distance to its match")
    std, _ = res.noise_axes
    # a coarse start (the starts on K points of each set, from 10 000 points; not --downsample)
    coarse = res.coarse_n_iter is not None and downsample is None
    kept = downsample
    if coarse:
        kept = int(np.shape(res.y_index if res.y_index is not None else res.x_index)[0])
    stage = "" if res.coarse_n_iter is None else \
        f"{int(res.coarse_n_iter)} iterations on {kept} points of each set, then "
    fb = "" if not bool(res.isotropic_fallback) else \
        " (isotropic fallback)" if res.coarse_n_iter is None or coarse else \
        f" (isotropic fallback on the {downsample} points)"
    say(f"{stage}{int(res.n_iter)} iterations{' on all points' if stage else ''} in {dt:.1f} s, "
        f"start '{res.start_name}'{fb}; objective "
        f"{float(res.objective):.8g}; noise std {np.array2string(np.asarray(std), precision=5)}")
    if not bool(res.converged) and coarse:
        print(f"aniso-cpd: warning: the full-resolution stage did not converge in "
              f"{args.max_iter} iterations (status {int(res.status)}); raise --max-iter or "
              f"loosen --tol", file=sys.stderr)
    elif not bool(res.converged) and res.coarse_n_iter is not None:
        print(f"aniso-cpd: note: the full-resolution stage ran all {args.refine} iterations "
              f"of --refine without meeting --tol", file=sys.stderr)
    elif not bool(res.converged):
        print(f"aniso-cpd: warning: did not converge in {args.max_iter} iterations "
              f"(status {int(res.status)}); raise --max-iter or loosen --tol", file=sys.stderr)
    say(f"moved points written to {args.output}"
        + (f"; registration saved to {args.save_result}" if args.save_result else "")
        + (f"; figure written to {args.plot}" if args.plot else ""))
    return 0


def _like(output, source):
    """The mesh whose faces a mesh output keeps (None for point formats)."""
    from . import io

    mesh = lambda p: Path(p).suffix.lower() in io.MESH  # noqa: E731
    return source if mesh(output) and mesh(source) else None


def _jsonable(v):
    import dataclasses

    if isinstance(v, tuple):
        return [_jsonable(a) for a in v]
    if dataclasses.is_dataclass(v) and not isinstance(v, type):  # an option object
        return {"class": type(v).__name__,
                **{f.name: _jsonable(getattr(v, f.name)) for f in dataclasses.fields(v)}}
    return v if isinstance(v, (str, int, float, bool, type(None))) else str(v)


def _check_outputs(args, outputs, inputs, like=None):
    """Every output path checked before any work (writable, a known format, distinct from the
    inputs and from each other), so that a bad path fails in a second, not after the
    registration."""
    from . import io

    seen = {}
    for flag, path, kind in outputs:
        if not path:
            continue
        p = Path(path).resolve()
        for src in inputs:
            if src and Path(src).resolve() == p:
                raise io.PointFileError(f"{path}: {flag} would overwrite the input {src}")
        if p in seen:
            raise io.PointFileError(f"{path}: given to both {seen[p]} and {flag}")
        seen[p] = flag
        io.check_output(path, kind, like=_like(path, like) if like else None)
    return seen


def _transform_file(args) -> int:
    from . import io, result

    _check_outputs(args, [("-o/--output", args.output, "points")],
                   inputs=[args.fit, args.points], like=args.points)
    res = result.load_result(args.fit)
    Z = io.load_points(args.points)
    if Z.shape[1] != res.moved.shape[1]:
        raise io.PointFileError(f"{args.points}: {Z.shape[1]}-D points, but the registration "
                                f"{args.fit} maps {res.moved.shape[1]}-D points")
    out = np.asarray(res.transform(Z))
    io.save_points(args.output, out, like=_like(args.output, args.points))
    if not args.quiet:
        print(f"{len(Z)} points mapped by {args.fit} written to {args.output}", file=sys.stderr)
    return 0


def _info_file(args) -> int:
    from . import io, result

    if Path(args.file).suffix.lower() == ".npz" and result.is_saved_result(args.file):
        print(result.describe_result(args.file))
        return 0
    P = io.load_points(args.file)
    lo, hi = P.min(0), P.max(0)
    c = P.mean(0)
    rms = float(np.sqrt(np.mean(np.sum((P - c) ** 2, 1))))
    print(f"{args.file}: {len(P)} points, dimension {P.shape[1]}")
    print(f"  min    {np.array2string(lo, precision=6)}")
    print(f"  max    {np.array2string(hi, precision=6)}")
    print(f"  centre {np.array2string(c, precision=6)}; RMS radius {rms:.6g}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="aniso-cpd", description="Coherent Point Drift with an anisotropic noise model "
        "(Min et al. 2019), in JAX. Files: .txt .xyz .csv .npy .npz, and with the [io] extra "
        ".ply .obj .stl .off .pcd.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    fmt = argparse.ArgumentDefaultsHelpFormatter
    d = sub.add_parser("demo", help="built-in example: isotropic vs anisotropic noise model",
                       formatter_class=fmt)
    d.add_argument("-n", "--n", type=int, default=1000, help="points of the generated shape")
    d.add_argument("--seed", type=int, default=0, help="random seed of the example")
    d.add_argument("-o", "--out", default="demo.png", help="figure path ('' for none)")
    r = sub.add_parser("register", help="register MOVING onto FIXED and write the moved points",
                       formatter_class=fmt)
    r.add_argument("fixed", metavar="FIXED", help="fixed / observed point file (X)")
    r.add_argument("moving", metavar="MOVING", help="moving / model point file (Y)")
    r.add_argument("-o", "--output", required=True, help="where to write the moved MOVING "
                   "points (a mesh format keeps MOVING's faces when MOVING is a mesh)")
    r.add_argument("-t", "--transform", default="nonrigid",
                   choices=tuple(TRANSFORM_MODELS),
                   help="transformation model (rigid+nonrigid: a similarity and a deformation "
                   "fitted jointly, for large rotations)")
    r.add_argument("-n", "--noise", default="anisotropic",
                   choices=tuple(NOISE_MODELS), help="noise model")
    r.add_argument("--init", default="identity", choices=("identity", "pca", "partial"),
                   help="rigid, rigid+nonrigid: 'pca' also starts from the principal-axes "
                   "alignments (large rotations; about 5x the cost in 3-D); 'partial' also from "
                   "placements of FIXED over parts of MOVING (a partial scan; 9x the cost)")
    r.add_argument("--landmarks", metavar="PAIRS", help="text file of known correspondences, "
                   "one pair per line: MOVING point index, FIXED point index (0-based), "
                   "optionally a confidence")
    r.add_argument("--landmark-alpha", type=float, default=1e-8, help="variance of the "
                   "landmark residuals in FIXED's squared units (small = trusted)")
    r.add_argument("--x-cov", metavar="COV", help="known error covariance of every FIXED point "
                   "(FIXED's squared units): .npy of shape (N,), (N, d) or (N, d, d), or a text "
                   "file of 1, d or d*d columns (variance, per-axis variances or the row-major "
                   "matrix); --noise then models the extra error shared by all points")
    r.add_argument("--surface-cov", metavar="TS", type=float, default=None,
                   help="add surface-aware covariances from FIXED's local geometry "
                   "(tangent_scale TS, e.g. 0.3-1): for scans that sample one surface "
                   "independently; hurts one-to-one data")
    r.add_argument("--geodesic", type=_nonneg_int, default=None, metavar="K",
                   help="the field's kernel along MOVING's surface (nonrigid, rigid+nonrigid): "
                   "0 uses MOVING's mesh faces (a mesh file), K >= 2 its K-nearest-neighbour "
                   "graph; at most 4000 moving points, no --downsample")
    r.add_argument("-b", "--beta", type=float, default=2.0, help="kernel width (normalised frame)")
    r.add_argument("-l", "--lam", type=float, default=2.0, help="smoothness weight lambda")
    r.add_argument("-w", "--w", type=float, default=0.0, help="outlier weight in [0, 1)")
    r.add_argument("--max-iter", type=int, default=150, help="maximum EM iterations")
    r.add_argument("--tol", type=float, default=1e-5, help="relative change of the objective "
                   "at which EM stops")
    r.add_argument("--low-rank", default="auto", type=_rank_arg,
                   help=f"kernel: 'exact', an integer rank K, or 'auto' (exact up to "
                   f"{AUTO_EXACT_MAX_M} model points, rank {AUTO_RANK} above: the exact kernel "
                   f"costs O(M^2) memory and minutes at 10^4 points)")
    r.add_argument("--downsample", default="auto", type=_downsample_arg,
                   help=f"register K random points of each set and map all: an integer K, "
                   f"'none', or 'auto' ({AUTO_DOWNSAMPLE} when a set has more than "
                   f"{AUTO_DOWNSAMPLE_OVER} points)")
    r.add_argument("--seed", type=int, default=0, help="seed of --downsample's draw")
    r.add_argument("--refine", type=_nonneg_int, default=0, metavar="N",
                   help="with --downsample: at most N more EM iterations on all points, "
                   "starting from the downsampled fit (0: none)")
    r.add_argument("--estep", default="auto", choices=("auto", "dense", "local"),
                   help="E-step: every pair ('dense'), the pairs in neighbouring cells of a "
                   "whitened grid ('local'), or 'auto' (local from 8000 points of each set)")
    r.add_argument("--pad", default="bucket", choices=("bucket", "none"),
                   help="pad both sets with weight-0 points up to a size bucket (16 sizes per "
                   "doubling), so that one cached compiled program serves nearby sizes; 'none': "
                   "register the sets as they are (same result to rounding)")
    r.add_argument("--starts", default=None, help="comma-separated starts, e.g. 'cold' or "
                   "'cold,isotropic' (default: the library's choice for the model)")
    r.add_argument("--coarse", default="auto", type=_size_arg(("auto", "none"), 2, "a number of points"),
                   help="where the starts run: on K points of each set, then the chosen fit on "
                   "all points ('auto', the default: 5000 when there are two starts and both "
                   "sets have at least 10 000 points), a number of points, or 'none' (every "
                   "start on all points)")
    r.add_argument("--no-normalize", action="store_true", help="do not centre and scale the sets")
    r.add_argument("-s", "--save-result", metavar="FIT.npz", default=None,
                   help="save the fitted registration (apply it later with 'transform')")
    r.add_argument("-p", "--plot", metavar="FIG.png", default=None, help="write a figure")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress or summary output")
    t = sub.add_parser("transform", help="apply a saved registration to other points",
                       formatter_class=fmt)
    t.add_argument("fit", metavar="FIT.npz", help="a registration saved with --save-result")
    t.add_argument("points", metavar="POINTS", help="point file in MOVING's frame")
    t.add_argument("-o", "--output", required=True, help="where to write the mapped points")
    t.add_argument("-q", "--quiet", action="store_true", help="no summary output")
    i = sub.add_parser("info", help="count, dimension and bounds of a point file, or the "
                       "summary of a saved registration (FIT.npz)", formatter_class=fmt)
    i.add_argument("file", metavar="FILE", help="point file or saved registration")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)  # usage errors exit with status 2
    try:
        _setup_jax(args.float32)
        if args.cmd == "demo":
            if args.out:
                from . import io

                io.check_output(args.out, "figure")
            demo(n=args.n, seed=args.seed, out=args.out or None)
            return 0
        if args.cmd == "register":
            return _register_files(args)
        if args.cmd == "transform":
            return _transform_file(args)
        return _info_file(args)
    except KeyboardInterrupt:
        print("aniso-cpd: interrupted", file=sys.stderr)
        return 1
    except (ValueError, OSError, RuntimeError, TypeError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"aniso-cpd: error: {msg}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
