"""The absolute trajectory error after alignment, and the whole evaluation (associate, align, ATE)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..results import SimilarityFit, no_p_value_note
from .._arrays import read_only
from ..transform import Similarity
from ._align import align, align_robust, estimator_argument
from ._associate import Association, associate
from ._trajectory import Trajectory, _check_trajectory

__all__ = ["ErrorStatistics", "ATE", "ate", "TrajectoryEvaluation", "evaluate"]


@dataclass(frozen=True, eq=False)
class ErrorStatistics:
    """rmse, mean, median, std (population: 1/N), min, max and sse (Σ error²) of per-pose errors."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float

    @classmethod
    def of(cls, errors):
        e = np.asarray(errors, dtype=float)
        if e.size == 0:
            raise ValueError("no pose pairs: the errors of an empty trajectory have no statistics")
        return cls(rmse=float(np.sqrt(np.mean(e * e))), mean=float(np.mean(e)), median=float(np.median(e)),
                   std=float(np.std(e)), min=float(np.min(e)), max=float(np.max(e)), sse=float(np.sum(e * e)))

    def to_dict(self):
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
    kind, estimator, n_align : the alignment asked for (n_align: the pairs it used).
    alignment : the :class:`sim3fit.SimilarityFit` of ref ≈ s·R·est + t with its standard errors,
        or None for kind "none".
    transform : the :class:`sim3fit.Similarity` applied to est (the identity for "none").
    ref, est_aligned : the associated reference poses and the aligned estimated ones.
    ate : the :class:`ATE` over all pairs.
    robust : for estimator "robust", the :class:`sim3fit.RobustFit` (``.inliers``: the pairs the
        alignment kept; the ATE is still over all pairs), else None.
    """

    association: Association
    kind: str
    estimator: str
    n_align: int
    alignment: SimilarityFit | None
    transform: Similarity
    ref: Trajectory
    est_aligned: Trajectory
    ate: ATE
    robust: object = None

    @property
    def covariances_used(self) -> bool:
        """True when the alignment weighed the poses by the files' position covariances (estimator
        "ml" or "robust" with covariances in ref or est): only then is its χ² p-value meaningful."""
        return self.estimator in ("ml", "robust") and (self.ref.covariances is not None
                                                       or self.est_aligned.covariances is not None)

    def to_dict(self):
        a = self.association
        out = {"pairs": len(a), "ref_poses": a.n_ref, "est_poses": a.n_est, "max_diff": a.max_diff,
               "offset": a.offset, "align": self.kind, "estimator": self.estimator, "n_align": self.n_align,
               "transform": {"R": self.transform.R.tolist(), "t": self.transform.t.tolist(), "s": self.transform.s},
               "alignment": None if self.alignment is None else self.alignment.to_dict(),
               "ate": self.ate.to_dict(), "notes": []}
        if self.alignment is not None and not self.covariances_used:  # the rule of `sim3fit fit --json`
            out["alignment"]["p_value"] = None
            out["notes"].append(no_p_value_note(
                "the alignment used no position covariances (least squares on the positions: equal isotropic "
                "noise of unknown size)" if self.estimator == "isotropic" else
                "neither trajectory has position covariances: every pose was given the identity (equal isotropic "
                "noise)"))
        if self.robust is not None:
            out["robust"] = {"inliers": int(self.robust.n_inliers), "outlier_pairs": np.flatnonzero(
                ~self.robust.inliers).tolist(), "noise_level": self.robust.noise_level, "trials": self.robust.trials,
                "stop_reason": self.robust.stop_reason}
        return out


def evaluate(ref: Trajectory, est: Trajectory, *, kind="sim3", method=None, n_align=None, scale=False,
             max_diff=0.01, offset=0.0, seed=0, estimator=None) -> TrajectoryEvaluation:
    """Associate (:func:`associate`: max_diff, offset in seconds), align est to ref (:func:`align`:
    kind, method — or its older name estimator —, n_align, scale; seed for method "robust") and
    measure the ATE (:func:`ate`) —
    what ``evo_ape`` does with
    ``--align`` / ``--correct_scale`` / ``--n_to_align`` / ``--t_max_diff`` / ``--t_offset``."""
    estimator = estimator_argument(method, estimator)
    assoc = associate(ref, est, max_diff=max_diff, offset=offset)
    if len(assoc) == 0:
        raise ValueError(f"no poses of {ref.name} and {est.name} are within max_diff = {max_diff} s of each other "
                         f"(offset {offset} s; ref {_span(ref)}, est {_span(est)})")
    r, e = assoc.apply(ref, est)
    robust = None
    if estimator == "robust" and kind != "none":
        robust = align_robust(r, e, kind=kind, n_align=n_align, seed=seed)
        fit, used = robust.fit, robust.n_points
    else:
        fit = align(r, e, kind=kind, method=estimator, n_align=n_align, scale=scale)
        used = 0 if fit is None else fit.n_points
    T = Similarity(np.eye(3), np.zeros(3), 1.0) if fit is None else fit.transform
    aligned = e.transformed(T)
    return TrajectoryEvaluation(assoc, kind, estimator, used, fit, T, r, aligned, ate(r, aligned), robust)


def _span(traj):
    t = traj.timestamps
    if t is None or not len(t):
        return f"{len(traj)} poses"
    return f"{t[0]:.9g}..{t[-1]:.9g} s"
