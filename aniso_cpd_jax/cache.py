"""JAX's persistent compilation cache, switched on in one call.

A registration's programs take seconds to compile (XLA's CPU code generation for a few hundred
kernels) and milliseconds to load back.  :func:`enable_compile_cache` points JAX's persistent
cache at a folder, so that a second process (a script run again, a notebook restarted, the
command line on another pair of files of a size in the same ``pad_to="bucket"`` bucket) loads
the programs instead of compiling them.  The library never calls it by itself: it changes
process-wide JAX settings, which are the application's choice (the command line calls it).
"""

from __future__ import annotations

import os

__all__ = ["enable_compile_cache", "default_cache_dir"]


def default_cache_dir() -> str | None:
    """``$ACPD_CACHE_DIR``, else ``$XDG_CACHE_HOME/aniso_cpd_jax/jax`` (``~/.cache/...``); None
    when ``ACPD_CACHE_DIR`` is ``off`` (or ``0``, ``none``, empty): the cache stays off."""
    env = os.environ.get("ACPD_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in ("", "off", "0", "none") else env
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "aniso_cpd_jax", "jax")


def enable_compile_cache(path: str | os.PathLike | None = None, *,
                         min_compile_seconds: float = 0.2) -> str | None:
    """Store compiled programs in ``path`` (None: :func:`default_cache_dir`) and load them from
    there in later processes.  Programs that compiled in less than ``min_compile_seconds`` are
    not stored (JAX's ``jax_persistent_cache_min_compile_time_secs``).

    Returns the folder, or None when it cannot be created (a read-only home: JAX then compiles
    as usual) or when ``path`` is None and ``ACPD_CACHE_DIR=off``.  JAX never stores programs
    with host callbacks; ``register(callback=...)`` with concrete inputs runs callback-free
    programs, so its progress reporting keeps the cache.
    """
    import jax

    if isinstance(min_compile_seconds, bool) or not isinstance(min_compile_seconds, (int, float)) \
            or min_compile_seconds < 0:
        raise ValueError(f"min_compile_seconds: must be a number >= 0, got {min_compile_seconds!r}")
    d = os.fspath(path) if path is not None else default_cache_dir()
    if d is None:
        return None
    try:
        os.makedirs(d, exist_ok=True)
        if not os.access(d, os.W_OK):
            return None
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", d)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_seconds))
    return d
