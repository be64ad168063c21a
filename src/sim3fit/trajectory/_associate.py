"""Timestamp association: one-to-one and in time order, nearest first, within max_diff, after an
offset; or the reference interpolated at the estimate's timestamps (positions linearly,
orientations by slerp), never extrapolated."""

from __future__ import annotations

from dataclasses import dataclass

import bisect

import numpy as np

from .._arrays import read_only
from ._trajectory import Trajectory, _check_trajectory

__all__ = ["Association", "associate", "ASSOCIATIONS"]

#: associate(method=...): the nearest reference pose within max_diff, or the reference interpolated.
ASSOCIATIONS = ("nearest", "interpolate")


@dataclass(frozen=True, eq=False)
class Association:
    """Which reference pose goes with which estimated pose.

    ref_indices, est_indices : (M,) int arrays (read-only), the pairs in increasing ref index
        (method "interpolate": the reference pose before the estimate's time, and the estimate).
    time_differences : (M,) t_ref − (t_est + offset) of each pair [s] (zeros when matched by
        index or interpolated).
    max_diff, offset : the association's parameters [s] (None when matched by index).
    n_ref, n_est : the poses of each trajectory.
    method : "nearest" or "interpolate" (:data:`ASSOCIATIONS`).
    ref_fractions : method "interpolate": (M,) f in [0, 1], the estimate's time between
        reference poses i = ref_indices and i + 1, (1 − f)·t_i + f·t_{i+1}; else None.
    n_outside : estimated poses left out because their time (plus offset) is outside the
        reference's time span (interpolate only: it never extrapolates).
    n_in_gaps, max_gap : estimated poses left out because the reference poses around them are
        more than max_gap seconds apart (interpolate with a max_gap; else 0 and None).
    """

    ref_indices: np.ndarray
    est_indices: np.ndarray
    time_differences: np.ndarray
    max_diff: float | None
    offset: float | None
    n_ref: int
    n_est: int
    method: str = "nearest"
    ref_fractions: np.ndarray | None = None
    n_outside: int = 0
    n_in_gaps: int = 0
    max_gap: float | None = None

    def __len__(self):
        return self.ref_indices.shape[0]

    def apply(self, ref: Trajectory, est: Trajectory):
        """(ref, est) reduced to the associated poses, pair by pair."""
        _check_trajectory(ref, "ref")
        _check_trajectory(est, "est")
        if len(ref) != self.n_ref or len(est) != self.n_est:
            raise ValueError(f"the association is of trajectories of {self.n_ref} and {self.n_est} poses, got "
                             f"{len(ref)} and {len(est)}")
        if self.ref_fractions is None:
            return ref.subset(self.ref_indices), est.subset(self.est_indices)
        e = est.subset(self.est_indices)
        return _interpolated(ref, self.ref_indices, self.ref_fractions, e.timestamps + self.offset), e


def _check_seconds(value, name, minimum=None):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number of seconds, got {value!r}")
    v = float(value)
    if not np.isfinite(v) or (minimum is not None and v < minimum):
        raise ValueError(f"{name} must be finite{' and >= 0' if minimum is not None else ''}, got {value!r}")
    return v


def associate(ref: Trajectory, est: Trajectory, *, max_diff=0.01, offset=0.0, method="nearest",
              max_gap=None) -> Association:
    """Pair the poses of `ref` and `est` by time: one-to-one, in time order, nearest first; or,
    with ``method="interpolate"``, every estimated pose with the reference interpolated at its
    time (:func:`_interpolated_association`: max_diff does not apply, max_gap does).

    Every pair (i, j) with |t_ref[i] − (t_est[j] + offset)| ≤ max_diff is a candidate; candidates
    are taken in increasing time difference (ties: lower ref index, then lower est index) when
    both poses are still free and the pair keeps the time order of the pairs taken before it (no
    taken pair has an earlier ref pose and a later est pose, or the reverse). So the pairs are
    one-to-one and increasing in both clocks. Where evo's association (each pose of the shorter
    trajectory with its nearest pose of the other) is one-to-one, the pairs are evo's. max_diff
    and offset in seconds. Trajectories without timestamps (KITTI) are paired by index and must
    have the same length. docs/trajectory.md states the rule and compares it with evo's.
    """
    _check_trajectory(ref, "ref")
    _check_trajectory(est, "est")
    max_diff = _check_seconds(max_diff, "max_diff", 0.0)
    offset = _check_seconds(offset, "offset")
    if method not in ASSOCIATIONS:
        raise ValueError(f"method must be one of {ASSOCIATIONS}, got {method!r}")
    if max_gap is not None and method != "interpolate":
        raise ValueError("max_gap limits the interpolation: give it with method='interpolate'")
    if method == "interpolate":
        return _interpolated_association(ref, est, offset, max_gap)
    if ref.timestamps is None or est.timestamps is None:
        if len(ref) != len(est):
            which = ref.name if ref.timestamps is None else est.name
            raise ValueError(f"{which} has no timestamps, so poses are matched by index, but the trajectories "
                             f"have {len(ref)} and {len(est)} poses")
        idx = np.arange(len(ref))
        return Association(read_only(idx, np.intp), read_only(idx, np.intp), read_only(np.zeros(len(ref))), None, None,
                           len(ref), len(est))
    i, j, dt = _candidates(ref.timestamps, est.timestamps + offset, max_diff)
    keep = _greedy_matching(i, j, np.abs(dt), len(ref), len(est))
    i, j, dt = i[keep], j[keep], dt[keep]
    order = np.argsort(i, kind="stable")
    return Association(read_only(i[order], np.intp), read_only(j[order], np.intp), read_only(dt[order]), max_diff, offset,
                       len(ref), len(est))


def _candidates(t_ref, t_est, max_diff):
    """All (i, j, t_ref[i] − t_est[j]) within max_diff (both sorted increasing)."""
    lo = np.searchsorted(t_est, t_ref - max_diff, side="left")
    hi = np.searchsorted(t_est, t_ref + max_diff, side="right")
    # a window may miss or include a neighbour by rounding of t ± max_diff: widen, then filter exactly
    lo = np.maximum(lo - 1, 0)
    hi = np.minimum(hi + 1, t_est.shape[0])
    counts = np.maximum(hi - lo, 0)
    i = np.repeat(np.arange(t_ref.shape[0]), counts)
    starts = np.repeat(lo - np.concatenate(([0], np.cumsum(counts)[:-1])), counts)
    j = starts + np.arange(i.shape[0])
    dt = t_ref[i] - t_est[j]
    ok = np.abs(dt) <= max_diff
    return i[ok], j[ok], dt[ok]


def _greedy_matching(i, j, cost, n_ref, n_est):
    """Which candidates the nearest-first, one-to-one, order-keeping matching takes (the rule of
    :func:`associate`), in the order (cost, i, j).

    First without the order condition, vectorised: a candidate that comes first among the
    remaining ones of its ref pose and of its est pose is taken by the sequential rule too
    (everything before it involves other poses), so such mutual firsts are taken in rounds, and
    the candidates of their poses removed, until none remain. When those pairs do not cross, the
    order condition never refused anything and they are the answer (the usual case); otherwise the
    sequential rule runs with the order condition."""
    order = np.lexsort((j, i, cost))
    i, j = i[order], j[order]
    keep = _mutual_firsts(i, j, n_ref, n_est)
    ti, tj = i[keep], j[keep]
    by_ref = np.argsort(ti, kind="stable")
    if np.any(np.diff(tj[by_ref]) <= 0):
        keep = _ordered_sequential(i, j)
    out = np.zeros_like(keep)
    out[order] = keep
    return out


def _mutual_firsts(i, j, n_ref, n_est):
    """The greedy one-to-one matching of the candidates (i, j) in their given order, in rounds."""
    alive = np.arange(i.shape[0])
    taken = []
    ref_used = np.zeros(n_ref, dtype=bool)
    est_used = np.zeros(n_est, dtype=bool)
    while alive.size:
        ii, jj = i[alive], j[alive]
        first_i = np.zeros(alive.size, dtype=bool)
        first_i[np.unique(ii, return_index=True)[1]] = True
        first_j = np.zeros(alive.size, dtype=bool)
        first_j[np.unique(jj, return_index=True)[1]] = True
        take = alive[first_i & first_j]
        taken.append(take)
        ref_used[i[take]] = True
        est_used[j[take]] = True
        alive = alive[~(ref_used[ii] | est_used[jj])]
    keep = np.zeros(i.shape[0], dtype=bool)
    if taken:
        keep[np.concatenate(taken)] = True
    return keep


def _ordered_sequential(i, j):
    """The candidates (i, j), in their given order, taken one by one when both poses are free and
    the pair falls between the taken pairs in both clocks (sorted lists of the taken i and j)."""
    taken_i, taken_j = [], []
    keep = np.zeros(i.shape[0], dtype=bool)
    for k, (a, b) in enumerate(zip(i.tolist(), j.tolist())):
        p = bisect.bisect_left(taken_i, a)
        if p < len(taken_i) and taken_i[p] == a:
            continue  # ref pose taken
        # both lists are increasing together (the pairs are ordered), so b must go at position p too
        if (p > 0 and taken_j[p - 1] >= b) or (p < len(taken_j) and taken_j[p] <= b):
            continue  # est pose taken, or the pair would cross a taken one
        taken_i.insert(p, a)
        taken_j.insert(p, b)
        keep[k] = True
    return keep


def _interpolated_association(ref, est, offset, max_gap):
    """associate(method="interpolate"): each estimated pose j whose time τ = t_est[j] + offset
    lies within the reference's span [t_ref[0], t_ref[-1]] is paired with the reference at τ,
    between its poses i and i + 1 around τ (f = (τ − t_i)/(t_{i+1} − t_i); a pose exactly at a
    reference time takes that pose). Poses outside the span are left out and counted (never
    extrapolated), as are, with max_gap, those between reference poses more than max_gap apart."""
    if ref.timestamps is None or est.timestamps is None:
        which = ref.name if ref.timestamps is None else est.name
        raise ValueError(f"{which} has no timestamps: interpolation pairs poses by time (method 'nearest' "
                         "matches poses by index)")
    if max_gap is not None:
        max_gap = _check_seconds(max_gap, "max_gap", 0.0)
    if len(ref) == 0:
        raise ValueError(f"{ref.name} has no poses to interpolate")
    t_ref, tau = ref.timestamps, est.timestamps + offset
    n = t_ref.shape[0]
    inside = (tau >= t_ref[0]) & (tau <= t_ref[-1])
    i = np.clip(np.searchsorted(t_ref, tau, side="right") - 1, 0, max(n - 2, 0))
    if n == 1:  # one reference pose: only its own time is inside
        f = np.zeros(tau.shape)
    else:
        f = np.clip((tau - t_ref[i]) / (t_ref[i + 1] - t_ref[i]), 0.0, 1.0)
    keep = inside.copy()
    n_in_gaps = 0
    if max_gap is not None and n > 1:
        exact = inside & ((f == 0.0) | (f == 1.0))  # at a reference time: no interpolation
        gap = inside & ~exact & (t_ref[i + 1] - t_ref[i] > max_gap)
        n_in_gaps = int(gap.sum())
        keep &= ~gap
    j = np.flatnonzero(keep)
    return Association(read_only(i[j], np.intp), read_only(j, np.intp), read_only(np.zeros(j.size)), None, offset,
                       len(ref), len(est), method="interpolate", ref_fractions=read_only(f[j]),
                       n_outside=int((~inside).sum()), n_in_gaps=n_in_gaps, max_gap=max_gap)


def _interpolated(ref, i, f, times):
    """The reference at `times`, between its poses i and i + 1 at fractions f: positions
    (1 − f)·p_i + f·p_{i+1}; orientations R_i·exp(f·log(R_iᵀ·R_{i+1})) (slerp, the shorter way);
    covariances (1 − f)²·V_i + f²·V_{i+1} (the two poses' errors independent)."""
    j = np.minimum(i + 1, len(ref) - 1)
    p, g = ref.positions, f[:, None]
    positions = (1.0 - g) * p[i] + g * p[j]  # exactly p_i at f = 0 and p_{i+1} at f = 1
    rot = None
    if ref.orientations is not None:
        from scipy.spatial.transform import Rotation

        Ri = ref.orientations[i]
        rot = Ri * Rotation.from_rotvec(g * (Ri.inv() * ref.orientations[j]).as_rotvec())
    w = f[:, None, None]
    cov = ocov = None
    if ref.covariances is not None:
        cov = (1.0 - w) ** 2 * ref.covariances[i] + w ** 2 * ref.covariances[j]
    if ref.orientation_covariances is not None:  # to first order, as the positions'
        ocov = (1.0 - w) ** 2 * ref.orientation_covariances[i] + w ** 2 * ref.orientation_covariances[j]
    return Trajectory(positions=positions, timestamps=times, orientations=rot, covariances=cov, name=ref.name,
                      warnings=ref.warnings, orientation_covariances=ocov)
