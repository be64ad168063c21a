"""The alignment with the poses' orientations as well as their positions (docs/trajectory.md,
"Orientations in the alignment").

J(R, t, s) = ½·Σ e_kᵀ·W_k·e_k + ½·Σ r_kᵀ·Ω_k·r_k with the position residual
e_k = p_ref,k − (s·R·p_est,k + t), W_k = (s²·R·V_est,k·Rᵀ + V_ref,k)⁻¹ (the ML cost of
:func:`sim3fit.fit_similarity`), and the orientation residual r_k = log(R_ref,k·(R·R_est,k)ᵀ), the
rotation vector of the aligned estimate's orientation error in the reference's world frame,
Ω_k = (R·Σ_est,k·Rᵀ + Σ_ref,k)⁻¹ with the trajectories' orientation covariances (left
perturbations in their world frames; one without them counts as exact), or Ω_k = I/σ² (σ: the
orientation standard deviation of a pose pair). Either is in the positions' scale: both are known
up to the one factor ε² that the fit estimates. Positions alone leave the roll about the
line of a nearly straight trajectory undetermined; one orientation per pose determines it.

The minimiser is found by scipy's trust-region least squares (``least_squares``) on the whitened
residuals (L_k⁻¹·e_k, r_k/σ; L_kL_kᵀ = W_k⁻¹) from a start that needs no position geometry: R
the chordal mean of R_ref,k·R_est,kᵀ, then s and t from the positions. The covariance is H⁻¹ of
the Gauss–Newton H = AᵀA at the estimate, A the derivative of the whitened residuals with the
weights held at the estimate (so that the position part is eq. (30)'s H, as the core's), by
central differences over (ω, t, s) with ω a left perturbation of R̂ (docs/conventions.md);
ε̂² = 2J/dof with dof = 6M − parameters.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ..results import SimilarityFit
from .._validate import GeometryError

__all__ = ["orientation_fit"]


def _start(src, dst, R_src, R_dst, with_scale):
    """R: the chordal mean of R_dst,k·R_src,kᵀ (the SVD of their sum, det +1); then s and t of the
    positions given R."""
    D = np.einsum("nij,nkj->ik", R_dst.as_matrix(), R_src.as_matrix())
    U, _, Vt = np.linalg.svd(D)
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    x, y = src - cs, dst - cd
    s = 1.0
    if with_scale:
        num, den = float(np.sum(y * (x @ R.T))), float(np.sum(x * x))
        s = num / den if den > 0 and num > 0 else 1.0
    return R, cd - s * R @ cs, s


def orientation_fit(src, dst, R_src, R_dst, src_cov, dst_cov, orientation_std, parameters, max_iter=100,
                    src_ocov=None, dst_ocov=None):
    """The SimilarityFit of dst ≈ s·R·src + t with R_dst ≈ R·R_src (module docs): src, dst (M, 3)
    positions (est, ref), R_src, R_dst their orientations (scipy Rotations of M), src_cov, dst_cov
    the positions' covariances ((M, 3, 3), a scalar variance, or None: the identity); the
    orientations' weight: orientation_std σ > 0 [rad, in the positions' scale], or (when σ is
    None) their covariances src_ocov, dst_ocov ((M, 3, 3) or None: exact)."""
    M = src.shape[0]
    with_scale = parameters == "similarity"
    npar = 7 if with_scale else 6
    if 6 * M <= npar:
        raise ValueError(f"{M} pose pair(s): too few to align with orientations")

    def cov(V):
        if V is None:
            return np.broadcast_to(np.eye(3), (M, 3, 3))
        V = np.asarray(V, dtype=float)
        return np.broadcast_to(V * np.eye(3) if V.ndim == 0 else V, (M, 3, 3))

    Vs, Vd = cov(src_cov), cov(dst_cov)
    inv_sigma = None if orientation_std is None else 1.0 / float(orientation_std)
    zero = np.zeros((M, 3, 3))
    Os = zero if src_ocov is None else np.asarray(src_ocov, dtype=float)
    Od = zero if dst_ocov is None else np.asarray(dst_ocov, dtype=float)

    def rotation_factors(Rm):
        """Cholesky factors of R·Σ_est·Rᵀ + Σ_ref (the orientation residuals' covariances)."""
        return np.linalg.cholesky(np.einsum("ij,njk,lk->nil", Rm, Os, Rm) + Od)

    def unpack(x, R0):
        R = Rotation.from_rotvec(x[:3]) * R0
        return R, x[3:6], (x[6] if with_scale else 1.0)

    def residuals(x, R0, L=None, Lr=None):
        # L, Lr: the weights' Cholesky factors held fixed (the Gauss-Newton H of eq. (30)
        # differentiates the residuals only); None: the weights at x (the cost that is minimised)
        R, t, s = unpack(x, R0)
        Rm = R.as_matrix()
        e = dst - (s * src @ Rm.T + t)
        if L is None:
            L = np.linalg.cholesky(s * s * np.einsum("ij,njk,lk->nil", Rm, Vs, Rm) + Vd)
        w = np.linalg.solve(L, e[:, :, None])[:, :, 0]
        r = (R_dst * (R * R_src).inv()).as_rotvec()
        if inv_sigma is not None:
            wr = inv_sigma * r
        else:
            wr = np.linalg.solve(rotation_factors(Rm) if Lr is None else Lr, r[:, :, None])[:, :, 0]
        return np.concatenate([w.ravel(), wr.ravel()])

    R0, t0, s0 = _start(src, dst, R_src, R_dst, with_scale)
    R0 = Rotation.from_matrix(R0)
    x0 = np.r_[np.zeros(3), t0, [s0] if with_scale else []]
    lower = np.full(x0.size, -np.inf)
    if with_scale:
        lower[6] = 1e-12 * s0
    try:
        sol = least_squares(residuals, x0, args=(R0,), method="trf", bounds=(lower, np.inf), x_scale="jac",
                            ftol=1e-14, xtol=1e-14, gtol=1e-14, max_nfev=max(int(max_iter), 1) * (npar + 1))
    except np.linalg.LinAlgError:
        raise GeometryError("a pose's weight is singular (s²·R·V_est·Rᵀ + V_ref of the positions, or R·Σ_est·Rᵀ + "
                            "Σ_ref of the orientations): its covariances cannot be inverted") from None
    R, t, s = unpack(sol.x, R0)
    # the covariance over (ω, t, s), ω a left perturbation of R̂: A by central differences at ω = 0
    x_hat = np.r_[np.zeros(3), t, [s] if with_scale else []]
    f0 = residuals(x_hat, R)
    Rm = R.as_matrix()
    L_hat = np.linalg.cholesky(s * s * np.einsum("ij,njk,lk->nil", Rm, Vs, Rm) + Vd)
    Lr_hat = None if inv_sigma is not None else rotation_factors(Rm)
    A = np.empty((f0.size, npar))
    for i in range(npar):
        h = 1e-6 * max(abs(x_hat[i]), 1.0) if i >= 3 else 1e-7
        d = np.zeros(npar)
        d[i] = h
        A[:, i] = (residuals(x_hat + d, R, L_hat, Lr_hat) - residuals(x_hat - d, R, L_hat, Lr_hat)) / (2.0 * h)
    H = A.T @ A
    J = 0.5 * float(f0 @ f0)
    dof = 6 * M - npar
    message = "converged" if sol.success else f"least squares did not converge: {sol.message}"
    converged = bool(sol.success)
    cov_ap = np.full((npar, npar), np.inf)
    try:
        scale = np.sqrt(np.diag(H))
        if np.all(scale > 0) and np.linalg.cond(H / np.outer(scale, scale)) < 1e13:
            cov_ap = np.linalg.inv(H / np.outer(scale, scale)) / np.outer(scale, scale)
            cov_ap = 0.5 * (cov_ap + cov_ap.T)
        else:
            converged, message = False, "the Gauss-Newton Hessian is singular: the parameters are not determined"
    except np.linalg.LinAlgError:
        converged, message = False, "the Gauss-Newton Hessian is singular: the parameters are not determined"
    eps2 = 2.0 * J / dof if dof > 0 else math.inf
    cov_post = np.where(np.isfinite(cov_ap), eps2 * np.where(np.isfinite(cov_ap), cov_ap, 0.0), np.inf)
    return SimilarityFit(R=R.as_matrix(), t=np.asarray(t, dtype=float), s=float(s), cost=J, dof=dof,
                         covariance=cov_post, covariance_apriori=cov_ap, iterations=int(sol.nfev),
                         converged=converged, message=message, method="ml", n_points=M,
                         parameters=parameters)
