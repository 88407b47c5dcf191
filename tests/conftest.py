"""Test configuration: float64 on (the library itself never flips it), shared data helpers."""

import os
from pathlib import Path

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
# XLA's compilation is about 75 % of the quick suite's time (measured with jax.monitoring's
# compile-duration events: 174 of 231 s in five test files), and most of it is spent optimising
# programs that then run for milliseconds: the tests compile with XLA's optimisations mostly off
# (the same operations in the same order, only less fused and vectorised; the whole quick suite
# took 6.3 instead of 12.8 minutes, both with pytest-xdist's two workers).  ACPD_TEST_XLA_OPT=1 compiles
# as a user's program does; .ci/run runs the slow tests that way.
if os.environ.get("ACPD_TEST_XLA_OPT", "0").strip() in ("", "0"):
    jax.config.update("jax_disable_most_optimizations", True)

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
