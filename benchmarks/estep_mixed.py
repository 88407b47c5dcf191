"""Scratch (issue 10, item 4): float64 E-step with float32 exp + float32 GEMM for P1/PX.

    python benchmarks/estep_mixed.py 5000        # ms per E-step, interleaved medians
    python benchmarks/estep_mixed.py 2000 acc    # also the statistics' error against float64

Variants of ``estep._block_stats`` (float64 inputs and outputs):
  gemm    the current one (everything float64);
  mixed   the distance GEMM and the column max in float64, then exp(g - max) in float32 (the
          argument is <= 0, so only its relative accuracy matters) and the second GEMM
          ek @ [x c, c] in float32, summed over blocks in float64;
  mixed_exp  only the exp in float32 (the tile converted back, the second GEMM in float64);
  direct  explicit differences |t - x|^2 instead of the GEMM form (float64).
"""
import importlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

es = importlib.import_module("aniso_cpd_jax.estep")
gemm = es._block_stats


def _mixed(A, logc, Xb, Xwb, xb_w, gemm32):
    """The GEMM E-step block with the exponentials in float32 (and, with ``gemm32``, the second
    product in float32 too); sums and results in float64."""
    B, d = Xwb.shape
    half_x2 = 0.5 * jnp.sum(Xwb * Xwb, axis=1)
    Xa = jnp.concatenate([Xwb, jnp.ones_like(Xwb[:, :1])], axis=1)
    g = A @ Xa.T
    lc = logc + half_x2
    mx = jnp.maximum(jnp.max(g, axis=0), lc)
    ek = jnp.exp((g - mx[None, :]).astype(jnp.float32))
    if not gemm32:
        ek = ek.astype(jnp.float64)
    s = jnp.sum(ek, axis=0, dtype=jnp.float64)
    den = jnp.where(xb_w > 0, s + jnp.exp(lc - mx), 1.0)
    lse = mx - half_x2 + jnp.log(den)
    c = xb_w / den
    V = jnp.concatenate([Xb * c[:, None], c[:, None]], axis=1)
    R = (ek @ V.astype(ek.dtype)).astype(jnp.float64)
    ll = jnp.sum(jnp.where(xb_w > 0, xb_w * lse, 0.0))
    return R[:, d], s * c, R[:, :d], ll


def mixed(A, logc, Xb, Xwb, xb_w):
    return _mixed(A, logc, Xb, Xwb, xb_w, gemm32=True)


def mixed_exp(A, logc, Xb, Xwb, xb_w):
    return _mixed(A, logc, Xb, Xwb, xb_w, gemm32=False)


def direct(A, logc, Xb, Xwb, xb_w):
    B, d = Xwb.shape
    valid = A[:, d] > -1e299
    diff = A[:, None, :d] - Xwb[None, :, :]
    g = jnp.where(valid[:, None], -0.5 * jnp.sum(diff * diff, axis=-1), -jnp.inf)
    mx = jnp.maximum(jnp.max(g, axis=0), logc)
    ek = jnp.exp(g - mx[None, :])
    s = jnp.sum(ek, axis=0)
    den = jnp.where(xb_w > 0, s + jnp.exp(logc - mx), 1.0)
    c = xb_w / den
    R = ek @ jnp.concatenate([Xb * c[:, None], c[:, None]], axis=1)
    ll = jnp.sum(jnp.where(xb_w > 0, xb_w * (mx + jnp.log(den)), 0.0))
    return R[:, d], s * c, R[:, :d], ll


VARIANTS = {"gemm": gemm, "mixed": mixed, "mixed_exp": mixed_exp, "direct": direct}


def make(n, fn, X, T, L):
    es._block_stats = fn
    f = jax.jit(lambda X, T, L: es.estep(X, T, L, jnp.asarray(0.1), jnp.ones(n), jnp.ones(n)))
    jax.block_until_ready(f(X, T, L))
    es._block_stats = gemm
    return f


def main():
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 5000
    from aniso_cpd_jax import datasets

    case = datasets.synthetic_case(n, stds=(0.005, 0.005, 0.03), seed=0)
    X, T = jnp.asarray(case.X), jnp.asarray(case.Y)
    L = jnp.linalg.cholesky(jnp.asarray(case.cov) * 4.0)
    fs = {k: make(n, v, X, T, L) for k, v in VARIANTS.items()}
    ts = {k: [] for k in fs}
    for _ in range(9):
        for k, f in fs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(X, T, L))
            ts[k].append(time.perf_counter() - t0)
    ref = fs["gemm"](X, T, L)
    for k in fs:
        out = fs[k](X, T, L)
        err = max(float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))
                  for a, b in ((out.P1, ref.P1), (out.PX, ref.PX), (out.Pt1, ref.Pt1)))
        rres = jnp.max(jnp.abs((out.PX - out.P1[:, None] * T) - (ref.PX - ref.P1[:, None] * T)))
        rres = float(rres / jnp.max(jnp.abs(ref.PX - ref.P1[:, None] * T)))
        print(f"M=N={n} {k:9s}: {1e3 * np.median(ts[k]):7.1f} ms (min {1e3 * min(ts[k]):6.1f}); "
              f"max rel err of P1/PX/Pt1 {err:.1e}, of PX - P1 T {rres:.1e}, "
              f"nll diff {float(out.nll - ref.nll):.1e}")


if __name__ == "__main__":
    main()
