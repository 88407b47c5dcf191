"""Time to first result: tracing, lowering and XLA compilation against the warm call, per
configuration, each in a fresh process (empty in-memory caches; no persistent cache unless
--cache DIR).

    python benchmarks/compile.py                       # every configuration, markdown table
    python benchmarks/compile.py --only defaults,grad  # a subset (names below)
    python benchmarks/compile.py --list
    python benchmarks/compile.py --float32
    python benchmarks/compile.py --cache /tmp/acpd-cache --only defaults   # run twice: hits
    python benchmarks/compile.py --only defaults_jit,vmap_grad \
        --xla-option xla_cpu_use_fusion_emitters=false   # per-program XLA options of jax.jit
    python benchmarks/compile.py --threads --repeat 2  # does XLA use both cores? (see threads())
    git worktree add /tmp/before <commit>                        # an earlier version of the package
    python benchmarks/compile.py --compare /tmp/before --repeat 2   # before/after, interleaved

Columns: programs (XLA compilations in the first call), trace / lower / XLA seconds (JAX's
monitoring events), first call, warm call (the same call again), first / warm, and the size of
the StableHLO text of the first call's programs (KiB; a separate, dumped recompilation after
the timed calls, so it does not touch the timings).  Machines and load differ: compare ratios
within one run.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

# name: (points, register keyword arguments, mode); modes: "forward" (register), "callback"
# (register with a progress callback: the chunked programs), "grad" (jit(value_and_grad) of a
# loss of the moved points w.r.t. Y), "vmap" / "vmap_grad" (8 pairs through jax.vmap(register),
# max_iter=60, forward or jit(value_and_grad)), "batch" (register_batch of 8 pairs), "jit"
# (register inside the caller's own jax.jit, which is where --xla-option applies to a forward run),
# "estep" (the dense E-step alone, jitted), "minimal" (minimal_cpd below, jitted)
CONFIGS = {
    "defaults": (1000, {}, "forward"),
    "defaults_jit": (1000, {}, "jit"),
    "cold": (1000, {"starts": ("cold",)}, "forward"),
    "isotropic": (1000, {"noise": "isotropic"}, "forward"),
    "diagonal": (1000, {"noise": "diagonal"}, "forward"),
    "rigid": (1000, {"transform": "rigid"}, "forward"),
    "affine": (1000, {"transform": "affine"}, "forward"),
    "rigid+nonrigid": (1000, {"transform": "rigid+nonrigid"}, "forward"),
    "low_rank": (1000, {"low_rank": 100}, "forward"),
    "local": (1000, {"estep": "local"}, "forward"),
    "x_cov": (1000, {"x_cov": "iso"}, "forward"),
    "landmarks": (1000, {"landmarks": "some"}, "forward"),
    "callback": (1000, {}, "callback"),
    "grad": (400, {}, "grad"),
    "grad_unrolled": (400, {"grad_mode": "unrolled", "max_iter": 40}, "grad"),
    "vmap": (400, {"max_iter": 60}, "vmap"),
    "vmap_grad": (400, {"max_iter": 60}, "vmap_grad"),
    "batch": (400, {"max_iter": 60}, "batch"),
    "large_5000_rank100": (5000, {"low_rank": 100}, "forward"),
    # from 10 000 points the default runs the starts on 5000 points of each set, then one start
    # on all points (two stages of programs); "_full": every start on all points
    "large_12000_coarse": (12000, {"low_rank": 100}, "forward"),
    "large_12000_full": (12000, {"low_rank": 100, "starts": "coarse_none"}, "forward"),
    # benchmarks/large.py's 100 000-point row against BCPD++: 50 iterations on 5000 kept points
    "large_100000_ds": (100000, {"low_rank": 100, "downsample": 5000, "max_iter": 50}, "forward"),
    # floors: the dense E-step alone (one call), and a minimal isotropic non-rigid CPD (dense
    # posterior, exact M x M solve, one start, no options) in a while loop of at most 150
    # iterations -- what the simplest program doing one EM iteration, or the whole job, costs
    "estep_alone": (1000, {}, "estep"),
    "minimal_cpd": (1000, {}, "minimal"),
}
QUICK = ("defaults", "estep_alone", "minimal_cpd", "cold", "isotropic", "rigid", "affine",
         "rigid+nonrigid", "low_rank", "local",
         "callback", "grad", "vmap", "vmap_grad")


def machine() -> str:
    import jax
    from _common import cpu_name

    return (f"{cpu_name()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; "
            f"python {platform.python_version()}, jax {jax.__version__}, "
            f"{jax.devices()[0].platform}")


def minimal_cpd(X, Y, *, beta, lam, max_iter, tol):
    """A minimal isotropic non-rigid CPD (Myronenko and Song's algorithm, no outlier term, no
    normalisation): the dense M x N posterior and the exact solve of (G + lam s2 diag(1/P1)) W
    = PX/P1 - Y in each iteration, in one ``lax.while_loop`` stopping at ``tol`` (relative change
    of the objective) -- the compile-time floor the library's programs are compared with."""
    import jax
    import jax.numpy as jnp

    M, d = Y.shape
    G = jnp.exp(-jnp.sum((Y[:, None] - Y[None]) ** 2, -1) / (2 * beta**2))
    s2_0 = jnp.sum((X[None] - Y[:, None]) ** 2) / (d * M * X.shape[0])

    def body(c):
        W, s2, E, _, it = c
        T = Y + G @ W
        d2 = jnp.sum((X[None] - T[:, None]) ** 2, -1)
        K = jnp.exp(-d2 / (2 * s2))
        den = jnp.sum(K, 0) + 1e-300
        P = K / den
        P1, Np = jnp.sum(P, 1), jnp.sum(P)
        PX = P @ X
        A = G + lam * s2 * jnp.diag(1.0 / jnp.maximum(P1, 1e-12))
        W = jnp.linalg.solve(A, PX / jnp.maximum(P1, 1e-12)[:, None] - Y)
        T = Y + G @ W
        s2n = (jnp.sum(jnp.sum(P, 0)[:, None] * X * X) - 2 * jnp.sum(PX * T)
               + jnp.sum(P1[:, None] * T * T)) / (Np * d)
        En = -jnp.sum(jnp.log(den)) + 0.5 * d * Np * jnp.log(s2)
        return W, jnp.maximum(s2n, 1e-12), En, E, it + 1

    def cond(c):
        _, _, E, E0, it = c
        return (it < max_iter) & ((it < 2) | (jnp.abs(E - E0) > tol * jnp.abs(E)))

    init = (jnp.zeros_like(Y), s2_0, jnp.asarray(jnp.inf, Y.dtype), jnp.asarray(0.0, Y.dtype), 0)
    W, s2, *_ = jax.lax.while_loop(cond, body, init)
    return Y + G @ W


def child(name: str, float32: bool, cache: str | None, xla_options: dict | None = None) -> dict:
    """One configuration in this (fresh) process; ``xla_options`` go to every ``jax.jit`` of the
    caller's (modes jit, grad, vmap, vmap_grad) as its per-program ``compiler_options``."""
    import jax

    jax.config.update("jax_enable_x64", not float32)
    from jax._src import monitoring

    ev = {"trace": 0.0, "lower": 0.0, "xla": 0.0, "programs": 0, "cache_hits": 0}
    keys = {"/jax/core/compile/jaxpr_trace_duration": "trace",
            "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
            "/jax/core/compile/backend_compile_duration": "xla"}

    def on_duration(event, dur, **kw):
        k = keys.get(event)
        if k:
            ev[k] += dur
            ev["programs"] += k == "xla"

    def on_event(event, **kw):
        if event == "/jax/compilation_cache/cache_hits":
            ev["cache_hits"] += 1

    monitoring.register_event_duration_secs_listener(on_duration)
    monitoring.register_event_listener(on_event)
    import jax.numpy as jnp
    import numpy as np

    import aniso_cpd_jax as acpd
    from aniso_cpd_jax import datasets

    if cache:
        acpd.enable_compile_cache(cache, min_compile_seconds=0.0)
    n, kw, mode = CONFIGS[name]
    kw = dict(kw)
    case = datasets.synthetic_case(n, stds=(0.01, 0.01, 0.05), seed=0)
    X, Y = np.asarray(case.X), np.asarray(case.Y)
    if kw.get("starts") == "coarse_none":  # (a version from before the coarse start: its default)
        if "coarse" in getattr(acpd.Starts, "__dataclass_fields__", {}):
            kw["starts"] = acpd.Starts(coarse=None)
        else:
            del kw["starts"]
    if kw.get("x_cov") == "iso":
        kw["x_cov"] = np.full(n, 1e-4)
    if kw.get("landmarks") == "some":
        idx = np.arange(0, n, max(1, n // 10))
        if hasattr(acpd, "Landmarks"):
            kw["landmarks"] = acpd.Landmarks(idx, idx, alpha=1e-4)
        else:  # --compare with a version from before the option objects
            kw["landmarks"], kw["landmark_alpha"] = (idx, idx), 1e-4

    jit = functools.partial(jax.jit, compiler_options=xla_options or None)
    if mode == "estep":
        import importlib

        es = importlib.import_module("aniso_cpd_jax.estep")
        L = jnp.linalg.cholesky(jnp.asarray(np.cov(X.T)) * 0.1)
        args = (jnp.asarray(X), jnp.asarray(Y), L, jnp.asarray(0.0), jnp.ones(n), jnp.ones(n))
        f = jit(es.estep)

        def call():
            return jax.block_until_ready(f(*args).PX)
    elif mode == "minimal":
        f = jit(functools.partial(minimal_cpd, beta=2.0, lam=2.0, max_iter=150, tol=1e-5))

        def call():
            return jax.block_until_ready(f(jnp.asarray(X), jnp.asarray(Y)))
    elif mode == "jit":
        f = jit(lambda X, Y: acpd.register(X, Y, **kw).moved)

        def call():
            return jax.block_until_ready(f(X, Y))
    elif mode in ("forward", "callback"):
        cb = (lambda *a: None) if mode == "callback" else None

        def call():
            r = acpd.register(X, Y, callback=cb, **kw)
            return jax.block_until_ready(r.moved)
    elif mode == "grad":
        Xj, Yj = jnp.asarray(X), jnp.asarray(Y)

        def loss(Yv):
            r = acpd.register(Xj, Yv, **kw)
            return jnp.mean((r.moved - Xj) ** 2)

        f = jit(jax.value_and_grad(loss))

        def call():
            return jax.block_until_ready(f(Yj))
    else:  # 8 pairs
        B = 8
        cases = [datasets.synthetic_case(n, stds=(0.01, 0.01, 0.05), seed=s) for s in range(B)]
        Xs = jnp.stack([jnp.asarray(c.X) for c in cases])
        Ys = jnp.stack([jnp.asarray(c.Y) for c in cases])
        if mode == "batch":
            def call():
                r = acpd.register_batch(list(np.asarray(Xs)), list(np.asarray(Ys)), **kw)
                return jax.block_until_ready(r.result.moved)
        else:
            def moved(Xb, Yb):
                return jax.vmap(lambda x, y: acpd.register(x, y, **kw).moved)(Xb, Yb)

            if mode == "vmap":
                f = jit(moved)
            else:
                f = jit(jax.value_and_grad(lambda Yb: jnp.mean((moved(Xs, Yb) - Xs) ** 2)))

            def call():
                return jax.block_until_ready(f(Ys) if mode == "vmap_grad" else f(Xs, Ys))

    if mode in ("estep", "minimal"):  # count only the timed call's programs, not the set-up's
        ev.update(trace=0.0, lower=0.0, xla=0.0, programs=0, cache_hits=0)
    t0 = time.perf_counter()
    call()
    first = time.perf_counter() - t0
    snap = dict(ev)
    t0 = time.perf_counter()
    call()
    warm = time.perf_counter() - t0
    # the programs' size: recompile with the StableHLO dumped (after the timings)
    with tempfile.TemporaryDirectory() as d:
        jax.clear_caches()
        jax.config.update("jax_dump_ir_to", d)
        jax.config.update("jax_dump_ir_modes", "stablehlo")
        call()
        jax.config.update("jax_dump_ir_to", "")
        size = sum(os.path.getsize(os.path.join(d, f)) for f in os.listdir(d))
    return {"name": name, "n": n, "mode": mode, "first": first, "warm": warm,
            "trace": snap["trace"], "lower": snap["lower"], "xla": snap["xla"],
            "programs": snap["programs"], "cache_hits": snap["cache_hits"],
            "hlo_kib": size / 1024}


def threads(n: int = 1000, repeat: int = 2):
    """Could separate programs compile at once?  Two default programs (M = N = n and n + 1),
    lowered first, then compiled one after the other and in two threads; wall and process CPU
    seconds of the compilations, ``repeat`` rounds, each in this process (the in-memory caches
    cleared between rounds).  CPU / wall near the core count means XLA already compiles one
    program on every core, and threads cannot help."""
    import threading

    import jax

    jax.config.update("jax_enable_x64", True)
    import aniso_cpd_jax as acpd
    from aniso_cpd_jax import datasets

    print(f"# two programs compiled: one after the other, or in two threads; {machine()}")
    print("| round | how | wall s | CPU s | CPU / wall |")
    print("|---|---|---|---|---|")
    for k in range(repeat):
        for how in ("one after the other", "two threads"):
            jax.clear_caches()
            low = []
            for m in (n, n + 1):
                case = datasets.synthetic_case(m, stds=(0.01, 0.01, 0.05), seed=0)
                low.append(jax.jit(lambda X, Y: acpd.register(X, Y).moved).lower(case.X, case.Y))
            t, c = time.perf_counter(), time.process_time()
            if how == "two threads":
                ths = [threading.Thread(target=lw.compile) for lw in low]
                for th in ths:
                    th.start()
                for th in ths:
                    th.join()
            else:
                for lw in low:
                    lw.compile()
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            print(f"| {k + 1} | {how} | {wall:.2f} | {cpu:.2f} | {cpu / wall:.2f} |", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default=None, help="comma-separated configuration names")
    ap.add_argument("--all", action="store_true", help="every configuration (default: quick set)")
    ap.add_argument("--list", action="store_true", help="list the configurations")
    ap.add_argument("--float32", action="store_true", help="JAX's default dtype (else float64)")
    ap.add_argument("--cache", default=None, help="persistent compilation cache folder")
    ap.add_argument("--repeat", type=int, default=1,
                    help="fresh processes per configuration (with --threads: rounds)")
    ap.add_argument("--threads", action="store_true",
                    help="two programs compiled one after the other and in two threads")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    ap.add_argument("--compare", default=None, metavar="DIR",
                    help="a checkout of another version: each configuration runs with its package "
                    "(PYTHONPATH=DIR, rows 'before') and with this one, interleaved")
    ap.add_argument("--xla-option", action="append", default=[], metavar="KEY=VALUE",
                    help="a per-program XLA option for the caller's jax.jit (modes jit, grad, "
                    "vmap, vmap_grad), e.g. xla_cpu_use_fusion_emitters=false; repeatable")
    a = ap.parse_args()
    xla_options = {}
    for kv in a.xla_option:
        k, _, v = kv.partition("=")
        xla_options[k] = {"true": True, "false": False}.get(v.lower(), v)
    if a.child:
        print(json.dumps(child(a.child, a.float32, a.cache, xla_options)))
        return
    if a.threads:
        threads(repeat=a.repeat)
        return
    if a.list:
        for k, (n, kw, mode) in CONFIGS.items():
            print(f"{k:20s} n={n:<6d} {mode:10s} {kw}")
        return
    names = a.only.split(",") if a.only else (list(CONFIGS) if a.all else list(QUICK))
    for nm in names:
        if nm not in CONFIGS:
            sys.exit(f"unknown configuration {nm!r}; --list shows them")
    print(f"# compile time, {'float32' if a.float32 else 'float64'}; {machine()}")
    print("| configuration | n | programs | trace s | lower s | XLA s | first s | warm s | "
          "first/warm | HLO KiB |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    versions = [("before", a.compare, ()), ("", None, ())] if a.compare else [("", None, ())]
    if a.xla_option:  # each configuration without and with the options, interleaved
        versions = [(t, p, ()) for t, p, _ in versions] + \
            [((t + ", " if t else "") + "with " + " ".join(a.xla_option), p, tuple(a.xla_option))
             for t, p, _ in versions]
    for nm in names:
        for _, (tag, path, opts) in itertools.product(range(a.repeat), versions):
            cmd = [sys.executable, __file__, "--child", nm]
            for kv in opts:
                cmd += ["--xla-option", kv]
            if a.float32:
                cmd.append("--float32")
            if a.cache:
                cmd += ["--cache", a.cache]
            env = dict(os.environ)
            if path:
                env["PYTHONPATH"] = os.path.abspath(path) + os.pathsep + env.get("PYTHONPATH", "")
            out = subprocess.run(cmd, capture_output=True, text=True, env=env)
            label = f"{nm} ({tag})" if tag else nm
            if out.returncode != 0:
                err = (out.stderr.strip().splitlines() or ["?"])[-1][:80]
                print(f"| {label} | failed: {err} |")
                continue
            r = json.loads(out.stdout.strip().splitlines()[-1])
            r["version"] = tag or "this"
            rows.append(r)
            hits = f" ({r['cache_hits']} cache hits)" if a.cache else ""
            print(f"| {label}{hits} | {r['n']} | {r['programs']} | {r['trace']:.2f} | "
                  f"{r['lower']:.2f} | {r['xla']:.2f} | {r['first']:.2f} | {r['warm']:.2f} | "
                  f"{r['first'] / r['warm']:.1f}x | {r['hlo_kib']:.0f} |", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
