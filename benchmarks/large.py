"""Large clouds side by side: aniso_cpd_jax (rank K, downsample) against BCPD / BCPD++ and CPD peers.

    python benchmarks/large.py                          # M = N in {20 000, 100 000}
    python benchmarks/large.py --quick                  # M = N in {3000, 10 000}, a fast check
    python benchmarks/large.py --sizes 20000 --bcpd /path/to/bcpd --out benchmarks/results/large.md
    python benchmarks/large.py --sizes 1000000 --methods ours-aniso-ds,ours-iso-ds,bcpd++
    python benchmarks/large.py --sizes 5000 --methods ours-aniso-k100,ours-iso-k100,rcpd,biocpd,bcpd-A
    python benchmarks/large.py --sizes 5000 --coarse-size 2000 --methods ours-aniso-k100,ours-aniso-k100-c2000
    python benchmarks/large.py --sizes 100000 --methods ours-aniso-ds,bcpd++ --compile-cache /tmp/c  # twice

Data (``aniso_cpd_jax.datasets.synthetic_case``, the same as ``bench_transform.py``): the 3-D
"blob" surface with M points, its smooth deformation (the noise-free truth) and an observation
with rotated anisotropic noise (std 0.005, 0.005, 0.03 of the RMS radius), one-to-one and
shuffled; float64 (the ``-f32`` rows of ours run in float32, JAX's default dtype: what a
process computes in that does not enable ``jax_enable_x64``).  Every method fits the same
non-rigid model settings, beta = lambda = 2, at most 50 iterations, tolerance 1e-5 (this
library's default and ``-c1e-5`` for BCPD).

Methods (each in its own subprocess, so the peak RSS is the method's own: the child's VmHWM from
/proc, see ``vm_hwm``):

* ours, anisotropic / isotropic, ``low_rank=100`` on all points (only up to ``--full-max``
  points, 20 000 by default: beyond that it is E-step bound and takes many minutes);
* with ``--coarse-size K``, ours, anisotropic / isotropic, ``low_rank=100,
  starts=Starts(coarse=K)`` on all points (keys ``ours-{aniso,iso}-k100-cK``): the starts on K
  points of each set, then the chosen fit on all points, below the 10 000 points from which the
  default does that;
* ours, anisotropic / isotropic, ``register(X, Y, downsample=5000, low_rank=100)``: a fit on
  5000 random points of each set, then ``moved`` for every model point through the fitted field;
* ours, anisotropic / isotropic, ``register(X, Y, downsample=Downsample(5000, refine=R),
  low_rank=100)`` (R = ``--refine``, 20 by default; up to ``--refine-max`` points; the rows are
  labelled ``downsample=5000, refine=R``): the same fit on 5000 points,
  then at most R EM iterations on all points from it (the local E-step, ``estep="auto"``);
  compared with BCPD ``-A``, the other full-resolution answer;
* BCPD ``-A`` (Nystrom + KD-tree; up to ``--bcpd-full-max`` points) and BCPD++
  (``-A -DB,5000,0.08``: voxel downsampling to 5000 points and interpolation) from ``--bcpd``
  or ``$BCPD`` (build it with ``../shared/peers/build-bcpd.sh DIR``); skipped with a message
  when absent.  Its default transformation model (similarity + nonrigid) is used, as the peers
  README's command line;
* rustcpd (rank 300, pivoted Cholesky) where importable, up to ``--full-max`` points.  pycpd is
  not run: it forms the M x N posterior and solves with the dense M x M kernel (20 000^3 flops
  per iteration), far beyond the 10-minute cap at 20 000 points.
* rcpd (``rcpd.register_deform``, Rust; ``pip install rcpd``) where importable, up to
  ``--full-max`` points: low rank through 100 kernel eigenmodes (``num_modes=100``, its
  default; the modes it kept are in the notes), its E-step over all pairs (it has no
  truncation option; its time per iteration grew 9-14x from 5000 to 20 000 points), float32
  kernel (its docstring).  Same alpha = lambda, beta, w = 0 and 50 iterations.  What differs:
  its ``beta`` is a fraction of a radius of the two clouds, so ``BETA / rcpd_radius(X, Y)`` is
  passed (the largest |coordinate - mean| over both clouds together, found by probing: the fitted
  ``DeformTransform.beta`` comes back as 2.0 in input units, checked in the worker); its
  ``tolerance`` is on the relative change of sigma^2 (ours: of the objective), and it also stops
  when sigma^2 stalls; the timed call includes ``tr.apply(Y)`` (the moved points; ours returns
  them).
* biocpd (``biocpd.DeformableRegistration``, NumPy/SciPy; ``pip install biocpd``) where importable,
  up to ``--bcpd-full-max`` points: its k-NN E-step (``use_kdtree=True, k=10``, its defaults),
  the kernel at rank 100 by pivoted Cholesky (``num_eig=100, low_rank_method="pivoted_cholesky"``;
  its default randomized SVD forms the M x M kernel; the rank it kept is in the notes), float32
  (its default dtype).  Same alpha = lambda, beta, w = 0 and 50 iterations.  What differs: its
  ``tolerance`` is absolute on |delta sigma^2| (1e-5 stops it after 9 iterations at 5000 points,
  sigma^2 being ~3e-4 here), so the worker resets it to ``TOL * sigma^2`` after every iteration
  (its ``register(callback=...)``): the relative change of sigma^2, as rcpd's.  Timed from the
  constructor (kernel factor, KD-tree) to the moved points.

Both CPD peers fit plain CPD (isotropic noise, no similarity part), like ``ours, iso`` and
rustcpd; BCPD's default adds a similarity transform.  Each runs in its own process, first call
then a warm call when the first took under ``--warm-below`` seconds (nothing compiles there, so
the two differ only by caches and load).

Columns: wall s = seconds of the call.  For this library (and rcpd, biocpd) it is the warm
(second) call when the first call took less than ``--warm-below`` seconds, otherwise the first
call (compilation included) -- ``cold s`` is always the first call.  For BCPD it is the wall
time of the whole process (text input and output included).  process s = a fresh process's
time to its first answer: for this library importing JAX and the package, loading the sets
and the first call (the interpreter's start, about 0.05 s, not included), for BCPD its whole
process; process ratio = that over BCPD's.  s/iter = wall s / the EM iterations run (this
library's default runs two starts, "cold" and "isotropic", and the count is their sum; BCPD's
is its VB loops, on the downsampled sets for BCPD++).  RSS = the method's peak resident set.
RMSE = the moved model's point RMSE to the noise-free truth (one-to-one).  surface = mean
distance from the moved points to the true surface, measured against a 2 000 000-point sample
of the same deformed surface (its floor, the truth's own points, is printed).  ratio = wall s
over BCPD's (``-A`` for the full-resolution and refined rows, BCPD++ for the downsampled ones,
at the same size); < 1 means faster than BCPD.

Other processes share the machine's cores: the load average is recorded; compare ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
BETA, LAM, MAX_ITER, TOL = 2.0, 2.0, 50, 1e-5
STDS = (0.005, 0.005, 0.03)
DS = 5000  # points kept by the downsampled modes (ours and BCPD++)
REFINE = 20  # full-resolution iterations after the downsampled fit (the "refine" rows)


# ----------------------------------------------------------------------------------------------
# data: the case and a dense sample of the same deformed surface
# ----------------------------------------------------------------------------------------------

def make_case(n: int):
    from aniso_cpd_jax import datasets

    return datasets.synthetic_case(n, stds=STDS, seed=0)


def dense_truth(n: int, n_dense: int = 2_000_000):
    """n_dense points of the deformed surface of ``synthetic_case(n, seed=0)``.

    Re-derives the case's normalisation (from the n-point model) and its deformation field (the
    same bump centres and weights as ``datasets.smooth_deformation``) and applies them to a
    denser sampling of the same blob surface (``blob`` is a fixed map of the sphere's directions).
    """
    import numpy as np

    from aniso_cpd_jax import datasets

    Y0 = datasets.blob(n, 0)
    mean = Y0.mean(0)
    Yn = Y0 - mean
    scale = np.sqrt(np.mean(np.sum(Yn**2, 1)))
    Yn = Yn / scale
    # datasets.smooth_deformation(Yn, amplitude=0.06, seed=1), its field kept
    rng = np.random.default_rng(1)
    s = np.sqrt(np.mean(np.sum((Yn - Yn.mean(0)) ** 2, 1)))
    C = Yn[rng.choice(len(Yn), size=min(8, len(Yn)), replace=False)]
    V = rng.standard_normal((len(C), 3)) * 0.06 * s
    w = 0.8 * s

    def field(P):
        K = np.exp(-np.sum((P[:, None, :] - C[None]) ** 2, -1) / (2 * w * w))
        return P + K @ V

    D = (datasets.blob(n_dense, 0) - mean) / scale
    out = np.empty_like(D)
    for i in range(0, len(D), 200_000):
        out[i:i + 200_000] = field(D[i:i + 200_000])
    return out


# ----------------------------------------------------------------------------------------------
# workers (each in its own process)
# ----------------------------------------------------------------------------------------------

def worker_ours(a):
    t_start = time.perf_counter()  # a fresh process's first answer: import, load, first call
    import jax
    import numpy as np

    if a.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import aniso_cpd_jax as acpd

    if a.compile_cache:  # JAX's persistent cache: a later run's processes load the programs
        acpd.enable_compile_cache(a.compile_cache)

    d = np.load(a.data)
    X, Y = d["X"].astype(a.dtype), d["Y"].astype(a.dtype)
    kw = dict(noise=a.noise, beta=BETA, lam=LAM, max_iter=MAX_ITER, tol=TOL, low_rank=100)
    if a.coarse != "auto":  # the default: Starts(coarse="auto")
        kw["starts"] = acpd.Starts(coarse=None if a.coarse == "none" else int(a.coarse))
    if a.downsample:
        kw["downsample"] = acpd.Downsample(a.downsample, refine=a.refine)
    elif a.refine:
        raise SystemExit("--refine: only applies with --downsample")

    def call():
        r = acpd.register(X, Y, **kw)
        return jax.block_until_ready(r)

    t = time.perf_counter()
    r = call()
    cold = time.perf_counter() - t
    first_answer = time.perf_counter() - t_start
    warm = None
    if cold < a.warm_below:
        t = time.perf_counter()
        r = call()
        warm = time.perf_counter() - t
    np.save(a.moved, np.asarray(r.moved, np.float64))
    detail = [int(i) for i in np.asarray(r.start_iters)]
    if r.coarse_n_iter is not None:  # refine: the kept points' starts, then all points
        detail.append(int(r.n_iter))
    kept = None if r.y_index is None else int(r.y_index.shape[0])
    return dict(cold=cold, warm=warm, iters=int(np.sum(detail)), iters_detail=detail,
                fallback=bool(r.isotropic_fallback), refined=r.coarse_n_iter is not None,
                kept=kept,
                process=first_answer)


def _twice(call, warm_below):
    """(result, first call s, warm call s or None): the warm call only when the first was short."""
    t = time.perf_counter()
    r = call()
    cold = time.perf_counter() - t
    warm = None
    if cold < warm_below:
        t = time.perf_counter()
        r = call()
        warm = time.perf_counter() - t
    return r, cold, warm


def rcpd_radius(X, Y):
    """The length rcpd's ``beta`` is a fraction of: max |coordinate - mean| over X and Y together.

    Found by probing ``register_deform(..., beta=1).beta`` (the kernel width it resolves, in input
    units) on a cube, a box, a Gaussian, a sphere and translated / scaled pairs of them.
    """
    import numpy as np

    U = np.vstack([X, Y])
    return float(np.max(np.abs(U - U.mean(0))))


def worker_rcpd(a):
    import numpy as np
    import rcpd

    d = np.load(a.data)
    X, Y = d["X"], d["Y"]
    frac = BETA / rcpd_radius(X, Y)

    def call():
        tr = rcpd.register_deform(Y, X, alpha=LAM, beta=frac, w=0.0, tolerance=TOL,
                                  max_iterations=MAX_ITER, num_modes=100)
        return tr, tr.apply(Y)

    (tr, P), cold, warm = _twice(call, a.warm_below)
    if abs(tr.beta - BETA) > 1e-6 * BETA:
        raise SystemExit(f"rcpd resolved beta to {tr.beta}, not {BETA}: its radius rule changed")
    np.save(a.moved, np.asarray(P, np.float64))
    return dict(cold=cold, warm=warm, iters=int(tr.iterations),
                note=f"{tr.modes} of 100 modes kept, converged={tr.converged}, "
                     f"beta passed {frac:.4f} (resolved to {tr.beta:g} in input units)")


def worker_biocpd(a):
    import biocpd
    import numpy as np

    d = np.load(a.data)
    X, Y = d["X"], d["Y"]

    def call():
        reg = biocpd.DeformableRegistration(
            X=X, Y=Y, alpha=LAM, beta=BETA, w=0.0, max_iterations=MAX_ITER, tolerance=TOL,
            low_rank=True, num_eig=100, low_rank_method="pivoted_cholesky", use_kdtree=True, k=10)

        def relative_tol(**_):  # its test is |delta sigma^2| <= tolerance: make it relative
            reg.tolerance = TOL * float(reg.sigma2)

        TY, _ = reg.register(callback=relative_tol)
        return reg, TY

    (reg, TY), cold, warm = _twice(call, a.warm_below)
    np.save(a.moved, np.asarray(TY, np.float64))
    dg = reg.low_rank_diagnostics
    return dict(cold=cold, warm=warm, iters=int(reg.iteration),
                note=f"rank {dg['rank']} of {dg['requested_rank']} kept (pivoted Cholesky, "
                     f"{np.dtype(reg.dtype).name}), k = {reg.k} neighbours")


def worker_rustcpd(a):
    import numpy as np
    import rustcpd

    d = np.load(a.data)
    t = time.perf_counter()
    r = rustcpd.register_deformable(d["X"], d["Y"], alpha=LAM, beta=BETA, low_rank=300,
                                    low_rank_method="pivoted_cholesky", max_iterations=MAX_ITER,
                                    tolerance=TOL, outlier_weight=0.0, normalize=False)
    cold = time.perf_counter() - t
    np.save(a.moved, np.asarray(r.points, np.float64))
    it = getattr(r, "iterations", None)
    return dict(cold=cold, warm=None, iters=None if it is None else int(it))


# ----------------------------------------------------------------------------------------------
# the driver
# ----------------------------------------------------------------------------------------------

def vm_hwm(pid="self"):
    """Peak resident set (GiB) of a process from /proc/PID/status (VmHWM), or None.

    Not ``ru_maxrss``: Linux carries the pre-exec high-water mark (that of the forking parent,
    this driver with its 2-million-point KD-tree) over into the child's ``ru_maxrss``.  VmHWM
    belongs to the process's own (post-exec) address space.
    """
    try:
        with open(f"/proc/{pid}/status") as fh:
            for ln in fh:
                if ln.startswith("VmHWM:"):
                    return int(ln.split()[1]) / 2**20
    except (OSError, ValueError, IndexError):
        pass
    return None


def run_child(cmd, timeout, cwd=None):
    """Run cmd; return (rc, wall seconds, peak RSS in GiB of that child, stdout+stderr tail).

    The peak RSS is the child's VmHWM, polled every 20 ms while it runs (the last value read
    before it exits; the Python workers also report their own at the end, which is used instead).
    """
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    killed = False
    hwm = 0.0
    import threading

    buf = []
    th = threading.Thread(target=lambda: buf.append(p.stdout.read()), daemon=True)
    th.start()
    while True:
        pid, status, _ru = os.wait4(p.pid, os.WNOHANG)
        if pid:
            break
        hwm = max(hwm, vm_hwm(p.pid) or 0.0)
        if time.perf_counter() - t0 > timeout and not killed:
            p.kill()
            killed = True
        time.sleep(0.02)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    th.join(5)
    out = b"".join(buf).decode(errors="replace")
    rc = 124 if killed else p.returncode
    return rc, wall, hwm, out[-2000:]


def find_bcpd(arg):
    for c in (arg, os.environ.get("BCPD"), shutil.which("bcpd")):
        if c and Path(c).is_file() and os.access(c, os.X_OK):
            return c
    return None


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="20000,100000", help="comma-separated M = N")
    ap.add_argument("--quick", action="store_true", help="sizes 3000,10000 (a fast check)")
    ap.add_argument("--bcpd", default=None, help="BCPD binary (default: $BCPD, then PATH)")
    ap.add_argument("--full-max", type=int, default=20000,
                    help="largest size for the full-resolution rank-100 runs (and rustcpd, rcpd)")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per method (killed after)")
    ap.add_argument("--warm-below", type=float, default=150.0,
                    help="repeat the call (warm timing; ours, rcpd, biocpd) when its first call "
                         "took less than this")
    ap.add_argument("--methods", default="",
                    help="comma-separated subset of the method keys: "
                         "ours-{aniso,iso}-{k100,k100-f32,k100-cK,full,ds,ref}, "
                         "bcpd-A, bcpd++, rustcpd, rcpd, biocpd (default: all)")
    ap.add_argument("--out", default=None, help="markdown file to write (default: print only)")
    ap.add_argument("--ds", type=int, default=None,
                    help=f"points kept by the downsampled modes, ours and BCPD++ (default {DS}; "
                         "1000 with --quick)")
    ap.add_argument("--coarse-size", type=int, default=None,
                    help="also run the full-resolution rows with Starts(coarse=K) (keys "
                         "ours-{aniso,iso}-k100-cK)")
    ap.add_argument("--compile-cache", default=None, metavar="DIR",
                    help="our processes use JAX's persistent compilation cache in DIR "
                         "(acpd.enable_compile_cache): run twice, and the second run's rows "
                         "are processes that find their programs there")
    # worker mode
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--data", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--moved", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--json", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--noise", default="anisotropic", help=argparse.SUPPRESS)
    ap.add_argument("--downsample", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--coarse", default="auto", help=argparse.SUPPRESS)
    ap.add_argument("--dtype", default="float64", help=argparse.SUPPRESS)
    ap.add_argument("--refine", type=int, default=REFINE,
                    help="full-resolution iterations of the 'downsample + refine' rows (0: none)")
    ap.add_argument("--refine-max", type=int, default=100000,
                    help="largest M = N for the 'downsample + refine' rows")
    ap.add_argument("--bcpd-full-max", type=int, default=100000,
                    help="largest M = N for BCPD -A (full resolution; 148-171 s at 100 000) "
                         "and biocpd")
    a = ap.parse_args()

    if a.worker:
        fn = {"ours": worker_ours, "rustcpd": worker_rustcpd, "rcpd": worker_rcpd,
              "biocpd": worker_biocpd}[a.worker]
        res = fn(a)
        res["rss"] = vm_hwm()
        Path(a.json).write_text(json.dumps(res))
        return

    import numpy as np
    from scipy.spatial import cKDTree

    sizes = [3000, 10000] if a.quick else [int(s) for s in a.sizes.split(",") if s]
    full_max = min(a.full_max, 3000) if a.quick else a.full_max
    ds = a.ds if a.ds else (1000 if a.quick else DS)
    bcpd = find_bcpd(a.bcpd)
    only = {m for m in a.methods.split(",") if m}
    notes = []
    if bcpd is None:
        notes.append("BCPD skipped: no binary (pass --bcpd PATH or set $BCPD; build with "
                     "../shared/peers/build-bcpd.sh DIR)")
        print(notes[-1], flush=True)
    import importlib.util

    def installed(mod):
        try:
            return importlib.util.find_spec(mod) is not None
        except Exception:  # noqa: BLE001
            return False

    have_rust, have_rcpd, have_bio = (installed(m) for m in ("rustcpd", "rcpd", "biocpd"))
    for ok, mod in ((have_rust, "rustcpd"), (have_rcpd, "rcpd"), (have_bio, "biocpd")):
        if not ok and (not only or mod in only):
            notes.append(f"{mod} skipped: not installed (pip install -e .[bench])")
            print(notes[-1], flush=True)
    from importlib.metadata import version

    versions = {}
    for mod in ("rcpd", "biocpd", "rustcpd"):
        try:
            versions[mod] = version(mod)
        except Exception:  # noqa: BLE001
            pass
    notes.append("pycpd skipped: dense M x N posterior and M x M solve, far over 10 minutes at "
                 "20 000 points")

    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="acpd_large_"))
    me = [sys.executable, str(Path(__file__).resolve())]
    try:
        for n in sizes:
            case = make_case(n)
            truth = cKDTree(dense_truth(n))
            surf = lambda P: float(np.mean(truth.query(P, workers=1)[0]))  # noqa: E731
            rmse = lambda P: float(np.sqrt(np.mean(np.sum((P - case.X_clean) ** 2, 1))))  # noqa: E731
            base = dict(n=n, method="unregistered", rmse=rmse(case.Y), surface=surf(case.Y))
            floor = surf(case.X_clean)
            print(f"M = N = {n}: unregistered RMSE {base['rmse']:.4f}, surface {base['surface']:.4f};"
                  f" surface floor (the truth's own points) {floor:.5f}", flush=True)
            rows.append(dict(base, floor=floor))
            data = tmp / f"case{n}.npz"
            np.savez(data, X=case.X, Y=case.Y)
            np.savetxt(tmp / f"X{n}.txt", case.X)
            np.savetxt(tmp / f"Y{n}.txt", case.Y)

            jobs = []  # (key, label, kind, extra)
            for noise, tag in (("anisotropic", "aniso"), ("isotropic", "iso")):
                if n <= full_max:
                    jobs.append((f"ours-{tag}-k100", f"ours, {tag}, `low_rank=100`", "ours",
                                 dict(noise=noise, downsample=0)))
                    # JAX's default dtype (no jax_enable_x64): what a fresh process computes in
                    jobs.append((f"ours-{tag}-k100-f32", f"ours, {tag}, `low_rank=100`, float32",
                                 "ours", dict(noise=noise, downsample=0, dtype="float32")))
                    if a.coarse_size:  # the starts on K points, below the default's 10 000
                        K = a.coarse_size
                        jobs.append((f"ours-{tag}-k100-c{K}",
                                     f"ours, {tag}, `low_rank=100, Starts(coarse={K})`",
                                     "ours", dict(noise=noise, downsample=0, coarse=str(K))))
                    if n >= 10000:  # the default's coarse start, and every start on all points
                        jobs.append((f"ours-{tag}-full",
                                     f"ours, {tag}, `low_rank=100, Starts(coarse=None)`",
                                     "ours", dict(noise=noise, downsample=0, coarse="none")))
                jobs.append((f"ours-{tag}-ds", f"ours, {tag}, `downsample={ds}, low_rank=100`",
                             "ours", dict(noise=noise, downsample=ds)))
                if a.refine and n <= a.refine_max:
                    jobs.append((f"ours-{tag}-ref",
                                 f"ours, {tag}, `downsample={ds}, refine={a.refine}, low_rank=100`",
                                 "ours", dict(noise=noise, downsample=ds, refine=a.refine)))
            if bcpd and n <= a.bcpd_full_max:
                jobs.append(("bcpd-A", "BCPD `-A`", "bcpd", ["-A"]))
            if bcpd:
                jobs.append(("bcpd++", f"BCPD++ `-A -DB,{ds},0.08`", "bcpd",
                             ["-A", f"-DB,{ds},0.08"]))
            if have_rust and n <= full_max:
                jobs.append(("rustcpd", "rustcpd, rank 300, pivoted Cholesky", "rustcpd", {}))
            if have_rcpd and n <= full_max:
                jobs.append(("rcpd", f"rcpd {versions.get('rcpd', '')}, 100 modes, float32 kernel",
                             "rcpd", {}))
            if have_bio and n <= a.bcpd_full_max:
                jobs.append(("biocpd", f"biocpd {versions.get('biocpd', '')}, 10-NN E-step, "
                             "rank 100, float32", "biocpd", {}))

            for key, label, kind, extra in jobs:
                if only and key not in only:
                    continue
                moved = tmp / f"{key}-{n}.npy"
                js = tmp / f"{key}-{n}.json"
                row = dict(n=n, key=key, method=label)
                if kind in ("ours", "rustcpd", "rcpd", "biocpd"):
                    cmd = me + ["--worker", kind, "--data", str(data), "--moved", str(moved),
                                "--json", str(js), "--warm-below", str(a.warm_below)]
                    if kind == "ours":
                        cmd += ["--noise", extra["noise"], "--downsample", str(extra["downsample"]),
                                "--refine", str(extra.get("refine", 0)),
                                "--coarse", extra.get("coarse", "auto"),
                                "--dtype", extra.get("dtype", "float64")]
                        if a.compile_cache:
                            cmd += ["--compile-cache", a.compile_cache]
                    rc, wall, rss, tail = run_child(cmd, a.timeout)
                    if rc == 0:
                        info = json.loads(js.read_text())
                        row.update(cold=info["cold"], wall=info["warm"] or info["cold"],
                                   process=info.get("process"),
                                   warm=info["warm"] is not None, iters=info["iters"],
                                   iters_detail=info.get("iters_detail"),
                                   fallback=info.get("fallback"), refined=info.get("refined"),
                                   kept=info.get("kept"))
                        rss = info["rss"] or rss
                        P = np.load(moved)
                        if info.get("note"):
                            notes.append(f"{key} at {_n(n)}: {info['note']}")
                else:
                    od = tmp / f"{key}-{n}"
                    od.mkdir(exist_ok=True)
                    cmd = [bcpd, "-x", str(tmp / f"X{n}.txt"), "-y", str(tmp / f"Y{n}.txt"),
                           f"-l{LAM:g}", f"-b{BETA:g}", f"-n{MAX_ITER}", f"-c{TOL:g}", *extra,
                           "-syt", "-q", "-o", str(od) + "/"]
                    rc, wall, rss, tail = run_child(cmd, a.timeout)
                    if rc == 0:
                        info = dict(ln.split("\t")[:2] for ln in
                                    (od / "info.txt").read_text().splitlines() if "\t" in ln)
                        row.update(cold=wall, wall=wall, warm=False, iters=int(info["loops"]),
                                   process=wall)
                        P = np.loadtxt(od / "y.txt")
                row.update(rss=rss, rc=rc)
                if rc == 0:
                    row.update(rmse=rmse(P), surface=surf(P))
                    row["s_iter"] = row["wall"] / row["iters"] if row.get("iters") else None
                else:
                    row["error"] = "killed after the time limit" if rc == 124 else tail[-300:]
                rows.append(row)
                print(fmt_row(row), flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    # ratios to BCPD at the same size
    for r in rows:
        if "wall" not in r or r.get("key", "").startswith("bcpd"):
            continue
        ref_key = "bcpd++" if r["key"].endswith("-ds") else "bcpd-A"
        ref = next((q for q in rows if q["n"] == r["n"] and q.get("key") == ref_key
                    and "wall" in q), None)
        if ref:
            r["ratio"] = r["wall"] / ref["wall"]
            r["ratio_ref"] = ref_key
            if r.get("process"):  # a fresh process against BCPD's whole process
                r["process_ratio"] = r["process"] / ref["wall"]
    table = render(rows, notes, sizes)
    print()
    print(table)
    if a.out:
        cmdline = "python benchmarks/large.py " + " ".join(sys.argv[1:])
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(header(cmdline) + table + "\n")
        print(f"written: {a.out}")


def fmt_row(r):
    if "wall" not in r:
        return f"{r['n']:>7} {r['method']:<45} FAILED rc={r.get('rc')} {r.get('error', '')[:200]}"
    si = f"{r['s_iter']:.3f}" if r.get("s_iter") else "-"
    return (f"{r['n']:>7} {r['method']:<45} wall {r['wall']:8.2f} s (cold {r['cold']:.2f}) "
            f"iters {r.get('iters')} s/iter {si} RSS {r['rss']:.2f} GiB RMSE {r['rmse']:.4f} "
            f"surface {r['surface']:.4f}")


def _n(n):
    """20 000, 1 000 000: thousands separated by spaces."""
    return f"{n:,}".replace(",", " ")


def render(rows, notes, sizes):
    out = ["| M = N | method | wall s | cold s | process s | iterations | s / iteration | "
           "peak RSS GiB | RMSE | surface | time ratio to BCPD | process ratio |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["method"] == "unregistered":
            out.append(f"| {_n(r['n'])} | unregistered (surface floor {r['floor']:.4f}) | | | | | "
                       f"| | {r['rmse']:.4f} | {r['surface']:.4f} | | |")
            continue
        if "wall" not in r:
            out.append(f"| {_n(r['n'])} | {r['method']} | {r.get('error', 'failed')} | | | | | "
                       f"{r['rss']:.2f} | | | | |")
            continue
        it = r.get("iters")
        if r.get("refined"):  # the kept points' starts, then the full-resolution stage
            co = r["iters_detail"][:-1]
            it = (f"{' + '.join(map(str, co))} on {r.get('kept') or DS}, "
                  f"then {r['iters_detail'][-1]} on all")
        elif r.get("iters_detail") and len(r["iters_detail"]) > 1:
            it = f"{it} ({' + '.join(map(str, r['iters_detail']))})"
        wall = f"{r['wall']:.2f}" + ("" if r.get("warm") or r["key"].startswith(("bcpd", "rust"))
                                     else " (cold)")
        si = f"{r['s_iter']:.3f}" if r.get("s_iter") else "—"
        ratio = (f"{r['ratio']:.2f}× {'BCPD++' if r['ratio_ref'] == 'bcpd++' else '`-A`'}"
                 if "ratio" in r else "")
        cold = f"{r['cold']:.2f}" if not r["key"].startswith("bcpd") else "—"
        proc = f"{r['process']:.2f}" if r.get("process") else "—"
        pratio = f"{r['process_ratio']:.2f}×" if "process_ratio" in r else ""
        out.append(f"| {_n(r['n'])} | {r['method']} | {wall} | {cold} | {proc} | {it} | {si} | "
                   f"{r['rss']:.2f} | {r['rmse']:.4f} | {r['surface']:.4f} | {ratio} | {pratio} |")
    out.append("")
    out += [f"- {s}" for s in notes]
    return "\n".join(out)


def header(cmdline):
    import jax
    from _common import cpu_name, mem_gib

    cpu, mem = cpu_name(), mem_gib()
    return (f"# Large clouds: aniso_cpd_jax vs BCPD\n\n"
            f"Written by `benchmarks/large.py` (see its docstring for the setup and columns).\n\n"
            f"```\n{cmdline}\n```\n\n"
            f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC; {cpu}, {os.cpu_count()} cores, {mem:.0f} GiB; "
            f"load average at the end {os.getloadavg()[0]:.1f}; Python {platform.python_version()}; "
            f"jax {jax.__version__}; float64\n\n")


if __name__ == "__main__":
    main()
