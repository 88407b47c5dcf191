"""Helpers shared by the benchmark scripts (not a benchmark: nothing runs on import).

The scripts are run as ``python benchmarks/<script>`` and import this file by its folder::

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _common import rmse  # noqa: E402

Only NumPy and the standard library here (SciPy is imported by :func:`wilcoxon` when called),
so importing it does not touch JAX's configuration: each script still sets ``jax_enable_x64``
itself before it imports the package.
"""

from __future__ import annotations

import math
import os
import platform

import numpy as np


def rmse(a, b) -> float:
    """Root mean squared distance between corresponding rows of two (n, d) point sets."""
    return float(np.sqrt(np.mean(np.sum((np.asarray(a) - np.asarray(b)) ** 2, 1))))


def rotation_angle_deg(R_est, R_true) -> float:
    """The angle of the rotation R_est R_trueᵀ, in degrees."""
    c = (np.trace(np.asarray(R_est) @ np.asarray(R_true).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def axis_rotation(rng, deg: float) -> np.ndarray:
    """The 3-D rotation by ``deg`` degrees about an axis drawn from ``rng`` (standard normal)."""
    from aniso_cpd_jax import datasets

    return datasets.rotation_about_axis(rng.standard_normal(3), deg)


def sign_test(a, b) -> float:
    """Exact two-sided sign test of paired samples (ties dropped)."""
    d = np.asarray(a) - np.asarray(b)
    d = d[d != 0]
    n = len(d)
    if n == 0:
        return 1.0
    k = int(min(np.sum(d > 0), np.sum(d < 0)))
    p = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return float(min(1.0, 2.0 * p))


def wilcoxon(a, b) -> float:
    """Two-sided Wilcoxon signed-rank p-value of paired samples (SciPy); NaN without SciPy."""
    try:
        from scipy.stats import wilcoxon as wx
    except ImportError:  # the benchmarks' only optional dependency for the tests
        return float("nan")
    return float(wx(a, b).pvalue)


def cpu_name() -> str:
    """The CPU's model name from /proc/cpuinfo, else what :mod:`platform` reports."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return cpu


def mem_gib() -> float:
    """Physical memory in GiB (NaN where the system does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError):
        return float("nan")
