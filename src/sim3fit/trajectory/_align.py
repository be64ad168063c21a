"""Alignment of an estimated trajectory to a reference: ref ≈ s·R·est + t.

What is estimated is said as for :func:`sim3fit.fit_similarity`: ``parameters="similarity"``
(rotation, translation, scale: monocular) or ``"rigid"`` (s = 1), and ``rotation_axis=`` to turn
about a fixed axis only ((0, 0, 1): yaw about gravity, for visual-inertial odometry, whose roll and
pitch are observable). rpg_trajectory_evaluation's and evo's names ("sim3", "se3", "posyaw",
"none": ``KINDS``, the command line's ``--align``) map onto them (:func:`kind_parameters`).
Estimators (``method=``): "isotropic" — least squares on the positions, the closed forms (Umeyama
1991, exactly evo's; the 2-D Procrustes across the axis for a rotation axis) — and "ml" — maximum
likelihood with the per-pose position covariances (sim3fit.fit_similarity, Method 3) — and
"robust" — the same ML fit on the poses that LO-RANSAC in each pose's own metric keeps
(sim3fit.fit_similarity_robust: bad poses, where tracking failed, do not bend the alignment).
"""

from __future__ import annotations

import numpy as np

from .. import fit as _fit
from .._validate import GeometryError, deprecated, parameter_set
from ..results import SimilarityFit
from .._arrays import read_only
from ..transform import Similarity
from ._trajectory import Trajectory, _check_trajectory

__all__ = ["KINDS", "ESTIMATORS", "align", "align_robust", "umeyama", "posyaw_closed_form", "kind_parameters",
           "kind_name"]

#: rpg_trajectory_evaluation's / evo's alignment names (``sim3fit traj --align``); see kind_parameters.
KINDS = ("sim3", "se3", "posyaw", "none")
ESTIMATORS = ("isotropic", "ml", "robust")
GRAVITY_AXIS = (0.0, 0.0, 1.0)
_ALIGNED = ("similarity", "rigid")


def kind_parameters(kind, scale=False):
    """(parameters, rotation_axis) of an rpg/evo alignment name, or None for "none": "sim3" is
    ("similarity", None), "se3" ("rigid", None), "posyaw" ("rigid", (0, 0, 1)) and, with
    ``scale=True`` (``--scale``), ("similarity", (0, 0, 1))."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if scale and kind != "posyaw":
        raise ValueError(f"scale=True is for kind 'posyaw' ('sim3' always fits the scale, 'se3' never), got "
                         f"kind {kind!r}")
    if kind == "none":
        return None
    if kind == "posyaw":
        return ("similarity" if scale else "rigid"), GRAVITY_AXIS
    return ("similarity" if kind == "sim3" else "rigid"), None


def kind_name(parameters, rotation_axis):
    """The rpg/evo name of an alignment ("sim3", "se3", "posyaw"; "none" for parameters None), or
    None when it has none (a rotation axis other than z)."""
    if parameters is None:
        return "none"
    if rotation_axis is None:
        return "sim3" if parameters == "similarity" else "se3"
    return "posyaw" if np.array_equal(rotation_axis, GRAVITY_AXIS) else None


def alignment_argument(parameters, rotation_axis, kind, scale, where, stacklevel=4):
    """(parameters, unit rotation axis or None) of an alignment, or None for no alignment, from the
    package's names (parameters, rotation_axis) or the deprecated kind= / scale= (both given must
    agree)."""
    if kind is not None or scale is not None:
        old = ", ".join(f"{k}={v!r}" for k, v in (("kind", kind), ("scale", scale)) if v is not None)
        try:
            mapped = kind_parameters("sim3" if kind is None else kind, bool(scale))
        except ValueError:
            mapped = ("similarity' or 'rigid", None)  # the message of the check below follows
        new = ("evaluate(..., align=False)" if mapped is None else f"parameters={mapped[0]!r}"
               + ("" if mapped[1] is None else f", rotation_axis={mapped[1]}"))
        deprecated(f"{where}({old})", new, stacklevel)
    axis = None if rotation_axis is None else tuple(_fit._unit_axis(rotation_axis))
    if kind is None and scale is None:
        return parameter_set(parameters, None, _ALIGNED, where), axis
    mapped = kind_parameters("sim3" if kind is None else kind, bool(scale))
    if mapped is None:
        if parameters is not None or rotation_axis is not None:
            raise ValueError("kind='none' aligns nothing: it takes no parameters or rotation_axis")
        return None
    if parameters is not None and parameter_set(parameters, None, _ALIGNED, where) != mapped[0]:
        raise ValueError(f"kind={kind!r} is parameters={mapped[0]!r}, not {parameters!r}: give parameters only")
    if rotation_axis is not None and (mapped[1] is None or not np.allclose(axis, mapped[1], rtol=0.0, atol=1e-12)):
        raise ValueError(f"kind={kind!r} is rotation_axis={mapped[1]}, not {rotation_axis!r}: give rotation_axis only")
    return mapped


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


def estimator_argument(method, estimator, where, stacklevel=4):
    """The estimator of ``method=`` (the package's name for it, as in fit_similarity) or of
    ``estimator=`` (this module's older name: a DeprecationWarning); both given must agree."""
    if estimator is not None:
        deprecated(f"{where}(estimator=...)", "method=", stacklevel)
    if method is not None and estimator is not None and method != estimator:
        raise ValueError(f"method={method!r} and estimator={estimator!r} name the same choice: give one of them")
    chosen = method if method is not None else estimator if estimator is not None else "isotropic"
    if chosen not in ESTIMATORS:
        raise ValueError(f"method must be one of {ESTIMATORS}, got {chosen!r}")
    return chosen


def align(ref: Trajectory, est: Trajectory, *, parameters=None, rotation_axis=None, method=None, n_align=None,
          max_iter=100, use_orientations=False, orientation_std=None, kind=None, scale=None,
          estimator=None) -> SimilarityFit | None:
    """The similarity T with ref ≈ T(est) = s·R·est + t, from associated trajectories (pose k of
    `ref` with pose k of `est`: see :func:`associate` and ``Association.apply``).

    parameters : "similarity" (R, t, s; default) or "rigid" (s = 1), as in
        :func:`sim3fit.fit_similarity`.
    rotation_axis : (3,) optional: R turns about this axis only, as in fit_similarity ((0, 0, 1):
        yaw about gravity, rpg's "posyaw").
    method : "isotropic" — least squares on the positions (Umeyama, identical to evo's ``align``;
        about a rotation axis the closed form of :func:`posyaw_closed_form`); "ml" — the
        maximum-likelihood alignment with the position covariances of both trajectories (a
        trajectory without them counts as exact; neither: the identity for both), by
        :func:`sim3fit.fit_similarity` started from the isotropic solution.
        "robust" — :func:`align_robust`'s ML fit on the inlier poses (about a rotation axis: on
        the free robust fit's inliers, re-tested).
    n_align : align on the first n pose pairs only (evo's ``--n_to_align``; default all).
    use_orientations, orientation_std : with True, the poses' orientations enter the fit too, each
        pair's rotation residual log(R_ref·(R·R_est)ᵀ) weighted by 1/orientation_std² [rad, in
        the positions' scale], or (orientation_std None) by the inverse of the trajectories'
        orientation covariances (R·Σ_est·Rᵀ + Σ_ref), beside the positions (method "isotropic": unit position weights;
        "ml": the files' position covariances), so that the roll about a nearly straight
        trajectory is determined (docs/trajectory.md, "Orientations in the alignment"); not with
        a rotation axis or method "robust".
    kind, scale : deprecated: rpg/evo's names ("sim3", "se3", "posyaw" with ``scale``, "none",
        which returns None), see :func:`kind_parameters`; estimator : deprecated, ``method``
        (docs/conventions.md, "Vocabulary").

    Returns a :class:`sim3fit.SimilarityFit`: R, t [the reference's unit], s, and their standard
    errors over (ω, t, s) (ω rad, left perturbation). For "isotropic" the covariance is that of
    least squares under independent isotropic noise of the reference positions (ε̂ from the
    residuals: ``covariance`` = ε̂²·H⁻¹, H the Gauss–Newton Hessian of ½Σ|e|² at the estimate).
    """
    _check_trajectory(ref, "ref")
    _check_trajectory(est, "est")
    alignment = alignment_argument(parameters, rotation_axis, kind, scale, "align")
    estimator = estimator_argument(method, estimator, "align")
    if len(ref) != len(est):
        raise ValueError(f"ref and est must be associated pose by pose (same length), got {len(ref)} and {len(est)} "
                         "poses; see associate()")
    if alignment is None:
        return None
    return _aligned(ref, est, *alignment, estimator, n_align, max_iter,
                    orientation_argument(use_orientations, orientation_std, ref, est, alignment[1], estimator))


def orientation_argument(use_orientations, orientation_std, ref, est, axis, estimator):
    """The orientation standard deviation of an alignment with orientations (None: positions only),
    its arguments checked."""
    if not isinstance(use_orientations, (bool, np.bool_)):
        raise ValueError(f"use_orientations must be True or False, got {use_orientations!r}")
    if not use_orientations:
        if orientation_std is not None:
            raise ValueError("orientation_std weighs the orientations: give it with use_orientations=True")
        return None
    if ref.orientations is None or est.orientations is None:
        which = ref.name if ref.orientations is None else est.name
        raise ValueError(f"{which} has no orientations: use_orientations=True aligns them too")
    if axis is not None:
        raise ValueError("use_orientations is for alignments with a free rotation (sim3, se3): about a fixed axis the "
                         "positions determine the yaw, and there is no roll to determine")
    if estimator == "robust":
        raise ValueError("use_orientations works with method 'isotropic' or 'ml', not 'robust'")
    given = ref.orientation_covariances is not None or est.orientation_covariances is not None
    if orientation_std is None:
        if given:
            return _FILE_COVARIANCES
        raise ValueError("use_orientations=True needs orientation_std, the orientation standard deviation of a pose "
                         "pair [rad, in the positions' scale], or orientation covariances in ref or est "
                         "(Trajectory.orientation_covariances; the oxx..ozz columns of the files)")
    if given:
        raise ValueError("the orientations' weight is given twice: orientation_std and the trajectories' orientation "
                         "covariances; give one of them")
    try:
        sigma = float(orientation_std)
    except (TypeError, ValueError):
        raise ValueError(f"orientation_std must be a number of radians, got {orientation_std!r}") from None
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"orientation_std must be a finite number of radians > 0, got {orientation_std!r}")
    return sigma


_FILE_COVARIANCES = "covariances"  # orientation_argument's answer: weigh by the trajectories' own


def _aligned(ref, est, parameters, axis, estimator, n_align, max_iter, orientation_std=None):
    """align() with its arguments checked (orientation_std: the orientations' weight, or None)."""
    n = _check_n_align(n_align, len(ref))
    if n < 3:
        raise ValueError(f"{n} associated pose pair(s): at least 3 are needed to align")
    if orientation_std is not None:
        from ._orientations import orientation_fit

        # "isotropic": least squares on the positions (unit weights on ref, est exact), as align's
        src_cov, dst_cov = (0.0, 1.0) if estimator == "isotropic" else _pose_covariances(ref, est, n)
        own = orientation_std is _FILE_COVARIANCES

        def ocov(traj):
            return None if not own or traj.orientation_covariances is None else traj.orientation_covariances[:n]

        try:
            return orientation_fit(est.positions[:n], ref.positions[:n], est.orientations[:n], ref.orientations[:n],
                                   src_cov, dst_cov, None if own else orientation_std, parameters, max_iter,
                                   ocov(est), ocov(ref))
        except GeometryError as exc:
            raise GeometryError(f"cannot align the first {n} poses of est to ref: {exc}") from None
    if estimator == "robust":
        return _robust(ref, est, parameters, n_align, None, 0, max_iter, axis).fit
    dst, src = ref.positions[:n], est.positions[:n]
    with_scale = parameters == "similarity"
    if axis is not None:
        R, t, s = _closed_form_about(src, dst, np.array(axis), with_scale)
    else:
        R, t, s = umeyama(src, dst, with_scale)
    if estimator == "isotropic":
        return _least_squares_fit(src, dst, R, t, s, parameters, axis)
    src_cov, dst_cov = _pose_covariances(ref, est, n)
    try:
        return _fit.fit_similarity(src, dst, src_cov, dst_cov, method="ml", parameters=parameters,
                                   init=Similarity(R, t, s), rotation_axis=axis, max_iter=max_iter)
    except GeometryError as exc:
        raise GeometryError(f"cannot align the first {n} poses of est to ref: {exc} (src: est, dst: ref)") from None


def _closed_form_about(src, dst, axis, with_scale):
    """posyaw_closed_form about any unit axis: in a frame Q whose z is the axis, then back."""
    if np.array_equal(axis, GRAVITY_AXIS):
        return posyaw_closed_form(src, dst, with_scale)
    w = np.cross(axis, [0.0, 0.0, 1.0])
    sin = float(np.linalg.norm(w))
    if sin == 0.0:  # −z: a half turn about x
        Q = np.diag([1.0, -1.0, -1.0])
    else:
        Q = Similarity.from_rotvec(w / sin * np.arctan2(sin, axis[2]), np.zeros(3)).R
    R, t, s = posyaw_closed_form(src @ Q.T, dst @ Q.T, with_scale)
    return Q.T @ R @ Q, Q.T @ t, s


def _pose_covariances(ref, est, n):
    """(src_cov, dst_cov) of the first n pairs: the trajectory without covariances is exact; without
    any, the identity for both (equal isotropic noise of unknown size)."""
    src_cov = None if est.covariances is None else est.covariances[:n]
    dst_cov = None if ref.covariances is None else ref.covariances[:n]
    if (src_cov is None) != (dst_cov is None):
        src_cov, dst_cov = (0.0 if src_cov is None else src_cov), (0.0 if dst_cov is None else dst_cov)
    return src_cov, dst_cov


def align_robust(ref: Trajectory, est: Trajectory, *, parameters=None, rotation_axis=None, n_align=None,
                 noise_level=None, seed=0, max_iter=100, kind=None):
    """The robust alignment ref ≈ s·R·est + t (parameters "similarity", the default, or "rigid"):
    :func:`sim3fit.fit_similarity_robust` on the first n pose pairs with the position covariances
    (as for method "ml"), so that poses where tracking failed are found in each pose's own metric
    and left out. noise_level: ε, the scale of the covariances, when it is known (1: they are
    absolute); None: estimated robustly. rotation_axis: R about this axis only (rpg's posyaw with
    (0, 0, 1)): the inliers of the robust fit with a free rotation, then the ML fit about the axis
    on them, re-tested with the same threshold until the set stands (docs/trajectory.md). kind:
    deprecated ("sim3" / "se3" / "posyaw"). Returns the :class:`sim3fit.RobustFit` (``.fit`` the
    ML fit on the inliers, ``.inliers`` the kept pairs, deterministic for `seed`)."""
    _check_trajectory(ref, "ref")
    _check_trajectory(est, "est")
    alignment = alignment_argument(parameters, rotation_axis, kind, None, "align_robust")
    if alignment is None:
        raise ValueError(f"the robust alignment aligns: kind {kind!r} aligns nothing")
    if len(ref) != len(est):
        raise ValueError(f"ref and est must be associated pose by pose (same length), got {len(ref)} and {len(est)} "
                         "poses; see associate()")
    return _robust(ref, est, alignment[0], n_align, noise_level, seed, max_iter, alignment[1])


def _robust(ref, est, parameters, n_align, noise_level, seed, max_iter, axis=None):
    """align_robust() with its arguments checked."""
    from ..robust import fit_similarity_robust

    n = _check_n_align(n_align, len(ref))
    if n < 4:
        raise ValueError(f"{n} associated pose pair(s): the robust alignment needs at least 4")
    src_cov, dst_cov = _pose_covariances(ref, est, n)
    src, dst = est.positions[:n], ref.positions[:n]
    try:
        return fit_similarity_robust(src, dst, src_cov, dst_cov, noise_level=noise_level, seed=seed,
                                     parameters=parameters, max_iter=max_iter, rotation_axis=axis)
    except GeometryError as exc:
        raise GeometryError(f"cannot align the first {n} poses of est to ref: {exc} (src: est, dst: ref)") from None


def _least_squares_fit(src, dst, R, t, s, parameters, axis):
    """The SimilarityFit of a least-squares estimate: J = ½Σ|e|², its Gauss–Newton H⁻¹ (the KCR
    machinery at the estimate, unit weights on ref, est exact) and ε̂² = 2J/dof."""
    n = src.shape[0]
    T = Similarity(R, t, s)
    e = dst - T.apply(src)
    J = 0.5 * float(np.sum(e * e))
    try:
        H_inv = _fit.kcr_bound(src, 0.0, 1.0, T, parameters=parameters, rotation_axis=axis)
    except GeometryError as exc:
        raise GeometryError(f"cannot align the first {n} poses of est to ref: {exc} (src_true: est's "
                            "positions)") from None
    npar = 7 if parameters == "similarity" else 6
    dof = 3 * n - (npar - 2 if axis is not None else npar)
    eps2 = 2.0 * J / dof if dof > 0 else np.inf
    message = ("closed form (Umeyama 1991)" if axis is None else "closed form (yaw Procrustes)"
               if kind_name(parameters, axis) == "posyaw" else "closed form (Procrustes about rotation_axis)")
    fit = SimilarityFit(R=T.R, t=T.t, s=T.s, cost=J, dof=dof, covariance=eps2 * H_inv, covariance_apriori=H_inv,
                        iterations=0, converged=True, message=message, method="isotropic", n_points=n,
                        parameters=parameters)
    if axis is not None:
        object.__setattr__(fit, "rotation_axis", read_only(np.array(axis)))
    return fit
