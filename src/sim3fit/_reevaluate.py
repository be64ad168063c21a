"""Covariances re-evaluated at the estimated true points (fit_similarity(covariance_model=...)).

Covariances that depend on where a point is (a stereo triangulation, a range sensor) can only be
evaluated at the measured points, which are off by the noise. The ML fit estimates the true
points too (eq. (9) eliminates them: r̂_α = r_α + s·V0[r_α]·Rᵀ·W_α·e_α and
r̂'_α = r'_α − V0[r'_α]·W_α·e_α, with e_α = r'_α − s·R·r_α − t and W_α of eq. (8); r̂'_α = s·R·r̂_α + t
holds exactly). So: fit, evaluate the model at r̂, r̂', refit from the last estimate, until the
estimate moves by less than `_SETTLED` of its standard errors (docs/fig2.md: when it helps).
"""

from __future__ import annotations

import math

import numpy as np

from . import _core
from ._arrays import core_array

# The estimate has stopped moving when no parameter changes by more than this many of its
# standard errors between two rounds (a fixed point to ~1e-6 of the statistical uncertainty;
# in the §6 scene each round shrinks the move 20–100×, so 4–6 rounds).
_SETTLED = 1e-6
# Re-evaluation corrects a second-order effect: its fixed point lies within a fraction of a
# standard error of the fit with the covariances as given. Farther than this, the covariances
# vary too fast over the noise for the first order, and the iteration is abandoned.
_FIRST_ORDER_LIMIT = 3.0


def estimated_true_points(R, t, s, src, dst, src_cov, dst_cov):
    """(r̂, r̂'), each (N, 3): the ML estimates of the true points given (R, t, s) (module docs;
    the core's true_points, cost.hpp); src_cov, dst_cov (N, 3, 3) or (1, 3, 3) as the core reads
    them."""
    out = _core.true_points(core_array(src), core_array(dst), core_array(src_cov), core_array(dst_cov),
                            core_array(R), core_array(t), float(s))
    return out["src"], out["dst"]


def _rotation_vector(D):
    """ω with exp([ω]×) = D, for the small turns between rounds: from the skew part
    w = vee(D − Dᵀ)/2 = sin θ·axis and cos θ = (tr D − 1)/2 (atan2 keeps small angles exact);
    past 90° (never between rounds) scipy's, which is exact there too."""
    w = 0.5 * np.array([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]])
    c = 0.5 * (D[0, 0] + D[1, 1] + D[2, 2] - 1.0)
    sin = float(np.sqrt(w @ w))
    if c < 0.0:
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(D).as_rotvec()
    return w if sin == 0.0 else w * (np.arctan2(sin, c) / sin)


def parameter_move(new, old):
    """The largest change of the free parameters from `old` to `new` in units of new's standard
    errors: ω of R_new·R_oldᵀ (the left perturbation of docs/conventions.md) — or θ = aᵀω about a
    fixed rotation_axis a, whose ω has no other direction — then t, then s unless fixed."""
    return parameter_moves(new, old)[0]


def parameter_moves(new, *olds):
    """parameter_move(new, old) for each of `olds`, new's standard errors computed once."""
    C = new.covariance
    k = C.shape[0]
    P = None
    if new.rotation_axis is not None:  # (θ, t, s): the rotation has one parameter
        a = new.rotation_axis
        P = np.zeros((k - 2, k))
        P[0, :3] = a
        P[1:, 3:] = np.eye(k - 3)
        C = P @ C @ P.T
    se = [v ** 0.5 if v > 0.0 else 0.0 for v in np.diagonal(C).tolist()]
    out = []
    for old in olds:
        d = np.empty(7)
        d[:3] = _rotation_vector(new.R @ old.R.T)
        d[3:6] = new.t - old.t
        d[6] = new.s - old.s
        d = d[:k] if P is None else P @ d[:k]
        worst = 0.0
        for change, e in zip(np.abs(d).tolist(), se):
            worst = max(worst, change / e if e > 0.0 else (0.0 if change == 0.0 else math.inf))
        out.append(worst)
    return out
