"""Rigid (similarity) transform: T = s R Y + t, R in SO(d), s > 0.

Row convention: row m of T is s R y_m + t.  (pycpd writes TY = s Y R_p + t with R_p = R^T.)

M-step at fixed posteriors and fixed Sigma (Omega = Sigma^-1).  With the weighted means
mu_x = X^T Pt1 / Np, mu_y = Y^T P1 / Np and the centred moments

    A   = sum_mn p_mn (x_n - mu_x)(y_m - mu_y)^T      (d x d),
    Syy = sum_m P1_m (y_m - mu_y)(y_m - mu_y)^T      (d x d),

the surrogate reduces to  Q = 1/2 tr(Omega Sxx) + q(R, s),  q = -s a(R) + 1/2 s^2 b(R),
a = tr(R^T Omega A), b = tr(R^T Omega R Syy), and t = mu_x - s R mu_y for any Omega.

* Isotropic Sigma (the noise model's ``shared_shift``): b does not depend on R, so R is CPD's
  closed-form Procrustes solution R = U diag(1, .., det(U V^T)) V^T of A = U S V^T (det R = +1,
  never a reflection) and s = tr(A^T R) / tr(Syy).
* Anisotropic Sigma: no closed form for R.  s(R) = max(a/b, 0) is closed form, so R minimises the
  reduced function q(R, s(R)) on SO(d).  Warm-started from the previous R (or the Procrustes
  solutions of A and Omega A, whichever is best), a fixed number of inner iterations each proposes

  - a majorise-minimise step: since Syy (x) Omega <= lam_max(Omega) Syy (x) I and tr(R^T R Syy)
    is constant on SO(d), q(., s) is majorised by a function linear in R whose minimiser is the
    Procrustes solution of  s Omega A + s^2 (lam_max I - Omega) R Syy  (never increases q);
  - a Riemannian Newton step on SO(d): R cay(K(w)) with the Cayley retraction (second order, so
    the Hessian of w -> q(R cay(K(w))) at 0 is the Riemannian Hessian), the Hessian made positive
    definite by taking absolute eigenvalues;

  and keeps the best of {current, MM, Newton}: q never increases across the inner iterations, so
  the M-step (and EM) stays monotone.  The loop has a static trip count (``lax.fori_loop``),
  so the step is jittable and vmappable.  Derivatives (forward and reverse) are those of the
  argmin by the implicit function theorem (a ``custom_jvp``: one Newton step's tangent at the
  solution), not of the iterations.

Per-point metrics (known per-point covariances: ``stats.PA`` / ``stats.PAX`` set, landmarks folded
in): the step minimises Q = 1/2 sum_m t_m^T PA_m t_m - t_m^T PAX_m exactly.  The translation is
eliminated in closed form, leaving the same q(R, s) with b(R) = vec(R)^T H vec(R) for a general
d^2 x d^2 PSD H (:func:`_metric_quad`); the rotation solver works on that form throughout (the
single-Sigma problem is H = Omega (x) Syy), and on this path it is always used, as b depends on R
even for isotropic Sigma.

``scale=False`` fixes s to ``hyper["scale_ratio"]`` (y_scale / x_scale: 1 in the original frames
when ``register`` normalises X and Y separately; 1 when it does not).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ..landmarks import fold_landmarks
from ..options import PARTIAL_ANCHORS
from .base import TransformModel

__all__ = ["Rigid", "RigidParams", "procrustes", "rigid_moments", "rigid_rotation_step",
           "cayley", "principal_alignments", "rotation_candidates",
           "partial_regions", "partial_candidates", "pose_candidates"]


class RigidParams(NamedTuple):
    R: jax.Array  # (d, d) rotation, det +1
    s: jax.Array  # () scale
    t: jax.Array  # (d,) translation


def procrustes(A):
    """argmax_{R in SO(d)} tr(R^T A): U diag(1, .., 1, det(U V^T)) V^T (never a reflection)."""
    U, _, Vt = jnp.linalg.svd(A)
    d = A.shape[-1]
    c = jnp.sign(_det(U @ Vt))
    c = jnp.where(c == 0, 1.0, c)
    D = jnp.ones((d,), A.dtype).at[d - 1].set(c)
    return (U * D[None, :]) @ Vt


def _skew_basis(d):
    iu = np.triu_indices(d, 1)
    k = len(iu[0])
    E = np.zeros((k, d, d))
    E[np.arange(k), iu[0], iu[1]] = 1.0
    E[np.arange(k), iu[1], iu[0]] = -1.0
    return E


def _det(A):
    """det for small d in closed form (no LU), else jnp.linalg.det."""
    d = A.shape[-1]
    if d == 1:
        return A[0, 0]
    if d == 2:
        return A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    if d == 3:
        return jnp.dot(A[0], jnp.cross(A[1], A[2]))
    return jnp.linalg.det(A)


def skew(w, d):
    """The skew-symmetric d x d matrix whose strict upper triangle (row-major) is w."""
    return jnp.tensordot(w, jnp.asarray(_skew_basis(d), w.dtype), 1)


def cayley(K):
    """Cayley retraction (I - K/2)^-1 (I + K/2): skew K -> SO(d) (det +1 for every K)."""
    return jnp.eye(K.shape[0], dtype=K.dtype) + _cayley_minus_eye(K)


def principal_alignments(X, Y, x_weights, y_weights):
    """(mu_x, mu_y, [R]): the rotations (det +1) taking Y's principal axes onto X's, one per
    choice of the axes' signs (2^(d-1)), and the weighted means.  Starting points for rotations
    far outside EM's basin (``register(init="pca")``); no derivative (a start needs none)."""
    sg = jax.lax.stop_gradient
    d = X.shape[1]

    def axes(A, w):
        n = jnp.sum(w)
        mu = (w @ A) / n
        C = (A - mu).T @ ((A - mu) * w[:, None]) / n
        return mu, jnp.linalg.eigh(0.5 * (C + C.T))[1]

    mx, Ux = axes(sg(X), sg(x_weights))
    my, Uy = axes(sg(Y), sg(y_weights))
    dd = _det(Ux) * _det(Uy)
    Rs = []
    for signs in itertools.product((1.0, -1.0), repeat=d - 1):
        last = dd * float(np.prod(signs))
        D = jnp.concatenate([jnp.asarray(signs, X.dtype), last[None]])
        Rs.append((Ux * D[None, :]) @ Uy.T)
    return mx, my, Rs


def rotation_candidates(params0, X, Y, x_weights, y_weights):
    """params0 and params0 moved by each principal-axes alignment (R, and t matching the means)."""
    mx, my, Rs = principal_alignments(X, Y, x_weights, y_weights)
    return [params0] + [params0._replace(R=R, t=mx - params0.s * (R @ my)) for R in Rs]


def partial_regions(X, Y, x_weights, y_weights, n_anchors: int):
    """Where a partial X may lie on Y: (mu_x, rms_x, centres (K, d), rms (K,)).

    K = ``n_anchors`` anchor points spread over Y by farthest-point sampling (from the point
    nearest Y's weighted mean); region k is anchor k's n nearest points of Y, n the smaller
    number of points of positive weight in X and Y (a scan sampled as densely as the model
    covers as many of its points as it has), with its weighted centroid and RMS radius;
    mu_x, rms_x are X's.  No derivative (a start needs none); one loop, no unrolling."""
    sg = jax.lax.stop_gradient
    X, Y, xw, yw = sg(X), sg(Y), sg(x_weights), sg(y_weights)
    live = yw > 0
    n = jnp.minimum(jnp.sum(live), jnp.sum(xw > 0))
    mx = (xw @ X) / jnp.sum(xw)
    rx = jnp.sqrt((xw @ jnp.sum((X - mx) ** 2, axis=1)) / jnp.sum(xw))
    my = (yw @ Y) / jnp.sum(yw)
    far = jnp.asarray(jnp.inf, Y.dtype)
    sq = lambda j: jnp.where(live, jnp.sum((Y - Y[j]) ** 2, axis=1), far)  # noqa: E731
    first = jnp.argmin(jnp.where(live, jnp.sum((Y - my) ** 2, axis=1), far))

    def pick(k, carry):
        idx, dmin = carry
        j = jnp.argmax(jnp.where(live, dmin, -1.0)).astype(jnp.int32)
        return idx.at[k].set(j), jnp.minimum(dmin, sq(j))

    idx0 = jnp.zeros((n_anchors,), jnp.int32).at[0].set(first.astype(jnp.int32))
    idx, _ = lax.fori_loop(1, n_anchors, pick, (idx0, sq(first)))

    def region(j):
        d2 = sq(j)
        w = jnp.where(d2 <= jnp.sort(d2)[n - 1], yw, 0.0)
        c = (w @ Y) / jnp.sum(w)
        return c, jnp.sqrt((w @ jnp.sum((Y - c) ** 2, axis=1)) / jnp.sum(w))

    cs, rs = jax.vmap(region)(idx)
    return mx, rx, cs, rs


def partial_candidates(params0, X, Y, x_weights, y_weights, *, scale: bool):
    """params0 and, per region of :func:`partial_regions`, params0 moved so that the region
    lands on X: its centroid onto X's and, with ``scale``, its RMS radius onto X's (the
    rotation kept).  For a partial X, whose centroid and size are not Y's."""
    mx, rx, cs, rs = partial_regions(X, Y, x_weights, y_weights, PARTIAL_ANCHORS)
    out = [params0]
    for k in range(PARTIAL_ANCHORS):
        s = params0.s * rx / jnp.maximum(rs[k], jnp.finfo(rs.dtype).tiny) if scale else params0.s
        out.append(params0._replace(s=s, t=mx - s * (params0.R @ cs[k])))
    return out


def pose_candidates(kind: str, params0, X, Y, x_weights, y_weights, *, scale: bool):
    """The initial states of ``register(init=kind)`` for a model with a similarity (R, s, t):
    ``"pca"`` principal-axes rotations, ``"partial"`` placements over parts of Y."""
    if kind == "partial":
        return partial_candidates(params0, X, Y, x_weights, y_weights, scale=scale)
    return rotation_candidates(params0, X, Y, x_weights, y_weights)


def _precision(Sigma):
    """Omega = Sigma^-1 (through the Cholesky factor)."""
    L = jnp.linalg.cholesky(0.5 * (Sigma + Sigma.T))
    Li = jax.scipy.linalg.solve_triangular(L, jnp.eye(L.shape[0], dtype=L.dtype), lower=True)
    return Li.T @ Li


def rigid_moments(X, Y, stats):
    """(mu_x, mu_y, A, Syy, Sxx) of the rigid / affine M-step, evaluated on centred data."""
    Np = stats.Np
    mux = (stats.Pt1 @ X) / Np
    muy = (stats.P1 @ Y) / Np
    Yh = Y - muy
    Xh = X - mux
    PXc = stats.PX - stats.P1[:, None] * mux[None, :]
    A = PXc.T @ Yh
    Syy = Yh.T @ (stats.P1[:, None] * Yh)
    Sxx = Xh.T @ (stats.Pt1[:, None] * Xh)
    return mux, muy, A, 0.5 * (Syy + Syy.T), 0.5 * (Sxx + Sxx.T)


class _Quad(NamedTuple):
    """The rotation subproblem's data: q(R, s) = -s a(R) + s^2 b(R) / 2 with
    a(R) = <R, At> and b(R) = v^T H v + c, v = vec(R) (row-major), H symmetric PSD (d^2 x d^2).

    ``G`` (d^2 x d^2, no derivative) is the majorise-minimise step's bound: G - H is PSD and
    v^T G v is constant on SO(d) (e.g. G = lam I, or G = I (x) S, as v^T (I (x) S) v =
    tr(R^T R S) = tr S), so b(R) <= const - v^T (G - H) v, whose concave part is majorised by its
    tangent.  Built by :func:`_pair_quad` (sums of tr(R^T Om_p R S_p): a single Sigma, landmarks)
    or :func:`_metric_quad` (per-point metrics PA_m)."""

    At: jax.Array  # (d, d)
    H: jax.Array  # (d^2, d^2)
    G: jax.Array  # (d^2, d^2)
    c: jax.Array  # ()


def _pair_quad(At, Oms, Ss, c):
    """:class:`_Quad` with b(R) = sum_p tr(R^T Om_p R S_p) + c (Om_p, S_p symmetric PSD):
    tr(R^T Om R S) = v^T (Om (x) S) v in row-major vec, and Om (x) S <= lam_max(Om) I (x) S."""
    d = At.shape[0]
    eye = jnp.eye(d, dtype=At.dtype)
    H = sum(jnp.kron(Om, S) for Om, S in zip(Oms, Ss))
    sg = lax.stop_gradient
    G = sum(jnp.linalg.eigvalsh(sg(Om))[-1] * jnp.kron(eye, sg(S)) for Om, S in zip(Oms, Ss))
    return _Quad(At=At, H=0.5 * (H + H.T), G=G, c=jnp.asarray(c, At.dtype))


def _sym(A):
    return 0.5 * (A + jnp.swapaxes(A, -1, -2))


def _trace_mean(PA, Y):
    """The mean of Y weighted by tr(PA_m) (the centre of the per-point-metric M-steps)."""
    w = jnp.trace(PA, axis1=1, axis2=2)
    W = jnp.sum(w)
    return (w @ Y) / jnp.where(W > 0, W, 1.0)


class _MetricData(NamedTuple):
    """The rigid per-point-metric problem with the translation eliminated (:func:`_metric_quad`):
    t(R, s) = tb - s mat(Jt) vec(R) - s R c."""

    q: _Quad
    c: jax.Array  # (d,) the centre of Y
    tb: jax.Array  # (d,) Abar^-1 bbar
    Jt: jax.Array  # (d, d^2) Abar^-1 J
    A_iso: jax.Array  # (d, d) cross-moment of the per-point targets (a starting rotation)


def _metric_quad(PA, PAX, Y):
    """The rotation subproblem of  Q = 1/2 sum_m t_m^T PA_m t_m - t_m^T PAX_m,  t_m = s R y_m + t.

    With y'_m = y_m - c, t' = t + s R c, Abar = sum_m PA_m, bbar = sum_m PAX_m and
    J = sum_m PA_m (x) y'_m^T (so sum_m PA_m R y'_m = J v, v = vec(R) row-major), Q is minimised
    over t' by t' = Abar^-1 (bbar - s J v), leaving Q = q(R, s) + const with
    At = mat(vec(sum_m PAX_m y'_m^T) - J^T Abar^-1 bbar) and
    H = sum_m PA_m (x) y'_m y'_m^T - J^T Abar^-1 J (a Schur complement of a PSD matrix: PSD).
    The MM bound is G = I (x) sum_m lam_max(PA_m) y'_m y'_m^T (>= the first term of H, so
    G - H >= 0); for PA_m = P1_m Omega it is the single-Sigma bound lam_max(Omega) I (x) Syy.
    """
    M, d = Y.shape
    dt = Y.dtype
    PA = _sym(PA)
    c = _trace_mean(PA, Y)
    Yc = Y - c
    Abar = _sym(jnp.sum(PA, axis=0))
    bbar = jnp.sum(PAX, axis=0)
    J = jnp.einsum("mij,mk->ijk", PA, Yc).reshape(d, d * d)
    H0 = jnp.einsum("mij,mk,ml->ikjl", PA, Yc, Yc).reshape(d * d, d * d)
    cf = jax.scipy.linalg.cho_factor(Abar, lower=True)
    Jt = jax.scipy.linalg.cho_solve(cf, J)
    tb = jax.scipy.linalg.cho_solve(cf, bbar)
    H = _sym(H0 - J.T @ Jt)
    At = (PAX.T @ Yc).reshape(-1) - J.T @ tb
    sg = lax.stop_gradient
    lam = jnp.linalg.eigvalsh(sg(PA))[:, -1]
    G = jnp.kron(jnp.eye(d, dtype=dt), sg(Yc).T @ (lam[:, None] * sg(Yc)))
    # starting rotation: Procrustes of the cross-moment of the per-point targets
    # x^_m = PA_m^-1 PAX_m weighted by tr(PA_m) / d (for PA_m = P1_m Omega: prop. to A, the
    # single-Sigma M-step's start); no derivative; the ridge keeps a point with PA_m = 0
    # (and so PAX_m = 0) at weight 0 instead of 0/0
    w = jnp.trace(sg(PA), axis1=1, axis2=2) / d
    ridge = (1e-12 * w + jnp.finfo(dt).tiny)[:, None, None] * jnp.eye(d, dtype=dt)
    xh = jnp.linalg.solve(sg(PA) + ridge, sg(PAX)[:, :, None])[:, :, 0]
    A_iso = sg((w[:, None] * xh).T @ Yc)
    q = _Quad(At=At.reshape(d, d), H=H, G=G, c=jnp.zeros((), dt))
    return _MetricData(q=q, c=c, tb=tb, Jt=Jt, A_iso=A_iso)


def _ab(R, q: _Quad):
    """a = <R, At>, b = v^T H v + c."""
    v = R.reshape(-1)
    return jnp.sum(R * q.At), v @ (q.H @ v) + q.c


def _s_of(a, b, scale, s_fixed):
    if not scale:
        return s_fixed + jnp.zeros_like(a)
    bpos = b > 0
    return jnp.where(bpos, jnp.maximum(a, 0.0) / jnp.where(bpos, b, 1.0), 0.0)


def _q_of(a, b, scale, s_fixed):
    """q(R, s(R)) = -s a + s^2 b / 2 (s = s(R) with ``scale``, else s_fixed)."""
    s = _s_of(a, b, scale, s_fixed)
    return -s * a + 0.5 * s * s * b


def _dq(R, dR, q: _Quad, scale, s_fixed):
    """q(R + dR) - q(R), evaluated from dR without cancellation (accurate for tiny steps)."""
    a, b = _ab(R, q)
    v, dv = R.reshape(-1), dR.reshape(-1)
    da = jnp.sum(dR * q.At)
    db = (2.0 * v + dv) @ (q.H @ dv)
    if not scale:
        return -s_fixed * da + 0.5 * s_fixed * s_fixed * db
    a1, b1 = a + da, b + db
    both = (a > 0) & (a1 > 0) & (b > 0) & (b1 > 0)
    # -1/2 [a1^2/b1 - a^2/b] = -1/2 (2 a b da + b da^2 - a^2 db) / (b b1)
    exact = -0.5 * (2.0 * a * b * da + b * da * da - a * a * db) / jnp.where(both, b * b1, 1.0)
    return jnp.where(both, exact, _q_of(a1, b1, scale, s_fixed) - _q_of(a, b, scale, s_fixed))


def _grad_hess(R, q: _Quad, scale, s_fixed):
    """Gradient and Hessian at w = 0 of w -> q(R J(w)), J = I + K + K^2/2, K = sum_k w_k E_k.

    (Those of any second-order retraction, i.e. the Riemannian gradient and Hessian of q on SO(d)
    in the body frame.)  With Ma = R^T At, P = R^T mat(H v) and F_k = vec(R E_k):
    a_k = <E_k, Ma>, a_kl = <E_k E_l + E_l E_k, Ma> / 2, b_k = 2 <E_k, P>,
    b_kl = 2 F_k^T H F_l + <E_k E_l + E_l E_k, P>, composed with q = -s a + s^2 b / 2 (s fixed)
    or q = -a^2 / (2 b) (s = a / b).
    """
    d = R.shape[0]
    E = _skew_basis(d)
    k = E.shape[0]
    dt = R.dtype
    Ef = jnp.asarray(E.reshape(k, d * d), dt)  # row-major vec(E_k)
    EE = np.einsum("kij,ljm->klim", E, E)
    EEs = jnp.asarray((EE + EE.transpose(1, 0, 2, 3)).reshape(k * k, d * d), dt)
    Ma = R.T @ q.At
    P = R.T @ (q.H @ R.reshape(-1)).reshape(d, d)
    F = jnp.kron(R, jnp.eye(d, dtype=dt)) @ Ef.T  # (d^2, k): vec(R X) = (R (x) I) vec(X)
    a1 = Ef @ Ma.reshape(-1)
    a2 = 0.5 * (EEs @ Ma.reshape(-1)).reshape(k, k)
    b1 = 2.0 * (Ef @ P.reshape(-1))
    b2 = 2.0 * (F.T @ q.H @ F) + (EEs @ P.reshape(-1)).reshape(k, k)
    a0, b0 = jnp.trace(Ma), jnp.trace(P) + q.c
    if scale:
        ok = (a0 > 0) & (b0 > 0)
        bb = jnp.where(ok, b0, 1.0)
        s = jnp.where(ok, a0 / bb, 0.0)
        qa, qb = -s, 0.5 * s * s
        H2 = (-1.0 / bb) * jnp.outer(a1, a1) + (s / bb) * (jnp.outer(a1, b1) + jnp.outer(b1, a1)) \
            - (s * s / bb) * jnp.outer(b1, b1)
        H2 = jnp.where(ok, H2, 0.0)
    else:
        s = s_fixed
        qa, qb = -s, 0.5 * s * s
        H2 = 0.0
    g = qa * a1 + qb * b1
    H = qa * a2 + qb * b2 + H2
    return g, 0.5 * (H + H.T)


def _newton_step(R, q: _Quad, scale, s_fixed):
    """dR of one Riemannian Newton step from R (Cayley retraction, body frame).

    The step is R cay(K) - R = R (I - K/2)^-1 K with K = K(-H^-1 g) (:func:`_grad_hess`); the
    Hessian is made positive definite by taking absolute eigenvalues, and carries no derivative
    (at a stationary point the derivative of the step is -H^-1 dg whatever H's derivative is).
    """
    d = R.shape[0]
    g, H = _grad_hess(R, q, scale, s_fixed)
    h, V = jnp.linalg.eigh(lax.stop_gradient(H))
    ha = jnp.abs(h)
    ha = jnp.maximum(ha, 1e-12 * jnp.max(ha) + jnp.finfo(R.dtype).tiny)
    K = skew(-V @ ((V.T @ g) / ha), d)
    return R @ _cayley_minus_eye(K)


def _cayley_minus_eye(K):
    """cay(K) - I = (I - K/2)^-1 K; closed form for d <= 3, where M^3 = -(|M|_F^2 / 2) M
    for skew M = K/2, so (I - M)^-1 = I + (M + M^2) / (1 + |M|_F^2 / 2)."""
    d = K.shape[0]
    if d > 3:
        return jnp.linalg.solve(jnp.eye(d, dtype=K.dtype) - 0.5 * K, K)
    M = 0.5 * K
    inv = jnp.eye(d, dtype=K.dtype) + (M + M @ M) / (1.0 + 0.5 * jnp.sum(M * M))
    return inv @ K


def _solve_rotation(R0, q: _Quad, scale, s_fixed, n_inner, starts):
    d = R0.shape[0]
    k = d * (d - 1) // 2
    L = q.G - q.H  # PSD
    qR = lambda R: _q_of(*_ab(R, q), scale, s_fixed)  # noqa: E731

    def best(R, steps):
        """The best of R and R + dR for dR in steps (ties -> R)."""
        dqs = jnp.stack([jnp.zeros((), R0.dtype)] + [_dq(R, dR, q, scale, s_fixed)
                                                     for dR in steps])
        dqs = jnp.where(jnp.isfinite(dqs), dqs, jnp.inf)
        i = jnp.argmin(dqs)
        dR = jnp.stack([jnp.zeros_like(R)] + list(steps))[i]
        return R + dR, dqs[i]

    R, _ = best(R0, [Rs - R0 for Rs in starts])
    qv = qR(R)
    trace = jnp.zeros((n_inner + 1,), R0.dtype) + qv
    if k == 0:
        return R, trace

    def body(i, carry):
        R, qv, trace = carry
        s = _s_of(*_ab(R, q), scale, s_fixed)
        # majorise-minimise step: b(R) = v^T G v - v^T L v + c with v^T G v constant on SO(d)
        # and L = G - H >= 0; the concave part -v^T L v is majorised by its tangent at the
        # current R, leaving a function linear in R
        lin = s * q.At + s * s * (L @ R.reshape(-1)).reshape(d, d)
        R_mm = procrustes(lin)
        dR_nt = _newton_step(R, q, scale, s_fixed)
        R, dq = best(R, [R_mm - R, dR_nt])
        qv = qv + dq
        return R, qv, trace.at[i + 1].set(qv)

    R, qv, trace = lax.fori_loop(0, n_inner, body, (R, qv, trace))
    # re-project onto SO(d) (removes the rounding drift of R + dR)
    return procrustes(R), trace


def rigid_rotation_step(R0, Om, A, Syy, *, scale: bool, s_fixed, n_inner: int = 8):
    """Minimise q(R, s) over R in SO(d) (and s when ``scale``) for a general SPD Omega.

    Returns (R, s, trace) where trace (n_inner + 1,) holds q(R, s(R)) after the start-point
    selection and after each inner iteration.  A candidate is accepted only if it does not
    increase q, judged by q(R + dR) - q(R) evaluated from dR (no cancellation), so the trace is
    non-increasing and Newton steps keep being accepted down to a gradient at rounding level.

    Derivatives (a ``custom_jvp``; reverse mode by transposition): the iterations themselves are
    not differentiated (candidate selection, SVDs of possibly degenerate matrices).  The tangent
    of R is that of one Newton step taken from the solution: at a stationary point that is exactly
    the implicit-function derivative of the argmin, dR = R K(-H^-1 dg); R0 gets no derivative.
    """
    Om = 0.5 * (Om + Om.T)
    q = _pair_quad(Om @ A, [Om], [Syy], 0.0)
    return _rotation_step(R0, q, [procrustes(A), procrustes(Om @ A)], scale=scale,
                          s_fixed=s_fixed, n_inner=n_inner)


def _rotation_step(R0, q: _Quad, starts, *, scale: bool, s_fixed, n_inner: int):
    """:func:`rigid_rotation_step` for a general :class:`_Quad` (``starts``: candidate starting
    rotations besides R0)."""
    s_fixed = jnp.asarray(s_fixed, R0.dtype)
    R, trace = _rotation(R0, q, jnp.stack(starts), s_fixed, scale, n_inner)
    return R, _s_of(*_ab(R, q), scale, s_fixed), trace


@partial(jax.custom_jvp, nondiff_argnums=(4, 5))
def _rotation(R0, q, starts, s_fixed, scale, n_inner):
    return _solve_rotation(R0, q, scale, s_fixed, n_inner, list(starts))


@_rotation.defjvp
def _rotation_jvp(scale, n_inner, primals, tangents):
    """Tangent of the argmin: that of one Newton step from the solution (IFT, see above)."""
    R0, q, starts, s_fixed = primals
    _, dq, _, ds = tangents
    R, trace = _rotation(R0, q, starts, s_fixed, scale, n_inner)
    if R0.shape[0] == 1:
        return (R, trace), (jnp.zeros_like(R), jnp.zeros_like(trace))
    step = lambda q, s: _newton_step(R, q, scale, s)  # noqa: E731
    _, dR = jax.jvp(step, (q, s_fixed), (dq, ds))
    return (R, trace), (dR, jnp.zeros_like(trace))


@dataclass(frozen=True)
class Rigid(TransformModel):
    """T = s R Y + t.  ``scale``: estimate s (CPD's default) or keep it fixed."""

    name: str = "rigid"
    scale: bool = True
    #: inner iterations of the anisotropic rotation solver (MM + Riemannian Newton)
    n_inner: int = 8

    scale_option = True
    rotation_init = True
    saved_types = (RigidParams,)

    @classmethod
    def build(cls, *, low_rank=None, scale=True):
        return cls(scale=bool(scale))

    @classmethod
    def default_starts(cls, noise):
        """As :meth:`Affine.default_starts`: the isotropic warm-up alone."""
        return ("cold",) if noise == "isotropic" else ("isotropic",)

    def prepare(self, Y, y_weights, hyper):
        return {"s_fixed": jnp.asarray(hyper.get("scale_ratio", 1.0), Y.dtype)}

    def init(self, Y, aux):
        d = Y.shape[1]
        s0 = jnp.ones((), Y.dtype) if self.scale else aux["s_fixed"] + jnp.zeros((), Y.dtype)
        return RigidParams(R=jnp.eye(d, dtype=Y.dtype), s=s0, t=jnp.zeros((d,), Y.dtype))

    def apply(self, params, aux, Y):
        return params.s * (Y @ params.R.T) + params.t

    def init_candidates(self, params0, X, Y, x_weights, y_weights, kind="pca"):
        return pose_candidates(kind, params0, X, Y, x_weights, y_weights, scale=self.scale)

    def penalty(self, params, aux, hyper):
        return jnp.zeros((), params.R.dtype)

    def update(self, params, aux, Y, X, stats, Sigma, noise, hyper):
        if stats.PA is not None:
            PA, PAX = fold_landmarks(stats.PA, stats.PAX, hyper.get("lm"))
            return self._update_metric(params, aux, Y, PA, PAX)
        mux, muy, A, Syy, _ = rigid_moments(X, Y, stats)
        lm = hyper.get("lm")
        if lm is not None:
            return self._update_landmarks(params, aux, Y, stats.Np, Sigma, noise, lm, mux, muy,
                                          A, Syy)
        if noise.shared_shift:  # Sigma = sigma^2 I: CPD's closed form
            R = procrustes(A)
            if self.scale:
                tr = jnp.trace(Syy)
                s = jnp.where(tr > 0, jnp.sum(A * R) / jnp.where(tr > 0, tr, 1.0), 1.0)
            else:
                s = aux["s_fixed"] + jnp.zeros_like(params.s)
        else:
            R, s, _ = rigid_rotation_step(params.R, _precision(Sigma), A, Syy, scale=self.scale,
                                          s_fixed=aux["s_fixed"], n_inner=self.n_inner)
        t = mux - s * (R @ muy)
        return RigidParams(R=R, s=s, t=t)

    def _update_landmarks(self, params, aux, Y, Np, Sigma, noise, lm, mux, muy, A, Syy):
        """The M-step with landmarks: minimise, over (R, s, t),

            1/2 sum_mn p_mn |x_n - s R y_m - t|^2_Omega + 1/2 sum_k w_k |x_k - s R y_k - t|^2.

        In coordinates centred on the data means, t' = t - mu_x + s R mu_y enters through
        1/2 Np t'^T Omega t' + W/2 |e - t'|^2 (W = sum_k w_k, e = xb - s R yb, the landmarks'
        weighted means), minimised by t' = W H^-1 e with H = Np Omega + W I, leaving
        1/2 e^T Mm e, Mm = W H^-1 Np Omega.  What remains is q(R, s) = -s tr(R^T At) + s^2 b(R)/2
        with At = Omega A + A_L + Mm xb yb^T and b(R) = tr(R^T Omega R Syy) + tr(R^T Mm R yb yb^T)
        + tr(S_L) (A_L, S_L: the landmarks' centred moments): the rotation solver's problem
        with a second quadratic pair and a constant.  Isotropic Omega: b does not depend on R and
        R is the Procrustes solution of At, s = tr(R^T At) / b -- weighted Procrustes on the
        data plus the landmarks.
        """
        d = Y.shape[1]
        eye = jnp.eye(d, dtype=Y.dtype)
        Om = _precision(Sigma)
        w = lm.w
        Wt = jnp.sum(w)
        Ws = jnp.where(Wt > 0, Wt, 1.0)
        xL = lm.x - mux
        yL = Y[lm.idx] - muy
        xb = (w @ xL) / Ws
        yb = (w @ yL) / Ws
        xc, yc = xL - xb, yL - yb
        AL = (w[:, None] * xc).T @ yc
        SL = (w[:, None] * yc).T @ yc
        H = Np * Om + Wt * eye
        Mm = Wt * jnp.linalg.solve(H, Np * Om)
        Mm = 0.5 * (Mm + Mm.T)
        q = _pair_quad(Om @ A + AL + Mm @ jnp.outer(xb, yb), [Om, Mm], [Syy, jnp.outer(yb, yb)],
                       jnp.trace(SL))
        if noise.shared_shift:
            R = procrustes(q.At)
            a, b = _ab(R, q)
            s = _s_of(a, b, self.scale, aux["s_fixed"])
        else:
            R, s, _ = _rotation_step(params.R, q, [procrustes(q.At), procrustes(A)],
                                     scale=self.scale, s_fixed=aux["s_fixed"],
                                     n_inner=self.n_inner)
        tp = Wt * jnp.linalg.solve(H, xb - s * (R @ yb))
        return RigidParams(R=R, s=s, t=mux - s * (R @ muy) + tp)

    def _update_metric(self, params, aux, Y, PA, PAX):
        """The M-step with per-point metrics (per-point covariances, landmarks folded in):
        minimise 1/2 sum_m t_m^T PA_m t_m - t_m^T PAX_m over (R, s, t) (:func:`_metric_quad`).
        b(R) depends on R even for isotropic Sigma (the metrics differ between points), so the
        iterative solver is always used."""
        md = _metric_quad(PA, PAX, Y)
        starts = [procrustes(md.q.At), procrustes(md.A_iso)]
        R, s, _ = _rotation_step(params.R, md.q, starts, scale=self.scale,
                                 s_fixed=aux["s_fixed"], n_inner=self.n_inner)
        t = md.tb - s * (md.Jt @ R.reshape(-1)) - s * (R @ md.c)
        return RigidParams(R=R, s=s, t=t)

    def export(self, params, aux, Y, hyper):
        return params

    def apply_new(self, fitted, Z):
        return fitted.s * (Z @ fitted.R.T) + fitted.t

    def inverse_new(self, fitted, Z, iters: int = 20):
        Y = ((Z - fitted.t) / fitted.s) @ fitted.R  # R^-1 = R^T
        return Y, jnp.linalg.norm(self.apply_new(fitted, Y) - Z, axis=1)

    def parameters(self, fitted, frame):
        """R, s, t in the original frames: T(y) = s R y + t maps Y's frame to X's frame."""
        ratio = frame.x_scale / frame.y_scale
        s = fitted.s * ratio
        R = fitted.R
        t = (frame.x_scale[..., None] * fitted.t + frame.x_mean
             - s[..., None] * jnp.einsum("...ij,...j->...i", R, frame.y_mean))
        return {"R": R, "s": s, "t": t}
