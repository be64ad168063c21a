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
    _M, _L, J, st = _core.fns_accumulate(u, up, V, Vp, q)
    return float(J) if st == _OK else float("inf")


def fns_matrices(u, up, V, Vp, q):
    """(M, L, J) of (D6) at the unit quaternion q, in the caller's units (no rescaling)."""
    u = np.ascontiguousarray(u, dtype=np.float64)
    up = np.ascontiguousarray(up, dtype=np.float64)
    V = np.ascontiguousarray(V, dtype=np.float64)
    Vp = np.ascontiguousarray(Vp, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q)
    M, L, J, st = _core.fns_accumulate(u, up, V, Vp, q)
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
    q, it, n_rw, st, dq, J, best_q, best_J, floor, mu = _core.fns_kernel(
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
        return _core.fns_quat_to_matrix(q), it, True, msg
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
    return _core.fns_quat_to_matrix(q), it, False, msg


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
