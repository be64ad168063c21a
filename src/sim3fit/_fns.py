"""Method 2 of Hara, Niitsuma & Kanatani (2011): ML rotation by FNS on quaternions.

Problem (rotation only; the caller has centred the data and divided out the scale):

    J(R) = 1/2 sum_a (u'_a - R u_a)^T (R V_a R^T + V'_a)^{-1} (u'_a - R u_a)  -> min over R in SO(3).

The paper only cites this step (its ref. 7, "the previous paper"); the derivation used here is
written out in ``docs/method2.md`` and the equation labels (D1)...(D10) in the comments refer to it.

Quaternion convention used in this module (and only here)
---------------------------------------------------------
``q = (q0, q1, q2, q3)`` is **scalar first** (w, x, y, z), Hamilton product

    p o q = (p0 q0 - p.q,  p0 q + q0 p + p x q),

and R(q) x = q o x o conj(q) for a pure quaternion x.  This is the same rotation as
``scipy.spatial.transform.Rotation.from_quat([q1, q2, q3, q0])`` (scipy is scalar *last*).

Public (private-module) API
---------------------------
``fns_rotation(u, up, V, Vp, *, q0=None, max_iter=100, tol=1e-12, reweight_tol=1e-2)``
    ``-> (R, iterations, converged, message)``
``fns_cost(u, up, V, Vp, q) -> J``   (J evaluated through the quaternion formulation (D4))
``fns_matrices(u, up, V, Vp, q) -> (M, L, J)``   (the FNS matrices (D6), for tests)
``quat_to_matrix(q)``, ``matrix_to_quat(R)``

Run ``python -m sim3fit._fns`` to reproduce the iteration-count table of docs/method2.md.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["fns_rotation", "fns_cost", "fns_matrices", "quat_to_matrix", "matrix_to_quat"]

# status codes returned by the compiled kernel
_OK = 0
_MAXITER = 1
_SINGULAR = 2
_NONFINITE = 3
_DEGENERATE = 4


# --------------------------------------------------------------------------------------------
# small fixed-size helpers (compiled)
# --------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _quat_to_matrix(q):
    """R(q) for a unit quaternion q = (q0, q1, q2, q3), scalar first (Hamilton)."""
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    R = np.empty((3, 3))
    R[0, 0] = q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3
    R[0, 1] = 2.0 * (q1 * q2 - q0 * q3)
    R[0, 2] = 2.0 * (q1 * q3 + q0 * q2)
    R[1, 0] = 2.0 * (q1 * q2 + q0 * q3)
    R[1, 1] = q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3
    R[1, 2] = 2.0 * (q2 * q3 - q0 * q1)
    R[2, 0] = 2.0 * (q1 * q3 - q0 * q2)
    R[2, 1] = 2.0 * (q2 * q3 + q0 * q1)
    R[2, 2] = q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3
    return R


@njit(cache=True, nogil=True)
def _left_pure(p, out):
    """out (4x3) = columns 1..3 of the left-multiplication matrix of p:  p o (0, x) = out @ x."""
    p0, p1, p2, p3 = p[0], p[1], p[2], p[3]
    out[0, 0] = -p1
    out[0, 1] = -p2
    out[0, 2] = -p3
    # p0 I + [p]x
    out[1, 0] = p0
    out[1, 1] = -p3
    out[1, 2] = p2
    out[2, 0] = p3
    out[2, 1] = p0
    out[2, 2] = -p1
    out[3, 0] = -p2
    out[3, 1] = p1
    out[3, 2] = p0


@njit(cache=True, nogil=True)
def _right_pure(p, out):
    """out (4x3) = columns 1..3 of the right-multiplication matrix of p:  (0, x) o p = out @ x."""
    p0, p1, p2, p3 = p[0], p[1], p[2], p[3]
    out[0, 0] = -p1
    out[0, 1] = -p2
    out[0, 2] = -p3
    # p0 I - [p]x
    out[1, 0] = p0
    out[1, 1] = p3
    out[1, 2] = -p2
    out[2, 0] = -p3
    out[2, 1] = p0
    out[2, 2] = p1
    out[3, 0] = p2
    out[3, 1] = -p1
    out[3, 2] = p0


@njit(cache=True, nogil=True)
def _xi_matrix(u, up, Xi):
    """The 4x4 matrix Xi(u, u') of (D2):  Xi q = q o u - u' o q  (rows are the xi^(k)).

    Xi = [[0, -(u-u')^T], [u-u', -[u+u']x]] is skew-symmetric, hence (q, Xi q) = 0 for all q.
    """
    d0 = u[0] - up[0]
    d1 = u[1] - up[1]
    d2 = u[2] - up[2]
    s0 = u[0] + up[0]
    s1 = u[1] + up[1]
    s2 = u[2] + up[2]
    Xi[0, 0] = 0.0
    Xi[0, 1] = -d0
    Xi[0, 2] = -d1
    Xi[0, 3] = -d2
    Xi[1, 0] = d0
    Xi[2, 0] = d1
    Xi[3, 0] = d2
    # -[s]x
    Xi[1, 1] = 0.0
    Xi[1, 2] = s2
    Xi[1, 3] = -s1
    Xi[2, 1] = -s2
    Xi[2, 2] = 0.0
    Xi[2, 3] = s0
    Xi[3, 1] = s1
    Xi[3, 2] = -s0
    Xi[3, 3] = 0.0


@njit(cache=True, nogil=True)
def _sandwich_add(A, C, out):
    """out += A C A^T for A (4x3), C (3x3)."""
    for i in range(4):
        for j in range(4):
            acc = 0.0
            for k in range(3):
                aik = A[i, k]
                if aik != 0.0:
                    for m in range(3):
                        acc += aik * C[k, m] * A[j, m]
            out[i, j] += acc


@njit(cache=True, nogil=True)
def _spd_inverse4(A, out):
    """Inverse of a symmetric positive-definite 4x4 matrix by Cholesky; False if not SPD."""
    Lc = np.zeros((4, 4))
    scale = 0.0
    for i in range(4):
        if A[i, i] > scale:
            scale = A[i, i]
    if not (scale > 0.0):
        return False
    for j in range(4):
        s = A[j, j]
        for k in range(j):
            s -= Lc[j, k] * Lc[j, k]
        # a pivot this small means the 3x3 covariance R V R^T + V' is (numerically) singular
        if not (s > 1e-14 * scale):
            return False
        Lc[j, j] = np.sqrt(s)
        for i in range(j + 1, 4):
            s = A[i, j]
            for k in range(j):
                s -= Lc[i, k] * Lc[j, k]
            Lc[i, j] = s / Lc[j, j]
    # inverse of the lower factor
    Li = np.zeros((4, 4))
    for i in range(4):
        Li[i, i] = 1.0 / Lc[i, i]
        for j in range(i):
            s = 0.0
            for k in range(j, i):
                s -= Lc[i, k] * Li[k, j]
            Li[i, j] = s / Lc[i, i]
    for i in range(4):
        for j in range(4):
            s = 0.0
            for k in range(max(i, j), 4):
                s += Li[k, i] * Li[k, j]
            out[i, j] = s
    return True


# --------------------------------------------------------------------------------------------
# the per-point accumulation: M, L of (D6) and J of (D4)
# --------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _accumulate(u, up, V, Vp, q, M, L):
    """Fill M, L (4x4) for the unit quaternion q; return (J, status).

    For each point (D2)-(D6):
        c   = Xi q                                   constraint vector, (D2)
        Vq  = Lq V Lq^T + Rq V' Rq^T                 its covariance (q, V0[xi^(k), xi^(l)] q), (D3)
        W   = (Vq + tau q q^T)^{-1} - q q^T / tau    rank-3 generalised inverse of Vq, (D4)
        J  += c^T W c / 2
        v   = W c
        M  += Xi^T W Xi                              (D6)
        L  += Lv V Lv^T + Rv V' Rv^T                 = sum_kl v_k v_l V0[xi^(k), xi^(l)], (D6)
    where Lp, Rp (4x3) are the left/right multiplications by p restricted to pure quaternions.
    """
    n = u.shape[0]
    M[:, :] = 0.0
    L[:, :] = 0.0
    Xi = np.empty((4, 4))
    A = np.empty((4, 3))
    Vq = np.empty((4, 4))
    W = np.empty((4, 4))
    WXi = np.empty((4, 4))
    c = np.empty(4)
    v = np.empty(4)
    J = 0.0
    for a in range(n):
        _xi_matrix(u[a], up[a], Xi)
        for i in range(4):
            s = 0.0
            for j in range(4):
                s += Xi[i, j] * q[j]
            c[i] = s
        Vq[:, :] = 0.0
        _left_pure(q, A)
        _sandwich_add(A, V[a], Vq)
        _right_pure(q, A)
        _sandwich_add(A, Vp[a], Vq)
        tau = (Vq[0, 0] + Vq[1, 1] + Vq[2, 2] + Vq[3, 3]) / 3.0
        for i in range(4):
            for j in range(4):
                Vq[i, j] += tau * q[i] * q[j]
        if not _spd_inverse4(Vq, W):
            return J, _SINGULAR
        for i in range(4):
            for j in range(4):
                W[i, j] -= q[i] * q[j] / tau
        Jp = 0.0
        for i in range(4):
            s = 0.0
            for j in range(4):
                s += W[i, j] * c[j]
            v[i] = s
            Jp += c[i] * s
        J += 0.5 * Jp
        # M += Xi^T W Xi
        for i in range(4):
            for j in range(4):
                s = 0.0
                for k in range(4):
                    s += W[i, k] * Xi[k, j]
                WXi[i, j] = s
        for i in range(4):
            for j in range(4):
                s = 0.0
                for k in range(4):
                    s += Xi[k, i] * WXi[k, j]
                M[i, j] += s
        # L += Lv V Lv^T + Rv V' Rv^T
        _left_pure(v, A)
        _sandwich_add(A, V[a], L)
        _right_pure(v, A)
        _sandwich_add(A, Vp[a], L)
    return J, _OK


@njit(cache=True, nogil=True)
def _fns_kernel(u, up, V, Vp, q_init, use_init, max_iter, tol, rw_tol, rw_max):
    """The whole iteration (D7)-(D10) in one compiled call.

    Phase 1 (only while |dq| >= rw_tol and at most rw_max steps): iterative reweighting,
    q <- smallest eigenvector of M(q).  Phase 2: FNS, q <- smallest eigenvector of
    X(q) = M(q) - L(q).  Both phases count as iterations.

    Phase 2 uses the relaxed update q <- normalise(q + mu (qe - q)), qe the eigenvector;
    mu = 1 (plain FNS) unless the displacement |qe - q| grows, in which case mu is halved.

    Returns (q, iterations, reweighting iterations, status, last |qe - q|, J(q), best q,
    best J, rounding floor of |qe - q|, final mu).
    """
    eps = 2.220446049250313e-16
    M = np.zeros((4, 4))
    L = np.zeros((4, 4))
    q = np.empty(4)
    if use_init:
        nq = np.sqrt(q_init[0] ** 2 + q_init[1] ** 2 + q_init[2] ** 2 + q_init[3] ** 2)
        for i in range(4):
            q[i] = q_init[i] / nq
    else:
        # unweighted start (W = I, L = 0): smallest eigenvector of sum Xi^T Xi, which is the
        # isotropic least-squares (Horn) quaternion, (D10)
        Xi = np.empty((4, 4))
        for a in range(u.shape[0]):
            _xi_matrix(u[a], up[a], Xi)
            M += Xi.T @ Xi
        w, E = np.linalg.eigh(M)
        for i in range(4):
            q[i] = E[i, 0]
    best_q = q.copy()
    best_J = np.inf
    dq = np.inf
    floor = 0.0
    J = np.nan
    it = 0
    n_rw = 0
    mu = 1.0
    mu_min = 1.0 / 1024.0
    dq_prev = np.inf
    fns = rw_tol <= 0.0 or rw_max <= 0
    while it < max_iter:
        J, st = _accumulate(u, up, V, Vp, q, M, L)
        if st != _OK:
            return q, it, n_rw, st, dq, J, best_q, best_J, floor, mu
        if J < best_J:
            best_J = J
            best_q[:] = q
        if fns:
            X = M - L
        else:
            X = M.copy()
        X = 0.5 * (X + X.T)
        finite = True
        for i in range(4):
            for j in range(4):
                if not np.isfinite(X[i, j]):
                    finite = False
        if not finite:
            return q, it, n_rw, _NONFINITE, dq, J, best_q, best_J, floor, mu
        w, E = np.linalg.eigh(X)
        it += 1
        # (D7): the unit eigenvector for the smallest eigenvalue, sign aligned with q
        qe = E[:, 0].copy()
        dot = 0.0
        for i in range(4):
            dot += qe[i] * q[i]
        if dot < 0.0:
            qe = -qe
        dq = 0.0
        for i in range(4):
            dq += (qe[i] - q[i]) ** 2
        dq = np.sqrt(dq)
        if not fns:
            q = qe
            n_rw += 1
            if dq < rw_tol or n_rw >= rw_max:
                fns = True
            continue
        # (D8): stop when the FNS displacement |qe - q| < tol, or when it is below the
        # rounding error of the eigenvector itself, ~ eps * max|w| / (w[1] - w[0])
        scale = max(abs(w[0]), abs(w[3]))
        gap = w[1] - w[0]
        if gap > 0.0:
            floor = 64.0 * eps * scale / gap
        else:
            floor = np.inf
        if dq < tol or dq < floor:
            q = qe
            J, st = _accumulate(u, up, V, Vp, q, M, L)
            if st != _OK:
                return q, it, n_rw, st, dq, J, best_q, best_J, floor, mu
            if J < best_J:
                best_J = J
                best_q[:] = q
            # uniqueness: the eigenvalue picked must be isolated
            if not (gap > 1e-10 * scale):
                return q, it, n_rw, _DEGENERATE, dq, J, best_q, best_J, floor, mu
            return q, it, n_rw, _OK, dq, J, best_q, best_J, floor, mu
        # (D9): relaxation.  The plain FNS step (mu = 1) is used as long as the displacement
        # shrinks; if it grows, the step q -> qe is shortened by halving mu.
        if dq > dq_prev and mu > mu_min:
            mu *= 0.5
        dq_prev = dq
        nq = 0.0
        for i in range(4):
            q[i] = q[i] + mu * (qe[i] - q[i])
            nq += q[i] * q[i]
        nq = np.sqrt(nq)
        for i in range(4):
            q[i] /= nq
    return q, it, n_rw, _MAXITER, dq, J, best_q, best_J, floor, mu


# --------------------------------------------------------------------------------------------
# Python layer
# --------------------------------------------------------------------------------------------


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of the quaternion q = (q0, q1, q2, q3) (scalar first; normalised here)."""
    q = np.asarray(q, dtype=np.float64)
    return _quat_to_matrix(q / np.linalg.norm(q))


def matrix_to_quat(R) -> np.ndarray:
    """Unit quaternion (scalar first, q0 >= 0) of a rotation matrix (via scipy, scalar last)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()
    q = np.array([w, x, y, z])
    return _canonical_sign(q)


def _canonical_sign(q):
    """q and -q are the same rotation: choose q0 > 0, or the first non-zero component > 0."""
    for x in q:
        if x != 0.0:
            return q if x > 0 else -q
    return q


def _scaled(u, up, V, Vp):
    """Rescale lengths by a power of two (exact in binary) so the data are O(1).

    J is invariant under u, u' -> u/k, u'/k, V, V' -> V/k^2, V'/k^2, and R is unchanged."""
    rms = np.sqrt(0.5 * (np.mean(np.sum(u * u, axis=1)) + np.mean(np.sum(up * up, axis=1))))
    if not np.isfinite(rms) or rms == 0.0:
        return u, up, V, Vp
    k = 2.0 ** np.round(np.log2(rms))
    return u / k, up / k, V / (k * k), Vp / (k * k)


def _prep(u, up, V, Vp):
    u = np.ascontiguousarray(u, dtype=np.float64)
    up = np.ascontiguousarray(up, dtype=np.float64)
    V = np.ascontiguousarray(V, dtype=np.float64)
    Vp = np.ascontiguousarray(Vp, dtype=np.float64)
    return _scaled(u, up, V, Vp)


def fns_cost(u, up, V, Vp, q) -> float:
    """J of (D4), computed from the quaternion formulation (not from R).  Returns inf if a
    weight matrix is singular."""
    u, up, V, Vp = _prep(u, up, V, Vp)
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q)
    M = np.zeros((4, 4))
    L = np.zeros((4, 4))
    J, st = _accumulate(u, up, V, Vp, q, M, L)
    return float(J) if st == _OK else float("inf")


def fns_matrices(u, up, V, Vp, q):
    """(M, L, J) of (D6) at the unit quaternion q, in the caller's units (no rescaling)."""
    u = np.ascontiguousarray(u, dtype=np.float64)
    up = np.ascontiguousarray(up, dtype=np.float64)
    V = np.ascontiguousarray(V, dtype=np.float64)
    Vp = np.ascontiguousarray(Vp, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q)
    M = np.zeros((4, 4))
    L = np.zeros((4, 4))
    J, st = _accumulate(u, up, V, Vp, q, M, L)
    if st != _OK:
        raise np.linalg.LinAlgError("a weight matrix R V R^T + V' is singular at this q")
    return M, L, float(J)


def fns_rotation(u, up, V, Vp, *, q0=None, max_iter=100, tol=1e-12, reweight_tol=1e-2):
    """ML rotation R minimising J(R) (module docstring) by FNS on the quaternion.

    Parameters
    ----------
    u, up : (N, 3) float64 arrays, source and destination points (already centred/scaled).
    V, Vp : (N, 3, 3) float64 arrays, their (normalised) covariances.
    q0 : optional initial quaternion (scalar first).  Default: the unweighted (isotropic,
        Horn) solution.  FNS does not need a good start; q0=(1, 0, 0, 0) works as well.
    max_iter : maximum number of iterations (eigen-solves), reweighting steps included.
    tol : stop when |q_new - q_old| < tol (after aligning the sign of q_new with q_old), or
        when |q_new - q_old| is below the rounding error of the eigenvector (message says so).
    reweight_tol : FNS proper is preceded by iterative reweighting (X = M, no L term) until
        |Δq| < reweight_tol (at most 20 steps); this makes far starts safe.  0 disables it
        (pure FNS from the start).  It does not change the solution, only the path.

    Returns
    -------
    (R, iterations, converged, message): R a (3, 3) proper rotation; iterations the number of
    eigen-solves performed; converged True only if the stopping rule fired and the smallest
    eigenvalue of X is isolated; message says why the iteration stopped.  When it did not
    converge, R is the iterate with the smallest J seen.  No input validation is done here.
    """
    u, up, V, Vp = _prep(u, up, V, Vp)
    if not (np.isfinite(u).all() and np.isfinite(up).all() and np.isfinite(V).all()
            and np.isfinite(Vp).all()):
        return np.eye(3), 0, False, "non-finite input data (NaN or Inf); nothing computed"
    if q0 is None:
        qi = np.array([1.0, 0.0, 0.0, 0.0])
        use_init = False
    else:
        qi = np.asarray(q0, dtype=np.float64).reshape(4).copy()
        use_init = True
        if not (np.all(np.isfinite(qi)) and np.linalg.norm(qi) > 0):
            return np.eye(3), 0, False, "invalid initial quaternion q0 (zero or non-finite)"
    q, it, n_rw, st, dq, J, best_q, best_J, floor, mu = _fns_kernel(
        u, up, V, Vp, qi, use_init, int(max_iter), float(tol), float(reweight_tol), 20)
    it = int(it)
    path = f"{it} iterations ({n_rw} reweighting + {it - n_rw} FNS"
    path += ")" if mu == 1.0 else f", step factor reduced to {mu:g})"
    if st == _OK:
        q = _canonical_sign(q / np.linalg.norm(q))
        if dq < tol:
            msg = f"converged: |Δq| = {dq:.1e} < tol = {tol:.1e} after {path}"
        else:
            msg = (f"converged at rounding level: |Δq| = {dq:.1e} is below the eigenvector's "
                   f"rounding error {floor:.1e} (tol = {tol:.1e} not reachable) after {path}")
        return _quat_to_matrix(q), it, True, msg
    if st == _MAXITER:
        msg = (f"maximum number of iterations ({max_iter}) reached; last |Δq| = {dq:.1e}; "
               f"returning the iterate with the smallest J ({best_J:.6g}; J at the last "
               f"iterate {J:.6g})")
        q = best_q
    elif st == _SINGULAR:
        msg = (f"weight matrix singular at iteration {it}: R V_a R^T + V'_a is not positive "
               "definite for some point at the current rotation")
        q = best_q if np.isfinite(best_J) else q
    elif st == _NONFINITE:
        msg = f"numerical failure: non-finite FNS matrix at iteration {it}"
        q = best_q if np.isfinite(best_J) else q
    elif st == _DEGENERATE:
        msg = ("degenerate: |Δq| < tol but the smallest eigenvalue of X is not isolated; "
               "the rotation is not determined by the data (e.g. collinear or too few points)")
    else:  # pragma: no cover
        msg = f"unknown kernel status {st}"
    q = np.asarray(q)
    if not (np.all(np.isfinite(q)) and np.linalg.norm(q) > 0):
        return np.eye(3), it, False, msg + "; no finite iterate, returning the identity"
    q = _canonical_sign(q / np.linalg.norm(q))
    return _quat_to_matrix(q), it, False, msg


# --------------------------------------------------------------------------------------------
# reproducible iteration-count table (docs/method2.md):  python -m sim3fit._fns
# --------------------------------------------------------------------------------------------


def _random_rotation(rng, angle=None):
    from scipy.spatial.transform import Rotation

    if angle is None:
        return Rotation.random(random_state=rng).as_matrix()
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(angle * axis).as_matrix()


def _random_cov(rng, n, cond):
    """n random SPD 3x3 matrices with eigenvalues log-uniform in [1/cond, 1] (max exactly 1)."""
    from scipy.spatial.transform import Rotation

    Q = Rotation.random(n, random_state=rng).as_matrix()
    lam = np.exp(rng.uniform(-np.log(cond), 0.0, size=(n, 3)))
    lam[:, 0] = 1.0
    lam[:, 2] = 1.0 / cond
    return np.einsum("nij,nj,nkj->nik", Q, lam, Q)


def _random_problem(rng, n, angle=None, cond=10.0, sigma=0.01, exact_src=False):
    R = _random_rotation(rng, angle)
    x = rng.normal(size=(n, 3))
    V = np.zeros((n, 3, 3)) if exact_src else _random_cov(rng, n, cond)
    Vp = _random_cov(rng, n, cond)
    def noise(C):
        # sample N(0, sigma^2 C) by the eigen-decomposition (C may be singular)
        w, E = np.linalg.eigh(C)
        z = rng.normal(size=(n, 3)) * np.sqrt(np.clip(w, 0, None))
        return sigma * np.einsum("nij,nj->ni", E, z)
    u = x + noise(V)
    up = x @ R.T + noise(Vp)
    return u, up, V, Vp, R


def _table(n_per_category=125, seed=20110601):
    rng = np.random.default_rng(seed)
    cats = [
        ("random R, cond 10, σ=0.01", dict(angle=None, cond=10.0, sigma=0.01)),
        ("small angle 1e-3 rad", dict(angle=1e-3, cond=10.0, sigma=0.01)),
        ("near 180° (π − 1e-6)", dict(angle=np.pi - 1e-6, cond=10.0, sigma=0.01)),
        ("random R, cond 1e4", dict(angle=None, cond=1e4, sigma=0.01)),
        ("random R, cond 1e4, σ=0.1", dict(angle=None, cond=1e4, sigma=0.1)),
        ("one set exact (V = 0), cond 1e3", dict(angle=None, cond=1e3, sigma=0.01, exact_src=True)),
        ("nearly exact, σ=1e-9, cond 1e3", dict(angle=None, cond=1e3, sigma=1e-9)),
        ("N = 3, cond 100, σ=0.01", dict(angle=None, cond=100.0, sigma=0.01, n=(3, 4))),
        ("stress: N = 3..10, cond 1e4, σ=0.3", dict(angle=None, cond=1e4, sigma=0.3, n=(3, 11))),
    ]
    rows = []
    for name, kw in cats:
        kw = dict(kw)
        nrange = kw.pop("n", (3, 201))
        its = {"isotropic": [], "identity": [], "LM": []}
        fails = {"isotropic": 0, "identity": 0, "LM": 0}
        relaxed = {"isotropic": 0, "identity": 0, "LM": 0}
        worst = 0.0  # largest FNS–LM rotation difference where both converged (radians)
        for _ in range(n_per_category):
            n = int(rng.integers(*nrange))
            u, up, V, Vp, _R = _random_problem(rng, n, **kw)
            R_fns = None
            for start, q0 in (("isotropic", None), ("identity", (1.0, 0.0, 0.0, 0.0))):
                R, it, ok, msg = fns_rotation(u, up, V, Vp, q0=q0)
                its[start].append(it)
                fails[start] += not ok
                relaxed[start] += "step factor reduced" in msg
                if start == "isotropic" and ok:
                    R_fns = R
            # the same problem by the rotation-only LM of Method 3 (sim3fit.fit_rotation)
            from .fit import fit_rotation
            from .transform import rotation_angle

            lm = fit_rotation(u, up, V, Vp, solver="lm")
            its["LM"].append(lm.iterations)
            fails["LM"] += not lm.converged
            if lm.converged and R_fns is not None:
                worst = max(worst, rotation_angle(R_fns @ lm.R.T))
        rows.append((name, its, fails, relaxed, worst))
    return rows


def _main():  # pragma: no cover - exercised by hand / docs
    import time

    t0 = time.perf_counter()
    rows = _table()
    print("| category | solver (start) | runs | not converged | relaxed (μ < 1) | iterations: min | median | mean | max | max FNS–LM difference [rad] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    total = 0
    for name, its, fails, relaxed, worst in rows:
        for start in ("isotropic", "identity", "LM"):
            a = np.asarray(its[start])
            total += a.size
            label = "LM (SVD start)" if start == "LM" else f"FNS ({start})"
            diff = f"{worst:.1e}" if start == "LM" else ""
            print(f"| {name} | {label} | {a.size} | {fails[start]} | {relaxed[start] if start != 'LM' else ''} | "
                  f"{a.min()} | {np.median(a):g} | {a.mean():.2f} | {a.max()} | {diff} |")
    print(f"\n{total} runs on {total // 3} problems in {time.perf_counter() - t0:.1f} s "
          "(seed 20110601, max_iter 100, FNS tol 1e-12, LM to machine precision)")


if __name__ == "__main__":  # pragma: no cover
    _main()
