"""The Nystrom E-step for the large-Sigma phase: its error and time per pass, and what it buys
in a whole registration.

    python benchmarks/estep_nystrom.py pass --sizes 5000,20000          # one E-step pass
    python benchmarks/estep_nystrom.py register --sizes 10000,20000     # whole registrations

``pass``: the generated case (``datasets.synthetic_case``) normalised to unit RMS radius, one
E-step at Sigma = s^2 diag(1, 1, 0.49) for several s, the exact dense pass against the Nystrom
one (``--rank`` landmarks): whether the approximation was accepted, the landmarks' cover radius
(whitened units), the sampled error the check measured, the true largest relative errors of
P1 and PX and of the objective against the dense pass, and both times (warm, best of 3).

``register``: ``register`` with the default options but every start on all points
(``starts=Starts(coarse=None)``: the default coarse start runs the large-Sigma phase on 5000
points, below the Nystrom pass's sizes), i.e. ``EStep()`` (local E-step with the Nystrom pass
at these sizes) against ``EStep(nystrom=0)``, each in its own fresh process, 50 iterations at
most: first call, warm call, iterations, RMSE to the noise-free truth, the final
objective, and how many E-steps used the approximation (counted in a separate traced run).
Float64.  Machines and load differ: compare within one run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time


def _case(n, seed=0):
    import numpy as np

    from aniso_cpd_jax import datasets

    c = datasets.synthetic_case(n, stds=(0.01, 0.01, 0.05), seed=seed)
    return c, np.asarray(c.X, float), np.asarray(c.Y, float)


def bench_pass(sizes, rank, scales):
    import jax
    import jax.numpy as jnp

    from aniso_cpd_jax.estep import estep
    from aniso_cpd_jax.estep_nystrom import estep_nystrom

    print("| n | s | accepted | cover | sampled error | P1 rel | PX abs | objective rel | "
          "dense ms | Nystrom ms | dense / Nystrom |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for n in sizes:
        _, X, Y = _case(n)
        mu = X.mean(0)
        sc = float(((X - mu) ** 2).sum(1).mean() ** 0.5)
        X, Y = jnp.asarray((X - mu) / sc), jnp.asarray((Y - mu) / sc)
        ones = jnp.ones(n)
        fd = jax.jit(lambda L: estep(X, Y, L, 0.1, ones, ones))
        fn = jax.jit(lambda L: estep_nystrom(X, Y, L, 0.1, ones, ones, rank=rank))
        for s in scales:
            L = jnp.diag(jnp.array([s, s, 0.7 * s]))

            def best(f):
                jax.block_until_ready(f(L))
                ts = []
                for _ in range(3):
                    t = time.perf_counter()
                    out = jax.block_until_ready(f(L))
                    ts.append(time.perf_counter() - t)
                return out, min(ts)

            a, td = best(fd)
            (b, info), tn = best(fn)
            p1 = float(jnp.max(jnp.abs(b.P1 - a.P1) / a.P1))
            px = float(jnp.max(jnp.abs(b.PX - a.PX)))
            ob = abs(float(b.nll - a.nll) / float(a.nll))
            print(f"| {n} | {s} | {'yes' if bool(info.used) else 'no'} | {float(info.cover):.3f} | "
                  f"{float(info.error):.1e} | {p1:.1e} | {px:.1e} | {ob:.1e} | {td * 1e3:.0f} | "
                  f"{tn * 1e3:.0f} | {td / tn:.2f} |", flush=True)


def child(n, nystrom, count):
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import aniso_cpd_jax as acpd
    from aniso_cpd_jax import estep_nystrom as en

    c, X, Y = _case(n)
    est = acpd.EStep() if nystrom == "default" else acpd.EStep(nystrom=int(nystrom))
    kw = dict(estep=est, max_iter=50, starts=acpd.Starts(coarse=None))
    out = {}
    if count:
        seen = []
        en.PROBE = lambda info: seen.append(bool(info.used))
        r = acpd.register(X, Y, **kw)
        jax.block_until_ready(r.moved)
        return {"used": int(sum(seen)), "passes": len(seen)}
    for k in ("first", "warm"):
        t = time.perf_counter()
        r = acpd.register(X, Y, **kw)
        jax.block_until_ready(r.moved)
        out[k] = time.perf_counter() - t
    out["rmse"] = float(np.sqrt(np.mean(np.sum((np.asarray(r.moved) - c.X_clean) ** 2, 1))))
    out["iters"] = [int(i) for i in np.asarray(r.start_iters)]
    out["objective"] = float(r.objective)
    return out


def bench_register(sizes, count):
    rows = []
    print("| n | E-step | first s | warm s | iterations per start | RMSE | objective | "
          "Nystrom passes used |")
    print("|---|---|---|---|---|---|---|---|")
    for n in sizes:
        res = {}
        for ny in ("default", "0"):
            cmd = [sys.executable, __file__, "child", str(n), ny]
            out = subprocess.run(cmd, capture_output=True, text=True)
            if out.returncode:
                print(f"| {n} | {ny} | failed: {out.stderr.strip().splitlines()[-1][:80]} |")
                continue
            r = json.loads(out.stdout.strip().splitlines()[-1])
            if count:
                out2 = subprocess.run(cmd + ["--count"], capture_output=True, text=True)
                r.update(json.loads(out2.stdout.strip().splitlines()[-1]))
            res[ny] = r
            used = f"{r['used']} of {r['passes']}" if "used" in r else "-"
            name = "defaults" if ny == "default" else "EStep(nystrom=0)"
            print(f"| {n} | {name} | {r['first']:.1f} | {r['warm']:.1f} | {r['iters']} | "
                  f"{r['rmse']:.5f} | {r['objective']:.8g} | {used} |", flush=True)
        if len(res) == 2:
            a, b = res["default"], res["0"]
            print(f"|  | ratio | {a['first'] / b['first']:.2f} | {a['warm'] / b['warm']:.2f} | | "
                  f"{a['rmse'] / b['rmse']:.3f} | {abs(a['objective'] / b['objective'] - 1):.1e} "
                  f"rel | |", flush=True)
        rows.append(res)
    return rows


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "child":
        print(json.dumps(child(int(sys.argv[2]), sys.argv[3], "--count" in sys.argv)))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("pass", help="one E-step pass: error and time against the dense pass")
    p.add_argument("--sizes", default="5000,20000")
    p.add_argument("--rank", type=int, default=512)
    p.add_argument("--scales", default="1.0,0.6,0.4,0.3,0.2")
    r = sub.add_parser("register", help="whole registrations, defaults against nystrom=0")
    r.add_argument("--sizes", default="10000,20000")
    r.add_argument("--no-count", action="store_true",
                   help="skip the traced run that counts the approximate passes")
    a = ap.parse_args()
    if a.cmd == "pass":
        import jax

        jax.config.update("jax_enable_x64", True)
        bench_pass([int(s) for s in a.sizes.split(",")], a.rank,
                   [float(s) for s in a.scales.split(",")])
    else:
        bench_register([int(s) for s in a.sizes.split(",")], not a.no_count)


if __name__ == "__main__":
    main()
