"""The offset Δt between the estimate's clock and the reference's, estimated jointly with the
alignment (docs/trajectory.md, "Time offset").

The model: the reference at time t_est + Δt is s·R·p_est + t. For a given Δt the reference is
interpolated at the estimated poses' times plus Δt (associate(method="interpolate")) and the
alignment fitted (:func:`align`, by the method asked for: least squares or ML); its J is the
profile J(Δt) = min over (R, t, s) of J(R, t, s, Δt), whose minimiser is the joint estimate of
(Δt, R, t, s). Δt's variance is the inverse curvature of the profile, 1/J''(Δt̂) (a priori: the
covariances absolute), times ε̂² = 2J/dof with dof = 3M − (parameters + 1) for the a-posteriori
value; the curvature of a profile is the Schur complement of Δt's block in the joint
Gauss–Newton H, so this is the joint fit's marginal variance.

The estimated poses used are the same for every Δt tried: those whose times plus any Δt of the
search range, widened by the curvature's step, fall within the reference's time span (and, with
max_gap, outside its gaps), so that J(Δt) compares like with like. With n_align the alignment
of each Δt uses the first n of those poses, which may differ from the first n of the final
association (the poses near the reference's start that some offsets of the range would lose).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from ._align import _aligned, alignment_argument, estimator_argument
from ._associate import _check_seconds, associate
from ._trajectory import Trajectory, _check_trajectory

__all__ = ["TimeOffset", "estimate_time_offset", "DEFAULT_SEARCH"]

#: The default search range of Δt [s] (about the given offset).
DEFAULT_SEARCH = (-0.5, 0.5)
_GRID = 41  # the coarse grid over the search range, before the bounded refinement


@dataclass(frozen=True, eq=False)
class TimeOffset:
    """The estimated time offset (module docs).

    value : Δt [s]: the reference is interpolated at t_est + value.
    std : its a-posteriori standard deviation [s], sqrt(ε̂²/J''); std_apriori : sqrt(1/J''),
        for covariances that are absolute (inf where J'' ≤ 0: Δt not determined).
    cost : J at the estimate; curvature : J'' there [1/s²]; dof : of 2J, 3M − parameters − 1.
    search : the range searched [s]; n_poses : M, the estimated poses used; evaluations : fits.
    converged, message : False with a reason when the optimum is at the end of the search range
        or the curvature does not determine it.
    """

    value: float
    std: float
    std_apriori: float
    cost: float
    curvature: float
    dof: int
    search: tuple
    n_poses: int
    evaluations: int
    converged: bool
    message: str

    def to_dict(self):
        return {"value": self.value, "std": self.std, "std_apriori": self.std_apriori, "cost": self.cost,
                "dof": self.dof, "search": list(self.search), "n_poses": self.n_poses,
                "evaluations": self.evaluations, "converged": self.converged, "message": self.message}


def _usable(ref, est, lo, hi, max_gap):
    """The estimated poses whose times plus every Δt in [lo, hi] stay within the reference's span
    and, with max_gap, off its gaps longer than max_gap."""
    t_ref, t = ref.timestamps, est.timestamps
    keep = (t + lo >= t_ref[0]) & (t + hi <= t_ref[-1])
    if max_gap is not None and t_ref.size > 1:
        gap = np.diff(t_ref) > max_gap  # segment k, (t_k, t_k+1), is a gap
        before = np.concatenate([[0], np.cumsum(gap)])  # gaps among segments < k
        first = np.clip(np.searchsorted(t_ref, t + lo, side="right") - 1, 0, t_ref.size - 2)
        last = np.clip(np.searchsorted(t_ref, t + hi, side="left"), 1, t_ref.size - 1)  # segments first..last-1
        keep &= before[last] - before[first] == 0
    return np.flatnonzero(keep)


def estimate_time_offset(ref: Trajectory, est: Trajectory, *, parameters=None, rotation_axis=None, method=None,
                         offset=0.0, search=DEFAULT_SEARCH, max_gap=None, n_align=None) -> TimeOffset:
    """Δt and its standard deviation jointly with the alignment ref(t_est + Δt) ≈ s·R·est + t
    (module docs): Δt searched in offset + search (seconds); parameters, rotation_axis, method
    and n_align as in :func:`align` (method "robust" is not available). Both trajectories need
    timestamps. The alignment itself: :func:`evaluate` with ``estimate_time_offset=True``."""
    _check_trajectory(ref, "ref")
    _check_trajectory(est, "est")
    if ref.timestamps is None or est.timestamps is None:
        which = ref.name if ref.timestamps is None else est.name
        raise ValueError(f"{which} has no timestamps: a time offset needs both trajectories' times")
    alignment = alignment_argument(parameters, rotation_axis, None, None, "estimate_time_offset")
    estimator = estimator_argument(method, None, "estimate_time_offset")
    if estimator == "robust":
        raise ValueError("the time offset is estimated with method 'isotropic' or 'ml'; 'robust' is not available")
    offset = _check_seconds(offset, "offset")
    try:
        lo, hi = (float(x) for x in search)
    except (TypeError, ValueError):
        raise ValueError(f"search must be two numbers of seconds (low, high), got {search!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(f"search must be two finite numbers of seconds with low < high, got {search!r}")
    if max_gap is not None:
        max_gap = _check_seconds(max_gap, "max_gap", 0.0)
    lo, hi = offset + lo, offset + hi
    step = float(np.median(np.diff(ref.timestamps))) if len(ref) > 1 else hi - lo
    # the curvature's step: one reference period, within a quarter of the range; the poses used are
    # those usable for every offset the estimate and its curvature try, [lo - h, hi + h]
    h = min(step, 0.25 * (hi - lo))
    idx = _usable(ref, est, lo - h, hi + h, max_gap)
    npar = (6 if alignment[0] == "rigid" else 7) - (2 if alignment[1] is not None else 0)
    if idx.size < 3 or 3 * idx.size <= npar + 1:
        raise ValueError(f"only {idx.size} poses of {est.name} stay within the time span of {ref.name} for every "
                         f"offset in [{lo:g}, {hi:g}] s: too few to estimate a time offset (narrow the search range)")
    sub = est.subset(idx)
    evaluations = 0

    def fit(dt):
        nonlocal evaluations
        evaluations += 1
        a = associate(ref, sub, offset=dt, method="interpolate", max_gap=max_gap)
        r, e = a.apply(ref, sub)
        return _aligned(r, e, *alignment, estimator, n_align, 100)

    def cost(dt):
        return float(fit(dt).cost)

    grid = np.linspace(lo, hi, _GRID)
    values = np.array([cost(dt) for dt in grid])
    k = int(np.argmin(values))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, _GRID - 1)]  # the bracket around the grid's best
    xatol = max(1e-9, 1e-6 * step)
    best = minimize_scalar(cost, bounds=(a, b), method="bounded", options={"xatol": xatol})
    value = float(best.x)
    J = cost(value)
    # the profile's curvature by central differences one reference period wide: the profile is
    # piecewise smooth (the interpolation's kinks at the reference's times), nearly quadratic over
    # that scale
    curvature = (cost(value + h) - 2.0 * J + cost(value - h)) / (h * h)
    dof = 3 * idx.size - npar - 1 if n_align is None else 3 * min(int(n_align), idx.size) - npar - 1
    converged, message = True, "converged"
    if not (curvature > 0.0 and math.isfinite(curvature)):
        std = std_ap = math.inf
        converged = False
        message = ("J does not rise around the optimum: the time offset is not determined by these trajectories "
                   "(at rest, or moving at constant velocity along the alignment's free directions)")
    else:
        std_ap = math.sqrt(1.0 / curvature)
        std = math.sqrt(max(2.0 * J / max(dof, 1), 0.0) / curvature)
        if std > hi - lo:  # J barely rises over the whole range: the data do not pin Δt down
            converged = False
            message = (f"the time offset is not determined: its standard deviation {std:.3g} s exceeds the search "
                       f"range (a motion that the alignment absorbs, e.g. uniform along a circle or a line)")
    margin = max(10.0 * xatol, 3.0 * std) if math.isfinite(std) else 10.0 * xatol
    if converged and (value - lo < margin or hi - value < margin):  # pressed against an end of the range
        converged = False
        message = (f"the optimum is at the end of the search range [{lo:g}, {hi:g}] s: widen it (the offset may "
                   "lie outside)")
    return TimeOffset(value=value, std=std, std_apriori=std_ap, cost=J, curvature=curvature, dof=dof,
                      search=(lo, hi), n_poses=int(idx.size), evaluations=evaluations, converged=converged,
                      message=message)
