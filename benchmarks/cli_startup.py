"""Start-up time of the command line with the persistent compilation cache: three processes one
after the other, progress shown.

    python benchmarks/cli_startup.py
    python benchmarks/cli_startup.py --n 2000 --n-near 1990 --shape blob

Writes a pair of text files of ``--n`` points and a pair of ``--n-near`` points (the package's
generated shape, its smooth deformation and rotated anisotropic noise,
``datasets.synthetic_case(n, seed=0)``) to a temporary folder, points ``ACPD_CACHE_DIR`` at a fresh empty
folder there, and runs ``python -m aniso_cpd_jax register FIXED MOVING -o OUT`` (defaults:
``--pad bucket``, non-rigid, anisotropic, two starts) three times as subprocesses: on the first
pair (empty cache), on the first pair again, then on the near pair (the same size bucket).
Prints each process's wall time and the seconds of its phases (from the progress lines on
stderr: "compiling", the starts' EM iterations and their count, "finishing"), the time of a process that only
imports JAX and the package, and the ratios of the second and third process to the first.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def write_pair(folder: Path, n: int, seed: int, shape: str):
    from aniso_cpd_jax import datasets

    c = datasets.synthetic_case(n, seed=seed, shape=shape)
    fixed, moving = folder / f"fixed_{n}.txt", folder / f"moving_{n}.txt"
    np.savetxt(fixed, c.X)
    np.savetxt(moving, c.Y)
    return fixed, moving


def run_cli(fixed: Path, moving: Path, out: Path, env: dict):
    """(wall seconds, {phase: seconds} from the progress lines, EM iterations of all starts,
    stderr) of one process."""
    cmd = [sys.executable, "-m", "aniso_cpd_jax", "register", str(fixed), str(moving),
           "-o", str(out)]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{r.stderr[-3000:]}")
    phases = {m.group(1): float(m.group(2))
              for m in re.finditer(r"^  (compiling|start \d+/\d+ '[^']*'|finishing): ([0-9.]+) s",
                                   r.stderr, re.M)}
    iters = sum(int(m.group(1)) for m in re.finditer(r"^  start .*: [0-9.]+ s \((\d+) iterations",
                                                      r.stderr, re.M))
    return wall, phases, iters, r.stderr


def import_seconds(env: dict) -> float:
    """Wall time of a process that only imports JAX and the package (the floor of any run)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import jax, aniso_cpd_jax"], env=env, check=True)
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="points in each set of the first pair")
    ap.add_argument("--n-near", type=int, default=1990, help="points in each set of the third run's pair")
    ap.add_argument("--shape", default="blob", help="datasets.make_shape kind (default blob)")
    ap.add_argument("--verbose", action="store_true", help="also print each process's stderr")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        pair = write_pair(tmp, a.n, 0, a.shape)
        near = write_pair(tmp, a.n_near, 0, a.shape)
        env = dict(os.environ, ACPD_CACHE_DIR=str(tmp / "cache"))
        env["PYTHONPATH"] = os.pathsep.join(p for p in (env.get("PYTHONPATH"), str(ROOT)) if p)
        runs = [("first, empty cache", pair), ("same files again", pair),
                (f"{a.n_near}-point pair", near)]
        res = []
        print(f"{'process':24s} {'points':>6s} {'wall s':>7s} {'compiling s':>12s} "
              f"{'starts s':>9s} {'iterations':>10s} {'finishing s':>12s}")
        for label, (fixed, moving) in runs:
            wall, ph, iters, err = run_cli(fixed, moving, tmp / "moved.txt", env)
            comp = ph.get("compiling", float("nan"))
            starts = sum(v for k, v in ph.items() if k.startswith("start"))
            res.append((wall, comp))
            print(f"{label:24s} {len(np.loadtxt(fixed)):6d} {wall:7.2f} {comp:12.2f} "
                  f"{starts:9.2f} {iters:10d} {ph.get('finishing', float('nan')):12.2f}", flush=True)
            if a.verbose:
                print(err)
        imp = import_seconds(env)
    (w1, c1), (w2, c2), (w3, c3) = res
    print(f"importing jax and the package alone: {imp:.2f} s")
    print(f"wall: second / first {w2 / w1:.2f}x, third / first {w3 / w1:.2f}x; "
          f"compiling {c1:.1f} s -> {c2:.1f} s, {c3:.1f} s")


if __name__ == "__main__":
    main()
