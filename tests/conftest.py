"""Test configuration: float64 on (the library itself never flips it), shared data helpers."""

import os
from pathlib import Path

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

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
