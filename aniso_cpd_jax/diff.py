"""Gradients through ``register``: implicit differentiation at the EM fixed point, or unrolling.

A converged registration is a fixed point theta* = F(theta*, p) of one EM iteration
``F = EMProblem.fixed_point_map`` (E-step, then the M-steps, exactly as the engine runs it:
eigenvalue floor, isotropic sigma^2 I, padding masks and all), where theta = (transform params,
Sigma) and p are the data (normalised X, Y, weights) and the hyper-parameters (beta through the
kernel, lam, w).  ``lax.while_loop`` is forward-differentiable only; this module supplies the
reverse mode.

Two gradient modes (the static ``grad_mode`` option of :func:`aniso_cpd_jax.register`):

``"implicit"`` (default) -- :class:`Implicit`.  The implicit function theorem at the fixed point:

    d theta* = (I - dF/dtheta)^-1 (dF/dp) dp,

solved matrix-free (each operator application is one JVP or VJP of one EM iteration, the M x N
E-step streamed and never stored).  Memory does not grow with the number of EM iterations, and
the backward pass costs a few tens of EM iterations' worth of (linearised) work, independent of
how many iterations the forward run took.  Two rules, same numbers:

* ``rule="jvp"`` (default): a ``custom_jvp`` whose tangent solve is a transposable GMRES
  (``lax.custom_linear_solve``), traced only when a derivative is taken.  JAX transposes it for
  reverse mode, so
  ``jax.jvp``, ``jax.jacfwd``, ``jax.grad``, ``jax.vjp`` and ``jax.jacrev`` all work, under jit
  and vmap.
* ``rule="vjp"``: a hand-written ``custom_vjp`` whose backward pass is its own loop (GMRES on
  (I - J^T) u = v).  Reverse mode only (``jax.jvp`` raises).  This form works under every
  sharding combination tried (shard_map, Explicit mesh axes); use it there.

``"unrolled"`` -- :class:`Unrolled`.  The EM loop is a ``lax.scan`` over ``max_iter`` iterations
(iterations after convergence are frozen with ``where``, so the forward values equal the default
loop's) and reverse mode differentiates exactly the iterations that ran.  With ``tol=0`` this is
the gradient of exactly K = ``max_iter`` EM iterations.  ``remat=True`` (default) checkpoints each
iteration, so memory is O(K (M + N) d) instead of O(K M N); the cost is about one extra forward
pass.  Always runs ``max_iter`` scan steps: set ``max_iter`` to the K you mean.

Which one?  Implicit when the registration has converged and you want the derivative of the
*solution* (shape-model fitting, hyper-parameter learning, sensitivity analysis): it is cheap,
memory-flat and independent of the path EM took.  Unrolled when you deliberately use a truncated
registration as a layer ("K EM steps" inside a network), when the run does not converge, or as a
reference for the implicit gradient (the two agree as K grows, see the tests).

If the run did *not* converge (``status != 0``) the implicit gradient is the implicit-function
formula evaluated at the last iterate theta_K: the derivative of the fixed point that theta_K
approximates, linearised at the wrong point.  Its error is of the order of the fixed-point
residual |F(theta_K) - theta_K| / (1 - rho) (rho: EM's local rate), and it is *not* the gradient
of the K iterations that ran -- use ``"unrolled"`` for that.  If theta_K is not near any stable
fixed point (I - J singular or ill-conditioned), GMRES stops at its iteration limit and the result
is meaningless; check ``res.converged``.

Notes: the outlier weight w enters the E-step as log w, so the derivative at w = 0 exactly is
returned as 0 (the one-sided derivative is finite); differentiate at w > 0.  ``tol`` and
``max_iter`` get no gradient.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jax.flatten_util import ravel_pytree

from .em import (
    ONE_START,
    Chosen,
    EMOutput,
    EMProblem,
    StartPlan,
    StartsInfo,
    choose,
    em_step,
    init_state,
    initial_states,
    loop_status,
    make_problem,
    map_starts,
    run_starts,
)

__all__ = ["GMRES", "gmres", "Neumann", "Implicit", "Unrolled", "GRAD_MODES", "as_grad_mode", "run_em_diff",
           "solve_problem"]


# --------------------------------------------------------------------------------------------
# linear solvers for the adjoint / tangent system  (operator A, right side b; pytrees)
# --------------------------------------------------------------------------------------------

def _tree_dot(a, b):
    return sum(jnp.vdot(x, y) for x, y in zip(jax.tree_util.tree_leaves(a),
                                              jax.tree_util.tree_leaves(b)))


@dataclass(frozen=True)
class GMRES:
    """Restarted GMRES(m), matrix-free, with the operator traced once.

    ``tol`` is relative to |b|; None picks 1e-8 (float64) or 1e-4 (float32): the operator is
    applied with a relative rounding error of ~1e-9 in float64 (the kernel coefficients W are
    large where G is ill-conditioned), so tighter tolerances only burn iterations.  The operator
    of the EM fixed point is I - J with J's spectral radius EM's local convergence rate < 1, so
    GMRES converges in a few to a few tens of products, where plain fixed-point iteration needs
    as many as EM itself did.  ``restart`` is m, the Krylov basis per cycle; ``maxiter`` the
    number of cycles.

    The whole solve is one ``lax.while_loop`` whose body applies the operator once (to the
    iterate at the start of a cycle, for the true residual, else to the newest basis vector), so
    a program holds one copy of it: each copy is a linearised (or, in reverse mode, transposed)
    EM iteration, and a GMRES that calls the operator in several places compiles as many.  Arnoldi with
    classical Gram-Schmidt applied twice, Givens rotations on the Hessenberg column (the
    "incremental" form: a happy breakdown, which the Krylov space of I - J reaches early when G
    is numerically low-rank, ends the cycle with the exact solution instead of a NaN).
    ``solve_method`` names that form; "incremental" is the only one.
    """

    tol: float | None = None
    restart: int = 20
    maxiter: int = 5
    solve_method: str = "incremental"

    def __post_init__(self):
        if self.solve_method != "incremental":
            raise ValueError(f"GMRES.solve_method: only 'incremental' is implemented, got "
                             f"{self.solve_method!r}")
        for nm in ("restart", "maxiter"):
            v = getattr(self, nm)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"GMRES.{nm}: must be a positive integer, got {v!r}")

    def solve(self, A, b):
        dt = jax.tree_util.tree_leaves(b)[0].dtype
        tol = self.tol if self.tol is not None else (1e-8 if dt == jnp.float64 else 1e-4)
        return gmres(A, b, tol=tol, restart=self.restart, maxiter=self.maxiter)


def gmres(A, b, *, tol: float, restart: int = 20, maxiter: int = 5):
    """x with |A x - b| <= tol |b| (or the best after ``maxiter`` cycles of ``restart`` steps),
    from x0 = 0, for a linear operator A on pytrees like b.  See :class:`GMRES`."""
    bf, unravel = ravel_pytree(b)
    n = bf.shape[0]
    dt = bf.dtype
    m = int(max(1, min(restart, n)))

    def Af(v):
        return ravel_pytree(A(unravel(v)))[0].astype(dt)

    # every carry from shapes only (a zeros_like(b) would make the solve's constants depend on
    # b, which custom_linear_solve cannot transpose)
    thresh = tol * jnp.linalg.norm(bf)
    idx = jnp.arange(m + 1)
    eye = jnp.eye(m, dtype=dt)
    i32 = lambda v: jnp.asarray(v, jnp.int32)  # noqa: E731
    init = (jnp.zeros((n,), dt), jnp.zeros((m + 1, n), dt), jnp.zeros((m + 1, m), dt),
            jnp.zeros((m + 1,), dt), jnp.zeros((m,), dt), jnp.zeros((m,), dt), i32(0), i32(0),
            jnp.zeros((), bool))

    def cond(s):
        return ~s[-1]

    def body(s):
        x, V, H, g, cs, sn, j, cycles, _ = s
        start = j == 0
        w = Af(jnp.where(start, x, V[jnp.maximum(j - 1, 0)]))
        # a cycle starts: the true residual of x, the first basis vector
        r = bf - w
        beta = jnp.linalg.norm(r)
        V0 = jnp.zeros_like(V).at[0].set(r / jnp.where(beta > 0, beta, 1.0))
        g0 = jnp.zeros_like(g).at[0].set(beta)
        done0 = (beta <= thresh) | (cycles >= maxiter)
        # an Arnoldi step: column c = j - 1 of the Hessenberg matrix, basis vector j
        c = jnp.maximum(j - 1, 0)
        mask = (idx < j).astype(dt)
        h = (V @ w) * mask
        w = w - V.T @ h
        h2 = (V @ w) * mask
        w = w - V.T @ h2
        h = h + h2
        hn = jnp.linalg.norm(w)
        V1 = V.at[j].set(w / jnp.where(hn > 0, hn, 1.0))
        col = h.at[j].set(hn)

        def rotate(i, col):  # the cycle's earlier rotations, i < c
            a, bb = col[i], col[i + 1]
            on = i < c
            return col.at[i].set(jnp.where(on, cs[i] * a + sn[i] * bb, a)).at[i + 1].set(
                jnp.where(on, -sn[i] * a + cs[i] * bb, bb))

        col = lax.fori_loop(0, m, rotate, col)
        a, bb = col[c], col[c + 1]
        den = jnp.sqrt(a * a + bb * bb)
        ck = jnp.where(den > 0, a / jnp.where(den > 0, den, 1.0), 1.0)
        sk = jnp.where(den > 0, bb / jnp.where(den > 0, den, 1.0), 0.0)
        col = col.at[c].set(den).at[c + 1].set(0.0)
        H1 = H.at[:, c].set(col)
        gc = g[c]
        g1 = g.at[c].set(ck * gc).at[c + 1].set(-sk * gc)
        end = (jnp.abs(g1[c + 1]) <= thresh) | (j >= m) | (hn <= 0)
        on = idx[:m] < j
        R = jnp.where(on[:, None] & on[None, :], H1[:m, :m], eye)
        y = jax.scipy.linalg.solve_triangular(R, jnp.where(on, g1[:m], 0.0), lower=False)
        x1 = jnp.where(end, x + V1[:m].T @ y, x)
        sel = lambda a0, a1: jnp.where(start, a0, a1)  # noqa: E731
        return (sel(x, x1), sel(V0, V1), sel(jnp.zeros_like(H), H1), sel(g0, g1),
                sel(jnp.zeros_like(cs), cs.at[c].set(ck)), sel(jnp.zeros_like(sn), sn.at[c].set(sk)),
                sel(i32(1), jnp.where(end, 0, j + 1)).astype(jnp.int32),
                sel(cycles, cycles + end.astype(jnp.int32)), start & done0)

    x = lax.while_loop(cond, body, init)[0]
    return unravel(x)


@dataclass(frozen=True)
class Neumann:
    """Plain fixed-point iteration x <- b + (I - A) x (a Neumann series), ``iters`` steps.

    Converges at EM's own rate: simple and loop-only (no Krylov basis), but slow.  Only valid for
    A = I - J with spectral radius of J < 1.
    """

    iters: int = 200

    def solve(self, A, b):
        def body(_, x):
            Ax = A(x)
            return jax.tree_util.tree_map(lambda bi, xi, ai: bi + xi - ai, b, x, Ax)

        return lax.fori_loop(0, self.iters, body, b)


# --------------------------------------------------------------------------------------------
# gradient modes (static, hashable options)
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Implicit:
    """Implicit differentiation at the EM fixed point (see the module docstring).

    rule: ``"jvp"`` (custom_jvp: forward and reverse mode) or ``"vjp"`` (custom_vjp with its own
    backward loop: reverse only, the sharding-robust form).  solver: :class:`GMRES` (default) or
    :class:`Neumann`, or any hashable object with ``solve(A, b)``.
    """

    rule: str = "jvp"
    solver: Any = GMRES()

    def __post_init__(self):
        if self.rule not in ("jvp", "vjp"):
            raise ValueError(f"Implicit.rule: must be 'jvp' or 'vjp', got {self.rule!r}")


@dataclass(frozen=True)
class Unrolled:
    """Differentiate the iterations themselves: ``lax.scan`` over ``max_iter`` EM iterations.

    remat: checkpoint each iteration (memory O(K (M + N) d) instead of O(K M N)).
    """

    remat: bool = True


GRAD_MODES = ("implicit", "unrolled")


def as_grad_mode(grad_mode):
    """``"implicit"`` / ``"unrolled"`` / an :class:`Implicit` or :class:`Unrolled` instance."""
    if isinstance(grad_mode, (Implicit, Unrolled)):
        return grad_mode
    if grad_mode == "implicit":
        return Implicit()
    if grad_mode == "unrolled":
        return Unrolled()
    raise ValueError(f"grad_mode: must be one of {GRAD_MODES} (or an aniso_cpd_jax.diff.Implicit / "
                     f"Unrolled instance), got {grad_mode!r}")


# --------------------------------------------------------------------------------------------
# the three ways of obtaining theta*
# --------------------------------------------------------------------------------------------

def _tsub(a, b):
    return jax.tree_util.tree_map(jnp.subtract, a, b)


def _loop_info(out: Chosen, starts: StartsInfo):
    """The loop's non-differentiable outputs: (n_iter, converged, status, history, objectives of
    every start, iterations of every start, chosen start, fallback flag, fallback objective)."""
    sg = lax.stop_gradient
    return (out.n_iter, out.converged, out.status, sg(out.history), sg(starts.objectives),
            starts.n_iters, starts.index, starts.fallback, sg(starts.fallback_objective))


def _warm_flag(prob: EMProblem, fallback):
    """The ``warm`` argument of the fixed-point map at the chosen candidate: True (traced) when
    it is a converged warm-up state (a fixed point of the isotropic EM map); None when the
    problem has no warm-up."""
    return None if prob.warm_iters == 0 else fallback


def _split(prob: EMProblem, max_iter: int, plan: StartPlan):
    """(dyn, F, Es, run) for the implicit rules: the problem's arrays as one explicit argument,
    the fixed-point map F(theta, dyn, fallback), the E-step Es(theta, dyn) -> (T, statistics, E)
    and the engine's multi-start loop run(dyn, theta0) -> (the chosen candidate, StartsInfo).

    Every array leaf goes into ``dyn``, bool ones too (e.g. the kernel factor's "F_ok"): a traced
    array closed over by a custom rule leaks out of vmap(grad) as a constant."""
    dyn, static = eqx.partition(prob, eqx.is_array)

    def F(theta, dyn_, fallback):
        p = eqx.combine(dyn_, static)
        return p.fixed_point_map(theta, warm=_warm_flag(p, fallback))

    def Es(theta, dyn_):
        return eqx.combine(dyn_, static).e_step(theta)

    def run(dyn_, theta0_):
        return run_starts(eqx.combine(dyn_, static), max_iter=max_iter, plan=plan,
                          theta0=theta0_)

    return dyn, F, Es, run


def _fixed_point_root(prob: EMProblem, theta0, max_iter: int, mode: Implicit, plan: StartPlan):
    """theta* by the while-loop engine, derivative by the implicit function theorem (custom_jvp).

    The rule is a ``jax.custom_jvp`` whose tangent is the solution of (I - J) dtheta = dF/dp dp,
    solved by ``lax.custom_linear_solve`` (linear in its right-hand side and transposable: its
    transpose is the same solver on (I - J)^T, the adjoint system), so forward and reverse mode
    both work.  Unlike ``lax.custom_root`` (same formula), nothing of the derivative is traced
    unless a derivative is taken: a plain forward ``register`` traces only the loop.

    Outputs theta*, the E-step at theta* (moved points, statistics, objective: the loop's own
    last E-step, so a forward program holds one E-step) and the loop information; the E-step's
    tangent is its JVP at theta* along (dtheta*, dp).
    """
    solver = mode.solver
    dyn, F, Es, run = _split(prob, max_iter, plan)
    dt = prob.X.dtype

    @jax.custom_jvp
    def fp(dyn_, theta0_):
        out, starts = run(dyn_, theta0_)
        # floating loop information: its tangent is an ordinary zero (no float0 plumbing)
        info = tuple(a.astype(dt) for a in _loop_info(out, starts))
        return (out.params, out.Sigma), (out.T, out.stats, out.objective), info

    @fp.defjvp
    def fp_jvp(primals, tangents):
        dyn_, theta0_ = primals
        ddyn, _ = tangents  # theta* does not depend on the starting point
        theta, est, info = fp(dyn_, theta0_)
        fb = info[7] > 0  # the chosen candidate is a converged warm-up state
        _, rhs = jax.jvp(lambda d: F(theta, d, fb), (dyn_,), (ddyn,))  # dF/dp dp
        # a leaf of theta the map holds constant (e.g. rigid+nonrigid's scale) has a zero
        # tangent that does not depend on ddyn, which custom_linear_solve cannot transpose:
        # make every leaf (trivially) linear in ddyn
        lin0 = sum((0.0 * jnp.sum(t)).astype(dt) for t in jax.tree_util.tree_leaves(ddyn)
                   if jnp.issubdtype(jnp.result_type(t), jnp.inexact))
        rhs = jax.tree_util.tree_map(lambda r: r + lin0.astype(r.dtype), rhs)
        _, J = jax.linearize(lambda th: F(th, dyn_, fb), theta)

        def matvec(v):  # (I - J) v
            return _tsub(v, J(v))

        dtheta = lax.custom_linear_solve(matvec, rhs, solve=solver.solve,
                                         transpose_solve=solver.solve)
        _, dest = jax.jvp(Es, (theta, dyn_), (dtheta, ddyn))
        return (theta, est, info), (dtheta, dest, jax.tree_util.tree_map(jnp.zeros_like, info))

    theta, est, (n, c, st, h, objs, iters, k, fb, fbo) = fp(dyn, theta0)
    sg = lax.stop_gradient
    i32 = lambda a: sg(a).astype(jnp.int32)  # noqa: E731
    return theta, est, (i32(n), sg(c) > 0, i32(st), sg(h), sg(objs), i32(iters), i32(k),
                        sg(fb) > 0, sg(fbo))


def _fixed_point_vjp(prob: EMProblem, theta0, max_iter: int, mode: Implicit, plan: StartPlan):
    """theta* by the while-loop engine, reverse-mode derivative by a hand-written custom_vjp.

    Outputs as :func:`_fixed_point_root`.  Backward: with the cotangents (c_theta, c_E) of theta*
    and of the E-step outputs, u solves (I - J^T) u = c_theta + (dEs/dtheta)^T c_E and the
    data's cotangent is (dF/dp)^T u + (dEs/dp)^T c_E."""
    solver = mode.solver
    dyn, F, Es, run = _split(prob, max_iter, plan)

    @jax.custom_vjp
    def fp(dyn_, theta0_):
        out, starts = run(dyn_, theta0_)
        return (out.params, out.Sigma), (out.T, out.stats, out.objective), _loop_info(out, starts)

    def fp_fwd(dyn_, theta0_):
        theta, est, info = fp(dyn_, theta0_)
        return (theta, est, info), (dyn_, theta, theta0_, info[7])

    def fp_bwd(res, cts):
        dyn_, theta, theta0_, fb = res
        ct_theta, ct_est, _ = cts
        _, vjp_est = jax.vjp(Es, theta, dyn_)
        g_theta_e, g_dyn_e = vjp_est(ct_est)
        _, vjp_theta = jax.vjp(lambda th: F(th, dyn_, fb), theta)

        def A(u):  # (I - J^T) u
            return _tsub(u, vjp_theta(u)[0])

        u = solver.solve(A, jax.tree_util.tree_map(jnp.add, ct_theta, g_theta_e))
        _, vjp_dyn = jax.vjp(lambda d: F(theta, d, fb), dyn_)
        g_dyn = jax.tree_util.tree_map(_add_ct, vjp_dyn(u)[0], g_dyn_e)
        return g_dyn, jax.tree_util.tree_map(jnp.zeros_like, theta0_)

    fp.defvjp(fp_fwd, fp_bwd)
    return fp(dyn, theta0)


def _add_ct(a, b):
    """Sum of two cotangents of one leaf (float0 ones, of integer or bool leaves, stay as they are)."""
    return a if a.dtype == jax.dtypes.float0 else a + b


def _unrolled(prob: EMProblem, theta0, max_iter: int, mode: Unrolled, plan: StartPlan):
    """The engine's loop as a ``lax.scan`` of ``max_iter`` :func:`~aniso_cpd_jax.em.em_step`
    steps (each a no-op once converged/bad), so its derivative is that of the iterations run.

    Several starts: one scan per start, then the best candidate is taken as in
    :func:`~aniso_cpd_jax.em.run_starts` (a gather, so the gradient is that of the chosen
    start's iterations, up to its warm-up's end for a warm-up candidate; the selection itself is
    piecewise constant).  Reverse mode then pays for every start's backward pass."""

    start_theta = initial_states(prob, theta0, plan)

    def one(limit, init):
        step = lambda s, _: (em_step(prob, s), None)  # noqa: E731
        if mode.remat:
            step = jax.checkpoint(step)
        s, _ = lax.scan(step, init_state(prob, start_theta(init), max_iter, limit), None,
                        length=max_iter)
        E = prob.e_step((s.params, s.Sigma))[2]
        return s, E

    ss, Es = map_starts(one, plan)
    runs = Chosen(params=ss.params, Sigma=ss.Sigma, history=lax.stop_gradient(ss.history),
                  n_iter=ss.it, converged=ss.converged, status=loop_status(ss.bad, ss.converged))
    c, info = choose(prob, runs, Es, ss.snap, plan.select, ss.rise)
    return (c.params, c.Sigma), _loop_info(c, info)


def solve_problem(prob: EMProblem, *, max_iter: int, grad_mode="implicit", theta0=None,
                  plan: StartPlan = ONE_START) -> tuple[EMOutput, StartsInfo]:
    """Run EM on a prepared problem with the chosen differentiation rule.

    ``plan``: the starts and how the result is chosen (see
    :func:`aniso_cpd_jax.em.run_starts`); the derivative is the one at the chosen fixed point
    (implicit; the isotropic EM map's for a warm-up candidate) or through the chosen run's
    iterations (unrolled).  Returns (EMOutput, StartsInfo).

    The forward values are those of :func:`aniso_cpd_jax.em.run_starts` in every mode; only the
    derivative differs.  The statistics and the objective are those of the E-step at theta*
    (the loop's last one; recomputed after the scan in the unrolled mode), differentiated with
    theta*, so d(objective) includes the explicit dependence on the data.
    """
    mode = as_grad_mode(grad_mode)
    if theta0 is None:
        theta0 = prob.theta0()
    args = (prob, theta0, max_iter, mode, plan)
    if isinstance(mode, Unrolled):
        theta, info = _unrolled(*args)
        est = prob.e_step(theta)
    elif mode.rule == "jvp":
        theta, est, info = _fixed_point_root(*args)
    else:
        theta, est, info = _fixed_point_vjp(*args)
    n_iter, converged, status, history, objs, iters, k, fb, fbo = info
    params, Sigma = theta
    T, st, E = est
    out = EMOutput(params=params, aux=prob.aux, Sigma=Sigma, T=T, stats=st, objective=E,
                   history=history, n_iter=n_iter, converged=converged, status=status,
                   sigma2_init=prob.sigma2_init)
    return out, StartsInfo(objectives=objs, n_iters=iters, index=k, fallback=fb,
                           fallback_objective=fbo)


def run_em_diff(X, Y, x_weights, y_weights, tmodel, nmodel, hyper, *, max_iter: int,
                order: str = "cpd", block: int | None = None, grad_mode="implicit",
                plan: StartPlan = ONE_START, callback=None, estep_mode: str = "dense",
                estep_bound=None, theta0=None, estep_rank=None) -> tuple[EMOutput, StartsInfo]:
    """:func:`aniso_cpd_jax.em.run_em` with starts and a differentiation rule (``grad_mode``);
    ``estep_mode``: see :func:`aniso_cpd_jax.em.make_problem`; ``theta0``: (params, Sigma) to
    start from (None: the models' own initial state)."""
    prob = make_problem(X, Y, x_weights, y_weights, tmodel, nmodel, hyper, order=order,
                        block=block, callback=callback, estep_mode=estep_mode,
                        estep_bound=estep_bound, warm_iters=plan.warm_iters,
                        estep_rank=estep_rank)
    return solve_problem(prob, max_iter=max_iter, grad_mode=grad_mode, plan=plan,
                         theta0=theta0)
