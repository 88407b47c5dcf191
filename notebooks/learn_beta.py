"""Training-pipeline example: learn the kernel width beta and the regularisation lam by gradient
descent *through* ``register`` (implicit differentiation at the EM fixed point), plain JAX.

    python notebooks/learn_beta.py

Training data: a few synthetic pairs (model Y, noisy deformed observation X) whose ground truth
(where every model point should land) is known.  Loss: mean squared error between ``moved`` and
the truth, averaged over the pairs.  Parameters are optimised in
log space (beta, lam > 0) with Adam written out in a few lines.  The loss decreases; the learned
values are printed with the validation error on held-out pairs.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets  # noqa: E402


def make_pairs(seeds, n=60):
    Xs, Ys, Ts = [], [], []
    for s in seeds:
        c = datasets.synthetic_case(n, stds=(0.03, 0.08), seed=s, shape="fish", amplitude=0.12)
        Xs.append(c.X)
        Ys.append(c.Y)
        Ts.append(c.X_clean)
    return jnp.asarray(np.stack(Xs)), jnp.asarray(np.stack(Ys)), jnp.asarray(np.stack(Ts))


def main(steps=15, lr=0.07):
    Xtr, Ytr, Ttr = make_pairs(range(4))
    Xva, Yva, Tva = make_pairs(range(100, 104))

    def loss(logp, X, Y, T):
        beta, lam = jnp.exp(logp[0]), jnp.exp(logp[1])
        # a Python loop over the (few) pairs; jax.vmap(register) works for the forward pass, but
        # reverse mode through a vmapped register currently fails on the E-step's lax.cond
        # fallback (see the README's Gradients section)
        err = 0.0
        for i in range(X.shape[0]):
            r = acpd.register(X[i], Y[i], beta=beta, lam=lam, w=0.05, max_iter=100, tol=1e-10)
            err = err + jnp.mean(jnp.sum((r.moved - T[i]) ** 2, axis=-1))
        return err / X.shape[0]

    vg = jax.jit(jax.value_and_grad(loss))
    val = jax.jit(loss)
    logp = jnp.log(jnp.array([0.5, 20.0]))  # a poor start: narrow kernel, strong smoothing
    m = jnp.zeros(2)
    v = jnp.zeros(2)
    print(f"{'step':>4s} {'train MSE':>11s} {'beta':>7s} {'lam':>8s}")
    t0 = time.perf_counter()
    for k in range(steps):
        L, g = vg(logp, Xtr, Ytr, Ttr)
        print(f"{k:4d} {float(L):11.3e} {float(jnp.exp(logp[0])):7.3f} {float(jnp.exp(logp[1])):8.3f}")
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        mh, vh = m / (1 - 0.9 ** (k + 1)), v / (1 - 0.999 ** (k + 1))
        logp = logp - lr * mh / (jnp.sqrt(vh) + 1e-12)
    L = vg(logp, Xtr, Ytr, Ttr)[0]
    print(f"{steps:4d} {float(L):11.3e} {float(jnp.exp(logp[0])):7.3f} {float(jnp.exp(logp[1])):8.3f}")
    start = jnp.log(jnp.array([0.5, 20.0]))
    print(f"validation MSE: start {float(val(start, Xva, Yva, Tva)):.3e} -> learned "
          f"{float(val(logp, Xva, Yva, Tva)):.3e}   ({time.perf_counter() - t0:.1f} s incl. compile)")


if __name__ == "__main__":
    main()
