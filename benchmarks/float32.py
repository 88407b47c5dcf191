"""float32 against float64 on every cell of the accuracy study (benchmarks/accuracy.py).

    python benchmarks/float32.py                 # 3 seeds a cell, generated + face50 + fish
    python benchmarks/float32.py --seeds 5 --datasets generated

For each cell and seed the same case is registered twice in one process, from float32 and from
float64 arrays (the library computes in its inputs' dtype), with the default options (anisotropic
noise, default starts) and with CPD's isotropic model.  Per cell: the median over seeds of the
ratios float32 / float64 of the RMSE to the truth and of the iterations, and the largest per-seed
ratios.  The issue's targets: RMSE within 1.2x and iterations within 1.5x.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import accuracy as acc  # noqa: E402  (sets jax_enable_x64; float32 comes from the inputs)

import aniso_cpd_jax as acpd  # noqa: E402

METHODS = {"default": {}, "CPD": {"noise": "isotropic"}}


def run(X, xw, Y, truth, w, opts, dtype):
    r = acpd.register(X.astype(dtype), Y.astype(dtype), x_weights=xw.astype(dtype), w=w, **opts)
    assert np.asarray(r.moved).dtype == dtype
    moved = np.asarray(r.moved, dtype=float)
    return float(np.sqrt(np.mean(np.sum((moved - truth) ** 2, 1)))), int(r.n_iter), int(r.status)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--datasets", default="generated,face50,fish")
    args = ap.parse_args()
    sources = {"generated": acc.generated_source, "face50": acc.face_source,
               "fish": acc.fish_source}
    print(f"{'data':<10} {'cell':<22} {'method':<8} {'RMSE 32/64 med':>14} {'max':>6} "
          f"{'iters 32/64 med':>15} {'max':>6} {'status!=0 (32/64)':>18}")
    worst = {m: [0.0, 0.0] for m in METHODS}
    for name in args.datasets.split(","):
        src = sources[name]()
        if src is None:
            print(f"{name}: data not available, skipped")
            continue
        for factor, level, cell in acc.cells():
            if factor == "sampling" and not src.split:
                continue
            for m, opts in METHODS.items():
                rr, ri, bad = [], [], [0, 0]
                for seed in range(args.seeds):
                    X, xw, Y, truth, cov, w, dense = acc.make_case(src, cell, seed)
                    e32, i32, s32 = run(X, xw, Y, truth, w, opts, np.float32)
                    e64, i64, s64 = run(X, xw, Y, truth, w, opts, np.float64)
                    rr.append(e32 / e64)
                    ri.append(i32 / i64)
                    bad[0] += s32 != 0
                    bad[1] += s64 != 0
                worst[m][0] = max(worst[m][0], max(rr))
                worst[m][1] = max(worst[m][1], float(np.median(ri)))
                label = f"{factor} {level}".strip()
                print(f"{name:<10} {label:<22} {m:<8} {np.median(rr):>14.3f} {max(rr):>6.3f} "
                      f"{np.median(ri):>15.2f} {max(ri):>6.2f} {bad[0]:>9}/{bad[1]}",
                      flush=True)
    for m, (r, i) in worst.items():
        print(f"worst over all cells, {m}: RMSE ratio (any seed) {r:.3f}, median iterations "
              f"ratio {i:.2f}")


if __name__ == "__main__":
    main()
