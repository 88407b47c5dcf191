"""Batching: vmap(register) equals a Python loop; padded + masked equals unpadded; sharded equals
unsharded (4 simulated CPU devices in a subprocess)."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets

OPTS = dict(beta=1.5, lam=1.0, w=0.05, max_iter=60, tol=1e-9)


def _cases(sizes, seed=0):
    out = []
    for i, n in enumerate(sizes):
        c = datasets.synthetic_case(n, stds=(0.02, 0.05), seed=seed + i, shape="fish", amplitude=0.08)
        out.append((c.X, c.Y))
    return out


@pytest.mark.slow
def test_vmap_equals_loop():
    cases = _cases([40, 40, 40])
    Xs = jnp.stack([c[0] for c in cases])
    Ys = jnp.stack([c[1] for c in cases])
    f = jax.jit(jax.vmap(lambda X, Y: acpd.register(X, Y, **OPTS)))
    rb = f(Xs, Ys)
    for i, (X, Y) in enumerate(cases):
        r = acpd.register(X, Y, **OPTS)
        np.testing.assert_allclose(rb.moved[i], r.moved, rtol=0, atol=1e-12)
        np.testing.assert_allclose(rb.cov[i], r.cov, rtol=0, atol=1e-14)
        assert int(rb.n_iter[i]) == int(r.n_iter)


@pytest.mark.slow
def test_grad_through_vmap_equals_loop():
    """jax.grad of a loss summed over a vmapped batch equals the per-item gradients (reverse mode
    through vmap: used when a batch of registrations sits inside a training step)."""
    cases = _cases([40, 40])
    Xs = jnp.stack([c[0] for c in cases])
    Ys = jnp.stack([c[1] for c in cases])

    def one(X, Y):
        return jnp.sum(acpd.register(X, Y, **OPTS).moved ** 2)

    gX, gY = jax.jit(jax.grad(lambda A, B: jnp.sum(jax.vmap(one)(A, B)), argnums=(0, 1)))(Xs, Ys)
    assert np.all(np.isfinite(np.asarray(gX))) and np.all(np.isfinite(np.asarray(gY)))
    g1 = jax.jit(jax.grad(one, argnums=(0, 1)))
    for i, (X, Y) in enumerate(cases):
        rX, rY = g1(X, Y)
        scale = float(jnp.abs(rY).max())
        assert scale > 0
        np.testing.assert_allclose(gX[i], rX, rtol=0, atol=1e-7 * scale)
        np.testing.assert_allclose(gY[i], rY, rtol=0, atol=1e-7 * scale)


@pytest.mark.parametrize("strategy", [pytest.param("vmap", marks=pytest.mark.slow), "map"])
def test_padded_equals_unpadded(strategy):
    """Ragged batch: padding with weight-0 points (both X and Y) changes nothing, whether the items
    run vectorised (one EM loop) or mapped (lax.map, each its own loop)."""
    cases = _cases([30, 40])
    # different N and M within the batch: drop some X points of item 0, some Y points of item 1
    Xs = [cases[0][0][:26], cases[1][0]]
    Ys = [cases[0][1], cases[1][1][:33]]
    br = acpd.register_batch(Xs, Ys, shard=False, strategy=strategy, **OPTS)
    assert br.moved.shape == (2, 33, 2)  # padded to the largest M
    for i in range(2):
        r = acpd.register(Xs[i], Ys[i], **OPTS)
        ri = br[i]
        assert ri.moved.shape == r.moved.shape and ri.Pt1.shape == r.Pt1.shape
        np.testing.assert_allclose(ri.moved, r.moved, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ri.cov, r.cov, rtol=0, atol=1e-14)
        np.testing.assert_allclose(ri.P1, r.P1, rtol=0, atol=1e-10)  # 60 EM iterations of rounding
        np.testing.assert_allclose(ri.objective, r.objective, rtol=1e-12)
        assert int(ri.n_iter) == int(r.n_iter)
        Z = np.asarray(Ys[i][:5]) + 0.01
        np.testing.assert_allclose(ri.transform(Z), r.transform(Z), rtol=0, atol=1e-12)
    # padded rows of the batched result carry no posterior mass
    assert float(jnp.max(jnp.abs(br.result.P1[0, 30:]))) == 0.0
    assert float(jnp.max(jnp.abs(br.result.Pt1[0, 26:]))) == 0.0


SHARD_SCRIPT = textwrap.dedent(r"""
    import os, sys, json
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    import aniso_cpd_jax as acpd
    from aniso_cpd_jax import datasets
    assert len(jax.devices()) == 4, jax.devices()
    Xs, Ys = [], []
    for i, n in enumerate([30, 36, 33, 30, 34]):  # 5 ragged items on 4 devices
        c = datasets.synthetic_case(n, stds=(0.02, 0.05), seed=i, shape="fish", amplitude=0.08)
        Xs.append(c.X); Ys.append(c.Y)
    opts = dict(beta=1.5, lam=1.0, w=0.05, max_iter=60, tol=1e-9)
    b = acpd.register_batch(Xs, Ys, shard=False, strategy="vmap", **opts)
    out = {}
    for strategy in ("vmap", "map"):
        a = acpd.register_batch(Xs, Ys, shard=True, strategy=strategy, **opts)
        out[strategy] = dict(
            nshards=len(a.result.moved.sharding.device_set),
            d_moved=max(float(jnp.max(jnp.abs(a[i].moved - b[i].moved))) for i in range(5)),
            d_cov=float(jnp.max(jnp.abs(a.cov - b.cov))),
            same_iter=bool(np.all(np.asarray(a.n_iter) == np.asarray(b.n_iter))))
    # reverse mode through the sharded batch (default implicit adjoint), stacked 4-item form
    Xst, Yst = jnp.stack([x[:30] for x in Xs[:4]]), jnp.stack([y[:30] for y in Ys[:4]])
    gopts = dict(opts, tol=1e-10)
    def grad(strategy, shard):
        return jax.grad(lambda X: jnp.sum(acpd.register_batch(
            X, Yst, strategy=strategy, shard=shard, **gopts).result.moved ** 2))(Xst)
    g0 = grad("vmap", False)
    for strategy in ("vmap", "map"):
        out[strategy]["d_grad"] = float(jnp.max(jnp.abs(grad(strategy, True) - g0)) / jnp.max(jnp.abs(g0)))
    print(json.dumps(out))
""")


@pytest.mark.slow
def test_sharded_equals_unsharded():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    root = Path(__file__).resolve().parents[1]
    p = subprocess.run([sys.executable, "-c", SHARD_SCRIPT], env=env, cwd=root, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    import json

    res = json.loads(p.stdout.strip().splitlines()[-1])
    for strategy, out in res.items():
        assert out["nshards"] == 4, (strategy, out)  # the batch really is spread over 4 devices
        assert out["same_iter"], (strategy, out)
        assert out["d_moved"] < 1e-12 and out["d_cov"] < 1e-14, (strategy, out)
        assert out["d_grad"] < 1e-8, (strategy, out)


def _lapack_calls(lowered_text):
    """(target, operand shape) of every LAPACK custom call in lowered StableHLO text."""
    import re

    out = []
    for line in lowered_text.splitlines():
        m = re.search(r"custom_call @(lapack_\w+)", line)
        if m:
            t = re.search(r"\}\s*:\s*\(tensor<([\dx]+)x(?:f|c)", line)
            assert t, line[-200:]
            out.append((m.group(1), tuple(int(v) for v in t.group(1).split("x"))))
    return out


@pytest.mark.slow
def test_vmapped_register_issues_no_batched_large_lapack_call():
    """Under vmap every LAPACK call on an n x n matrix larger than the GMRES/d x d sizes is a
    one-matrix call (aniso_cpd_jax.linalg): jaxlib splits a batched call over XLA's thread pool and
    blocks a pool thread, and concurrent batched calls deadlock the pool (seen: vmapped 3-D batch of
    2 face50 registrations at M = N = 131).  Checked on the forward pass, low rank and both gradient
    modes."""
    rng = np.random.default_rng(0)
    Xs = jnp.asarray(rng.standard_normal((3, 30, 3)))
    Ys = jnp.asarray(rng.standard_normal((3, 30, 3)))

    def batched(**kw):
        return jax.vmap(lambda X, Y: acpd.register(X, Y, max_iter=5, **kw).moved)

    fns = {
        "nonrigid": batched(),
        "nonrigid iso": batched(noise="isotropic"),
        "low rank": batched(low_rank=8),
        "rigid": batched(transform="rigid"),
        "grad implicit": jax.grad(lambda A, B: jnp.sum(batched(tol=1e-8)(A, B))),
        "grad unrolled": jax.grad(lambda A, B: jnp.sum(batched(grad_mode="unrolled")(A, B))),
    }
    seen_large = 0
    for name, f in fns.items():
        for tgt, shape in _lapack_calls(jax.jit(f).lower(Xs, Ys).as_text()):
            n, batch = shape[-1], int(np.prod(shape[:-2]))
            if n > 20:  # larger than d (3) and GMRES's restart (20) Hessenberg
                seen_large += 1
                assert batch == 1, (name, tgt, shape)
    assert seen_large > 0  # the 30 x 30 kernel systems are there, one matrix per call


DEADLOCK_SCRIPT = textwrap.dedent(r"""
    import json, jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    import aniso_cpd_jax as acpd
    from aniso_cpd_jax import datasets
    cs = [datasets.synthetic_case(131, seed=i, shape="blob") for i in range(4)]
    Xs = jnp.stack([jnp.asarray(c.X) for c in cs]); Ys = jnp.stack([jnp.asarray(c.Y) for c in cs])
    opts = dict(beta=2.0, lam=2.0, max_iter=25, tol=0.0)
    rb = jax.jit(jax.vmap(lambda X, Y: acpd.register(X, Y, **opts)))(Xs, Ys)
    jax.block_until_ready(rb.moved)
    f = jax.jit(lambda X, Y: acpd.register(X, Y, **opts))
    d = max(float(jnp.max(jnp.abs(rb.moved[i] - f(Xs[i], Ys[i]).moved))) for i in range(4))
    print(json.dumps(dict(d=d)))
""")


@pytest.mark.slow
def test_vmapped_3d_batch_does_not_deadlock():
    """Regression: a vmapped batch of 4 anisotropic 3-D registrations at M = N = 131 (d = 3
    concurrent 131 x 131 factorisations per EM step) hung forever in jaxlib's batched LAPACK before
    aniso_cpd_jax.linalg; it must finish (in a subprocess with a time limit) and equal the loop."""
    root = Path(__file__).resolve().parents[1]
    try:
        p = subprocess.run([sys.executable, "-c", DEADLOCK_SCRIPT], cwd=root, capture_output=True,
                           text=True, timeout=240, env=dict(os.environ, JAX_PLATFORMS="cpu"))
    except subprocess.TimeoutExpired as e:
        raise AssertionError("vmapped 3-D batch did not finish in 240 s (LAPACK deadlock?)") from e
    assert p.returncode == 0, p.stderr[-3000:]
    import json

    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["d"] < 1e-9, out


@pytest.mark.slow
def test_grad_through_register_batch_strategies_agree():
    """Reverse mode through register_batch: the mapped (lax.map) and vectorised strategies give
    the same gradient (the default implicit adjoint, per item)."""
    cases = _cases([30, 30, 30])
    Xs = jnp.stack([c[0] for c in cases])
    Ys = jnp.stack([c[1] for c in cases])
    opts = dict(OPTS, tol=1e-10)
    g = {s: jax.grad(lambda X: jnp.sum(acpd.register_batch(X, Ys, strategy=s, shard=False, **opts)
                                       .result.moved ** 2))(Xs) for s in ("map", "vmap")}
    scale = float(jnp.abs(g["map"]).max())
    assert scale > 0 and np.all(np.isfinite(np.asarray(g["map"])))
    np.testing.assert_allclose(g["map"], g["vmap"], rtol=0, atol=1e-7 * scale)


@pytest.mark.slow
def test_vmap_of_grad_with_factored_solve(monkeypatch):
    """Per-item gradients (vmap of grad) through the factored exact M-W solve, the path of
    M >= FACTORED_MIN_M (lowered to 32 here so that 44 points take it): its bool "factor
    resolves the kernel" flag must reach the implicit rule as an argument (a closed-over traced
    bool leaked out of vmap(grad) as a constant before), and under vmap the factored/fallback
    choice is one for the batch."""
    from aniso_cpd_jax.transforms import nonrigid as nr

    monkeypatch.setattr(nr, "FACTORED_MIN_M", 32)
    monkeypatch.setattr(nr, "_exact_rank", lambda M: M)  # full rank: the factor resolves G
    jax.clear_caches()
    cases = [datasets.synthetic_case(44, seed=i, amplitude=0.08) for i in range(2)]
    Xs = jnp.stack([jnp.asarray(c.X) for c in cases])
    Ys = jnp.stack([jnp.asarray(c.Y) for c in cases])

    def f(X, Y):
        return jnp.sum(acpd.register(X, Y, beta=2.0, lam=2.0, max_iter=300, tol=1e-10).moved ** 2)

    for Y in Ys:  # the factored branch is the one taken (not the Cholesky fallback)
        aux = nr.Nonrigid().prepare(Y, jnp.ones(44), {"beta": jnp.asarray(2.0)})
        assert bool(aux["F_ok"])
    assert all(bool(acpd.register(X, Y, beta=2.0, lam=2.0, max_iter=300, tol=1e-10).converged)
               for X, Y in zip(Xs, Ys))
    gv = jax.jit(jax.vmap(jax.grad(f, argnums=(0, 1))))(Xs, Ys)
    g1 = jax.jit(jax.grad(f, argnums=(0, 1)))
    for i in range(2):
        for a, b in zip(gv, g1(Xs[i], Ys[i])):
            scale = float(jnp.abs(b).max())
            assert scale > 0
            # GMRES (relative tol 1e-8) runs until every item of the batch has converged, so the
            # batched adjoint is solved a little further than the single one: 1e-6, not 1e-12
            np.testing.assert_allclose(a[i], b, rtol=0, atol=1e-6 * scale)
    jax.clear_caches()


@pytest.mark.slow
def test_float32_batch_and_shape_model_print_no_dtype_warning():
    """JAX's default dtype (x64 off, a fresh process): register_batch and build_shape_model on
    float64 NumPy inputs run in float32 without JAX's "float64 requested ... truncated"
    warning (warnings are errors in the child)."""
    code = textwrap.dedent("""
        import numpy as np
        import aniso_cpd_jax as acpd
        from aniso_cpd_jax import datasets, shape_model as sm
        c = datasets.synthetic_case(60, seed=0)
        r = acpd.register_batch([c.X, c.X[:50]], c.Y, max_iter=3)
        assert r.moved.dtype == np.float32, r.moved.dtype
        fam = datasets.shape_family(n_shapes=6, n=40, n_modes=2)
        sm.build_shape_model(fam.shapes, fam.template)
        print("ok")
    """)
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    out = subprocess.run([sys.executable, "-W", "error::UserWarning", "-c", code],
                         capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]
