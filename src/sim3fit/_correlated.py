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

Numerics: the core's (cpp/include/sim3fit/dense.hpp) — the same centred, unit-RMS frame as the
per-point fit (u = (r − c)/a, u' = (r' − c')/b, where J is the same number), Σ equilibrated by its
diagonal and factored by scipy's LAPACK (dpotrf, handed to the core as a function pointer), and
the one LM of lm.hpp, started from the per-point fit with the diagonal blocks. A factor of Σ is
reused while the LM moves: Σ⁻¹b comes from the split iteration K0 z ← b − ΔK z on it (in the frame
of the larger covariance, so that with one set exact it is exact), and Σ is factored afresh only
when that converges slowly. Each factorisation is O(N³); typical fits need one or two
(benchmarks/correlated.py), and with one set exact none beyond the check's, whose factor of the
dense matrix is Σ's there.
"""

from __future__ import annotations

import warnings as _warnings

import numpy as np
import scipy.linalg as sla

from . import _core
from ._core import ProblemCode
from ._covariances import classify_pair, per_point
from ._validate import BLAS_LAPACK, GeometryError, GeometryWarning, as_points

__all__ = ["fit_similarity_correlated", "correlated_cost"]

# A Cholesky pivot² of an equilibrated (unit-diagonal) matrix at or below this: singular (the
# core's; sim3fit._translation's dense path factors with it too), and of the Jacobi-scaled H.
_PIVOT_TOL = _core.PIVOT_TOL
_JACOBI_SINGULAR = _core.JACOBI_SINGULAR
_potrf, _potrs = sla.lapack.dpotrf, sla.lapack.dpotrs

_SINGULAR_START = ("src_cov/dst_cov: s²·(I⊗R)·V0[src]·(I⊗R)ᵀ + V0[dst] is singular at the initial estimate "
                   "(the covariances vanish together in some direction); give at least one of them a positive "
                   "variance there")
_NO_COVARIANCE = np.zeros(0)


class _Side:
    """One set's covariance as the dense core takes it, from its checked Covariance: "zero"
    (exact points), "blocks" (N, 3, 3) or "dense" (3N, 3N), in the user's units; ``core`` is the
    array the core takes (empty for zero) and ``blocks`` the diagonal blocks (the per-point start)."""

    def __init__(self, cov):
        self.kind = "zero" if cov.is_zero else "dense" if cov.is_dense else "blocks"
        self.blocks = cov.blocks()
        # a checked dense matrix is exactly symmetric: the core reads either triangle
        a = cov.array if cov.is_dense else self.blocks
        self.core = _NO_COVARIANCE if self.kind == "zero" else np.ascontiguousarray(a)
        # the check's factor, which the core takes as Σ's when the other set is exact
        self.factor = cov.factor if self.kind == "dense" and cov.factor is not None else _NO_COVARIANCE


def _sides(src, dst, src_cov, dst_cov):
    """The points, fully checked, and the _Side of each covariance (raw or classified)."""
    src = as_points(src, "src")
    dst = as_points(dst, "dst")
    if src.shape != dst.shape:
        raise ValueError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    n = src.shape[0]
    src_cov, dst_cov = classify_pair(src_cov, dst_cov, n)
    # checked in turn, src first (the per-point ones too: this module computes with them)
    return src, dst, _Side(src_cov.check()), _Side(dst_cov.check())


def _per_point_start(fit_similarity, src, dst, src_side, dst_side, parameters, init, max_iter):
    """The per-point ML fit (`fit_similarity`) with the diagonal blocks (symmetric, negative
    eigenvalues of rounding clipped), which also checks the geometry; Method 1 where those blocks
    give no usable weight. Returns (R, t, s, geometry warnings)."""

    def blocks(side, name):  # made here, so no argument to classify: the per-point value at once
        w, U = np.linalg.eigh(0.5 * (side.blocks + side.blocks.transpose(0, 2, 1)))
        return per_point(name, np.einsum("aij,aj,akj->aik", U, np.clip(w, 0.0, None), U))

    with _warnings.catch_warnings(record=True) as caught:
        _warnings.simplefilter("always")
        try:
            f = fit_similarity(src, dst, blocks(src_side, "src_cov"), blocks(dst_side, "dst_cov"),
                               parameters=parameters, init=init, max_iter=max_iter)
        except GeometryError:
            raise
        except ValueError:  # e.g. blocks singular together although the full Σ is not
            f = fit_similarity(src, dst, method="isotropic", parameters=parameters)
    texts = tuple(str(w.message) for w in caught if issubclass(w.category, GeometryWarning))
    return f.R, f.t, f.s, texts


def fit_similarity_correlated(src, dst, src_cov, dst_cov, *, per_point_fit, method="ml", parameters="similarity",
                              init=None, max_iter=100, gtol=0.0):
    """Method 3 (ML) with src_cov and/or dst_cov given as one (3N, 3N) matrix (point-major), the
    other in any form of fit_similarity, either raw or classified (sim3fit._covariances). Options
    as validated by fit_similarity; per_point_fit is fit_similarity itself, which gives the start
    (passed in: this module sits below it).

    Returns (the core's Fit, as fit_ml returns it, and the start's geometry warnings): J of the
    cost above, H⁻¹ over (ω, t, s) [rad, user units, 1], for fit_similarity to make the
    SimilarityFit of every other fit (dof = 3N − 7, 3N − 6 rigid)."""
    src, dst = as_points(src, "src"), as_points(dst, "dst")
    if src.shape != dst.shape:
        raise ValueError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    src_cov, dst_cov = classify_pair(src_cov, dst_cov, src.shape[0])
    if method != "ml":
        name = "src_cov" if src_cov.is_dense else "dst_cov"
        raise ValueError(f"method {method!r} takes per-point covariances; {name} of shape (3N, 3N), correlating "
                         "all points, is fitted by method 'ml' only")
    src, dst, src_side, dst_side = _sides(src, dst, src_cov, dst_cov)
    R0, t0, s0, texts = _per_point_start(per_point_fit, src, dst, src_side, dst_side, parameters, init, max_iter)
    for w in texts:
        _warnings.warn(w, GeometryWarning, stacklevel=3)
    fit = _core.fit_dense(src, dst, src_side.core, dst_side.core, src_side.factor, dst_side.factor,
                          np.ascontiguousarray(R0), np.ascontiguousarray(t0), float(s0),
                          6 if parameters != "similarity" else 7, int(max_iter), float(gtol), *BLAS_LAPACK)
    if fit.info.code == ProblemCode.SINGULAR_START:
        raise ValueError(_SINGULAR_START)
    return fit, texts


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


def correlated_cost(src, dst, src_cov, dst_cov, transform, *, derivatives=False):
    """J = ½ eᵀ Σ⁻¹ e of the correlated model at a Similarity (covariances in any form of
    fit_similarity, including (3N, 3N)); inf where Σ is singular. With ``derivatives``,
    (J, ∇J (7,), Gauss–Newton H (7, 7)) over (ω, t, s) in the user's units, ω a left
    perturbation. The core's evaluation (dense.hpp), for checks and examples."""
    src, dst, src_side, dst_side = _sides(src, dst, src_cov, dst_cov)
    at = _core.dense_evaluate(src, dst, src_side.core, dst_side.core, np.ascontiguousarray(transform.R),
                              np.ascontiguousarray(transform.t), float(transform.s), *BLAS_LAPACK)
    if not derivatives:
        return np.inf if at["singular"] else at["cost"]
    if at["singular"]:
        return np.inf, np.full(7, np.nan), np.full((7, 7), np.nan)
    Jmi = np.linalg.inv(at["frame_jacobian"])  # frame → user: g_user = Jm⁻ᵀ g, H_user = Jm⁻ᵀ H Jm⁻¹
    return at["cost"], Jmi.T @ at["gradient"], Jmi.T @ at["hessian"] @ Jmi
