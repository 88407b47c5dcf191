"""The result of a registration and its saved form.

:class:`RegistrationResult` is what :func:`aniso_cpd_jax.register` returns: a pytree (it passes
through ``jit``, ``vmap`` and ``grad``) with the moved points, the noise covariance, the EM
diagnostics and the fitted transform, which maps new points both ways (``transform``,
``inverse_transform``).  :func:`save_result` / :func:`load_result` store it in one ``.npz``
file (arrays and a JSON header, no pickle) so that ``load_result(path).transform(Z)`` equals
``res.transform(Z)``; :func:`describe_result` is what ``aniso-cpd info FIT.npz`` prints.

This module depends on the transform models (to rebuild a saved one) and on :mod:`.io`'s safe
file writing; neither depends on it, and :mod:`.api` builds results from it.
"""

from __future__ import annotations

import dataclasses
import json
import numbers
from functools import partial
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .io import Outputs, PointFileError, _check_input, _ext, is_saved_result
from .transforms import SAVED_MODELS

__all__ = ["Frame", "RegistrationResult", "unpad_result", "save_result", "load_result",
           "is_saved_result", "describe_result", "STATUS_TEXT"]

RESULT_VERSION = 1


class Frame(eqx.Module):
    """Affine normalisation z_n = (z - mean) / scale for X and for Y (CPD MATLAB's cpd_normalize)."""

    x_mean: Array
    x_scale: Array
    y_mean: Array
    y_scale: Array


class RegistrationResult(eqx.Module):
    """Result of :func:`register` (a pytree: it passes through ``jit`` and ``vmap``).

    Attributes:
      moved: (M, d) T(Y), the moved model points, in X's frame.
      cov: (d, d) the estimated noise covariance Sigma, in X's frame.
      n_iter: number of EM iterations run.
      converged: whether the relative change of the objective fell below ``tol`` or below the
        run's rounding level (the largest increase of the objective seen; exact EM never
        increases it, so in float32 this ends a run whose changes have become rounding noise).
      objective: the objective E (negative log-likelihood plus penalty) at the returned
        parameters, in the normalised frame where ``normalize=True``.
      history: (max_iter,) E at the start of each iteration (NaN past ``n_iter``); non-increasing
        up to rounding (in float32 the last iterations may rise by the run's rounding level).
        With ``refine`` > 0: (refine,), the full-resolution stage's.
      status: 0 converged, 1 reached ``max_iter``, 2 stopped because an iteration went non-finite.
      start: index (into ``starts``) of the start whose result this is: the one with the lowest
        final objective.  ``start_name`` gives its name.
      start_objectives: (S,) final objective of every start (same frame as ``objective``).
      start_iters: (S,) EM iterations every start ran (``n_iter`` is the chosen one's).
      isotropic_fallback: True when the result is the isotropic (CPD) fit at the end of the
        ``"isotropic"`` start's warm-up, chosen by ``select="bic"`` because the anisotropic fits
        did not improve the objective by more than the price of their extra parameters;
        ``cov`` is then sigma^2 I (with ``refine`` > 0 it describes the kept points' stage,
        and ``cov`` is the full-resolution stage's fit of ``noise``'s model; after a coarse
        start, ``Starts(coarse=K)``, it describes the full-resolution stage, which re-runs the
        isotropic phase when the coarse choice was the fallback).
      fallback_objective: E of that isotropic fit (inf when no warm-up converged).
      y_index, x_index: with ``downsample``, the indices of the kept model / observed points
        (None otherwise).  ``P1``, ``PX`` and ``params`` then refer to the kept model points,
        ``Pt1`` to the kept observed points; ``moved`` is every model point mapped by the field.
        With ``refine`` > 0 they refer to all points (the full-resolution stage's).
      coarse_n_iter, coarse_objective: with ``downsample`` and ``refine`` > 0, or after a
        coarse start (``Starts(coarse=K)``, the default for two starts from 10 000 points),
        the EM iterations and the final objective of the kept points' stage (None otherwise);
        ``n_iter``, ``objective`` and ``history`` are then the full-resolution stage's, and
        ``start``, ``start_objectives`` and ``start_iters`` the kept points' starts.
      starts: the start names that ran (static), e.g. ``("cold", "isotropic")``.
      noise: the noise model's name (static), e.g. ``"anisotropic"``.
      P1: (M,) posterior mass of each model point at the returned parameters.
      Pt1: (N,) posterior mass of each observed point (1 - its outlier probability).
      params: the transform's own parameters (normalised frame), e.g. ``params.W`` for nonrigid.
      R, s, t: (rigid) rotation (det +1), scale and translation in the original frames:
        ``moved = s * Y @ R.T + t``.  B, t: (affine) ``moved = Y @ B.T + t``.  (rigid+nonrigid)
        R, s, t and V: ``moved = s * (Y + v(Y)) @ R.T + t``.
      V: (nonrigid, rigid+nonrigid) the displacement's kernel coefficients in Y's units,
        v(y) = sum_m exp(-|y - y_m|^2 / (2 (beta y_scale)^2)) V_m, centred on the (kept) model
        points (``Y[res.y_index]`` with ``downsample``, so V then has K rows; all M with
        ``refine`` > 0).  rigid+nonrigid:
        ``moved = s * (Y + v(Y)) @ R.T + t``; nonrigid: ``moved = x_mean + (x_scale / y_scale)
        * (Y - y_mean + v(Y))`` with ``res.frame`` (the same when ``normalize=False``).  With a
        rank-K kernel on more than 512 model points, ``transform`` evaluates the factor's own
        (Nystrom) extension on its pivot points, the fitted field at every model point; this
        sum over all model points agrees with it to the factor's truncation.
    """

    moved: Float[Array, "M d"]
    cov: Float[Array, "d d"]
    n_iter: Array
    converged: Array
    objective: Array
    history: Array
    status: Array
    P1: Float[Array, " M"]
    Pt1: Float[Array, " N"]
    PX: Float[Array, "M d"]
    params: Any
    fitted: Any
    frame: Frame
    start: Array
    start_objectives: Float[Array, " S"]
    start_iters: Array
    isotropic_fallback: Array
    fallback_objective: Array
    y_index: Any = None
    x_index: Any = None
    coarse_n_iter: Any = None
    coarse_objective: Any = None
    tmodel: Any = eqx.field(static=True, default=None)
    starts: tuple = eqx.field(static=True, default=("cold",))
    noise: str | None = eqx.field(static=True, default=None)

    def save(self, path) -> None:
        """Write this result to an ``.npz`` file; :func:`aniso_cpd_jax.load_result` reads it
        back (its ``transform`` then equals this one's)."""
        save_result(path, self)

    @property
    def start_name(self) -> str:
        """Name of the chosen start (needs a concrete ``start``, i.e. outside jit)."""
        return self.starts[int(self.start)]

    @property
    def noise_axes(self):
        """Eigen-decomposition of ``cov``: (standard deviations ascending, axes as columns)."""
        lam, U = jnp.linalg.eigh(self.cov)
        return jnp.sqrt(jnp.maximum(lam, 0.0)), U

    def _parameter(self, name):
        p = self.tmodel.parameters(self.fitted, self.frame)
        if name not in p:
            raise AttributeError(f"{name}: the {self.tmodel.name!r} transform has no parameter "
                                 f"{name!r} (it has {sorted(p) or 'none'})")
        return p[name]

    @property
    def R(self) -> Float[Array, "d d"]:
        """Rigid: rotation matrix (det +1), T(y) = s R y + t (rigid+nonrigid: s R (y + v(y)) + t)."""
        return self._parameter("R")

    @property
    def s(self) -> Array:
        """Rigid, rigid+nonrigid: scale factor in the original frames (1 with ``scale=False``)."""
        return self._parameter("s")

    @property
    def t(self) -> Float[Array, " d"]:
        """Rigid, affine, rigid+nonrigid: translation in X's frame."""
        return self._parameter("t")

    @property
    def V(self) -> Float[Array, "M d"]:
        """Non-rigid and rigid+nonrigid: the displacement's kernel coefficients in Y's units
        (see the class doc)."""
        return self._parameter("V")

    @property
    def U(self) -> Float[Array, "M d"]:
        """Geodesic-kernel fits (non-rigid and rigid+nonrigid): the fitted displacement of every
        model point in Y's units, moved = y + U (rigid+nonrigid: s R (y + U) + t), in the
        original frames."""
        return self._parameter("U")

    @property
    def B(self) -> Float[Array, "d d"]:
        """Affine: linear part, T(y) = B y + t."""
        return self._parameter("B")

    @property
    def b(self) -> Float[Array, " K"]:
        """Shape-model prior: the mode coefficients, T(y) = s R (y + sum_k b_k mode_k) + t."""
        return self._parameter("b")

    @property
    def mahalanobis(self) -> Array:
        """Shape-model prior: the fitted shape's Mahalanobis distance under the model,
        sqrt(sum_k b_k^2 / lambda_k)."""
        return self._parameter("mahalanobis")

    def correspondences(self) -> Float[Array, "M d"]:
        """Posterior-mean target of each model point, (PX)_m / P1_m, in X's frame.

        Rows with (numerically) no posterior mass are NaN.
        """
        P1 = self.P1[:, None]
        xbar = jnp.where(P1 > 0, self.PX / jnp.where(P1 > 0, P1, 1.0), jnp.nan)
        return xbar * self.frame.x_scale + self.frame.x_mean

    def transform(self, Z: Float[Array, "K d"]) -> Float[Array, "K d"]:
        """Apply the fitted transform to new points Z given in Y's frame; returns X's frame."""
        Z = jnp.asarray(Z, dtype=self.moved.dtype)
        if Z.ndim != 2 or Z.shape[1] != self.moved.shape[1]:
            raise ValueError(f"Z: expected shape (K, {self.moved.shape[1]}), got {Z.shape}")
        return _transform_impl(self.tmodel, self.fitted, self.frame, Z)


    def inverse_transform(self, Z: Float[Array, "K d"], *, iters: int = 20,
                          return_residual: bool = False):
        """Map points Z from X's frame back to Y's frame: the Y with ``transform(Y) = Z``.

        Exact for rigid and affine.  Non-rigid: Newton's method on y + v(y) = z per point
        (``iters`` steps from y = z - v(z), halving a step that does not lower the residual),
        which converges where the field is invertible (|grad v| < 1, i.e. no folding).
        return_residual: also return |transform(Y) - Z| per point (X's frame), to check it.
        """
        Z = jnp.asarray(Z, dtype=self.moved.dtype)
        if Z.ndim != 2 or Z.shape[1] != self.moved.shape[1]:
            raise ValueError(f"Z: expected shape (K, {self.moved.shape[1]}), got {Z.shape}")
        if isinstance(iters, bool) or not isinstance(iters, numbers.Integral) or iters < 1:
            raise ValueError(f"iters: must be a positive integer, got {iters!r}")
        Y, res = _inverse_impl(self.tmodel, self.fitted, self.frame, Z, iters=int(iters))
        return (Y, res) if return_residual else Y


# one compiled program per transform model, shapes and dtype (not one per call)
@partial(jax.jit, static_argnames=("tmodel",))
def _transform_impl(tmodel, fitted, f, Z):
    Zn = (Z - f.y_mean) / f.y_scale
    return tmodel.apply_new(fitted, Zn) * f.x_scale + f.x_mean


@partial(jax.jit, static_argnames=("tmodel", "iters"))
def _inverse_impl(tmodel, fitted, f, Z, iters):
    Yn, res = tmodel.inverse_new(fitted, (Z - f.x_mean) / f.x_scale, iters)
    return Yn * f.y_scale + f.y_mean, res * f.x_scale


def unpad_result(res: RegistrationResult, n_x: int, n_y: int) -> RegistrationResult:
    """Drop padding rows from one (unbatched) result: arrays whose leading axis is the padded M or
    N (moved, P1, PX, Pt1, and the transform's per-point parameters) are cut to n_y / n_x."""
    M = res.moved.shape[0]
    N = res.Pt1.shape[0]

    def cut_m(a):
        return a[:n_y] if hasattr(a, "ndim") and a.ndim >= 1 and a.shape[0] == M else a

    return eqx.tree_at(
        lambda r: (r.moved, r.P1, r.PX, r.Pt1, r.params, r.fitted),
        res,
        (res.moved[:n_y], res.P1[:n_y], res.PX[:n_y], res.Pt1[:n_x] if N else res.Pt1,
         jax.tree_util.tree_map(cut_m, res.params), jax.tree_util.tree_map(cut_m, res.fitted)),
        is_leaf=lambda x: x is None,
    )


# ---------------------------------------------------------------------------------------------
# saved registrations
# ---------------------------------------------------------------------------------------------

def _pack(prefix, x, arrays, meta):
    if x is None:
        meta[prefix] = {"kind": "none"}
    elif isinstance(x, tuple) and hasattr(x, "_fields"):
        meta[prefix] = {"kind": "namedtuple", "cls": type(x).__name__, "fields": list(x._fields)}
        for f in x._fields:
            _pack(f"{prefix}.{f}", getattr(x, f), arrays, meta)
    else:
        arrays[prefix] = np.asarray(x)
        meta[prefix] = {"kind": "array"}


def _namedtuples():
    """The pytree classes of every registered model's parameters, by name."""
    return {c.__name__: c for m in SAVED_MODELS.values() for c in m.saved_types}


def _unpack(prefix, arrays, meta, classes):
    m = meta[prefix]
    if m["kind"] == "none":
        return None
    if m["kind"] == "namedtuple":
        cls = classes[m["cls"]]
        return cls(**{f: _unpack(f"{prefix}.{f}", arrays, meta, classes) for f in m["fields"]})
    return jnp.asarray(arrays[prefix])


def save_result(path, res, *, meta: dict | None = None) -> None:
    """Store a :class:`~aniso_cpd_jax.RegistrationResult` in an ``.npz`` file (no pickle).

    meta: JSON-serialisable facts to keep with it (the command line stores its input files and
    options there; ``aniso-cpd info`` and :func:`describe_result` show them).  Written to a
    temporary file in the same folder and renamed when complete.
    """
    if not isinstance(res, RegistrationResult):
        raise TypeError(f"save_result: expected a RegistrationResult, got {type(res).__name__}")
    p = Path(path)
    if p.suffix.lower() != ".npz":
        raise PointFileError(f"{path}: a saved registration is an .npz file")
    arrays, fields = {}, {}
    for f in dataclasses.fields(res):
        if f.name in ("tmodel", "starts", "noise"):
            continue
        v = getattr(res, f.name)
        if f.name == "frame":
            for g in dataclasses.fields(v):
                _pack(f"frame.{g.name}", getattr(v, g.name), arrays, fields)
        else:
            _pack(f.name, v, arrays, fields)
    tm = res.tmodel
    header = {"version": RESULT_VERSION, "fields": fields, "starts": list(res.starts),
              "noise": res.noise,
              "tmodel": {"cls": type(tm).__name__, "options": dataclasses.asdict(tm)},
              "meta": dict(meta or {})}
    try:
        blob = json.dumps(header).encode()
    except TypeError as e:
        raise TypeError(f"save_result: meta must be JSON-serialisable ({e})") from None
    arrays["__header__"] = np.frombuffer(blob, dtype=np.uint8)
    try:
        with Outputs() as out:
            np.savez(out.stage(p), **arrays)
    except OSError as e:
        raise PointFileError(f"{path}: cannot write ({e.strerror or e})") from None


def _read_saved(path):
    p = Path(path)
    _check_input(p)
    if not is_saved_result(p):
        kind = "an .npz of other arrays" if _ext(p) == ".npz" else f"a {p.suffix or 'plain'} file"
        raise PointFileError(f"{path}: not a saved registration ({kind}; a saved registration "
                             f"is the .npz that --save-result or RegistrationResult.save wrote)")
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.keys()}
        header = json.loads(bytes(arrays.pop("__header__")).decode())
    except Exception as e:  # noqa: BLE001
        raise PointFileError(f"{path}: a damaged saved registration ({type(e).__name__})") from None
    if header.get("version") != RESULT_VERSION:
        raise PointFileError(f"{path}: saved by an incompatible version ({header.get('version')})")
    return arrays, header


def load_result(path):
    """Read a registration written by :func:`save_result` / ``RegistrationResult.save``."""
    arrays, header = _read_saved(path)
    meta, classes = header["fields"], _namedtuples()
    tms = {c.__name__: c for c in SAVED_MODELS.values()}
    tm = header["tmodel"]
    tmodel = tms[tm["cls"]](**tm["options"])
    names = {k.split(".")[0] for k in meta}
    vals = {n: _unpack(n, arrays, meta, classes) for n in names if n != "frame"}
    frame = Frame(**{g.name: _unpack(f"frame.{g.name}", arrays, meta, classes)
                     for g in dataclasses.fields(Frame)})
    return RegistrationResult(frame=frame, tmodel=tmodel, starts=tuple(header["starts"]),
                              noise=header.get("noise"), **vals)


STATUS_TEXT = {0: "converged", 1: "stopped at the iteration limit (max_iter) before converging",
               2: "stopped: an iteration produced NaN or inf and was rejected"}


def describe_result(path) -> str:
    """A readable summary of a saved registration: the model, the noise covariance and its
    axes, iterations and convergence, the sizes and the stored options (what ``aniso-cpd info
    FIT.npz`` prints)."""
    res = load_result(path)
    meta = _read_saved(path)[1].get("meta", {})
    f = lambda a: np.array2string(np.asarray(a, dtype=float), precision=6,  # noqa: E731
                                  suppress_small=False)
    tm = res.tmodel
    kern = ""
    if getattr(tm, "low_rank", "none") != "none":
        kern = ", exact kernel" if tm.low_rank is None else f", rank-{tm.low_rank} kernel"
    M, d = np.asarray(res.moved).shape
    N = np.asarray(res.Pt1).shape[0]
    std, axes = (np.asarray(a, dtype=float) for a in res.noise_axes)
    st = int(res.status)
    out = [f"{path}: a saved registration (aniso_cpd_jax)",
           f"  transform   {tm.name}{kern}",
           f"  noise model {res.noise or 'not recorded'}",
           f"  points      {M} moving (model), {N} fixed, dimension {d}"
           + ("" if res.y_index is None else
              f"; {len(np.asarray(res.y_index))} moving points registered, the rest mapped")]
    out.append(f"  iterations  {int(res.n_iter)}"
               + ("" if res.coarse_n_iter is None else
                  f" at full resolution after {int(res.coarse_n_iter)} on the subsample")
               + f"; {STATUS_TEXT.get(st, f'status {st}')}")
    objs = ", ".join(f"{n} {float(e):.8g}" for n, e in zip(res.starts, np.asarray(
        res.start_objectives)))
    out.append(f"  start       '{res.start_name}' chosen (objectives: {objs})"
               + ("; the isotropic (CPD) fit kept: the anisotropic one did not pay for its "
                  "parameters" if bool(res.isotropic_fallback) else ""))
    out.append(f"  objective   {float(res.objective):.10g}")
    out.append(f"  noise std   {f(std)} (ascending, fixed set's units)")
    for k in range(d - 1, -1, -1):
        out.append(f"    axis {k}    {f(axes[:, k])}  std {std[k]:.6g}")
    out.append("  Sigma       " + f(res.cov).replace("\n", "\n              "))
    params = tm.parameters(res.fitted, res.frame)  # what the model exposes (V is per point)
    for key, label in (("s", "scale s"), ("R", "rotation R"), ("B", "B"), ("t", "t")):
        if key in params:
            val = np.asarray(params[key], dtype=float)
            text = f"{float(val):.8g}" if val.ndim == 0 else f(val)
            out.append(f"  {label:<11} " + text.replace("\n", "\n              "))
    for key, val in meta.items():
        if isinstance(val, dict):
            out.append(f"  {key}:")
            out += [f"    {k:<14} {v}" for k, v in val.items()]
        else:
            out.append(f"  {key:<11} {val}")
    return "\n".join(out)
