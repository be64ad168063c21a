"""Slow, obviously-correct numpy twins of the compiled kernels (user frame, no normalisation)."""

import numpy as np
from scipy.spatial.transform import Rotation


def cost(src, dst, Vs, Vd, R, t, s):
    """J of eq. (9), one point at a time, W by np.linalg.inv."""
    n = src.shape[0]
    Vs = np.broadcast_to(Vs, (n, 3, 3))
    Vd = np.broadcast_to(Vd, (n, 3, 3))
    J = 0.0
    for a in range(n):
        e = dst[a] - s * R @ src[a] - t
        W = np.linalg.inv(s**2 * R @ Vs[a] @ R.T + Vd[a])
        J += 0.5 * e @ W @ e
    return J


def perturbed(R, t, s, x):
    """The state after the update (32) by x = (ω, Δt, Δs)."""
    return Rotation.from_rotvec(x[:3]).as_matrix() @ R, t + x[3:6], s + x[6]


def gradient(src, dst, Vs, Vd, R, t, s):
    """Exact gradient over (ω, t, s): eq. (19), (20) for t, and the full ∂J/∂s (NOTES erratum 1)."""
    n = src.shape[0]
    Vs = np.broadcast_to(Vs, (n, 3, 3))
    Vd = np.broadcast_to(Vd, (n, 3, 3))
    g = np.zeros(7)
    for a in range(n):
        e = dst[a] - s * R @ src[a] - t
        P = R @ Vs[a] @ R.T
        W = np.linalg.inv(s**2 * P + Vd[a])
        y = W @ e
        g[:3] += s * np.cross(y, R @ src[a] + s * P @ y)
        g[3:6] -= y
        g[6] += -(R @ src[a]) @ y - s * y @ P @ y
    return g


def gauss_newton_hessian(src, dst, Vs, Vd, R, t, s):
    """H of eq. (30) from the blocks (22), (23), (27), (28), and (29) without its spurious s."""
    n = src.shape[0]
    Vs = np.broadcast_to(Vs, (n, 3, 3))
    Vd = np.broadcast_to(Vd, (n, 3, 3))
    H = np.zeros((7, 7))
    for a in range(n):
        q = R @ src[a]
        W = np.linalg.inv(s**2 * R @ Vs[a] @ R.T + Vd[a])
        qx = np.array([[0, -q[2], q[1]], [q[2], 0, -q[0]], [-q[1], q[0], 0]])
        H[:3, :3] += s**2 * qx @ W @ qx.T  # (22): (Rr) × W × (Rr)
        H[:3, 3:6] += s * qx @ W  # (27)
        H[:3, 6] += s * qx @ W @ q  # (28)
        H[3:6, 3:6] += W  # (23)
        H[3:6, 6] += W @ q  # (29), corrected
        H[6, 6] += q @ W @ q  # (23)
    H = np.triu(H) + np.triu(H, 1).T
    return H


def umeyama(src, dst):
    """Umeyama (1991): least-squares similarity, plain numpy."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    X, Y = src - mu_s, dst - mu_d
    Sigma = Y.T @ X / len(src)
    U, D, Vt = np.linalg.svd(Sigma)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = np.trace(np.diag(D) @ S) / (X**2).sum(1).mean()
    return R, mu_d - s * R @ mu_s, s


def unpack(evaluation):
    """(J, jscale, nbad, gradient (7,), H (7, 7)) of a sim3fit._core.Evaluation (what
    _core.evaluate returns, and LmRun.evaluation)."""
    e = evaluation
    return float(e.cost), float(e.jscale), int(e.nbad), np.array(e.gradient), np.array(e.hessian)


def covariance_defects(a):
    """The numpy twin of the core's covariance check (checks.hpp, sim3fit._core.covariance_defects):
    per matrix of a (M, 3, 3) 0, or the DefectKind. Each matrix is divided by its largest entry
    so that its minors cannot overflow; PSD ⇔ every principal minor ≥ 0 to a tolerance relative
    to the unit largest entry, the 3×3 one relative to the sum of the 2×2 ones."""
    from sim3fit import _core

    K = _core.DefectKind
    codes = np.zeros(a.shape[0], dtype=np.int8)
    finite = np.isfinite(a).all(axis=(1, 2))
    a = np.where(finite[:, None, None], a, 0.0)
    raw_scale = np.abs(a).max(axis=(1, 2))
    out_of_range = (raw_scale != 0) & ((raw_scale < _core.RANGE_MIN) | (raw_scale > _core.RANGE_MAX))
    a = a / np.where(raw_scale > 0, raw_scale, 1.0)[:, None, None]
    d0, d1, d2 = a[:, 0, 0], a[:, 1, 1], a[:, 2, 2]
    asym = np.maximum.reduce([np.abs(a[:, 0, 1] - a[:, 1, 0]), np.abs(a[:, 0, 2] - a[:, 2, 0]),
                              np.abs(a[:, 1, 2] - a[:, 2, 1])])
    o01, o02, o12 = a[:, 0, 1], a[:, 0, 2], a[:, 1, 2]
    m01, m02, m12 = d0 * d1 - o01**2, d0 * d2 - o02**2, d1 * d2 - o12**2
    det = d0 * m12 - o01 * (o01 * d2 - o12 * o02) + o02 * (o01 * o12 - d1 * o02)
    neg = det < -_core.PSD_TOL * np.maximum(m01 + m02 + m12, 1e-5)
    for m in (d0, d1, d2, m01, m02, m12):
        neg |= m < -_core.PSD_TOL
    codes[neg] = int(K.NOT_PSD)
    codes[asym > _core.SYM_TOL] = int(K.ASYMMETRIC)
    codes[out_of_range] = int(K.RANGE)
    codes[~finite] = int(K.NONFINITE)
    return codes


def estimated_true_points(R, t, s, src, dst, src_cov, dst_cov):
    """The numpy twin of the core's true_points (cost.hpp): r̂ = r + s·V·Rᵀ·W·e,
    r̂' = r' − V'·W·e with e = r' − sRr − t and W = (s²RVRᵀ + V')⁻¹."""
    e = dst - (s * src @ R.T + t)
    V = np.broadcast_to(src_cov, (src.shape[0], 3, 3))
    Vp = np.broadcast_to(dst_cov, (src.shape[0], 3, 3))
    W_e = np.linalg.solve(s * s * (R @ V @ R.T) + Vp, e[..., None])[..., 0]  # W_α e_α, eq. (8)
    return src + s * (V @ (W_e @ R)[..., None])[..., 0], dst - (Vp @ W_e[..., None])[..., 0]
