"""Method 3 with correlated covariances: the maximum-likelihood similarity when src_cov or dst_cov
is one full (3N, 3N) matrix that correlates all points (a SINEX solution's covariance), not a
3×3 matrix per point. ``fit_similarity`` comes here when it is given such a matrix.

Layout (point-major): rows and columns 3α, 3α+1, 3α+2 are x, y, z of point α, α = 0..N−1, so
the per-point form (N, 3, 3) is the block-diagonal case, V[3α:3α+3, 3α:3α+3] = V0[r_α].

The cost (derivation in docs/sinex.md). Stack the points, x = (r_1; …; r_N), x' = (r'_1; …; r'_N)
(3N each). Their true values satisfy x̄' = (I⊗sR)x̄ + 1⊗t and the noise is N(0, ε²V), N(0, ε²V').
The likelihood's exponent is eq. (1) with dense matrices,
    J = ½ (x − x̄)ᵀ V⁻¹ (x − x̄) + ½ (x' − x̄')ᵀ V'⁻¹ (x' − x̄'),
and minimising it over the true points x̄ (linear least squares for fixed R, t, s) leaves
    J(R, t, s) = ½ eᵀ Σ⁻¹ e,   e = x' − (I⊗sR) x − 1⊗t,   Σ = s²(I⊗R) V (I⊗R)ᵀ + V'.
For block-diagonal V, V' the matrix Σ is block diagonal with blocks s²RV0[r_α]Rᵀ + V0[r'_α] =
W_α⁻¹, and J is eq. (9) exactly, with its ½. Either V or V' may be singular (zero: exact points)
as long as Σ is invertible.

Derivatives, with y = Σ⁻¹e (blocks y_α), q_α = R r_α, ν = (I⊗R)V(I⊗R)ᵀ y (blocks ν_α), and the
left perturbation R ← exp([ω]×)R of eq. (32) (de_α = s[q_α]×ω, dΣ = s²([ω]×-terms) + 2s ds(...)):
    ∇_ω J = s Σ_α y_α × (q_α + s ν_α)                    (19 when ν_α = R V0[r_α] Rᵀ y_α)
    ∇_t J = −Σ_α y_α                                      (20)
    ∂J/∂s = −Σ_α (q_α, y_α) − s yᵀ(I⊗R)V(I⊗R)ᵀ y          (20 with the term of erratum 1)
and the Gauss–Newton curvature H = Aᵀ Σ⁻¹ A, A = ∂e/∂(ω, t, s) with blocks [s[q_α]×, −I, −q_α]
(it drops the terms in e·∂Σ⁻¹, which vanish at zero residual: (22), (23), (27)–(29) with the
correction of erratum 2 in the block-diagonal case). H is positive semi-definite by construction;
H⁻¹ is the a-priori covariance of (ω, t, s) and, at the truth, the KCR bound.

Numerics: the same centred, unit-RMS frame as the core (u = (r − c)/a, u' = (r' − c')/b, where
J is the same number), Σ equilibrated by its diagonal and factored by LAPACK (Cholesky,
scipy.linalg.cho_factor), the LM of the core's lm.hpp (the same acceptance, stopping and
polishing rules; the exact Hessian by central differences of the exact gradient after 12
iterations), started from the per-point fit with the diagonal blocks. Each evaluation costs
one Cholesky factorisation of a 3N × 3N matrix, O(N³): about 1 ms at N = 100 and a few seconds at
N = 2000 (benchmarks/correlated.py).
"""

from __future__ import annotations

import math
import warnings as _warnings

import numpy as np
import scipy.linalg as sla

from . import _core
from ._validate import (GeometryError, GeometryWarning, LM_STATUS_MESSAGES, as_covariances, as_points,
                        dense_covariance, is_dense_covariance)
from .results import SimilarityFit

__all__ = ["fit_similarity_correlated", "correlated_cost"]

# The core's constants (lm.hpp, cost.hpp, linalg.hpp), so that both LMs stop by the same rules.
_EPS = float(np.finfo(float).eps)
_FLOOR_FACTOR = 1e4 * _EPS * _EPS
_J_ROUND = 64 * _EPS
_GTOL_LIMIT = 1e-8
_POLISH_STEPS = 6
_EXACT_AFTER = 12
_FD_STEP = 1e-7
# A Cholesky pivot² of the equilibrated (unit-diagonal) Σ at or below this: Σ counts as singular.
_PIVOT_TOL = 1e-14
_JACOBI_SINGULAR = 1e-13  # of the Jacobi-scaled H (the core's inverse_jacobi)
_SYM_TOL = _core.SYM_TOL
_potrf, _potrs = sla.lapack.dpotrf, sla.lapack.dpotrs
_PSD_TOL = _core.PSD_TOL

_SINGULAR_START = ("src_cov/dst_cov: s²·(I⊗R)·V0[src]·(I⊗R)ᵀ + V0[dst] is singular at the initial estimate "
                   "(the covariances vanish together in some direction); give at least one of them a positive "
                   "variance there")


# --- input ---------------------------------------------------------------------------------------

class _Side:
    """One set's covariance in the normalising frame: zero, per-point blocks (N, 3, 3) or dense."""

    def __init__(self, c, name, n, other, other_given, unit):
        if is_dense_covariance(c):
            a = dense_covariance(c, name, n)
            self.kind = "zero" if not a.any() else "dense"
            self.dense = a / unit
            self.blocks = np.ascontiguousarray(
                self.dense.reshape(n, 3, n, 3)[np.arange(n), :, np.arange(n), :])
        else:
            b = as_covariances(c, name, n, other, other_given)
            b = np.broadcast_to(b, (n, 3, 3))
            self.kind = "zero" if not b.any() else "blocks"
            self.dense = None
            self.blocks = np.ascontiguousarray(b) / unit

    def rotated(self, R):
        """(I⊗R) V (I⊗R)ᵀ: dense (3N, 3N), or its blocks (N, 3, 3) when V is block diagonal."""
        n = self.blocks.shape[0]
        if self.kind == "dense":
            left = np.matmul(R, self.dense.reshape(n, 3, 3 * n)).reshape(3 * n, 3 * n)
            return np.matmul(left.reshape(3 * n, n, 3), R.T).reshape(3 * n, 3 * n)
        return R @ self.blocks @ R.T


def _add_blocks(S, blocks, factor):
    """S (3N, 3N) += factor·blockdiag(blocks), in place."""
    n = blocks.shape[0]
    idx = np.arange(n)
    S4 = S.reshape(n, 3, n, 3)
    S4[idx, :, idx, :] += factor * blocks


# --- J, its gradient and the Gauss–Newton H ------------------------------------------------------

class _Problem:
    """The data in the normalising frame u = (r − c)/a, u' = (r' − c')/b, where the model is
    u' = σ·R·u + τ (σ = s·a/b, τ = (s·R·c + t − c')/b), the covariances are V/a² and V'/b², and
    J is the user's J."""

    def __init__(self, src, dst, src_side, dst_side, frame):
        self.c, self.cp, self.a, self.b = frame
        self.u = (src - self.c) / self.a
        self.up = (dst - self.cp) / self.b
        self.src_side = src_side
        self.dst_side = dst_side
        self.n = src.shape[0]
        self._const = None  # the factor of Σ when it does not depend on (R, σ) (exact src)
        # per point: tr V_α, tr V'_α (rotation invariant) and |u_α|², |u'_α|², for the rounding floor
        self.src_trace = np.einsum("aii->a", src_side.blocks)
        self.dst_trace = np.einsum("aii->a", dst_side.blocks)
        self.u_sq = (self.u ** 2).sum(axis=1)
        self.up_sq = (self.up ** 2).sum(axis=1)

    def sigma_matrix(self, R, sigma):
        """Σ = σ²(I⊗R)V(I⊗R)ᵀ + V' (3N, 3N) and (I⊗R)V(I⊗R)ᵀ (dense, blocks or None for zero)."""
        n = self.n
        d, s_ = self.dst_side, self.src_side
        S = d.dense.copy() if d.kind == "dense" else np.zeros((3 * n, 3 * n))
        if d.kind == "blocks":
            _add_blocks(S, d.blocks, 1.0)
        P = None
        if s_.kind != "zero":
            P = s_.rotated(R)
            if s_.kind == "dense":
                S += sigma * sigma * P
            else:
                _add_blocks(S, P, sigma * sigma)
        return S, P

    def factor(self, R, sigma):
        """(Cholesky factor of D^-½ Σ D^-½, D^-½, P), or None where Σ is (numerically) singular."""
        if self._const is not None:
            return self._const
        S, P = self.sigma_matrix(R, sigma)
        d = np.diag(S).copy()
        if not (d.min() > 0.0):
            return None
        isd = 1.0 / np.sqrt(d)
        S *= isd[:, None]
        S *= isd[None, :]
        L, info = _potrf(S.T, lower=1, clean=0, overwrite_a=1)  # S symmetric: S.T is S in Fortran order
        if info != 0 or not (np.diag(L).min() ** 2 > _PIVOT_TOL):
            return None
        out = (L, isd, P)
        if self.src_side.kind == "zero":
            self._const = out
        return out

    def evaluate(self, R, tau, sigma, nfree, with_hessian=True):
        """dict with J, g (nfree), H (nfree × nfree, Gauss–Newton), jscale; None where Σ is singular."""
        fac = self.factor(R, sigma)
        if fac is None:
            return None
        L, isd, P = fac
        n = self.n
        q = self.u @ R.T
        e = (self.up - sigma * q - tau).reshape(3 * n)
        y = isd * _potrs(L, isd * e, lower=1)[0]
        J = 0.5 * float(e @ y)
        Y = y.reshape(n, 3)
        if P is None:
            nu = np.zeros((n, 3))
        elif P.ndim == 2:
            nu = (P @ y).reshape(n, 3)
        else:
            nu = np.einsum("aij,aj->ai", P, Y)
        g = np.empty(7)
        Z = q + sigma * nu
        g[0:3] = sigma * np.array([(Y[:, 1] * Z[:, 2] - Y[:, 2] * Z[:, 1]).sum(),
                                   (Y[:, 2] * Z[:, 0] - Y[:, 0] * Z[:, 2]).sum(),
                                   (Y[:, 0] * Z[:, 1] - Y[:, 1] * Z[:, 0]).sum()])
        g[3:6] = -Y.sum(axis=0)
        g[6] = -float((q * Y).sum()) - sigma * float((Y * nu).sum())
        out = {"J": J, "g": g[:nfree]}
        # the size J would have if the residuals were as large as the data (for the rounding floor):
        # Σ_α (|u'_α|² + σ²|u_α|²)·tr(W_α)/6 as in the core, with tr(W_α) ≥ 9/tr(Σ_αα)
        trace = sigma * sigma * self.src_trace + self.dst_trace
        size = self.up_sq + sigma * sigma * self.u_sq
        with np.errstate(divide="ignore", invalid="ignore"):
            out["jscale"] = float(np.sum(np.where(trace > 0, size * 9.0 / trace, 0.0))) / 6.0
        if with_hessian:
            A = np.zeros((n, 3, 7))
            # ∂e_α/∂ω = σ[q_α]×, ∂e_α/∂τ = −I, ∂e_α/∂σ = −q_α
            A[:, 0, 1], A[:, 0, 2] = -sigma * q[:, 2], sigma * q[:, 1]
            A[:, 1, 0], A[:, 1, 2] = sigma * q[:, 2], -sigma * q[:, 0]
            A[:, 2, 0], A[:, 2, 1] = -sigma * q[:, 1], sigma * q[:, 0]
            A[:, 0, 3] = A[:, 1, 4] = A[:, 2, 5] = -1.0
            A[:, :, 6] = -q
            A = A.reshape(3 * n, 7)[:, :nfree]
            WA = isd[:, None] * _potrs(L, isd[:, None] * A, lower=1)[0]
            H = A.T @ WA
            out["H"] = 0.5 * (H + H.T)
        return out


def _rodrigues(w):
    """exp([w]×), eq. (33) (series near 0)."""
    theta2 = float(w @ w)
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta2 < 1e-8:
        a, b = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0
    else:
        theta = math.sqrt(theta2)
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta2
    return np.eye(3) + a * K + b * (K @ K)


def _move(R, tau, sigma, delta):
    """The update (32): exp([δω]×)R, τ + δτ, σ + δσ (δ of length 6 keeps σ)."""
    Rt = _rodrigues(delta[0:3]) @ R
    sig = sigma + delta[6] if delta.shape[0] == 7 else sigma
    return Rt, tau + delta[3:6], sig


def _solve_pd(H, b):
    """H⁻¹b for a symmetric positive definite H (Cholesky), or None."""
    if not np.all(np.isfinite(H)):
        return None
    L, info = _potrf(np.asfortranarray(H), lower=1, clean=0)
    if info != 0:
        return None
    return _potrs(L, b, lower=1)[0]


def _decrement(H, g):
    """(gᵀH⁻¹g, H⁻¹g), or (−1, None) when H is not positive definite."""
    x = _solve_pd(H, g)
    if x is None or not np.all(np.isfinite(x)):
        return -1.0, None
    return float(g @ x), x


def _jtol(J, jscale):
    return _J_ROUND * J + 8.0 * _EPS * math.sqrt(max(J, 0.0) * jscale) + _FLOOR_FACTOR * jscale


def _fd_hessian(prob, R, tau, sigma, nfree):
    """The exact Hessian by central differences of the exact gradient through the update (32)."""
    H = np.empty((nfree, nfree))
    for i in range(nfree):
        d = np.zeros(nfree)
        d[i] = _FD_STEP
        gp = prob.evaluate(*_move(R, tau, sigma, d), nfree, with_hessian=False)
        gm = prob.evaluate(*_move(R, tau, sigma, -d), nfree, with_hessian=False)
        if gp is None or gm is None:
            return None
        H[:, i] = (gp["g"] - gm["g"]) / (2.0 * _FD_STEP)
    return 0.5 * (H + H.T)


_CONVERGED, _MAX_ITER, _STALLED, _SINGULAR_HESSIAN = "converged", "max_iter", "stalled", "singular_hessian"


def _lm(prob, R, tau, sigma, nfree, max_iter, gtol):
    """The LM of §5 as the core's lm_minimise runs it (without its secant correction to
    Gauss–Newton): returns (R, τ, σ, evaluation at the end, iterations, status)."""
    cur = prob.evaluate(R, tau, sigma, nfree)
    if cur is None:
        raise ValueError(_SINGULAR_START)
    if not math.isfinite(cur["J"]):
        return R, tau, sigma, cur, 0, "nonfinite"
    C = 1e-4
    it = 0
    exact = False

    def curvature(state, point):
        if exact:
            Hx = _fd_hessian(prob, *point, nfree)
            if Hx is not None:
                dec, x = _decrement(Hx, state["g"])
                if dec >= 0.0:
                    return Hx, dec, x
        dec, x = _decrement(state["H"], state["g"])
        return state["H"], dec, x

    while True:
        J = cur["J"]
        floor = _FLOOR_FACTOR * cur["jscale"]
        if it >= _EXACT_AFTER:
            exact = True
        Hs, dec, _ = curvature(cur, (R, tau, sigma))
        if dec < 0.0:
            return R, tau, sigma, cur, it, _SINGULAR_HESSIAN
        if dec <= gtol * J + floor:
            return R, tau, sigma, cur, it, _CONVERGED
        if it >= max_iter:
            return R, tau, sigma, cur, it, _MAX_ITER
        it += 1
        g = cur["g"]
        hdiag = np.abs(np.diag(Hs))
        hmax = float(hdiag.max())
        accepted = None
        while C < 1e16:
            # (31): (H + C·D[H]) δ = −∇J, with a tiny floor so that a zero diagonal cannot stall it
            Hd = Hs + np.diag(C * (hdiag + 1e-15 * hmax))
            delta = _solve_pd(Hd, -g)
            if delta is None:
                C *= 10.0
                continue
            Rt, taut, sigt = _move(R, tau, sigma, delta)
            if not (sigt > 0.0):
                C *= 10.0
                continue
            trial = prob.evaluate(Rt, taut, sigt, nfree)
            # step (6): accept J̃ < J, or J̃ ≈ J to within the rounding of J itself
            if trial is not None and math.isfinite(trial["J"]) and trial["J"] <= J + _jtol(J, cur["jscale"]):
                accepted = (Rt, taut, sigt, trial)
                break
            C *= 10.0
        if accepted is not None:
            R, tau, sigma, cur = accepted
            C = max(C / 10.0, 1e-12)
            if J - cur["J"] > _jtol(J, cur["jscale"]):
                continue
        # J cannot be lowered measurably any more: polish with undamped Newton steps while they
        # keep shrinking the decrement (differences of J resolve the optimum only to ~sqrt(eps))
        Hs, dec, newton = curvature(cur, (R, tau, sigma))
        floor = _FLOOR_FACTOR * cur["jscale"]
        for _ in range(_POLISH_STEPS):
            if dec < 0.0 or dec <= gtol * cur["J"] + floor or it >= max_iter:
                break
            J = cur["J"]
            Rt, taut, sigt = _move(R, tau, sigma, -newton)
            if not (sigt > 0.0):
                break
            trial = prob.evaluate(Rt, taut, sigt, nfree)
            if trial is None or not (trial["J"] <= J + 2.0 * _jtol(J, cur["jscale"])):
                break
            _, dec_t, newton_t = curvature(trial, (Rt, taut, sigt))
            if not (0.0 <= dec_t < 0.5 * dec):
                break
            it += 1
            R, tau, sigma, cur = Rt, taut, sigt, trial
            dec, newton = dec_t, newton_t
        # at the precision limit: converged when the gradient is negligible by a looser standard
        if dec < 0.0:
            dec, _ = _decrement(cur["H"], cur["g"])
        ok = 0.0 <= dec <= _GTOL_LIMIT * cur["J"] + _FLOOR_FACTOR * cur["jscale"]
        return R, tau, sigma, cur, it, _CONVERGED if ok else _STALLED


# --- back to the user's frame --------------------------------------------------------------------

def _frame_jacobian(R, s, c, a, b, npar):
    """∂(ω, t, s)/∂(ω, τ, σ) of t = b·τ − s·R·c + c', s = σ·b/a with R ← exp([ω]×)R:
    δt = b·δτ + s·[Rc]×·δω − (b/a)·Rc·δσ, δs = (b/a)·δσ (the core's frame_jacobian)."""
    Jm = np.zeros((7, 7))
    Jm[0:3, 0:3] = np.eye(3)
    Rc = R @ c
    Jm[3:6, 0:3] = s * np.array([[0.0, -Rc[2], Rc[1]], [Rc[2], 0.0, -Rc[0]], [-Rc[1], Rc[0], 0.0]])
    Jm[3:6, 3:6] = b * np.eye(3)
    Jm[3:6, 6] = -(b / a) * Rc
    Jm[6, 6] = b / a
    return Jm[:npar, :npar]


def _inverse_jacobi(H):
    """H⁻¹ through the Jacobi-scaled Cholesky factor, or None when H is numerically singular."""
    d = np.diag(H)
    if not (d.min() > 0.0):
        return None
    isd = 1.0 / np.sqrt(d)
    Hs = H * isd[:, None] * isd[None, :]
    try:
        c = sla.cholesky(0.5 * (Hs + Hs.T), lower=True, check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not (np.diag(c).min() ** 2 > _JACOBI_SINGULAR):
        return None
    inv = sla.cho_solve((c, True), np.eye(H.shape[0]), check_finite=False) * isd[:, None] * isd[None, :]
    return 0.5 * (inv + inv.T)


def _nearest_rotation(R):
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt if np.linalg.det(U @ Vt) > 0 else U @ np.diag([1.0, 1.0, -1.0]) @ Vt


def _frame(src, dst):
    """Centroids (taken about the first point, so that their rounding is relative to the spread)
    and RMS distances from them."""
    c = src[0] + (src - src[0]).mean(axis=0)
    cp = dst[0] + (dst - dst[0]).mean(axis=0)
    a = float(np.sqrt(((src - c) ** 2).sum(axis=1).mean()))
    b = float(np.sqrt(((dst - cp) ** 2).sum(axis=1).mean()))
    # coincident points give no scale (and are refused by the start's geometry check)
    return c, cp, a if a > 0 else 1.0, b if b > 0 else 1.0


def _per_point_start(fit_similarity, src, dst, src_side, dst_side, a, b, parameters, init, max_iter):
    """The per-point ML fit (`fit_similarity`) with the diagonal blocks (symmetric, negative
    eigenvalues of rounding clipped), which also checks the geometry; Method 1 where those blocks
    give no usable weight. Returns (R, t, s, geometry warnings)."""

    def blocks(side, unit):
        B = side.blocks * unit
        w, U = np.linalg.eigh(0.5 * (B + B.transpose(0, 2, 1)))
        return np.einsum("aij,aj,akj->aik", U, np.clip(w, 0.0, None), U)

    with _warnings.catch_warnings(record=True) as caught:
        _warnings.simplefilter("always")
        try:
            f = fit_similarity(src, dst, blocks(src_side, a * a), blocks(dst_side, b * b), parameters=parameters,
                               init=init, max_iter=max_iter)
        except GeometryError:
            raise
        except ValueError:  # e.g. blocks singular together although the full Σ is not
            f = fit_similarity(src, dst, method="isotropic", parameters=parameters)
    texts = tuple(str(w.message) for w in caught if issubclass(w.category, GeometryWarning))
    return f.R, f.t, f.s, texts


def fit_similarity_correlated(src, dst, src_cov, dst_cov, *, per_point_fit, method="ml", parameters="similarity",
                              init=None, max_iter=100, gtol=0.0) -> SimilarityFit:
    """Method 3 (ML) with src_cov and/or dst_cov given as one (3N, 3N) matrix (point-major), the
    other in any form of fit_similarity. Options as validated by fit_similarity; per_point_fit is
    fit_similarity itself, which gives the start (passed in: this module sits below it). Returns the
    SimilarityFit of fit_similarity: J of the cost above, covariances ε̂²·H⁻¹ and H⁻¹ over (ω, t, s)
    [rad, user units, 1], dof = 3N − 7 (3N − 6 rigid), the same messages."""
    if method != "ml":
        name = "src_cov" if is_dense_covariance(src_cov) else "dst_cov"
        raise ValueError(f"method {method!r} takes per-point covariances; {name} of shape (3N, 3N), correlating "
                         "all points, is fitted by method 'ml' only")
    src = as_points(src, "src")
    dst = as_points(dst, "dst")
    if src.shape != dst.shape:
        raise ValueError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    n = src.shape[0]
    rigid = parameters != "similarity"
    npar = 6 if rigid else 7
    prob = _prepared(src, dst, src_cov, dst_cov)
    c, cp, a, b = prob.c, prob.cp, prob.a, prob.b
    R0, t0, s0, texts = _per_point_start(per_point_fit, src, dst, prob.src_side, prob.dst_side, a, b, parameters, init, max_iter)
    for w in texts:
        _warnings.warn(w, GeometryWarning, stacklevel=3)
    sigma0 = s0 * a / b
    tau0 = (s0 * (R0 @ c) + t0 - cp) / b
    R, tau, sigma, cur, iterations, status = _lm(prob, R0, tau0, sigma0, npar, int(max_iter), float(gtol))
    R = _nearest_rotation(R)
    s = 1.0 if rigid else sigma * b / a
    t = b * tau - s * (R @ c) + cp
    J = cur["J"]
    Jm = _frame_jacobian(R, s, c, a, b, npar)
    Hinv = _inverse_jacobi(cur["H"]) if math.isfinite(J) else None
    inf = np.full((npar, npar), np.inf)
    if Hinv is None:
        cov_ap = cov = inf
        if status == _CONVERGED:
            status = _SINGULAR_HESSIAN
    else:
        cov_ap = Jm @ Hinv @ Jm.T
        cov_ap = 0.5 * (cov_ap + cov_ap.T)
        cov = (2.0 * J / (3 * n - npar)) * cov_ap
    grad = np.linalg.solve(Jm.T, cur["g"])  # Jmᵀ g_user = g_frame
    LmStatus = _core.LmStatus
    messages = {_CONVERGED: LM_STATUS_MESSAGES[LmStatus.CONVERGED],
                _MAX_ITER: LM_STATUS_MESSAGES[LmStatus.MAX_ITER].format(max_iter=max_iter),
                _STALLED: LM_STATUS_MESSAGES[LmStatus.STALLED],
                _SINGULAR_HESSIAN: LM_STATUS_MESSAGES[LmStatus.SINGULAR_HESSIAN],
                "nonfinite": LM_STATUS_MESSAGES[LmStatus.NONFINITE]}
    if not math.isfinite(J):
        J = math.inf
    return SimilarityFit(R=R, t=t, s=float(s), cost=float(J), dof=3 * n - npar, covariance=cov,
                         covariance_apriori=cov_ap, iterations=int(iterations), converged=status == _CONVERGED,
                         message=messages[status], method="ml", n_points=n, parameters=parameters, gradient=grad,
                         warnings=texts)


def _prepared(src, dst, src_cov, dst_cov):
    src = as_points(src, "src")
    dst = as_points(dst, "dst")
    n = src.shape[0]
    c, cp, a, b = _frame(src, dst)
    src_side = _Side(src_cov, "src_cov", n, "dst_cov", dst_cov is not None, a * a)
    dst_side = _Side(dst_cov, "dst_cov", n, "src_cov", src_cov is not None, b * b)
    return _Problem(src, dst, src_side, dst_side, (c, cp, a, b))


def correlated_cost(src, dst, src_cov, dst_cov, transform, *, derivatives=False):
    """J = ½ eᵀ Σ⁻¹ e of the correlated model at a Similarity (covariances in any form of
    fit_similarity, including (3N, 3N)); inf where Σ is singular. With ``derivatives``,
    (J, ∇J (7,), Gauss–Newton H (7, 7)) over (ω, t, s) in the user's units, ω a left
    perturbation. For checks and examples."""
    prob = _prepared(src, dst, src_cov, dst_cov)
    s = transform.s
    R = transform.R
    tau = (s * (R @ prob.c) + transform.t - prob.cp) / prob.b
    out = prob.evaluate(R, tau, s * prob.a / prob.b, 7, with_hessian=derivatives)
    if not derivatives:
        return math.inf if out is None else out["J"]
    if out is None:
        return math.inf, np.full(7, np.nan), np.full((7, 7), np.nan)
    Jm = _frame_jacobian(R, s, prob.c, prob.a, prob.b, 7)
    Jmi = np.linalg.inv(Jm)
    return out["J"], Jmi.T @ out["g"], Jmi.T @ out["H"] @ Jmi
