"""Non-rigid (Gaussian-kernel displacement field) transform: T = Y + G W.

The M-W step solves the Sylvester equation diag(P1) G W + lam W Sigma = PX - diag(P1) Y by
rotating into Sigma's eigenbasis (Sigma = U Lam U^T): column j of W' = W U solves the CPD-like
system (diag(P1) G + lam Lam_jj I) w'_j = b'_j.  It is solved in the symmetric form
(D^1/2 G D^1/2 + s_j I) u_j = D^-1/2 b'_j, w'_j = D^1/2 u_j, which is SPD with eigenvalues >= s_j
(Cholesky-safe) and never forms D^-1.  With an isotropic Sigma all shifts are equal and one
factorisation serves all d columns (CPD itself).

Low rank (``low_rank=K``): G ~ Q_K Lam_K Q_K^T, used consistently in T, in the penalty and in the
solve, which is then the Woodbury identity in a symmetric, well-conditioned form
w_j = (1/s_j) [b_j - D Q L^1/2 (s_j I + L^1/2 Q^T D Q L^1/2)^-1 L^1/2 Q^T b_j]  (O(M K^2 + d K^3)).

Exact M-W solve: a factor of the *fixed* kernel, G = F F^T + R, computed once per registration
by a matrix-free pivoted Cholesky and resolved to rounding level (max diag R <= 1e-14, so
||R||_2 <= 1e-14 M), then the Woodbury
identity per iteration: (D G + s I)^-1 b = (1/s) [b - D F (s I + F^T D F)^-1 F^T b].  F^T D F
(O(M r^2)) is shared by all d shifts and the d r x r factorisations are negligible, so the
anisotropic M-step costs what the isotropic one does, and both are O(M r^2) instead of O(M^3).
Exactness: perturbing G by R moves W by ~ kappa ||R|| / ||G||, the same order as the rounding
error of the dense factorisation itself; isotropic results still equal pycpd to < 1e-8.  When
the kernel's spectrum does not decay within the rank cap (small beta relative to the shape) the
residual check fails and the solve falls back, inside jit (``lax.cond``), to the d Cholesky
factorisations.  Derivatives: a ``custom_jvp`` differentiates the exact linear system
(dW = A^-1 (dB - dA W)), so gradients do not see the truncation or the pivoting loop.

The alternatives (d Cholesky factorisations, one eigendecomposition per iteration, CG
preconditioned at the smallest shift) were slower; the comparison is on the architecture page.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..kernels import (
    factor_eig,
    gaussian_kernel,
    kernel_matmul,
    limit_lapack_threads,
    low_rank_eig,
    nystrom_coefficients,
    nystrom_factor,
    pivoted_cholesky,
)
from ..landmarks import fold_landmarks, landmark_stats
from ..linalg import batch_all, spd_solve
from .base import TransformModel

__all__ = ["Nonrigid", "NonrigidParams", "NonrigidFitted", "EXACT_RANK_CAP", "EXACT_TOL",
           "DENSE_EIG_MAX_M"]

#: largest rank of the kernel factor F used by the exact solve (static width of F is
#: min(EXACT_RANK_CAP, max(256, M // 8)): the per-iteration cost is O(M r^2) for F^T D F)
EXACT_RANK_CAP = 512
#: the factor must resolve G to this (max residual diagonal; G_ii = 1); else Cholesky fallback
EXACT_TOL = 1e-14
#: smallest M for which the factored exact solve is used (below, d Choleskys are cheap)
FACTORED_MIN_M = 512
#: low_rank=K uses a dense eigh of G up to this M, above it the matrix-free pivoted Cholesky
DENSE_EIG_MAX_M = 512


def _exact_rank(M: int) -> int:
    return int(min(EXACT_RANK_CAP, max(256, M // 8), M // 2))


class NonrigidParams(NamedTuple):
    W: jax.Array  # (M, d) kernel coefficients, normalised frame


class NonrigidFitted(NamedTuple):
    Y: jax.Array  # (M, d) model points the kernel is centred on
    W: jax.Array  # (M, d)
    beta: jax.Array
    Q: jax.Array | None  # (M, K) kernel eigenvectors (low rank) or None
    # the matrix-free rank-K kernel's own extension to new points (``kernels.nystrom_coefficients``):
    # v(z) = G(z, Yp) A on the factor's r pivot points (None: v(z) = G(z, Y) V)
    Yp: jax.Array | None = None  # (r, d) pivot points
    A: jax.Array | None = None  # (r, d) their coefficients


@dataclass(frozen=True)
class Nonrigid(TransformModel):
    name: str = "nonrigid"
    low_rank: int | None = None

    kernel = True
    saved_types = (NonrigidParams, NonrigidFitted)

    @classmethod
    def build(cls, *, low_rank=None, scale=True):
        return cls(low_rank=low_rank)

    # --- constants ---------------------------------------------------------------------------
    def prepare(self, Y, y_weights, hyper):
        limit_lapack_threads()  # once per process, at trace time (see kernels.limit_lapack_threads)
        M = Y.shape[0]
        valid_b = y_weights > 0
        beta = hyper["beta"]
        if self.low_rank is not None and M > DENSE_EIG_MAX_M:
            # matrix-free: never forms the M x M kernel.  Pivoted Cholesky to rank 2K (or until
            # the residual is at rounding level), then the exact top-K eigenpairs of F F^T.
            r = int(min(M, max(2 * self.low_rank, self.low_rank + 64)))
            F, _, piv, n = pivoted_cholesky(jax.lax.stop_gradient(Y), jax.lax.stop_gradient(beta),
                                            r, EXACT_TOL, valid=valid_b, pivots=True)
            Q, lam = factor_eig(F, self.low_rank)
            # for new points, the factor's own (Nystrom) extension through its r pivots
            Lp, FQ = nystrom_factor(F, piv, n, Q)
            return {"Q": Q, "lam": lam, "piv": piv, "Lp": Lp, "FQ": FQ}
        G = gaussian_kernel(Y, Y, beta)
        # padded (weight-0) model points must not couple to the real ones
        valid = valid_b.astype(G.dtype)
        G = G * valid[:, None] * valid[None, :]
        if self.low_rank is None:
            if M < FACTORED_MIN_M:
                return {"G": G}
            # factor of the fixed kernel for the exact solve (not differentiated: the solve's
            # custom_jvp differentiates the exact system through G)
            F, err = pivoted_cholesky(jax.lax.stop_gradient(Y), jax.lax.stop_gradient(beta),
                                      _exact_rank(M), EXACT_TOL, valid=valid_b)
            return {"G": G, "F": F, "F_ok": err <= EXACT_TOL}
        Q, lam = low_rank_eig(G, self.low_rank)
        return {"Q": Q, "lam": lam}

    def init(self, Y, aux):
        return NonrigidParams(W=jnp.zeros_like(Y))

    def _GW(self, aux, W):
        if self.low_rank is None:
            return aux["G"] @ W
        return aux["Q"] @ (aux["lam"][:, None] * (aux["Q"].T @ W))

    def apply(self, params, aux, Y):
        return Y + self._GW(aux, params.W)

    def penalty(self, params, aux, hyper):
        return 0.5 * hyper["lam"] * jnp.sum(params.W * self._GW(aux, params.W))

    # --- M-W step ----------------------------------------------------------------------------
    def update(self, params, aux, Y, X, stats, Sigma, noise, hyper):
        if stats.PA is not None:
            return self._update_percov(aux, Y, stats, hyper)
        P1 = stats.P1
        lamS, U = noise.eig(Sigma)
        shifts = hyper["lam"] * lamS  # (d,)
        B = (stats.PX - P1[:, None] * Y) @ U  # b' = (PX - diag(P1) Y) U
        Pl = None
        lm = hyper.get("lm")
        if lm is not None:
            # landmarks (see aniso_cpd_jax.landmarks): axis j's diagonal is P1 + l_j P~1 and
            # its right side gains l_j (P~X - diag(P~1) Y) U_j
            Pl, PXl = landmark_stats(lm, Y.shape[0])
            B = B + lamS[None, :] * ((PXl - Pl[:, None] * Y) @ U)
        D = _Diag(P1, Pl, lamS)
        if self.low_rank is None and "F" in aux:
            Wp = _solve_exact(aux["G"], aux["F"], aux["F_ok"], D, B, shifts, noise.shared_shift)
        elif self.low_rank is None:
            Wp = self._solve_full(aux["G"], D, B, shifts, noise.shared_shift)
        else:
            Wp = self._solve_low_rank(aux["Q"], aux["lam"], D, B, shifts)
        return NonrigidParams(W=Wp @ U.T)

    @staticmethod
    def _solve_full(G, D, B, shifts, shared):
        """Columns of (diag(D_j) G + s_j I) w_j = b_j by Cholesky of the symmetric form."""
        M = G.shape[0]
        eye = jnp.eye(M, dtype=G.dtype)

        def one(Dj, Bj, sj):  # Bj (M, k): k right sides sharing D_j and s_j
            pos = Dj > 0
            sq = jnp.sqrt(jnp.where(pos, Dj, 0.0))
            K = sq[:, None] * G * sq[None, :]
            rhs = jnp.where(pos[:, None], Bj / jnp.where(pos, sq, 1.0)[:, None], 0.0)
            return sq[:, None] * spd_solve(K + sj * eye, rhs)

        if shared:  # every axis has the same diagonal and shift: one factorisation
            return one(D.col(0), B, shifts[0])
        # a Python loop over the d axes: d independent one-matrix LAPACK calls, which the
        # runtime overlaps (see aniso_cpd_jax.linalg for why never one batched call)
        return jnp.concatenate([one(D.col(j), B[:, j:j + 1], shifts[j])
                                for j in range(B.shape[1])], axis=1)

    @staticmethod
    def _solve_low_rank(Q, lam, D, B, shifts):
        K = Q.shape[1]
        rl = jnp.sqrt(lam)
        Qs = Q * rl[None, :]  # Q L^1/2
        C = Qs.T @ (D.P1[:, None] * Qs)  # L^1/2 Q^T D Q L^1/2, shared by all axes
        Cl = None if D.Pl is None else Qs.T @ (D.Pl[:, None] * Qs)
        eye = jnp.eye(K, dtype=Q.dtype)
        QtB = Qs.T @ B  # (K, d)

        # W is returned in the z-form W = Q L^-1/2 z (so G W = Q L^1/2 z): the Woodbury form
        # (b - D Q L^1/2 z) / s gives the same G W and penalty (Q L^1/2)^T W = z either way,
        # but cancels to relative error ~ eps |C| / s, of order 1 in float32 (it cost float32 most
        # of its accuracy; figures on the architecture page).  W then has no
        # component outside span(Q), which neither T, the penalty nor V = Q Q^T W sees.
        inv_rl = jnp.where(rl > 0, 1.0 / jnp.where(rl > 0, rl, 1.0), 0.0)
        cols = []
        for j in range(B.shape[1]):  # loop over axes (see _solve_full)
            Cj = C if Cl is None else C + D.c[j] * Cl
            z = spd_solve(Cj + shifts[j] * eye, QtB[:, j])
            cols.append(Q @ (inv_rl * z))
        return jnp.stack(cols, axis=1)

    def _update_percov(self, aux, Y, stats, hyper):
        """The M-W step with per-point metrics (known per-point covariances): minimise
        1/2 sum_m t_m^T PA_m t_m - t_m^T PAX_m + lam/2 tr(W^T G W) over W, t = Y + G W (landmarks
        folded into PA, PAX).  Stationarity: PA (G W) + lam W = r, r = PAX - PA Y (PA block
        diagonal, one d x d block per model point), an M d system that no longer splits into d
        axes.  Low rank (G = F F^T, F = Q L^1/2): z-form, (F^T PA F + lam I) z = F^T r, a K d
        system, W = Q L^-1/2 z.  Exact kernel: the same K d form with the kernel's factor F by
        Woodbury, W = (r - PA (F z)) / lam, when F resolves G; else the dense symmetric form
        (see :func:`_percov_dense`)."""
        PA, PAX = fold_landmarks(stats.PA, stats.PAX, hyper.get("lm"))
        PA = 0.5 * (PA + jnp.swapaxes(PA, 1, 2))
        r = PAX - jnp.einsum("mij,mj->mi", PA, Y)
        lam = hyper["lam"]
        if self.low_rank is not None:
            rl = jnp.sqrt(aux["lam"])
            F = aux["Q"] * rl[None, :]
            z = _percov_woodbury_z(F, PA, r, lam)
            inv_rl = jnp.where(rl > 0, 1.0 / jnp.where(rl > 0, rl, 1.0), 0.0)
            return NonrigidParams(W=aux["Q"] @ (inv_rl[:, None] * z))
        if "F" in aux:
            return NonrigidParams(W=_percov_exact(aux["G"], aux["F"], aux["F_ok"], PA, r, lam))
        return NonrigidParams(W=_percov_dense(aux["G"], PA, r, lam))

    # --- new points --------------------------------------------------------------------------
    def embed(self, params, aux, index, M: int):
        """W on all M model points that carries the kept points' field: the kept points'
        coefficients V (= W, or Q Q^T W for a rank-K kernel) at their rows, 0 elsewhere, so
        sum_m G(y, y_m) W_m is the exact-kernel sum of the fit at every y (the fitted field
        itself, and the fitted penalty W^T G W, for the exact kernel).  For a matrix-free
        rank-K fit ``apply_new`` uses the factor's pivot expansion instead, which this sum
        matches to the factor's truncation; the pivots' own coefficients A are not embedded:
        they are large and cancelling (up to 1 / L_min), and the full stage's rank-K kernel
        would amplify its truncation by as much."""
        V = _coeffs(params.W, aux.get("Q"))
        return NonrigidParams(W=jnp.zeros((M, V.shape[1]), V.dtype).at[index].set(V))

    def export(self, params, aux, Y, hyper):
        if "Lp" in aux:  # matrix-free rank K: new points through the factor's pivots
            A = nystrom_coefficients(aux["Lp"], aux["FQ"], aux["Q"].T @ params.W)
            return NonrigidFitted(Y=Y, W=params.W, beta=hyper["beta"], Q=aux["Q"],
                                  Yp=Y[aux["piv"]], A=A)
        return NonrigidFitted(Y=Y, W=params.W, beta=hyper["beta"], Q=aux.get("Q"))

    def inverse_new(self, fitted, Z, iters: int = 20):
        """Y with Y + v(Y) = Z by Newton's method per point, from Y = Z - v(Z).

        The Jacobian of T at y is I + sum_m w_m grad G(y, y_m)^T
        = I - (1/beta^2) [(G V)(y) y^T - (G (V (x) Y))(y)]; both kernel products are streamed
        together (one ``kernel_matmul`` with d + d^2 columns), and each step solves a d x d
        system per point.  A point whose full step would not lower its residual takes half the
        step.  Stops after ``iters`` steps or once every residual is at rounding level.
        Returns (Y, residual |T(Y) - Z|)."""
        Yc, V = _centres(fitted)
        d = Z.shape[1]
        rhs = jnp.concatenate([V, (V[:, :, None] * Yc[:, None, :]).reshape(V.shape[0], d * d)],
                              axis=1)
        inv_b2 = 1.0 / (fitted.beta * fitted.beta)
        eye = jnp.eye(d, dtype=Z.dtype)
        tol = 100 * jnp.finfo(Z.dtype).eps * (1.0 + jnp.max(jnp.abs(Z)))

        def residual(Yp):
            return Yp + kernel_matmul(Yp, Yc, fitted.beta, V) - Z

        def newton(Yp, r):
            out = kernel_matmul(Yp, Yc, fitted.beta, rhs)
            v, gvy = out[:, :d], out[:, d:].reshape(-1, d, d)
            J = eye[None] - inv_b2 * (v[:, :, None] * Yp[:, None, :] - gvy)
            return jnp.linalg.solve(J, r[..., None])[..., 0]

        def body(c):
            k, Yp, r = c
            delta = newton(Yp, r)
            full = Yp - delta
            r_full = residual(full)
            better = jnp.linalg.norm(r_full, axis=1) < jnp.linalg.norm(r, axis=1)
            # points whose full step did not help take half of it; the extra kernel product
            # is paid only when some point needs it
            half = Yp - 0.5 * delta
            Yn = jnp.where(better[:, None], full, half)
            rn = jax.lax.cond(jnp.all(better), lambda: r_full,
                              lambda: jnp.where(better[:, None], r_full, residual(Yn)))
            return k + 1, Yn, rn

        def cond(c):
            k, _, r = c
            return (k < iters) & (jnp.max(jnp.abs(r)) > tol)

        sg = jax.lax.stop_gradient
        Z0 = sg(Z)
        Y0 = Z0 - kernel_matmul(Z0, sg(Yc), sg(fitted.beta), sg(V))
        c0 = (jnp.zeros((), jnp.int32), Y0, residual(Y0))
        _, Y, _ = jax.lax.while_loop(cond, body, sg(c0))
        # one more (differentiable) Newton step from the stopped solution: at a solution its
        # derivative is the implicit one, dY = -J^-1 (dT) (with respect to Z and the fit)
        Y = sg(Y)
        Y = Y - newton(Y, residual(Y))
        return Y, jnp.linalg.norm(residual(Y), axis=1)

    def parameters(self, fitted, frame):
        """V, the displacement's kernel coefficients in Y's units: moved = y + v(y) (Y's frame
        before the normalisation's change of frame) with v(y) = sum_m exp(-|y - y_m|^2 / (2 b^2))
        V_m, b = beta * y_scale.  (V = W for the exact kernel, Q Q^T W for a rank-K one; a
        matrix-free rank-K fit's ``apply_new`` uses its pivots' expansion instead, which
        agrees with this sum to the factor's truncation.)"""
        V = _coeffs(fitted.W, fitted.Q)
        return {"V": V * frame.y_scale[..., None, None]}

    def apply_new(self, fitted, Z):
        """T(Z) = Z + G(Z, Y) V, streamed (``kernels.kernel_matmul``: never the |Z| x M kernel).

        V = W for the exact kernel; with a rank-K kernel V = Q (Q^T W) (M x d, formed once), so
        the product costs |Z| M d, not |Z| M K.  A matrix-free rank-K kernel (M above
        ``DENSE_EIG_MAX_M``) uses its factor's own extension instead, T(Z) = Z + G(Z, Yp) A on
        the factor's r pivot points (``kernels.nystrom_coefficients``): the fitted field at
        every model point, at |Z| r d (r = 2K or fewer)."""
        Yc, V = _centres(fitted)
        return Z + kernel_matmul(Z, Yc, fitted.beta, V)


def _centres(fitted):
    """(centres, coefficients) of the fitted field v(z) = G(z, centres) coefficients: the
    factor's pivots and A for a matrix-free rank-K kernel, else the model points and V."""
    if fitted.A is not None:
        return fitted.Yp, fitted.A
    return fitted.Y, _coeffs(fitted.W, fitted.Q)


def _coeffs(W, Q):
    """The kernel coefficients V of the fitted field v(z) = G(z, Y) V: W for the exact kernel,
    Q (Q^T W) for a rank-K one (on the model points G Q Q^T W = Q L Q^T W, the fitted field)."""
    return W if Q is None else Q @ (Q.T @ W)


class _Diag(NamedTuple):
    """The per-axis diagonals of the M-W systems: D_j = P1 + c_j Pl (Pl: landmarks, or None)."""

    P1: jax.Array  # (M,)
    Pl: jax.Array | None  # (M,) landmark weights P~1, or None
    c: jax.Array  # (d,) their scale per axis (Sigma's eigenvalues)

    def col(self, j):
        return self.P1 if self.Pl is None else self.P1 + self.c[j] * self.Pl


def _solve_factored(F, D, B, shifts, shared=False):
    """Columns w_j of (D_j F F^T + s_j I) w_j = b_j by Woodbury; D_j = diag(P1 + c_j P~1).

    w_j = (1/s_j) [b_j - D_j F (s_j I + F^T D_j F)^-1 F^T b_j]; F^T D_j F = F^T P1 F
    + c_j F^T P~1 F is assembled from two Grams shared by all axes, and the r x r matrices
    s_j I + F^T D_j F are SPD with eigenvalues >= s_j (Cholesky-safe).  Never forms D^-1.
    """
    r = F.shape[1]
    C = F.T @ (D.P1[:, None] * F)
    C = 0.5 * (C + C.T)
    Cl = None
    if D.Pl is not None:
        Cl = F.T @ (D.Pl[:, None] * F)
        Cl = 0.5 * (Cl + Cl.T)
    eye = jnp.eye(r, dtype=F.dtype)
    FtB = F.T @ B  # (r, d)

    if shared:  # isotropic: one factorisation for all d columns
        Cs = C if Cl is None else C + D.c[0] * Cl
        Z = spd_solve(Cs + shifts[0] * eye, FtB)
        return (B - D.col(0)[:, None] * (F @ Z)) / shifts[None, :]
    cols = []
    for j in range(B.shape[1]):  # a loop over the d axes (see Nonrigid._solve_full)
        Cj = C if Cl is None else C + D.c[j] * Cl
        z = spd_solve(Cj + shifts[j] * eye, FtB[:, j])
        cols.append((B[:, j] - D.col(j) * (F @ z)) / shifts[j])
    return jnp.stack(cols, axis=1)


def _solve_exact_primal(G, F, ok, D, B, shifts, shared):
    # batch_all: under vmap one branch for the whole batch (factored only if every item's factor
    # resolves its kernel), not a select that would run the O(M^3) fallback for every item
    return jax.lax.cond(batch_all(ok), lambda: _solve_factored(F, D, B, shifts, shared),
                        lambda: Nonrigid._solve_full(G, D, B, shifts, shared))


@partial(jax.custom_jvp, nondiff_argnums=(6,))
def _solve_exact(G, F, ok, D, B, shifts, shared):
    """Exact solve of (diag(D_j) G + s_j I) w_j = b_j (factored when F resolves G, else Cholesky)."""
    return _solve_exact_primal(G, F, ok, D, B, shifts, shared)


@_solve_exact.defjvp
def _solve_exact_jvp(shared, primals, tangents):
    G, F, ok, D, B, shifts = primals
    dG, _, _, dD, dB, dshifts = tangents
    W = _solve_exact_primal(G, F, ok, D, B, shifts, shared)
    # d[(D_j G + S) w] = 0  =>  (D_j G + S) dw = dB - dD_j G w - D_j dG w - dS w  (exact system)
    d = B.shape[1]
    GW = G @ W
    dGW = dG @ W
    Dm = jnp.stack([D.col(j) for j in range(d)], axis=1)
    dDm = jnp.stack([_dcol(D, dD, j) for j in range(d)], axis=1)
    rhs = dB - dDm * GW - Dm * dGW - W * dshifts[None, :]
    dW = _solve_exact_primal(G, F, ok, D, rhs, shifts, shared)
    return W, dW


def _percov_woodbury_z(F, PA, r, lam):
    """z (r, d) of (F^T PA F + lam I) z = F^T r; F^T PA F assembled from d(d+1)/2 Grams."""
    M, k = F.shape
    d = r.shape[1]
    H = jnp.zeros((k, d, k, d), F.dtype)
    for i in range(d):
        for j in range(i, d):
            Gij = F.T @ (PA[:, i, j][:, None] * F)
            H = H.at[:, i, :, j].set(Gij)
            if i != j:
                H = H.at[:, j, :, i].set(Gij.T)
    H = H.reshape(k * d, k * d)
    H = 0.5 * (H + H.T) + lam * jnp.eye(k * d, dtype=F.dtype)
    return spd_solve(H, (F.T @ r).reshape(k * d)).reshape(k, d)


def _percov_dense(G, PA, r, lam):
    """W of PA (G W) + lam W = r by the SPD form: with PA_m = L_m L_m^T and W = L u (L block
    diagonal), (L^T G L + lam I) u = L^-1 r, an M d system with eigenvalues >= lam (Cholesky-
    safe; PA_m = 0 for a point without posterior mass gives W_m = 0 exactly)."""
    from ..percov import chol_inv_small
    M, d = r.shape
    L, Li, _ = chol_inv_small(PA)
    live = (jnp.trace(PA, axis1=1, axis2=2) > 0)[:, None]
    L = jnp.where(live[:, :, None], L, 0.0)
    rhs = jnp.where(live, jnp.einsum("mij,mj->mi", Li, r), 0.0)
    K = jnp.einsum("mai,ml,laj->milj", L, G, L).reshape(M * d, M * d)
    K = 0.5 * (K + K.T) + lam * jnp.eye(M * d, dtype=G.dtype)
    u = spd_solve(K, rhs.reshape(M * d)).reshape(M, d)
    return jnp.einsum("mij,mj->mi", L, u)


def _percov_exact_primal(G, F, ok, PA, r, lam):
    def factored():
        z = _percov_woodbury_z(F, PA, r, lam)
        return (r - jnp.einsum("mij,mj->mi", PA, F @ z)) / lam
    return jax.lax.cond(batch_all(ok), factored, lambda: _percov_dense(G, PA, r, lam))


@jax.custom_jvp
def _percov_exact(G, F, ok, PA, r, lam):
    """Exact solve of PA (G W) + lam W = r (factored when F resolves G, else dense)."""
    return _percov_exact_primal(G, F, ok, PA, r, lam)


@_percov_exact.defjvp
def _percov_exact_jvp(primals, tangents):
    G, F, ok, PA, r, lam = primals
    dG, _, _, dPA, dr, dlam = tangents
    W = _percov_exact_primal(G, F, ok, PA, r, lam)
    # the exact system's tangent: (PA G + lam) dW = dr - dPA (G W) - PA (dG W) - dlam W
    rhs = (dr - jnp.einsum("mij,mj->mi", dPA, G @ W) - jnp.einsum("mij,mj->mi", PA, dG @ W)
           - dlam * W)
    return W, _percov_exact_primal(G, F, ok, PA, rhs, lam)


def _dcol(D, dD, j):
    """Tangent of D.col(j) = P1 + c_j Pl."""
    if D.Pl is None:
        return dD.P1
    return dD.P1 + dD.c[j] * D.Pl + D.c[j] * dD.Pl
