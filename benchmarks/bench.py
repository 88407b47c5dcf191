"""Speed, memory and accuracy of aniso_cpd_jax against the CPD libraries users pick today.

    python benchmarks/bench.py                       # quick: M = N in {500, 1000, 2000}
    python benchmarks/bench.py --sizes 500,1000,2000,5000,20000 --repeats 3
    python benchmarks/bench.py --big                 # + 30000 aniso low_rank=100, 100000 low rank
    python benchmarks/bench.py --floor-only          # E-step pairs/s vs the exp+GEMM floor

Every measurement runs in its own subprocess (``--worker``), so peak RSS is per run and no
library's thread pools or caches leak into another's timing.  Runs are interleaved (for each
repeat, every (size, method) once, in a fixed rotating order) and the table reports medians,
because the benchmark machine is shared.  All methods do the same non-rigid CPD model
(beta = 2, lambda = alpha = 2, w = 0) for the same number of EM iterations (tolerance 0) on the
same data: a 3-D shape, its smooth deformation (the noise-free target) and an observation with
rotated anisotropic Gaussian noise (std 0.01, 0.01, 0.05 of the RMS radius), one-to-one and
shuffled (``aniso_cpd_jax.datasets``); ``--shapes bunny`` adds the Stanford bunny from
../shared/data (subsampled to M, deformed the same way) when present.

Columns: s/iteration (warm: the compiled function's second call, divided by the iteration count;
for this library the cold first call, compile included, is reported separately), ratio = the
peer's s/iteration over this library's like-for-like configuration (exact isotropic vs exact
peers, rank K vs rank K; > 1 means this library is faster), peak RSS of the process, RMSE of the
moved points to the noise-free target.

Peers (``pip install -e .[bench]``): pycpd (DeformableRegistration, exact), cycpd
(deformable_registration, exact ``low_rank=False`` and rank K ``num_eig=K``; its rigid/affine
paths break on NumPy 2 and are not used), rustcpd (register_deformable, exact ``low_rank=None``
and rank K; its default is ``low_rank=300``), probreg (NonRigidCPD, exact; needs libusb for
open3d).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
SHARED = HERE.parent.parent / "shared" / "data"
BETA, LAM = 2.0, 2.0

# largest M = N each peer is run at by default (memory / time: most build the M x N posterior)
PEER_MAX = {"pycpd": 2000, "probreg": 2000, "cycpd": 5000, "rustcpd": 5000}
PEER_MAX_LOW_RANK = {"cycpd": 5000, "rustcpd": 20000}
OURS_EXACT_MAX = 5000


# ----------------------------------------------------------------------------------------------
# data
# ----------------------------------------------------------------------------------------------

def make_data(shape: str, n: int, seed: int = 0):
    import numpy as np

    from aniso_cpd_jax import datasets as ds

    if shape == "blob":
        c = ds.synthetic_case(n=n, seed=seed)
        return c.X, c.Y, c.X_clean
    if shape == "bunny":
        P = np.loadtxt(SHARED / "cpd" / "bunny_Y.txt")
        rng = np.random.default_rng(seed)
        idx = rng.choice(len(P), size=min(n, len(P)), replace=False)
        Y = P[idx]
        Y = Y - Y.mean(0)
        Y = Y / np.sqrt(np.mean(np.sum(Y**2, 1)))
        Xc = ds.smooth_deformation(Y, amplitude=0.06, seed=seed + 1)
        R = ds.random_rotation(3, rng)
        X = Xc + ds.anisotropic_noise(len(Y), np.array([0.01, 0.01, 0.05]), R, seed=seed + 2)
        perm = rng.permutation(len(X))
        return X[perm], Y, Xc
    raise ValueError(shape)


# ----------------------------------------------------------------------------------------------
# one run (inside the worker subprocess)
# ----------------------------------------------------------------------------------------------

def run_ours(X, Y, iters, noise, low_rank, cold_only=False):
    import jax

    jax.config.update("jax_enable_x64", True)
    import aniso_cpd_jax as acpd

    def call():
        # one start: s/iteration is the cost of one EM iteration (the default non-rigid
        # anisotropic run has two starts, so twice the iterations; benchmarks/starts.py cost)
        r = acpd.register(X, Y, noise=noise, low_rank=low_rank, beta=BETA, lam=LAM, w=0.0,
                          max_iter=iters, tol=0.0, normalize=False, starts=("cold",))
        jax.block_until_ready(r.moved)
        return r

    t = time.perf_counter()
    r = call()
    cold = time.perf_counter() - t
    if cold_only:  # the big one-off runs: s/iteration includes the compilation
        warm = cold
    else:
        t = time.perf_counter()
        r = call()
        warm = time.perf_counter() - t
    assert int(r.n_iter) == iters, int(r.n_iter)
    import numpy as np

    return np.asarray(r.moved), warm, cold


def run_pycpd(X, Y, iters, low_rank):
    from pycpd import DeformableRegistration

    t = time.perf_counter()
    reg = DeformableRegistration(X=X, Y=Y, alpha=LAM, beta=BETA, max_iterations=iters,
                                 tolerance=0.0)
    TY, _ = reg.register()
    return TY, time.perf_counter() - t, None


def run_cycpd(X, Y, iters, low_rank):
    from cycpd import deformable_registration

    t = time.perf_counter()
    kw = dict(low_rank=False) if low_rank is None else dict(low_rank=True, num_eig=low_rank)
    reg = deformable_registration(X=X, Y=Y, alpha=LAM, beta=BETA, max_iterations=iters,
                                  tolerance=0.0, verbose=False, print_reg_params=False, **kw)
    reg.A_times, reg.B_times, reg.solve_times = [], [], []  # cycpd 0.28's exact path forgets these
    TY, _ = reg.register()
    return TY, time.perf_counter() - t, None


def run_rustcpd(X, Y, iters, low_rank):
    import rustcpd

    t = time.perf_counter()
    kw = {}
    if low_rank is not None and len(Y) > 5000:
        kw = dict(low_rank_method="pivoted_cholesky")  # "eigen" forms G and needs M^3
    r = rustcpd.register_deformable(X, Y, alpha=LAM, beta=BETA, low_rank=low_rank,
                                    max_iterations=iters, tolerance=0.0, outlier_weight=0.0,
                                    normalize=False, **kw)
    return r.points, time.perf_counter() - t, None


def run_probreg(X, Y, iters, low_rank):
    from probreg import cpd

    t = time.perf_counter()
    reg = cpd.NonRigidCPD(Y.copy(), beta=BETA, lmd=LAM)
    res = reg.registration(X.copy(), w=0.0, maxiter=iters, tol=-1.0)
    TY = res.transformation.transform(Y.copy())
    return TY, time.perf_counter() - t, None


RUNNERS = {"pycpd": run_pycpd, "cycpd": run_cycpd, "rustcpd": run_rustcpd,
           "probreg": run_probreg}


def worker(spec: dict) -> dict:
    import numpy as np

    X, Y, Xc = make_data(spec["shape"], spec["n"])
    lib, iters, lr = spec["lib"], spec["iters"], spec["low_rank"]
    if lib == "ours":
        TY, total, cold = run_ours(X, Y, iters, spec["noise"], lr, spec.get("once", False))
    else:
        TY, total, cold = RUNNERS[lib](X, Y, iters, lr)
    TY = np.asarray(TY)
    rmse = float(np.sqrt(np.mean(np.sum((TY - Xc) ** 2, axis=1))))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # MiB (Linux: kB)
    return dict(spec, s_per_iter=total / iters, cold=cold, rss_mib=rss, rmse=rmse)


def floor_worker(n: int, block: int | None) -> dict:
    """E-step pairs/s at M = N = n against this machine's exp + GEMM floor (same tiles)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from jax import lax

    jax.config.update("jax_enable_x64", True)
    from aniso_cpd_jax.estep import choose_block, estep

    rng = np.random.default_rng(0)
    X = jnp.asarray(rng.standard_normal((n, 3)) * 0.5)
    T = jnp.asarray(rng.standard_normal((n, 3)) * 0.5)
    L = jnp.linalg.cholesky(jnp.eye(3) * 0.05)
    ones = jnp.ones(n)
    B = block or choose_block(n, n)
    nb = -(-n // B)
    Xp = jnp.concatenate([X, jnp.zeros((nb * B - n, 3))]).reshape(nb, B, 3)
    A = jnp.concatenate([T, jnp.ones((n, 1))], axis=1)

    f_e = jax.jit(lambda X, T: estep(X, T, L, jnp.asarray(0.1), ones, ones, block=B))

    def floor(A, Xp):  # one GEMM (M, d+1) x (d+1, B) and one exp per pair, then a column sum
        def body(c, Xb):
            Xa = jnp.concatenate([Xb, jnp.ones_like(Xb[:, :1])], axis=1)
            return c + jnp.sum(jnp.exp(-jnp.abs(A @ Xa.T))), None
        return lax.scan(body, jnp.zeros(()), Xp)[0]

    f_f = jax.jit(floor)
    f_x = jax.jit(lambda A, Xp: jnp.sum(jnp.exp(-jnp.abs(A[:, :1] + Xp[0, :, 0][None, :]))))
    for f, a in ((f_e, (X, T)), (f_f, (A, Xp))):
        jax.block_until_ready(f(*a))
    te, tf = [], []
    for _ in range(7):  # interleaved
        for f, a, acc in ((f_e, (X, T), te), (f_f, (A, Xp), tf)):
            t = time.perf_counter()
            jax.block_until_ready(f(*a))
            acc.append(time.perf_counter() - t)
    a = rng.standard_normal((n, min(n, 2000)))
    t = time.perf_counter()
    np.exp(a)
    tnp = (time.perf_counter() - t) * n / a.shape[1]
    del f_x
    te, tf = float(np.median(te)), float(np.median(tf))
    return dict(n=n, block=B, estep_s=te, floor_s=tf, numpy_exp_s=tnp,
                estep_pairs_per_s=n * n / te, floor_pairs_per_s=n * n / tf)


# ----------------------------------------------------------------------------------------------
# driver
# ----------------------------------------------------------------------------------------------

def spawn(spec: dict, timeout: float) -> dict:
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(spec)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env,
                           cwd=str(HERE.parent))
    except subprocess.TimeoutExpired:
        return dict(spec, error=f"timeout {timeout:.0f}s")
    for line in reversed(p.stdout.splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    return dict(spec, error=(p.stderr.strip().splitlines() or ["no output"])[-1][:200])


def peer_available(lib: str) -> bool:
    code = {"pycpd": "import pycpd", "cycpd": "import cycpd", "rustcpd": "import rustcpd",
            "probreg": "from probreg import cpd"}[lib]
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    return r.returncode == 0


def configs(sizes, ranks, peers, shapes, big, exact=True):
    out = []
    for shape in shapes:
        for n in sizes:
            if shape != "blob" and n > 8171:
                continue
            it = 20 if n <= 2000 else 10
            base = dict(shape=shape, n=n, iters=it)
            if exact and n <= OURS_EXACT_MAX:
                out.append(dict(base, lib="ours", noise="isotropic", low_rank=None))
                out.append(dict(base, lib="ours", noise="anisotropic", low_rank=None))
                for p in peers:
                    if n <= PEER_MAX[p]:
                        out.append(dict(base, lib=p, noise="isotropic", low_rank=None))
            for K in ranks:
                if K >= n:
                    continue
                out.append(dict(base, lib="ours", noise="isotropic", low_rank=K))
                out.append(dict(base, lib="ours", noise="anisotropic", low_rank=K))
                for p in peers:
                    if p in PEER_MAX_LOW_RANK and n <= PEER_MAX_LOW_RANK[p]:
                        out.append(dict(base, lib=p, noise="isotropic", low_rank=K))
    if big:
        out.append(dict(shape="blob", n=30000, iters=10, lib="ours", noise="anisotropic",
                        low_rank=100, once=True))
        out.append(dict(shape="blob", n=100000, iters=3, lib="ours", noise="anisotropic",
                        low_rank=100, once=True))
    return out


def label(c):
    lr = "exact" if c["low_rank"] is None else f"K={c['low_rank']}"
    if c["lib"] == "ours":
        return f"aniso_cpd_jax {c['noise'][:5]} {lr}"
    return f"{c['lib']} {lr}"


def median(v):
    v = sorted(v)
    k = len(v)
    return None if k == 0 else (v[k // 2] if k % 2 else 0.5 * (v[k // 2 - 1] + v[k // 2]))


def table(results, floors):
    rows = {}
    for r in results:
        key = (r["shape"], r["n"], label(r))
        rows.setdefault(key, []).append(r)
    agg = {}
    for key, rs in rows.items():
        ok = [r for r in rs if "error" not in r]
        if not ok:
            agg[key] = dict(error=rs[0]["error"], iters=rs[0]["iters"], low_rank=rs[0]["low_rank"],
                            lib=rs[0]["lib"])
            continue
        agg[key] = dict(s=median([r["s_per_iter"] for r in ok]),
                        cold=median([r["cold"] for r in ok if r.get("cold") is not None]),
                        rss=max(r["rss_mib"] for r in ok), rmse=median([r["rmse"] for r in ok]),
                        runs=len(ok), iters=ok[0]["iters"], low_rank=ok[0]["low_rank"],
                        lib=ok[0]["lib"])
    lines = []
    hdr = (f"{'shape':6} {'M=N':>6} {'method':34} {'iters':>5} {'s/iter':>9} {'ratio':>7} "
           f"{'cold s':>7} {'RSS MiB':>8} {'RMSE':>9} {'runs':>4}")
    lines.append(hdr)
    lines.append("-" * len(hdr))
    for key in sorted(agg, key=lambda k: (k[0], k[1], not k[2].startswith("aniso_cpd_jax"),
                                          "exact" not in k[2], k[2])):
        shape, n, lab = key
        a = agg[key]
        if "error" in a:
            lines.append(f"{shape:6} {n:>6} {lab:34} {a['iters']:>5}   ({a['error']})")
            continue
        ratio = ""
        if a["lib"] != "ours":
            lr = "exact" if a["low_rank"] is None else f"K={a['low_rank']}"
            ref = agg.get((shape, n, f"aniso_cpd_jax isotr {lr}"))
            if ref and "s" in ref:
                ratio = f"{a['s'] / ref['s']:.1f}x"
        cold = f"{a['cold']:.2f}" if a.get("cold") is not None else ""
        lines.append(f"{shape:6} {n:>6} {lab:34} {a['iters']:>5} {a['s']:>9.4f} {ratio:>7} "
                     f"{cold:>7} {a['rss']:>8.0f} {a['rmse']:>9.2e} {a['runs']:>4}")
    if floors:
        lines.append("")
        lines.append("E-step (float64, d = 3, streamed) vs this machine's floor (one GEMM + one exp "
                     "per pair, same tiles):")
        for f in floors:
            if "error" in f:
                lines.append(f"  M=N={f.get('n')}: {f['error']}")
                continue
            lines.append(f"  M=N={f['n']:>6} block {f['block']:>4}: E-step {f['estep_s']*1e3:8.1f} ms "
                         f"= {f['estep_pairs_per_s']/1e6:6.0f} Mpairs/s; floor {f['floor_s']*1e3:8.1f} ms "
                         f"= {f['floor_pairs_per_s']/1e6:6.0f} Mpairs/s; E-step/floor "
                         f"{f['estep_s']/f['floor_s']:.2f}x (numpy exp alone: {f['numpy_exp_s']*1e3:.1f} ms)")
    return "\n".join(lines)


def machine():
    import importlib.metadata as md

    from _common import cpu_name, mem_gib

    cpu = cpu_name()

    vers = []
    for p in ("jax", "pycpd", "cycpd", "rustcpd", "probreg", "numpy"):
        try:
            vers.append(f"{p} {md.version(p)}")
        except md.PackageNotFoundError:
            pass
    return (f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC; {cpu}, {os.cpu_count()} cores, "
            f"{mem_gib():.0f} GiB; load avg {os.getloadavg()[0]:.1f}; {platform.python_version()}; "
            + ", ".join(vers))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="500,1000,2000", help="comma-separated M = N")
    ap.add_argument("--ranks", default="100", help="comma-separated low ranks K ('' for none)")
    ap.add_argument("--peers", default="pycpd,cycpd,rustcpd,probreg")
    ap.add_argument("--shapes", default="blob", help="blob (generated) and/or bunny (shared data)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-exact", action="store_true", help="only the low-rank configurations")
    ap.add_argument("--big", action="store_true", help="30000 aniso K=100 and 100000 (once each)")
    ap.add_argument("--floor", default="2000,5000", help="sizes for the E-step floor ('' for none)")
    ap.add_argument("--floor-only", action="store_true")
    ap.add_argument("--timeout", type=float, default=900.0, help="per run, seconds")
    ap.add_argument("--json", default=None, help="also write all raw results here")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--floor-worker", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        print(json.dumps(worker(json.loads(a.worker))), flush=True)
        return
    if a.floor_worker:
        print(json.dumps(floor_worker(int(a.floor_worker), None)), flush=True)
        return

    print(machine(), flush=True)
    floors = []
    for n in [int(s) for s in a.floor.split(",") if s]:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--floor-worker", str(n)]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=a.timeout, cwd=str(HERE.parent))
        line = next((ln for ln in reversed(p.stdout.splitlines()) if ln.startswith("{")), None)
        floors.append(json.loads(line) if line else dict(n=n, error=p.stderr.strip()[-200:]))
    if a.floor_only:
        print(table([], floors))
        return
    peers = [p for p in a.peers.split(",") if p]
    missing = [p for p in peers if not peer_available(p)]
    for p in missing:
        print(f"peer {p}: not importable, skipped (pip install -e .[bench])", flush=True)
    peers = [p for p in peers if p not in missing]
    shapes = [s for s in a.shapes.split(",") if s]
    if "bunny" in shapes and not (SHARED / "cpd" / "bunny_Y.txt").exists():
        shapes.remove("bunny")
    sizes = [int(s) for s in a.sizes.split(",") if s]
    ranks = [int(s) for s in a.ranks.split(",") if s]
    cfgs = configs(sizes, ranks, peers, shapes, a.big, exact=not a.no_exact)
    results = []
    for rep in range(a.repeats):
        order = cfgs[rep % max(len(cfgs), 1):] + cfgs[:rep % max(len(cfgs), 1)]  # rotate
        for c in order:
            if c.get("once") and rep > 0:
                continue
            r = spawn(c, a.timeout)
            results.append(r)
            msg = r.get("error") or (f"{r['s_per_iter']:.4f} s/it, {r['rss_mib']:.0f} MiB, "
                                     f"rmse {r['rmse']:.2e}")
            print(f"  [{rep}] {c['shape']} {c['n']} {label(c)}: {msg}", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(dict(machine=machine(), results=results, floors=floors), indent=1))
    print()
    print(machine())
    print(table(results, floors))


if __name__ == "__main__":
    main()
