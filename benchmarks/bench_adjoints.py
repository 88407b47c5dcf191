"""Measure the adjoints for gradients through ``register`` (implicit vs unrolled vs libraries).

    python benchmarks/bench_adjoints.py [M]

Loss: <moved, V> + sum(cov) at a converged non-rigid anisotropic registration (M = N points, 3-D),
gradient w.r.t. (X, Y, beta, lam).  Prints the time of one forward registration and of one
value-and-grad for every adjoint (after compilation, best of 3), the relative difference of each
gradient from the default's, and the compile time.  optimistix's ``fixed_point`` +
``ImplicitAdjoint`` and jaxopt's ``custom_fixed_point`` are run on the same fixed-point map
(``EMProblem.fixed_point_map``), with plain fixed-point iteration as the forward solver (the
objective-based stopping rule of the engine is not available to them).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import aniso_cpd_jax as acpd  # noqa: E402
from aniso_cpd_jax import datasets, diff, em  # noqa: E402
from aniso_cpd_jax.noise import NOISE_MODELS  # noqa: E402
from aniso_cpd_jax.transforms import make_transform  # noqa: E402


def timeit(f, *a, reps=3):
    t0 = time.perf_counter()
    jax.block_until_ready(f(*a))
    tc = time.perf_counter() - t0
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*a))
        best = min(best, time.perf_counter() - t0)
    return best, tc


def main(M=100):
    c = datasets.synthetic_case(M, seed=0)
    X, Y = jnp.asarray(c.X), jnp.asarray(c.Y)
    V = jnp.asarray(np.random.default_rng(1).standard_normal(Y.shape))
    opts = dict(max_iter=150, tol=1e-10, w=0.05)

    def loss_reg(X, Y, beta, lam, mode):
        r = acpd.register(X, Y, beta=beta, lam=lam, grad_mode=mode, **opts)
        return jnp.sum(r.moved * V) + jnp.sum(r.cov)

    fwd = jax.jit(lambda X, Y, b, l: acpd.register(X, Y, beta=b, lam=l, **opts).moved)
    t, tc = timeit(fwd, X, Y, 2.0, 2.0)
    n_iter = int(acpd.register(X, Y, **opts).n_iter)
    print(f"M = N = {M}: forward register {1e3 * t:.1f} ms ({n_iter} EM iterations; compile {tc:.1f} s)")

    modes = {
        "implicit jvp-rule GMRES (default)": diff.Implicit(),
        "implicit vjp-rule GMRES": diff.Implicit(rule="vjp"),
        "implicit vjp-rule Neumann(100)": diff.Implicit(rule="vjp", solver=diff.Neumann(100)),
        "unrolled (remat)": diff.Unrolled(remat=True),
        "unrolled (no remat)": diff.Unrolled(remat=False),
    }
    ref = []
    rows = []

    def measure(name, loss):
        """Time jit(value_and_grad(loss)) and compare its gradient to the first one measured."""
        g = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3)))
        t, tc = timeit(g, X, Y, 2.0, 2.0)
        flat = jnp.concatenate([jnp.ravel(v) for v in g(X, Y, 2.0, 2.0)[1]])
        if not ref:
            ref.append(flat)
        rows.append((name, t, tc, float(jnp.linalg.norm(flat - ref[0]) / jnp.linalg.norm(ref[0]))))

    for name, mode in modes.items():
        measure(name, lambda X, Y, b, l, mode=mode: loss_reg(X, Y, b, l, mode))

    # library adjoints on the same fixed-point map (normalised frame done by hand)
    def prep(X, Y, beta, lam):
        f = lambda A: (A - A.mean(0)) / jnp.sqrt(jnp.mean(jnp.sum((A - A.mean(0)) ** 2, 1)))  # noqa: E731
        Xn, Yn = f(X), f(Y)
        one = jnp.ones((M,), X.dtype)
        hyper = {"beta": beta, "lam": lam, "w": jnp.asarray(opts["w"]), "tol": jnp.asarray(0.0)}
        prob = em.make_problem(Xn, Yn, one, one, make_transform("nonrigid"),
                               NOISE_MODELS["anisotropic"], hyper)
        return prob, X, Y

    def loss_theta(prob, X, Y, theta):
        T = prob.tmodel.apply(theta[0], prob.aux, prob.Y)
        sx = jnp.sqrt(jnp.mean(jnp.sum((X - X.mean(0)) ** 2, 1)))
        return jnp.sum((T * sx + X.mean(0)) * V) + jnp.sum(theta[1] * sx**2)

    try:
        import lineax as lx
        import optimistix as optx

        def loss_optx(X, Y, beta, lam):
            prob, X, Y = prep(X, Y, beta, lam)
            sol = optx.fixed_point(lambda th, p: p.fixed_point_map(th), optx.FixedPointIteration(
                rtol=1e-10, atol=1e-12), prob.theta0(), args=prob, max_steps=n_iter + 50, throw=False,
                adjoint=optx.ImplicitAdjoint(linear_solver=lx.GMRES(rtol=1e-8, atol=1e-12)))
            return loss_theta(prob, X, Y, sol.value)

        measure("optimistix fixed_point + ImplicitAdjoint(GMRES)", loss_optx)
    except Exception as e:  # pragma: no cover - report only
        rows.append((f"optimistix: failed ({type(e).__name__}: {str(e)[:80]})", np.nan, np.nan, np.nan))

    try:
        from jaxopt.implicit_diff import custom_fixed_point
        from jaxopt.linear_solve import solve_gmres

        def loss_jaxopt(X, Y, beta, lam):
            prob, X, Y = prep(X, Y, beta, lam)
            dyn, static = diff.eqx.partition(prob, diff.eqx.is_inexact_array)
            T_map = lambda th, d: diff.eqx.combine(d, static).fixed_point_map(th)  # noqa: E731

            @custom_fixed_point(T_map, solve=lambda mv, b: solve_gmres(mv, b, tol=1e-8))
            def solver(init, d):
                out = em.run_problem(diff.eqx.combine(d, static), max_iter=n_iter + 50, theta0=init)
                return (out.params, out.Sigma)

            return loss_theta(prob, X, Y, solver(prob.theta0(), dyn))

        measure("jaxopt custom_fixed_point(GMRES)", loss_jaxopt)
    except Exception as e:  # pragma: no cover - report only
        rows.append((f"jaxopt: failed ({type(e).__name__}: {str(e)[:80]})", np.nan, np.nan, np.nan))

    print(f"{'adjoint':52s} {'value+grad':>11s} {'compile':>8s} {'rel. diff':>10s}")
    for name, t, tc, rd in rows:
        print(f"{name:52s} {1e3 * t:8.1f} ms {tc:6.1f} s {rd:10.1e}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("M", type=int, nargs="?", default=100, help="M = N points (default 100)")
    main(ap.parse_args().M)
