"""The transform-model interface the EM engine runs, and what a model declares about itself.

A transform model is a frozen (hashable) dataclass -- a static option of the jitted engine -- with
pure methods on pytrees.  The engine never looks inside ``params`` or ``aux``.

Required (abstract: a subclass that lacks one cannot be built, ``TypeError`` at construction):

* ``init(Y, aux) -> params``: the identity transform;
* ``apply(params, aux, Y) -> T``: the transformed model points;
* ``update(params, aux, Y, X, stats, Sigma, noise, hyper) -> params``: the M-step for the
  transform at fixed Sigma; it may use only the E-step statistics (P1, Pt1, PX, Np, and PA,
  PAX with per-point covariances), X, Y and the fixed landmark statistics in ``hyper["lm"]``
  (see :mod:`aniso_cpd_jax.landmarks`);
* ``export(params, aux, Y, hyper) -> fitted``: what ``apply_new`` needs for new points;
* ``apply_new(fitted, Z) -> T(Z)``: the fitted transform of new points (normalised frame);
* ``inverse_new(fitted, Z, iters) -> (Y, residual)``: points with T(Y) = Z (normalised frame) and
  the per-point residual |T(Y) - Z| (exact for rigid and affine, Newton's method otherwise).

Optional (defaults here):

* ``prepare(Y, y_weights, hyper) -> aux``: per-registration constants (the kernel or its
  low-rank eigenpairs), computed once before the EM loop; ``()`` by default;
* ``penalty(params, aux, hyper)``: the regulariser added to the negative log-likelihood; 0;
* ``warm_update``: the one hook for a *staged* warm-up.  None (default) or a method with
  ``update``'s signature that the engine calls instead of ``update`` while a start's warm-up
  phase lasts (rigid+nonrigid: the similarity alone).  A model with one is ``staged``: its
  warm-up state is not a fit of the same model, so it is never a candidate result, and its
  starts differ even under isotropic noise;
* ``init_candidates(params0, X, Y, x_weights, y_weights, kind) -> [params]``: initial states a
  start may begin from (``register(init=kind)``, ``"pca"`` or ``"partial"``); ``[params0]``;
* ``embed(params, aux, index, M)``: parameters on all M model points that reproduce a fit on
  ``Y[index]`` (``downsample`` with ``refine``); unchanged by default;
* ``parameters(fitted, frame) -> dict``: named parameters in the original frames (``R, s, t``,
  ``B, t``, ``V``); empty by default.

Capabilities, as class attributes (read by ``register``, the command line and saved results):

* ``name``: the registry key (``register(transform=name)``);
* ``kernel``: the model has a Gaussian-kernel displacement field (``low_rank`` applies; the
  exact kernel costs M^2 memory);
* ``scale_option``: ``scale=False`` (keep s = 1) is meaningful;
* ``rotation_init``: the model estimates a pose, so ``init="pca"`` (principal-axes rotations) and
  ``init="partial"`` (placements over parts of Y) have candidates to offer (a class attribute,
  or a property where an option of the model decides it);
* ``saved_types``: the NamedTuples of its ``params`` / ``fitted`` (to rebuild a saved result);
* ``default_starts(noise)``: the starts ``register`` runs when ``starts`` is not given;
* ``build(low_rank=None, scale=True)``: the model for ``register``'s options.

New models are added to :data:`aniso_cpd_jax.transforms.TRANSFORM_MODELS`.

A model that needs arrays the user supplies (a shape model's modes) is passed to ``register``
as a :class:`TransformSpec`: an object holding those arrays, which ``register`` splits into the
static model (:meth:`TransformSpec.transform_model`) and traced data
(:meth:`TransformSpec.transform_data`, given to the model as ``hyper["transform_data"]``), so
one compiled program serves every set of arrays of the same shapes.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, ClassVar

import jax

__all__ = ["TransformModel", "TransformSpec"]


@dataclass(frozen=True)
class TransformModel(abc.ABC):
    name: str = "base"

    kernel: ClassVar[bool] = False
    scale_option: ClassVar[bool] = False
    rotation_init: ClassVar[bool] = False
    saved_types: ClassVar[tuple] = ()
    #: the staged warm-up's step (see the module doc); None: the warm-up is the noise model's only
    warm_update: ClassVar[Any] = None

    @classmethod
    def build(cls, *, low_rank=None, scale: bool = True) -> TransformModel:
        """The model for ``register(transform=cls.name, low_rank=..., scale=...)``; the options
        a model does not have are ignored (``register`` has already refused them)."""
        return cls()

    @classmethod
    def default_starts(cls, noise: str) -> tuple:
        """Both starts (the lower final objective wins), except under isotropic noise, where
        every schedule is the same run unless the model is staged."""
        if noise == "isotropic" and cls.warm_update is None:
            return ("cold",)
        return ("cold", "isotropic")

    @property
    def staged(self) -> bool:
        return type(self).warm_update is not None

    def prepare(self, Y, y_weights, hyper) -> Any:
        return ()

    @abc.abstractmethod
    def init(self, Y, aux) -> Any: ...

    @abc.abstractmethod
    def apply(self, params, aux, Y): ...

    @abc.abstractmethod
    def update(self, params, aux, Y, X, stats, Sigma, noise, hyper): ...

    @abc.abstractmethod
    def export(self, params, aux, Y, hyper) -> Any: ...

    @abc.abstractmethod
    def apply_new(self, fitted, Z): ...

    @abc.abstractmethod
    def inverse_new(self, fitted, Z, iters: int = 20): ...

    def penalty(self, params, aux, hyper):
        return 0.0

    def init_candidates(self, params0, X, Y, x_weights, y_weights, kind="pca") -> list:
        """Initial states a start may begin from (``register(init=kind)``); [params0] here."""
        return [params0]

    def step(self, params, aux, Y, X, stats, Sigma, noise, hyper, warm=None):
        """The transform M-step the engine calls: ``update``, or ``warm_update`` while ``warm``
        (a traced bool; None when the run has no warm-up) is True."""
        if warm is None or not self.staged:
            return self.update(params, aux, Y, X, stats, Sigma, noise, hyper)
        return jax.lax.cond(warm,
                            lambda: self.warm_update(params, aux, Y, X, stats, Sigma, noise, hyper),
                            lambda: self.update(params, aux, Y, X, stats, Sigma, noise, hyper))

    def embed(self, params, aux, index, M: int) -> Any:
        """Parameters for the full model set of M points that reproduce the transform fitted on
        the model points ``Y[index]`` (``register(downsample=K, refine=n)``: the start of the
        full-resolution stage).  Parameters not tied to model points (rigid, affine) are
        returned unchanged."""
        return params

    def keep_points(self, tdata, Y, y_weights, index) -> Any:
        """The model's arrays (``hyper["transform_data"]``) for the kept model points
        ``Y[index]`` of ``register(downsample=K)``, from those of all M points ``Y``
        (normalised frame); ``tdata`` unchanged here (a model whose arrays are tied to the
        model points says what they become)."""
        return tdata

    def carry(self, fitted, Y, index, hyper):
        """(fitted, moved): the transform fitted on the kept points ``Y[index]`` of
        ``register(downsample=K)`` and every model point ``Y`` (M, d) moved by it.  Here
        ``apply_new`` evaluates the fit at every point; a model whose field lives on the model
        points (a geodesic kernel) carries it along its own structure instead."""
        return fitted, self.apply_new(fitted, Y)

    def parameters(self, fitted, frame) -> dict:
        return {}


class TransformSpec(abc.ABC):
    """A transform model together with the arrays it needs (``register(transform=spec)``).

    Required: ``transform_model() -> TransformModel`` (static, hashable) and
    ``transform_data(Y) -> pytree`` (the arrays, traced; raises ``ValueError`` when they do not
    fit the moving set Y).  Options the model fixes itself (``scale``) are not ``register``'s.
    """

    @abc.abstractmethod
    def transform_model(self) -> TransformModel: ...

    @abc.abstractmethod
    def transform_data(self, Y) -> Any: ...
