"""Test configuration: float64 on (the library itself never flips it), shared data helpers."""

import os
import shutil
import tempfile
from pathlib import Path

# pytest-xdist runs one worker process per core (pyproject's addopts): on a GPU each JAX process
# would otherwise reserve 75 % of the device's memory at start-up, and the second would fail
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
# XLA's compilation is about 75 % of the quick suite's time (measured with jax.monitoring's
# compile-duration events: 174 of 231 s in five test files), and most of it is spent optimising
# programs that then run for milliseconds: the tests compile with XLA's optimisations mostly off
# (the same operations in the same order, only less fused and vectorised; three test files took
# 89 s against 118 s at full optimisation, both in pytest-xdist's two workers, and 145 s in one
# process).  ACPD_TEST_XLA_OPT=1 compiles as a user's program does; .ci/run runs the slow tests
# that way.
if os.environ.get("ACPD_TEST_XLA_OPT", "0").strip() in ("", "0"):
    jax.config.update("jax_disable_most_optimizations", True)

# A persistent compilation cache shared by the processes of one run (pytest-xdist's workers
# inherit the folder from the controlling process): a program that several test files compile
# (the same options at the same sizes) is compiled once, and loaded by the others -- the
# in-memory caches are dropped after each file (below).  ACPD_TEST_CACHE=off: no cache; any
# other value: that folder, kept.  Cached programs are XLA's own output, so results are the same.
_CACHE_ENV = os.environ.get("ACPD_TEST_CACHE", "")
if _CACHE_ENV.strip().lower() not in ("off", "0", "none"):
    if not _CACHE_ENV and "ACPD_TEST_CACHE_RUN" not in os.environ:
        os.environ["ACPD_TEST_CACHE_RUN"] = tempfile.mkdtemp(prefix="acpd-test-cache-")
        os.environ["ACPD_TEST_CACHE_OWNER"] = str(os.getpid())
    jax.config.update("jax_compilation_cache_dir", _CACHE_ENV or os.environ["ACPD_TEST_CACHE_RUN"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.05)


def pytest_unconfigure(config):
    """The run's temporary cache folder goes when the process that made it ends."""
    if os.environ.get("ACPD_TEST_CACHE_OWNER") == str(os.getpid()):
        shutil.rmtree(os.environ.get("ACPD_TEST_CACHE_RUN", ""), ignore_errors=True)


SHARED = Path(os.environ.get("ACPD_SHARED_DATA",
                            Path(__file__).resolve().parents[1].parent / "shared" / "data"))


def shared_file(rel: str) -> Path:
    """Path of a file in ../shared/data, or skip the test cleanly when it is absent."""
    p = SHARED / rel
    if not p.exists():
        pytest.skip(f"shared data not available: {p}")
    return p


def load_shared(rel: str) -> np.ndarray:
    return np.loadtxt(shared_file(rel))


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module.

    Every compiled XLA:CPU program keeps its kernels' code mapped, and Linux limits the memory
    mappings of a process (vm.max_map_count): a process that keeps compiling new programs --
    all the slow tests in one process -- reaches the limit, XLA's LLVM JIT then fails ("Cannot
    allocate memory") and the process crashes.  Programs are rarely shared between test files,
    so clearing the caches here costs little (figures: docs/benchmarks.md, benchmarks/soak.py).
    """
    yield
    jax.clear_caches()
