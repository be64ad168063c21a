"""Alignment of an estimated trajectory to a reference: ref ≈ s·R·est + t.

Kinds: "sim3" (rotation, translation, scale: monocular), "se3" (rigid), "posyaw" (rotation about
the gravity axis z and translation, optionally scale: visual-inertial odometry, whose roll and
pitch are observable), "none". Estimators: "isotropic" — least squares on the positions, the closed
forms (Umeyama 1991 for sim3/se3, exactly evo's; the 2-D Procrustes across z for posyaw) — and
"ml" — maximum likelihood with the per-pose position covariances (sim3fit.fit_similarity, Method 3) —
and "robust" — the same ML fit on the poses that LO-RANSAC in each pose's own metric keeps
(sim3fit.fit_similarity_robust: bad poses, where tracking failed, do not bend the alignment).
"""

from __future__ import annotations

import numpy as np

from .. import fit as _fit
from .._validate import GeometryError
from ..results import SimilarityFit
from .._arrays import read_only
from ..transform import Similarity
from ._trajectory import Trajectory, _check_trajectory

__all__ = ["KINDS", "ESTIMATORS", "align", "align_robust", "umeyama", "posyaw_closed_form"]

KINDS = ("sim3", "se3", "posyaw", "none")
ESTIMATORS = ("isotropic", "ml", "robust")
GRAVITY_AXIS = (0.0, 0.0, 1.0)


def umeyama(src, dst, with_scale=True):
    """Least-squares (R, t, s) of dst ≈ s·R·src + t (Umeyama 1991, eqs. 34–43): R = U·S·Vᵀ from the
    SVD of the cross-covariance Σ_xy = (1/N)·Σ(dst − μ_dst)(src − μ_src)ᵀ, S = diag(1, 1, ±1) for
    det R = +1, s = tr(D·S)/σ²_src (σ²_src the mean squared distance of src from its centroid), or
    1 without scale, and t = μ_dst − s·R·μ_src."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    x, y = src - mu_s, dst - mu_d
    cov_xy = y.T @ x / src.shape[0]
    U, D, Vt = np.linalg.svd(cov_xy)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    s = float(D @ S / (np.sum(x * x) / src.shape[0])) if with_scale else 1.0
    return R, mu_d - s * R @ mu_s, s


def posyaw_closed_form(src, dst, with_scale=False):
    """Least-squares (R, t, s) of dst ≈ s·R·src + t with R a rotation about z (yaw).

    After centring (x = src − μ_src, y = dst − μ_dst), Σ|y − s·R(θ)·x|² is smallest where
    Σ yᵀR(θ)x = A·cos θ + B·sin θ is largest, A = Σ(x₁y₁ + x₂y₂), B = Σ(x₁y₂ − x₂y₁): θ =
    atan2(B, A) whatever s > 0 (the 2-D Procrustes of the horizontal components; z does not turn).
    Then s = (√(A² + B²) + Σx₃y₃)/Σ|x|² (or 1), t = μ_dst − s·R·μ_src."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    x, y = src - mu_s, dst - mu_d
    A = float(np.sum(x[:, 0] * y[:, 0] + x[:, 1] * y[:, 1]))
    B = float(np.sum(x[:, 0] * y[:, 1] - x[:, 1] * y[:, 0]))
    th = np.arctan2(B, A)
    c, sn = np.cos(th), np.sin(th)
    R = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
    s = 1.0
    if with_scale:
        s = (np.hypot(A, B) + float(np.sum(x[:, 2] * y[:, 2]))) / float(np.sum(x * x))
        if not s > 0:
            raise GeometryError("posyaw with scale: the best scale is not positive (the estimate's shape does "
                                "not correlate with the reference's)")
    return R, mu_d - s * R @ mu_s, float(s)


def _check_n_align(n_align, n):
    if n_align is None:
        return n
    if isinstance(n_align, bool) or not isinstance(n_align, (int, np.integer)) or n_align < 3:
        raise ValueError(f"n_align must be an integer >= 3 (poses counted from the start), got {n_align!r}")
    return int(min(n_align, n))


def estimator_argument(method, estimator):
    """The estimator of ``method=`` (the package's name for it, as in fit_similarity) or of
    ``estimator=`` (this module's older name, still taken); both given must agree."""
    if method is not None and estimator is not None and method != estimator:
        raise ValueError(f"method={method!r} and estimator={estimator!r} name the same choice: give one of them")
    chosen = method if method is not None else estimator if estimator is not None else "isotropic"
    if chosen not in ESTIMATORS:
        raise ValueError(f"method must be one of {ESTIMATORS}, got {chosen!r}")
    return chosen


def align(ref: Trajectory, est: Trajectory, *, kind="sim3", method=None, n_align=None, scale=False,
          max_iter=100, estimator=None) -> SimilarityFit | None:
    """The similarity T with ref ≈ T(est) = s·R·est + t, from associated trajectories (pose k of
    `ref` with pose k of `est`: see :func:`associate` and ``Association.apply``).

    kind : "sim3", "se3", "posyaw" (R about z; ``scale=True`` adds s) or "none" (returns None).
    method : "isotropic" — least squares on the positions (Umeyama for sim3/se3, identical to
        evo's ``align``; the closed form of :func:`posyaw_closed_form`); "ml" — the maximum-likelihood
        alignment with the position covariances of both trajectories (a trajectory without them
        counts as exact; neither: the identity for both), by :func:`sim3fit.fit_similarity`
        started from the isotropic solution.
        "robust" — :func:`align_robust`'s ML fit on the inlier poses (sim3 and se3).
    n_align : align on the first n pose pairs only (evo's ``--n_to_align``; default all).
    estimator : the older name of ``method`` (docs/conventions.md, "Vocabulary").

    Returns a :class:`sim3fit.SimilarityFit`: R, t [the reference's unit], s, and their standard
    errors over (ω, t, s) (ω rad, left perturbation). For "isotropic" the covariance is that of
    least squares under independent isotropic noise of the reference positions (ε̂ from the
    residuals: ``covariance`` = ε̂²·H⁻¹, H the Gauss–Newton Hessian of ½Σ|e|² at the estimate).
    """
    _check_trajectory(ref, "ref")
    _check_trajectory(est, "est")
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    estimator = estimator_argument(method, estimator)
    if scale and kind != "posyaw":
        raise ValueError(f"scale=True is for kind 'posyaw' ('sim3' always fits the scale, 'se3' never), got "
                         f"kind {kind!r}")
    if len(ref) != len(est):
        raise ValueError(f"ref and est must be associated pose by pose (same length), got {len(ref)} and {len(est)} "
                         "poses; see associate()")
    if kind == "none":
        return None
    n = _check_n_align(n_align, len(ref))
    if n < 3:
        raise ValueError(f"{n} associated pose pair(s): at least 3 are needed to align")
    if estimator == "robust":
        return align_robust(ref, est, kind=kind, n_align=n_align, max_iter=max_iter).fit
    dst, src = ref.positions[:n], est.positions[:n]
    with_scale = kind == "sim3" or (kind == "posyaw" and scale)
    axis = GRAVITY_AXIS if kind == "posyaw" else None
    if kind == "posyaw":
        R, t, s = posyaw_closed_form(src, dst, with_scale)
    else:
        R, t, s = umeyama(src, dst, with_scale)
    if estimator == "isotropic":
        return _least_squares_fit(src, dst, R, t, s, with_scale, axis, kind)
    src_cov, dst_cov = _pose_covariances(ref, est, n)
    try:
        return _fit.fit_similarity(src, dst, src_cov, dst_cov, method="ml", fix_scale=not with_scale,
                                   init=Similarity(R, t, s), rotation_axis=axis, max_iter=max_iter)
    except GeometryError as exc:
        raise GeometryError(f"cannot align the first {n} poses of est to ref: {exc} (src: est, dst: ref)") from None


def _pose_covariances(ref, est, n):
    """(src_cov, dst_cov) of the first n pairs: the trajectory without covariances is exact; without
    any, the identity for both (equal isotropic noise of unknown size)."""
    src_cov = None if est.covariances is None else est.covariances[:n]
    dst_cov = None if ref.covariances is None else ref.covariances[:n]
    if (src_cov is None) != (dst_cov is None):
        src_cov, dst_cov = (0.0 if src_cov is None else src_cov), (0.0 if dst_cov is None else dst_cov)
    return src_cov, dst_cov


def align_robust(ref: Trajectory, est: Trajectory, *, kind="sim3", n_align=None, noise_level=None, seed=0,
                 max_iter=100):
    """The robust alignment ref ≈ s·R·est + t (kind "sim3" or "se3"): :func:`sim3fit.fit_similarity_robust`
    on the first n pose pairs with the position covariances (as for estimator "ml"), so that poses
    where tracking failed are found in each pose's own metric and left out. noise_level: ε when the
    covariances are absolute (None: estimated robustly). Returns the :class:`sim3fit.RobustFit`
    (``.fit`` the ML fit on the inliers, ``.inliers`` the kept pairs, deterministic for `seed`)."""
    from ..robust import fit_similarity_robust

    _check_trajectory(ref, "ref")
    _check_trajectory(est, "est")
    if kind not in ("sim3", "se3"):
        raise ValueError(f"the robust alignment is for kind 'sim3' or 'se3' (the robust fit has no fixed rotation "
                         f"axis), got kind {kind!r}")
    if len(ref) != len(est):
        raise ValueError(f"ref and est must be associated pose by pose (same length), got {len(ref)} and {len(est)} "
                         "poses; see associate()")
    n = _check_n_align(n_align, len(ref))
    if n < 4:
        raise ValueError(f"{n} associated pose pair(s): the robust alignment needs at least 4")
    src_cov, dst_cov = _pose_covariances(ref, est, n)
    try:
        return fit_similarity_robust(est.positions[:n], ref.positions[:n], src_cov, dst_cov, noise_level=noise_level,
                                     seed=seed, fix_scale=kind == "se3", max_iter=max_iter)
    except GeometryError as exc:
        raise GeometryError(f"cannot align the first {n} poses of est to ref: {exc} (src: est, dst: ref)") from None


def _least_squares_fit(src, dst, R, t, s, with_scale, axis, kind):
    """The SimilarityFit of a least-squares estimate: J = ½Σ|e|², its Gauss–Newton H⁻¹ (the KCR
    machinery at the estimate, unit weights on ref, est exact) and ε̂² = 2J/dof."""
    n = src.shape[0]
    T = Similarity(R, t, s)
    e = dst - T.apply(src)
    J = 0.5 * float(np.sum(e * e))
    try:
        H_inv = _fit.kcr_bound(src, 0.0, 1.0, T, fix_scale=not with_scale, rotation_axis=axis)
    except GeometryError as exc:
        raise GeometryError(f"cannot align the first {n} poses of est to ref: {exc} (src_true: est's "
                            "positions)") from None
    npar = 7 if with_scale else 6
    dof = 3 * n - (npar - 2 if axis is not None else npar)
    eps2 = 2.0 * J / dof if dof > 0 else np.inf
    fit = SimilarityFit(R=T.R, t=T.t, s=T.s, cost=J, dof=dof, covariance=eps2 * H_inv, covariance_apriori=H_inv,
                        iterations=0, converged=True,
                        message="closed form (Umeyama 1991)" if kind != "posyaw" else "closed form (yaw Procrustes)",
                        method="isotropic", n_points=n, fix_scale=not with_scale)
    if axis is not None:
        object.__setattr__(fit, "rotation_axis", read_only(axis))
    return fit
