"""Time to first result: progress between compiled chunks (same results, cacheable programs),
padding to size buckets (same results), one E-step per forward program."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import aniso_cpd_jax as acpd
from aniso_cpd_jax import api, datasets
from aniso_cpd_jax.estep import estep

FIELDS = ("moved", "cov", "objective", "P1", "Pt1", "PX", "history", "start_objectives")


@pytest.fixture(scope="module")
def case():
    return datasets.synthetic_case(200, stds=(0.01, 0.01, 0.05), seed=0)


def _max_diff(r1, r0, fields=FIELDS):
    return {f: float(np.nanmax(np.abs(np.asarray(getattr(r1, f)) - np.asarray(getattr(r0, f)))))
            for f in fields}


class Recorder:
    def __init__(self):
        self.calls, self.phases = [], []

    def __call__(self, it, E, std):
        self.calls.append((len(self.phases), it, E, np.asarray(std)))

    def phase(self, name):
        self.phases.append(name)


def test_chunked_callback_equals_one_program(case):
    """register(callback=...) with concrete inputs runs prepare/advance/conclude: the same
    iterations, so the same result as the one-program run, bit for bit on one machine."""
    rec = Recorder()
    r1 = acpd.register(case.X, case.Y, callback=rec)
    r0 = acpd.register(case.X, case.Y)
    d = _max_diff(r1, r0)
    assert max(d.values()) <= 1e-12, d
    assert np.array_equal(np.asarray(r1.start_iters), np.asarray(r0.start_iters))
    assert int(r1.start) == int(r0.start) and bool(r1.converged) == bool(r0.converged)
    assert rec.phases == ["compiling", "start 1/2 'cold'", "start 2/2 'isotropic'", "finishing"]
    # per start: iteration numbers increase and end at the start's last iteration
    for k in (1, 2):
        its = [c[1] for c in rec.calls if c[0] == k + 1]
        assert its and its == sorted(set(its)), its
        assert its[-1] == int(r0.start_iters[k - 1]) - 1
        # the objective reported is the history's at that iteration
        last = [c for c in rec.calls if c[0] == k + 1][-1]
        assert np.isfinite(last[2]) and last[3].shape == (3,) and np.all(last[3] > 0)
    assert rec.calls[-1][2] == pytest.approx(float(np.asarray(r0.history)[r0.n_iter - 1])) or \
        int(r0.start) == 0


def test_callback_under_jit_reports_from_inside(case):
    """Traced inputs: the callback is called from inside the program, once per iteration."""
    calls = []
    f = lambda it, E, std: calls.append(it)  # noqa: E731
    Y = np.asarray(case.Y)
    moved = jax.jit(lambda X: acpd.register(X, Y, starts=("cold",), callback=f).moved)(case.X)
    r0 = acpd.register(case.X, case.Y, starts=("cold",))
    assert float(np.max(np.abs(np.asarray(moved) - np.asarray(r0.moved)))) <= 1e-12
    assert sorted(calls) == list(range(int(r0.n_iter)))


@pytest.mark.slow
def test_chunked_refine_and_landmarks(case):
    """The chunked path through downsample + refine and landmarks equals the one program."""
    lm = (np.array([0, 5, 9]), np.array([0, 5, 9]))
    kw = dict(downsample=acpd.Downsample(120, refine=5), landmarks=acpd.Landmarks(*lm, alpha=1e-4))
    r1 = acpd.register(case.X, case.Y, callback=Recorder(), **kw)
    r0 = acpd.register(case.X, case.Y, **kw)
    d = _max_diff(r1, r0, ("moved", "cov", "objective", "history"))
    assert max(d.values()) <= 1e-12, d
    assert int(r1.coarse_n_iter) == int(r0.coarse_n_iter)


# the quick suite keeps the default and the low-rank kernel; the other models run with the slow
# tests (the quick suite's time budget)
SLOW = pytest.mark.slow


@pytest.mark.parametrize("kw,tol,stol", [
    ({}, 1e-12, 1e-11),
    pytest.param({"transform": "rigid"}, 1e-12, 1e-11, marks=SLOW),
    pytest.param({"transform": "affine", "noise": "diagonal"}, 1e-12, 1e-11, marks=SLOW),
    pytest.param({"low_rank": 20}, 1e-12, 1e-11, marks=SLOW),
    pytest.param({"transform": "rigid+nonrigid", "noise": "isotropic"}, 1e-12, 1e-11, marks=SLOW),
    # per-point covariances: the GEMM form of the quadratic x'Ax - 2t'Ax + t'At cancels, and the
    # padded blocks round differently (measured at 200 points: moved <= 3e-11, Sigma up to 5.4e-10
    # with XLA's optimisations off as in the quick suite, 1.8e-10 with them on; P1 up to 2.5e-8)
    pytest.param({"x_cov": np.full(200, 1e-4)}, 2e-9, 1e-7, marks=SLOW),
])
def test_pad_to_equals_unpadded(case, kw, tol, stol):
    """Moved points, Sigma, the transform of new points to ``tol``; the posterior statistics
    (sums of up to N posteriors, ~1) to ``stol``: only the rounding of differently shaped sums
    differs, carried through EM's iterations."""
    X, Y = case.X, case.Y[:190]  # M != N
    r0 = acpd.register(X, Y, **kw)
    for pad in ("bucket", 256):
        r1 = acpd.register(X, Y, pad_to=pad, **kw)
        assert r1.moved.shape == (190, 3) and r1.Pt1.shape == (200,)
        d = _max_diff(r1, r0, ("moved", "cov"))
        assert max(d.values()) <= tol, (pad, d)
        d = _max_diff(r1, r0, ("P1", "Pt1", "PX"))
        assert max(d.values()) <= stol, (pad, d)
        assert abs(float(r1.objective) - float(r0.objective)) <= stol * abs(float(r0.objective))
        assert int(r1.n_iter) == int(r0.n_iter)
        Z = np.asarray(Y[:7]) + 0.01
        assert float(np.max(np.abs(np.asarray(r1.transform(Z) - r0.transform(Z))))) <= tol


def test_pad_to_one_program_serves_a_bucket(case):
    """Two sizes in one bucket run one compiled program."""
    X = np.asarray(case.X)
    Y = np.asarray(case.Y)
    assert api.bucket_size(190) == api.bucket_size(196)
    acpd.register(X[:190], Y[:190], pad_to="bucket", starts=("cold",), max_iter=11)
    n0 = api._register_impl._cache_size()
    acpd.register(X[:196], Y[:196], pad_to="bucket", starts=("cold",), max_iter=11)
    assert api._register_impl._cache_size() == n0


def test_bucket_size():
    ns = np.arange(1, 300000, 37)
    b = np.array([api.bucket_size(int(n)) for n in ns])
    assert np.all(b >= ns) and np.all(np.diff(b) >= 0)
    assert np.max(b[ns > 64] / ns[ns > 64]) <= 1.075
    assert api.bucket_size(2000) == api.bucket_size(1990)
    assert len({api.bucket_size(n) for n in range(1024, 2048)}) <= 17


@pytest.mark.parametrize("bad", ["big", -1, 10, 2.5, True])
def test_pad_to_validation(case, bad):
    with pytest.raises(ValueError, match="pad_to"):
        acpd.register(case.X, case.Y, pad_to=bad)


def test_enable_compile_cache_validation(tmp_path):
    with pytest.raises(ValueError, match="min_compile_seconds"):
        acpd.enable_compile_cache(tmp_path, min_compile_seconds=-1)


def _count_estep_eqns(jaxpr):
    """Equations whose innermost package frame is estep.estep, over every nested jaxpr."""
    from jax.extend import core as jcore

    n = 0
    for e in jaxpr.eqns:
        tb = e.source_info.traceback
        frames = [f for f in (tb.frames if tb else []) if "aniso_cpd_jax" in f.file_name]
        if frames and frames[0].file_name.endswith("estep.py") and frames[0].function_name == "estep":
            n += 1
        for p in e.params.values():
            for sub in (p if isinstance(p, (list, tuple)) else [p]):
                if isinstance(sub, jcore.ClosedJaxpr):
                    n += _count_estep_eqns(sub.jaxpr)
                elif isinstance(sub, jcore.Jaxpr):
                    n += _count_estep_eqns(sub)
    return n


@pytest.mark.parametrize("starts", [("cold",), ("cold", "isotropic")])
def test_forward_program_holds_one_estep(case, starts, monkeypatch):
    """The forward program traces the E-step once (the loop body), not again for the final
    statistics or per start."""
    X, Y = np.asarray(case.X), np.asarray(case.Y)
    one = jax.make_jaxpr(lambda X, T: estep(X, T, np.eye(3) * 0.1, 0.0, np.ones(200),
                                            np.ones(200)))(X, Y)
    per = _count_estep_eqns(one.jaxpr)
    assert per > 0
    seen = {}
    orig = api._register_impl

    def spy(*a, **k):
        seen["a"], seen["k"] = a, k
        return orig(*a, **k)

    monkeypatch.setattr(api, "_register_impl", spy)
    acpd.register(X, Y, starts=starts)
    a, k = seen["a"], seen["k"]
    jxp = jax.make_jaxpr(lambda *a: orig.__wrapped__(*a, **k))(*a)
    # one copy (a few equations more than the standalone trace, whose constant w folds); a
    # second copy would double the count
    assert per <= _count_estep_eqns(jxp.jaxpr) < 1.5 * per


CACHE_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    from jax._src import monitoring
    hits = []
    monitoring.register_event_listener(
        lambda ev, **kw: hits.append(ev) if ev == "/jax/compilation_cache/cache_hits" else None)
    import aniso_cpd_jax as acpd
    from aniso_cpd_jax import datasets
    acpd.enable_compile_cache(sys.argv[1], min_compile_seconds=0.0)
    n = int(sys.argv[2])
    case = datasets.synthetic_case(n, seed=0)
    r = acpd.register(case.X, case.Y, callback=lambda *a: None, max_iter=20, pad_to="bucket")
    print(json.dumps({"hits": len(hits), "moved0": float(r.moved[0, 0])}))
""")


@pytest.mark.slow
def test_progress_programs_stay_in_the_persistent_cache(tmp_path):
    """A second process with a progress callback, and one on a nearby size (same bucket), load
    every program of the registration from the persistent cache."""
    script = tmp_path / "run.py"
    script.write_text(CACHE_SCRIPT)
    env = {k: v for k, v in os.environ.items() if not k.startswith("XLA_FLAGS")}

    def run(n):
        out = subprocess.run([sys.executable, str(script), str(tmp_path / "cache"), str(n)],
                             capture_output=True, text=True, env=env, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    first = run(120)
    again = run(120)
    near = run(118)
    assert first["hits"] == 0
    assert again["hits"] >= 3 and near["hits"] >= 3, (again, near)  # prepare, advance, conclude
    assert again["moved0"] == first["moved0"]


# --- the adjoint's GMRES: one operator application per program --------------------------------

def _system(n, rho, seed):
    rng = np.random.default_rng(seed)
    J = rng.normal(size=(n, n))
    J = rho * J / np.max(np.abs(np.linalg.eigvals(J)))
    return np.eye(n) - J, rng.normal(size=n)


@pytest.mark.parametrize("n,restart,maxiter", [(3, 20, 5), (30, 20, 5), (40, 8, 30)])
def test_gmres_solves_against_numpy(n, restart, maxiter):
    from aniso_cpd_jax.diff import gmres

    A, b = _system(n, 0.8, n)
    x = gmres(lambda v: jnp.asarray(A) @ v, jnp.asarray(b), tol=1e-11, restart=restart,
              maxiter=maxiter)
    x_ref = np.linalg.solve(A, b)
    assert np.linalg.norm(A @ np.asarray(x) - b) <= 1e-10 * np.linalg.norm(b)
    assert np.max(np.abs(np.asarray(x) - x_ref)) <= 1e-9 * np.max(np.abs(x_ref))


def test_gmres_happy_breakdown_pytree_vmap():
    """A low-rank J (the Krylov space saturates after 3 steps) gives the exact solution, not
    NaN; pytrees and vmap work."""
    from aniso_cpd_jax.diff import gmres

    rng = np.random.default_rng(1)
    U = rng.normal(size=(50, 3))
    A = np.eye(50) - 0.5 * U @ np.linalg.pinv(U)
    b = rng.normal(size=50)
    x = gmres(lambda v: jnp.asarray(A) @ v, jnp.asarray(b), tol=1e-13)
    assert np.all(np.isfinite(np.asarray(x)))
    assert np.linalg.norm(A @ np.asarray(x) - b) <= 1e-12 * np.linalg.norm(b)

    def op(v):
        return {"a": 2.0 * v["a"], "b": v["b"] - 0.5 * v["a"][:2]}

    bs = {"a": jnp.ones((4, 2)), "b": jnp.arange(4.0)[:, None] * jnp.ones((4, 2))}
    out = jax.vmap(lambda bb: gmres(op, bb, tol=1e-12))(bs)
    np.testing.assert_allclose(np.asarray(out["a"]), 0.5, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(out["b"]), np.asarray(bs["b"]) + 0.25, rtol=1e-12)


def test_gradient_program_traces_the_adjoint_operator_twice(case, monkeypatch):
    """jit(value_and_grad) through register traces the fixed-point operator once per solve (the
    tangent solve and its transpose), where jax.scipy's GMRES traced it five times each."""
    from aniso_cpd_jax import diff

    orig = diff.gmres
    calls = []

    def counting(A, b, **kw):
        def A2(v):
            calls.append(1)
            return A(v)
        return orig(A2, b, **kw)

    monkeypatch.setattr(diff, "gmres", counting)
    X, Y = jnp.asarray(case.X), jnp.asarray(case.Y)
    f = jax.jit(jax.value_and_grad(lambda Yv: jnp.mean((acpd.register(X, Yv).moved - X) ** 2)))
    f.trace(Y)
    assert len(calls) == 2
