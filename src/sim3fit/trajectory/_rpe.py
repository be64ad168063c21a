"""The relative pose error (RPE) of associated trajectories, with the pose pairs chosen as evo's
``evo_rpe`` chooses them (docs/trajectory.md, "Relative pose error").

For a pair (i, j) of poses, with T = [R | p] body to world, the relative motions are
Q = T_ref,i⁻¹·T_ref,j and P = T_est,i⁻¹·T_est,j, and the error is E = Q⁻¹·P (the TUM RGB-D
benchmark's definition): the translation error is |trans(E)| [the positions' unit] and the rotation
error the angle of rot(E) [degrees]. A similarity alignment changes E only through its scale, so
the RPE of a monocular estimate needs its scale fitted first (align with parameters="similarity").

The pairs (delta_unit): "f" every `delta`-th pose (i, i + delta), consecutively or, with
all_pairs, from every pose; "m" by travelled path: consecutively from the first pose, the next
pose once the path since the last one reaches delta, or with all_pairs from every pose the pose whose path from it
is closest to delta, kept when within rel_delta_tol·delta; "d"/"r" by rotation angle: consecutively,
once the rotation angles summed pose to pose reach delta, or with all_pairs every later pose whose
direct angle to it is within delta ± rel_delta_tol·delta. The poses the pairs are chosen on are
the estimate's (``pairs_from="est"``, evo's default) or the reference's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._arrays import read_only
from .._validate import OptionError
from ._ate import ErrorStatistics
from ._trajectory import Trajectory, _check_pose_pairs, _path_length, _path_steps

__all__ = ["RPE", "rpe", "DELTA_UNITS"]

#: delta_unit: frames, metres (the positions' unit) of travelled path, degrees, radians of rotation
DELTA_UNITS = ("f", "m", "d", "r")


@dataclass(frozen=True, eq=False)
class RPE:
    """The relative pose error of pose pairs (module docs).

    pairs : (M, 2) int, the index pairs (i, j) of the associated poses, read-only.
    translation : (M,) |trans(E)| per pair [the positions' unit]; translation_stats its statistics.
    rotation : (M,) the angle of rot(E) per pair [degrees]; rotation_stats its statistics.
    delta, delta_unit, all_pairs, rel_delta_tol, pairs_from : how the pairs were chosen.
    """

    pairs: np.ndarray
    translation: np.ndarray
    translation_stats: ErrorStatistics
    rotation: np.ndarray
    rotation_stats: ErrorStatistics
    delta: float
    delta_unit: str
    all_pairs: bool
    rel_delta_tol: float
    pairs_from: str

    def to_dict(self):
        """JSON-ready: {"translation": stats, "rotation": stats in degrees, "pairs": M, "delta", ...}."""
        return {"translation": self.translation_stats.to_dict(), "rotation": self.rotation_stats.to_dict(),
                "pairs": int(self.pairs.shape[0]), "delta": self.delta, "delta_unit": self.delta_unit,
                "all_pairs": self.all_pairs, "rel_delta_tol": self.rel_delta_tol, "pairs_from": self.pairs_from}


def _pairs_by_index(n, delta, all_pairs):
    if all_pairs:
        i = np.arange(max(n - delta, 0))
        return np.stack([i, i + delta], axis=1)
    ids = np.arange(0, n, delta)
    return np.stack([ids[:-1], ids[1:]], axis=1)


def _pairs_by_path(positions, delta, tol, all_pairs):
    if all_pairs:
        path = _path_length(positions)
        out = []
        for i in range(path.size - 1):
            ahead = path[i + 1:] - path[i]
            k = int(np.argmin(np.abs(ahead - delta)))  # the first of equally close ones
            if abs(ahead[k] - delta) <= tol:
                out.append((i, i + 1 + k))
        return np.array(out, dtype=np.int64).reshape(-1, 2)
    # consecutive: the first pose starts the first stretch; a pose ends one (and starts the next)
    # once the path walked since the last end reaches delta
    steps = _path_steps(positions)
    ids, walked = [0], 0.0
    for k in range(1, positions.shape[0]):
        walked += float(steps[k - 1])
        if walked >= delta:
            ids.append(k)
            walked = 0.0
    ids = np.asarray(ids, dtype=np.int64)
    return np.stack([ids[:-1], ids[1:]], axis=1)


def _pairs_by_angle(orientations, delta, tol, all_pairs):
    if all_pairs:
        out = []
        n = len(orientations)
        for i in range(n - 1):
            angles = (orientations[i].inv() * orientations[i + 1:]).magnitude()
            j = np.flatnonzero((delta - tol <= angles) & (angles <= delta + tol)) + i + 1
            out.extend((i, int(k)) for k in j)
        return np.array(out, dtype=np.int64).reshape(-1, 2)
    steps = (orientations[:-1].inv() * orientations[1:]).magnitude()
    out, summed, start = [], 0.0, 0
    for k, step in enumerate(steps.tolist()):
        summed += step
        if summed >= delta:
            out.append((start, k + 1))
            summed, start = 0.0, k + 1
    return np.array(out, dtype=np.int64).reshape(-1, 2)


def rpe(ref: Trajectory, est: Trajectory, *, delta=1, delta_unit="f", all_pairs=False, rel_delta_tol=0.1,
        pairs_from="est", alignment=None) -> RPE:
    """The RPE of associated trajectories (pose k with pose k), as they are (module docs): what
    ``evo_rpe`` computes for ``--pose_relation trans_part`` and ``angle_deg`` with ``--delta``,
    ``--delta_unit``, ``--all_pairs`` and its relative delta tolerance (0.1). Both trajectories
    need orientations. Raises ValueError when the delta gives no pair. `alignment`: the
    :class:`sim3fit.SimilarityFit` that aligned `est`: the statistics then carry the standard
    deviations its covariance implies (``stds``; through the scale only, for the RPE)."""
    out = _rpe(ref, est, delta, delta_unit, all_pairs, rel_delta_tol, pairs_from)
    if alignment is None:
        return out
    from ._uncertainty import statistic_stds

    def values(aligned):
        r = _rpe(ref, aligned, delta, delta_unit, all_pairs, rel_delta_tol, pairs_from, out.pairs)
        return {"translation": r.translation_stats.values(), "rotation": r.rotation_stats.values()}

    stds = statistic_stds(alignment, est, values)
    if stds is None:
        return out
    import dataclasses

    return dataclasses.replace(out, translation_stats=out.translation_stats.with_stds(stds["translation"]),
                               rotation_stats=out.rotation_stats.with_stds(stds["rotation"]))


def _chosen_pairs(ref, est, delta, delta_value, delta_unit, tol, all_pairs, pairs_from):
    """The pose pairs of a delta in its unit (module docs)."""
    if delta_unit == "f":
        if delta_value != int(delta_value) or delta_value < 1:
            raise ValueError(f"delta in frames must be a whole number >= 1, got {delta!r}")
        return _pairs_by_index(len(est), int(delta_value), bool(all_pairs))
    poses = est if pairs_from == "est" else ref
    if delta_unit == "m":
        return _pairs_by_path(poses.positions, delta_value, delta_value * tol, bool(all_pairs))
    if delta_value > (180.0 if delta_unit == "d" else np.pi):
        raise ValueError(f"delta must be an angle within [0, {'180' if delta_unit == 'd' else 'pi'}], got {delta!r}")
    radians = np.radians(delta_value) if delta_unit == "d" else delta_value
    return _pairs_by_angle(poses.orientations, radians, radians * tol, bool(all_pairs))


def _rpe(ref, est, delta, delta_unit, all_pairs, rel_delta_tol, pairs_from, pairs=None):
    """rpe() without the error bars; `pairs`: these pose pairs instead of choosing them (the
    perturbed estimates of the error bars keep the pairs of the estimate)."""
    _check_pose_pairs(ref, est, "the relative pose error")
    if delta_unit not in DELTA_UNITS:
        raise ValueError(f"delta_unit must be one of {DELTA_UNITS} (frames, metres, degrees, radians), got "
                         f"{delta_unit!r}")
    if not isinstance(all_pairs, (bool, np.bool_)):
        raise ValueError(f"all_pairs must be True or False, got {all_pairs!r}")
    if pairs_from not in ("est", "ref"):
        raise ValueError(f"pairs_from must be 'est' or 'ref', got {pairs_from!r}")
    try:
        delta_value = float(delta)
        tol = float(rel_delta_tol)
    except (TypeError, ValueError):
        raise ValueError(f"delta and rel_delta_tol must be numbers, got {delta!r} and {rel_delta_tol!r}") from None
    if not (np.isfinite(delta_value) and delta_value >= 0) or not (np.isfinite(tol) and tol >= 0):
        raise ValueError(f"delta and rel_delta_tol must be finite numbers >= 0, got {delta!r} and {rel_delta_tol!r}")
    if pairs is None:  # (the error bars' perturbed estimates keep the estimate's pairs)
        pairs = _chosen_pairs(ref, est, delta, delta_value, delta_unit, tol, all_pairs, pairs_from)
    if pairs.shape[0] == 0:
        text = f"delta = {delta_value:g} ({delta_unit}) gives no pose pair among {len(est)} poses: try a smaller delta"
        if all_pairs or delta_unit == "f":  # in frames, consecutive pairs exist whenever any pair does
            raise ValueError(text)
        raise OptionError(text + ", or {how}", "all_pairs")
    i, j = pairs[:, 0], pairs[:, 1]
    # Q = T_ref,i⁻¹·T_ref,j, P = T_est,i⁻¹·T_est,j, E = Q⁻¹·P: rot(E) = Q_Rᵀ·P_R and
    # trans(E) = Q_Rᵀ·(P_t − Q_t)
    Rr, Re = ref.orientations, est.orientations
    Q_R, P_R = Rr[i].inv() * Rr[j], Re[i].inv() * Re[j]
    Q_t = Rr[i].inv().apply(ref.positions[j] - ref.positions[i])
    P_t = Re[i].inv().apply(est.positions[j] - est.positions[i])
    E_t = Q_R.inv().apply(P_t - Q_t)
    translation = read_only(np.sqrt(np.sum(E_t * E_t, axis=1)))
    rotation = read_only(np.degrees((Q_R.inv() * P_R).magnitude()))
    return RPE(pairs=read_only(pairs, None), translation=translation, translation_stats=ErrorStatistics.of(translation),
               rotation=rotation, rotation_stats=ErrorStatistics.of(rotation), delta=delta_value,
               delta_unit=delta_unit, all_pairs=bool(all_pairs), rel_delta_tol=tol, pairs_from=pairs_from)
