"""The one EM engine: a pure ``state -> state`` step inside ``lax.while_loop``.

A registration is (noise model) x (transform model) run by this engine.  One iteration:

1. E-step at the current parameters -> statistics (P1, Pt1, PX, Np) and the exact objective
   E = -sum_n log p(x_n) + penalty (+ the landmark term, see :mod:`aniso_cpd_jax.landmarks`),
   recorded in the history;
2. M-steps that consume only those statistics.  ``order="cpd"`` (default, as CPD and pycpd):
   transform with the old Sigma, then Sigma from the new T.  ``order="paper"`` (Min et al.):
   Sigma from the old T, then the transform with the new Sigma.  Both are exact ECM sweeps, so E
   never increases;
3. convergence: |E_k - E_{k-1}| <= max(tol |E_k|, r) -- CPD MATLAB's relative test, with a floor
   at the run's rounding level r: the largest increase of E seen so far (0 until one is seen).
   Exact EM never increases E, so an increase measures the error of this run's arithmetic (in
   float32 mainly the M-step solves, whose kernel systems are ill-conditioned), and a change at
   or below it is noise that more iterations cannot reduce.  In float64 r stays far below
   tol |E|; in float32 it ends the run where the objective stops carrying information.  With
   tol = 0 (a fixed number of iterations) the floor is off.

Warm-up (:func:`warm_phase`): a problem with ``warm_iters > 0`` holds a second noise model,
``warm_noise`` (isotropic: CPD's update), whose step replaces the main model's while the
warm-up lasts, and a staged transform model swaps in its ``warm_update`` for the same
iterations: from the start until the warm-up phase itself has converged (relative change of E
<= tol, or WARM_TOL when tol = 0) or the run's ``warm_limit`` iterations have run; then the
main models for good.  A limit of 0 is a cold start.  Convergence is declared only after an
M-step of the final model.  ``fixed_point_map`` (``warm=None``) always uses the final model.
Both phases minimise the same objective (a constrained Sigma is a feasible full one) with exact
conditional steps, so EM stays monotone across the switch.

Several starts (:func:`run_starts`, described by a :class:`StartPlan`): the same problem run once
per start (``lax.map`` or ``vmap`` over them), each with its warm-up limit and initial state
(:func:`initial_states`), sharing the prepared transform (kernel factorisation included); the
run with the lowest final objective is returned (:func:`select_start`).

Numerics inside jit: Sigma's eigenvalues are floored at a fixed fraction of sigma_0^2, the E-step
is log-sum-exp, and an iteration whose result is not finite is rejected (the loop stops with
``status = STATUS_NONFINITE`` and returns the last finite state), so a run never silently
returns NaN.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .estep import EStats, estep
from .estep_local import BOUND as LOCAL_BOUND
from .estep_local import estep_local, resolve_estep, resolve_nystrom
from .estep_nystrom import estep_nystrom
from .landmarks import landmark_energy
from .noise import Isotropic, NoiseModel, initial_sigma2, relative_floor
from .percov import estep_cov

__all__ = ["EMState", "EMOutput", "EMProblem", "make_problem", "run_em", "run_problem",
           "run_loop", "loop_output", "choose_output", "chosen_output", "em_update",
           "run_starts", "StartsInfo", "Snapshot", "Chosen", "choose", "select_start",
           "candidates", "bic_penalty", "loop_status", "StartPlan", "ONE_START", "initial_states",
           "SELECTIONS", "scatter", "STATUS_OK", "STATUS_MAX_ITER",
           "STATUS_NONFINITE", "warm_phase"]

STATUS_OK = 0  # converged
STATUS_MAX_ITER = 1  # stopped at max_iter
STATUS_NONFINITE = 2  # an iteration produced non-finite values and was rejected
#: with tol = 0 (a fixed number of iterations) the warm-up phase ends once the relative change
#: of E is <= WARM_TOL instead of tol (it would otherwise always last its full limit)
WARM_TOL = 1e-5


class EMState(NamedTuple):
    params: Any
    Sigma: jax.Array
    E_prev: jax.Array
    it: jax.Array
    converged: jax.Array
    bad: jax.Array
    history: jax.Array
    warm: Any = None  # bool: the last M-step was a warm-up step (None: no warm-up)
    warm_limit: Any = None  # int: this run's cap on warm-up iterations (None: no warm-up)
    snap: Any = None  # Snapshot of the converged warm-up phase (None: no warm-up)
    # the largest increase of E seen so far: this run's rounding level (see the module docstring)
    rise: Any = None
    # the while-loop engine's last pass (run_problem): (T, EStats, E) at the returned parameters,
    # from the same E-step as every iteration's; ``done`` ends the loop.  None in the scan form
    fin: Any = None
    done: Any = None


class Snapshot(NamedTuple):
    """The state at which a warm-up phase converged: a fixed point of EM under the warm-up's
    (isotropic) noise model, kept as a candidate result (see :func:`run_starts`)."""

    params: Any
    Sigma: jax.Array
    E: jax.Array  # objective at (params, Sigma)
    it: jax.Array  # iterations completed when it was taken
    ok: jax.Array  # bool: the warm-up converged by its own test (not by its cap)
    T: Any = None  # (M, d) moved points at params (while-loop engine only)
    stats: Any = None  # EStats at (params, Sigma) (while-loop engine only)


def warm_phase(prob, s: EMState, E):
    """(warm, conv) of an iteration with objective E at state s; every EM loop uses this.

    ``warm``: this iteration's M-step is a warm-up step -- the previous one was, the relative change
    of E still exceeds tol (WARM_TOL when tol = 0; the warm-up phase has not converged) and fewer than the
    run's ``warm_limit`` iterations have run.  ``conv``: the change is below tol after an M-step
    of the final model.
    """
    change = jnp.abs(E - s.E_prev)
    tol = prob.hyper["tol"]
    # the rounding-level floor (tol = 0 runs a fixed number of iterations: no floor)
    level = jnp.where(tol > 0, rounding_level(s), 0.0)
    small = change <= jnp.maximum(tol * jnp.abs(E), level)
    if s.warm is None:
        return None, small
    # tol = 0 runs a fixed number of iterations: the warm-up still ends, at WARM_TOL.  With
    # tol > 0 it ends at tol itself, so its end state (a candidate result, see run_starts) is
    # converged as tightly as the final one
    warm_done = change <= jnp.maximum(jnp.where(tol > 0, tol, WARM_TOL) * jnp.abs(E), level)
    warm = s.warm & ~warm_done & (s.it < s.warm_limit)
    return warm, small & ~s.warm


def rounding_level(s: EMState):
    """The run's rounding level: the largest increase of E seen so far (0 before any)."""
    return jnp.zeros_like(s.E_prev) if s.rise is None else s.rise


class EMOutput(NamedTuple):
    params: Any
    aux: Any
    Sigma: jax.Array
    T: jax.Array
    stats: EStats  # E-step statistics at the returned parameters
    objective: jax.Array  # E at the returned parameters
    history: jax.Array  # (max_iter,) E at the start of each iteration, NaN after the last
    n_iter: jax.Array
    converged: jax.Array
    status: jax.Array
    sigma2_init: jax.Array
    snap: Any = None  # the run's Snapshot (None: no warm-up)
    rise: Any = None  # the run's rounding level (largest increase of E seen; see EMState)


def scatter(X, T, stats: EStats):
    """S = sum_mn p_mn (x_n - t_m)(x_n - t_m)^T, evaluated about the weighted mean of X."""
    mu = (stats.Pt1 @ X) / stats.Np
    Xc = X - mu
    Tc = T - mu
    PXc = stats.PX - stats.P1[:, None] * mu[None, :]
    A = Xc.T @ (stats.Pt1[:, None] * Xc)
    Bm = PXc.T @ Tc
    C = Tc.T @ (stats.P1[:, None] * Tc)
    S = A - Bm - Bm.T + C
    return 0.5 * (S + S.T)


def _chol(Sigma):
    return jnp.linalg.cholesky(0.5 * (Sigma + Sigma.T))


def _all_finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)
              if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


class EMProblem(NamedTuple):
    """Everything fixed for one registration, and the pure pieces of an EM iteration.

    ``theta = (params, Sigma)`` is the EM iterate.  ``fixed_point_map(theta)`` is one full EM
    iteration (E-step then M-steps), the map whose fixed point a converged registration is; the
    gradient code (implicit differentiation) and the loop below both use it.
    """

    X: jax.Array
    Y: jax.Array
    x_weights: jax.Array
    y_weights: jax.Array
    hyper: Any
    aux: Any
    floor: jax.Array
    sigma2_init: jax.Array
    tmodel: Any
    nmodel: Any
    order: str
    block: Any
    callback: Any = None  # progress hook f(iteration, objective, noise_std) or None
    # the E-step: "dense" (estep.estep) or "local" (estep_local: neighbouring grid cells, dense
    # fallback inside jit); "auto" is resolved in make_problem
    estep_mode: str = "dense"
    estep_bound: float = LOCAL_BOUND  # the local E-step's accepted error, nats per point
    estep_rank: int = 0  # landmarks of the Nystrom E-step tried while Sigma is large (0: none)
    # the warm-up: its longest phase (0: none) and its noise model (see the module doc)
    warm_iters: int = 0
    warm_noise: Any = None
    # a traced cap on every start's warm-up (int32 scalar; None: none): the full-resolution
    # stage of a coarse start skips the warm-up unless the coarse choice was its fallback
    warm_cap: Any = None

    def theta0(self):
        params0 = self.tmodel.init(self.Y, self.aux)
        Sigma0, _ = self.nmodel.init(self.X, self.Y, self.x_weights, self.y_weights)
        return params0, Sigma0

    def e_step(self, theta):
        """Returns (T, stats, E) at theta.  With per-point covariances the statistics include
        those of the iteration's first M-step (the transform's PA, PAX with ``order="cpd"``, the
        noise model's S_n with ``"paper"``)."""
        params, Sigma = theta
        T = self.tmodel.apply(params, self.aux, self.Y)
        C = self.hyper.get("x_cov")
        if C is None:  # per-point covariances stay dense
            args = (self.X, T, _chol(Sigma), self.hyper["w"], self.x_weights, self.y_weights,
                    self.block)
            exact = None
            if self.estep_rank > 0:  # Nystrom while Sigma is large, else the exact pass
                def exact():
                    return estep_nystrom(*args, rank=self.estep_rank, bound=self.estep_bound)[0]
            if self.estep_mode == "local":
                st, _ = estep_local(*args, bound=self.estep_bound, fallback=exact)
            else:
                st = estep(*args) if exact is None else exact()
        else:
            # rows always (the transform step of "cpd", and P1 / PX for the result), the
            # per-point scatter too where the noise step comes first ("paper")
            st = estep_cov(self.X, T, Sigma, C, self.hyper["w"], self.x_weights,
                           self.y_weights, self.block, rows=True, cols=self.order != "cpd")
        E = st.nll + self.tmodel.penalty(params, self.aux, self.hyper)
        return T, st, E + landmark_energy(T, self.hyper.get("lm"))

    def noise_step(self, S, Np, warm):
        """Sigma's closed-form M-step from the scatter S: the warm-up model's while ``warm``."""
        Sigma = self.nmodel.update(S, Np, self.floor)
        if warm is None or self.warm_iters == 0:
            return Sigma
        return jnp.where(warm, self.warm_noise.update(S, Np, self.floor), Sigma)

    def noise_step_percov(self, Sigma, Sn, Pt1, C, Np, warm):
        """The noise M-step with per-point covariances C_n (``NoiseModel.update_percov``)."""
        new = self.nmodel.update_percov(Sigma, Sn, Pt1, C, Np, self.floor)
        if warm is None or self.warm_iters == 0:
            return new
        return jnp.where(warm, self.warm_noise.update_percov(Sigma, Sn, Pt1, C, Np, self.floor),
                         new)

    def m_step(self, theta, T, st, *, warm=None):
        """The M-steps of one iteration; ``warm`` (see :func:`warm_phase`) goes to the noise model."""
        params, Sigma = theta
        tm, nm, h = self.tmodel, self.nmodel, self.hyper
        if h.get("x_cov") is not None:
            return self._m_step_percov(theta, T, st, warm)
        if self.order == "cpd":
            params = tm.step(params, self.aux, self.Y, self.X, st, Sigma, nm, h, warm)
            T = tm.apply(params, self.aux, self.Y)
            Sigma = self.noise_step(scatter(self.X, T, st), st.Np, warm)
        else:  # "paper"
            Sigma = self.noise_step(scatter(self.X, T, st), st.Np, warm)
            params = tm.step(params, self.aux, self.Y, self.X, st, Sigma, nm, h, warm)
        return params, Sigma

    def _m_step_percov(self, theta, T, st, warm):
        """The ECM sweep with per-point covariances C_n: no statistic of the E-step serves both
        conditional steps any more (the transform step needs sum_n p_mn (Sigma + C_n)^-1, which
        depends on Sigma, the noise step the per-point scatter about T, which depends on the
        transform), so the second step's statistics come from a second pass over the M x N
        pairs: the same posteriors (at theta, this iteration's E-step), with the first step's
        result in the statistics.  Each step exactly minimises (transform) or decreases (noise,
        :meth:`~aniso_cpd_jax.noise.NoiseModel.update_percov`) the same surrogate, so E never
        increases.  With every C_n = 0 both steps equal the one-Sigma ones."""
        params, Sigma = theta
        tm, nm, h = self.tmodel, self.nmodel, self.hyper
        C = h["x_cov"]
        args = (self.X, T, Sigma, C, h["w"], self.x_weights, self.y_weights, self.block)
        if self.order == "cpd":
            params = tm.step(params, self.aux, self.Y, self.X, st, Sigma, nm, h, warm)
            Tn = tm.apply(params, self.aux, self.Y)
            sc = estep_cov(*args, rows=False, cols=True, T_stats=Tn)
            Sigma = self.noise_step_percov(Sigma, sc.Sn, sc.Pt1, C, sc.Np, warm)
        else:  # "paper": the noise first (from this E-step's scatter), then the transform
            Sigma_n = self.noise_step_percov(Sigma, st.Sn, st.Pt1, C, st.Np, warm)
            sr = estep_cov(*args, rows=True, cols=False, Sigma_rows=Sigma_n)
            params = tm.step(params, self.aux, self.Y, self.X, sr, Sigma_n, nm, h, warm)
            Sigma = Sigma_n
        return params, Sigma

    def fixed_point_map(self, theta, warm=None):
        """One EM iteration of the final model, or (``warm`` True, traced) of the warm-up's."""
        T, st, _ = self.e_step(theta)
        return self.m_step(theta, T, st, warm=warm)


def make_problem(X, Y, x_weights, y_weights, tmodel, nmodel: NoiseModel, hyper, *,
                 order: str = "cpd", block: int | None = None, callback=None,
                 estep_mode: str = "dense", estep_bound=None, warm_iters: int = 0,
                 warm_noise: NoiseModel | None = None, estep_rank=None,
                 warm_cap=None) -> EMProblem:
    """The problem of one registration.  ``estep_bound``: the local E-step's accepted error
    (None: its default); ``estep_rank``: the Nystrom E-step's landmarks (``EStep.nystrom``;
    None: see ``estep_local.resolve_nystrom``).  ``warm_iters`` > 0: a warm-up phase of
    at most that many iterations (each start may cap it lower) under ``warm_noise`` (default
    isotropic); ``warm_cap`` (traced int, with ``warm_iters`` > 0): a cap on every start's
    warm-up, 0 skips it."""
    aux = tmodel.prepare(Y, y_weights, hyper)
    mode = resolve_estep(estep_mode, Y.shape[0], X.shape[0], X.shape[1])
    s2 = initial_sigma2(X, Y, x_weights, y_weights)
    floor = s2 * relative_floor(X.dtype)
    return EMProblem(X=X, Y=Y, x_weights=x_weights, y_weights=y_weights, hyper=hyper, aux=aux,
                     floor=floor, sigma2_init=s2, tmodel=tmodel, nmodel=nmodel, order=order,
                     block=block, callback=callback,
                     estep_mode=mode,
                     estep_rank=resolve_nystrom(estep_rank, mode, Y.shape[0], X.shape[0]),
                     estep_bound=LOCAL_BOUND if estep_bound is None else float(estep_bound),
                     warm_iters=int(warm_iters),
                     warm_noise=(Isotropic() if warm_noise is None else warm_noise)
                     if warm_iters > 0 else None,
                     warm_cap=None if warm_cap is None or warm_iters == 0 else
                     jnp.asarray(warm_cap, jnp.int32))


def run_em(X, Y, x_weights, y_weights, tmodel, nmodel: NoiseModel, hyper, *, max_iter: int,
           order: str = "cpd", block: int | None = None, warm_iters: int = 0) -> EMOutput:
    """Run EM to convergence (or ``max_iter``).  Pure and jittable; options are static.

    ``hyper`` is a dict of traced scalars: beta, lam, w, tol.  ``warm_iters``: an isotropic
    warm-up of at most that many iterations (see :func:`make_problem`).
    """
    prob = make_problem(X, Y, x_weights, y_weights, tmodel, nmodel, hyper, order=order,
                        block=block, warm_iters=warm_iters)
    return run_problem(prob, max_iter=max_iter)


def init_state(prob: EMProblem, theta0, max_iter: int, warm_limit=None, *,
               final: bool = False) -> EMState:
    """The loop's initial state.  Every carry is built from the data (no bare constants): safe
    under vmap and sharding.

    ``final``: also carry the E-step's outputs (T, statistics, E) for :func:`run_problem`'s last
    pass (placeholders of the right shapes until then), and for a warm-up snapshot.

    ``warm_limit`` (int, may be traced): cap on the warm-up phase of a problem with
    ``warm_iters > 0``; None takes ``warm_iters``; 0 means no warm-up at all (a cold start).
    """
    params0, Sigma0 = theta0
    zero = jnp.zeros((), prob.X.dtype) * lax.stop_gradient(prob.sigma2_init)
    has_warm = prob.warm_iters > 0
    if has_warm:
        limit = prob.warm_iters if warm_limit is None else warm_limit
        limit = jnp.zeros((), jnp.int32) + jnp.asarray(limit, jnp.int32)
        if prob.warm_cap is not None:
            limit = jnp.minimum(limit, prob.warm_cap)
    fin = None
    if final:  # shapes only (no E-step enters the program here)
        fin = jax.tree_util.tree_map(lambda a: _placeholder(a, zero),
                                     jax.eval_shape(prob.e_step, theta0))
    return EMState(
        params=params0,
        Sigma=Sigma0,
        E_prev=zero + jnp.inf,
        it=jnp.zeros((), jnp.int32),
        converged=zero > 1.0,
        bad=zero > 1.0,
        history=jnp.zeros((max_iter,), zero.dtype) + zero + jnp.nan,
        # a warm-up starts in its warm phase (a data-built True) unless its limit is 0;
        # no warm-up: no carry at all
        warm=((zero < 1.0) & (limit > 0)) if has_warm else None,
        warm_limit=limit if has_warm else None,
        snap=Snapshot(params=params0, Sigma=Sigma0, E=zero + jnp.inf, it=jnp.zeros((), jnp.int32),
                      ok=zero > 1.0, T=None if fin is None else fin[0],
                      stats=None if fin is None else fin[1]) if has_warm else None,
        rise=zero,
        fin=fin,
        done=None if fin is None else zero > 1.0,
    )


def _placeholder(a, zero):
    """Zeros of ``a``'s shape and dtype, built from the data scalar ``zero``."""
    z = jnp.zeros(a.shape, a.dtype)
    return z + zero.astype(a.dtype) if jnp.issubdtype(a.dtype, jnp.inexact) else z


def em_step(prob: EMProblem, s: EMState) -> EMState:
    """One EM iteration on the loop state; a no-op once the state has converged or gone bad.

    The loop body of the scan form (the unrolled gradient mode, where the freeze makes the
    trailing steps no-ops); :func:`run_problem`'s while loop runs the same :func:`em_update`
    after the same E-step.
    """
    T, st, E = prob.e_step((s.params, s.Sigma))
    if prob.callback is not None:
        report(prob, s, E, ~s.converged & ~s.bad)
    return em_update(prob, s, T, st, E)


def em_update(prob: EMProblem, s: EMState, T, st, E) -> EMState:
    """The rest of an EM iteration, given its E-step at the state's parameters (T, statistics,
    objective): warm-up phase, M-steps, the finiteness guard, convergence and the history."""
    warm, conv = warm_phase(prob, s, E)
    params, Sigma = prob.m_step((s.params, s.Sigma), T, st, warm=warm)
    ok = jnp.isfinite(E) & _all_finite((params, Sigma))
    active = ~s.converged & ~s.bad
    upd = active & ok
    keep = lambda new, old: jnp.where(upd, new, old)  # noqa: E731
    hist = jnp.where(active, jnp.where(ok, E, jnp.nan), s.history[s.it])
    # an accepted iteration whose objective rose above the previous one's (never in exact EM)
    up = lax.stop_gradient(jnp.where(upd & jnp.isfinite(s.E_prev), E - s.E_prev, 0.0))
    rise = None if s.rise is None else jnp.maximum(s.rise, up)
    snap = s.snap
    if warm is not None:
        # the warm-up phase converged at this iteration (it ended before its cap): the state
        # entering it is the warm model's fixed point, E its objective (and T, st its E-step)
        take = upd & s.warm & ~warm & (s.it < s.warm_limit)
        pick = lambda new, old: jnp.where(take, new, old)  # noqa: E731

        def picks(new, old):
            return None if old is None else jax.tree_util.tree_map(pick, new, old)

        snap = Snapshot(params=jax.tree_util.tree_map(pick, s.params, snap.params),
                        Sigma=pick(s.Sigma, snap.Sigma), E=pick(E, snap.E),
                        it=pick(s.it, snap.it), ok=snap.ok | take,
                        T=picks(T, snap.T), stats=picks(st, snap.stats))
    return EMState(
        params=jax.tree_util.tree_map(keep, params, s.params),
        Sigma=keep(Sigma, s.Sigma),
        E_prev=keep(E, s.E_prev),
        it=s.it + upd.astype(s.it.dtype),
        converged=s.converged | (upd & conv),
        bad=s.bad | (active & ~ok),
        history=s.history.at[s.it].set(lax.stop_gradient(hist)),
        warm=None if warm is None else keep(warm, s.warm),
        warm_limit=s.warm_limit,
        snap=snap,
        rise=rise,
        fin=s.fin,
        done=s.done,
    )


def report(prob: EMProblem, s: EMState, E, active):
    """Call the progress hook (on the host, ``jax.debug.callback``) with the iteration number,
    the objective E at its start and the noise standard deviations (ascending, X's frame);
    iterations of a frozen (converged) state are not reported."""
    sg = lax.stop_gradient
    std = jnp.sqrt(jnp.maximum(jnp.linalg.eigvalsh(sg(s.Sigma)), 0.0))
    std = std * sg(prob.hyper.get("x_scale", 1.0))
    fn = prob.callback

    def host(it, E, std, active):
        if bool(active):
            fn(int(it), float(E), np.asarray(std))

    jax.debug.callback(host, s.it, sg(E), std, active)


def loop_status(bad, converged):
    """The status code of a loop that stopped with these flags."""
    return jnp.where(bad, STATUS_NONFINITE, jnp.where(converged, STATUS_OK, STATUS_MAX_ITER))


def run_problem(prob: EMProblem, *, max_iter: int, theta0=None, warm_limit=None) -> EMOutput:
    """The EM loop on a prepared problem: ``lax.while_loop`` over E-step + :func:`em_update`.

    The loop makes one pass more than it iterates: once the state has converged, gone bad or
    run ``max_iter`` iterations, the next pass's E-step (at the parameters being returned) is
    kept as the result's statistics and objective, and ends the loop.  The program so holds a
    single E-step, compiled once; a separate final E-step would compile a second copy.
    """
    theta0 = prob.theta0() if theta0 is None else theta0
    s = run_loop(prob, init_state(prob, theta0, max_iter, warm_limit, final=True), max_iter)
    return loop_output(prob, s)


def run_loop(prob: EMProblem, s: EMState, max_iter: int, stop_at=None) -> EMState:
    """Advance a loop state (from ``init_state(..., final=True)``) until it is done, or, with
    ``stop_at`` (int, may be traced), until it has run ``stop_at`` iterations: then it can be
    resumed by another call, and the iterations are the same as in one call.  (This is how
    ``register(callback=...)`` reports progress between compiled chunks of iterations.)"""

    def stopped(s):
        return (s.it >= max_iter) | s.converged | s.bad

    def cond(s):
        go = ~s.done
        return go if stop_at is None else go & ((s.it < stop_at) | stopped(s))

    def body(s: EMState) -> EMState:
        T, st, E = prob.e_step((s.params, s.Sigma))
        stop = stopped(s)
        if prob.callback is not None:
            report(prob, s, E, ~stop)
        # the last pass keeps its E-step and skips the M-steps
        return lax.cond(stop, lambda: s._replace(fin=(T, st, E), done=s.done | stop),
                        lambda: em_update(prob, s, T, st, E))

    return lax.while_loop(cond, body, s)


def loop_output(prob: EMProblem, s: EMState) -> EMOutput:
    """The EMOutput of a finished loop state (or of stacked ones)."""
    T, st, E = s.fin
    return EMOutput(params=s.params, aux=prob.aux, Sigma=s.Sigma, T=T, stats=st, objective=E,
                    history=s.history, n_iter=s.it, converged=s.converged,
                    status=loop_status(s.bad, s.converged), sigma2_init=prob.sigma2_init,
                    snap=s.snap, rise=s.rise)


class StartsInfo(NamedTuple):
    """What a multi-start run reports besides the chosen start's output."""

    objectives: jax.Array  # (S,) final objective E of every start (inf where a start failed)
    n_iters: jax.Array  # (S,) iterations each start ran
    index: jax.Array  # int: the start whose run gave the result
    fallback: jax.Array  # bool: the result is that start's converged warm-up (isotropic) state
    fallback_objective: jax.Array  # E of the best converged warm-up state (inf: none)


SELECTIONS = ("bic", "objective")


def select_start(objectives, tol, level=None):
    """Index of the chosen candidate: the first whose score is within the tie margin of the
    lowest finite one; 0 when none is finite.

    Margin: max(tol |E_min|, 1000 eps |E_min|, level), ``level`` the runs' largest rounding
    level (see :class:`EMState`; None: 0).  Objective differences below the stopping tolerance
    or the arithmetic's own noise carry no information (two starts that reach the same optimum
    differ there by rounding and by where each loop stopped), so the earlier candidate wins such
    ties, which keeps the choice stable under rounding changes (dtype, blocking, batching,
    devices).
    """
    obj = lax.stop_gradient(objectives)
    ok = jnp.isfinite(obj)
    obj = jnp.where(ok, obj, jnp.inf)
    best = jnp.min(obj)
    eps = jnp.finfo(obj.dtype).eps
    margin = jnp.maximum(lax.stop_gradient(tol), 1000 * eps) * jnp.abs(best)
    if level is not None:
        lv = lax.stop_gradient(jnp.max(jnp.where(jnp.isfinite(level), level, 0.0)))
        margin = jnp.maximum(margin, jnp.where(tol > 0, lv, 0.0))
    win = ok & (obj <= best + margin)
    return jnp.where(jnp.any(win), jnp.argmax(win), 0).astype(jnp.int32)


def bic_penalty(prob: EMProblem):
    """(k / 2) log N: the Bayesian information criterion's price of the final noise model's
    k extra covariance parameters over the isotropic sigma^2 I (k = d(d+1)/2 - 1 for a full
    Sigma, d - 1 for a diagonal one), N the (weighted) number of observed points."""
    d = prob.X.shape[1]
    k = prob.nmodel.n_params(d) - 1
    n = lax.stop_gradient(jnp.sum(prob.x_weights))
    return 0.5 * k * jnp.log(jnp.maximum(n, 1.0))


def candidates(prob: EMProblem, objectives, snaps, select: str, level=None):
    """Scores of the 2S candidates (every start's final state, then every start's converged
    warm-up state) and the chosen index.  ``"objective"``: the lowest E among the final states.
    ``"bic"``: the final states pay ``bic_penalty`` against the warm-up (isotropic) states, so
    an isotropic fit wins when the anisotropic one does not improve E by more than that.
    A staged transform's warm-up state (e.g. a similarity without its deformation) is not a fit
    of the same model and is never a candidate."""
    if snaps is None or select == "objective" or prob.tmodel.staged:
        return select_start(objectives, prob.hyper["tol"], level)
    snap_E = jnp.where(snaps.ok, snaps.E, jnp.inf)
    scores = jnp.concatenate([objectives + bic_penalty(prob), snap_E])
    return select_start(scores, prob.hyper["tol"], level)


class StartPlan(NamedTuple):
    """The starts of a run, resolved (static, hashable): one entry per start in each tuple.

    ``warm_limits``: the warm-up's cap of each start (0 = a cold start: the noise model from
    the first iteration; k > 0 = the isotropic warm-up phase of at most k iterations, see
    :func:`warm_phase`).  ``inits``: which of :meth:`TransformModel.init_candidates` each start
    begins from (0 = the transform's own initial state).  ``strategy``: ``"map"`` or
    ``"vmap"``; ``select``: see :func:`candidates`.  Built by
    :meth:`aniso_cpd_jax.options.Starts.plan`."""

    names: tuple = ("cold",)
    warm_limits: tuple = (0,)
    inits: tuple = (0,)
    strategy: str = "map"
    select: str = "bic"
    #: the kind of the candidates ``inits`` index (``Starts.init``)
    init: str = "identity"
    #: the candidates' starting Sigma as a fraction of theta0's (the start at index 0 keeps
    #: theta0's): ``Starts(init="partial")``'s placements start local
    init_sigma: float = 1.0

    @property
    def warm_iters(self) -> int:
        """The longest warm-up of any start (0: no start has one)."""
        return max(self.warm_limits)


#: one cold start (the plain engine)
ONE_START = StartPlan()


def initial_states(prob: EMProblem, theta0, plan: StartPlan):
    """``start_theta(init)`` for the plan's initial-state indices: theta0 itself when every
    start begins there, else a gather from the stacked candidates of the transform model
    (``plan.init`` their kind), each candidate from ``plan.init_sigma`` of theta0's Sigma
    (the spread over all pairs of points, at which a ``"partial"`` placement would be lost at
    once)."""
    if max(plan.inits) == 0:
        return lambda i: theta0
    params0, Sigma0 = theta0
    cands = prob.tmodel.init_candidates(params0, prob.X, prob.Y, prob.x_weights, prob.y_weights,
                                        kind=plan.init)
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *cands)
    if plan.init_sigma == 1.0:
        return lambda i: (take_start(stacked, i), Sigma0)
    return lambda i: (take_start(stacked, i),
                      Sigma0 * jnp.where(i == 0, 1.0, plan.init_sigma).astype(Sigma0.dtype))


def map_starts(fn, plan: StartPlan):
    """``fn(limit, init)`` for every start of ``plan`` (its warm-up limit and initial-state
    index), stacked: ``lax.map`` (one start after the other, each loop stopping at its own
    convergence) or ``vmap`` (one loop for all starts).  A single start calls ``fn`` directly
    with its static values."""
    Ls, Is = plan.warm_limits, plan.inits
    if len(Ls) == 1:
        return jax.tree_util.tree_map(lambda a: a[None], fn(Ls[0], Is[0]))
    args = (jnp.asarray(Ls, jnp.int32), jnp.asarray(Is, jnp.int32))
    if plan.strategy == "vmap":
        return jax.vmap(fn)(*args)
    return lax.map(lambda a: fn(*a), args)


def take_start(stacked, index):
    """Start ``index`` of a stacked pytree (a gather: its gradient reaches that start only)."""
    return jax.tree_util.tree_map(lambda a: a[index], stacked)


class Chosen(NamedTuple):
    """The chosen candidate of a multi-start run: the iterate and its loop diagnostics."""

    params: Any
    Sigma: jax.Array
    history: jax.Array
    n_iter: jax.Array
    converged: jax.Array
    status: jax.Array
    # the E-step at (params, Sigma): moved points, statistics and objective (while-loop engine;
    # None from the scan form, whose caller computes them)
    T: Any = None
    stats: Any = None
    objective: Any = None


def choose(prob: EMProblem, runs: Chosen, objectives, snaps, select: str, level=None):
    """Pick the candidate among stacked runs (leading axis: the S starts) and their warm-up
    snapshots (see :func:`candidates`).  A snapshot candidate carries its own iteration count
    and the history up to it.  Returns (Chosen, StartsInfo).  Used by the while-loop engine
    (:func:`run_starts`) and by the unrolled gradient mode alike."""
    S = objectives.shape[0]
    k = candidates(prob, objectives, snaps, select, level)
    j = (k % S).astype(jnp.int32)
    best = take_start(runs, j)
    fb = k >= S
    if snaps is not None:
        sn = take_start(snaps, j)
        pick = lambda a, b: jnp.where(fb, a, b)  # noqa: E731
        picks = lambda a, b: None if b is None else \
            jax.tree_util.tree_map(pick, a, b)  # noqa: E731
        best = Chosen(params=jax.tree_util.tree_map(pick, sn.params, best.params),
                      Sigma=pick(sn.Sigma, best.Sigma),
                      history=pick(truncate_history(best.history, sn.it), best.history),
                      n_iter=pick(sn.it, best.n_iter), converged=fb | best.converged,
                      status=pick(STATUS_OK, best.status),
                      T=picks(sn.T, best.T), stats=picks(sn.stats, best.stats),
                      objective=picks(sn.E, best.objective))
        fb_obj = jnp.min(jnp.where(snaps.ok, snaps.E, jnp.inf))
    else:
        fb_obj = jnp.zeros((), objectives.dtype) + jnp.inf
    sg = lax.stop_gradient
    info = StartsInfo(objectives=sg(objectives), n_iters=runs.n_iter, index=j, fallback=fb,
                      fallback_objective=sg(fb_obj))
    return best, info


def truncate_history(history, n):
    return jnp.where(jnp.arange(history.shape[0]) < n, history, jnp.nan)


def run_starts(prob: EMProblem, *, max_iter: int, plan: StartPlan = ONE_START,
               theta0=None) -> tuple[Chosen, StartsInfo]:
    """Run EM once per start of ``plan`` and return the best candidate.

    Every start begins at theta0 (or its own initial state, ``plan.inits``) and shares the prepared problem
    (kernel factorisation included); only the schedule of the noise update differs, and all
    starts optimise the same objective E, so their final E values are comparable.

    Candidates: every start's final state and, for a start whose warm-up converged, the state
    where it did (a fixed point of EM with isotropic noise, i.e. CPD's solution).
    ``plan.select``: see :func:`candidates`.  Returns the chosen iterate, its E-step outputs (moved points,
    statistics, objective: from the loop's own E-step) and diagnostics (:class:`Chosen`).
    """
    theta0 = prob.theta0() if theta0 is None else theta0
    start_theta = initial_states(prob, theta0, plan)
    outs = map_starts(lambda L, i: run_problem(prob, max_iter=max_iter, theta0=start_theta(i),
                                               warm_limit=L), plan)
    return choose_output(prob, outs, plan.select)


def choose_output(prob: EMProblem, outs: EMOutput, select: str):
    """:func:`choose` on the stacked EMOutputs of the starts."""
    runs = Chosen(params=outs.params, Sigma=outs.Sigma, history=outs.history,
                  n_iter=outs.n_iter, converged=outs.converged, status=outs.status,
                  T=outs.T, stats=outs.stats, objective=outs.objective)
    return choose(prob, runs, outs.objective, outs.snap, select, outs.rise)


def chosen_output(prob: EMProblem, best: Chosen) -> EMOutput:
    """The EMOutput of a chosen candidate that carries its E-step (while-loop engine)."""
    return EMOutput(params=best.params, aux=prob.aux, Sigma=best.Sigma, T=best.T,
                    stats=best.stats, objective=best.objective, history=best.history,
                    n_iter=best.n_iter, converged=best.converged, status=best.status,
                    sigma2_init=prob.sigma2_init)
