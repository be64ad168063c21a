"""The KITTI odometry benchmark's metric of associated trajectories (Geiger, Lenz, Urtasun, CVPR
2012; its devkit's evaluate_odometry.cpp defines it), in float64 (docs/trajectory.md, "The KITTI
metric").

Segments start at every `step`-th pose i (10) and have the nominal lengths 100, 200, …, 800 m; a
segment of length L ends at the first pose j whose path length from the start, measured on the
reference, exceeds L (segments that would run past the end are left out). For each, with the
relative motions Q = T_ref,i⁻¹·T_ref,j and P = T_est,i⁻¹·T_est,j, the error is the devkit's
E = P⁻¹·Q (its inverse Q⁻¹·P has the same translation length and angle); the segment's errors are
|trans(E)|/L and angle(rot(E))/L. The metric is their mean over all segments: translation in
percent, rotation in degrees per metre; also per nominal length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._arrays import read_only
from ._trajectory import Trajectory, _check_pose_pairs, _path_length

__all__ = ["KittiError", "kitti_error", "KITTI_LENGTHS", "KITTI_STEP"]

#: The devkit's nominal segment lengths [m] and the step between the segments' first poses.
KITTI_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
KITTI_STEP = 10


@dataclass(frozen=True, eq=False)
class KittiError:
    """The KITTI odometry metric of a pair of trajectories (module docs).

    first, last : (M,) int, the first and last pose of each segment; length : (M,) its nominal
        length [the positions' unit, metres].
    translation : (M,) |trans(E)| / length per segment [fraction: 0.01 is 1 %].
    rotation : (M,) the angle of rot(E) / length per segment [deg per metre].
    translation_percent, rotation_deg_per_m : the means over all segments (the benchmark's two
        numbers).
    per_length : {length: {"translation_percent", "rotation_deg_per_m", "segments"}} for every
        nominal length with a segment.
    lengths, step : how the segments were chosen.
    stds : {"translation_percent", "rotation_deg_per_m"} standard deviations that the alignment's
        covariance implies (``kitti_error(alignment=...)``; through the scale only), or None.
    """

    first: np.ndarray
    last: np.ndarray
    length: np.ndarray
    translation: np.ndarray
    rotation: np.ndarray
    translation_percent: float
    rotation_deg_per_m: float
    per_length: dict
    lengths: tuple
    step: int
    stds: dict | None = None

    def to_dict(self):
        """JSON-ready: the two means, the per-length means (keys are the lengths, as text) and the
        number of segments."""
        out = {"translation_percent": self.translation_percent, "rotation_deg_per_m": self.rotation_deg_per_m}
        if self.stds is not None:
            out.update({f"{k}_std": v for k, v in self.stds.items()})
        out.update({"per_length": {f"{k:g}": dict(v) for k, v in self.per_length.items()},
                    "segments": int(self.first.size), "lengths": list(self.lengths), "step": self.step})
        return out


def kitti_error(ref: Trajectory, est: Trajectory, *, lengths=KITTI_LENGTHS, step=KITTI_STEP,
                alignment=None) -> KittiError:
    """The KITTI odometry metric of associated trajectories (pose k with pose k), as they are:
    segments on the reference's path (module docs). Both need orientations. Raises ValueError
    when the reference's path is shorter than the shortest length (no segment). `alignment`: the
    :class:`sim3fit.SimilarityFit` that aligned `est`: the two means then carry the standard
    deviations its covariance implies (``stds``)."""
    out = _kitti_error(ref, est, lengths, step)
    if alignment is None:
        return out
    import dataclasses

    from ._uncertainty import statistic_stds

    def values(aligned):
        k = _kitti_error(ref, aligned, lengths, step)
        return {"kitti": {"translation_percent": k.translation_percent, "rotation_deg_per_m": k.rotation_deg_per_m}}

    stds = statistic_stds(alignment, est, values)
    return out if stds is None else dataclasses.replace(out, stds=stds["kitti"])


def _kitti_error(ref, est, lengths, step):
    """kitti_error() without the error bars (the segments depend on the reference only)."""
    _check_pose_pairs(ref, est, "the KITTI metric")
    try:
        lengths = tuple(float(x) for x in np.atleast_1d(np.asarray(lengths, dtype=float)))
    except (TypeError, ValueError):
        raise ValueError(f"lengths must be numbers, got {lengths!r}") from None
    if not lengths or not all(np.isfinite(x) and x > 0 for x in lengths):
        raise ValueError(f"lengths must be finite numbers > 0, got {lengths!r}")
    if len(set(lengths)) != len(lengths):
        raise ValueError(f"lengths must be distinct (a repeated length would count its segments twice), got "
                         f"{lengths!r}")
    if isinstance(step, (bool, np.bool_)) or not isinstance(step, (int, np.integer)) or step < 1:
        raise ValueError(f"step must be a whole number >= 1, got {step!r}")
    dist = _path_length(ref.positions)
    starts = np.arange(0, len(ref), int(step))
    first, last, length = [], [], []
    for L in lengths:
        # the first pose whose path from the start exceeds L (strictly, as the devkit's test)
        j = np.searchsorted(dist, dist[starts] + L, side="right")
        keep = j < len(ref)
        first.append(starts[keep])
        last.append(j[keep])
        length.append(np.full(int(keep.sum()), L))
    # segment order: by first pose, then by length (the devkit's loop order)
    first, last, length = (np.concatenate(a) for a in (first, last, length))
    if first.size == 0:
        raise ValueError(f"no KITTI segment: the reference's path is {dist[-1]:.6g} m long, shorter than the "
                         f"shortest segment length {min(lengths):g} m")
    position = {L: k for k, L in enumerate(lengths)}  # the devkit's loop: by first pose, then as the lengths come
    order = np.lexsort((np.array([position[L] for L in length.tolist()]), first))
    first, last, length = first[order], last[order], length[order]
    # E = P⁻¹·Q: rot(E) = P_Rᵀ·Q_R, trans(E) = P_Rᵀ·(Q_t − P_t)
    Rr, Re = ref.orientations, est.orientations
    Q_R, P_R = Rr[first].inv() * Rr[last], Re[first].inv() * Re[last]
    Q_t = Rr[first].inv().apply(ref.positions[last] - ref.positions[first])
    P_t = Re[first].inv().apply(est.positions[last] - est.positions[first])
    E_t = P_R.inv().apply(Q_t - P_t)
    translation = np.sqrt(np.sum(E_t * E_t, axis=1)) / length
    rotation = np.degrees((P_R.inv() * Q_R).magnitude()) / length
    per_length = {}
    for L in lengths:
        at = length == L
        if at.any():
            per_length[L] = {"translation_percent": 100.0 * float(np.mean(translation[at])),
                             "rotation_deg_per_m": float(np.mean(rotation[at])), "segments": int(at.sum())}
    return KittiError(first=read_only(first, None), last=read_only(last, None), length=read_only(length),
                      translation=read_only(translation), rotation=read_only(rotation),
                      translation_percent=100.0 * float(np.mean(translation)),
                      rotation_deg_per_m=float(np.mean(rotation)), per_length=per_length, lengths=lengths,
                      step=int(step))
