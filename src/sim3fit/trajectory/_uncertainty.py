"""Error bars on the trajectory metrics and the NEES test (docs/trajectory.md, "Error bars").

A metric computed on the aligned estimate depends on the alignment θ = (ω, t, s); its standard
deviation to first order is sqrt(gᵀ·C·g), C the alignment's covariance (a posteriori, over
(ω, t, s) with ω a left perturbation, docs/conventions.md) and g = ∂metric/∂θ by central
differences. Perturbing θ moves the aligned poses y = s·R·x + t to
y' = (1 + δs/s)·exp([δω]×)·(y − t) + t + δt and their orientations to exp([δω]×)·R_y, so only the
aligned estimate and the alignment are needed. When every pose enters a least-squares alignment,
the ATE's rmse is stationary in θ and its first-order standard deviation is ~0; it matters for
the poses the alignment did not use (n_align) and for metrics the alignment does not minimise.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ._trajectory import Trajectory

__all__ = ["statistic_stds", "ate_stds", "nees_test"]

def _perturbed(aligned, t, s, delta):
    """The aligned trajectory after the alignment's parameters move by delta = (δω, δt[, δs])."""
    E = Rotation.from_rotvec(delta[:3])
    ds = delta[6] if delta.shape[0] == 7 else 0.0
    y = (1.0 + ds / s) * E.apply(np.asarray(aligned.positions) - t) + t + delta[3:6]
    rot = None if aligned.orientations is None else E * aligned.orientations
    cov = None
    if aligned.covariances is not None:
        M = (1.0 + ds / s) * E.as_matrix()
        cov = np.einsum("ij,njk,lk->nil", M, aligned.covariances, M)
    ocov = None
    if aligned.orientation_covariances is not None:
        Em = E.as_matrix()
        ocov = np.einsum("ij,njk,lk->nil", Em, aligned.orientation_covariances, Em)
    return Trajectory(positions=y, timestamps=aligned.timestamps, orientations=rot, covariances=cov,
                      name=aligned.name, warnings=aligned.warnings, orientation_covariances=ocov)


def _propagated(fit, values_at):
    """{part: {name: standard deviation}} of values_at(delta) = {part: {name: value} or None}
    (delta: the alignment's parameters moved by delta), sqrt(gᵀ·C·g) with g by central
    differences of 10⁻³ of each parameter's standard error; None when C is not finite."""
    C = np.asarray(fit.covariance, dtype=float)
    if not np.all(np.isfinite(C)):
        return None
    k = C.shape[0]
    sigma = np.sqrt(np.clip(np.diag(C), 0.0, None))
    grads = {}
    for i in range(k):
        if sigma[i] == 0.0:
            continue
        h = 1e-3 * sigma[i]
        d = np.zeros(k)
        d[i] = h
        plus, minus = values_at(d), values_at(-d)
        for part, values in plus.items():
            if values is None:
                continue
            g = grads.setdefault(part, {name: np.zeros(k) for name in values})
            for name, v in values.items():
                g[name][i] = (v - minus[part][name]) / (2.0 * h)
    return {part: {name: float(np.sqrt(max(float(gv @ C @ gv), 0.0))) for name, gv in g.items()}
            for part, g in grads.items()}


def statistic_stds(fit, aligned, metric):
    """{part: {name: standard deviation}} of metric(aligned) = {part: {name: value} or None} (e.g.
    {"translation": ErrorStatistics.values(), "rotation": ...}), from the alignment `fit`'s
    covariance (module docs); None when that covariance is not finite."""
    return _propagated(fit, lambda d: metric(_perturbed(aligned, fit.t, fit.s, d)))


def _quat_mul(a, b):
    """Hamilton products of quaternions (x, y, z, w), row by row (either may be one quaternion)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b), -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def ate_stds(fit, ref, aligned, statistics):
    """statistic_stds of the ATE (translation and, with orientations, rotation), on arrays: the
    moved positions in numpy and the rotation errors as quaternion products, without building a
    Trajectory per step (10⁵ poses: milliseconds a step). statistics(errors) -> {name: value}."""
    p_ref = np.asarray(ref.positions)
    y0 = np.asarray(aligned.positions) - fit.t
    rotations = ref.orientations is not None and aligned.orientations is not None
    if rotations:
        q_ref_inv = ref.orientations.inv().as_quat()
        q_al = aligned.orientations.as_quat()

    def values_at(d):
        E = Rotation.from_rotvec(d[:3])
        ds = d[6] if d.shape[0] == 7 else 0.0
        e = (1.0 + ds / fit.s) * E.apply(y0) + fit.t + d[3:6] - p_ref
        out = {"translation": statistics(np.sqrt(np.einsum("ni,ni->n", e, e))), "rotation": None}
        if rotations:
            q = _quat_mul(q_ref_inv, _quat_mul(E.as_quat(), q_al))
            out["rotation"] = statistics(np.degrees(2.0 * np.arctan2(np.linalg.norm(q[:, :3], axis=1),
                                                                     np.abs(q[:, 3]))))
        return out

    return _propagated(fit, values_at)


def nees_test(ref, aligned, n_params):
    """The NEES of the aligned estimate's position covariances (with the reference's, where it has
    them): per pose ν_k = e_kᵀ·C_k⁻¹·e_k, e_k = p_ref − p_est, C_k = V_est (aligned) + V_ref.
    Returns {"mean", "sum", "dof", "p_value", "poses"}: mean ν (3 for consistent covariances),
    Σν and P(χ²_dof ≥ Σν) with dof = 3M − n_params (the alignment fitted to the same poses)."""
    from scipy.special import chdtrc

    C = np.array(aligned.covariances, dtype=float)
    if ref.covariances is not None:
        C = C + ref.covariances
    e = np.asarray(ref.positions) - np.asarray(aligned.positions)
    try:
        nu = np.einsum("ni,ni->n", e, np.linalg.solve(C, e[:, :, None])[:, :, 0])
    except np.linalg.LinAlgError:
        raise ValueError("the NEES needs regular position covariances: a pose's V_est + V_ref is singular") from None
    total = float(np.sum(nu))
    dof = max(3 * e.shape[0] - int(n_params), 1)
    return {"mean": float(np.mean(nu)), "sum": total, "dof": dof, "p_value": float(chdtrc(dof, total)),
            "poses": int(e.shape[0])}
