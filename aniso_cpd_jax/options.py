"""Options of :func:`aniso_cpd_jax.register` that need more than one value, as small objects.

Each concern that used to take several keywords is one frozen object that checks itself when it
is built (``__check_init__``), so a wrong value fails where it is written, with the argument's
name, and every entry point -- ``register``, ``register_batch``, the command line -- passes the
same object on:

* :class:`Starts`: which EM starts run, how long the isotropic warm-up may last, how several
  starts run inside the program, how the result is chosen, and where the starts begin;
* :class:`Downsample`: register K points drawn from each set, the draw's seed, and the
  full-resolution iterations after it;
* :class:`EStep`: how the E-step is computed (dense, local, automatic), its block size and the
  local E-step's accepted error;
* :class:`Landmarks`: known correspondences, their confidences and their variance.

``Starts``, ``Downsample`` and ``EStep`` hold Python values only: they are static (hashable)
options of the compiled program.  ``Landmarks`` holds arrays: it is a pytree, traced under
``jit`` / ``vmap`` and differentiable in ``alpha``.

The plain forms keep working where they did: ``starts=("cold",)``, ``downsample=5000``,
``estep="local"``, ``landmarks=(y_index, x_index)``.
"""

from __future__ import annotations

import numbers
from typing import Any

import equinox as eqx
import numpy as np

__all__ = ["Starts", "Downsample", "EStep", "Landmarks", "START_NAMES", "STRATEGIES",
           "SELECTIONS", "INITS", "PARTIAL_ANCHORS", "PARTIAL_SIGMA", "ESTEP_KINDS",
           "COARSE_SIZE", "COARSE_FROM", "resolve_coarse",
           "as_starts", "as_downsample", "as_estep"]

#: "cold": the noise model from the first iteration; "isotropic": CPD's isotropic update until
#: that phase converges (or ``warm_iters`` run), then the noise model
START_NAMES = ("cold", "isotropic")
STRATEGIES = ("auto", "map", "vmap")
SELECTIONS = ("bic", "objective")
INITS = ("identity", "pca", "partial")
#: ``Starts(init="partial")``: the anchors spread over Y, one placement of X each
PARTIAL_ANCHORS = 8
#: the placements' starting Sigma, a fraction of the standard start's (all pairs of points):
#: small enough that the first posteriors are local to the placement, so EM refines it instead
#: of sliding every start back to matching the sets' centroids
PARTIAL_SIGMA = 0.05
ESTEP_KINDS = ("auto", "dense", "local")
#: ``Starts(coarse="auto")``: the points kept of each set for the starts, and the size from
#: which both sets must have at least that many points
COARSE_SIZE = 5000
COARSE_FROM = 10000


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _names(v):
    if v is None:
        return None
    if isinstance(v, str):
        return (v,)
    try:
        return tuple(v)
    except TypeError:
        return v  # refused by __check_init__ with the value shown


def _choice(field: str, v, choices):
    if v not in choices:
        raise ValueError(f"{field}: must be one of {choices}, got {v!r}")


class Starts(eqx.Module):
    """The EM starts of one registration and how its result is chosen.

    Attributes:
      names: start names from ``("cold", "isotropic")``, each a full EM run from the same
        initial state, or None (default) for the transform model's own choice (both for
        non-rigid and rigid+nonrigid, the isotropic warm-up alone for rigid and affine, one
        start under isotropic noise).  A plain string is one start.
      warm_iters: cap on the ``"isotropic"`` start's warm-up phase; None: ``max_iter // 2``.
        0 with ``names=None`` runs the cold start alone.
      strategy: how several starts run inside the program: ``"map"`` (one after the other,
        each stopping at its own convergence), ``"vmap"`` (one vectorised loop) or ``"auto"``
        ("map" on CPU, "vmap" elsewhere).  Results are identical.
      select: ``"bic"`` (default: the lowest final objective, but the isotropic (CPD) fit is
        kept when no anisotropic fit lowers E by more than the information criterion's price
        of its extra parameters) or ``"objective"`` (the lowest final objective).
      init: ``"identity"`` (default), ``"pca"``: also start from each rotation that takes
        Y's principal axes onto X's (models with a rotation), for rotations beyond EM's basin
        of convergence, or ``"partial"``: also start from placements of X over parts of Y
        (models with a pose), for an X that covers only part of Y.
      coarse: where the starts run on large sets.  An integer K: every start runs on K points
        drawn from each set larger than K, and only the chosen fit continues on all points,
        until ``tol`` or ``max_iter`` (one start: from the chosen fit's field and Σ; when the
        choice was the isotropic fallback, with CPD's isotropic update until it converges,
        then the noise model, the two fixed points chosen between as at full resolution).
        The result is a full-resolution fixed point.  ``"auto"`` (default): ``COARSE_SIZE``
        (5000) when several starts run and both sets have at least ``COARSE_FROM`` (10 000)
        points, else None (one start gains little: the coarse iterations come on top of the
        full-resolution ones instead of replacing a start).  None: the starts run on all
        points.  Not used with ``downsample`` (which already runs the starts on K points), a
        geodesic kernel or a shape-model transform.
    """

    names: Any = eqx.field(default=None, converter=_names)
    warm_iters: int | None = None
    strategy: str = "auto"
    select: str = "bic"
    init: str = "identity"
    coarse: int | str | None = "auto"

    def __check_init__(self):
        if self.names is not None:
            if not isinstance(self.names, tuple):
                raise ValueError(f"starts: expected start names from {START_NAMES}, "
                                 f"got {self.names!r}")
            if not self.names:
                raise ValueError("starts: needs at least one start")
            bad = [n for n in self.names if n not in START_NAMES]
            if bad:
                raise ValueError(f"starts: unknown start {bad[0]!r}; choose from {START_NAMES}")
            if len(set(self.names)) != len(self.names):
                raise ValueError(f"starts: duplicate start names in {self.names!r}")
        w = self.warm_iters
        if w is not None and (not _is_int(w) or w < 0):
            raise ValueError(f"warm_iters: must be None or a non-negative integer, got {w!r}")
        if w == 0 and self.names is not None and "isotropic" in self.names:
            raise ValueError("warm_iters: 0 leaves the 'isotropic' start no warm-up; drop it "
                             "from the starts or give warm_iters > 0")
        _choice("strategy", self.strategy, STRATEGIES)
        _choice("select", self.select, SELECTIONS)
        _choice("init", self.init, INITS)
        c = self.coarse
        if not (c is None or (isinstance(c, str) and c == "auto") or (_is_int(c) and c >= 2)):
            raise ValueError(f"coarse: must be 'auto', None or an integer >= 2, got {c!r}")


class Downsample(eqx.Module):
    """Register ``size`` points drawn from each larger set, then map every model point.

    Attributes:
      size: K, the points kept of each set larger than K (uniformly at random, without
        replacement; landmarks' model points are always kept).
      seed: the draw's integer seed.
      refine: full-resolution EM iterations after the kept points' registration (at most; the
        ``tol`` test stops them earlier); 0 (default) runs none.
    """

    size: int
    seed: int = 0
    refine: int = 0

    def __check_init__(self):
        if not _is_int(self.size) or self.size < 2:
            raise ValueError(f"downsample: must be None or an integer >= 2, got {self.size!r}")
        if not _is_int(self.seed):
            raise ValueError(f"seed: must be an integer, got {self.seed!r}")
        if not _is_int(self.refine) or self.refine < 0:
            raise ValueError(f"refine: must be a non-negative integer, got {self.refine!r}")


class EStep(eqx.Module):
    """How the E-step is computed.

    Attributes:
      kind: ``"dense"`` (every M x N pair, streamed in blocks of X), ``"local"`` (only the
        pairs in neighbouring cells of a grid in Sigma-whitened units, with a dense fallback
        inside the compiled loop while Sigma is large or the error bound is above ``bound``)
        or ``"auto"`` (default: "local" when both sets have >= 8000 points and d <= 3).
        Per-point covariances always use their dense E-step.
      block: observed points per streamed block; None chooses from the problem size.
      bound: the local E-step's largest accepted bound on the objective's error, in nats per
        observed point (default 1e-7): above it the iteration uses the dense pass, so every
        recorded objective of a local iteration is within ``bound`` N of the exact one.  The
        Nystrom pass below uses it as its largest accepted *estimated* error (from
        sampled points, not a bound).
      nystrom: landmarks of the approximate E-step tried while Sigma is large (before the local
        one can skip anything): the kernel through ``nystrom`` farthest-point landmarks in
        whitened space, its error checked in every iteration against exact statistics of
        256 sampled points of each set, the exact pass whenever the error is above ``bound``
        (:mod:`aniso_cpd_jax.estep_nystrom`).  None (default): 512 where the E-step is local
        and both sets have >= 16000 points, else 0; 0: never.
    """

    kind: str = "auto"
    block: int | None = None
    bound: float = 1e-7
    nystrom: int | None = None

    def __check_init__(self):
        _choice("estep", self.kind, ESTEP_KINDS)
        b = self.block
        if b is not None and (not _is_int(b) or b < 1):
            raise ValueError(f"block: must be None or a positive integer, got {b!r}")
        if isinstance(self.bound, bool) or not isinstance(self.bound, numbers.Real) or \
                not (0.0 < float(self.bound) < np.inf):
            raise ValueError(f"bound: must be a finite number > 0, got {self.bound!r}")
        r = self.nystrom
        if r is not None and (not _is_int(r) or r < 0 or r == 1):
            raise ValueError(f"nystrom: must be None, 0 or an integer >= 2, got {r!r}")


class Landmarks(eqx.Module):
    """Known correspondences: model point ``y_index[k]`` should land on observed point
    ``x_index[k]``.

    Each pair adds 1/2 confidence |x - T(y)|^2 / alpha to the objective (the Extended CPD of
    Golyanik et al.); every transform and noise model accepts them.

    Attributes:
      y_index, x_index: integer arrays of equal length K (K = 0 is no landmarks).
      confidence: None (every pair 1) or a non-negative weight per pair (0 drops a pair).
      alpha: the residuals' variance, in X's squared units (small = trusted; default 1e-8).
        Traced and differentiable.  In float32 prefer alpha >= 1e-6 of X's squared scale.

    Indices and confidences are checked against the sets by ``register`` (when concrete).
    """

    y_index: Any
    x_index: Any
    confidence: Any = None
    alpha: Any = 1e-8

    def __check_init__(self):
        a = self.alpha
        if isinstance(a, (numbers.Real, np.ndarray)) and not isinstance(a, bool):
            v = np.asarray(a, float)
            if v.ndim == 0 and (not np.isfinite(v) or v <= 0):
                raise ValueError(f"landmark_alpha: must be finite and > 0, got {a!r}")

    def as_tuple(self):
        return ((self.y_index, self.x_index) if self.confidence is None else
                (self.y_index, self.x_index, self.confidence))


def _plan(starts: Starts, tcls, noise: str, max_iter: int, d: int):
    """The resolved :class:`~aniso_cpd_jax.em.StartPlan` of ``starts`` for a transform model
    (its class, or the model itself where its options decide a capability), noise model,
    iteration budget and dimension."""
    import jax

    from .em import StartPlan

    names = starts.names
    if names is None:
        names = tcls.default_starts(noise)
        if starts.warm_iters == 0:  # warm-up switched off: the cold start alone
            names = ("cold",)
    # a staged model's warm-up also restricts the transform, so its starts differ even under
    # isotropic noise; otherwise every schedule is the same run there
    same_run = noise == "isotropic" and tcls.warm_update is None
    if same_run:
        names = names[:1]
    cap = max(1, max_iter // 2) if starts.warm_iters in (None, 0) else int(starts.warm_iters)
    limits = tuple(0 if (n == "cold" or same_run) else cap for n in names)
    inits = (0,) * len(names)
    if starts.init in ("pca", "partial"):
        if not tcls.rotation_init:
            what = "rotations" if starts.init == "pca" else "placements of the pose"
            raise ValueError(f"init: {starts.init!r} searches over {what}, which the "
                             f"{tcls.name!r} transform does not estimate")
        if starts.init == "pca":  # the identity, then one alignment per choice of signs
            n_cand, tag = 1 + 2 ** (d - 1), "pca"
        else:  # the identity, then one placement per anchor
            n_cand, tag = 1 + PARTIAL_ANCHORS, "part"
        names = tuple(nm if j == 0 else f"{nm}+{tag}{j}" for j in range(n_cand) for nm in names)
        inits = tuple(j for j in range(n_cand) for _ in limits)
        limits = tuple(L for _ in range(n_cand) for L in limits)
    strategy = starts.strategy
    if strategy == "auto":
        strategy = "map" if jax.default_backend() == "cpu" else "vmap"
    return StartPlan(names=names, warm_limits=limits, inits=inits, strategy=strategy,
                     select=starts.select, init=starts.init,
                     init_sigma=PARTIAL_SIGMA if starts.init == "partial" else 1.0)


def resolve_coarse(starts: Starts, M: int, N: int, n_starts: int, *, downsample=None,
                   n_landmarks=None, low_rank=None, why_not: str | None = None) -> int | None:
    """The K of ``starts.coarse`` for sets of M model and N observed points and ``n_starts``
    starts, or None (the starts run on all points).  ``why_not``: the reason a coarse start
    cannot run here (a geodesic kernel, a shape-model transform), refused for an explicit K
    and skipped for "auto"; ``n_landmarks``: distinct model points with landmarks (all are
    kept); ``low_rank``: the kernel's rank, which "auto" does not ask K points to carry (an
    explicit K larger than it is refused by ``register``'s rank check)."""
    c = starts.coarse
    if c is None:
        return None
    if c == "auto":
        if downsample is not None or why_not is not None or n_starts < 2:
            return None
        K = COARSE_SIZE
        if min(M, N) < COARSE_FROM or (n_landmarks is not None and n_landmarks > K) \
                or (low_rank is not None and low_rank > K):
            return None
        return K
    if downsample is not None:
        raise ValueError("coarse: not with downsample, whose starts already run on the kept "
                         "points (use Downsample(K, refine=n) for full-resolution iterations "
                         "after them)")
    if why_not is not None:
        raise ValueError(f"coarse: not supported {why_not}")
    if max(M, N) <= c:
        return None
    if n_landmarks is not None and n_landmarks > c:
        raise ValueError(f"landmarks: {n_landmarks} distinct model points have landmarks, "
                         f"more than coarse={c} points can keep")
    return int(c)


def as_starts(v) -> Starts:
    """``register(starts=...)``: a :class:`Starts`, None, a start name or a tuple of names."""
    return v if isinstance(v, Starts) else Starts(names=v)


def as_downsample(v) -> Downsample | None:
    """``register(downsample=...)``: None, a :class:`Downsample` or the number K."""
    if v is None or isinstance(v, Downsample):
        return v
    return Downsample(size=v)


def as_estep(v) -> EStep:
    """``register(estep=...)``: an :class:`EStep` or its kind (``"auto"``, ``"dense"``,
    ``"local"``)."""
    return v if isinstance(v, EStep) else EStep(kind=v)
