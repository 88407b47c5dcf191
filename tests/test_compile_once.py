"""Compile once: repeated ``register`` calls with the same shapes and options but different values
(X, Y, beta, lam, w, tol) trigger no new XLA compilation and no re-trace."""

import contextlib

import jax
import numpy as np
import pytest
from jax import monitoring

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets

COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"


@contextlib.contextmanager
def count_events():
    """Counts backend compilations and jaxpr traces of anything run inside the block."""
    counts = {COMPILE_EVENT: 0, TRACE_EVENT: 0}

    def listener(event, duration_secs, **kwargs):
        if event in counts:
            counts[event] += 1

    monitoring.register_event_duration_secs_listener(listener)
    try:
        yield counts
    finally:
        monitoring.unregister_event_duration_listener(listener)


def _case(n, seed):
    c = datasets.synthetic_case(n=n, seed=seed, amplitude=0.06)
    return c.X, c.Y


# n = 600 also exercises the factored exact M-W solve (M >= 512) and its Cholesky fallback branch
@pytest.mark.parametrize("noise,low_rank,n", [("isotropic", None, 40), ("anisotropic", None, 40),
                                              ("anisotropic", 6, 40),
                                              pytest.param("anisotropic", None, 600,
                                                           marks=pytest.mark.slow)])
def test_register_does_not_recompile(noise, low_rank, n):
    X0, Y0 = _case(n, 0)
    values = [dict(beta=2.0, lam=2.0, w=0.0, tol=1e-5),
              dict(beta=1.5, lam=3.0, w=0.1, tol=1e-6),
              dict(beta=2.5, lam=0.5, w=0.05, tol=0.0)]
    opts = dict(noise=noise, low_rank=low_rank, max_iter=3)
    r0 = acpd.register(X0, Y0, **opts, **values[0])  # compiles
    jax.block_until_ready(r0.moved)
    outs = []
    with count_events() as counts:
        for seed, v in zip((1, 2), values[1:]):
            X, Y = _case(n, seed)
            r = acpd.register(X * (1.0 + seed), Y + 0.1 * seed, **opts, **v)
            jax.block_until_ready(r.moved)
            outs.append(r)
    assert counts[COMPILE_EVENT] == 0, f"{counts[COMPILE_EVENT]} recompilation(s)"
    assert counts[TRACE_EVENT] == 0, f"{counts[TRACE_EVENT]} re-trace(s)"
    # the values really were used (different answers)
    assert not np.allclose(np.asarray(outs[0].moved), np.asarray(outs[1].moved))
    # ... and a different static option does compile (the counter works)
    with count_events() as counts:
        jax.block_until_ready(acpd.register(X0, Y0, **dict(opts, max_iter=4), **values[0]).moved)
    assert counts[COMPILE_EVENT] >= 1
