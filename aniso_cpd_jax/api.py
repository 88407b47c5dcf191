"""Public API: ``register`` and its result type; input validation and normalisation."""

from __future__ import annotations

import numbers
import os
import time
import warnings
from dataclasses import dataclass, replace
from functools import partial
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import em
from .diff import as_grad_mode, solve_problem
from .em import StartPlan
from .estep_local import resolve_estep, resolve_nystrom
from .geodesic import GeodesicKernel
from .landmarks import check_landmarks, make_landmarks, n_landmark_points
from .noise import NOISE_MODELS
from .options import INITS as OPT_INITS
from .options import SELECTIONS as OPT_SELECTIONS
from .options import (
    START_NAMES,
    STRATEGIES,
    Downsample,
    EStep,
    Landmarks,
    Starts,
    _plan,
    as_downsample,
    as_estep,
    as_starts,
    resolve_coarse,
)
from .result import Frame, RegistrationResult, unpad_result
from .transforms import TRANSFORM_MODELS, TransformModel, TransformSpec, make_transform, transform_class
from .transforms.geodesic import GeodesicNonrigid, GeodesicRigidNonrigid

__all__ = ["register", "RegistrationResult", "bucket_size", "TRANSFORMS", "NOISES", "ORDERS", "STARTS",
           "STARTS_STRATEGIES", "SELECTIONS"]

TRANSFORMS = tuple(TRANSFORM_MODELS)
#: transforms with a Gaussian-kernel displacement field (low_rank applies, the kernel costs M^2)
KERNEL_TRANSFORMS = tuple(n for n, c in TRANSFORM_MODELS.items() if c.kernel)
NOISES = tuple(NOISE_MODELS)
ORDERS = ("cpd", "paper")
#: the choices of :class:`~aniso_cpd_jax.options.Starts` (names, strategy, select, init)
STARTS, STARTS_STRATEGIES, SELECTIONS, INITS = START_NAMES, STRATEGIES, OPT_SELECTIONS, OPT_INITS


# --------------------------------------------------------------------------------------------
# validation (Python boundary; skipped for values that are tracers so vmap/jit still work)
# --------------------------------------------------------------------------------------------

def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_points(name: str, A) -> jax.Array:
    if isinstance(A, (list, tuple)):
        A = np.asarray(A)
    if not hasattr(A, "shape") or not hasattr(A, "ndim"):
        raise ValueError(f"{name}: expected an array of shape (n_points, d), got {type(A).__name__}")
    if A.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D array of shape (n_points, d), got shape {A.shape}")
    if A.shape[0] == 0:
        raise ValueError(f"{name}: the point set is empty (shape {A.shape})")
    if A.shape[1] == 0:
        raise ValueError(f"{name}: points have dimension 0 (shape {A.shape})")
    if _is_concrete(A):
        a = np.asarray(A)
        if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
            raise ValueError(f"{name}: expected a numeric array, got dtype {a.dtype}")
        if np.issubdtype(a.dtype, np.complexfloating):
            raise ValueError(f"{name}: complex points are not supported")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: contains NaN or inf")
    return A


def _check_scalar(name, v, *, lo=None, lo_open=True, hi=None, hi_open=True):
    if _is_concrete(v):
        a = np.asarray(v)
        if a.ndim != 0:
            raise ValueError(f"{name}: expected a scalar, got shape {a.shape}")
        if not np.isfinite(a):
            raise ValueError(f"{name}: must be finite, got {v}")
        f = float(a)
        if lo is not None and (f <= lo if lo_open else f < lo):
            raise ValueError(f"{name}: must be {'>' if lo_open else '>='} {lo}, got {v}")
        if hi is not None and (f >= hi if hi_open else f > hi):
            raise ValueError(f"{name}: must be {'<' if hi_open else '<='} {hi}, got {v}")
    elif jnp.ndim(v) != 0:
        raise ValueError(f"{name}: expected a scalar, got shape {jnp.shape(v)}")


def _check_options(transform, noise, max_iter, low_rank, order):
    tcls = transform_class(transform)
    if noise not in NOISES:
        raise ValueError(f"noise: must be one of {NOISES}, got {noise!r}")
    if order not in ORDERS:
        raise ValueError(f"order: must be one of {ORDERS}, got {order!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, numbers.Integral) or max_iter < 1:
        raise ValueError(f"max_iter: must be a positive integer, got {max_iter!r}")
    if low_rank is not None:
        if isinstance(low_rank, bool) or not isinstance(low_rank, numbers.Integral) or low_rank < 1:
            raise ValueError(f"low_rank: must be None or a positive integer, got {low_rank!r}")
        if not tcls.kernel:
            raise ValueError(f"low_rank: only applies to transform in {KERNEL_TRANSFORMS}")


def default_starts(transform: str, noise: str) -> tuple:
    """The starts ``register`` runs when ``starts=None``: the transform model's own choice
    (:meth:`aniso_cpd_jax.transforms.TransformModel.default_starts`)."""
    return transform_class(transform).default_starts(noise)


def memory_budget() -> int:
    """Bytes one registration may plan for: 3/4 of the default device's memory (its reported
    limit on accelerators, the machine's physical memory on CPU); the environment variable
    ``ACPD_MEMORY_BUDGET_GB`` overrides it."""
    env = os.environ.get("ACPD_MEMORY_BUDGET_GB")
    if env:
        return int(float(env) * 2**30)
    total = None
    try:
        stats = jax.devices()[0].memory_stats() or {}
        total = stats.get("bytes_limit")
    except Exception:  # noqa: BLE001 - not every backend reports memory statistics
        total = None
    if not total:
        try:
            total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            total = 16 * 2**30
    return int(total) * 3 // 4


def exact_kernel_bytes(M: int, itemsize: int) -> int:
    """Memory of the exact kernel: the M x M matrix G plus 10 % for the solve's work space
    (the figure at M = 30 000 is in the user guide's page on large point sets)."""
    return int(1.1 * M * M * itemsize)


def _check_memory(transform, low_rank, M, dtype, percov_d=None):
    """``percov_d``: d when per-point covariances are given: the exact kernel's M-step then
    compiles a dense fallback for its M d x M d system (the matrix, its factor and the product
    that builds it, 3 (M d)^2 numbers), used when the kernel's factor does not resolve G."""
    if not transform_class(transform).kernel or low_rank is not None:
        return
    isz = jnp.dtype(dtype).itemsize
    need = exact_kernel_bytes(M, isz)
    if percov_d is not None:
        need += 3 * (M * percov_d) ** 2 * isz
    budget = memory_budget()
    if need > budget:
        with_cov = "" if percov_d is None else " with per-point covariances (x_cov)"
        raise ValueError(
            f"low_rank: the exact kernel (low_rank=None){with_cov} for M = {M} model points needs about "
            f"{need / 2**30:.1f} GiB, more than the {budget / 2**30:.1f} GiB budget (3/4 of "
            f"this device's memory; ACPD_MEMORY_BUDGET_GB overrides it); pass low_rank=K "
            f"(K = 100-300 keeps O(M K) memory) or register a subsample of the points")


def _scale_option(transform, scale):
    if not isinstance(scale, (bool, np.bool_)):
        raise ValueError(f"scale: must be True or False, got {scale!r}")
    if not scale and not transform_class(transform).scale_option:
        with_scale = tuple(n for n, c in TRANSFORM_MODELS.items() if c.scale_option)
        raise ValueError(f"scale: scale=False only applies to transform in {with_scale}")
    return bool(scale)


# --------------------------------------------------------------------------------------------
# the jitted core
# --------------------------------------------------------------------------------------------

def _mean_scale(A, wts):
    """Weighted mean and RMS distance from it (1 for a single repeated point: nothing to scale)."""
    n = jnp.sum(wts)
    mu = jnp.sum(A * wts[:, None], axis=0) / n
    Ac = A - mu
    scale = jnp.sqrt(jnp.sum(wts * jnp.sum(Ac * Ac, axis=1)) / n)
    return mu, jnp.where(scale > 0, scale, 1.0)


def _normalize_frame(X, Y, x_weights, y_weights, normalize: bool) -> Frame:
    d = X.shape[1]
    if not normalize:
        z = jnp.zeros((d,), X.dtype)
        one = jnp.ones((), X.dtype)
        return Frame(x_mean=z, x_scale=one, y_mean=z, y_scale=one)
    xm, xs = _mean_scale(X, x_weights)
    ym, ys = _mean_scale(Y, y_weights)
    return Frame(x_mean=xm, x_scale=xs, y_mean=ym, y_scale=ys)


def subsample_indices(key, weights, K: int, keep=None):
    """K distinct indices drawn uniformly among the points of positive weight (Gumbel top-K:
    O(n log K), static shape, jittable and vmappable).  Points of weight 0 come last, so with
    fewer than K real points the padding is picked and keeps its weight 0.  ``keep``: optional
    (n,) bool of points that are always kept (landmarks); the rest are drawn uniformly.  The
    draw is made in float32 whatever the points' type, so float32 and float64 inputs keep the
    same points."""
    g = jax.random.gumbel(key, weights.shape, jnp.float32)
    score = jnp.where(weights > 0, g, -jnp.inf)
    if keep is not None:
        score = jnp.where(keep, jnp.inf, score)
    _, idx = jax.lax.top_k(jax.lax.stop_gradient(score), K)
    return jnp.sort(idx)


@dataclass(frozen=True)
class Config:
    """Every static option of one registration, checked and resolved (the one static argument
    of the compiled programs; :func:`register` builds it, ``register_batch`` passes it on)."""

    transform: str | TransformModel
    noise: str
    max_iter: int
    normalize: bool
    low_rank: int | None
    order: str
    grad_mode: Any
    scale: bool
    plan: StartPlan
    downsample: Downsample | None
    estep: EStep
    callback: Any = None
    # the downsample is a coarse start (Starts.coarse): its refine stage is the run's one
    # full-resolution start, with the isotropic warm-up when the coarse choice was its fallback
    coarse: bool = False

    @property
    def refine(self) -> int:
        return 0 if self.downsample is None else self.downsample.refine


def _setup(X, Y, x_weights, y_weights, beta, lam, w, tol, landmarks=None, landmark_alpha=None,
           x_cov=None, tdata=None, *, config: Config):
    """Everything before the EM loop: normalisation, landmarks, per-point covariances, the
    downsampling, the models and the hyper-parameters.  Returns a dict (a pytree)."""
    cf = config
    frame = _normalize_frame(X, Y, x_weights, y_weights, cf.normalize)
    Xn = (X - frame.x_mean) / frame.x_scale
    Yn = (Y - frame.y_mean) / frame.y_scale
    full = (Xn, Yn, x_weights, y_weights)  # the full-resolution sets (refine's stage)
    # RMS radius of X over Y's (normalised frame): rigid+nonrigid's scale, from all points (the
    # same value in both stages of refine, so its first full-resolution step does not move s)
    rms_ratio = _mean_scale(Xn, x_weights)[1] / _mean_scale(Yn, y_weights)[1]
    Yn_all = Yn
    y_index = x_index = None
    lm = None
    if landmarks is not None:  # (y index, x index, confidence): targets from the full X
        lm_y, lm_x, lm_c = landmarks
        # alpha is a variance in X's units: alpha / x_scale^2 in the normalised frame
        lm = make_landmarks(lm_y, lm_x, lm_c, Xn, landmark_alpha / frame.x_scale**2,
                            Y.shape[0])
    Cn = None if x_cov is None else x_cov / frame.x_scale**2  # a covariance in X's units
    lm_full, Cn_full = lm, Cn
    tmodel = make_transform(cf.transform, low_rank=cf.low_rank, scale=cf.scale)
    ds = cf.downsample
    downsample = None if ds is None else ds.size
    if ds is not None:  # register K kept points of each set, then map all of Y
        kx, ky = jax.random.split(jax.random.PRNGKey(ds.seed))
        if X.shape[0] > downsample:
            x_index = subsample_indices(kx, x_weights, downsample)
            Xn, x_weights = Xn[x_index], x_weights[x_index]
            Cn = None if Cn is None else Cn[x_index]
        if Y.shape[0] > downsample:
            # the model points of (weighted) landmark pairs are always kept
            keep = None if lm is None else \
                jnp.zeros((Y.shape[0],), bool).at[lm.idx].max(lm.w > 0)
            y_index = subsample_indices(ky, y_weights, downsample, keep)
            Yn, y_weights = Yn[y_index], y_weights[y_index]
            if lm is not None:  # their positions among the kept points; a pair whose point
                # could not be kept (more landmark points than K, possible only under jit,
                # where the boundary check cannot count them) is dropped
                pos = jnp.clip(jnp.searchsorted(y_index, lm.idx), 0, downsample - 1)
                lm = lm._replace(idx=pos.astype(lm.idx.dtype),
                                 w=jnp.where(y_index[pos] == lm.idx, lm.w, 0.0))
            # a model's arrays tied to the model points (a geodesic kernel's mesh), for the kept
            tdata = tmodel.keep_points(tdata, Yn_all, full[3], y_index)
    nmodel = NOISE_MODELS[cf.noise]
    hyper = {"beta": beta, "lam": lam, "w": w, "tol": tol,
             "rms_ratio": rms_ratio,
             "scale_ratio": frame.y_scale / frame.x_scale,  # s of a scale-free rigid motion
             "x_scale": frame.x_scale}  # for the progress hook's noise std in X's frame
    if lm is not None:
        hyper["lm"] = lm
    if Cn is not None:
        hyper["x_cov"] = Cn
    if tdata is not None:  # a TransformSpec's arrays (register(transform=spec))
        hyper["transform_data"] = tdata
        hyper["y_scale"] = frame.y_scale
        hyper["x_mean"], hyper["y_mean"] = frame.x_mean, frame.y_mean  # a known pose's frame
    return dict(frame=frame, full=full, Yn_all=Yn_all, Xn=Xn, Yn=Yn, x_weights=x_weights,
                y_weights=y_weights, lm_full=lm_full, Cn_full=Cn_full, y_index=y_index,
                x_index=x_index, tmodel=tmodel, nmodel=nmodel, hyper=hyper)


def _problem(su, config: Config):
    """The EM problem of the (kept) sets of a ``_setup``."""
    cf = config
    return em.make_problem(su["Xn"], su["Yn"], su["x_weights"], su["y_weights"], su["tmodel"],
                           su["nmodel"], su["hyper"], order=cf.order, block=cf.estep.block,
                           callback=cf.callback, estep_mode=cf.estep.kind,
                           estep_bound=cf.estep.bound, warm_iters=cf.plan.warm_iters,
                           estep_rank=cf.estep.nystrom)


def _conclude(su, out, sinfo, config: Config, fine=None):
    """Everything after the EM loop: refine's full-resolution stage (or ``fine``, its
    (EMOutput, StartsInfo) when already run), the fitted transform and the result in X's
    frame."""
    frame, tmodel, hyper = su["frame"], su["tmodel"], su["hyper"]
    y_index, x_index, Yn_all = su["y_index"], su["x_index"], su["Yn_all"]
    Yn = su["Yn"]
    coarse = None
    if _refines(su, config):
        coarse, Yn = out, su["full"][1]
        out, finfo = _refine_stage(out, su, config, sinfo.fallback) if fine is None else fine
        if config.coarse:  # the result's fallback is the full-resolution stage's
            sinfo = sinfo._replace(fallback=finfo.fallback,
                                   fallback_objective=finfo.fallback_objective)
        y_index_fit = None
    else:
        y_index_fit = y_index
    fitted = tmodel.export(out.params, out.aux, Yn, hyper)
    T_all = out.T
    if y_index_fit is not None:  # the kept points' fit carried to every model point
        fitted, T_all = tmodel.carry(fitted, Yn_all, y_index_fit, hyper)
    return RegistrationResult(
        moved=T_all * frame.x_scale + frame.x_mean,
        cov=out.Sigma * frame.x_scale**2,
        n_iter=out.n_iter,
        converged=out.converged,
        objective=out.objective,
        history=out.history,
        status=out.status,
        P1=out.stats.P1,
        Pt1=out.stats.Pt1,
        PX=out.stats.PX,
        params=out.params,
        fitted=fitted,
        frame=frame,
        start=sinfo.index,
        start_objectives=sinfo.objectives,
        start_iters=sinfo.n_iters,
        isotropic_fallback=sinfo.fallback,
        fallback_objective=sinfo.fallback_objective,
        y_index=y_index,
        x_index=x_index,
        coarse_n_iter=None if coarse is None else coarse.n_iter,
        coarse_objective=None if coarse is None else coarse.objective,
        tmodel=tmodel,
        starts=config.plan.names,
        noise=config.noise,
    )


@partial(jax.jit, static_argnames=("config",))
def _register_impl(X, Y, x_weights, y_weights, beta, lam, w, tol, landmarks=None,
                   landmark_alpha=None, x_cov=None, tdata=None, *, config: Config):
    """The whole registration as one program (``config`` static, see :func:`register`)."""
    su = _setup(X, Y, x_weights, y_weights, beta, lam, w, tol, landmarks, landmark_alpha, x_cov,
                tdata, config=config)
    out, sinfo = solve_problem(_problem(su, config), max_iter=config.max_iter,
                               grad_mode=config.grad_mode, plan=config.plan)
    return _conclude(su, out, sinfo, config)


# --- register(callback=...): progress between compiled chunks of iterations ------------------
# A host callback inside a program keeps JAX's persistent compilation cache from storing it, so
# every process would compile again.  With a callback and concrete inputs, register runs three
# callback-free programs instead -- prepare (everything before the loop, and every start's
# initial loop state), advance (a loop state by at most k iterations; k is traced, so one
# program serves every chunk) and conclude (the choice among the starts and everything after
# the loop) -- and calls the callback on the host between chunks.  The iterations are those of
# the one-program run, so the results are the same.

@eqx.filter_jit
def _chunk_prepare(args, config: Config):
    su = _setup(*args, config=config)
    prob = _problem(su, config)
    theta0 = prob.theta0()
    plan = config.plan
    start_theta = em.initial_states(prob, theta0, plan)
    states = tuple(em.init_state(prob, start_theta(i), config.max_iter, L, final=True)
                   for L, i in zip(plan.warm_limits, plan.inits))
    return su, prob, states


@eqx.filter_jit
def _chunk_advance(prob, state, stop_at, max_iter):
    return em.run_loop(prob, state, max_iter, stop_at)


@eqx.filter_jit
def _chunk_conclude(su, prob, states, config: Config):
    return _conclude(su, *_choose_states(prob, states, config.plan.select), config)


def _choose_states(prob, states, select: str):
    """(EMOutput, StartsInfo) of the chosen one among finished loop states (one per start)."""
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *states)
    best, sinfo = em.choose_output(prob, em.loop_output(prob, stacked), select)
    return em.chosen_output(prob, best), sinfo


def _refines(su, config: Config) -> bool:
    """A full-resolution stage follows the kept points' fit (refine, coarse start)."""
    return bool(config.refine) and (su["x_index"] is not None or su["y_index"] is not None)


#: the chunks of ``register(callback=...)`` aim at this many seconds each (the first chunk of
#: each start is one iteration, which times an iteration)
CHUNK_SECONDS = 0.25


def _phase(callback, text: str):
    ph = getattr(callback, "phase", None)
    if callable(ph):
        ph(text)


def _advance_reporting(prob, s, max_iter: int, callback, x_scale):
    """Run a loop state to its end in chunks, calling ``callback`` after each."""
    chunk, last = 1, None
    while True:
        t0 = time.perf_counter()
        s = _chunk_advance(prob, s, jnp.asarray(int(s.it) + chunk, jnp.int32), max_iter)
        it, done = int(s.it), bool(s.done)
        dt = time.perf_counter() - t0
        if it > 0 and it != last:
            E = float(np.asarray(s.history)[it - 1])
            std = np.sqrt(np.maximum(np.linalg.eigvalsh(np.asarray(s.Sigma)), 0.0)) * x_scale
            callback(it - 1, E, std)
            last = it
        if done:
            return s
        per_it = dt / max(chunk, 1)
        chunk = int(max(1, min(max_iter, CHUNK_SECONDS / max(per_it, 1e-6))))


@eqx.filter_jit
def _chunk_refine_prepare(su, prob, states, config: Config):
    """The choice among the starts and the full-resolution stage's problem and loop state."""
    out, sinfo = _choose_states(prob, states, config.plan.select)
    fprob, plan, theta0 = _refine_problem(out, su, config, sinfo.fallback)
    fstate = em.init_state(fprob, theta0, config.refine, plan.warm_limits[0], final=True)
    return out, sinfo, fprob, fstate


@eqx.filter_jit
def _chunk_refine_conclude(su, out, sinfo, fprob, fstate, config: Config):
    fine = _choose_states(fprob, (fstate,), config.plan.select)
    return _conclude(su, out, sinfo, config, fine=fine)


def _register_chunked(args, config: Config, callback):
    """:func:`register` with a host-side progress callback, run as cacheable programs."""
    max_iter = config.max_iter
    names = config.plan.names
    _phase(callback, "compiling")
    su, prob, states = _chunk_prepare(args, config)
    x_scale = np.asarray(su["frame"].x_scale)
    states = list(states)
    # a chunk of no iterations: compiles (or loads) the loop program within this phase
    jax.block_until_ready(_chunk_advance(prob, states[0], jnp.zeros((), jnp.int32), max_iter))
    for k, s in enumerate(states):
        _phase(callback, f"start {k + 1}/{len(states)} '{names[k]}'")
        states[k] = _advance_reporting(prob, s, max_iter, callback, x_scale)
    if _refines(su, config):  # the full-resolution stage, reported the same way
        _phase(callback, "compiling the full-resolution stage")
        out, sinfo, fprob, fs = _chunk_refine_prepare(su, prob, tuple(states), config)
        jax.block_until_ready(_chunk_advance(fprob, fs, jnp.zeros((), jnp.int32), config.refine))
        _phase(callback, "all points")
        fs = _advance_reporting(fprob, fs, config.refine, callback, x_scale)
        _phase(callback, "finishing")
        return _chunk_refine_conclude(su, out, sinfo, fprob, fs, config)
    _phase(callback, "finishing")
    return _chunk_conclude(su, prob, tuple(states), config)


def _refine_problem(out, su, config: Config, fallback):
    """The full-resolution stage of ``register(downsample=Downsample(K, refine=n))`` and of a
    coarse start: the problem on all points, its start plan and its initial state.

    The state is the kept points' fit carried to every model point (``TransformModel.embed``:
    the same field for the exact kernel, so the first full-resolution E-step sees the coarse
    result's moved points; with ``low_rank`` the full set's rank-K kernel reproduces it to its
    truncation error) and Sigma from the coarse fit.  ``refine`` runs ``noise``'s model from the
    first iteration.  A coarse start (``config.coarse``) runs one start whose isotropic warm-up
    (the starts' cap) is skipped unless ``fallback`` (traced: the coarse choice was its
    isotropic fallback), so that both fixed points are candidates again at full resolution.
    Returns (EMProblem, StartPlan, theta0)."""
    Xn, Yn, x_weights, y_weights = su["full"]
    y_index, tmodel, cf = su["y_index"], su["tmodel"], config
    M = Yn.shape[0]
    params0 = out.params if y_index is None else tmodel.embed(out.params, out.aux, y_index, M)
    h = dict(su["hyper"])
    h.pop("lm", None)
    h.pop("x_cov", None)
    if su["lm_full"] is not None:
        h["lm"] = su["lm_full"]
    if su["Cn_full"] is not None:
        h["x_cov"] = su["Cn_full"]
    plan = StartPlan(strategy=cf.plan.strategy, select=cf.plan.select)
    cap = None
    if cf.coarse and cf.plan.warm_iters > 0:
        L = cf.plan.warm_iters
        plan = plan._replace(names=("isotropic",), warm_limits=(L,))
        cap = jnp.where(fallback, L, 0)
    # the stage starts from a fit, where Sigma is already too small for the Nystrom pass
    # (which only pays while Sigma is large): off unless asked for
    rank = 0 if cf.estep.nystrom is None else cf.estep.nystrom
    prob = em.make_problem(Xn, Yn, x_weights, y_weights, tmodel, NOISE_MODELS[cf.noise], h,
                           order=cf.order, block=cf.estep.block, callback=cf.callback,
                           estep_mode=cf.estep.kind, estep_bound=cf.estep.bound,
                           warm_iters=plan.warm_iters, estep_rank=rank, warm_cap=cap)
    return prob, plan, (params0, out.Sigma)


def _refine_stage(out, su, config: Config, fallback):
    """The full-resolution stage (:func:`_refine_problem`) run to ``refine`` iterations at
    most, with the registration's differentiation rule.  Returns (EMOutput, StartsInfo)."""
    prob, plan, theta0 = _refine_problem(out, su, config, fallback)
    return solve_problem(prob, max_iter=config.refine, grad_mode=config.grad_mode, plan=plan,
                         theta0=theta0)


def _float_dtype(*arrays):
    dt = jnp.result_type(*arrays)
    if not jnp.issubdtype(dt, jnp.floating):
        dt = jnp.result_type(float)
    return dt


def register(
    X: Float[Array, "N d"],
    Y: Float[Array, "M d"],
    *,
    transform: str | TransformSpec = "nonrigid",
    noise: str = "anisotropic",
    beta: float = 2.0,
    lam: float = 2.0,
    w: float = 0.0,
    max_iter: int = 150,
    tol: float = 1e-5,
    normalize: bool = True,
    low_rank: int | None = None,
    order: str = "cpd",
    x_weights: Float[Array, " N"] | None = None,
    y_weights: Float[Array, " M"] | None = None,
    grad_mode="implicit",
    scale: bool = True,
    starts: Starts | tuple | str | None = None,
    downsample: Downsample | int | None = None,
    estep: EStep | str = "auto",
    landmarks: Landmarks | tuple | None = None,
    x_cov=None,
    callback=None,
    pad_to: int | str | None = None,
    kernel="gaussian",
    **deprecated,
) -> RegistrationResult:
    """Register the moving set Y (M, d) onto the fixed set X (N, d) by Coherent Point Drift.

    Args:
      X: (N, d) fixed / observed points.
      Y: (M, d) moving / model points (the GMM centroids).
      transform: ``"nonrigid"`` (Gaussian-kernel displacement field T = Y + G W), ``"rigid"``
        (T = s R Y + t, R a rotation), ``"affine"`` (T = B Y + t) or ``"rigid+nonrigid"``
        (T = s R (Y + G W) + t: a similarity and a deformation in the model's frame, fitted
        jointly; for large rotations, where plain non-rigid CPD fails); or a
        :class:`~aniso_cpd_jax.transforms.TransformSpec` carrying arrays, e.g.
        ``shape_model.ShapeModelTransform(model, n_modes=k)`` (Y: the model's mean; the moved
        shape is a similarity of the mean and k modes under the model's prior).
      noise: ``"isotropic"`` (CPD's sigma^2 I), ``"diagonal"`` or ``"anisotropic"`` (full Sigma,
        Min et al. 2019).
      beta: width of the Gaussian kernel (normalised frame when ``normalize``).
      lam: regularisation weight lambda (pycpd's ``alpha``).
      w: weight of the uniform outlier component, in [0, 1).
      max_iter: maximum number of EM iterations (static: sets the history length).
      tol: stop when |E_k - E_{k-1}| <= max(tol |E_k|, r), r the run's rounding level (the
        largest increase of E seen so far, 0 until one is seen); 0 runs ``max_iter`` iterations
        unless E stops changing at all (a change of exactly 0: the iterate is then as close to
        the fixed point as the objective can resolve).
      normalize: centre and scale X and Y separately (CPD MATLAB); outputs are mapped back to X's
        frame.
      low_rank: None for the exact kernel, or K for the top-K kernel eigenpairs (Woodbury solve).
      order: ``"cpd"`` (transform then noise; default, equals CPD / pycpd) or ``"paper"``.
      block: X points per streamed E-step block; None chooses from the problem size.
      x_weights, y_weights: optional non-negative per-point weights (0 removes a point exactly;
        used for padding ragged batches).
      grad_mode: how ``jax.grad`` / ``jax.jvp`` differentiate the result (static):
        ``"implicit"`` (default; implicit function theorem at the EM fixed point, matrix-free
        GMRES adjoint) or ``"unrolled"`` (``lax.scan`` over ``max_iter`` iterations: the gradient
        of exactly the iterations run).  See :mod:`aniso_cpd_jax.diff`.
      scale: rigid: estimate the scale s (default, as CPD) or keep s = 1.  rigid+nonrigid: s
        is the ratio of the sets' RMS radii (default; a free s trades with the deformation and
        EM does not converge) or s = 1 (``scale=False``), in the original units.
      starts: tuple of start names (static), each a full EM run from the same initial state;
        the result is the run with the lowest final objective E (``res.start``,
        ``res.start_objectives`` say which won and by how much).  ``"cold"``: ``noise``'s model
        from the first iteration (the paper's algorithm).  ``"isotropic"``: Sigma is updated
        isotropically (CPD) until that phase has converged (the same ``tol`` test) or
        ``iso_iters`` iterations have run, then with ``noise``'s model.  None (default):
        ``("cold", "isotropic")`` for non-rigid with a non-isotropic noise model,
        ``("isotropic",)`` for rigid and affine, ``("cold",)`` for isotropic noise (all starts are the same
        run there), and ``("cold", "isotropic")`` for rigid+nonrigid with any noise model (its
        ``"isotropic"`` start also holds the deformation at zero during the warm-up: rigid CPD
        first, then the joint model).  ``("cold",)`` is the single-start run of earlier versions.
        A :class:`~aniso_cpd_jax.Starts` object also says where the starts run: from 10 000
        points in each set and with two starts, on 5000 points drawn from each set, after
        which only the chosen fit continues on all points (``Starts(coarse=...)``; None runs
        every start on all points).
      iso_iters: cap on the isotropic start's warm-up phase (static); None: ``max_iter // 2``.
        ``iso_iters=0`` with ``starts=None`` runs the cold start alone.
      starts_strategy: how several starts run inside the compiled program: ``"map"`` (one after
        the other, each stopping at its own convergence), ``"vmap"`` (one vectorised loop that
        runs until the slowest start converges) or ``"auto"`` (default: "map" on CPU, "vmap"
        elsewhere).  Results are identical.
      select: how the result is chosen (static).  Candidates: every start's final state and the
        isotropic (CPD) fit where the ``"isotropic"`` start's warm-up converged.
        ``"objective"``: the lowest final objective E among the starts' final states.
        ``"bic"`` (default): the same, but the isotropic fit is returned (with
        ``res.isotropic_fallback`` True) when no anisotropic fit lowers E by more than
        (k/2) log N, the Bayesian information criterion's price of the k extra covariance
        parameters (k = d(d+1)/2 - 1 for ``"anisotropic"``, d - 1 for ``"diagonal"``).  Under
        isotropic noise the full Sigma only fits noise; this keeps such runs at CPD's accuracy.
        No effect with ``starts=("cold",)``.
      downsample: None, or K (static): register K points drawn at random (uniformly, without
        replacement, ``seed``) from each set larger than K, then map every model point through
        the fitted transform (streamed).  Uniform sampling keeps the sets' point densities,
        which the mixture model's likelihood is about; cost O(n) to choose.  ``res.y_index`` /
        ``res.x_index`` say which points were kept.  Independent subsamples of X and Y have no
        one-to-one correspondence any more, so Sigma also absorbs the sampling spread at the
        reduced density (see the user guide's page on large point sets).
      seed: integer seed of ``downsample``'s draw.
      callback: None, or a function ``f(iteration, objective, noise_std)`` for progress.  With
        concrete inputs, register runs as three programs (prepare, advance the loop by a chunk
        of iterations, conclude) and calls ``f`` on the host between chunks (about every
        0.25 s, and at the end of each start) with the last iteration run (from 0; again from
        0 for each start), the objective E at its start and the current noise standard
        deviations (ascending, X's frame); if ``f`` has a ``phase(name)`` method it is told the
        phases: "compiling", "start k/S 'name'", "finishing".  The results equal those without
        a callback, and the programs hold no host callback, so JAX's persistent compilation
        cache (:func:`aniso_cpd_jax.enable_compile_cache`) keeps them.  Under ``jit``/``vmap``
        /``grad`` (traced inputs) ``f`` is instead called once per iteration from inside the
        program (``jax.debug.callback``; static: pass the same function object to reuse a
        compilation; such programs are not cached across processes).
      pad_to: None (default), ``"bucket"`` or an int.  Pad X and Y with weight-0 points up to
        a size bucket (the next of 16 sizes per doubling, :func:`bucket_size`) or to the given
        size, so that one compiled program (in memory or in the persistent cache) serves every
        size in the bucket.  Exact in the model: every count, mean and sum is weighted, so only
        the rounding of differently shaped sums differs (figures: docs/benchmarks.md).  The
        result is cut back to the real points.  With ``downsample=K`` a set of at most K
        points is padded to at most K, and the random draw of a larger set is over the padded
        set: another, equally uniform, sample of its real points than the unpadded run's.
      landmarks: None, or known correspondences ``(y_index, x_index)`` -- integer arrays of
        equal length K: model point ``y_index[k]`` should land on observed point
        ``x_index[k]`` -- or ``(y_index, x_index, confidence)`` with a non-negative weight per
        pair (0 drops a pair).  Each pair adds 1/2 confidence |x - T(y)|^2 / landmark_alpha to
        the objective (the Extended CPD of Golyanik et al.); every transform and noise model
        accepts them.  Duplicate pairs count once; K = 0 is the same as None.  With
        ``downsample`` the landmarks' model points are always among the kept points.  Traced
        indices (under jit / vmap) are not range-checked: a pair with an index out of range or a
        negative confidence is dropped (weight 0).
      landmark_alpha: the landmark residuals' variance alpha, in X's squared units (small =
        trusted; ECPD's ``e_alpha``, default 1e-8).  Traced (differentiable).  In float32 prefer
        alpha >= 1e-6 of X's squared scale: smaller values (the default included) ill-condition
        the M-step systems, and E can rise slightly in a few iterations.

      init: where the starts begin (static).  ``"identity"`` (default): the identity transform.
        ``"pca"`` (rigid and rigid+nonrigid): also from each rotation that takes Y's principal
        axes onto X's (one per choice of signs, 2^(d-1): 4 in 3-D), every start from every one
        of them, all in the one compiled program, the best objective winning as for ``starts``
        (names such as ``"isotropic+pca2"``).  For rotations far outside EM's basin of
        convergence (beyond about 90 degrees), at 2^(d-1) + 1 times the cost.
        ``"partial"`` (models with a pose: rigid, rigid+nonrigid, a shape model): also from
        placements of X over parts of Y, for an X that covers only part of Y (a partial
        scan), where the identity start matches the sets' centroids and sizes and the fit
        settles there.  Eight anchors spread over Y (farthest-point sampling); each
        placement moves Y so that the anchor's n nearest points (n = the smaller set's size:
        a scan sampled as densely as the model) land on X's centroid and, where the model
        estimates a scale, its RMS radius, and starts from 0.05 of the standard Sigma, so
        its first posteriors are local; names such as ``"cold+part3"``, at 9 times the cost.
      kernel: the non-rigid field's kernel (``transform="nonrigid"`` or
        ``"rigid+nonrigid"``).  ``"gaussian"`` (default): exp(-|y_i - y_j|^2 / (2 beta^2)),
        CPD's.  A
        :class:`~aniso_cpd_jax.geodesic.GeodesicKernel` (``faces=`` Y's triangles, or
        ``neighbors=k``): the Gaussian of the distance *along* Y's mesh or graph, with the
        same beta, made positive semi-definite (or, ``method="heat"``, its heat kernel), so
        parts close in space but far apart on the surface move independently.  With
        ``low_rank=K`` its K leading modes.  Built on at most 4000 model points; with
        ``downsample=K`` on the K kept points' graph drawn on the whole mesh, and every model
        point's displacement carried from the kept points along it (``refine`` refused).  New
        points get the displacement interpolated from the model points.
      x_cov: None, or the known localisation error of each observed point, in X's squared
        units: (N, d, d) symmetric PSD covariances C_n, (N, d) per-axis variances or (N,)
        isotropic variances.  The component density of x_n becomes N(x_n; T(y_m), Sigma + C_n):
        ``noise`` is then the model of the *additional* error Sigma shared by all points (learned
        as usual; ``cov`` reports it, without the C_n).  Works with every transform, noise
        model, landmarks, low rank, downsample, jit, vmap and grad (also with respect to
        x_cov).  An EM iteration costs two passes over the M x N pairs instead of one (see the
        user guide's page on per-point uncertainty).  With every C_n = 0 the result equals
        x_cov=None up to rounding.
      estep: how the E-step is computed (static).  ``"dense"``: every M x N pair,
        streamed (:mod:`aniso_cpd_jax.estep`).  ``"local"``: only the pairs in neighbouring
        cells of a grid of side 8 in Sigma-whitened units (:mod:`aniso_cpd_jax.estep_local`);
        an iteration falls back to the dense E-step inside the compiled loop while Sigma is
        large (some point has more candidates than 1/5 of the smaller set) or when the
        bound on the neglected mass exceeds 1e-7 nats per observed point, so every recorded
        objective is within 1e-7 N of the exact one and EM stays monotone to within that.
        ``"auto"`` (default): "local" when both sets have >= 8000 points and d <= 3, else
        "dense" (decided per stage with ``refine``).  Per-point covariances (``x_cov``) always
        use their dense E-step.  See the user guide's page on large point sets.
      refine: with ``downsample``, the number of full-resolution EM iterations (at most; the
        ``tol`` test stops them earlier) run after the registration of the kept points (static;
        0, the default, runs none).  The full-resolution stage starts from the kept points'
        field carried to every model point, with their Sigma, and fits ``noise``'s model on
        all points (one start); the result (``moved``, ``cov``, ``P1``, ``params``,
        ``objective``, ``history``, ``n_iter``) is then that stage's, an EM fixed point of the
        full problem, while ``start*`` and ``isotropic_fallback`` describe the kept points'
        stage and ``coarse_n_iter`` / ``coarse_objective`` report its iterations and objective.
        With ``estep="auto"`` large sets refine with the local E-step.

    Returns:
      A :class:`RegistrationResult`.  Options are static; arrays and beta, lam, w, tol are traced,
      so ``jax.jit(register, static_argnames=...)`` and ``jax.vmap`` work and one compilation
      serves repeated calls of the same shapes.
    """
    starts, downsample, estep, landmarks = _fold_deprecated(deprecated, starts, downsample,
                                                            estep, landmarks)
    X = _check_points("X", X)
    Y = _check_points("Y", Y)
    if X.shape[1] != Y.shape[1]:
        raise ValueError(f"X and Y: dimension mismatch, X has d={X.shape[1]} and Y has d={Y.shape[1]}")
    tdata = None
    if isinstance(transform, TransformSpec):  # a model with arrays: static model + traced data
        tdata = transform.transform_data(Y)
        transform = transform.transform_model()
        if downsample is not None:
            raise ValueError("downsample: not supported with a shape-model transform (its modes "
                             "are defined on every model point); register all points")
    elif isinstance(transform, TransformModel):
        raise ValueError(f"transform: pass a name {TRANSFORMS} or a TransformSpec, not a "
                         f"{type(transform).__name__} model")
    geodesic = None
    if not (isinstance(kernel, str) and kernel == "gaussian"):
        if not isinstance(kernel, GeodesicKernel):
            raise ValueError(f"kernel: must be 'gaussian' or a GeodesicKernel, got {kernel!r}")
        if transform not in ("nonrigid", "rigid+nonrigid"):
            raise ValueError(f"kernel: a geodesic kernel applies to transform='nonrigid' or "
                             f"'rigid+nonrigid', got transform={transform!r}")
        downsample = as_downsample(downsample)
        if downsample is not None and downsample.refine:
            raise ValueError("downsample: refine is not supported with a geodesic kernel (a "
                             "full-resolution stage would need the kernel on every model "
                             "point); with refine=0 the kept points' field is carried to every "
                             "model point along the mesh or graph")
        kernel.check(Y.shape[0], None if downsample is None else min(downsample.size, Y.shape[0]))
        geodesic = kernel
        tdata = kernel.faces
    _check_options(transform, noise, max_iter, low_rank, order)
    tcls = transform_class(transform)
    scale = _scale_option(transform, scale)
    starts, downsample, estep = as_starts(starts), as_downsample(downsample), as_estep(estep)
    # a model built from a TransformSpec answers for itself (its options decide some
    # capabilities, e.g. a shape model with a known pose has no rotation to search)
    plan = _plan(starts, transform if isinstance(transform, TransformModel) else tcls, noise,
                 int(max_iter), X.shape[1])
    _check_scalar("beta", beta, lo=0.0)
    _check_scalar("lam", lam, lo=0.0)
    _check_scalar("w", w, lo=0.0, lo_open=False, hi=1.0)
    _check_scalar("tol", tol, lo=0.0, lo_open=False)
    dt = _float_dtype(X, Y)
    if callback is not None and not callable(callback):
        raise ValueError(f"callback: must be None or callable, got {type(callback).__name__}")
    K = None if downsample is None else downsample.size
    M_fit = Y.shape[0] if K is None else min(Y.shape[0], K)
    lm_alpha = 1e-8
    if isinstance(landmarks, Landmarks):
        lm_alpha, landmarks = landmarks.alpha, landmarks.as_tuple()
    lms = check_landmarks(landmarks, Y.shape[0], X.shape[0], lm_alpha)
    if lms is not None:
        n_lm = n_landmark_points(lms[0])
        if K is not None and Y.shape[0] > K and n_lm is not None and n_lm > K:
            raise ValueError(f"landmarks: {n_lm} distinct model points have landmarks, more "
                             f"than downsample={K} points can keep")
        conf = jnp.ones(lms[0].shape, dt) if lms[2] is None else jnp.asarray(lms[2], dt)
        lms = (lms[0], lms[1], conf)
    why_not = ("with a geodesic kernel" if geodesic is not None else
               "with a shape-model transform" if tdata is not None else None)
    K_coarse = resolve_coarse(starts, Y.shape[0], X.shape[0], len(plan.names),
                              downsample=downsample,
                              n_landmarks=None if lms is None else n_landmark_points(lms[0]),
                              low_rank=low_rank, why_not=why_not)
    if K_coarse is not None:  # the starts on K points, then one start on all of them
        downsample = Downsample(K_coarse, refine=int(max_iter))
        K, M_fit = K_coarse, min(Y.shape[0], K_coarse)
    if low_rank is not None and low_rank > M_fit:
        raise ValueError(f"low_rank: must be <= the number of (kept) model points {M_fit}, "
                         f"got {low_rank}")
    refine = 0 if downsample is None else downsample.refine
    _check_memory(transform, low_rank, Y.shape[0] if refine else M_fit, dt,
                  None if x_cov is None else X.shape[1])
    x_cov = check_cov("x_cov", x_cov, X.shape[0], X.shape[1], dt)
    X = jnp.asarray(X, dt)
    Y = jnp.asarray(Y, dt)
    x_weights = _check_weights("x_weights", x_weights, X.shape[0], dt)
    y_weights = _check_weights("y_weights", y_weights, Y.shape[0], dt)
    N_real, M_real = X.shape[0], Y.shape[0]
    if pad_to is not None:
        Np_ = _padded_size("pad_to", pad_to, N_real, K)
        Mp_ = _padded_size("pad_to", pad_to, M_real, K)
        estep = _estep_unflipped(estep, (M_real, N_real), (Mp_, Np_), X.shape[1])
        X, x_weights = pad_set(X, x_weights, Np_)
        Y, y_weights = pad_set(Y, y_weights, Mp_)
        if x_cov is not None and Np_ > N_real:
            x_cov = jnp.concatenate([x_cov, jnp.zeros((Np_ - N_real,) + x_cov.shape[1:], dt)])
    scal = lambda v: jnp.asarray(v, dt)  # noqa: E731
    args = (X, Y, x_weights, y_weights, scal(beta), scal(lam), scal(w), scal(tol),
            lms, None if lms is None else scal(lm_alpha), x_cov, tdata)
    if geodesic is not None:  # the model's field with the geodesic kernel
        gkw = dict(low_rank=None if low_rank is None else int(low_rank),
                   neighbors=geodesic.neighbors or 0, dim=geodesic.dim, method=geodesic.method)
        transform = (GeodesicNonrigid(**gkw) if transform == "nonrigid" else
                     GeodesicRigidNonrigid(scale=scale, **gkw))
    config = Config(transform=transform, noise=noise, max_iter=int(max_iter),
                    normalize=bool(normalize),
                    low_rank=None if low_rank is None else int(low_rank), order=order,
                    grad_mode=as_grad_mode(grad_mode), scale=scale, plan=plan,
                    downsample=downsample, estep=estep, coarse=K_coarse is not None)
    if callback is not None and not any(isinstance(a, jax.core.Tracer)
                                        for a in jax.tree_util.tree_leaves(args)):
        res = _register_chunked(args, config, callback)
    else:
        # no callback, or under a transformation: reported from inside the program
        res = _register_impl(*args, config=replace(config, callback=callback))
    if (X.shape[0], Y.shape[0]) != (N_real, M_real):
        res = unpad_result(res, N_real, M_real)
    return res


#: the keywords of earlier versions, now fields of an option object: keyword -> (argument,
#: option class, field)
DEPRECATED = {
    "iso_iters": ("starts", Starts, "warm_iters"),
    "starts_strategy": ("starts", Starts, "strategy"),
    "select": ("starts", Starts, "select"),
    "init": ("starts", Starts, "init"),
    "seed": ("downsample", Downsample, "seed"),
    "refine": ("downsample", Downsample, "refine"),
    "block": ("estep", EStep, "block"),
    "landmark_alpha": ("landmarks", Landmarks, "alpha"),
}


def _fold_deprecated(given: dict, starts, downsample, estep, landmarks, where="register"):
    """Fold the keywords of :data:`DEPRECATED` into their option objects, with a
    ``DeprecationWarning`` naming the new spelling; any other keyword is a ``TypeError``."""
    if not given:
        return starts, downsample, estep, landmarks
    for k in given:
        if k not in DEPRECATED:
            raise TypeError(f"{where}() got an unexpected keyword argument {k!r}")
    cur = {"starts": starts, "downsample": downsample, "estep": estep, "landmarks": landmarks}
    by_arg: dict[str, dict] = {}
    for k, v in given.items():
        arg, cls, field = DEPRECATED[k]
        warnings.warn(f"{where}({k}=...) is deprecated: pass {arg}=aniso_cpd_jax.{cls.__name__}"
                      f"({field}=...) instead", DeprecationWarning, stacklevel=3)
        if isinstance(cur[arg], cls):
            raise ValueError(f"{k}: give it as {cls.__name__}({field}=...) inside {arg}=, not "
                             f"beside a {cls.__name__}")
        by_arg.setdefault(arg, {})[field] = v
    def build(cls, arg, **kw):
        try:
            return cls(**kw, **by_arg[arg])
        except ValueError as e:  # name the keyword the caller wrote, and its new place
            msg = str(e)
            for k in given:
                a, c, field = DEPRECATED[k]
                if a == arg and msg.startswith(f"{field}:"):
                    msg = f"{k} (now {c.__name__}({field}=...)):" + msg[len(field) + 1:]
            raise ValueError(msg) from None

    if "starts" in by_arg:
        starts = build(Starts, "starts", names=starts)
    if "estep" in by_arg:
        estep = build(EStep, "estep", kind=estep)
    if "downsample" in by_arg:
        f = by_arg["downsample"]
        if downsample is None:
            if f.get("refine"):
                raise ValueError("refine: only applies with downsample=K (the full-resolution "
                                 "iterations after the registration of K points); without "
                                 "downsample every iteration is at full resolution (use max_iter)")
            seed = f.get("seed", 0)
            if not isinstance(seed, numbers.Integral) or isinstance(seed, bool):
                raise ValueError(f"seed: must be an integer, got {seed!r}")
        else:
            downsample = build(Downsample, "downsample", size=downsample)
    if "landmarks" in by_arg and landmarks is not None:
        landmarks = Landmarks(*landmarks, alpha=by_arg["landmarks"]["alpha"]) \
            if len(landmarks) in (2, 3) else landmarks
    return starts, downsample, estep, landmarks


def bucket_size(n: int) -> int:
    """The size bucket of ``register(pad_to="bucket")``: the smallest size >= n on a grid of 16
    sizes per doubling (2^(k/16)), rounded up to a multiple of 2^(floor(log2 n) - 5) (32 for
    1024 <= n < 2048): at most ~4.4 % + 3.2 % more points; n itself up to 64."""
    n = int(n)
    if n <= 64:
        return n
    m = 1 << max(0, n.bit_length() - 1 - 5)
    k = int(np.ceil(16 * np.log2(n) - 1e-9))
    while True:
        b = -(-int(np.ceil(2.0 ** (k / 16))) // m) * m
        if b >= n:
            return int(b)
        k += 1


def _estep_unflipped(estep: EStep, real, padded, d: int) -> EStep:
    """``estep`` for sets padded from ``real`` (M, N) to ``padded`` sizes: padding must not flip
    ``"auto"``'s choices (the kind, the Nystrom pass), which follow the real sizes.  Where the
    padded sizes choose the same, "auto" stays, so that each stage of a downsampled or coarse
    run still decides for its own sizes; where they differ, the real sizes' choice is fixed."""
    kind = resolve_estep(estep.kind, *real, d)
    if kind != resolve_estep(estep.kind, *padded, d):
        estep = replace(estep, kind=kind)
    # the kind in force is now ``kind`` at either size
    rank = resolve_nystrom(estep.nystrom, kind, *real)
    if rank != resolve_nystrom(estep.nystrom, kind, *padded):
        estep = replace(estep, nystrom=rank)
    return estep


def _padded_size(name, pad_to, n, downsample):
    if isinstance(pad_to, str):
        if pad_to != "bucket":
            raise ValueError(f"{name}: must be None, 'bucket' or an integer, got {pad_to!r}")
        size = bucket_size(n)
    elif isinstance(pad_to, numbers.Integral) and not isinstance(pad_to, bool):
        if pad_to < n:
            raise ValueError(f"{name}: {pad_to} is smaller than a set of {n} points")
        size = int(pad_to)
    else:
        raise ValueError(f"{name}: must be None, 'bucket' or an integer, got {pad_to!r}")
    if downsample is not None and n <= downsample:  # such a set is not downsampled: keep it so
        size = min(size, int(downsample))
    return size


def pad_set(P, wts, size):
    """P (n, d) and its weights padded to ``size`` rows: copies of the weighted mean (finite,
    inside the data's range), weight 0.  Works on traced arrays (``register(pad_to=...)``
    under jit) and backs :func:`aniso_cpd_jax.batch.pad_points`."""
    n = P.shape[0]
    if size == n:
        return P, wts
    mean = (wts @ P) / jnp.maximum(jnp.sum(wts), jnp.finfo(P.dtype).tiny)
    P = jnp.concatenate([P, jnp.broadcast_to(mean, (size - n, P.shape[1])).astype(P.dtype)])
    return P, jnp.concatenate([wts, jnp.zeros((size - n,), wts.dtype)])


def check_cov(name, C, n, d, dt):
    """Validate per-point covariances at the Python boundary and return them as (n, d, d):
    (n,) isotropic variances, (n, d) per-axis variances or (n, d, d) symmetric PSD matrices;
    finite, non-negative (values are not checked when traced).  Symmetry and the smallest
    eigenvalue are checked to max(1e-8, 64 eps) of the largest entry, eps the input's own
    precision (float32 rounding leaves PSD matrices slightly indefinite)."""
    if C is None:
        return None
    if isinstance(C, (list, tuple)):
        C = np.asarray(C, float)
    shape = tuple(jnp.shape(C))
    if shape not in ((n,), (n, d), (n, d, d)):
        raise ValueError(f"{name}: expected shape ({n},), ({n}, {d}) or ({n}, {d}, {d}) "
                         f"(one variance, d per-axis variances or a d x d covariance per "
                         f"point), got {shape}")
    if not jnp.issubdtype(jnp.result_type(C), jnp.number) or \
            jnp.issubdtype(jnp.result_type(C), jnp.complexfloating):
        raise ValueError(f"{name}: expected real numbers, got dtype {jnp.result_type(C)}")
    if _is_concrete(C):
        a = np.asarray(C, float)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: contains NaN or inf")
        if a.ndim < 3 and np.any(a < 0):
            raise ValueError(f"{name}: variances must be non-negative, min {a.min():.3g}")
        if a.ndim == 3 and n:
            scale = max(float(np.max(np.abs(a))), 1e-300)
            # rounding of the input's own precision: a float32 covariance built as
            # U diag(l) U^T has eigenvalues down to a few eps32 * |C| below zero
            in_dt = jnp.result_type(C)
            eps = float(jnp.finfo(in_dt).eps) if jnp.issubdtype(in_dt, jnp.floating) else 0.0
            rtol = max(1e-8, 64 * eps)
            asym = float(np.max(np.abs(a - np.swapaxes(a, 1, 2))))
            if asym > rtol * scale:
                raise ValueError(f"{name}: covariances must be symmetric (max |C - C^T| = "
                                 f"{asym:.3g})")
            lo = float(np.min(np.linalg.eigvalsh(0.5 * (a + np.swapaxes(a, 1, 2)))))
            if lo < -rtol * scale:
                raise ValueError(f"{name}: covariances must be positive semi-definite "
                                 f"(smallest eigenvalue {lo:.3g})")
    C = jnp.asarray(C, dt)
    eye = jnp.eye(d, dtype=dt)
    if C.ndim == 1:
        return C[:, None, None] * eye
    if C.ndim == 2:
        return C[:, :, None] * eye
    return 0.5 * (C + jnp.swapaxes(C, 1, 2))


def _check_weights(name, wts, n, dt):
    if wts is None:
        return jnp.ones((n,), dt)
    if jnp.ndim(wts) != 1 or jnp.shape(wts)[0] != n:
        raise ValueError(f"{name}: expected shape ({n},), got {jnp.shape(wts)}")
    if _is_concrete(wts):
        a = np.asarray(wts)
        if not np.all(np.isfinite(a)) or np.any(a < 0):
            raise ValueError(f"{name}: weights must be finite and non-negative")
        if not np.any(a > 0):
            raise ValueError(f"{name}: all weights are zero")
    return jnp.asarray(wts, dt)
