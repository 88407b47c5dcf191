"""Throughput of a batch over jax.distributed processes against one process, on this machine.

    python benchmarks/distributed.py                      # 16 items of 300 points, 2 processes
    python benchmarks/distributed.py --items 32 --n 500 --procs 2 --repeat 3

The workload is shape-model construction: one template registered to B generated shapes
(``datasets.shape_family``, non-rigid, anisotropic noise, float64).  Each configuration runs in
fresh processes:

* ``1 process``: ``register_batch`` over all B items (XLA's CPU thread pool uses every core);
* ``P processes``: ``register_batch_distributed`` in P local processes joined by
  ``jax.distributed`` (gloo collectives over localhost, one CPU device each), each registering
  its share and gathering the whole result -- what a cluster job runs on each node, here with
  the P processes sharing this machine's cores;
* ``P processes, no collective``: P independent processes, each ``register_batch`` over its own
  share (the embarrassingly parallel floor: no coordination, no gather).

For each: the first call (compilation included) and the warm call (the second, same arguments),
in seconds, as the slowest process saw them, the warm throughput in items per second and its
ratio to one process, and the largest difference of ``moved`` from the one-process batch.
Compare ratios within one run: the machine is shared and noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

WORKER = textwrap.dedent(r"""
    import json, sys, time
    import jax
    jax.config.update("jax_enable_x64", True)
    mode, port, rank, n_proc, items, n, out = sys.argv[1:8]
    rank, n_proc, items, n = int(rank), int(n_proc), int(items), int(n)
    if mode == "dist":
        jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}",
                                   num_processes=n_proc, process_id=rank,
                                   initialization_timeout=120)
    import numpy as np
    import aniso_cpd_jax as acpd
    from aniso_cpd_jax import datasets
    from aniso_cpd_jax.batch import register_batch_distributed
    fam = datasets.shape_family(items, n=n, seed=2, rotate=0.1, stds=(0.15, 0.1, 0.06))
    Xs, Y = [np.asarray(s) for s in fam.shapes], np.asarray(fam.template)
    opts = dict(beta=2.0, lam=2.0, tol=1e-6, max_iter=80)
    if mode == "share":  # this process's contiguous share, no collective
        s = -(-items // n_proc)
        Xs = Xs[rank * s:(rank + 1) * s]
    times = []
    for _ in range(2):
        t = time.perf_counter()
        if mode == "dist":
            r = register_batch_distributed(Xs, [Y] * items, **opts)
        else:
            r = acpd.register_batch(Xs, [Y] * len(Xs), **opts)
        moved = np.asarray(r.moved)
        times.append(time.perf_counter() - t)
    np.save(out, moved)
    print(json.dumps(dict(rank=rank, first=times[0], warm=times[1], items=len(Xs))))
""")


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(mode, n_proc, items, n, tmp):
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    outs = [Path(tmp) / f"{mode}{n_proc}_{r}.npy" for r in range(n_proc)]
    procs = [subprocess.Popen([sys.executable, "-c", WORKER, mode, str(port), str(r),
                               str(n_proc), str(items), str(n), str(outs[r])], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for r in range(n_proc)]
    rows = []
    for p in procs:
        out, err = p.communicate(timeout=1800)
        if p.returncode != 0:
            raise SystemExit(f"{mode} worker failed:\n{err[-3000:]}")
        rows.append(json.loads(out.strip().splitlines()[-1]))
    moved = [np.load(o) for o in outs]
    if mode == "share":
        moved = [np.concatenate(moved, axis=0)]
    return (max(r["first"] for r in rows), max(r["warm"] for r in rows), moved[0])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--items", type=int, default=16, help="shapes in the batch (default 16)")
    ap.add_argument("--n", type=int, default=300, help="points per shape (default 300)")
    ap.add_argument("--procs", type=int, default=2, help="local processes (default 2)")
    ap.add_argument("--repeat", type=int, default=2, help="rounds, interleaved (default 2)")
    a = ap.parse_args(argv)
    try:
        from jax._src.lib import _jax
        if not hasattr(_jax, "make_gloo_tcp_collectives"):
            print("this jaxlib has no gloo CPU collectives: nothing to measure")
            return 0
    except ImportError:
        pass
    print(f"{a.items} items of {a.n} points, non-rigid, anisotropic, float64; "
          f"{os.cpu_count()} cores; {a.procs} processes")
    configs = [("single", 1, "1 process"), ("dist", a.procs, f"{a.procs} processes"),
               ("share", a.procs, f"{a.procs} processes, no collective")]
    res = {c[2]: [] for c in configs}
    with tempfile.TemporaryDirectory() as tmp:
        ref = None
        for _ in range(a.repeat):
            for mode, P, name in configs:
                first, warm, moved = run(mode, P, a.items, a.n, tmp)
                if ref is None:
                    ref = moved
                res[name].append((first, warm, float(np.max(np.abs(moved - ref)))))
    base = np.median([w for _, w, _ in res["1 process"]])
    print("| configuration | first s | warm s | items / s (warm) | throughput vs 1 process "
          "| max diff of moved |")
    print("|---|---|---|---|---|---|")
    for name, rows in res.items():
        f = ", ".join(f"{r[0]:.2f}" for r in rows)
        w = ", ".join(f"{r[1]:.2f}" for r in rows)
        wm = np.median([r[1] for r in rows])
        print(f"| {name} | {f} | {w} | {a.items / wm:.2f} | {base / wm:.2f}x | "
              f"{max(r[2] for r in rows):.1e} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
