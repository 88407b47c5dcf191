"""register_batch_distributed: batches across jax.distributed processes.

Two local CPU processes (JAX's gloo CPU collectives over localhost) each register their share of
the same ragged batch; the gathered result equals the single-process register_batch to 1e-12
(float64), and so do the items each process keeps with gather=False.  A ValueError of one process
reaches every process instead of leaving the others waiting in a collective."""

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

import aniso_cpd_jax as acpd
from aniso_cpd_jax import datasets
from aniso_cpd_jax.batch import DistributedBatchResult, register_batch_distributed

ROOT = Path(__file__).resolve().parents[1]
SIZES = (40, 52, 47, 60, 44)  # 5 ragged items: shares of 3 and 2 (+1 copy of item 0)
OPTS = dict(lam=1.0, w=0.05, max_iter=40, tol=1e-4)  # some items converge, some stop at 40
BETA = [1.5, 1.5, 2.0, 1.5, 1.0]  # per-item


def _items():
    Xs, Ys = [], []
    for i, n in enumerate(SIZES):
        c = datasets.synthetic_case(n, stds=(0.02, 0.05), seed=i, shape="fish", amplitude=0.08)
        Xs.append(np.asarray(c.X))
        Ys.append(np.asarray(c.Y)[: n - 3 * (i % 2)])
    # landmarks on items 0 and 1 only (process 0's share): process 1 pads to the global count
    lms = [(np.array([0, 5]), np.array([0, 5])), (np.array([3]), np.array([4]))] + [None] * 3
    return Xs, Ys, lms


WORKER = textwrap.dedent(r"""
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    port, rank, n_proc, out, mode, no_opt, n_dev = sys.argv[1:8]
    rank, n_proc = int(rank), int(n_proc)
    jax.config.update("jax_num_cpu_devices", int(n_dev))  # CPU devices of this process
    # compiled as the reference in the pytest process is (conftest.py's XLA setting)
    jax.config.update("jax_disable_most_optimizations", no_opt == "1")
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=n_proc,
                               process_id=rank, initialization_timeout=60)
    import jax.numpy as jnp
    import numpy as np
    sys.path.insert(0, "tests")
    from test_distributed import BETA, OPTS, _items
    from aniso_cpd_jax.batch import register_batch_distributed
    Xs, Ys, lms = _items()
    if mode == "bad":  # item 4 (process 1's share) has an out-of-range landmark
        lms = lms[:4] + [(np.array([0]), np.array([500]))]
        try:
            register_batch_distributed(Xs, Ys, beta=BETA, landmarks=lms, **OPTS)
        except ValueError as e:
            print(json.dumps(dict(rank=rank, error=str(e))))
        sys.exit(0)
    g = register_batch_distributed(Xs, Ys, beta=BETA, landmarks=lms, **OPTS)
    k = register_batch_distributed(Xs, Ys, beta=BETA, landmarks=lms, gather=False, **OPTS)
    # a reduction over the kept-sharded global array (a cross-process collective), real rows only
    B = len(k)
    y_mask = jnp.asarray(np.arange(k.result.moved.shape[1])[None, :] < np.asarray(k.n_y)[:, None])
    total = jax.jit(lambda m: jnp.sum(jnp.where(y_mask[..., None], m[:B], 0.0)))(k.result.moved)
    np.savez(out, moved=np.asarray(g.moved), cov=np.asarray(g.cov), n_iter=np.asarray(g.n_iter),
             local_moved=np.asarray(k.local.moved), local_cov=np.asarray(k.local.cov),
             local_n_iter=np.asarray(k.local.n_iter), indices=np.asarray(k.indices, int),
             total=float(np.asarray(total.addressable_data(0))),
             devices=len(jax.devices()), sharded_over=len(k.result.moved.sharding.device_set),
             item0=np.asarray(g[0].moved))
    print(json.dumps(dict(rank=rank, process_count=jax.process_count())))
""")


def _cpu_collectives_missing():
    """Why this jaxlib cannot run cross-process CPU computations, or None when it can (or when
    that cannot be told, in which case the test runs)."""
    try:
        from jax._src.lib import _jax
    except ImportError:
        return None
    if not hasattr(_jax, "make_gloo_tcp_collectives"):
        return f"jaxlib {jax.__version__} has no gloo CPU collectives (make_gloo_tcp_collectives)"
    return None


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(tmp_path, mode, n_proc=2, n_dev=1, timeout=150):
    reason = _cpu_collectives_missing()
    if reason:
        pytest.skip(reason)
    port = _free_port()
    no_opt = "1" if jax.config.read("jax_disable_most_optimizations") else "0"
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_ENABLE_X64="1")
    env.pop("XLA_FLAGS", None)  # the CPU device count is the worker's jax_num_cpu_devices
    procs = [subprocess.Popen([sys.executable, "-c", WORKER, str(port), str(r), str(n_proc),
                               str(tmp_path / f"rank{r}.npz"), mode, no_opt, str(n_dev)],
                              cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for r in range(n_proc)]
    outs = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=timeout)
            assert p.returncode == 0, err[-3000:]
            outs.append(json.loads(out.strip().splitlines()[-1]))
    except subprocess.TimeoutExpired:
        raise AssertionError(f"{n_proc} distributed processes did not finish in {timeout} s") from None
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return outs


@pytest.fixture(scope="module")
def reference():
    """The single-process batch (this process: one CPU device, float64)."""
    Xs, Ys, lms = _items()
    ref = acpd.register_batch(Xs, Ys, beta=np.asarray(BETA), landmarks=lms, **OPTS)
    assert ref.moved.dtype == np.float64
    return {k: np.asarray(getattr(ref, k)) for k in ("moved", "cov", "n_iter")} | dict(
        n_y=ref.n_y, item0=np.asarray(ref[0].moved))


# slow (two fresh JAX processes, 20-30 s); the quick set keeps the two-process rejection test
@pytest.mark.slow
@pytest.mark.parametrize("n_dev", [1, 2])
def test_two_processes_equal_single_process(tmp_path, reference, n_dev):
    """2 processes of 1 CPU device each (every process maps over its 3 rows), or of 2 (each
    share of 4 rows sharded over the process's 2 devices): equal to the single-process batch."""
    outs = _launch(tmp_path, "run", n_dev=n_dev)
    assert [o["process_count"] for o in outs] == [2, 2]
    r0 = np.load(tmp_path / "rank0.npz")
    # a global mesh over both processes' devices
    assert int(r0["devices"]) == 2 * n_dev and int(r0["sharded_over"]) == 2 * n_dev
    # gathered on process 0: the whole batch, as the single-process register_batch returns it
    assert r0["moved"].shape == reference["moved"].shape
    np.testing.assert_allclose(r0["moved"], reference["moved"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(r0["cov"], reference["cov"], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(r0["n_iter"], reference["n_iter"])
    assert len(set(reference["n_iter"].tolist())) > 1  # the items stop at different iterations
    np.testing.assert_allclose(r0["item0"], reference["item0"], rtol=0, atol=1e-12)
    # kept sharded: each process holds its contiguous share, equal to the same items here
    seen = []
    for r in range(2):
        d = np.load(tmp_path / f"rank{r}.npz")
        idx = d["indices"].tolist()
        seen += idx
        np.testing.assert_allclose(d["local_moved"], reference["moved"][idx], rtol=0, atol=1e-12)
        np.testing.assert_allclose(d["local_cov"], reference["cov"][idx], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(d["local_n_iter"], reference["n_iter"][idx])
        # the reduction over the global array: the same number on both processes
        mask = np.arange(reference["moved"].shape[1])[None, :] < np.asarray(reference["n_y"])[:, None]
        np.testing.assert_allclose(float(d["total"]), float(np.sum(reference["moved"] * mask[..., None])),
                                   rtol=1e-12)
    assert seen == [0, 1, 2, 3, 4]
    assert np.load(tmp_path / "rank1.npz")["indices"].tolist() == ([3, 4] if n_dev == 1 else [4])


def test_rejected_item_raises_on_every_process(tmp_path):
    outs = _launch(tmp_path, "bad", timeout=90)
    errors = {o["rank"]: o["error"] for o in outs}
    assert "landmarks 4" in errors[1] and "x_index" in errors[1]  # the global item index
    assert "process(es) [1] rejected" in errors[0]


def test_single_process_run_equals_register_batch(tmp_path):
    """Without jax.distributed (one process) the whole batch runs locally: bitwise the same; the
    point sets may be memory-mapped .npy files (only the owning process reads their values)."""
    Xs, Ys, _ = _items()
    Xs, Ys = Xs[:3], Ys[:3]
    opts = dict(OPTS, max_iter=10)
    ref = acpd.register_batch(Xs, Ys, **opts)
    for i, X in enumerate(Xs):
        np.save(tmp_path / f"x{i}.npy", X)
    mapped = [np.load(tmp_path / f"x{i}.npy", mmap_mode="r") for i in range(3)]
    got = register_batch_distributed(mapped, Ys, **opts)
    assert isinstance(got, acpd.BatchResult) and got.n_x == ref.n_x and got.n_y == ref.n_y
    np.testing.assert_array_equal(np.asarray(got.moved), np.asarray(ref.moved))
    kept = register_batch_distributed(Xs, Ys, gather=False, **opts)
    assert isinstance(kept, DistributedBatchResult) and kept.indices == (0, 1, 2)
    np.testing.assert_array_equal(np.asarray(kept.local.moved), np.asarray(ref.moved))
    np.testing.assert_array_equal(np.asarray(kept.gather().cov), np.asarray(ref.cov))


@pytest.mark.parametrize("kw, match", [
    (dict(gather="yes"), "gather"),
    (dict(beta=[1.0, 2.0]), "beta"),
    (dict(strategy="fast"), "strategy"),
    (dict(landmark_alpha=1.0), "landmark_alpha"),
    (dict(x_weights=[np.ones(3)] * 3), "x_weights 0"),
    (dict(landmarks=[None]), "landmarks"),
])
def test_arguments_are_validated(kw, match):
    Xs, Ys, _ = _items()
    with pytest.raises(ValueError, match=match):
        register_batch_distributed(Xs[:3], Ys[:3], **kw)
