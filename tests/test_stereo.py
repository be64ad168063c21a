"""Tests of sim3fit.stereo (cameras, F, optimal correction, triangulation) and the §6 scene.

Independent references used here:
* the Hartley–Sturm optimum by a 1-D global search over the pencil of epipolar lines, and by
  SLSQP on the constrained least-squares problem;
* a slow numpy twin of the compiled kernel that forms the 9-vectors and V0[ξ̂] of eqs. (35)–(40)
  literally (with NOTES.md errata 5), and a plain per-point loop of the kernel's own iteration
  (same contraction, stopping rule and status codes) for its flags and iteration counts;
* Monte-Carlo and central-difference checks of the predicted covariance.
"""


import numpy as np
import pytest
from scipy.optimize import brentq, least_squares, minimize
from scipy.spatial.transform import Rotation

from sim3fit import _core
from sim3fit.experiments.simulation import (
    StereoScene,
    default_scene,
    simulate_trial,
    true_covariances,
    true_image_points,
    true_points,
)
from sim3fit.stereo import (
    DEFAULT_MAX_ITER,
    DEFAULT_TOL,
    Camera,
    CorrectionWarning,
    fundamental_matrix,
    optimal_correction,
    optimal_correction_result,
    projection_jacobian,
    triangulate,
    _paper_F,
)


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------
def hom(x):
    return np.column_stack([x, np.ones(len(x))])


def epipolar_residual(F, x1, x2):
    """|x2ᵀ F x1| / (‖F x1‖ ‖x2‖): scale-free, 0 iff the constraint holds."""
    h1, h2 = hom(x1), hom(x2)
    Fx1 = h1 @ F.T
    return np.abs(np.sum(h2 * Fx1, axis=1)) / (np.linalg.norm(Fx1, axis=1)
                                               * np.linalg.norm(h2, axis=1))


def random_camera_pair(rng):
    """Two cameras looking at the origin from random directions ~200 units away."""
    cams = []
    base = rng.normal(size=3)
    base /= np.linalg.norm(base)
    for _ in range(2):
        d = base + 0.3 * rng.normal(size=3)
        d /= np.linalg.norm(d)
        up = rng.normal(size=3)
        cam = Camera.look_at(200.0 * d, rng.normal(scale=5.0, size=3), up,
                             rng.uniform(400, 900), rng.uniform([300, 200], [500, 300]))
        cams.append(cam)
    return cams


def scene_setup():
    sc = default_scene()
    c1, c2 = sc.cameras
    return sc, c1, c2, fundamental_matrix(c1, c2)


def hartley_sturm_pencil(F, x1, x2):
    """Global optimum of ‖x̂1 − x1‖² + ‖x̂2 − x2‖² s.t. x̂2ᵀFx̂1 = 0, by a 1-D search.

    Every epipolar line of image 1 passes through the epipole e1 (F e1 = 0); the one with
    direction θ is l1 = e1 × (cos θ, sin θ, 0) and its partner in image 2 is l2 = F (cos θ,
    sin θ, 0). The cost is the sum of squared point–line distances; sample θ densely, refine
    the best sample, then drop perpendiculars.
    """
    e1 = np.linalg.svd(F)[2][-1]

    def lines(th):
        d = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], axis=-1)
        return np.cross(e1, d), d @ F.T

    def dist2(l, x):
        # written with products only, so that it accepts the complex step below
        r = l[..., 0] * x[0] + l[..., 1] * x[1] + l[..., 2]
        return r * r / (l[..., 0] * l[..., 0] + l[..., 1] * l[..., 1])

    def cost(th):
        l1, l2 = lines(np.asarray(th))
        return dist2(l1, x1) + dist2(l2, x2)

    grid = np.linspace(0.0, np.pi, 20001)
    k = int(np.argmin(cost(grid)))
    step = grid[1] - grid[0]
    # A derivative-free minimiser only locates θ to ~√eps; instead find the root of the
    # derivative (complex step, exact to rounding) in the bracket around the best sample.
    def dcost(dt):
        return cost(grid[k] + dt + 1e-30j).imag / 1e-30

    dt = brentq(dcost, -step, step, xtol=1e-18, rtol=4 * np.finfo(float).eps, maxiter=200)
    l1, l2 = lines(np.array(grid[k] + dt))

    def foot(l, x):
        n = l[:2]
        return x - (n @ x + l[2]) / (n @ n) * n

    return foot(l1, x1), foot(l2, x2)


def correction_twin(F_hz, x1, x2, f0, max_iter=100, tol=1e-12):
    """Slow, literal numpy twin of the appendix's iteration, eqs. (35)–(40) + errata 5.

    The paper's F is for (x, F x') = 0 with x = (x, y, f0) in image 1, x' in image 2.
    """
    d = np.array([1.0, 1.0, f0])
    Fp = F_hz.T / np.outer(d, d)
    Fp = Fp / np.linalg.norm(Fp)
    f = Fp.ravel()                                     # eq. (35), row-wise
    out1, out2 = np.empty_like(x1), np.empty_like(x2)
    for a in range(len(x1)):
        x, y = x1[a]
        xp, yp = x2[a]
        xh, yh, xph, yph = x, y, xp, yp                # step (1)
        xt = yt = xpt = ypt = 0.0
        E0 = np.inf
        for _ in range(max_iter):
            V0 = np.array([                            # eq. (36)
                [xh**2 + xph**2, xph*yph, f0*xph, xh*yh, 0, 0, f0*xh, 0, 0],
                [xph*yph, xh**2 + yph**2, f0*yph, 0, xh*yh, 0, 0, f0*xh, 0],
                [f0*xph, f0*yph, f0**2, 0, 0, 0, 0, 0, 0],
                [xh*yh, 0, 0, yh**2 + xph**2, xph*yph, f0*xph, f0*yh, 0, 0],
                [0, xh*yh, 0, xph*yph, yh**2 + yph**2, f0*yph, 0, f0*yh, 0],
                [0, 0, 0, f0*xph, f0*yph, f0**2, 0, 0, 0],
                [f0*xh, 0, 0, f0*yh, 0, 0, f0**2, 0, 0],
                [0, f0*xh, 0, 0, f0*yh, 0, 0, f0**2, 0],
                [0, 0, 0, 0, 0, 0, 0, 0, 0]])
            xi = np.array([                            # eq. (37), f0 on 3, 6, 7, 8; f0² on 9
                xh*xph + xph*xt + xh*xpt,
                xh*yph + yph*xt + xh*ypt,
                f0*(xh + xt),
                yh*xph + xph*yt + yh*xpt,
                yh*yph + yph*yt + yh*ypt,
                f0*(yh + yt),
                f0*(xph + xpt),
                f0*(yph + ypt),
                f0**2])
            lam = (f @ xi) / (f @ V0 @ f)
            xt, yt = lam * (Fp[:2, :] @ np.array([xph, yph, f0]))       # eq. (38), rows
            xpt, ypt = lam * (Fp[:, :2].T @ np.array([xh, yh, f0]))     # eq. (39), columns
            xh, yh, xph, yph = x - xt, y - yt, xp - xpt, yp - ypt
            E = xt**2 + yt**2 + xpt**2 + ypt**2                         # eq. (40)
            if abs(E - E0) <= tol * E + 1e-24:
                break
            E0 = E
        out1[a], out2[a] = (xh, yh), (xph, yph)
    return out1, out2


EPS_FLOOR = 16.0 * np.finfo(float).eps                 # what optimal_correction_result passes


def correction_loop_twin(Fp, x1, x2, f0, max_iter, tol, eps_floor):
    """Plain per-point Python loop of the compiled kernel's iteration, for its flags and counts.

    The same steps as cpp/include/sim3fit/stereo.hpp: (F x̂', Fᵀ x̂) with vectors ending in f0,
    (f, V0[ξ̂] f) as the squared gradient (36), (f, ξ*) as the linearised constraint (37), the
    updates (38)–(39) from the rows and the columns of F, x̂ ← x − x̃, E of (40) and the stop
    |E − E0| ≤ tol·E + 2·sqrt(E)·δ + δ². Status 0 converged, 1 iteration cap, 2 on an epipole.
    Also returns, per point, whether a stop test saw |E − E0| within a factor 2 of its threshold:
    near convergence the threshold is the rounding floor 2·sqrt(E)·δ (δ = 16·eps·max|x|), so
    there the kernel's differently rounded E may stop one iteration earlier or later.
    """
    n = len(x1)
    out1, out2 = np.empty((n, 2)), np.empty((n, 2))
    n_iter, status, err = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64), np.zeros(n)
    near = np.zeros(n, dtype=bool)
    for a in range(n):
        x, y = float(x1[a, 0]), float(x1[a, 1])
        xp, yp = float(x2[a, 0]), float(x2[a, 1])
        xh, yh, xph, yph = x, y, xp, yp
        xt = yt = xpt = ypt = 0.0
        E0, E = np.inf, 0.0
        delta = eps_floor * max(abs(x), abs(y), abs(xp), abs(yp), f0)
        st, k = 1, 0
        while k < max_iter:
            k += 1
            a1, a2, a3 = Fp @ np.array([xph, yph, f0])
            b1, b2, _ = Fp.T @ np.array([xh, yh, f0])
            den = a1 * a1 + a2 * a2 + b1 * b1 + b2 * b2
            if not den > 16.0 * delta * delta:
                st = 2
                break
            lam = (xh * a1 + yh * a2 + f0 * a3 + xt * a1 + yt * a2 + xpt * b1 + ypt * b2) / den
            xt, yt, xpt, ypt = lam * a1, lam * a2, lam * b1, lam * b2
            xh, yh, xph, yph = x - xt, y - yt, xp - xpt, yp - ypt
            E = xt * xt + yt * yt + xpt * xpt + ypt * ypt
            threshold = tol * E + 2.0 * np.sqrt(E) * delta + delta * delta
            near[a] |= 0.5 * threshold <= abs(E - E0) <= 2.0 * threshold
            if abs(E - E0) <= threshold:
                st = 0
                break
            E0 = E
        out1[a], out2[a] = (xh, yh), (xph, yph)
        n_iter[a], status[a], err[a] = k, st, E
    return out1, out2, n_iter, status, err, near


def compiled_correction(F_hz, x1, x2, f0, max_iter=DEFAULT_MAX_ITER, tol=DEFAULT_TOL):
    """sim3fit._core.optimal_correction and its loop twin on the same paper's F."""
    Fp = np.ascontiguousarray(_paper_F(F_hz, f0))
    x1, x2 = np.ascontiguousarray(x1, dtype=float), np.ascontiguousarray(x2, dtype=float)
    got = _core.optimal_correction(Fp, x1, x2, f0, max_iter, tol, EPS_FLOOR)
    ref = correction_loop_twin(Fp, x1, x2, f0, max_iter, tol, EPS_FLOOR)
    return got, ref


def assert_same_correction(got, ref):
    h1, h2, n_iter, status, E = got
    r1, r2, rn, rs, rE, near = ref
    np.testing.assert_allclose(h1, r1, rtol=0, atol=1e-9)     # measured: 1.1e-13 px (numpy's
    # 3×3 products round differently from the kernel's written-out sums)
    np.testing.assert_allclose(h2, r2, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(status, rs)
    # counts are equal but where a stop test was at the size of its rounding floor (seen on a
    # portable build: one point of 400 at 1.004 × the threshold stopped one iteration after the twin)
    np.testing.assert_array_equal(n_iter[~near], rn[~near])
    assert np.all(np.abs(n_iter - rn) <= 1) and near.mean() < 0.2  # measured: 0.03-0.05 of the points
    np.testing.assert_allclose(E, rE, rtol=1e-9, atol=1e-18)


# ---------------------------------------------------------------------------------------------
# Camera
# ---------------------------------------------------------------------------------------------
def test_camera_look_at_images_target_at_principal_point_and_up_is_up():
    cam = Camera.look_at([10.0, -20.0, -150.0], [1.0, 2.0, 3.0], [0.0, -1.0, 0.0], 600, (400, 250))
    np.testing.assert_allclose(cam.project(np.array([[1.0, 2.0, 3.0]])), [[400, 250]],
                               atol=1e-9)
    np.testing.assert_allclose(cam.center, [10.0, -20.0, -150.0], atol=1e-12)
    assert np.linalg.det(cam.R) == pytest.approx(1.0)
    # A point displaced along `up` appears above (smaller v) the principal point.
    above = cam.project(np.array([[1.0, 2.0 - 5.0, 3.0]]))
    assert above[0, 1] < 250
    # P = K [R | t] reproduces project().
    X = np.array([[3.0, -4.0, 10.0]])
    h = cam.P @ np.append(X[0], 1.0)
    np.testing.assert_allclose(cam.project(X)[0], h[:2] / h[2], rtol=1e-14)


def test_camera_is_immutable():
    cam = Camera(np.diag([600.0, 600.0, 1.0]), np.eye(3), np.zeros(3))
    with pytest.raises(Exception):
        cam.K = np.eye(3)
    with pytest.raises(ValueError):
        cam.R[0, 0] = 2.0


# ---------------------------------------------------------------------------------------------
# fundamental_matrix
# ---------------------------------------------------------------------------------------------
def test_fundamental_matrix_satisfies_epipolar_equation_for_projections():
    rng = np.random.default_rng(1)
    for _ in range(5):
        c1, c2 = random_camera_pair(rng)
        F = fundamental_matrix(c1.P, c2.P)
        X = rng.uniform(-50, 50, size=(200, 3))
        r = epipolar_residual(F, c1.project(X), c2.project(X))
        assert r.max() < 1e-12
        assert np.linalg.norm(F) == pytest.approx(1.0)
        s = np.linalg.svd(F, compute_uv=False)
        assert s[2] < 1e-12 * s[0]                        # rank 2


def test_fundamental_matrix_matches_hz_formula_and_its_transpose_is_papers():
    """F = [e2]× P2 P1⁺ (HZ eq. 9.1) up to scale; the transposed pair gives Fᵀ."""
    rng = np.random.default_rng(2)
    c1, c2 = random_camera_pair(rng)
    P1, P2 = c1.P, c2.P
    e2 = P2 @ np.append(c1.center, 1.0)
    ex = np.array([[0, -e2[2], e2[1]], [e2[2], 0, -e2[0]], [-e2[1], e2[0], 0]])
    G = ex @ P2 @ np.linalg.pinv(P1)
    G /= np.linalg.norm(G)
    F = fundamental_matrix(P1, P2)
    assert min(np.abs(F - G).max(), np.abs(F + G).max()) < 1e-10
    F21 = fundamental_matrix(P2, P1)
    assert min(np.abs(F21 - F.T).max(), np.abs(F21 + F.T).max()) < 1e-10


# ---------------------------------------------------------------------------------------------
# optimal_correction
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def noisy_scene_points():
    sc, c1, c2, F = scene_setup()
    rng = np.random.default_rng(3)
    X = sc.grid
    x1 = c1.project(X) + rng.normal(0, 2.0, (len(X), 2))
    x2 = c2.project(X) + rng.normal(0, 2.0, (len(X), 2))
    return F, x1, x2


def test_corrected_points_satisfy_epipolar_equation(noisy_scene_points):
    F, x1, x2 = noisy_scene_points
    assert epipolar_residual(F, x1, x2).max() > 1e-4     # the data really violate it
    h1, h2 = optimal_correction(F, x1, x2, f0=600.0)
    assert epipolar_residual(F, h1, h2).max() < 1e-10


def test_correction_equals_hartley_sturm_optimum_pencil_search():
    """Global 1-D search over the epipolar pencil, at several noise levels and cameras."""
    rng = np.random.default_rng(4)
    worst = 0.0
    for sigma in (0.3, 3.0, 10.0):
        c1, c2 = random_camera_pair(rng)
        F = fundamental_matrix(c1, c2)
        X = rng.uniform(-40, 40, size=(8, 3))
        x1 = c1.project(X) + rng.normal(0, sigma, (8, 2))
        x2 = c2.project(X) + rng.normal(0, sigma, (8, 2))
        h1, h2 = optimal_correction(F, x1, x2)
        for a in range(8):
            r1, r2 = hartley_sturm_pencil(F, x1[a], x2[a])
            worst = max(worst, np.abs(h1[a] - r1).max(), np.abs(h2[a] - r2).max())
    assert worst < 1e-8                                   # measured: 1.4e-9 px (at σ = 10)


def test_correction_equals_constrained_optimiser_slsqp(noisy_scene_points):
    """SLSQP started at the noisy points, minimising the squared displacement s.t. x2ᵀFx1 = 0."""
    F, x1, x2 = noisy_scene_points
    h1, h2 = optimal_correction(F, x1, x2, f0=600.0)
    for a in (0, 10, 60, 110, 120):
        z0 = np.concatenate([x1[a], x2[a]])

        scale = np.linalg.norm(F @ np.append(z0[:2], 1.0)) * np.linalg.norm(np.append(z0[2:], 1.0))

        def cons(z):
            return np.append(z[2:], 1.0) @ F @ np.append(z[:2], 1.0) / scale

        def cons_jac(z):
            return np.concatenate([(F.T @ np.append(z[2:], 1.0))[:2],
                                   (F @ np.append(z[:2], 1.0))[:2]]) / scale

        res = minimize(lambda z: np.sum((z - z0) ** 2), z0, jac=lambda z: 2 * (z - z0),
                       method="SLSQP", constraints=[{"type": "eq", "fun": cons, "jac": cons_jac}],
                       options={"ftol": 1e-16, "maxiter": 200})
        assert res.success, res.message
        # measured: ≤ 2e-13 px
        np.testing.assert_allclose(res.x, np.concatenate([h1[a], h2[a]]), rtol=0, atol=1e-8)


def test_kernel_matches_literal_numpy_twin(noisy_scene_points):
    F, x1, x2 = noisy_scene_points
    for f0 in (1.0, 600.0):
        h1, h2 = optimal_correction(F, x1, x2, f0=f0)
        t1, t2 = correction_twin(F, x1[:40], x2[:40], f0)
        np.testing.assert_allclose(h1[:40], t1, rtol=0, atol=1e-9)
        np.testing.assert_allclose(h2[:40], t2, rtol=0, atol=1e-9)


@pytest.mark.parametrize("sigma", [0.5, 3.0])
def test_compiled_kernel_matches_loop_twin_on_default_scene(sigma):
    """Corrected points, E, iteration counts and flags of the compiled kernel, per point, at
    grid points of both epochs and random points of the scene's volume."""
    sc, c1, c2, F = scene_setup()
    src, dst = true_points(sc)
    rng = np.random.default_rng(11)
    lo, hi = np.minimum(src.min(0), dst.min(0)), np.maximum(src.max(0), dst.max(0))
    X = np.vstack([src, dst, rng.uniform(lo, hi, size=(158, 3))])
    x1 = c1.project(X) + rng.normal(0, sigma, (len(X), 2))
    x2 = c2.project(X) + rng.normal(0, sigma, (len(X), 2))
    for f0 in (sc.f0, 1.0):
        got, ref = compiled_correction(F, x1, x2, f0)
        assert_same_correction(got, ref)
        assert np.all(got[3] == 0) and 2 <= got[2].min() and got[2].max() <= 5


def test_compiled_kernel_matches_loop_twin_on_capped_and_epipole_pairs():
    sc, c1, c2, F = scene_setup()
    rng = np.random.default_rng(12)
    x1 = c1.project(sc.grid) + rng.normal(0, 2.0, (len(sc.grid), 2))
    x2 = c2.project(sc.grid) + rng.normal(0, 2.0, (len(sc.grid), 2))
    for max_iter in (1, 2):                               # 2: some converge, the rest hit the cap
        got, ref = compiled_correction(F, x1, x2, sc.f0, max_iter=max_iter)
        assert_same_correction(got, ref)
        assert np.all(got[2] <= max_iter) and np.any(got[3] == 1)
    e1 = c1.project(c2.center[None, :])
    e2 = c2.project(c1.center[None, :])
    got, ref = compiled_correction(F, np.vstack([x1[:2], e1]), np.vstack([x2[:2], e2]), sc.f0)
    assert_same_correction(got, ref)
    assert list(got[3]) == [0, 0, 2] and got[2][2] == 1
    got, ref = compiled_correction(F, c1.project(sc.grid), c2.project(sc.grid), sc.f0, tol=0.0)
    assert_same_correction(got, ref)                      # consistent data: E at rounding level
    assert np.all(got[3] == 0)


def test_compiled_kernel_arrays_and_argument_checks():
    sc, c1, c2, F = scene_setup()
    Fp = np.ascontiguousarray(_paper_F(F, sc.f0))
    x = c1.project(sc.grid[:5])
    out = _core.optimal_correction(Fp, x, x, sc.f0, 5, 1e-12, EPS_FLOOR)
    assert [a.shape for a in out] == [(5, 2), (5, 2), (5,), (5,), (5,)]
    assert [a.dtype for a in out] == [np.float64, np.float64, np.int64, np.int64, np.float64]
    empty = _core.optimal_correction(Fp, np.zeros((0, 2)), np.zeros((0, 2)), sc.f0, 5, 1e-12,
                                     EPS_FLOOR)
    assert [a.shape for a in empty] == [(0, 2), (0, 2), (0,), (0,), (0,)]
    with pytest.raises(ValueError, match="same number of points"):
        _core.optimal_correction(Fp, x, x[:4], sc.f0, 5, 1e-12, EPS_FLOOR)
    with pytest.raises(TypeError):
        _core.optimal_correction(Fp, np.zeros((5, 3)), x, sc.f0, 5, 1e-12, EPS_FLOOR)
    with pytest.raises(TypeError):
        _core.optimal_correction(np.eye(4), x, x, sc.f0, 5, 1e-12, EPS_FLOOR)


def test_optimal_correction_result_flags_are_read_only_copies_of_the_kernel(noisy_scene_points):
    F, x1, x2 = noisy_scene_points
    res = optimal_correction_result(F, x1, x2, f0=600.0, max_iter=2)
    got, _ = compiled_correction(F, x1, x2, 600.0, max_iter=2)
    np.testing.assert_array_equal(res.n_iter, got[2])
    np.testing.assert_array_equal(res.converged, got[3] == 0)
    np.testing.assert_array_equal(res.x1, got[0])
    for a in (res.x1, res.x2, res.reprojection_error, res.n_iter, res.converged):
        assert not a.flags.writeable


def test_correction_is_independent_of_f0(noisy_scene_points):
    F, x1, x2 = noisy_scene_points
    ref = optimal_correction(F, x1, x2, f0=600.0)
    for f0 in (1.0, 50.0, 1e4, None):
        h = optimal_correction(F, x1, x2, f0=f0)
        np.testing.assert_allclose(h[0], ref[0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(h[1], ref[1], rtol=0, atol=1e-9)


def test_correction_leaves_consistent_points_and_converges_fast():
    sc, c1, c2, F = scene_setup()
    x1, x2 = c1.project(sc.grid), c2.project(sc.grid)
    res = optimal_correction_result(F, x1, x2, f0=sc.f0)
    assert res.all_converged and res.message == ""
    np.testing.assert_allclose(res.x1, x1, rtol=0, atol=1e-10)
    np.testing.assert_allclose(res.x2, x2, rtol=0, atol=1e-10)
    rng = np.random.default_rng(5)
    res = optimal_correction_result(F, x1 + rng.normal(0, 1, x1.shape),
                                    x2 + rng.normal(0, 1, x2.shape), f0=sc.f0)
    assert res.all_converged and res.n_iter.max() <= 6


def test_reprojection_error_is_squared_displacement(noisy_scene_points):
    F, x1, x2 = noisy_scene_points
    res = optimal_correction_result(F, x1, x2, f0=600.0)
    E = np.sum((res.x1 - x1) ** 2, axis=1) + np.sum((res.x2 - x2) ** 2, axis=1)
    np.testing.assert_allclose(res.reprojection_error, E, rtol=1e-9, atol=1e-18)


def test_non_convergence_warns_and_is_reported(noisy_scene_points):
    F, x1, x2 = noisy_scene_points
    with pytest.warns(CorrectionWarning, match=r"did not converge in 1 iterations"):
        h1, h2 = optimal_correction(F, x1, x2, max_iter=1)
    assert np.all(np.isfinite(h1)) and np.all(np.isfinite(h2))
    res = optimal_correction_result(F, x1, x2, max_iter=1)
    assert not res.converged.any()


def test_point_on_epipoles_is_reported_not_nan():
    rng = np.random.default_rng(6)
    c1, c2 = random_camera_pair(rng)
    F = fundamental_matrix(c1, c2)
    e1 = c1.project(c2.center[None, :])                   # epipole in image 1
    e2 = c2.project(c1.center[None, :])
    x1 = np.vstack([e1, [300.0, 200.0]])
    x2 = np.vstack([e2, c2.project(np.zeros((1, 3)))])
    res = optimal_correction_result(F, x1, x2)
    assert not res.converged[0] and "epipole" in res.message and "indices 0" in res.message
    assert np.all(np.isfinite(res.x1)) and np.all(np.isfinite(res.x2))
    with pytest.warns(CorrectionWarning, match="epipole"):
        optimal_correction(F, x1, x2)


# ---------------------------------------------------------------------------------------------
# triangulate
# ---------------------------------------------------------------------------------------------
def test_triangulate_recovers_noise_free_points():
    rng = np.random.default_rng(7)
    for _ in range(3):
        c1, c2 = random_camera_pair(rng)
        X = rng.uniform(-50, 50, size=(100, 3))
        Xh, cov0 = triangulate(c1, c2, c1.project(X), c2.project(X))
        assert np.abs(Xh - X).max() <= 1e-9 * np.abs(X).max()
        assert cov0.shape == (100, 3, 3)
    sc, c1, c2, F = scene_setup()
    for P in true_points(sc):
        Xh, _ = triangulate(c1.P, c2.P, c1.project(P), c2.project(P), corrected=True)
        assert np.abs(Xh - P).max() <= 1e-9 * np.abs(P).max()


def test_triangulate_equals_ml_triangulation(noisy_scene_points):
    """Correction + intersection = the X minimising the reprojection error in both images."""
    sc, c1, c2, F = scene_setup()
    _, x1, x2 = noisy_scene_points
    Xh, _ = triangulate(c1, c2, x1, x2)
    for a in (0, 60, 120):
        res = least_squares(lambda X: np.concatenate([c1.project(X[None])[0] - x1[a],
                                                      c2.project(X[None])[0] - x2[a]]),
                            Xh[a] + 1.0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15,
                            jac=lambda X: np.vstack([projection_jacobian(c1.P, X[None])[0],
                                                     projection_jacobian(c2.P, X[None])[0]]))
        # The depth is the weak direction (σ_depth ≈ 11 σ_lateral); 1e-6 world units is
        # ~1e-6 of its standard deviation at σ = 1 px.
        np.testing.assert_allclose(Xh[a], res.x, rtol=0, atol=1e-6)


def test_corrected_flag_skips_correction(noisy_scene_points):
    sc, c1, c2, F = scene_setup()
    _, x1, x2 = noisy_scene_points
    X, cov = triangulate(c1, c2, x1, x2)
    h1, h2 = optimal_correction(F, x1, x2)
    Xc, covc = triangulate(c1, c2, h1, h2, corrected=True)
    np.testing.assert_allclose(Xc, X, rtol=0, atol=1e-9)
    np.testing.assert_allclose(covc, cov, rtol=1e-9)


def test_covariance_equals_propagation_through_correction_and_backprojection():
    """cov0 = D Dᵀ with D the central-difference Jacobian of z ↦ triangulate(correct(z))
    at noise-free z: the first-order propagation the docstring derives."""
    sc, c1, c2, F = scene_setup()
    idx = [sc.center_index, *sc.corner_indices]
    _, dst = true_points(sc)
    for P in (sc.grid[idx], dst[idx]):
        z = np.hstack([c1.project(P), c2.project(P)])         # (n, 4)
        _, cov0 = triangulate(c1, c2, z[:, :2], z[:, 2:], corrected=True)
        h = 1e-3
        D = np.empty((len(P), 3, 4))
        for k in range(4):
            dz = np.zeros(4)
            dz[k] = h
            Xp, _ = triangulate(c1, c2, (z + dz)[:, :2], (z + dz)[:, 2:])
            Xm, _ = triangulate(c1, c2, (z - dz)[:, :2], (z - dz)[:, 2:])
            D[:, :, k] = (Xp - Xm) / (2 * h)
        num = D @ np.swapaxes(D, 1, 2)
        rel = np.linalg.norm(num - cov0, axis=(1, 2)) / np.linalg.norm(cov0, axis=(1, 2))
        assert rel.max() < 1e-7                           # measured: 2e-10


@pytest.mark.slow
def test_covariance_matches_monte_carlo():
    """σ²·cov0 vs the empirical covariance of 4000 seeded triangulations, σ = 0.5 px, for the
    centre, the four corners and a mid-edge point of both epochs: within 10 % (Frobenius)."""
    sc, c1, c2, F = scene_setup()
    n = sc.grid_size
    idx = [sc.center_index, *sc.corner_indices, n // 2]
    rng = np.random.default_rng(8)
    sigma, draws = 0.5, 4000
    src, dst = true_points(sc)
    for P in (src[idx], dst[idx]):
        z = np.hstack([c1.project(P), c2.project(P)])
        _, cov0 = triangulate(c1, c2, z[:, :2], z[:, 2:], corrected=True)
        zz = np.repeat(z[None], draws, axis=0) + rng.normal(0, sigma, (draws, len(P), 4))
        X, _ = triangulate(c1, c2, zz[:, :, :2].reshape(-1, 2), zz[:, :, 2:].reshape(-1, 2),
                           f0=sc.f0)
        X = X.reshape(draws, len(P), 3)
        for a in range(len(P)):
            emp = np.cov(X[:, a, :].T)
            pred = sigma ** 2 * cov0[a]
            rel = np.linalg.norm(emp - pred) / np.linalg.norm(pred)
            assert rel < 0.10, (a, rel)


# ---------------------------------------------------------------------------------------------
# the §6 scene
# ---------------------------------------------------------------------------------------------
def test_default_scene_epochs_inside_both_images_with_margin():
    sc = default_scene()
    assert sc.image_margin() >= 50.0
    x = true_image_points(sc)
    assert x.shape == (2, 2, 121, 2)
    assert np.all((x[..., 0] > 0) & (x[..., 0] < 800) & (x[..., 1] > 0) & (x[..., 1] < 500))
    # ... and the grid fills a good part of the image (≥ 60 % of its height).
    assert np.ptp(x[0, 0, :, 1]) >= 0.6 * sc.image_height


def test_image_margin_detects_points_outside():
    assert StereoScene(camera_distance=120.0).image_margin() < 0
    assert StereoScene(translation=(0.0, 0.0, -250.0)).image_margin() == -np.inf


def test_default_scene_geometry_matches_paper():
    sc = default_scene()
    assert sc.viewing_angle_deg() == pytest.approx(10.0, abs=1e-9)
    assert np.array_equal(sc.grid[sc.center_index], np.zeros(3))
    for cam in sc.cameras:
        np.testing.assert_allclose(cam.project(np.zeros((1, 3))), [[400.0, 250.0]], atol=1e-9)
        np.testing.assert_allclose(cam.K, [[600, 0, 400], [0, 600, 250], [0, 0, 1]])
    assert (sc.image_width, sc.image_height, sc.focal_length) == (800, 500, 600.0)
    assert sc.n_trials == 1000 and sc.grid.shape == (121, 3)
    assert np.ptp(sc.grid[:, 2]) > 0.1 * np.ptp(sc.grid[:, 0])    # really curved


def test_true_similarity_relates_the_epochs():
    sc = default_scene()
    src, dst = true_points(sc)
    R, t, s = sc.R_true, sc.t_true, sc.s_true
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0) and s != 1.0
    np.testing.assert_allclose(dst, s * src @ R.T + t, atol=1e-12)
    np.testing.assert_allclose(np.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec())),
                               sc.rotation_angle_deg)
    np.testing.assert_allclose(sc.similarity_true.apply(src), dst, atol=1e-12)


def test_simulate_trial_is_deterministic_and_noise_free_at_sigma_zero():
    sc = default_scene()
    a = simulate_trial(sc, 0.7, np.random.default_rng(9))
    b = simulate_trial(sc, 0.7, np.random.default_rng(9))
    for u, v in zip(a, b):
        assert np.array_equal(u, v)
    src, dst, cs, cd = a
    assert src.shape == dst.shape == (121, 3) and cs.shape == cd.shape == (121, 3, 3)
    assert np.all(np.linalg.eigvalsh(cs) > 0) and np.all(np.linalg.eigvalsh(cd) > 0)
    s0, d0 = true_points(sc)
    src, dst, cs, cd = simulate_trial(sc, 0.0, np.random.default_rng(0))
    np.testing.assert_allclose(src, s0, atol=1e-9)
    np.testing.assert_allclose(dst, d0, atol=1e-9)
    tcs, tcd = true_covariances(sc)
    np.testing.assert_allclose(cs, tcs, rtol=1e-8, atol=1e-10 * np.abs(tcs).max())
    np.testing.assert_allclose(cd, tcd, rtol=1e-8, atol=1e-10 * np.abs(tcd).max())


def test_simulate_trial_noise_level_is_consistent_with_cov0():
    """Mahalanobis check over one trial: mean of eᵀ(σ²V0)⁻¹e over 242 points ≈ 3."""
    sc = default_scene()
    sigma = 0.5
    src, dst, cs, cd = simulate_trial(sc, sigma, np.random.default_rng(10))
    s0, d0 = true_points(sc)
    m = []
    for X, X0, C in ((src, s0, cs), (dst, d0, cd)):
        e = X - X0
        m.append(np.einsum("ni,nij,nj->n", e, np.linalg.inv(sigma ** 2 * C), e))
    mean = np.concatenate(m).mean()
    assert 3.0 * (1 - 0.3) < mean < 3.0 * (1 + 0.3)       # χ²₃ mean, sd ≈ 0.16 for 242 pts


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------
def test_bad_input_raises_value_error_naming_argument():
    sc, c1, c2, F = scene_setup()
    x = np.zeros((5, 2))
    with pytest.raises(ValueError, match=r"x1 must have shape \(N, 2\)"):
        optimal_correction(F, np.zeros((5, 3)), x)
    with pytest.raises(ValueError, match="x2 contains NaN"):
        optimal_correction(F, x, np.full((5, 2), np.nan))
    with pytest.raises(ValueError, match="x1 and x2 must have the same number of points"):
        optimal_correction(F, x, np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"F must have shape \(3, 3\)"):
        optimal_correction(np.eye(4), x, x)
    with pytest.raises(ValueError, match="F must not be the zero matrix"):
        optimal_correction(np.zeros((3, 3)), x, x)
    with pytest.raises(ValueError, match="f0 must be"):
        optimal_correction(F, x, x, f0=0.0)
    with pytest.raises(ValueError, match="max_iter must be"):
        optimal_correction(F, x, x, max_iter=0)
    with pytest.raises(ValueError, match="tol must be"):
        optimal_correction(F, x, x, tol=-1.0)
    with pytest.raises(ValueError, match=r"P1 must have shape \(3, 4\)"):
        triangulate(np.eye(3), c2.P, x, x)
    with pytest.raises(ValueError, match="P2 contains NaN"):
        triangulate(c1.P, np.full((3, 4), np.nan), x, x)
    with pytest.raises(ValueError, match="x2 and|x1 and x2"):
        triangulate(c1, c2, x, np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"x2 must have shape \(N, 2\)"):
        triangulate(c1, c2, x, np.zeros(10))
    with pytest.raises(ValueError, match="same centre"):
        fundamental_matrix(c1, c1)
    with pytest.raises(ValueError, match="R must be orthonormal"):
        Camera(np.eye(3), 2 * np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="R must be a rotation"):
        Camera(np.eye(3), -np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="K must be upper triangular"):
        Camera(np.ones((3, 3)), np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match=r"t must have shape \(3,\)"):
        Camera(np.eye(3), np.eye(3), np.zeros(4))
    with pytest.raises(ValueError, match="up must not be parallel"):
        Camera.look_at([0, 0, -10], [0, 0, 0], [0, 0, 1], 600, (400, 250))
    with pytest.raises(ValueError, match=r"X must have shape \(N, 3\)"):
        c1.project(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="sigma must be"):
        simulate_trial(sc, -1.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="rng must be a numpy.random.Generator"):
        simulate_trial(sc, 1.0, 42)
    with pytest.raises(ValueError, match="grid_size must be odd"):
        StereoScene(grid_size=10)
    with pytest.raises(ValueError, match="vergence_deg must be"):
        StereoScene(vergence_deg=0.0)


def test_correction_is_idempotent(noisy_scene_points):
    F, x1, x2 = noisy_scene_points
    h1, h2 = optimal_correction(F, x1, x2)
    g1, g2 = optimal_correction(F, h1, h2)
    np.testing.assert_allclose(g1, h1, rtol=0, atol=1e-10)
    np.testing.assert_allclose(g2, h2, rtol=0, atol=1e-10)


def test_look_at_accepts_two_focal_lengths():
    cam = Camera.look_at([0, 0, -100], [0, 0, 0], [0, -1, 0], (500, 700), (320, 240))
    np.testing.assert_allclose(cam.K, [[500, 0, 320], [0, 700, 240], [0, 0, 1]])
    np.testing.assert_allclose(cam.project(np.array([[10.0, 10.0, 0.0]])), [[370.0, 310.0]])


# --- the numpy twin of the core's triangulation of corrected pairs ---------------------------------

def intersect_rays_twin(P1, P2, x1, x2):
    """Linear triangulation of (already consistent) point pairs, vectorised over points.

    Each view gives two equations linear in X, ``(u·p3 − p1)·(X, 1) = 0`` and
    ``(v·p3 − p2)·(X, 1) = 0``. The four are stacked into A X = b (N, 4, 3), rows scaled to unit
    norm, and solved in the least-squares sense with one step of iterative refinement. For
    corrected points the rays meet, so the system is consistent and the solution exact.
    """
    rows = []
    for P, x in ((P1, x1), (P2, x2)):
        rows.append(x[:, 0:1] * P[2][None, :] - P[0][None, :])
        rows.append(x[:, 1:2] * P[2][None, :] - P[1][None, :])
    M = np.stack(rows, axis=1)                         # (N, 4, 4)
    M = M / np.linalg.norm(M[:, :, :3], axis=2, keepdims=True)
    A = M[:, :, :3]
    b = -M[:, :, 3]
    At = np.swapaxes(A, 1, 2)
    N_ = At @ A
    X = np.linalg.solve(N_, (At @ b[:, :, None]))[:, :, 0]
    r = b - (A @ X[:, :, None])[:, :, 0]               # refinement against normal-eq. rounding
    X = X + np.linalg.solve(N_, (At @ r[:, :, None]))[:, :, 0]
    return X




def test_compiled_triangulation_equals_numpy_twin():
    """The core's ray intersection and (JᵀJ)⁻¹ against the plain numpy normal equations."""
    from sim3fit import _core
    from sim3fit.stereo import _projection_jacobian

    scene = default_scene()
    rng = np.random.default_rng(3)
    cam1, cam2 = scene.cameras
    P1, P2 = cam1.P, cam2.P
    F = fundamental_matrix(P1, P2)
    X_true = true_points(scene)[0]
    x1 = cam1.project(X_true) + rng.normal(scale=1.0, size=(len(X_true), 2))
    x2 = cam2.project(X_true) + rng.normal(scale=1.0, size=(len(X_true), 2))
    c1, c2 = optimal_correction(F, x1, x2)
    X, cov0 = _core.triangulate_corrected(np.ascontiguousarray(P1), np.ascontiguousarray(P2), c1, c2)
    X_twin = intersect_rays_twin(P1, P2, c1, c2)
    J = np.concatenate([_projection_jacobian(P1, X_twin), _projection_jacobian(P2, X_twin)], axis=1)
    cov_twin = np.linalg.inv(np.swapaxes(J, 1, 2) @ J)
    np.testing.assert_allclose(X, X_twin, rtol=0, atol=1e-12 * np.abs(X_twin).max())
    np.testing.assert_allclose(cov0, 0.5 * (cov_twin + np.swapaxes(cov_twin, 1, 2)), rtol=1e-9)


def test_parallel_rays_are_reported_not_nan():
    """Two cameras side by side ([I | 0], [I | -e_x]) and the same image point in both: the rays are
    parallel (the point is at infinity) and cannot be intersected."""
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([np.eye(3), [[-1.0], [0.0], [0.0]]])
    X = np.array([[0.2, 0.1, 5.0], [-0.3, 0.2, 4.0]])
    x1 = X[:, :2] / X[:, 2:]
    x2 = (X[:, :2] - [1.0, 0.0]) / X[:, 2:]
    X_hat, _ = triangulate(P1, P2, x1, x2, corrected=True)
    np.testing.assert_allclose(X_hat, X, atol=1e-12)
    with pytest.raises(ValueError, match=r"x1/x2: point 2 cannot be triangulated"):
        triangulate(P1, P2, np.vstack([x1, [[0.3, 0.2]]]), np.vstack([x2, [[0.3, 0.2]]]), corrected=True)
