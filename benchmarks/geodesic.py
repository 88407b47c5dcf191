"""Geodesic against Gaussian motion coherence on an articulated shape.

The package's 2-D hand (``datasets.articulated_case``: a palm and four fingers 0.04 apart, the
first finger rotated outwards by 26-44 degrees about its base, noise 0.01, a small global motion)
is registered with non-rigid CPD (defaults otherwise: anisotropic noise, two starts) under the
Gaussian kernel, under ``GeodesicKernel(neighbors=6)`` (the Gaussian of the model's
6-nearest-neighbour graph distances, ``"geodesic"``) and under its heat-kernel form
(``method="heat"``), each at several beta and the same rank.  Prints per seed and kernel
the RMSE of the bent finger and of all points against the known truth, then per kernel and beta
the successes (bent finger RMSE below ``--success``), the medians, the whole registration's
time per EM iteration against the Gaussian kernel's (warm), and the EM iteration's own cost
and the kernel's one-off set-up, from warm runs of 10 and 210 iterations (the faster of two).

    python benchmarks/geodesic.py                       # 10 seeds, beta 2 and 1, rank 100
    python benchmarks/geodesic.py --seeds 20 --betas 2 1 0.7 --rank 0   # 0: the exact kernel
    python benchmarks/geodesic.py --bcpd /path/to/bcpd  # also BCPD, Gaussian and geodesic (-G)
    python benchmarks/geodesic.py --rotate 70 --transform rigid+nonrigid --betas 1

``--rotate DEG`` turns the observed hand (and the truth) by DEG degrees about the origin and
shifts it by (0.4, -0.2), out of the non-rigid model's reach; ``--transform rigid+nonrigid``
registers every kernel with the joint similarity + deformation model instead.

With ``--bcpd`` the same cases also go to BCPD (Hirose; its geodesic kernel is GBCPD's ``-G
geodesic,tau,k,r`` on its own k-nearest-neighbour graph of the model, k = ``--neighbors``, r
= ``--bcpd-radius``, tau = ``--bcpd-tau``), with lambda 2, the same beta (a width in this
library's frame: BCPD's number is ``sqrt(d)`` times larger for the same width, see
``--bcpd-beta-frame``) and rank, at most 150 iterations and tolerance 1e-5 (``-l2 -b<beta>
-K<rank> -n150 -c1e-5``), one process per run; BCPD's model is Bayesian (its own similarity
transform and priors), so only the errors against the truth are compared.  Its rows report
the whole process's time per iteration, not a warm call's.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets  # noqa: E402


def rms(A, B):
    return float(np.sqrt(np.mean(np.sum((np.asarray(A) - np.asarray(B)) ** 2, axis=1))))


def turned(P, degrees):
    """P (n, 2) turned by ``degrees`` about the origin and shifted by (0.4, -0.2); P itself
    for 0."""
    if not degrees:
        return P
    th = np.deg2rad(degrees)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return P @ R.T + np.array([0.4, -0.2])


def run_bcpd(binary, X, Y, beta, extra=()):
    """BCPD on (X fixed, Y moving): (moved Y, iterations, whole-process seconds)."""
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        np.savetxt(d / "X.txt", X, delimiter="\t")
        np.savetxt(d / "Y.txt", Y, delimiter="\t")
        cmd = [binary, "-x", str(d / "X.txt"), "-y", str(d / "Y.txt"), "-l2", f"-b{beta:g}",
               "-n150", "-c1e-5", *extra, "-syt", "-q", "-o", str(d) + "/"]
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        dt = time.perf_counter() - t0
        if p.returncode != 0:
            raise RuntimeError(f"bcpd failed ({p.returncode}): {(p.stdout + p.stderr)[-500:]}")
        info = dict(ln.split("\t")[:2] for ln in (d / "info.txt").read_text().splitlines()
                    if "\t" in ln)
        return np.loadtxt(d / "y.txt"), int(info["loops"]), dt


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--betas", type=float, nargs="+", default=[2.0, 1.0])
    ap.add_argument("--rank", type=int, default=100, help="low_rank of both kernels (0: exact)")
    ap.add_argument("--neighbors", type=int, default=6,
                    help="the graph's k (6: no edge between fingers at this spacing; 8 has one)")
    ap.add_argument("--rotate", type=float, default=0.0,
                    help="turn the observed hand by this many degrees (and shift it)")
    ap.add_argument("--transform", default="nonrigid", choices=("nonrigid", "rigid+nonrigid"),
                    help="the transform every kernel is registered with")
    ap.add_argument("--mesh", action="store_true",
                    help="the geodesic kernels on the hand's triangle mesh (faces=) instead of "
                         "its k-nearest-neighbour graph")
    ap.add_argument("--spacing", type=float, default=0.035,
                    help="the hand's sample spacing (0.035: 1396 points; 0.0125: ~11 000)")
    ap.add_argument("--downsample", type=int, default=None, metavar="K",
                    help="register every kernel with downsample=K (the geodesic kernel on K "
                         "kept points, the field carried to every point along the mesh)")
    ap.add_argument("--cost-only", action="store_true",
                    help="only the EM iteration's cost and the kernel set-up (no seeds)")
    ap.add_argument("--success", type=float, default=0.05,
                    help="a run succeeds when the bent finger's RMSE is below this (finger "
                         "width 0.16, noise 0.01)")
    ap.add_argument("--bcpd", default=None, help="a BCPD binary: also run BCPD's Gaussian and "
                    "geodesic kernels on the same cases")
    ap.add_argument("--bcpd-tau", type=float, default=1.0,
                    help="BCPD -G's tau: its kernel is tau geodesic + (1 - tau) Gaussian (1: "
                         "geodesic only)")
    ap.add_argument("--bcpd-beta-frame", choices=("ours", "nominal"), default="ours",
                    help="'ours' (default): pass BCPD beta * sqrt(d), the same width in our "
                         "frame (BCPD scales each set by its per-coordinate RMS spread, this "
                         "library by its RMS distance from the mean, sqrt(d) times that); "
                         "'nominal': the same number")
    ap.add_argument("--bcpd-radius", type=float, default=1.0,
                    help="BCPD -G's neighbour radius (its normalised units; 1.0: k decides)")
    a = ap.parse_args(argv)
    rank = None if a.rank == 0 else a.rank
    case = lambda seed: datasets.articulated_case(seed, spacing=a.spacing,  # noqa: E731
                                                  mesh=a.mesh)

    def kernels_of(c):
        g = dict(faces=c.faces) if a.mesh else dict(neighbors=a.neighbors)
        return {"gaussian": "gaussian", "geodesic": acpd.GeodesicKernel(**g),
                "heat": acpd.GeodesicKernel(**g, method="heat")}

    kernels = kernels_of(case(0))
    res = {}
    per_it = {}
    print(f"{'seed':>4} {'beta':>5} {'kernel':>9} {'finger':>8} {'all':>8} {'iters':>5} {'s':>6}")
    for seed in range(0 if a.cost_only else a.seeds):
        c = case(seed)
        kernels = kernels_of(c)
        f = c.part == c.bent
        X, truth = turned(c.X, a.rotate), turned(c.truth, a.rotate)

        def record(name, beta, m, iters, dt, timed):
            """One run's errors against the truth, its time per iteration (when ``timed``)."""
            if timed:
                per_it.setdefault((name, beta), []).append(dt / max(iters, 1))
            ef, ea = rms(m[f], truth[f]), rms(m, truth)
            res.setdefault((name, beta), []).append((ef, ea))
            print(f"{seed:>4} {beta:>5.2f} {name:>9} {ef:>8.4f} {ea:>8.4f} {iters:>5} "
                  f"{dt:>6.2f}", flush=True)

        for beta in a.betas:
            for name, kern in kernels.items():
                t0 = time.perf_counter()
                r = acpd.register(X, c.Y, beta=beta, low_rank=rank, kernel=kern,
                                  transform=a.transform, downsample=a.downsample)
                r.moved.block_until_ready()
                dt = time.perf_counter() - t0
                # warm from seed 1 (seed 0 compiled)
                record(name, beta, np.asarray(r.moved), int(np.sum(np.asarray(r.start_iters))),
                       dt, seed > 0)
            K = () if rank is None else (f"-K{rank}",)
            peers = {} if not a.bcpd else {
                "bcpd": K, "bcpd-geo": K + ("-G", f"geodesic,{a.bcpd_tau:g},{a.neighbors},"
                                                  f"{a.bcpd_radius:g}")}
            for name, extra in peers.items():
                bb = beta * (np.sqrt(c.Y.shape[1]) if a.bcpd_beta_frame == "ours" else 1.0)
                record(name, beta, *run_bcpd(a.bcpd, X, c.Y, bb, extra), True)
    # the EM iteration's own cost and the kernel's one-off cost, from warm runs of two
    # lengths (one start, tol=0: every iteration runs; the faster of two runs of each)
    c = case(0)
    kernels = kernels_of(c)
    cost = {}
    for beta in a.betas:
        for name, kern in kernels.items():
            ts = {10: [], 210: []}
            for n in (10, 210, 10, 210, 10, 210):  # the first of each length compiles
                t0 = time.perf_counter()
                r = acpd.register(turned(c.X, a.rotate), c.Y, beta=beta, low_rank=rank,
                                  kernel=kern, tol=0.0, max_iter=n, starts=("cold",),
                                  transform=a.transform, downsample=a.downsample)
                r.moved.block_until_ready()
                ts[n].append(time.perf_counter() - t0)
            short, long_ = min(ts[10][1:]), min(ts[210][1:])
            it = (long_ - short) / 200
            cost[(name, beta)] = (it, short - 10 * it)
    graph = "the hand's mesh" if a.mesh else f"its {a.neighbors}-nearest-neighbour graph"
    kept = "" if a.downsample is None else f", downsample={a.downsample} (RMSE over every point)"
    print(f"\n{len(c.Y)} model points; rank {a.rank or 'exact'}; success: bent "
          f"finger RMSE < {a.success}; transform {a.transform}, observed hand turned by "
          f"{a.rotate:g} degrees; geodesic kernels on {graph}{kept}")
    if a.cost_only:
        for (name, beta), (it, setup) in cost.items():
            print(f"beta {beta:>4.2f} {name:>9}: EM iteration "
                  f"{it / cost[('gaussian', beta)][0]:.2f}x the Gaussian kernel's "
                  f"({it * 1e3:.2f} ms), kernel set-up {setup:.2f} s")
        return 0
    for beta in a.betas:
        g = np.asarray(res[("gaussian", beta)])
        t_gau = np.median(per_it.get(("gaussian", beta), [np.nan]))
        for name in kernels:
            v = np.asarray(res[(name, beta)])
            t = np.median(per_it.get((name, beta), [np.nan]))
            it, setup = cost[(name, beta)]
            print(f"beta {beta:>4.2f} {name:>9}: success {int(np.sum(v[:, 0] < a.success)):>2}/"
                  f"{len(v)}, median finger {np.median(v[:, 0]):.4f}, all {np.median(v[:, 1]):.4f}; "
                  f"against gaussian: finger median {np.median(v[:, 0]) / np.median(g[:, 0]):.3f}, "
                  f"whole registration {t / t_gau:.2f}x, EM iteration "
                  f"{it / cost[('gaussian', beta)][0]:.2f}x, kernel set-up {setup:.2f} s")
        for name in ("bcpd", "bcpd-geo") if a.bcpd else ():
            v = np.asarray(res[(name, beta)])
            t = np.median(per_it[(name, beta)])
            print(f"beta {beta:>4.2f} {name:>9}: success {int(np.sum(v[:, 0] < a.success)):>2}/"
                  f"{len(v)}, median finger {np.median(v[:, 0]):.4f}, all {np.median(v[:, 1]):.4f}; "
                  f"against our gaussian: finger median "
                  f"{np.median(v[:, 0]) / np.median(g[:, 0]):.3f}; whole process "
                  f"{t * 1e3:.1f} ms per iteration (ours, warm: {t_gau * 1e3:.1f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
