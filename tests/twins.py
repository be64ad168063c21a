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
