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

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets

OPTS = dict(beta=1.5, lam=1.0, w=0.05, max_iter=60, tol=1e-9)


def _cases(sizes, seed=0):
    out = []
    for i, n in enumerate(sizes):
        c = datasets.synthetic_case(n, stds=(0.02, 0.05), seed=seed + i, shape="fish", amplitude=0.08)
        out.append((c.X, c.Y))
    return out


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


def test_padded_equals_unpadded():
    """Ragged batch: padding with weight-0 points (both X and Y) changes nothing."""
    cases = _cases([30, 40])
    # different N and M within the batch: drop some X points of item 0, some Y points of item 1
    Xs = [cases[0][0][:26], cases[1][0]]
    Ys = [cases[0][1], cases[1][1][:33]]
    br = acpd.register_batch(Xs, Ys, shard=False, **OPTS)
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
    a = acpd.register_batch(Xs, Ys, shard=True, **opts)
    b = acpd.register_batch(Xs, Ys, shard=False, **opts)
    nshards = len(a.result.moved.sharding.device_set)
    d_moved = max(float(jnp.max(jnp.abs(a[i].moved - b[i].moved))) for i in range(5))
    d_cov = float(jnp.max(jnp.abs(a.cov - b.cov)))
    same_iter = bool(np.all(np.asarray(a.n_iter) == np.asarray(b.n_iter)))
    print(json.dumps(dict(nshards=nshards, d_moved=d_moved, d_cov=d_cov, same_iter=same_iter)))
""")


def test_sharded_equals_unsharded():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    root = Path(__file__).resolve().parents[1]
    p = subprocess.run([sys.executable, "-c", SHARD_SCRIPT], env=env, cwd=root, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    import json

    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["nshards"] == 4  # the batch really is spread over the 4 devices
    assert out["same_iter"]
    assert out["d_moved"] < 1e-12 and out["d_cov"] < 1e-14, out
