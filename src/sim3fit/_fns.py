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

The iteration-count table of docs/method2.md is reproduced by ``python docs/method2_table.py``.
"""

from __future__ import annotations

import numpy as np

from . import _core

__all__ = ["fns_rotation", "fns_cost", "fns_matrices", "quat_to_matrix", "matrix_to_quat"]

# status codes of the compiled FNS (cpp/include/sim3fit/fns.hpp)
_OK = _core.FNS_OK
_MAXITER = _core.FNS_MAXITER
_SINGULAR = _core.FNS_SINGULAR
_NONFINITE = _core.FNS_NONFINITE
_DEGENERATE = _core.FNS_DEGENERATE

# The per-point pass (D2)-(D6), the 4x4 eigen-solves and the whole iteration (D7)-(D10) are C++:
# cpp/include/sim3fit/fns.hpp, bound in cpp/bindings/fns.cpp as _core.fns_accumulate,
# _core.fns_kernel and _core.fns_quat_to_matrix (all release the GIL).


# --------------------------------------------------------------------------------------------
# Python layer
# --------------------------------------------------------------------------------------------


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of the quaternion q = (q0, q1, q2, q3) (scalar first; normalised here)."""
    q = np.asarray(q, dtype=np.float64)
    return _core.fns_quat_to_matrix(q / np.linalg.norm(q))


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
    at = _core.fns_accumulate(u, up, V, Vp, q)
    return float(at["cost"]) if at["status"] == _OK else float("inf")


def fns_matrices(u, up, V, Vp, q):
    """(M, L, J) of (D6) at the unit quaternion q, in the caller's units (no rescaling)."""
    u = np.ascontiguousarray(u, dtype=np.float64)
    up = np.ascontiguousarray(up, dtype=np.float64)
    V = np.ascontiguousarray(V, dtype=np.float64)
    Vp = np.ascontiguousarray(Vp, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q)
    at = _core.fns_accumulate(u, up, V, Vp, q)
    if at["status"] != _OK:
        raise np.linalg.LinAlgError("a weight matrix R V R^T + V' is singular at this q")
    return at["M"], at["L"], float(at["cost"])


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
    run = _core.fns_kernel(u, up, V, Vp, qi, use_init, int(max_iter), float(tol), float(reweight_tol), 20)
    converged, msg = fns_outcome(run, tol, max_iter)
    q = run.q if run.status in (_OK, _DEGENERATE) else (
        run.best_q if run.status == _MAXITER or np.isfinite(run.best_cost) else run.q)
    q = np.asarray(q)
    if not (np.all(np.isfinite(q)) and np.linalg.norm(q) > 0):
        return np.eye(3), int(run.iterations), False, msg + "; no finite iterate, returning the identity"
    q = _canonical_sign(q / np.linalg.norm(q))
    return _core.fns_quat_to_matrix(q), int(run.iterations), converged, msg


def fns_outcome(run, tol=1e-12, max_iter=100):
    """(converged, message) of an FNS run as the core returns it (sim3fit._core.fns_kernel, and
    the FNS part of fit_ml_rotation and fit_rotation); the rotation it stands for is its last
    iterate when converged or degenerate, else the iterate of lowest J."""
    it, n_rw, st, dq, J, best_J, floor, mu = (int(run.iterations), run.reweighting, run.status, run.dq, run.cost,
                                              run.best_cost, run.floor, run.mu)
    path = f"{it} iterations ({n_rw} reweighting + {it - n_rw} FNS"
    path += ")" if mu == 1.0 else f", step factor reduced to {mu:g})"
    if st == _OK:
        if dq < tol:
            return True, f"converged: |Δq| = {dq:.1e} < tol = {tol:.1e} after {path}"
        return True, (f"converged at rounding level: |Δq| = {dq:.1e} is below the eigenvector's "
                      f"rounding error {floor:.1e} (tol = {tol:.1e} not reachable) after {path}")
    if st == _MAXITER:
        return False, (f"maximum number of iterations ({max_iter}) reached; last |Δq| = {dq:.1e}; "
                       f"returning the iterate with the smallest J ({best_J:.6g}; J at the last "
                       f"iterate {J:.6g})")
    if st == _SINGULAR:
        return False, (f"weight matrix singular at iteration {it}: R V_a R^T + V'_a is not positive "
                       "definite for some point at the current rotation")
    if st == _NONFINITE:
        return False, f"numerical failure: non-finite FNS matrix at iteration {it}"
    if st == _DEGENERATE:
        return False, ("degenerate: |Δq| < tol but the smallest eigenvalue of X is not isolated; "
                       "the rotation is not determined by the data (e.g. collinear or too few points)")
    return False, f"unknown kernel status {st}"  # pragma: no cover
