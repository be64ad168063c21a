"""The absolute trajectory error after alignment, and the whole evaluation (associate, align, ATE)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..results import SimilarityFit, no_p_value_note
from .._arrays import read_only
from ..transform import Similarity
from ._align import _aligned, _robust, alignment_argument, estimator_argument, kind_name, orientation_argument
from ._associate import Association, associate
from ._time_offset import DEFAULT_SEARCH, estimate_time_offset as _estimate_time_offset
from ._trajectory import Trajectory, _check_trajectory
from ._uncertainty import ate_stds, nees_test

__all__ = ["ErrorStatistics", "ATE", "ate", "TrajectoryEvaluation", "evaluate"]


@dataclass(frozen=True, eq=False)
class ErrorStatistics:
    """rmse, mean, median, std (population: 1/N), min, max and sse (Σ error²) of per-pose errors.

    stds : {name: standard deviation} of each statistic that the alignment's covariance implies
        (first order; docs/trajectory.md, "Error bars"), or None (no alignment, or not asked
        for); ``to_dict`` gives them as "rmse_std" and so on beside each statistic.
    """

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float
    stds: dict | None = None

    @classmethod
    def of(cls, errors):
        e = np.asarray(errors, dtype=float)
        if e.size == 0:
            raise ValueError("no pose pairs: the errors of an empty trajectory have no statistics")
        return cls(rmse=float(np.sqrt(np.mean(e * e))), mean=float(np.mean(e)), median=float(np.median(e)),
                   std=float(np.std(e)), min=float(np.min(e)), max=float(np.max(e)), sse=float(np.sum(e * e)))

    def to_dict(self):
        out = {}
        for k in ("rmse", "mean", "median", "std", "min", "max", "sse"):
            out[k] = getattr(self, k)
            if self.stds is not None:
                out[f"{k}_std"] = self.stds[k]
        return out

    def with_stds(self, stds):
        """The same statistics with their standard deviations (`stds`: {name: value} or None)."""
        import dataclasses

        return dataclasses.replace(self, stds=None if stds is None else dict(stds))

    def values(self):
        """{name: value} of the seven statistics (without their standard deviations)."""
        return {k: getattr(self, k) for k in ("rmse", "mean", "median", "std", "min", "max", "sse")}


@dataclass(frozen=True, eq=False)
class ATE:
    """The absolute trajectory error of pose pairs.

    translation : (M,) |p_ref − p_est| per pair [the positions' unit], read-only.
    translation_stats : its :class:`ErrorStatistics` (evo's APE of the translation part).
    rotation : (M,) the angle of R_refᵀ·R_est per pair [degrees] (evo's APE of rotation_angle_deg),
        or None when either trajectory has no orientations; rotation_stats likewise.
    """

    translation: np.ndarray
    translation_stats: ErrorStatistics
    rotation: np.ndarray | None = None
    rotation_stats: ErrorStatistics | None = None

    def to_dict(self):
        return {"translation": self.translation_stats.to_dict(), "translation_unit": "m",
                "rotation": None if self.rotation_stats is None else self.rotation_stats.to_dict(),
                "rotation_unit": "deg"}


def ate(ref: Trajectory, est: Trajectory) -> ATE:
    """The ATE of associated trajectories (pose k with pose k), as they are (align `est` first)."""
    _check_trajectory(ref, "ref")
    _check_trajectory(est, "est")
    if len(ref) != len(est):
        raise ValueError(f"ref and est must be associated pose by pose (same length), got {len(ref)} and {len(est)}")
    d = est.positions - ref.positions
    trans = read_only(np.sqrt(np.sum(d * d, axis=1)))
    rot = rot_stats = None
    if ref.orientations is not None and est.orientations is not None and len(ref):
        rot = read_only(np.degrees((ref.orientations.inv() * est.orientations).magnitude()))
        rot_stats = ErrorStatistics.of(rot)
    return ATE(trans, ErrorStatistics.of(trans), rot, rot_stats)


@dataclass(frozen=True, eq=False)
class TrajectoryEvaluation:
    """What :func:`evaluate` found.

    association : the pose pairs (:class:`Association`).
    parameters, rotation_axis, method, n_align : the alignment asked for (parameters None: no
        alignment; n_align: the pairs it used). ``kind`` (rpg/evo's name: "sim3", "se3",
        "posyaw", "none"; None for another axis) and ``estimator`` (= method) are derived.
    alignment : the :class:`sim3fit.SimilarityFit` of ref ≈ s·R·est + t with its standard errors,
        or None without alignment.
    transform : the :class:`sim3fit.Similarity` applied to est (the identity without alignment).
    ref, est_aligned : the associated reference poses and the aligned estimated ones.
    ate : the :class:`ATE` over all pairs.
    robust : for method "robust", the :class:`sim3fit.RobustFit` (``.inliers``: the pairs the
        alignment kept; the ATE is still over all pairs), else None.
    time_offset : with ``estimate_time_offset=True``, the :class:`TimeOffset` estimated jointly
        with the alignment (the association is then the reference interpolated at its value).
    nees : where the estimate has position covariances, the NEES test of them after alignment
        ({"mean", "sum", "dof", "p_value", "poses"}; docs/trajectory.md, "Error bars"), else None.
    """

    association: Association
    parameters: str | None
    rotation_axis: tuple | None
    method: str
    n_align: int
    alignment: SimilarityFit | None
    transform: Similarity
    ref: Trajectory
    est_aligned: Trajectory
    ate: ATE
    robust: object = None
    time_offset: object = None
    nees: dict | None = None

    @property
    def kind(self):
        """rpg_trajectory_evaluation's / evo's name of the alignment (``sim3fit traj --align``)."""
        return kind_name(self.parameters, self.rotation_axis)

    @property
    def estimator(self) -> str:
        """The older name of ``method``."""
        return self.method

    @property
    def covariances_used(self) -> bool:
        """True when the alignment weighed the poses by the files' position covariances (method
        "ml" or "robust" with covariances in ref or est): only then is its χ² p-value meaningful."""
        return self.method in ("ml", "robust") and (self.ref.covariances is not None
                                                       or self.est_aligned.covariances is not None)

    def to_dict(self):
        a = self.association
        out = {"pairs": len(a), "ref_poses": a.n_ref, "est_poses": a.n_est, "max_diff": a.max_diff,
               "offset": a.offset, "align": self.kind, "estimator": self.method, "n_align": self.n_align,
               "parameters": self.parameters, "method": self.method,
               "association": {"method": a.method, "n_outside": a.n_outside, "n_in_gaps": a.n_in_gaps,
                               "max_gap": a.max_gap},
               "rotation_axis": None if self.rotation_axis is None else list(self.rotation_axis),
               "transform": {"R": self.transform.R.tolist(), "t": self.transform.t.tolist(), "s": self.transform.s},
               "alignment": None if self.alignment is None else self.alignment.to_dict(),
               "ate": self.ate.to_dict(), "notes": []}
        if self.alignment is not None and not self.covariances_used:  # the rule of `sim3fit fit --json`
            out["alignment"]["p_value"] = None
            out["notes"].append(no_p_value_note(
                "the alignment used no position covariances (least squares on the positions: equal isotropic "
                "noise of unknown size)" if self.method == "isotropic" else
                "neither trajectory has position covariances: every pose was given the identity (equal isotropic "
                "noise)"))
        if self.time_offset is not None:
            out["time_offset"] = self.time_offset.to_dict()
        if self.nees is not None:
            out["nees"] = dict(self.nees)
        if self.robust is not None:
            out["robust"] = {"inliers": int(self.robust.n_inliers), "outlier_pairs": np.flatnonzero(
                ~self.robust.inliers).tolist(), "noise_level": self.robust.noise_level, "trials": self.robust.trials,
                "stop_reason": self.robust.stop_reason}
        return out


def evaluate(ref: Trajectory, est: Trajectory, *, parameters=None, rotation_axis=None, align=True, method=None,
             n_align=None, max_diff=0.01, offset=0.0, seed=0, association="nearest", max_gap=None,
             estimate_time_offset=False, time_offset_search=DEFAULT_SEARCH, error_bars=True,
             use_orientations=False, orientation_std=None, kind=None, scale=None,
             estimator=None) -> TrajectoryEvaluation:
    """Associate (:func:`associate`: max_diff, offset in seconds; association "nearest" or
    "interpolate", the latter's max_gap; ``estimate_time_offset=True``: the offset estimated
    jointly with the alignment by :func:`estimate_time_offset`, within offset +
    time_offset_search, and the reference interpolated at it; ``error_bars``: the ATE statistics'
    standard deviations from the alignment's covariance, and the NEES test where est has
    covariances; use_orientations, orientation_std: the orientations in the alignment too, as in
    :func:`align`), align est to ref (:func:`align`:
    parameters, rotation_axis, method, n_align; seed for method "robust"; ``align=False``: no
    alignment, the ATE of the trajectories as they are) and measure the ATE (:func:`ate`) —
    what ``evo_ape`` does with
    ``--align`` / ``--correct_scale`` / ``--n_to_align`` / ``--t_max_diff`` / ``--t_offset``.
    kind, scale and estimator are deprecated spellings, as in :func:`align` (kind "none" is
    ``align=False``)."""
    alignment = alignment_argument(parameters, rotation_axis, kind, scale, "evaluate")
    estimator = estimator_argument(method, estimator, "evaluate")
    if not isinstance(align, bool):
        raise ValueError(f"align must be True or False, got {align!r}")
    if not align and (parameters is not None or rotation_axis is not None or kind not in (None, "none")):
        raise ValueError("align=False aligns nothing: it takes no parameters, rotation_axis or kind")
    if not align:
        alignment = None
    if orientation_std is not None and not use_orientations:
        raise ValueError("orientation_std weighs the orientations: give it with use_orientations=True")
    if use_orientations and (alignment is None or estimator == "robust"):
        raise ValueError("use_orientations=True aligns the orientations too: it needs align=True and method "
                         "'isotropic' or 'ml'")
    if use_orientations and estimate_time_offset:
        raise ValueError("use_orientations=True and estimate_time_offset=True do not go together yet: the offset is "
                         "estimated from the positions")
    time_offset = None
    if not isinstance(estimate_time_offset, bool):
        raise ValueError(f"estimate_time_offset must be True or False, got {estimate_time_offset!r}")
    if estimate_time_offset:
        if alignment is None:
            raise ValueError("estimate_time_offset=True estimates the offset jointly with the alignment: it needs "
                             "align=True")
        if association != "interpolate":
            raise ValueError("estimate_time_offset=True interpolates the reference at the estimate's times plus the "
                             "offset: give association='interpolate'")
        time_offset = _estimate_time_offset(ref, est, parameters=alignment[0], rotation_axis=alignment[1],
                                            method=estimator, offset=offset, search=time_offset_search,
                                            max_gap=max_gap, n_align=n_align)
        offset = time_offset.value
    assoc = associate(ref, est, max_diff=max_diff, offset=offset, method=association, max_gap=max_gap)
    if len(assoc) == 0 and association == "interpolate":
        raise ValueError(f"no pose of {est.name} is within the time span of {ref.name}"
                         + (f" and its gaps of at most {max_gap:g} s" if max_gap is not None else "")
                         + f" (offset {offset} s; ref {_span(ref)}, est {_span(est)}): nothing to interpolate")
    if len(assoc) == 0:
        raise ValueError(f"no poses of {ref.name} and {est.name} are within {max_diff:g} s of each other "
                         f"(offset {offset} s; ref {_span(ref)}, est {_span(est)})")
    r, e = assoc.apply(ref, est)
    robust = fit = None
    if alignment is not None and estimator == "robust":
        robust = _robust(r, e, alignment[0], n_align, None, seed, 100, alignment[1])
        fit, used = robust.fit, robust.n_points
    elif alignment is not None:
        fit = _aligned(r, e, *alignment, estimator, n_align, 100,
                       orientation_argument(use_orientations, orientation_std, r, e, alignment[1], estimator))
        used = fit.n_points
    else:
        used = 0
    T = Similarity(np.eye(3), np.zeros(3), 1.0) if fit is None else fit.transform
    aligned = e.transformed(T)
    p, axis = alignment if alignment is not None else (None, None)
    result = ate(r, aligned)
    nees = None
    if error_bars and fit is not None:
        result = _with_error_bars(result, ate_stds(fit, r, aligned, lambda e: ErrorStatistics.of(e).values()))
    if error_bars and aligned.covariances is not None:
        estimated = 0 if fit is None else ((7 if fit.parameters == "similarity" else 6)
                                           - (2 if fit.rotation_axis is not None else 0))
        nees = nees_test(r, aligned, estimated)
    return TrajectoryEvaluation(assoc, p, axis, estimator, used, fit, T, r, aligned, result, robust,
                                time_offset, nees)


def _with_error_bars(result, stds):
    """The ATE with its statistics' standard deviations (stds: statistic_stds's, or None)."""
    if stds is None:
        return result
    rot = result.rotation_stats
    return ATE(result.translation, result.translation_stats.with_stds(stds["translation"]), result.rotation,
               None if rot is None else rot.with_stds(stds.get("rotation")))


def _span(traj):
    t = traj.timestamps
    if t is None or not len(t):
        return f"{len(traj)} poses"
    return f"{t[0]:.9g}..{t[-1]:.9g} s"
