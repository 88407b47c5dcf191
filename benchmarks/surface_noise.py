"""Surface-aware noise: does x_cov = surface.surface_covariances(X) help when X and Y are two
independent samplings of one surface (no one-to-one correspondence)?

    python benchmarks/surface_noise.py                        # tuning (5 seeds) + 20 seeds
    python benchmarks/surface_noise.py --transforms nonrigid --sources blob
    python benchmarks/surface_noise.py --quick                # 2 tuning + 3 seeds, n = 300
    python benchmarks/surface_noise.py --pairing same --chosen-ts 1   # one-to-one control

Sources (every set normalised to RMS radius 1 about its centroid):

* ``blob``: ``datasets.blob(2 n, seed)`` (a different bumpy surface per seed) split into two
  disjoint random halves, X's and Y's points; the reference surface for distances is
  ``datasets.blob(10000, seed)`` (the same surface: blob's shape depends on the seed only).
* ``bunny``: 2 n points drawn from the Stanford bunny at resolution 3 (1889 vertices,
  ../shared/data/cpd/bun_zipper_res3.txt) split into halves; reference: 12000 of the full
  resolution's 35947 vertices.
* ``face``: 2 n of the 23728 points of a face scan (../shared/data/probreg/face-x.txt) split
  into halves; reference: 12000 of the others.

Skipped (with a note) where ../shared/data is absent.  ``--pairing same`` is a control: X's
points are Y's own (one-to-one correspondence, as in the usual synthetic benchmarks), where the
tangential covariances have no sampling offset to explain.

Problems (per seed):

* rigid: X = R x + t + noise, R by 20-40 degrees about a random axis, |t_i| <= 0.1, isotropic
  noise (``--noise``, default 0.003); metric: rotation error in degrees (angle of
  R_est R_true^T), also the RMSE of the moved model to the truth R y + t.
* nonrigid: a smooth field f(p) = p + sum_j exp(-|p - c_j|^2 / (2 w^2)) v_j (8 centres drawn
  from the points, w = 0.8, v_j ~ N(0, 0.08^2 I)), X = f(x) + noise; metrics: RMSE of the
  moved model to f(y) (the true positions; the tangential part of f is not observable from
  surfaces alone, so this includes what no method can recover), and the RMS point-to-plane
  distance of the moved model to the deformed reference surface (nearest reference point,
  its normal carried through f's Jacobian): how well the *shape* is fitted.

Methods: CPD (``noise="isotropic"``), one global anisotropic Sigma (``noise="anisotropic"``,
default starts), and ``x_cov=surface_covariances(X, k=12, tangent_scale=ts)`` with isotropic
extra noise (the learned sigma^2 models the noise across the surface) for each ts of ``--ts``.
The ts used for the paired tests is chosen per transform on separate tuning seeds (1000, 1001,
...): the ts with the lowest median ratio of the primary metric to CPD's, pooled over the
sources.  Paired tests over the reported seeds: Wilcoxon signed-rank (two-sided, scipy) and an
exact two-sided sign test.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import axis_rotation, rmse, rotation_angle_deg, sign_test, wilcoxon  # noqa: E402

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets, surface  # noqa: E402

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
NOISE = 0.003
FIELD = dict(n_centers=8, width=0.8, amplitude=0.08)


def normalise(P, ref=None):
    c = P.mean(0)
    s = np.sqrt(np.mean(np.sum((P - c) ** 2, 1)))
    return (P - c) / s, None if ref is None else (ref - c) / s


def load_source(name, n, seed, data_dir):
    """(points (2n, 3), reference points (R, 3)), normalised together; None if absent."""
    rng = np.random.default_rng(900 + seed)
    if name == "blob":
        return normalise(datasets.blob(2 * n, seed), datasets.blob(10000, seed))
    if name == "bunny":
        src, full = data_dir / "cpd" / "bun_zipper_res3.txt", data_dir / "cpd" / "bun_zipper.txt"
        if not (src.exists() and full.exists()):
            return None
        P, F = _cached(src), _cached(full)
        P = P[rng.choice(len(P), min(2 * n, len(P)), replace=False)]
        F = F[np.random.default_rng(0).choice(len(F), 12000, replace=False)]
        return normalise(P, F)
    if name == "face":
        src = data_dir / "probreg" / "face-x.txt"
        if not src.exists():
            return None
        F = _cached(src)
        perm = rng.permutation(len(F))
        return normalise(F[perm[:2 * n]], F[perm[2 * n:2 * n + 12000]])
    raise ValueError(f"unknown source {name!r}")


_CACHE = {}


def _cached(path):
    if path not in _CACHE:
        _CACHE[path] = np.loadtxt(path)
    return _CACHE[path]


class Field:
    """f(p) = p + sum_j exp(-|p - c_j|^2 / (2 w^2)) v_j and its Jacobian."""

    def __init__(self, P, rng, n_centers, width, amplitude):
        self.c = P[rng.choice(len(P), n_centers, replace=False)]
        self.v = rng.standard_normal((n_centers, P.shape[1])) * amplitude
        self.w2 = width**2

    def _k(self, P):
        D = P[:, None, :] - self.c[None]
        return np.exp(-np.sum(D**2, -1) / (2 * self.w2)), D

    def __call__(self, P):
        K, _ = self._k(P)
        return P + K @ self.v

    def jacobian(self, P):
        K, D = self._k(P)
        # d/dp sum_j k_j v_j = sum_j v_j (-k_j (p - c_j) / w^2)^T
        return np.eye(P.shape[1])[None] - np.einsum("nj,ja,njb->nab", K, self.v, D) / self.w2


def make_problem(source, transform, n, seed, data_dir, noise, pairing="independent"):
    got = load_source(source, n, seed, data_dir)
    if got is None:
        return None
    P, ref = got
    rng = np.random.default_rng(10_000 + seed)
    perm = rng.permutation(len(P))
    h = len(P) // 2
    Ys, Xs = P[perm[:h]], P[perm[h:2 * h]]
    if pairing == "same":  # control: X samples the same points as Y (one-to-one)
        Xs = Ys
    out = dict(Y=Ys)
    if transform == "rigid":
        R = axis_rotation(rng, rng.uniform(20.0, 40.0))
        t = rng.uniform(-0.1, 0.1, 3)
        out.update(X=Xs @ R.T + t, truth=Ys @ R.T + t, R=R)
    else:
        f = Field(P, rng, **FIELD)
        normals, _ = surface.local_geometry(ref, k=12)
        J = f.jacobian(ref)
        nd = np.einsum("nba,nb->na", np.linalg.inv(J), np.asarray(normals))  # J^-T n
        nd /= np.linalg.norm(nd, axis=1, keepdims=True)
        out.update(X=f(Xs), truth=f(Ys), ref=f(ref), ref_normals=nd)
    out["X"] = out["X"] + noise * rng.standard_normal(out["X"].shape)
    return out


def surface_distance(Z, ref, normals):
    """RMS point-to-plane distance of Z to the nearest reference point's tangent plane."""
    Z = np.asarray(Z)
    d2 = np.sum(Z**2, 1)[:, None] + np.sum(ref**2, 1)[None] - 2 * Z @ ref.T
    j = np.argmin(d2, axis=1)
    return float(np.sqrt(np.mean(np.sum((Z - ref[j]) * normals[j], 1) ** 2)))


def methods(ts_list):
    return ["CPD (isotropic)", "global anisotropic Sigma"] + [f"x_cov surface ts={ts:g}"
                                                              for ts in ts_list]


def run(method, prob, transform):
    X, Y = prob["X"], prob["Y"]
    if method == "CPD (isotropic)":
        return acpd.register(X, Y, transform=transform, noise="isotropic")
    if method == "global anisotropic Sigma":
        return acpd.register(X, Y, transform=transform, noise="anisotropic")
    ts = float(method.split("ts=")[1])
    C = surface.surface_covariances(X, k=12, tangent_scale=ts)
    return acpd.register(X, Y, transform=transform, noise="isotropic", x_cov=C)


def metrics(res, prob, transform):
    out = {"RMSE": rmse(res.moved, prob["truth"]), "n_iter": int(res.n_iter)}
    if transform == "rigid":
        out["rotation error (deg)"] = rotation_angle_deg(res.R, prob["R"])
    else:
        out["surface distance"] = surface_distance(res.moved, prob["ref"], prob["ref_normals"])
    return out


PRIMARY = {"rigid": "rotation error (deg)", "nonrigid": "RMSE"}


def collect(sources, transform, n, seeds, ms, data_dir, noise, label, pairing="independent"):
    """rows[source][method] = list of metric dicts (one per seed)."""
    rows = {}
    t0 = time.perf_counter()
    secs = {m: 0.0 for m in ms}
    for src in sources:
        for s in seeds:
            prob = make_problem(src, transform, n, s, data_dir, noise, pairing)
            if prob is None:
                break
            for m in ms:
                t = time.perf_counter()
                r = run(m, prob, transform)
                rows.setdefault(src, {}).setdefault(m, []).append(metrics(r, prob, transform))
                secs[m] += time.perf_counter() - t
        print(f"{label} {transform} {src}: done ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    return rows, secs


def choose_ts(rows, transform, ts_list):
    key = PRIMARY[transform]
    score = {}
    for ts in ts_list:
        m = f"x_cov surface ts={ts:g}"
        q = [r[key] / c[key] for src in rows for r, c in zip(rows[src][m], rows[src]["CPD (isotropic)"])]
        score[ts] = float(np.median(q)) if q else float("nan")
    return min(score, key=score.get), score


def report(rows, secs, transform, ms, chosen, n_reg):
    lines = []
    keys = [PRIMARY[transform], "RMSE" if transform == "rigid" else "surface distance"]
    chosen_m = f"x_cov surface ts={chosen:g}"
    for src in rows:
        n_seeds = len(rows[src][ms[0]])
        lines += ["", f"**{transform}, {src}** ({n_seeds} seeds; median [mean]; ratio = median "
                  "of per-seed ratios; p: Wilcoxon; sign, of the pre-chosen ts against each "
                  "baseline)", "",
                  "| method | " + " | ".join(f"{k} | ratio to CPD | ratio to global" for k in keys)
                  + " | iterations (median) |", "|---|" + "---|" * (3 * len(keys) + 1)]
        base, glob = rows[src]["CPD (isotropic)"], rows[src]["global anisotropic Sigma"]
        for m in ms:
            cells = []
            for k in keys:
                e = np.asarray([r[k] for r in rows[src][m]])
                cb = np.asarray([r[k] for r in base])
                cg = np.asarray([r[k] for r in glob])
                cells += [f"{np.median(e):.4g} [{np.mean(e):.4g}]", f"{np.median(e / cb):.3f}",
                          f"{np.median(e / cg):.3f}"]
            it = np.median([r["n_iter"] for r in rows[src][m]])
            tag = " (pre-chosen)" if m == chosen_m else ""
            lines.append(f"| {m}{tag} | " + " | ".join(cells) + f" | {it:.0f} |")
        for k in keys:
            e = [r[k] for r in rows[src][chosen_m]]
            ps = []
            for b, nm in ((base, "CPD"), (glob, "global")):
                cb = [r[k] for r in b]
                wins = int(np.sum(np.asarray(e) < np.asarray(cb)))
                ps.append(f"vs {nm}: p = {wilcoxon(e, cb):.2g}; {sign_test(e, cb):.2g} "
                          f"(lower in {wins}/{len(e)})")
            lines.append(f"\n{k}, ts={chosen:g}: " + ", ".join(ps))
    if not rows:
        return lines + ["", "(no source available)"]
    lines += ["", "seconds per registration: " + ", ".join(f"{m} {secs[m] / n_reg:.2f}" for m in ms)]
    return lines


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 tuning + 3 reported seeds, n = 300")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--tune-seeds", type=int, default=5)
    ap.add_argument("--n", type=int, default=500, help="points per set")
    ap.add_argument("--ts", default="0.1,0.3,1,3", help="tangent_scale values, comma-separated")
    ap.add_argument("--sources", default="blob,bunny,face")
    ap.add_argument("--transforms", default="rigid,nonrigid")
    ap.add_argument("--noise", type=float, default=NOISE)
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--pairing", choices=("independent", "same"), default="independent",
                    help="same: a control where X's points are Y's (one-to-one correspondence)")
    ap.add_argument("--chosen-ts", type=float, default=None,
                    help="skip the tuning seeds and test this tangent_scale")
    a = ap.parse_args(argv)
    n = 300 if a.quick else a.n
    seeds = range(3 if a.quick else a.seeds)
    tune = range(1000, 1000 + (2 if a.quick else a.tune_seeds))
    ts_list = [float(v) for v in a.ts.split(",")]
    data_dir = Path(a.data)
    sources = a.sources.split(",")
    if not data_dir.exists():
        print(f"note: {data_dir} absent: the bunny and face sources are skipped", file=sys.stderr)
    if a.chosen_ts is not None and a.chosen_ts not in ts_list:
        ts_list.append(a.chosen_ts)
    ms = methods(ts_list)
    lines = [f"`python benchmarks/surface_noise.py {' '.join(sys.argv[1:] if argv is None else argv)}`"
             f" (n = {n} points per set, noise {a.noise})"]
    t0 = time.perf_counter()
    for transform in a.transforms.split(","):
        if a.chosen_ts is None:
            trows, _ = collect(sources, transform, n, tune, ["CPD (isotropic)"]
                               + [f"x_cov surface ts={ts:g}" for ts in ts_list], data_dir,
                               a.noise, "tuning", a.pairing)
            chosen, score = choose_ts(trows, transform, ts_list)
            tuned = (f"Tuning seeds {tune.start}-{tune.stop - 1} ({', '.join(trows)}): median "
                     f"ratio of {PRIMARY[transform]} to CPD's: "
                     + ", ".join(f"ts={ts:g}: {v:.3f}" for ts, v in score.items())
                     + f" -> ts = {chosen:g}")
        else:
            chosen, tuned = a.chosen_ts, f"ts = {a.chosen_ts:g} given (no tuning)"
        lines += ["", f"## {transform}" + (", pairing: same points" if a.pairing == "same" else ""),
                  "", tuned]
        rows, secs = collect(sources, transform, n, seeds, ms, data_dir, a.noise, "reported",
                             a.pairing)
        n_reg = sum(len(rows[s][ms[0]]) for s in rows)
        lines += report(rows, secs, transform, ms, chosen, n_reg)
        print("\n".join(lines), file=sys.stderr)
    lines += ["", f"total {time.perf_counter() - t0:.0f} s"]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
