"""The translation-only ML fit: ``fit_similarity(..., parameters="translation")``, dst ≈ src + t.

With R = I and s = 1 fixed, the weight of eq. (8) no longer depends on the parameters,
W_α = (V0[r_α] + V0[r'_α])⁻¹, and the cost (9) is a quadratic in t,

    J(t) = ½ Σ_α (d_α − t)ᵀ W_α (d_α − t),   d_α = r'_α − r_α.

∇J = −Σ_α W_α (d_α − t) vanishes at the weighted mean

    t̂ = (Σ_α W_α)⁻¹ Σ_α W_α d_α,

and the Hessian is H = Σ_α W_α everywhere (Gauss–Newton is exact here: W does not depend on t).
Because t̂ is linear in the data and Cov[d_α] = ε²·W_α⁻¹ (the two points' errors are
independent), Cov[t̂] = H⁻¹(Σ_α W_α·ε²W_α⁻¹·W_α)H⁻¹ = ε²·H⁻¹ — exactly, not to first order; and
for Gaussian noise 2J/ε² is exactly χ² with 3N − 3 degrees of freedom.

With a (3N, 3N) covariance for either set (point-major, docs/sinex.md) the same holds with the
stacked d = x' − x, A = 1_N ⊗ I₃ and Σ = V + V' (the correlated model's Σ at R = I, s = 1):
J = ½ (d − A·t)ᵀ Σ⁻¹ (d − A·t), t̂ = (AᵀΣ⁻¹A)⁻¹ AᵀΣ⁻¹d, H = AᵀΣ⁻¹A; O(N³) through one Cholesky
factorisation of Σ.

The result is a SimilarityFit with R = I, s = 1, dof = 3N − 3, and covariances in the rigid
layout (6, 6) over (ω, t) whose ω rows and columns are zero (the rotation is fixed, not
estimated): ``fit.covariance[3:6, 3:6]`` is t's in every parameter set (docs/conventions.md).
"""

from __future__ import annotations

import math

import numpy as np

from ._correlated import _PIVOT_TOL, _inverse_jacobi, _potrf, _potrs
from ._covariances import classify_pair
from ._validate import as_points
from .results import SimilarityFit

__all__ = ["fit_translation", "MIN_POINTS"]

#: A translation needs one point; two give a noise level ε̂ (dof = 3) and so the a-posteriori covariance.
MIN_POINTS = 2

_SINGULAR = ("src_cov/dst_cov: V0[r] + V0[r'] is singular for {k} point(s) (both covariances vanish in a "
             "common direction); give at least one of them a positive variance there")
_SINGULAR_DENSE = ("src_cov/dst_cov: V0[src] + V0[dst] is singular (the covariances vanish together in some "
                   "direction); give at least one of them a positive variance there")


def _weights(S):
    """W_α = S_α⁻¹ for S (N, 3, 3) symmetric PSD, by eigen-decomposition; the count of S_α that
    are singular (smallest eigenvalue ≤ 1e-14 of the largest: at the rounding of the sum)."""
    w, U = np.linalg.eigh(S)
    singular = ~(w[:, 0] > _PIVOT_TOL * w[:, 2])
    if singular.any():
        return None, int(singular.sum())
    return np.einsum("aij,aj,akj->aik", U, 1.0 / w, U), 0


def _per_point(d, Vs, Vd):
    """(t̂, J, H, ∇_t J) with per-point covariances (N, 3, 3) or shared (1, 3, 3)."""
    n = d.shape[0]
    W, nbad = _weights(np.broadcast_to(Vs, (n, 3, 3)) + np.broadcast_to(Vd, (n, 3, 3)))
    if W is None:
        raise ValueError(_SINGULAR.format(k=nbad))
    H = W.sum(axis=0)
    t = np.linalg.solve(H, np.einsum("aij,aj->i", W, d))
    e = d - t
    We = np.einsum("aij,aj->ai", W, e)
    return t, 0.5 * float(np.einsum("ai,ai->", e, We)), 0.5 * (H + H.T), -We.sum(axis=0)


def _dense_side(cov, n):
    """A checked Covariance as a (3n, 3n) array of its own (the sum is made in it)."""
    if cov.is_dense:
        return np.array(cov.array)
    out = np.zeros((3 * n, 3 * n))
    idx = np.arange(n)
    out.reshape(n, 3, n, 3)[idx, :, idx, :] = np.broadcast_to(cov.array, (n, 3, 3))
    return out


def _correlated(d, Vs, Vd):
    """(t̂, J, H, ∇_t J) with Σ = V + V' dense (3N, 3N); Vs, Vd checked Covariances."""
    n = d.shape[0]
    S = _dense_side(Vs, n)
    S += _dense_side(Vd, n)
    diag = np.diag(S).copy()
    if not (diag.min() > 0.0):
        raise ValueError(_SINGULAR_DENSE)
    isd = 1.0 / np.sqrt(diag)  # equilibrated by the diagonal, as the correlated fit factors Σ
    S *= isd[:, None]
    S *= isd[None, :]
    L, info = _potrf(S.T, lower=1, clean=0, overwrite_a=1)
    if info != 0 or not (np.diag(L).min() ** 2 > _PIVOT_TOL):
        raise ValueError(_SINGULAR_DENSE)
    rhs = np.empty((3 * n, 4))
    rhs[:, :3] = np.tile(np.eye(3), (n, 1))  # A = 1_N ⊗ I₃
    rhs[:, 3] = d.reshape(-1)
    Y = isd[:, None] * _potrs(L, isd[:, None] * rhs, lower=1)[0]  # Σ⁻¹[A | d]
    sums = Y.reshape(n, 3, 4).sum(axis=0)  # Aᵀ Σ⁻¹ [A | d]
    H = 0.5 * (sums[:, :3] + sums[:, :3].T)
    t = np.linalg.solve(H, sums[:, 3])
    y = Y[:, 3] - Y[:, :3] @ t  # Σ⁻¹ e, e = d − A t
    e = d.reshape(-1) - np.tile(t, n)
    return t, 0.5 * float(e @ y), H, -y.reshape(n, 3).sum(axis=0)


def fit_translation(src, dst, src_cov, dst_cov) -> SimilarityFit:
    """The ML translation dst ≈ src + t (module docstring); covariances in any form of
    fit_similarity, including (3N, 3N), raw or classified (sim3fit._covariances). Returns a SimilarityFit (R = I, s = 1, dof = 3N − 3,
    covariances (6, 6) over (ω, t) [rad, user units] with zero ω rows and columns)."""
    src = as_points(src, "src", MIN_POINTS)
    dst = as_points(dst, "dst", MIN_POINTS)
    if src.shape != dst.shape:
        raise ValueError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    n = src.shape[0]
    d = dst - src
    # checked in turn, src first: the sums below are made here, not by the core
    Vs, Vd = classify_pair(src_cov, dst_cov, n, check=True)
    if Vs.is_dense or Vd.is_dense:
        t, J, H, g = _correlated(d, Vs, Vd)
    else:
        t, J, H, g = _per_point(d, Vs.array, Vd.array)
    Hinv = _inverse_jacobi(H)
    dof = 3 * n - 3
    cov_ap = np.zeros((6, 6))
    if Hinv is None or not math.isfinite(J):  # only at covariances of wildly different sizes
        cov_ap[3:, 3:] = np.inf
        cov = cov_ap
        converged, message = False, ("the Gauss-Newton Hessian is singular: the parameters are not determined "
                                     "by the data")
    else:
        cov_ap[3:, 3:] = Hinv
        cov = (2.0 * J / dof) * cov_ap
        converged, message = True, "closed form (translation only: the weighted mean of r' − r)"
    gradient = np.zeros(6)
    gradient[3:] = g
    return SimilarityFit(R=np.eye(3), t=t, s=1.0, cost=J, dof=dof, covariance=cov,
                         covariance_apriori=cov_ap, iterations=0, converged=converged, message=message,
                         method="ml", n_points=n, gradient=gradient, parameters="translation")
