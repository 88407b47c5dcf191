"""The local E-step (``register(estep="local")``) against the dense one: per E-step and end to end.

    python benchmarks/estep_local.py                           # everything, writes the table
    python benchmarks/estep_local.py --sizes 5000 --no-register  # quick: E-step timings only
    python benchmarks/estep_local.py --out benchmarks/results/estep_local.md

Data: ``aniso_cpd_jax.datasets.synthetic_case(n, stds=(0.005, 0.005, 0.03), seed=0)`` (the 3-D
"blob" surface, its smooth deformation and rotated anisotropic noise; the case of
``benchmarks/large.py``), float64.

1. **Per E-step** (one process, the two E-steps interleaved, minimum of ``--reps`` calls, after a
   warm-up call): the model at the truth (T = the noise-free deformed points) with
   Sigma = the true noise covariance + s^2 I for s in {0, 0.01, 0.02, 0.04} -- the converged state
   and three states on the way there (the registration passes through them in its last
   ~25 iterations; before that Sigma is so large that every pair is within reach).  Columns:
   the most chunks (of 8 slots) any point needs and the capacity beyond which the dense pass
   runs, whether it ran locally, its bound B on nll_local - nll_exact, and the actual
   differences to the dense statistics.  M = N = 100 000 runs the local E-step only (a dense
   E-step there takes ~30 s).
2. **End to end**, each mode in its own process: ``register(X, Y, low_rank=100, max_iter=50)``
   (default starts: "cold" and "isotropic", 2 x 50 iterations at most) with ``estep="dense"`` and
   ``"local"``.  wall = the first call (compilation included), compile = time to the first
   iteration's progress callback (compilation and the kernel's factorisation), RMSE = moved
   model vs the noise-free truth (one-to-one), and for "local" how many E-steps ran locally (of
   all E-steps executed, ``estep_local.PROBE``) and the seconds spent in dense and in local
   iterations (the gaps between consecutive E-steps, by the kind of the first).
3. **Two more rows** (not with ``--no-extra``): ``estep="local"`` with one start
   (``starts=("cold",)``: what the second start costs), and an experiment with a coarse-to-fine
   schedule (:func:`coarse_to_fine`, not a library feature): the large-Sigma phase, where every
   pair is within reach and the E-step must be dense, on a random quarter of the observed
   points (weight 4; all model points, so the transform's parameters carry over exactly) for
   25 iterations, then all points with the local E-step for at most 50 iterations.  Its
   "local E-steps" count only the fine phase.

Other processes share the machine's 2 cores: the load average is recorded; compare ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

HERE = Path(__file__).resolve().parent
STDS = (0.005, 0.005, 0.03)
SHIFTS = (0.0, 0.01, 0.02, 0.04)


def _case(n):
    from aniso_cpd_jax import datasets

    return datasets.synthetic_case(n, stds=STDS, seed=0)


def _rss_gib():
    try:
        with open("/proc/self/status") as fh:
            for ln in fh:
                if ln.startswith("VmHWM:"):
                    return int(ln.split()[1]) / 2**20
    except OSError:
        pass
    return None


# ----------------------------------------------------------------------------------------------
# workers
# ----------------------------------------------------------------------------------------------

def worker_estep(n: int, reps: int, dense: bool):
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from aniso_cpd_jax.estep import estep
    from aniso_cpd_jax.estep_local import estep_local

    case = _case(n)
    X, T = jnp.asarray(case.X), jnp.asarray(case.X_clean)
    one = jnp.ones(n)
    fd, fl = jax.jit(estep), jax.jit(estep_local)
    rows = []
    for s in SHIFTS:
        L = jnp.linalg.cholesky(jnp.asarray(case.cov + s * s * np.eye(3)))
        args = (X, T, L, 0.0, one, one)
        sl, info = jax.block_until_ready(fl(*args))
        sd = jax.block_until_ready(fd(*args)) if dense else None
        td, tl = [], []
        for _ in range(reps):
            if dense:
                t = time.perf_counter()
                jax.block_until_ready(fd(*args))
                td.append(time.perf_counter() - t)
            t = time.perf_counter()
            jax.block_until_ready(fl(*args))
            tl.append(time.perf_counter() - t)
        row = dict(n=n, s=s, local_s=min(tl), dense_s=min(td) if dense else None,
                   local=bool(info.local), cap=int(info.capacity), need=int(info.max_count),
                   bound=float(info.bound))
        if dense:
            row.update(dnll=float(sl.nll - sd.nll), dP1=float(jnp.max(jnp.abs(sl.P1 - sd.P1))),
                       dPX=float(jnp.max(jnp.abs(sl.PX - sd.PX))))
        rows.append(row)
        print(json.dumps(row), flush=True)
    return dict(rows=rows, rss=_rss_gib())


def coarse_to_fine(X, Y, key, k: int, it_c: int, it_f: int, callback=None):
    """The experiment of section 3: EM on (every k-th-random observed point with weight k, all
    model points) for ``it_c`` iterations (both default starts, the better one kept), then on
    all points with the local E-step for at most ``it_f`` iterations from there.  The model
    points and the prepared kernel are the same in both phases, so the parameters carry over
    exactly.  Normalisation and hyper-parameters as ``register``'s defaults (beta = lam = 2)."""
    import jax
    import jax.numpy as jnp

    from aniso_cpd_jax import em
    from aniso_cpd_jax.diff import solve_problem
    from aniso_cpd_jax.noise import NOISE_MODELS
    from aniso_cpd_jax.transforms import make_transform

    def norm(A):
        mu = A.mean(0)
        return mu, jnp.sqrt(jnp.mean(jnp.sum((A - mu) ** 2, 1)))

    xm, xs = norm(X)
    ym, ys = norm(Y)
    Xn, Yn = (X - xm) / xs, (Y - ym) / ys
    N, dt = X.shape[0], X.dtype
    sub = jnp.sort(jax.random.permutation(key, N)[: N // k])
    f = lambda v: jnp.asarray(v, dt)  # noqa: E731
    hyper = {"beta": f(2.0), "lam": f(2.0), "w": f(0.0), "tol": f(1e-5),
             "rms_ratio": norm(Xn)[1] / norm(Yn)[1], "scale_ratio": ys / xs, "x_scale": xs}
    tm = make_transform("nonrigid", low_rank=100)
    nm = NOISE_MODELS["anisotropic"]
    lim = max(1, it_c // 2)
    prob_c = em.make_problem(Xn[sub], Yn, jnp.full((N // k,), float(k), dt),
                             jnp.ones(Y.shape[0], dt), tm, nm, hyper, callback=callback,
                             warm_iters=lim)
    plan = em.StartPlan(names=("cold", "isotropic"), warm_limits=(0, lim), inits=(0, 0),
                        strategy="map", select="bic")
    out_c, info = solve_problem(prob_c, max_iter=it_c, plan=plan)
    prob_f = prob_c._replace(X=Xn, x_weights=jnp.ones(N, dt), warm_iters=0,
                             warm_noise=None, estep_mode="local")
    out_f = em.run_problem(prob_f, max_iter=it_f, theta0=(out_c.params, out_c.Sigma))
    return out_f.T * xs + xm, out_c.n_iter, out_f.n_iter, out_f.objective, out_f.history


def worker_register(n: int, mode: str):
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import aniso_cpd_jax as acpd
    from aniso_cpd_jax import estep_local

    case = _case(n)
    stamps, probes = [], []

    def cb(it, E, std):
        stamps.append(time.perf_counter())

    estep_local.PROBE = lambda info: probes.append((time.perf_counter(), bool(info.local)))
    t0 = time.perf_counter()
    if mode == "c2f":
        fn = jax.jit(lambda X, Y: coarse_to_fine(X, Y, jax.random.PRNGKey(0), 4, 25, 50, cb))
        moved, nc, nf, obj, hist = jax.block_until_ready(fn(jnp.asarray(case.X),
                                                            jnp.asarray(case.Y)))
        iters, start = [f"{int(nc)} coarse", f"{int(nf)} fine"], "—"
    else:
        kw = dict(starts=("cold",)) if mode == "local, one start" else {}
        res = acpd.register(case.X, case.Y, low_rank=100, max_iter=50,
                            estep="dense" if mode == "dense" else "local", callback=cb, **kw)
        jax.block_until_ready(res.moved)
        moved, obj, hist = res.moved, res.objective, res.history
        iters, start = [int(i) for i in np.asarray(res.start_iters)], int(res.start)
    wall = time.perf_counter() - t0
    rmse = float(np.sqrt(np.mean(np.sum((np.asarray(moved) - case.X_clean) ** 2, 1))))
    out = dict(n=n, mode=mode, wall=wall, compile=stamps[0] - t0 if stamps else None,
               iters=iters, start=start, rmse=rmse, objective=float(obj), rss=_rss_gib())
    h = np.asarray(hist)
    h = h[np.isfinite(h)]
    out["max_rise"] = float(np.max(np.diff(h))) if len(h) > 1 else None
    if probes:
        loc = np.array([p[1] for p in probes])
        out["n_local"], out["n_estep"] = int(loc.sum()), int(len(loc))
        # time of each iteration = gap to the next E-step, attributed to the kind of this one
        ts = np.array([p[0] for p in probes])
        gaps = np.diff(ts)
        out["t_dense"] = float(gaps[~loc[:-1]].sum())
        out["t_local"] = float(gaps[loc[:-1]].sum())
    return out


# ----------------------------------------------------------------------------------------------
# driver
# ----------------------------------------------------------------------------------------------

def child(args: list[str], timeout: float):
    cmd = [sys.executable, str(Path(__file__).resolve())] + args
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if p.returncode or not lines:
        raise RuntimeError(f"{' '.join(args)} failed:\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def fmt(v, f="{:.3g}"):
    return "—" if v is None else f.format(v)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="5000,20000,100000")
    ap.add_argument("--dense-max", type=int, default=20000, help="largest n with a dense E-step")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--register-n", type=int, default=20000)
    ap.add_argument("--no-register", action="store_true")
    ap.add_argument("--no-extra", action="store_true",
                    help="end to end: only dense and local (not the one-start and "
                         "coarse-to-fine rows)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--mode", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker == "estep":
        print("RESULT " + json.dumps(worker_estep(a.n, a.reps, a.n <= a.dense_max)))
        return
    if a.worker == "register":
        print("RESULT " + json.dumps(worker_register(a.n, a.mode)))
        return

    lines = []
    emit = lambda s="": (print(s, flush=True), lines.append(s))  # noqa: E731
    emit("# Local E-step vs dense: measurements")
    emit()
    emit(f"`python benchmarks/estep_local.py {' '.join(sys.argv[1:])}` — "
         f"{datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}, {platform.machine()}, "
         f"{os.cpu_count()} cores, load average at start {os.getloadavg()[0]:.2f} "
         f"(other jobs share the cores: compare ratios).  float64.")
    emit()
    emit("## Per E-step (model at the truth, Sigma = true noise covariance + s² I)")
    emit()
    emit("| M = N | s | dense s | local s | dense / local | ran local | capacity (chunks) | "
         "chunks needed | bound B | nll_local − nll_dense | max abs ΔP1 | max abs ΔPX |")
    emit("|---|---|---|---|---|---|---|---|---|---|---|---|")
    rss = {}
    for n in [int(v) for v in a.sizes.split(",") if v]:
        reps = a.reps if n <= a.dense_max else min(a.reps, 2)  # a 100 000 call takes seconds
        r = child(["--worker", "estep", "--n", str(n), "--reps", str(reps),
                   "--dense-max", str(a.dense_max)], timeout=3600)
        rss[n] = r["rss"]
        for w in r["rows"]:
            ratio = None if w["dense_s"] is None else w["dense_s"] / w["local_s"]
            emit(f"| {n} | {w['s']} | {fmt(w['dense_s'], '{:.4f}')} | {w['local_s']:.4f} | "
                 f"{fmt(ratio, '{:.1f}')} | {'yes' if w['local'] else 'no (dense)'} | "
                 f"{w['cap']} | {w['need']} | {fmt(w['bound'], '{:.2g}')} | "
                 f"{fmt(w.get('dnll'), '{:.2g}')} | {fmt(w.get('dP1'), '{:.2g}')} | "
                 f"{fmt(w.get('dPX'), '{:.2g}')} |")
    emit()
    emit("Peak RSS of each E-step process (GiB): "
         + ", ".join(f"M = N = {n}: {fmt(v, '{:.2f}')}" for n, v in rss.items()) + ".")
    emit()
    emit(f"load average now {os.getloadavg()[0]:.2f}")
    if not a.no_register:
        n = a.register_n
        emit()
        emit(f"## End to end, M = N = {n}: `register(X, Y, low_rank=100, max_iter=50, estep=...)`")
        emit()
        emit("| estep | wall s (first call) | compile s | iterations (cold, isotropic) | chosen | "
             "RMSE | objective | largest rise of E | local E-steps | s in dense / local "
             "iterations | peak RSS GiB |")
        emit("|---|---|---|---|---|---|---|---|---|---|---|")
        res = {}
        for mode in ("dense", "local") + (() if a.no_extra else ("local, one start", "c2f")):
            r = child(["--worker", "register", "--n", str(n), "--mode", mode], timeout=3600)
            res[mode] = r
            nl = "—" if "n_local" not in r else f"{r['n_local']} / {r['n_estep']}"
            split = "—" if "t_dense" not in r else f"{r['t_dense']:.1f} / {r['t_local']:.1f}"
            emit(f"| {mode} | {r['wall']:.1f} | {fmt(r['compile'], '{:.1f}')} | {r['iters']} | "
                 f"{r['start']} | {r['rmse']:.4f} | {r['objective']:.3f} | "
                 f"{fmt(r['max_rise'], '{:.2g}')} | {nl} | {split} | {fmt(r['rss'], '{:.2f}')} |")
        emit()
        emit(f"dense / local wall time: {res['dense']['wall'] / res['local']['wall']:.2f}; "
             f"load average now {os.getloadavg()[0]:.2f}")
    if a.out:
        Path(a.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
