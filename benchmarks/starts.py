"""The EM starts measured: their cost, start schedules beyond the default, and rigid/affine starts.

    python benchmarks/starts.py cost                        # M = N = 1500, exact kernel
    python benchmarks/starts.py cost --n 3000 --iters 15 --repeats 5
    python benchmarks/starts.py schedules                   # face50 (needs ../shared/data)
    python benchmarks/starts.py abandon                     # face50 (needs ../shared/data)
    python benchmarks/starts.py rigid-affine
    python benchmarks/starts.py coarse                      # CPD's bunny scan (needs ../shared/data)

Subcommands (``python benchmarks/starts.py SUB --help`` prints each one's full description):

* ``cost``: the time of ``register(starts=...)`` against one isotropic (CPD) registration, at a
  fixed number of EM iterations (non-rigid, a synthetic 3-D blob);
* ``schedules``: start schedules beyond the default -- is a third start (a short isotropic
  warm-up) worth it?  (CPD's face50, non-rigid);
* ``abandon``: could a start be abandoned early, once its objective is behind the other
  start's final one?  (CPD's face50, non-rigid, the default two starts);
* ``rigid-affine``: which starts rigid and affine registration should use (the measurements
  behind ``default_starts``);
* ``coarse``: the starts on 5000 points, then one start on all points (the default from 10 000
  points) against every start at full resolution, on held-out data (CPD's bunny scan).

Each prints the same figures, in the same format, as the separate script it replaces
(``bench_starts.py``, ``starts_schedules.py`` and ``starts_rigid_affine.py``).  All run in
float64.
"""

from __future__ import annotations

import argparse
import inspect
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import rmse, rotation_angle_deg  # noqa: E402

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets, diff, em  # noqa: E402
from aniso_cpd_jax.api import Config, _register_impl  # noqa: E402

FACE50 = Path(__file__).resolve().parents[2] / "shared" / "data" / "cpd" / "face50"
BUNNY = FACE50.parent / "bun_zipper.txt"
CAP = 75  # max_iter // 2 for the default max_iter = 150

# the methods compared by ``rigid-affine``
RIGID_AFFINE_CONFIGS = {"CPD": dict(noise="isotropic"), "cold": dict(starts=("cold",)),
                        "isotropic start": dict(starts=("isotropic",)),
                        "both starts": dict(starts=("cold", "isotropic"))}


# ---------------------------------------------------------------------------------------- cost

def cost(a):
    """Cost of several starts: ``register(starts=...)`` against one isotropic (CPD) registration.

        python benchmarks/starts.py cost                        # M = N = 1500, exact kernel
        python benchmarks/starts.py cost --n 3000 --iters 15 --repeats 5

    Every configuration runs the same number of EM iterations (``tol=0``, ``max_iter=--iters``), so
    the ratio measures the cost of the schedule, not of convergence:

    * ``isotropic``: CPD (one start) -- the reference, ratio 1;
    * ``cold``: the anisotropic model, one start;
    * ``isotropic start``: the anisotropic model after an isotropic warm-up (one start);
    * ``default (map)``: both starts, one after the other inside one compiled program;
    * ``default (vmap)``: both starts as one vectorised loop.

    A 3-D blob with a smooth deformation and rotated anisotropic noise, float64, non-rigid,
    beta = lam = 2.  Times are warm (the compiled function's second and later calls), medians of
    interleaved repeats; the first call is reported separately (compilation included).  Compare the
    ratios within one run: the machine is shared.
    """
    case = datasets.synthetic_case(a.n, stds=(0.01, 0.01, 0.05), seed=0)
    X, Y = case.X, case.Y
    common = dict(max_iter=a.iters, tol=0.0, low_rank=a.low_rank)
    warm = a.iters // 2
    configs = {
        "isotropic": dict(noise="isotropic"),
        "cold": dict(starts=("cold",)),
        "isotropic start": dict(starts=acpd.Starts(("isotropic",), warm_iters=warm)),
        "default (map)": dict(starts=acpd.Starts(("cold", "isotropic"), warm_iters=warm,
                                                 strategy="map")),
        "default (vmap)": dict(starts=acpd.Starts(("cold", "isotropic"), warm_iters=warm,
                                                  strategy="vmap")),
    }
    first, times, moved = {}, {k: [] for k in configs}, {}
    for k, c in configs.items():
        t0 = time.perf_counter()
        r = acpd.register(X, Y, **common, **c)
        r.moved.block_until_ready()
        first[k] = time.perf_counter() - t0
        moved[k] = np.asarray(r.moved)
    for _ in range(a.repeats):
        for k, c in configs.items():
            t0 = time.perf_counter()
            acpd.register(X, Y, **common, **c).moved.block_until_ready()
            times[k].append(time.perf_counter() - t0)
    base = np.median(times["isotropic"])
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}; M = N = {a.n}, "
          f"{'exact kernel' if a.low_rank is None else f'rank {a.low_rank}'}, {a.iters} iterations "
          f"(tol 0), float64, median of {a.repeats}")
    print(f"{'configuration':18s} {'warm s':>8s} {'ratio':>7s} {'first s':>8s}")
    for k in configs:
        med = np.median(times[k])
        print(f"{k:18s} {med:8.3f} {med / base:7.2f} {first[k]:8.2f}")
    print("max |moved(map) - moved(vmap)|:",
          float(np.max(np.abs(moved["default (map)"] - moved["default (vmap)"]))))


# ----------------------------------------------------------------------------------- schedules

def run_schedule(X, Y, noise, limits):
    """register(X, Y, noise=noise) with one start per warm-up limit (the compiled program, called
    with a start plan that ``register(starts=...)`` cannot spell: several warm-up limits)."""
    one_x, one_y = jnp.ones(X.shape[0]), jnp.ones(Y.shape[0])
    f = lambda v: jnp.asarray(v, jnp.float64)  # noqa: E731
    plan = em.StartPlan(names=tuple(f"start{i}" for i in range(len(limits))), warm_limits=limits,
                        inits=(0,) * len(limits), strategy="map", select="objective")
    config = Config(transform="nonrigid", noise=noise, max_iter=150, normalize=True, low_rank=None,
                    order="cpd", grad_mode=diff.as_grad_mode("implicit"), scale=True, plan=plan,
                    downsample=None, estep=acpd.EStep())
    r = _register_impl(jnp.asarray(X), jnp.asarray(Y), one_x, one_y, f(2.0), f(2.0), f(0.0), f(1e-5),
                       config=config)
    return np.asarray(r.moved), int(np.sum(np.asarray(r.start_iters)))


def schedules(a):
    """Start schedules beyond the default: is a third start (a short isotropic warm-up) worth it?

        python benchmarks/starts.py schedules                   # face50 (needs ../shared/data)

    Each schedule is a tuple of warm-up limits, one per start (0 = cold start, k = isotropic
    warm-up of at most k iterations, then the anisotropic model); the start with the lowest final
    objective wins (``select="objective"`` in the ``aniso_cpd_jax.em.StartPlan`` given to the
    compiled program; the public ``register(starts=...)`` names limits 0 and
    ``Starts(warm_iters=...)``).  Data: CPD's face50 -- the face X.txt registered onto each of the
    50 real deformations Y_k observed under rotated anisotropic noise (std 0.005, 0.005, 0.05 of
    the RMS radius along random axes), the points shuffled.  Faces 1-25 choose, 26-50 are held out.
    Reports the mean RMSE to the noise-free face, the worst per-face ratio to CPD and the mean total
    number of EM iterations (all starts), per half.
    """
    if not (FACE50 / "X.txt").exists():
        print(f"face50 not found under {FACE50}: nothing to do")
        return
    Y = np.loadtxt(FACE50 / "X.txt")
    sched = {"cold only (paper)": (0,), "isotropic only": (CAP,),
             "default: cold + isotropic": (0, CAP), "cold + 5-iteration warm-up + isotropic": (0, 5, CAP),
             "cold + 10-iteration warm-up + isotropic": (0, 10, CAP)}
    rm = {k: [] for k in sched}
    it = {k: [] for k in sched}
    cpd = []
    for k in range(1, 51):
        T = np.loadtxt(FACE50 / f"Y_{k:02d}.txt")
        rng = np.random.default_rng(k)
        R = datasets.random_rotation(3, rng)
        X = T + datasets.anisotropic_noise(len(T), (0.005, 0.005, 0.05), R, seed=1000 + k)
        X = X[rng.permutation(len(X))]
        err = lambda m: rmse(m, T)  # noqa: E731
        cpd.append(err(run_schedule(X, Y, "isotropic", (0,))[0]))
        for name, lim in sched.items():
            m, n = run_schedule(X, Y, "anisotropic", lim)
            rm[name].append(err(m))
            it[name].append(n)
    cpd = np.array(cpd)
    for half, sl in (("faces 1-25 (choose)", slice(0, 25)), ("faces 26-50 (held out)", slice(25, 50))):
        print(f"\n{half}: CPD mean RMSE {cpd[sl].mean():.4f}")
        print(f"  {'schedule':42s} {'mean RMSE':>9s} {'vs CPD':>7s} {'worst ratio':>11s} {'iterations':>10s}")
        for name in sched:
            r = np.array(rm[name])[sl]
            print(f"  {name:42s} {r.mean():9.4f} {100 * (r.mean() / cpd[sl].mean() - 1):+6.1f}% "
                  f"{np.max(r / cpd[sl]):11.2f} {np.mean(np.array(it[name])[sl]):10.1f}")


def _face50_cases():
    """(k, X, T) for CPD's face50 under rotated anisotropic noise, as ``schedules`` builds them."""
    for k in range(1, 51):
        T = np.loadtxt(FACE50 / f"Y_{k:02d}.txt")
        rng = np.random.default_rng(k)
        R = datasets.random_rotation(3, rng)
        X = T + datasets.anisotropic_noise(len(T), (0.005, 0.005, 0.05), R, seed=1000 + k)
        yield k, X[rng.permutation(len(X))], T


def abandon(a):
    """Could the second start be abandoned early, once its objective is behind the other start's
    final one by a margin?

        python benchmarks/starts.py abandon                     # face50 (needs ../shared/data)

    Each face of ``schedules``' data (CPD's face50 under rotated anisotropic noise) is
    registered with the default two starts and with each start alone (``starts=("cold",)``,
    ``starts=("isotropic",)``), keeping every start's objective history.  Two rules are then
    scored, in either order: the start run second is abandoned at iteration k when its
    objective E_k exceeds the first start's final E by more than m |E|.  Each row gives, per
    half (faces 1-25 choose, 26-50 are held out), the faces where the abandoned start was the
    one that wins (a lost robust-start rescue) and the share of all EM iterations saved.
    """
    if not (FACE50 / "X.txt").exists():
        print(f"face50 not found under {FACE50}: nothing to do")
        return
    Y = np.loadtxt(FACE50 / "X.txt")
    rows = []
    for k, X, _ in _face50_cases():
        c = acpd.register(X, Y, starts=("cold",))
        i = acpd.register(X, Y, starts=("isotropic",))
        Ec, Ei = float(c.objective), float(i.objective)
        rows.append(dict(k=k, Ec=Ec, Ei=Ei, hc=np.asarray(c.history)[:int(c.n_iter)],
                         hi=np.asarray(i.history)[:int(i.n_iter)],
                         # the default's choice: the earlier start wins a tie (em.select_start)
                         iso_wins=Ei < Ec - 1e-5 * abs(Ec), cold_wins=Ec < Ei - 1e-5 * abs(Ei)))
    n_iso, n_cold = sum(r["iso_wins"] for r in rows), sum(r["cold_wins"] for r in rows)
    print(f"faces where the isotropic start reaches a lower objective: {n_iso}; the cold start: "
          f"{n_cold}; the same fixed point: {len(rows) - n_iso - n_cold}")

    def score(sl, k, m, second):
        lost, saved, total = [], 0, 0
        for r in rows[sl]:
            first_E = r["Ec"] if second == "hi" else r["Ei"]
            h = r[second]
            total += len(r["hc"]) + len(r["hi"])
            if len(h) > k and h[k] > first_E + m * abs(first_E):
                saved += len(h) - k
                if r["iso_wins" if second == "hi" else "cold_wins"]:
                    lost.append(r["k"])
        return lost, saved / total

    for second, label in (("hi", "cold first, the isotropic start abandoned"),
                          ("hc", "isotropic first, the cold start abandoned")):
        print(f"\n{label}:")
        print(f"  {'k':>3} {'m':>5}  {'lost (choose)':>13} {'saved':>6}  {'lost (held out)':>15} "
              f"{'saved':>6}  faces lost")
        for k in (5, 10, 15, 20, 25):
            for m in (0.0, 0.1, 0.5):
                la, sa = score(slice(0, 25), k, m, second)
                lb, sb = score(slice(25, 50), k, m, second)
                print(f"  {k:3d} {m:5.2f}  {len(la):13d} {100 * sa:5.1f}%  {len(lb):15d} "
                      f"{100 * sb:5.1f}%  {la + lb}")


# -------------------------------------------------------------------------------- rigid-affine

def _rodrigues(axis, angle):
    """The 3-D rotation by ``angle`` radians about ``axis``.  Not ``_common.axis_rotation``: that
    forms ``(1 - cos) * (K @ K)``, this ``((1 - cos) * K) @ K`` as the recorded figures were
    computed, and the two differ in the last bit for most of the seeds used here."""
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def rigid():
    ok = {k: 0 for k in RIGID_AFFINE_CONFIGS}
    err = {k: [] for k in RIGID_AFFINE_CONFIGS}
    for ang in (60, 90):
        for seed in range(12):
            rng = np.random.default_rng(1000 * ang + seed)
            Y = datasets.blob(150, seed=seed)
            Y = (Y - Y.mean(0)) / np.sqrt(np.mean(np.sum((Y - Y.mean(0)) ** 2, 1)))
            R = _rodrigues(rng.standard_normal(3), np.radians(ang))
            X = Y @ R.T + datasets.anisotropic_noise(150, (0.01, 0.01, 0.15),
                                                     datasets.random_rotation(3, rng), seed=seed)
            for k, c in RIGID_AFFINE_CONFIGS.items():
                R_est = np.asarray(acpd.register(X, Y, transform="rigid", **c).R)
                # the angle of R_est^T R, with the products summed as the recorded figures were
                e = rotation_angle_deg(R_est.T, R.T)
                ok[k] += e < 1.0
                err[k].append(e)
    print("rigid, 24 registrations: found (< 1 deg) / median rotation error")
    for k in RIGID_AFFINE_CONFIGS:
        print(f"  {k:16s} {ok[k]:2d}/24  {np.median(err[k]):7.2f} deg")


def affine():
    print("affine, 16 seeds: mean RMSE / worst ratio to CPD")
    for s in (0.1, 0.25):
        res = {k: [] for k in RIGID_AFFINE_CONFIGS}
        for seed in range(16):
            rng = np.random.default_rng(seed)
            case = datasets.synthetic_case(200, stds=(0.005, 0.005, 0.05), seed=seed, amplitude=0.0)
            B = np.eye(3) + s * rng.standard_normal((3, 3))
            X, truth = case.X @ B.T, case.X_clean @ B.T
            for k, c in RIGID_AFFINE_CONFIGS.items():
                moved = np.asarray(acpd.register(X, case.Y, transform="affine", **c).moved)
                res[k].append(rmse(moved, truth))
        a = {k: np.array(v) for k, v in res.items()}
        for k in RIGID_AFFINE_CONFIGS:
            print(f"  s = {s:4.2f} {k:16s} {a[k].mean():.4f}  {np.max(a[k] / a['CPD']):7.2f}")


def rigid_affine(a):
    """Which starts should rigid and affine registration use?  (The measurements behind
    ``default_starts``.)

        python benchmarks/starts.py rigid-affine

    Rigid: 3-D blobs (150 points, unit RMS radius), rotated by 60 and 90 degrees about random axes,
    noise std 0.01, 0.01, 0.15 along random axes, 12 seeds per angle; success = rotation error < 1
    degree.  Affine: 200-point blobs mapped by B = I + s N(0, 1) (s = 0.1 and 0.25), noise std
    0.005, 0.005, 0.05, 16 seeds; RMSE of the moved model to the noise-free truth.  Methods: CPD
    (isotropic noise), the anisotropic model with the cold start, with the isotropic warm-up start,
    and with both (the lower final objective wins).  Default tol and max_iter, float64.
    """
    rigid()
    affine()


# -------------------------------------------------------------------------------------- coarse

def coarse(a):
    """The coarse start (the default from 10 000 points) against every start at full resolution.

        python benchmarks/starts.py coarse                      # n = 12 000 of the 35 947 points
        python benchmarks/starts.py coarse --sizes 12000,16000
        python benchmarks/starts.py coarse --sizes 5000 --coarse-size 2000

    Held-out data: CPD's Stanford bunny scan (``bun_zipper.txt``, 35 947 points; not used to
    choose anything), unit RMS radius, deformed by a smooth random field (amplitude 0.06).  For
    each size n, Y is n points drawn from the scan and X is the deformed surface at the same
    points ("same": every model point has its partner) or at n other points ("independent", as
    two scans of one surface), plus noise: rotated anisotropic (std 0.005, 0.005, 0.03) or
    isotropic (0.02).  Each case runs ``register(X, Y, low_rank=100)`` with the default
    ``Starts(coarse="auto")`` (the starts on 5000 points of each set, then one start on all)
    and with ``Starts(coarse=None)`` (every start on all points), and the same with
    ``noise="isotropic"`` (CPD, one start, which "auto" leaves at full resolution) with
    ``Starts(coarse=5000)`` and ``Starts(coarse=None)``; default tol and max_iter, float64.
    ``--coarse-size K`` runs the non-rigid default with ``Starts(coarse=K)`` instead of "auto"
    (a coarse start below 10 000 points, which "auto" does not make: would one pay inside
    ``downsample=5000``?) and the isotropic rows with the same K.
    Errors: RMSE of every moved model point to its true position, and the mean distance to
    the deformed scan (all 35 947 points).  Seconds are one call each; the first case of each
    configuration includes its compilation.
    """
    from scipy.spatial import cKDTree

    if not BUNNY.exists():
        print(f"skipped: {BUNNY} not found (the shared data folder)")
        return
    P = np.loadtxt(BUNNY)[:, :3]
    P = P - P.mean(0)
    P = P / np.sqrt(np.mean(np.sum(P**2, 1)))
    F = datasets.smooth_deformation(P, amplitude=0.06, seed=1)
    tree = cKDTree(F)
    R = datasets.random_rotation(3, np.random.default_rng(0))
    full = dict(starts=acpd.Starts(coarse=None))
    iso = dict(noise="isotropic")  # one start: "auto" leaves it at full resolution
    K = a.coarse_size or 5000  # the isotropic rows' K; "auto" for the default unless given
    dflt = {} if a.coarse_size is None else dict(starts=acpd.Starts(coarse=K))
    configs = {"default": (dflt, full),
               "noise=isotropic": (dict(iso, starts=acpd.Starts(coarse=K)), dict(full, **iso))}
    print(f"{'n':>6} {'sampling':12} {'noise':6} {'configuration':28} {'s':>7} {'iters':>16} "
          f"{'fallback':>8} {'RMSE':>8} {'surface':>8}")
    ratios = []
    for n in [int(s) for s in a.sizes.split(",")]:
        for sampling in ("same", "independent"):
            for noise in ("aniso", "iso"):
                perm = np.random.default_rng(n).permutation(len(P))
                iy = perm[:n]
                ix = iy if sampling == "same" else perm[n:2 * n]
                stds = (0.005, 0.005, 0.03) if noise == "aniso" else (0.02, 0.02, 0.02)
                X = F[ix] + datasets.anisotropic_noise(n, stds, R, seed=2)
                Y = P[iy]
                for cname, pair in configs.items():
                    row = []
                    labels = (cname if cname == "default" and a.coarse_size is None
                              else f"{cname}, coarse={K}",
                              f"{cname}, coarse=None")
                    for label, kw in zip(labels, pair):
                        t = time.perf_counter()
                        r = acpd.register(X, Y, low_rank=100, **kw)
                        jax.block_until_ready(r.moved)
                        dt = time.perf_counter() - t
                        M = np.asarray(r.moved)
                        e, sd = rmse(M, F[iy]), float(np.mean(tree.query(M)[0]))
                        its = "+".join(str(int(i)) for i in np.asarray(r.start_iters))
                        its = its if r.coarse_n_iter is None else f"{its} then {int(r.n_iter)}"
                        print(f"{n:6d} {sampling:12} {noise:6} {label:28} {dt:7.1f} {its:>16} "
                              f"{str(bool(r.isotropic_fallback)):>8} {e:8.5f} {sd:8.5f}",
                              flush=True)
                        row.append((dt, e, sd))
                    (t1, e1, s1), (t0, e0, s0) = row
                    ratios.append((cname, t1 / t0, e1 / e0, s1 / s0))
    for cname in configs:
        rs = np.asarray([r[1:] for r in ratios if r[0] == cname])
        print(f"{cname}: coarse start / coarse=None: time {rs[:, 0].min():.2f}-{rs[:, 0].max():.2f}x, "
              f"RMSE {rs[:, 1].min():.3f}-{rs[:, 1].max():.3f}x, "
              f"surface {rs[:, 2].min():.3f}-{rs[:, 2].max():.3f}x over {len(rs)} cases")


# ---------------------------------------------------------------------------------------- main

def _summary(fn):
    """The first sentence of a subcommand's docstring (up to its first blank line), one line."""
    return " ".join(inspect.getdoc(fn).split("\n\n", 1)[0].split())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)

    def add(name, fn):
        p = sub.add_parser(name, help=_summary(fn), description=inspect.getdoc(fn),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        p.set_defaults(func=fn)
        return p

    p = add("cost", cost)
    p.add_argument("--n", type=int, default=1500, help="M = N")
    p.add_argument("--iters", type=int, default=15, help="EM iterations (tol = 0)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--low-rank", type=int, default=None)
    add("schedules", schedules)
    add("abandon", abandon)
    add("rigid-affine", rigid_affine)
    p = add("coarse", coarse)
    p.add_argument("--sizes", default="12000", help="comma-separated n (at most 17 973)")
    p.add_argument("--coarse-size", type=int, default=None,
                   help="K of Starts(coarse=K) for the default rows (default: 'auto')")
    a = ap.parse_args(argv)
    a.func(a)


if __name__ == "__main__":
    main()
