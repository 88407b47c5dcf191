"""The transform-model interface the EM engine runs.

A transform model is a frozen (hashable) dataclass -- a static option of the jitted engine -- with
pure methods on pytrees.  The engine never looks inside ``params`` or ``aux``:

* ``prepare(Y, y_weights, hyper) -> aux``: per-registration constants (e.g. the kernel G or its
  low-rank eigenpairs), computed once before the EM loop;
* ``init(Y, aux) -> params``: the identity transform;
* ``apply(params, aux, Y) -> T``: the transformed model points;
* ``penalty(params, aux, hyper) -> scalar``: the regulariser added to the negative log-likelihood;
* ``update(params, aux, Y, X, stats, Sigma, noise, hyper) -> params``: the M-step for the
  transform at fixed Sigma; it may use only the E-step statistics (P1, Pt1, PX, Np), X, Y and
  the fixed landmark statistics in ``hyper["lm"]`` (see :mod:`aniso_cpd_jax.landmarks`);
* ``update_at(..., warm)``: the step the engine calls; ``warm`` (a traced bool, None without a
  warm-up) is True during a start's warm-up phase.  Default: ``update``.  A *staged* model
  (``staged = True``) restricts itself during the warm-up (rigid+nonrigid: the similarity
  alone), so the state where its warm-up converged is not a candidate result;
* ``init_candidates(params0, X, Y, x_weights, y_weights) -> [params]``: initial states a start
  may begin from (``register(init="pca")``: principal-axes alignments for models with a
  rotation); the first is params0;
* ``export(params, aux, Y, hyper) -> fitted``: what ``apply_new`` needs for new points;
* ``apply_new(fitted, Z) -> T(Z)``: apply the fitted transform to new points (normalised frame);
* ``inverse_new(fitted, Z, iters) -> (Y, residual)``: points with T(Y) = Z (normalised frame) and
  the per-point residual |T(Y) - Z| (exact for rigid and affine, Newton's method otherwise);
* ``parameters(fitted, frame) -> dict``: named parameters mapped to the original frames (e.g.
  ``R, s, t`` for rigid, ``B, t`` for affine); empty where a transform has none to expose.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["TransformModel"]


@dataclass(frozen=True)
class TransformModel:
    name: str = "base"
    #: the warm-up phase restricts the transform itself (see ``update_at``)
    staged = False

    def prepare(self, Y, y_weights, hyper) -> Any:
        return ()

    def init(self, Y, aux) -> Any:
        raise NotImplementedError

    def apply(self, params, aux, Y):
        raise NotImplementedError

    def inverse_new(self, fitted, Z, iters: int = 20):
        raise NotImplementedError(f"{self.name}: no inverse transform")

    def penalty(self, params, aux, hyper):
        return 0.0

    def update(self, params, aux, Y, X, stats, Sigma, noise, hyper):
        raise NotImplementedError

    def init_candidates(self, params0, X, Y, x_weights, y_weights) -> list:
        """Initial states a start may begin from (``register(init=...)``); [params0] here."""
        return [params0]

    def update_at(self, params, aux, Y, X, stats, Sigma, noise, hyper, warm=None):
        return self.update(params, aux, Y, X, stats, Sigma, noise, hyper)

    def embed(self, params, aux, index, M: int) -> Any:
        """Parameters for the full model set of M points that reproduce the transform fitted on
        the model points ``Y[index]`` (``register(downsample=K, refine=n)``: the start of the
        full-resolution stage).  Parameters not tied to model points (rigid, affine) are
        returned unchanged."""
        return params

    def export(self, params, aux, Y, hyper) -> Any:
        raise NotImplementedError

    def apply_new(self, fitted, Z):
        raise NotImplementedError

    def parameters(self, fitted, frame) -> dict:
        return {}
