"""Accuracy study: where does the anisotropic noise model help, where not, and by how much?

    python benchmarks/accuracy.py --quick        # 4 seeds a cell, about 2 minutes on 2 cores
    python benchmarks/accuracy.py                # 20 seeds a cell (the figures in the README)
    python benchmarks/accuracy.py --datasets generated --seeds 30
    python benchmarks/accuracy.py --factors ratio   # the base cell and the ratio factor only

Writes ``benchmarks/results/accuracy.md`` (tables), ``benchmarks/results/accuracy_<data>.png``
(one panel per factor) and, with ``--docs``, ``docs/accuracy.png`` (the README's figure).

Data (each is a model Y, a noise-free deformed truth T(Y) with known correspondence, and an
observation X):

* ``generated`` -- the package's 3-D blob (600 surface points per seed, a new blob each seed),
  deformed by a random smooth field; always available.
* ``face50`` -- CPD's 3-D face and its 50 real deformations (``../shared/data/cpd/face50``,
  ground-truth correspondence by point order); skipped when absent.
* ``fish`` -- CPD's 2-D fish (``../shared/data/cpd/fish_X.txt``, 91 points) with a generated
  smooth deformation; skipped when absent.

Y is half of the shape's points (a random half for the face, every other point for the blob);
X is the deformed *same* half plus noise (one-to-one correspondence) or, in the ``sampling``
factor, the deformed *other* half (independent samplings of one surface, no point has a
partner).  Noise: N(0, R diag(s_1^2, .., s_d^2) R^T) along random axes R, the largest standard
deviation ``level`` (in units of the shape's RMS radius) and the others ``level / ratio``.

Factors, one at a time around the base case (ratio 10, level 0.05, no outliers, nothing
missing, deformation scale 1, same sampling):

* ``ratio`` 1, 2, 5, 10 (1 = isotropic noise);
* ``level`` 0.025, 0.05, 0.1;
* ``outliers`` 0, 10, 25, 50 % of N extra points uniform in the bounding box (w = 0.1 when
  present, else 0);
* ``missing`` 0, 15, 30 % of X cut away by a random plane (an occluded part);
* ``deformation`` 0.5, 1, 2 times the base deformation (generated/fish: smooth-field amplitude
  0.06; face: the real displacement scaled);
* ``sampling`` same / independent (not for the 91-point fish).

Methods: CPD (``noise="isotropic"``), ``diagonal``, ``anisotropic`` with the single cold start
(the paper's algorithm) and ``anisotropic`` with the default starts (cold and isotropic warm-up,
lower objective wins); pycpd's DeformableRegistration as a sanity row in the base cell (same
model as CPD, run on the same normalised data).  Non-rigid, beta = lam = 2, default tol and
max_iter, float64.  Metrics: RMSE of the moved model to the truth, angle between the estimated
and the true major noise axis (ratio > 1), relative Frobenius error of the estimated Sigma,
distance of the moved points to the true surface (what matters when the samplings are
independent: sliding along the surface costs RMSE but not this), iterations (the chosen start's;
``all`` counts every start), seconds per registration (warm).
Tables give medians and inter-quartile ranges over seeds and paired Wilcoxon signed-rank tests
of the default's RMSE against CPD's.  The headline (printed, and at the top of ``accuracy.md``)
adds the mean RMSE of the default and of the cold start against CPD's,
100 (mean / CPD's mean - 1), in the base cell and under isotropic noise (ratio 1).

All point counts are fixed per dataset (outlier slots and cut-away points are weight-0 points,
which the library removes exactly), so every method compiles once per dataset.
"""

from __future__ import annotations

import argparse
import json
import time
import zlib
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data" / "cpd"
RESULTS = ROOT / "benchmarks" / "results"

METHODS = {
    "CPD (isotropic)": dict(noise="isotropic"),
    "diagonal": dict(noise="diagonal"),
    "anisotropic, cold start": dict(noise="anisotropic", starts=("cold",)),
    "anisotropic, default starts": dict(noise="anisotropic"),
}
SHORT = {"CPD (isotropic)": "cpd", "diagonal": "diag", "anisotropic, cold start": "cold",
         "anisotropic, default starts": "default"}
BASE = dict(ratio=10.0, level=0.05, outliers=0.0, missing=0.0, deformation=1.0, sampling="same")
FACTORS = {
    "ratio": [1.0, 2.0, 5.0, 10.0],
    "level": [0.025, 0.05, 0.1],
    "outliers": [0.0, 0.1, 0.25, 0.5],
    "missing": [0.0, 0.15, 0.3],
    "deformation": [0.5, 1.0, 2.0],
    "sampling": ["same", "independent"],
}
MAX_OUT = 0.5


# ------------------------------------------------------------------------------------------
# data
# ------------------------------------------------------------------------------------------

def _unit(P):
    P = P - P.mean(0)
    return P / np.sqrt(np.mean(np.sum(P**2, 1)))


class Source:
    """A dataset: ``shape(seed, scale) -> (template (n, d), deformed (n, d), dense deformed
    surface (k, d))``; the dense surface measures the distance of moved points to the true
    surface."""

    def __init__(self, name, shape_fn, split):
        self.name, self.shape_fn, self.split = name, shape_fn, split


def _field(P, seed, amplitude, width=0.8, n_centers=8):
    """A smooth random displacement field (Gaussian bumps, random vector weights) as a function."""
    rng = np.random.default_rng(seed)
    C = P[rng.choice(len(P), size=n_centers, replace=False)]
    V = rng.standard_normal((n_centers, P.shape[1])) * amplitude

    def apply(Z):
        K = np.exp(-np.sum((Z[:, None, :] - C[None]) ** 2, -1) / (2 * width**2))
        return Z + K @ V
    return apply


def generated_source(n=600):
    def shape(seed, scale):
        raw = datasets.blob(n, seed=seed)
        mu, sc = raw.mean(0), np.sqrt(np.mean(np.sum((raw - raw.mean(0)) ** 2, 1)))
        P = (raw - mu) / sc
        dense = (datasets.blob(8 * n, seed=seed) - mu) / sc  # the same surface, 8x denser
        f = _field(P, seed + 1, 0.06 * scale)
        return P, f(P), f(dense)
    return Source("generated", shape, split=True)


def face_source():
    if not (SHARED / "face50" / "X.txt").exists():
        return None
    F = np.loadtxt(SHARED / "face50" / "X.txt")
    mu, sc = F.mean(0), np.sqrt(np.mean(np.sum((F - F.mean(0)) ** 2, 1)))
    faces = [(np.loadtxt(SHARED / "face50" / f"Y_{k:02d}.txt") - mu) / sc for k in range(1, 51)]
    P = (F - mu) / sc

    def shape(seed, scale):
        T = P + scale * (faces[seed % 50] - P)
        return P, T, T
    return Source("face50", shape, split=True)


def fish_source():
    if not (SHARED / "fish_X.txt").exists():
        return None
    P = _unit(np.loadtxt(SHARED / "fish_X.txt"))

    def shape(seed, scale):
        T = _field(P, seed + 1, 0.06 * scale)(P)
        return P, T, T
    return Source("fish", shape, split=False)


def make_case(src: Source, cell: dict, seed: int):
    """(X (N_slots, d), x_weights, Y (M, d), truth (M, d), true Sigma, w, dense truth)."""
    rng = np.random.default_rng(10_000 * (zlib.crc32(src.name.encode()) % 1000) + seed)
    P, T, dense = src.shape_fn(seed, cell["deformation"])
    n, d = P.shape
    if src.split:
        perm = rng.permutation(n) if src.name == "face50" else np.arange(n)
        A, B = perm[0::2], perm[1::2]
    else:
        A = B = np.arange(n)
    Y, truth = P[A], T[A]
    src_x = T[B] if cell["sampling"] == "independent" else T[A]
    R = datasets.random_rotation(d, rng)
    stds = np.full(d, cell["level"] / cell["ratio"])
    stds[-1] = cell["level"]
    cov = R @ np.diag(stds**2) @ R.T
    Xs = src_x + datasets.anisotropic_noise(len(src_x), stds, R, seed=int(rng.integers(1 << 30)))
    wts = np.ones(len(Xs))
    if cell["missing"] > 0:  # cut away the part of X beyond a random plane
        u = rng.standard_normal(d)
        proj = (src_x - src_x.mean(0)) @ (u / np.linalg.norm(u))
        wts[proj > np.quantile(proj, 1 - cell["missing"])] = 0.0
    n_slots = int(np.ceil(MAX_OUT * len(Xs)))
    lo, hi = truth.min(0), truth.max(0)
    pad = 0.1 * (hi - lo)
    O = rng.uniform(lo - pad, hi + pad, (n_slots, d))
    n_out = int(round(cell["outliers"] * len(Xs)))
    ow = np.zeros(n_slots)
    ow[:n_out] = 1.0
    X = np.vstack([Xs, O])
    xw = np.concatenate([wts, ow])
    order = rng.permutation(len(X))
    w = 0.1 if n_out else 0.0
    return X[order], xw[order], Y, truth, cov, w, dense


def surface_distance(moved, dense):
    """Mean distance from each moved point to the nearest point of the dense true surface."""
    d2 = np.sum(moved**2, 1)[:, None] + np.sum(dense**2, 1)[None, :] - 2 * moved @ dense.T
    return float(np.mean(np.sqrt(np.maximum(d2.min(1), 0.0))))


# ------------------------------------------------------------------------------------------
# runs
# ------------------------------------------------------------------------------------------

def axis_angle(C_est, C_true):
    u = np.linalg.eigh(C_est)[1][:, -1]
    v = np.linalg.eigh(C_true)[1][:, -1]
    return float(np.degrees(np.arccos(np.clip(abs(u @ v), 0.0, 1.0))))


def run_one(X, xw, Y, truth, cov, w, dense, opts):
    t0 = time.perf_counter()
    r = acpd.register(X, Y, x_weights=xw, w=w, **opts)
    moved = np.asarray(r.moved)
    dt = time.perf_counter() - t0
    C = np.asarray(r.cov)
    iso = opts.get("noise") == "isotropic"  # sigma^2 I has no major axis
    return dict(rmse=float(np.sqrt(np.mean(np.sum((moved - truth) ** 2, 1)))),
                surface=surface_distance(moved, dense),
                angle=np.nan if iso else axis_angle(C, cov),
                cov_err=float(np.linalg.norm(C - cov) / np.linalg.norm(cov)),
                iters=int(r.n_iter), all_iters=int(np.sum(np.asarray(r.start_iters))), time=dt,
                start=r.start_name)


def run_pycpd(X, xw, Y, truth, dense):
    from pycpd import DeformableRegistration

    Xr = X[xw > 0]
    mx, sx = Xr.mean(0), np.sqrt(np.mean(np.sum((Xr - Xr.mean(0)) ** 2, 1)))
    my, sy = Y.mean(0), np.sqrt(np.mean(np.sum((Y - Y.mean(0)) ** 2, 1)))
    t0 = time.perf_counter()
    reg = DeformableRegistration(X=(Xr - mx) / sx, Y=(Y - my) / sy, alpha=2.0, beta=2.0, w=0.0,
                                 max_iterations=150, tolerance=1e-5)
    TY, _ = reg.register()
    dt = time.perf_counter() - t0
    moved = TY * sx + mx
    return dict(rmse=float(np.sqrt(np.mean(np.sum((moved - truth) ** 2, 1)))),
                surface=surface_distance(moved, dense), angle=np.nan,
                cov_err=np.nan, iters=int(reg.iteration), all_iters=int(reg.iteration), time=dt,
                start="")


def cells(factors=None):
    """The one-factor-at-a-time design: (factor, level, cell dict); the base cell once."""
    out = [("base", "", dict(BASE))]
    for f, levels in FACTORS.items():
        if factors is not None and f not in factors:
            continue
        for v in levels:
            if v == BASE[f]:
                continue
            c = dict(BASE)
            c[f] = v
            out.append((f, v, c))
    return out


def study(src: Source, seeds: int, with_pycpd: bool, log, factors=None):
    rows = []
    have_pycpd = with_pycpd
    if with_pycpd:
        try:
            import pycpd  # noqa: F401
        except ImportError:
            have_pycpd = False
            log(f"[{src.name}] pycpd not installed: no sanity row")
    for factor, level, cell in cells(factors):
        if factor == "sampling" and not src.split:
            continue
        for seed in range(seeds):
            X, xw, Y, truth, cov, w, dense = make_case(src, cell, seed)
            for m, opts in METHODS.items():
                res = run_one(X, xw, Y, truth, cov, w, dense, opts)
                rows.append(dict(data=src.name, factor=factor, level=level, seed=seed, method=m,
                                 **res))
            if have_pycpd and factor == "base":
                rows.append(dict(data=src.name, factor=factor, level=level, seed=seed,
                                 method="pycpd (sanity)", **run_pycpd(X, xw, Y, truth, dense)))
        log(f"[{src.name}] {factor} {level}: done")
    return rows


# ------------------------------------------------------------------------------------------
# reporting
# ------------------------------------------------------------------------------------------

def _q(v):
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    if not len(v):
        return np.nan, np.nan, np.nan
    return tuple(np.percentile(v, [50, 25, 75]))


def wilcoxon_p(a, b):
    from scipy.stats import wilcoxon

    d = np.asarray(a) - np.asarray(b)
    if np.all(np.abs(d) < 1e-12):
        return 1.0
    return float(wilcoxon(a, b).pvalue)


def group(rows, data, factor, level, method):
    return [r for r in rows if r["data"] == data and r["factor"] == factor and r["level"] == level
            and r["method"] == method]


def cell_list(rows, data):
    """(factor, level) in design order, the base cell placed at each factor's base level."""
    out = []
    present = {(r["factor"], r["level"]) for r in rows if r["data"] == data}
    for f, levels in FACTORS.items():
        for v in levels:
            key = ("base", "") if v == BASE[f] else (f, v)
            if key in present:
                out.append((f, v, key))
    return out


def tables(rows, data):
    lines = [f"### {data}", "",
             "RMSE to the noise-free truth: median [IQR] over seeds; `gain` = 1 - median of the "
             "per-seed ratio default / CPD; `worst` = the largest per-seed ratio default / CPD; "
             "`p` = paired Wilcoxon test of default vs CPD RMSE; `cold>2x` = seeds where the cold "
             "start's RMSE exceeds twice CPD's; `surface` = median distance of the moved points "
             "to the true surface, CPD / default; `starts` = how often the default chose the cold "
             "/ the isotropic start.", "",
             "| factor | level | CPD | diagonal | aniso cold | aniso default | gain | worst | p | "
             "cold>2x | surface | starts |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for f, v, key in cell_list(rows, data):
        g = {m: group(rows, data, *key, m) for m in METHODS}
        rm = {m: np.array([r["rmse"] for r in g[m]]) for m in METHODS}
        cpd, dflt, cold = (rm["CPD (isotropic)"], rm["anisotropic, default starts"],
                           rm["anisotropic, cold start"])
        ratio = dflt / cpd
        fmt = lambda a: "%.4f [%.4f, %.4f]" % _q(a)  # noqa: E731
        starts = [r["start"] for r in g["anisotropic, default starts"]]
        surf = [np.median([r["surface"] for r in g[m]]) for m in ("CPD (isotropic)",
                                                                    "anisotropic, default starts")]
        lines.append(
            f"| {f} | {v} | {fmt(cpd)} | {fmt(rm['diagonal'])} | {fmt(cold)} | {fmt(dflt)} | "
            f"{100 * (1 - np.median(ratio)):+.0f} % | {ratio.max():.2f} | {wilcoxon_p(dflt, cpd):.1e} | "
            f"{int(np.sum(cold > 2 * cpd))}/{len(cpd)} | {surf[0]:.4f} / {surf[1]:.4f} | "
            f"{starts.count('cold')}/{starts.count('isotropic')} |")
    lines += ["", "Noise estimate (base cell and the ratio factor): angle of the major axis (deg) "
              "and relative error of Sigma, median [IQR]; iterations (chosen start / all starts) "
              "and seconds per registration, medians.", "",
              "| cell | method | axis angle | Sigma error | iterations | all | s |",
              "|---|---|---|---|---|---|---|"]
    for f, v, key in cell_list(rows, data):
        if f != "ratio":
            continue
        ms = list(METHODS) + (["pycpd (sanity)"] if key == ("base", "") else [])
        for m in ms:
            g = group(rows, data, *key, m)
            if not g:
                continue
            angs = [r["angle"] for r in g]
            ang = "%.1f [%.1f, %.1f]" % _q(angs) if v != 1.0 and np.isfinite(angs).any() else "-"
            lines.append(f"| ratio {v} | {m} | {ang} | "
                         + "%.2f [%.2f, %.2f]" % _q([r["cov_err"] for r in g])
                         + f" | {np.median([r['iters'] for r in g]):.0f} | "
                         f"{np.median([r['all_iters'] for r in g]):.0f} | "
                         f"{np.median([r['time'] for r in g]):.3f} |")
    return lines


def headline(rows, datas):
    lines = ["| data | cell | CPD RMSE | default RMSE | median gain | worst ratio | p | "
             "surface distance CPD / default |",
             "|---|---|---|---|---|---|---|---|"]
    picks = [("base", "", "base: ratio 10"), ("ratio", 1.0, "isotropic noise"),
             ("outliers", 0.25, "25 % outliers"), ("missing", 0.3, "30 % missing"),
             ("sampling", "independent", "independent samplings")]
    for data in datas:
        for f, v, label in picks:
            cpd = np.array([r["rmse"] for r in group(rows, data, f, v, "CPD (isotropic)")])
            dft = np.array([r["rmse"] for r in group(rows, data, f, v, "anisotropic, default starts")])
            if not len(cpd):
                continue
            ratio = dft / cpd
            sc, sd = (np.median([r["surface"] for r in group(rows, data, f, v, m)])
                      for m in ("CPD (isotropic)", "anisotropic, default starts"))
            lines.append(f"| {data} | {label} | {np.median(cpd):.4f} | {np.median(dft):.4f} | "
                         f"{100 * (1 - np.median(ratio)):+.0f} % | {ratio.max():.2f} | "
                         f"{wilcoxon_p(dft, cpd):.1e} | {sc:.4f} / {sd:.4f} |")
    return lines


def mean_vs_cpd(rows, datas):
    """The mean RMSE against CPD's, 100 (mean RMSE / CPD's mean RMSE - 1) over a cell's seeds
    (negative: lower than CPD's), of the default and of the cold start, in the base cell and
    under isotropic noise (ratio 1)."""
    lines = ["| data | cell | default, mean RMSE against CPD | cold start, mean RMSE against CPD |",
             "|---|---|---|---|"]
    for data in datas:
        for f, v, label in (("base", "", "base: ratio 10"), ("ratio", 1.0, "isotropic noise")):
            mean = {m: np.mean([r["rmse"] for r in group(rows, data, f, v, m)])
                    for m in ("CPD (isotropic)", "anisotropic, default starts",
                              "anisotropic, cold start")
                    if group(rows, data, f, v, m)}
            if len(mean) == 3:
                pct = [100 * (mean[m] / mean["CPD (isotropic)"] - 1)
                       for m in ("anisotropic, default starts", "anisotropic, cold start")]
                lines.append(f"| {data} | {label} | {pct[0]:+.1f} % | {pct[1]:+.1f} % |")
    return lines


def plot(rows, data, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    facs = [f for f in FACTORS if any(r["data"] == data and r["factor"] == f for r in rows)]
    fig, axes = plt.subplots(1, len(facs), figsize=(3.1 * len(facs), 3.0), squeeze=False)
    for ax, f in zip(axes[0], facs):
        cl = [(v, key) for ff, v, key in cell_list(rows, data) if ff == f]
        xs = np.arange(len(cl))
        for j, m in enumerate(METHODS):
            q = np.array([_q([r["rmse"] for r in group(rows, data, *key, m)]) for _, key in cl])
            off = (j - 1.5) * 0.08
            ax.errorbar(xs + off, q[:, 0], yerr=[q[:, 0] - q[:, 1], q[:, 2] - q[:, 0]],
                        marker="o", ms=3, capsize=2, label=SHORT[m])
        ax.set_xticks(xs, [str(v) for v, _ in cl])
        ax.set_title(f)
        ax.set_yscale("log")
    axes[0][0].set_ylabel(f"{data}: RMSE to truth")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 seeds a cell (about 2 minutes)")
    ap.add_argument("--seeds", type=int, default=None, help="seeds a cell (default 20; --quick 4)")
    ap.add_argument("--datasets", default="generated,face50,fish")
    ap.add_argument("--no-pycpd", action="store_true", help="skip the pycpd sanity row")
    ap.add_argument("--docs", action="store_true", help="also write docs/accuracy.png")
    ap.add_argument("--factors", default=None,
                    help=f"comma-separated subset of {','.join(FACTORS)} (default: all)")
    ap.add_argument("--out", default=str(RESULTS))
    a = ap.parse_args()
    seeds = a.seeds or (4 if a.quick else 20)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    log = lambda s: print(f"{time.perf_counter() - t0:7.1f} s  {s}", flush=True)  # noqa: E731
    makers = {"generated": generated_source, "face50": face_source, "fish": fish_source}
    rows, datas = [], []
    for name in a.datasets.split(","):
        src = makers[name]()
        if src is None:
            log(f"[{name}] data not found under {SHARED}: skipped")
            continue
        rows += study(src, seeds, not a.no_pycpd, log,
                      None if a.factors is None else a.factors.split(","))
        datas.append(name)
    md = ["# Accuracy study (benchmarks/accuracy.py)", "",
          f"{seeds} seeds a cell; jax {jax.__version__}; "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; "
          f"{time.perf_counter() - t0:.0f} s in all.", "", "## Headline", ""] + headline(rows, datas)
    md += ["", "Mean RMSE against CPD's, 100 (mean / CPD's mean - 1) over the seeds "
           "(negative: lower than CPD's):", ""] + mean_vs_cpd(rows, datas)
    n_head = len(md)
    md += ["", "## Tables", ""]
    for data in datas:
        md += tables(rows, data) + [""]
        plot(rows, data, out / f"accuracy_{data}.png")
    (out / "accuracy.md").write_text("\n".join(md) + "\n")
    (out / "accuracy_rows.json").write_text(json.dumps(rows, default=float))
    if a.docs and datas:
        (ROOT / "docs").mkdir(exist_ok=True)
        plot(rows, datas[0] if "face50" not in datas else "face50", ROOT / "docs" / "accuracy.png")
    print("\n".join(md[:n_head]))
    log(f"wrote {out / 'accuracy.md'}")


if __name__ == "__main__":
    main()
