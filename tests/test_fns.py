"""Tests of Method 2: the ML rotation by FNS on quaternions (sim3fit._fns).

Everything the FNS code computes is checked against something computed another way:
J(q) against J(R) evaluated directly from its definition, the compiled accumulation against a
slow numpy twin built from a generic quaternion product and a numerical rank-3 pseudo-inverse,
the FNS rotation against a generic optimiser (scipy BFGS on a rotation vector) and against
central-difference gradients, and the isotropic case against an SVD (Kabsch) solution.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from sim3fit._fns import fns_cost, fns_matrices, fns_rotation, matrix_to_quat, quat_to_matrix

EPS = np.finfo(float).eps


# ---------------------------------------------------------------------------------------------
# independent reference implementations (numpy / scipy only)
# ---------------------------------------------------------------------------------------------


def J_direct(u, up, V, Vp, R):
    """J(R) = 1/2 sum (u' - R u)^T (R V R^T + V')^{-1} (u' - R u), straight from the definition."""
    e = up - u @ R.T
    S = np.einsum("ij,njk,lk->nil", R, V, R) + Vp
    return 0.5 * float(np.einsum("ni,ni->", e, np.linalg.solve(S, e[..., None])[..., 0]))


def J_rounding(u, up, V, Vp, R):
    """First-order bound on the floating-point error of evaluating J_direct at R.

    e = u' - R u carries an error of a few eps (|u| + |u'|) per component, and
    dJ = sum (S^{-1} e)^T de.  This is what 'equal' can mean for J at nearly exact data."""
    e = up - u @ R.T
    S = np.einsum("ij,njk,lk->nil", R, V, R) + Vp
    g = np.linalg.solve(S, e[..., None])[..., 0]
    mag = np.linalg.norm(u, axis=1) + np.linalg.norm(up, axis=1)
    return 8 * EPS * float(np.sum(np.linalg.norm(g, axis=1) * mag))


def rot(omega):
    return Rotation.from_rotvec(omega).as_matrix()


def angle_between(R1, R2):
    return float(np.linalg.norm(Rotation.from_matrix(R1 @ R2.T).as_rotvec()))


def scipy_quat_matrix(q):
    """Our scalar-first q -> scipy's scalar-last convention."""
    q = np.asarray(q, float)
    return Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()


def kabsch(u, up, w=None):
    """argmin_R sum w |u' - R u|^2 by the SVD, det(R) = +1 enforced."""
    w = np.ones(len(u)) if w is None else w
    C = (up * w[:, None]).T @ u
    U, _, Vt = np.linalg.svd(C)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def gauss_newton_hessian(u, up, V, Vp, R):
    """H = sum A^T S^{-1} A with A = d(u' - exp([w]x) R u)/dw = [R u]x (weights frozen)."""
    Ru = u @ R.T
    S = np.einsum("ij,njk,lk->nil", R, V, R) + Vp
    A = np.zeros((len(u), 3, 3))
    A[:, 0, 1], A[:, 0, 2] = -Ru[:, 2], Ru[:, 1]
    A[:, 1, 0], A[:, 1, 2] = Ru[:, 2], -Ru[:, 0]
    A[:, 2, 0], A[:, 2, 1] = -Ru[:, 1], Ru[:, 0]
    return np.einsum("nki,nkl,nlj->ij", A, np.linalg.inv(S), A)


def fd_gradient(u, up, V, Vp, R, h):
    """Central-difference gradient of J under the left perturbation R <- exp([w]x) R."""
    g = np.zeros(3)
    for i in range(3):
        d = np.zeros(3)
        d[i] = h
        g[i] = (J_direct(u, up, V, Vp, rot(d) @ R) - J_direct(u, up, V, Vp, rot(-d) @ R)) / (2 * h)
    return g


def polish(u, up, V, Vp, R0):
    """Generic optimiser: BFGS (central-difference gradients) over w in R = exp([w]x) R0,
    restarted once from its own result."""
    R = R0
    for _ in range(2):
        Rs = R
        res = minimize(lambda w: J_direct(u, up, V, Vp, rot(w) @ Rs), np.zeros(3), method="BFGS",
                       jac="3-point",
                       options=dict(gtol=1e-9 * max(1.0, J_direct(u, up, V, Vp, Rs)), maxiter=500))
        R = rot(res.x) @ Rs
    return R, J_direct(u, up, V, Vp, R)


def random_cov(rng, n, cond):
    """SPD matrices with eigenvalues in [1/cond, 1] (both ends attained), random orientation."""
    Q = Rotation.random(n, random_state=rng).as_matrix()
    lam = np.exp(rng.uniform(-np.log(cond), 0.0, size=(n, 3)))
    lam[:, 0], lam[:, 2] = 1.0, 1.0 / cond
    return np.einsum("nij,nj,nkj->nik", Q, lam, Q)


def make_problem(rng, n, angle=None, cond=10.0, sigma=0.01, exact="none"):
    """Points x ~ N(0, I); u = x + noise(V), u' = R x + noise(V'); `exact` in none/src/dst."""
    if angle is None:
        R = Rotation.random(random_state=rng).as_matrix()
    else:
        axis = rng.normal(size=3)
        R = rot(angle * axis / np.linalg.norm(axis))
    x = rng.normal(size=(n, 3))
    V = np.zeros((n, 3, 3)) if exact == "src" else random_cov(rng, n, cond)
    Vp = np.zeros((n, 3, 3)) if exact == "dst" else random_cov(rng, n, cond)

    def noise(C):
        w, E = np.linalg.eigh(C)
        z = rng.normal(size=(n, 3)) * np.sqrt(np.clip(w, 0.0, None))
        return sigma * np.einsum("nij,nj->ni", E, z)

    return x + noise(V), x @ R.T + noise(Vp), V, Vp, R


# ---------------------------------------------------------------------------------------------
# quaternion convention and J(q) == J(R)
# ---------------------------------------------------------------------------------------------


def test_quaternion_convention_matches_scipy():
    rng = np.random.default_rng(1)
    qs = list(rng.normal(size=(50, 4)))
    qs += [np.array([1.0, 0, 0, 0]), np.array([0.0, 1, 0, 0]), np.array([1e-9, 0.6, 0, 0.8])]
    for q in qs:
        q = q / np.linalg.norm(q)
        R = quat_to_matrix(q)
        np.testing.assert_allclose(R, scipy_quat_matrix(q), atol=2e-15)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) > 0
        # round trip with the canonical sign q0 >= 0
        qq = matrix_to_quat(R)
        assert qq[0] >= 0
        assert abs(abs(qq @ q) - 1) < 1e-14


@pytest.mark.parametrize("cond", [1.0, 1e2, 1e4])
@pytest.mark.parametrize("exact", ["none", "src", "dst"])
def test_cost_quaternion_equals_cost_rotation(cond, exact):
    """J(q) of the quaternion formulation (D4) equals J(R(q)) from the definition, at arbitrary
    q (not only at the solution), including q0 ~ 0 (rotations by ~180 degrees)."""
    rng = np.random.default_rng(int(cond) + len(exact))
    u, up, V, Vp, _ = make_problem(rng, 40, cond=cond, sigma=0.3, exact=exact)
    qs = list(rng.normal(size=(20, 4))) + [np.array([1e-7, 0.3, -0.4, 0.5]), np.array([1.0, 0, 0, 0])]
    for q in qs:
        q = q / np.linalg.norm(q)
        Jq = fns_cost(u, up, V, Vp, q)
        JR = J_direct(u, up, V, Vp, scipy_quat_matrix(q))
        # both evaluations carry rounding errors of order cond(S) * eps (2e-12 at cond 1e4)
        assert Jq == pytest.approx(JR, rel=1e-11), (q, Jq, JR)
        # sign and scale of q do not matter (J homogeneous of degree 0)
        assert fns_cost(u, up, V, Vp, -3.7 * q) == pytest.approx(Jq, rel=1e-11)


# ---------------------------------------------------------------------------------------------
# numpy twin of the compiled accumulation
# ---------------------------------------------------------------------------------------------


def qmul(p, q):
    """Hamilton product, scalar first."""
    p0, pv, q0, qv = p[0], p[1:], q[0], q[1:]
    return np.concatenate([[p0 * q0 - pv @ qv], p0 * qv + q0 * pv + np.cross(pv, qv)])


def pure(x):
    return np.concatenate([[0.0], x])


def twin_matrices(u, up, V, Vp, q):
    """Slow, literal version of (D2)-(D6).

    xi^(k) = rows of the 4x4 matrix Xi with Xi q = q o u - u' o q (built column by column from
    the generic product); V0[xi^(k), xi^(l)] from the linearity of Xi in z = (u, u');
    V^(kl)(q) = (q, V0[xi^(k), xi^(l)] q); W = its rank-3 pseudo-inverse by eigen-decomposition;
    M = sum W^(kl) xi^(k) xi^(l)^T;  L = sum v_k v_l V0[xi^(k), xi^(l)], v = W c."""
    q = q / np.linalg.norm(q)
    I4 = np.eye(4)

    def Xi_of(a, b):
        return np.column_stack([qmul(I4[j], pure(a)) - qmul(pure(b), I4[j]) for j in range(4)])

    M = np.zeros((4, 4))
    L = np.zeros((4, 4))
    J = 0.0
    for a in range(len(u)):
        Xi = Xi_of(u[a], up[a])
        # G[k][:, m] = d xi^(k) / d z_m  (exact: Xi is linear in z)
        Z = np.eye(6)
        D = [Xi_of(Z[m, :3], Z[m, 3:]) for m in range(6)]
        G = [np.column_stack([D[m][k] for m in range(6)]) for k in range(4)]  # 4 x 6 each
        Sz = np.zeros((6, 6))
        Sz[:3, :3], Sz[3:, 3:] = V[a], Vp[a]
        V0 = [[G[k] @ Sz @ G[l].T for l in range(4)] for k in range(4)]
        Vq = np.array([[q @ V0[k][l] @ q for l in range(4)] for k in range(4)])
        w, E = np.linalg.eigh(Vq)
        # rank 3: drop the eigenvalue closest to zero (it belongs to the direction q)
        keep = np.argsort(np.abs(w))[1:]
        W = sum(np.outer(E[:, i], E[:, i]) / w[i] for i in keep)
        c = Xi @ q
        v = W @ c
        J += 0.5 * c @ W @ c
        M += sum(W[k, l] * np.outer(Xi[k], Xi[l]) for k in range(4) for l in range(4))
        L += sum(v[k] * v[l] * V0[k][l] for k in range(4) for l in range(4))
    return M, L, J


@pytest.mark.parametrize("exact", ["none", "src"])
def test_compiled_accumulation_matches_numpy_twin(exact):
    rng = np.random.default_rng(7)
    u, up, V, Vp, R = make_problem(rng, 12, cond=1e3, sigma=0.2, exact=exact)
    for q in [matrix_to_quat(R), rng.normal(size=4), np.array([1e-8, 1.0, 2.0, -1.0])]:
        q = q / np.linalg.norm(q)
        M, L, J = fns_matrices(u, up, V, Vp, q)
        Mt, Lt, Jt = twin_matrices(u, up, V, Vp, q)
        assert J == pytest.approx(Jt, rel=1e-10)
        np.testing.assert_allclose(M, Mt, rtol=0, atol=1e-10 * np.abs(Mt).max())
        np.testing.assert_allclose(L, Lt, rtol=0, atol=1e-10 * np.abs(Lt).max())
        np.testing.assert_allclose(M, M.T, atol=1e-12 * np.abs(M).max())


def test_gradient_is_X_q_and_q_X_q_is_zero():
    """(D6): grad_q J = (M - L) q for the degree-0 homogeneous J(q) on R^4 (central differences of
    J_direct(R(q/|q|))), and (q, X q) = 0 identically, so Xq = lambda q forces lambda = 0."""
    rng = np.random.default_rng(3)
    u, up, V, Vp, _ = make_problem(rng, 25, cond=1e2, sigma=0.3)
    for q in rng.normal(size=(5, 4)):
        q = q / np.linalg.norm(q)
        M, L, J = fns_matrices(u, up, V, Vp, q)
        X = M - L
        assert abs(q @ X @ q) <= 1e-12 * np.abs(X).max()
        h = 1e-6
        g = np.array([(J_direct(u, up, V, Vp, scipy_quat_matrix(q + h * e))
                       - J_direct(u, up, V, Vp, scipy_quat_matrix(q - h * e))) / (2 * h)
                      for e in np.eye(4)])
        np.testing.assert_allclose(X @ q, g, rtol=0, atol=1e-6 * np.abs(g).max())
        # and M alone is not the gradient (L matters): guard against a vacuous test
        assert np.abs(M @ q - g).max() > 1e-3 * np.abs(g).max()
        # chain rule to the left perturbation R <- exp([w]x) R:  dq = (0, w/2) o q, so
        # dJ/dw_i = (X q, (0, e_i) o q) / 2
        Rq = np.column_stack([qmul(pure(e), q) for e in np.eye(3)])
        g_w = fd_gradient(u, up, V, Vp, scipy_quat_matrix(q), h=1e-6)
        np.testing.assert_allclose(0.5 * Rq.T @ X @ q, g_w, rtol=0, atol=1e-6 * np.abs(g_w).max())


# ---------------------------------------------------------------------------------------------
# FNS against a generic optimiser and finite differences
# ---------------------------------------------------------------------------------------------

CASES = []
_rng = np.random.default_rng(2011)
for _n in (3, 4, 10, 60, 200):
    for _angle in (None, 1e-6, 0.3, np.pi - 1e-3, np.pi - 1e-6):
        for _cond, _exact in ((10.0, "none"), (1e4, "none"), (1e3, "src"), (1e4, "dst")):
            CASES.append((_n, _angle, _cond, _exact, 0.02))
# nearly exact data and larger noise
for _n in (3, 30, 200):
    CASES.append((_n, None, 1e3, "none", 1e-8))
    CASES.append((_n, np.pi - 1e-6, 1e4, "src", 1e-8))
    CASES.append((_n, None, 1e2, "none", 0.1))
# keep the file fast: a seeded subsample of the grid
_idx = _rng.choice(len(CASES) - 9, size=31, replace=False)
CASES = [CASES[i] for i in sorted(_idx)] + CASES[-9:]
CASES = [(k,) + c for k, c in enumerate(CASES)]  # the index seeds the case (reproducible)


def newton_mahalanobis(u, up, V, Vp, R):
    """sqrt(g^T H^-1 g) for the central-difference gradient g at R: the length of the Newton step
    in units of the rotation's standard deviation (H^-1 is its covariance to first order).

    The FD step is 1e-2 standard deviations (at most 1e-4 rad), so truncation is negligible."""
    H = gauss_newton_hessian(u, up, V, Vp, R)
    sd = np.sqrt(np.linalg.eigvalsh(np.linalg.inv(H)).max())
    g = fd_gradient(u, up, V, Vp, R, h=min(1e-4, 1e-2 * sd))
    return float(np.sqrt(g @ np.linalg.solve(H, g))), sd


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c[0]}-n{c[1]}-a{c[2]}-c{c[3]:g}-{c[4]}-s{c[5]:g}")
def test_fns_is_the_ml_rotation(case):
    k, n, angle, cond, exact, sigma = case
    rng = np.random.default_rng(1000 + k)
    u, up, V, Vp, Rtrue = make_problem(rng, n, angle=angle, cond=cond, sigma=sigma, exact=exact)
    R, it, ok, msg = fns_rotation(u, up, V, Vp)
    assert ok, msg
    assert isinstance(it, int) and isinstance(ok, bool) and isinstance(msg, str)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-13)
    J_fns = J_direct(u, up, V, Vp, R)

    # generic optimiser from the FNS result and from other starts
    starts = [R, np.eye(3), Rtrue, kabsch(u, up)] + [Rotation.random(random_state=rng).as_matrix()
                                                     for _ in range(2)]
    results = [polish(u, up, V, Vp, R0) for R0 in starts]
    R_opt, J_opt = min(results, key=lambda t: t[1])
    floor = J_rounding(u, up, V, Vp, R) + J_rounding(u, up, V, Vp, R_opt)
    assert J_fns <= J_opt * (1 + 1e-10) + floor, (J_fns, J_opt, floor)

    # stationarity: the Newton step computed from central differences is negligible compared
    # with the statistical uncertainty of the rotation, and the optimiser does not move FNS
    m, sd = newton_mahalanobis(u, up, V, Vp, R)
    assert m < 1e-4, (m, sd)
    assert angle_between(results[0][0], R) < 1e-4 * sd + 1e-13

    # the same criterion rejects a rotation 1e-2 standard deviations away (the test can fail)
    axis = rng.normal(size=3)
    R_bad = rot(1e-2 * sd * axis / np.linalg.norm(axis)) @ R
    assert newton_mahalanobis(u, up, V, Vp, R_bad)[0] > 1e-3


# ---------------------------------------------------------------------------------------------
# special cases with known answers
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4, 1.0, 2.5, np.pi - 1e-3, np.pi - 1e-6, np.pi])
@pytest.mark.parametrize("exact", ["none", "src", "dst"])
def test_noise_free_data_exact_recovery(angle, exact):
    rng = np.random.default_rng(int(1e3 * angle) + len(exact))
    u, up, V, Vp, Rtrue = make_problem(rng, 15, angle=angle, cond=1e4, sigma=0.0, exact=exact)
    for q0 in (None, (1.0, 0.0, 0.0, 0.0)):
        R, it, ok, msg = fns_rotation(u, up, V, Vp, q0=q0)
        assert ok, msg
        assert angle_between(R, Rtrue) <= 1e-9


def test_isotropic_equal_covariances_give_kabsch():
    rng = np.random.default_rng(11)
    for n, angle in [(3, None), (10, np.pi - 1e-6), (100, None), (50, 1e-5)]:
        u, up, _, _, _ = make_problem(rng, n, angle=angle, sigma=0.1)
        I = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        R_k = kabsch(u, up)
        for q0 in (None, (1.0, 0.0, 0.0, 0.0)):
            R, it, ok, msg = fns_rotation(u, up, I, I, q0=q0)
            assert ok, msg
            assert angle_between(R, R_k) <= 1e-12
        # per-point isotropic covariances s_a^2 I on both sides: weighted Kabsch, weights 1/s_a^2
        s2 = np.exp(rng.uniform(-3, 3, size=n))
        Vs = s2[:, None, None] * I
        R, it, ok, msg = fns_rotation(u, up, Vs, Vs)
        assert ok, msg
        assert angle_between(R, kabsch(u, up, 1.0 / s2)) <= 1e-12


def test_reflection_like_data_still_returns_a_rotation():
    """Data generated by a reflection: Kabsch needs its det correction; FNS works on unit
    quaternions and returns a proper rotation that must be the isotropic ML one."""
    rng = np.random.default_rng(5)
    u = rng.normal(size=(20, 3))
    up = u * np.array([1.0, 1.0, -1.0])
    I = np.broadcast_to(np.eye(3), (20, 3, 3)).copy()
    R, it, ok, msg = fns_rotation(u, up, I, I)
    assert ok, msg
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert J_direct(u, up, I, I, R) <= J_direct(u, up, I, I, kabsch(u, up)) * (1 + 1e-12)


def test_converges_from_identity_across_angles(capsys):
    """FNS needs no good start: from q = (1, 0, 0, 0) it converges for angles over [0, pi] and
    lands on the same rotation as from the default (isotropic) start."""
    rng = np.random.default_rng(99)
    angles = list(np.linspace(0.0, np.pi, 13)) + [np.pi - 1e-6, 1e-6]
    counts = []
    for angle in angles:
        for cond in (1.0, 1e2, 1e4):
            u, up, V, Vp, _ = make_problem(rng, 30, angle=angle, cond=cond, sigma=0.02)
            R1, it1, ok1, msg1 = fns_rotation(u, up, V, Vp, q0=(1.0, 0.0, 0.0, 0.0))
            R2, it2, ok2, msg2 = fns_rotation(u, up, V, Vp)
            assert ok1, msg1
            assert ok2, msg2
            assert angle_between(R1, R2) < 1e-10
            counts.append((angle, cond, it1, it2))
    its = np.array([c[2] for c in counts])
    with capsys.disabled():
        print(f"\nFNS iterations from the identity over {len(counts)} problems: "
              f"min {its.min()}, median {np.median(its):g}, max {its.max()}")
    assert its.max() <= 25


def test_pure_fns_without_reweighting_same_solution():
    """The reweighting warm-up only changes the path: pure FNS (reweight_tol=0) from the
    default start reaches the same rotation on a well-posed problem."""
    rng = np.random.default_rng(4)
    u, up, V, Vp, _ = make_problem(rng, 40, cond=1e2, sigma=0.02)
    R1, _, ok1, m1 = fns_rotation(u, up, V, Vp)
    R2, _, ok2, m2 = fns_rotation(u, up, V, Vp, reweight_tol=0.0)
    assert ok1 and ok2, (m1, m2)
    assert "0 reweighting" in m2
    assert angle_between(R1, R2) < 1e-11


def test_fixed_point_satisfies_X_q_zero():
    rng = np.random.default_rng(8)
    u, up, V, Vp, _ = make_problem(rng, 30, cond=1e3, sigma=0.05)
    R, _, ok, msg = fns_rotation(u, up, V, Vp)
    assert ok, msg
    q = matrix_to_quat(R)
    M, L, _ = fns_matrices(u, up, V, Vp, q)
    X = M - L
    w = np.linalg.eigvalsh(X)
    assert np.abs(X @ q).max() <= 1e-11 * np.abs(w).max()
    # the solution's eigenvalue 0 is the smallest and isolated (X positive semi-definite)
    assert w[0] == pytest.approx(0.0, abs=1e-11 * w[-1])
    assert w[1] > 1e-6 * w[-1]


# ---------------------------------------------------------------------------------------------
# reporting of trouble: never a silent NaN
# ---------------------------------------------------------------------------------------------


def _assert_rotation(R):
    assert np.all(np.isfinite(R))
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) > 0


def test_singular_weights_reported():
    rng = np.random.default_rng(2)
    u, up, _, _, _ = make_problem(rng, 10, sigma=0.0)
    Z = np.zeros((10, 3, 3))
    R, it, ok, msg = fns_rotation(u, up, Z, Z)
    assert not ok and "singular" in msg
    _assert_rotation(R)


def test_nonfinite_input_reported():
    rng = np.random.default_rng(21)
    u, up, V, Vp, _ = make_problem(rng, 10)
    V[3, 1, 1] = np.nan
    R, it, ok, msg = fns_rotation(u, up, V, Vp)
    assert not ok and "non-finite" in msg
    _assert_rotation(R)


def test_degenerate_configuration_reported():
    rng = np.random.default_rng(6)
    x = np.outer(rng.normal(size=8), [1.0, 2.0, -0.5])  # collinear: rotation about the line free
    R0 = Rotation.random(random_state=rng).as_matrix()
    V = random_cov(rng, 8, 10.0)
    Vp = random_cov(rng, 8, 10.0)
    R, it, ok, msg = fns_rotation(x, x @ R0.T, V, Vp)
    assert not ok and "degenerate" in msg
    _assert_rotation(R)


def test_max_iter_reported():
    rng = np.random.default_rng(12)
    u, up, V, Vp, _ = make_problem(rng, 30, cond=1e4, sigma=0.05)
    R, it, ok, msg = fns_rotation(u, up, V, Vp, max_iter=2)
    assert not ok and it == 2
    assert "maximum number of iterations (2)" in msg
    _assert_rotation(R)


def test_scale_invariance():
    """Coordinates in km or in micrometres: same rotation (J invariant under joint scaling)."""
    rng = np.random.default_rng(13)
    u, up, V, Vp, _ = make_problem(rng, 25, cond=1e3, sigma=0.05)
    R1, _, ok1, _ = fns_rotation(u, up, V, Vp)
    for k in (1e-6, 3.0, 7e5):
        R2, _, ok2, msg = fns_rotation(k * u, k * up, k * k * V, k * k * Vp)
        assert ok1 and ok2, msg
        assert angle_between(R1, R2) < 1e-12


# ---------------------------------------------------------------------------------------------
# the compiled core (sim3fit._core, cpp/include/sim3fit/fns.hpp) called directly
# ---------------------------------------------------------------------------------------------

# 20 seeded problems over the regimes of docs/method2.md: (n, angle, cond, exact, sigma)
CORE_CASES = [
    (3, None, 10.0, "none", 0.01), (4, 1e-3, 10.0, "none", 0.01), (12, np.pi - 1e-6, 10.0, "none", 0.01),
    (30, None, 1e4, "none", 0.01), (60, None, 1e4, "none", 0.1), (25, None, 1e3, "src", 0.01),
    (25, None, 1e3, "dst", 0.01), (40, None, 1e3, "none", 1e-9), (3, None, 1e2, "none", 0.01),
    (8, None, 1e2, "none", 0.2), (100, 0.3, 1e2, "none", 0.05), (200, None, 10.0, "none", 0.02),
    (5, np.pi - 1e-3, 1e4, "src", 0.02), (15, 1e-6, 1e3, "dst", 0.05), (50, 2.5, 1.0, "none", 0.1),
    (7, None, 1e4, "none", 0.05), (20, np.pi - 1e-6, 1e2, "src", 1e-8), (80, None, 1e4, "dst", 0.03),
    (10, 1.0, 1e3, "none", 0.3), (150, None, 1e2, "none", 0.01),
]


def _core_arrays(u, up, V, Vp):
    return tuple(np.ascontiguousarray(a, dtype=np.float64) for a in (u, up, V, Vp))


@pytest.mark.parametrize("k", range(len(CORE_CASES)))
def test_core_fns_matrices_match_numpy_twin(k):
    """_core.fns_accumulate's M, L, J (D6) against the slow numpy twin, at the true rotation, at
    random q and near q0 = 0, on 20 problems from N = 3 to 200 and condition 1 to 1e4."""
    from sim3fit import _core

    n, angle, cond, exact, sigma = CORE_CASES[k]
    rng = np.random.default_rng(500 + k)
    u, up, V, Vp, R = make_problem(rng, n, angle=angle, cond=cond, sigma=sigma, exact=exact)
    arrays = _core_arrays(u, up, V, Vp)
    qs = [rng.normal(size=4), np.array([1e-9, -0.5, 2.0, 1.0])]
    # at the true rotation of nearly exact data c = Xi q is ~sigma and carries rounding errors of
    # eps |u|, relative 1e-7 for sigma = 1e-9: no 1e-10 agreement is possible there
    if sigma >= 1e-6:
        qs.append(matrix_to_quat(R))
    for q in qs:
        q = q / np.linalg.norm(q)
        at = _core.fns_accumulate(*arrays, q)
        M, L, J = at["M"], at["L"], at["cost"]
        assert at["status"] == _core.FNS_OK
        assert M.shape == L.shape == (4, 4) and isinstance(J, float)
        Mt, Lt, Jt = twin_matrices(u, up, V, Vp, q)
        assert J == pytest.approx(Jt, rel=1e-10)
        np.testing.assert_allclose(M, Mt, rtol=0, atol=1e-10 * np.abs(Mt).max())
        np.testing.assert_allclose(L, Lt, rtol=0, atol=1e-10 * np.abs(Lt).max())
        # the identity (q, Xq) = 0 of (D6), and J through (D4) equal to J(R) from the definition
        X = M - L
        assert abs(q @ X @ q) <= 1e-11 * np.abs(X).max()
        assert J == pytest.approx(J_direct(u, up, V, Vp, scipy_quat_matrix(q)), rel=1e-10)


def test_core_fns_accumulate_reports_singular_weights():
    from sim3fit import _core

    rng = np.random.default_rng(31)
    u, up, V, Vp, _ = make_problem(rng, 6)
    V[4], Vp[4] = 0.0, 0.0
    at = _core.fns_accumulate(*_core_arrays(u, up, V, Vp), np.array([1.0, 0, 0, 0]))
    assert at["status"] == _core.FNS_SINGULAR
    with pytest.raises(np.linalg.LinAlgError):
        fns_matrices(u, up, V, Vp, np.array([1.0, 0, 0, 0]))
    assert fns_cost(u, up, V, Vp, np.array([1.0, 0, 0, 0])) == float("inf")


def test_core_fns_argument_checks():
    from sim3fit import _core

    rng = np.random.default_rng(32)
    u, up, V, Vp = _core_arrays(*make_problem(rng, 6)[:4])
    q = np.array([1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="same number of points"):
        _core.fns_accumulate(u, up[:5], V, Vp, q)
    with pytest.raises(ValueError, match="same number of points"):
        _core.fns_kernel(u, up, V[:5], Vp, q, False, 10, 1e-12, 1e-2, 20)
    with pytest.raises(TypeError):  # wrong shapes are rejected by the binding's signature
        _core.fns_accumulate(u[:, :2], up, V, Vp, q)
    with pytest.raises(TypeError):
        _core.fns_accumulate(u, up, V, Vp, q[:3])


def test_fns_module_does_not_use_numba():
    import ast
    import inspect

    import sim3fit._fns as fns_module

    tree = ast.parse(inspect.getsource(fns_module))
    imported = {alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import)
                for alias in node.names}
    imported |= {(node.module or "").split(".")[0] for node in ast.walk(tree)
                 if isinstance(node, ast.ImportFrom)}
    assert "numba" not in imported


@pytest.mark.parametrize("k", range(len(CORE_CASES)))
def test_core_fns_rotation_agrees_with_lm(k):
    """The compiled FNS rotation against the rotation-only LM of Method 3
    (sim3fit.fit_rotation(solver="lm")), an independent solver, on the 20 problems: where both
    converge they reach the same minimum of J (docs/method2.md: ≤ 3e-11 rad)."""
    import sim3fit

    n, angle, cond, exact, sigma = CORE_CASES[k]
    rng = np.random.default_rng(500 + k)
    u, up, V, Vp, _ = make_problem(rng, n, angle=angle, cond=cond, sigma=sigma, exact=exact)
    lm = sim3fit.fit_rotation(u, up, V, Vp, solver="lm")
    assert lm.converged, lm.message
    for q0 in (None, (1.0, 0.0, 0.0, 0.0)):
        R, it, ok, msg = fns_rotation(u, up, V, Vp, q0=q0)
        assert ok, msg
        assert 1 <= it <= 40
        assert angle_between(R, lm.R) <= 1e-10, (angle_between(R, lm.R), msg, lm.message)
        floor = J_rounding(u, up, V, Vp, R) + J_rounding(u, up, V, Vp, lm.R)
        assert J_direct(u, up, V, Vp, R) <= J_direct(u, up, V, Vp, lm.R) * (1 + 1e-10) + floor
    # the public FNS solver is the same computation
    fit = sim3fit.fit_rotation(u, up, V, Vp, solver="fns")
    assert fit.converged, fit.message
    assert angle_between(fit.R, lm.R) <= 1e-10


def test_core_fns_kernel_counts_and_statuses():
    """The raw kernel's tuple: iteration counts split into warm-up and FNS, the status codes that
    fns_rotation turns into messages, and J at the returned iterate."""
    from sim3fit import _core

    rng = np.random.default_rng(33)
    u, up, V, Vp, _ = make_problem(rng, 30, cond=1e3, sigma=0.05)
    arrays = _core_arrays(u, up, V, Vp)
    start = np.array([1.0, 0.0, 0.0, 0.0])
    run = _core.fns_kernel(*arrays, start, True, 100, 1e-12, 1e-2, 20)
    q, it, n_rw, st, dq, J = run.q, run.iterations, run.reweighting, run.status, run.dq, run.cost
    best_q, best_J, mu = run.best_q, run.best_cost, run.mu
    assert st == _core.FNS_OK and 0 < n_rw < it and dq < 1e-12 and mu == 1.0
    assert q.shape == best_q.shape == (4,) and abs(np.linalg.norm(q) - 1.0) < 1e-15
    assert J == pytest.approx(fns_cost(u, up, V, Vp, q), rel=1e-13) and best_J <= J * (1 + 1e-14)
    # pure FNS (no warm-up; from the unweighted start (D10), since pure FNS from the identity
    # may not converge) and a cap on the iterations
    r = _core.fns_kernel(*arrays, start, False, 100, 1e-12, 0.0, 20)
    assert r.status == _core.FNS_OK and r.reweighting == 0
    r = _core.fns_kernel(*arrays, start, True, 2, 1e-12, 1e-2, 20)
    assert r.status == _core.FNS_MAXITER and r.iterations == 2
    # zero covariances: singular at the first pass, nothing evaluated
    Z = np.zeros_like(arrays[2])
    r = _core.fns_kernel(arrays[0], arrays[1], Z, Z, start, False, 100, 1e-12, 1e-2, 20)
    assert r.status == _core.FNS_SINGULAR and r.iterations == 0 and r.best_cost == float("inf")
