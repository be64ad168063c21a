"""Method 3 (ML similarity) and Method 1: the compiled core against numpy twins, derivatives against finite
differences, optima against an independent optimiser, closed forms against Umeyama/scikit-image."""

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

import sim3fit
from sim3fit import _core, _core_testing
from sim3fit._validate import covariance_defects
from twins import unpack
from sim3fit.problems import random_problem
from sim3fit.transform import rotation_angle

import twins

IDENTITY_FRAME = (np.zeros(3), 1.0, np.zeros(3), 1.0)


def kernel_row(p, R, t, s, frame=IDENTITY_FRAME):
    c, ia, cp, ib = frame
    return _core.evaluate(p.src, p.dst, np.ascontiguousarray(p.src_cov), np.ascontiguousarray(p.dst_cov),
                         c, ia, cp, ib, np.ascontiguousarray(R), np.asarray(t, float), float(s))


@pytest.fixture(scope="module", params=[0, 1, 2])
def problem(request):
    return random_problem(request.param, n=15, noise=0.05, condition=100.0)


def test_kernel_matches_numpy_twin(problem):
    p = problem
    R = Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix() @ p.truth.R
    t, s = p.truth.t + 0.01, p.truth.s * 1.02
    J, _, nbad, g, H = unpack(kernel_row(p, R, t, s))
    assert nbad == 0
    assert J == pytest.approx(twins.cost(p.src, p.dst, p.src_cov, p.dst_cov, R, t, s), rel=1e-12)
    np.testing.assert_allclose(g, twins.gradient(p.src, p.dst, p.src_cov, p.dst_cov, R, t, s), rtol=1e-10, atol=1e-10 * np.abs(g).max())
    np.testing.assert_allclose(H, twins.gauss_newton_hessian(p.src, p.dst, p.src_cov, p.dst_cov, R, t, s), rtol=1e-10, atol=1e-12 * np.abs(H).max())


def test_shared_covariance_equals_per_point(problem):
    p = problem
    C = p.dst_cov[0]
    args = (p.src, p.dst, np.zeros((1, 3, 3)), C.reshape(1, 3, 3)) + IDENTITY_FRAME
    shared = _core.evaluate(*args, p.truth.R.copy(), p.truth.t.copy(), p.truth.s)
    args = (p.src, p.dst, np.zeros((15, 3, 3)), np.repeat(C[None], 15, axis=0)) + IDENTITY_FRAME
    per_point = _core.evaluate(*args, p.truth.R.copy(), p.truth.t.copy(), p.truth.s)
    for x, y in zip(unpack(shared), unpack(per_point)):
        np.testing.assert_allclose(x, y, rtol=1e-14, atol=0)


def test_normalised_frame_gives_the_same_cost(problem):
    p = problem
    c, cp = p.src.mean(0), p.dst.mean(0)
    a, b = 2.5, 0.7
    R, t, s = p.truth.R, p.truth.t, p.truth.s
    tau, sigma = (s * R @ c + t - cp) / b, s * a / b
    J_user = unpack(kernel_row(p, R, t, s))[0]
    J_norm = unpack(kernel_row(p, R, tau, sigma, (c, 1 / a, cp, 1 / b)))[0]
    assert J_norm == pytest.approx(J_user, rel=1e-12)


def test_gradient_against_central_differences(problem):
    """The full gradient, ∂J/∂s included (eq. (20) drops the s-dependence of W), by central
    differences of the twin's J through the update (32)."""
    p = problem
    R = Rotation.from_rotvec([0.3, 0.1, -0.2]).as_matrix() @ p.truth.R
    t, s = p.truth.t - 0.05, p.truth.s * 0.9
    g = unpack(kernel_row(p, R, t, s))[3]
    h = 1e-6
    fd = np.zeros(7)
    for i in range(7):
        x = np.zeros(7)
        x[i] = h
        Jp = twins.cost(p.src, p.dst, p.src_cov, p.dst_cov, *twins.perturbed(R, t, s, x))
        Jm = twins.cost(p.src, p.dst, p.src_cov, p.dst_cov, *twins.perturbed(R, t, s, -x))
        fd[i] = (Jp - Jm) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-7 * np.abs(fd).max())


def test_printed_scale_derivative_is_incomplete(problem):
    """Documents erratum 1: (20) as printed differs from the true ∂J/∂s."""
    p = problem
    R, t, s = p.truth.R, p.truth.t, p.truth.s
    g = unpack(kernel_row(p, R, t, s))[3]
    printed = 0.0
    for a in range(len(p.src)):
        e = p.dst[a] - s * R @ p.src[a] - t
        W = np.linalg.inv(s**2 * R @ p.src_cov[a] @ R.T + p.dst_cov[a])
        printed -= (R @ p.src[a]) @ W @ e
    assert abs(printed - g[6]) > 1e-3 * abs(g[6])


def test_hessian_against_differences_of_gradient_at_zero_residual():
    p = random_problem(7, n=12, noise=0.0, condition=50.0, scale=0.9)
    R, t, s = p.truth.R, p.truth.t, p.truth.s
    H = unpack(kernel_row(p, R, t, s))[4]
    h = 1e-6
    fd = np.zeros((7, 7))
    for i in range(7):
        x = np.zeros(7)
        x[i] = h
        gp = unpack(kernel_row(p, *twins.perturbed(R, t, s, x)))[3]
        gm = unpack(kernel_row(p, *twins.perturbed(R, t, s, -x)))[3]
        fd[:, i] = (gp - gm) / (2 * h)
    np.testing.assert_allclose(H, fd, rtol=1e-6, atol=1e-7 * np.abs(H).max())
    # erratum 2: (29) with its factor s would be wrong here since s = 0.9
    Ht_s_printed = s * H[3:6, 6]
    assert np.abs(Ht_s_printed - fd[3:6, 6]).max() > 1e-3 * np.abs(fd[3:6, 6]).max()


@pytest.mark.parametrize("angle", [None, 1e-7, 0.5, np.pi - 1e-6, np.pi])
@pytest.mark.parametrize("offset,extent", [(0.0, 1.0), (4.2e6, 300.0), (1e7, 1e3)])
def test_noise_free_recovery(angle, offset, extent):
    seed = int(1e3 * (angle or 0.3)) + int(offset % 97)
    p = random_problem(seed, n=10, noise=0.0, condition=1e3, angle=angle, offset=offset, extent=extent)
    for fix_scale in (False, True):
        truth = p.truth if not fix_scale else sim3fit.Similarity(p.truth.R, p.truth.t, 1.0)
        dst = truth.apply(p.src_true)
        f = sim3fit.fit_similarity(p.src, dst, p.src_cov, p.dst_cov, parameters="rigid" if fix_scale else "similarity")
        assert f.converged, f.message
        assert rotation_angle(f.R @ truth.R.T) <= 1e-9
        assert abs(f.s - truth.s) <= 1e-9 * truth.s
        scale = max(np.abs(dst).max(), 1.0)
        assert np.abs(f.t - truth.t).max() <= 1e-9 * scale


def test_ml_reverse_fit_is_the_inverse():
    p = random_problem(11, n=25, noise=0.05, condition=30.0)
    fwd = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    rev = sim3fit.fit_similarity(p.dst, p.src, p.dst_cov, p.src_cov)
    inv = rev.transform.inverse()
    assert rotation_angle(fwd.R @ inv.R.T) < 1e-10
    assert fwd.s == pytest.approx(inv.s, rel=1e-10)
    np.testing.assert_allclose(fwd.t, inv.t, atol=1e-9 * np.abs(fwd.t).max())
    assert fwd.cost == pytest.approx(rev.cost, rel=1e-10)


def test_exact_source_identity_target_is_umeyama():
    """src_cov = 0, dst_cov = I makes J the plain least squares of Umeyama (1991)."""
    skimage_transform = pytest.importorskip("skimage.transform")
    p = random_problem(5, n=40, noise=0.1)
    f = sim3fit.fit_similarity(p.src, p.dst, np.zeros((3, 3)), np.eye(3))
    R, t, s = twins.umeyama(p.src, p.dst)
    assert rotation_angle(f.R @ R.T) < 1e-12
    assert f.s == pytest.approx(s, rel=1e-12)
    np.testing.assert_allclose(f.t, t, atol=1e-12)
    ST = skimage_transform.SimilarityTransform
    if hasattr(ST, "from_estimate"):
        M = ST.from_estimate(p.src, p.dst).params
    else:  # scikit-image < 0.26
        T = ST(dimensionality=3)
        assert T.estimate(p.src, p.dst)
        M = T.params
    np.testing.assert_allclose(f.transform.as_matrix(), M, atol=1e-10)


def test_covariance_scaling_changes_only_the_cost():
    p = random_problem(8, n=20, noise=0.05, condition=100.0)
    f1 = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    c = 37.5
    f2 = sim3fit.fit_similarity(p.src, p.dst, c * p.src_cov, c * p.dst_cov)
    assert rotation_angle(f1.R @ f2.R.T) < 1e-12
    assert f1.s == pytest.approx(f2.s, rel=1e-12)
    np.testing.assert_allclose(f1.t, f2.t, atol=1e-12)
    assert f2.cost == pytest.approx(f1.cost / c, rel=1e-10)
    np.testing.assert_allclose(f2.covariance, f1.covariance, rtol=1e-8)
    np.testing.assert_allclose(f2.covariance_apriori, c * f1.covariance_apriori, rtol=1e-8)


@pytest.mark.parametrize("seed", range(6))
def test_ml_is_a_verified_minimum(seed):
    p = random_problem(100 + seed, n=8 + 7 * seed, noise=0.08, condition=1e3, offset=seed * 1e3)
    f = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    assert f.converged, f.message
    iso = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method="isotropic")
    assert f.cost <= iso.cost
    # gradient vanishes relative to its size at Method 1
    J_at = lambda x: twins.cost(p.src, p.dst, p.src_cov, p.dst_cov, *twins.perturbed(f.R, f.t, f.s, x))
    scale = np.abs(twins.gradient(p.src, p.dst, p.src_cov, p.dst_cov, iso.R, iso.t, iso.s)).max()
    assert np.abs(f.gradient).max() <= 1e-7 * scale
    # an independent optimiser (Nelder–Mead then BFGS, numerical derivatives) finds nothing lower
    x0 = np.zeros(7)
    res = minimize(J_at, x0, method="BFGS", options={"gtol": 1e-12})
    assert res.fun >= f.cost * (1 - 1e-10)
    res = minimize(J_at, x0 + 1e-3, method="Nelder-Mead", options={"xatol": 1e-12, "fatol": 1e-14, "maxiter": 4000})
    assert res.fun >= f.cost * (1 - 1e-10)


def test_statistics_fields_are_consistent():
    p = random_problem(21, n=30, noise=0.03, condition=20.0)
    f = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    assert f.dof == 3 * 30 - 7
    assert f.noise_level == pytest.approx(np.sqrt(2 * f.cost / f.dof))
    np.testing.assert_allclose(f.covariance, f.noise_level**2 * f.covariance_apriori)
    np.testing.assert_allclose(f.std_errors, np.sqrt(np.diag(f.covariance)))
    assert 0.0 <= f.p_value <= 1.0
    assert f.covariance.shape == (7, 7)
    with pytest.raises(Exception):
        f.R[0, 0] = 1.0
    with pytest.raises(Exception):
        f.s = 2.0
    r = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, parameters="rigid")
    assert r.s == 1.0 and r.dof == 3 * 30 - 6 and r.covariance.shape == (6, 6)


def test_apriori_covariance_matches_kcr_at_truth_for_exact_data():
    p = random_problem(4, n=20, noise=0.0, condition=50.0, scale=0.8)
    f = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    bound = sim3fit.kcr_bound(p.src_true, p.src_cov, p.dst_cov, p.truth)
    np.testing.assert_allclose(f.covariance_apriori, bound, rtol=1e-8, atol=1e-14)
    # and against the numpy twin of H in the user frame
    H = twins.gauss_newton_hessian(p.src_true, p.dst_true, p.src_cov, p.dst_cov, p.truth.R, p.truth.t, p.truth.s)
    np.testing.assert_allclose(bound, np.linalg.inv(H), rtol=1e-7, atol=1e-12)


def test_isotropic_method_is_the_papers_method_1():
    p = random_problem(9, n=30, noise=0.05)
    f = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method="isotropic")
    c, cp = p.src.mean(0), p.dst.mean(0)
    u, up = p.src - c, p.dst - cp
    s = np.sqrt((up**2).sum() / (u**2).sum())
    U, _, Vt = np.linalg.svd((up / s).T @ u)
    R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    assert f.s == pytest.approx(s, rel=1e-14)
    assert rotation_angle(f.R @ R.T) < 1e-13
    np.testing.assert_allclose(f.t, cp - s * R @ c, atol=1e-13)
    assert np.linalg.det(f.R) == pytest.approx(1.0)
    assert f.cost == pytest.approx(twins.cost(p.src, p.dst, p.src_cov, p.dst_cov, f.R, f.t, f.s), rel=1e-12)


def test_isotropic_covariance_against_numerical_jacobian():
    p = random_problem(13, n=9, noise=0.05, condition=10.0, offset=50.0)
    f = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method="isotropic")
    cov = _estimator_jacobian_covariance(p, "isotropic", f.R, h=1e-6)
    np.testing.assert_allclose(f.covariance_apriori, cov, rtol=1e-5, atol=1e-8 * np.abs(cov).max())


def test_rotation_only_lm_is_a_minimum():
    p = random_problem(31, n=12, noise=0.05, condition=100.0, scale=1.0)
    dst = p.dst - p.truth.t  # rotation about the origin only
    f = sim3fit.fit_rotation(p.src, dst, p.src_cov, p.dst_cov)
    assert f.converged
    J_at = lambda w: twins.cost(p.src, dst, p.src_cov, p.dst_cov, Rotation.from_rotvec(w).as_matrix() @ f.R, np.zeros(3), 1.0)
    res = minimize(J_at, np.zeros(3), method="BFGS", options={"gtol": 1e-12})
    assert res.fun >= f.cost * (1 - 1e-10)
    assert f.dof == 33


def _estimator_jacobian_covariance(p, method, R_ref, h=1e-6):
    """Σ_α J_α V_α J_αᵀ with J_α the central-difference Jacobian of the whole estimator."""

    def params(src, dst):
        g = sim3fit.fit_similarity(src, dst, p.src_cov, p.dst_cov, method=method)
        w = Rotation.from_matrix(g.R @ R_ref.T).as_rotvec()
        return np.concatenate([w, g.t, [g.s]])

    cov = np.zeros((7, 7))
    for which, V in ((0, p.src_cov), (1, p.dst_cov)):
        for a in range(len(p.src)):
            Ja = np.zeros((7, 3))
            for k in range(3):
                pts = [p.src.copy(), p.dst.copy()]
                pts[which][a, k] += h
                plus = params(*pts)
                pts[which][a, k] -= 2 * h
                minus = params(*pts)
                Ja[:, k] = (plus - minus) / (2 * h)
            cov += Ja @ V[a] @ Ja.T
    return cov


def test_ml_rotation_covariance_against_numerical_jacobian():
    """Method 2's first-order covariance (exact in the limit of small noise)."""
    p = random_problem(17, n=8, noise=1e-6, condition=30.0, offset=20.0)
    f = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method="ml-rotation")
    assert f.converged, f.message
    cov = _estimator_jacobian_covariance(p, "ml-rotation", f.R, h=1e-5)
    np.testing.assert_allclose(f.covariance_apriori, cov, rtol=1e-4, atol=1e-7 * np.abs(cov).max())


def test_ml_covariance_is_the_estimators_first_order_covariance():
    """For Method 3 too, H⁻¹ is the first-order covariance of the estimate (small noise)."""
    p = random_problem(19, n=7, noise=1e-6, condition=30.0, offset=-5.0)
    f = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    cov = _estimator_jacobian_covariance(p, "ml", f.R, h=1e-5)
    np.testing.assert_allclose(f.covariance_apriori, cov, rtol=1e-4, atol=1e-7 * np.abs(cov).max())


def test_method_2_is_fns_on_centred_rms_scaled_data():
    from sim3fit._fns import fns_rotation

    p = random_problem(23, n=25, noise=0.05, condition=100.0)
    f = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method="ml-rotation")
    c, cp = p.src.mean(0), p.dst.mean(0)
    u, up = p.src - c, p.dst - cp
    s = np.sqrt((up**2).sum() / (u**2).sum())
    R, _, ok, _ = fns_rotation(u, up / s, p.src_cov, p.dst_cov / s**2)
    assert ok and rotation_angle(R @ f.R.T) < 1e-10
    assert f.s == pytest.approx(s, rel=1e-14)
    np.testing.assert_allclose(f.t, cp - s * f.R @ c, atol=1e-12)
    assert f.cost == pytest.approx(twins.cost(p.src, p.dst, p.src_cov, p.dst_cov, f.R, f.t, f.s), rel=1e-12)
    ml = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    iso = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method="isotropic")
    assert ml.cost <= f.cost <= iso.cost


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("angle,noise", [(None, 0.05), (0.3, 0.05), (np.pi - 1e-6, 0.05), (1e-6, 0.02),
                                         (None, 1e-5)])
def test_fit_rotation_solvers_agree(angle, noise, seed):
    """FNS and LM minimise the same J. Nearly exact data use noise 1e-5: with smaller residuals
    the rounding of J itself (relative ~eps·|u|/|e|) exceeds the 1e-10 compared here."""
    p = random_problem(29 + seed, n=8 + 10 * seed, noise=noise, condition=300.0, angle=angle, scale=1.0)
    dst = p.dst - p.truth.t
    a = sim3fit.fit_rotation(p.src, dst, p.src_cov, p.dst_cov, solver="fns")
    b = sim3fit.fit_rotation(p.src, dst, p.src_cov, p.dst_cov, solver="lm")
    assert a.converged and b.converged
    assert rotation_angle(a.R @ b.R.T) <= 1e-9
    assert a.cost == pytest.approx(b.cost, rel=1e-10)
    np.testing.assert_allclose(a.covariance_apriori, b.covariance_apriori, rtol=1e-6)
    # an independent optimiser from the FNS result finds nothing lower
    J_at = lambda w: twins.cost(p.src, dst, p.src_cov, p.dst_cov, Rotation.from_rotvec(w).as_matrix() @ a.R, np.zeros(3), 1.0)
    res = minimize(J_at, np.zeros(3), method="BFGS", options={"gtol": 1e-14})
    assert res.fun >= a.cost * (1 - 1e-10)


def test_isotropic_equal_covariances_make_method_2_method_1():
    p = random_problem(31, n=15, noise=0.05)
    b = sim3fit.fit_similarity(p.src, p.dst, method="isotropic")
    # with V' = s²·V (s Method 1's scale) the weights are uniform: the ML rotation is the SVD one
    s = b.s
    a = sim3fit.fit_similarity(p.src, p.dst, np.eye(3), np.eye(3) * s**2, method="ml-rotation")
    assert rotation_angle(a.R @ b.R.T) < 1e-12


@pytest.mark.parametrize("case", ["per-point", "shared", "shared-small", "rigid", "ecef", "src-exact"])
def test_compiled_pipeline_equals_stepwise_reference(case):
    """sim3fit._core.fit_ml (one compiled call) against the step-by-step numpy reference (tests/reference.py),
    shared covariances included."""
    from reference import fit_stepwise as _fit_stepwise

    n = 9 if case == "shared-small" else 40
    p = random_problem(41, n=n, noise=0.05, condition=100.0, offset=4e6 if case == "ecef" else 0.0,
                       extent=300.0 if case == "ecef" else 1.0, exact_src=case == "src-exact")
    Vs, Vd = p.src_cov, p.dst_cov
    if case.startswith("shared"):
        Vs, Vd = p.src_cov[0], p.dst_cov[0]
    fix_scale = case == "rigid"
    a = sim3fit.fit_similarity(p.src, p.dst, Vs, Vd, parameters="rigid" if fix_scale else "similarity")
    b = _fit_stepwise(p.src, p.dst, Vs, Vd, "ml", fix_scale, None, 100, 0.0)
    assert a.converged and b.converged
    assert rotation_angle(a.R @ b.R.T) < 1e-12
    assert a.s == pytest.approx(b.s, rel=1e-13)
    np.testing.assert_allclose(a.t, b.t, rtol=0, atol=1e-12 * max(1.0, np.abs(p.dst).max()))
    assert a.cost == pytest.approx(b.cost, rel=1e-11)
    np.testing.assert_allclose(a.covariance_apriori, b.covariance_apriori, rtol=1e-9,
                               atol=1e-12 * np.abs(b.covariance_apriori).max())
    np.testing.assert_allclose(a.gradient, b.gradient, rtol=0, atol=1e-9 * max(1.0, np.abs(b.gradient).max()))
    assert a.warnings == b.warnings


@pytest.mark.parametrize("case", ["per-point", "shared", "rigid", "ecef", "src-exact"])
def test_compiled_method_1_equals_stepwise_reference(case):
    """sim3fit._core.fit_isotropic against the numpy path (closed form, J, first-order covariance)."""
    from reference import fit_stepwise as _fit_stepwise

    p = random_problem(43, n=30, noise=0.05, condition=100.0, offset=4e6 if case == "ecef" else 0.0,
                       extent=300.0 if case == "ecef" else 1.0, exact_src=case == "src-exact")
    Vs, Vd = (p.src_cov[0], p.dst_cov[0]) if case == "shared" else (p.src_cov, p.dst_cov)
    fix_scale = case == "rigid"
    a = sim3fit.fit_similarity(p.src, p.dst, Vs, Vd, method="isotropic", parameters="rigid" if fix_scale else "similarity")
    b = _fit_stepwise(p.src, p.dst, Vs, Vd, "isotropic", fix_scale, None, 100, 0.0)
    assert rotation_angle(a.R @ b.R.T) < 1e-13
    assert a.s == pytest.approx(b.s, rel=1e-14)
    np.testing.assert_allclose(a.t, b.t, rtol=0, atol=1e-12 * max(1.0, np.abs(p.dst).max()))
    assert a.cost == pytest.approx(b.cost, rel=1e-11)
    np.testing.assert_allclose(a.covariance_apriori, b.covariance_apriori, rtol=1e-9,
                               atol=1e-12 * np.abs(b.covariance_apriori).max())
    assert a.warnings == b.warnings and a.message == b.message and a.converged


def test_eigh3_against_lapack():
    from sim3fit._core_testing import eigh3

    rng = np.random.default_rng(0)
    for cond in (1.0, 1e3, 1e8, 1e14):
        for _ in range(20):
            Q = Rotation.random(random_state=rng).as_matrix()
            S = Q @ np.diag([1.0, rng.uniform(1 / cond, 1), 1 / cond]) @ Q.T
            w, E = eigh3(S)
            np.testing.assert_allclose(w, np.linalg.eigvalsh(S), rtol=0, atol=1e-14)
            np.testing.assert_allclose(E @ np.diag(w) @ E.T, S, atol=1e-14)
            np.testing.assert_allclose(E.T @ E, np.eye(3), atol=1e-14)


def test_closed_form_eigenvalues_against_lapack():
    """The core's closed-form 3×3 eigenvalues (used for the cheap tests of the frame, whose
    thresholds are 1e-8 and 1e-4 of the largest): within 2e-13 of the largest eigenvalue (the
    header's stated accuracy; 8.5e-14 measured), for any spread, repeated values and multiples of
    the identity."""
    rng = np.random.default_rng(4)
    for cond in (1.0, 1e3, 1e8, 1e16):
        for _ in range(200):
            Q = Rotation.random(random_state=rng).as_matrix()
            lam = np.sort(np.array([1.0, rng.uniform(1 / cond, 1), 1 / cond]) * 10.0 ** rng.uniform(-100, 100))
            S = Q @ np.diag(lam) @ Q.T
            S = 0.5 * (S + S.T)
            w = _core_testing.eigvalsh3(S)
            np.testing.assert_allclose(w, np.linalg.eigvalsh(S), rtol=0, atol=2e-13 * lam[-1])
    for S in (np.eye(3) * 7.0, np.diag([1.0, 1.0, 2.0]), np.zeros((3, 3))):
        np.testing.assert_allclose(_core_testing.eigvalsh3(S), np.linalg.eigvalsh(S), atol=1e-15)


def test_status_codes_are_distinct_and_all_have_messages():
    from sim3fit._validate import LM_STATUS_MESSAGES

    codes = list(_core.LmStatus)
    assert len({int(c) for c in codes}) == len(codes)
    assert set(LM_STATUS_MESSAGES) == set(codes)
    p = random_problem(2, n=12, noise=0.05, condition=100.0)
    f = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, max_iter=1)
    assert not f.converged and f.message.startswith("maximum number of iterations (1)")


def _svd_cases(rng):
    for i in range(3000):
        A = rng.standard_normal((3, 3))
        kind = i % 5
        U, s, Vt = np.linalg.svd(A)
        if kind == 1:      # exactly rank 2 (coplanar points)
            A[:, 2] = 0.3 * A[:, 0] - A[:, 1]
        elif kind == 2:    # nearly rank 2
            s[2] = s[0] * 10.0 ** rng.uniform(-16, -4)
            A = (U * s) @ Vt
        elif kind == 3:    # extreme magnitudes
            A = A * 10.0 ** rng.uniform(-150, 150)
        elif kind == 4:    # reflections
            A = A @ np.diag([1.0, 1.0, -1.0])
        yield kind, A


def test_svd3_against_lapack():
    """The core's 3×3 Jacobi SVD: orthogonal factors, reconstruction and singular values to a few
    eps, and the same Method-1 rotation U·diag(1, 1, det)·Vᵀ as numpy's LAPACK SVD."""
    rng = np.random.default_rng(21)

    def rotation(U, Vt):
        d = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
        return U @ np.diag([1.0, 1.0, d]) @ Vt

    for kind, A in _svd_cases(rng):
        U, s, Vt = _core_testing.svd3(A)
        U2, s2, Vt2 = np.linalg.svd(A)
        assert np.all(np.diff(s) <= 0)
        np.testing.assert_allclose(s, s2, rtol=0, atol=4e-15 * s2[0])
        np.testing.assert_allclose(U @ U.T, np.eye(3), atol=4e-15)
        np.testing.assert_allclose(Vt @ Vt.T, np.eye(3), atol=4e-15)
        np.testing.assert_allclose((U * s) @ Vt, A, rtol=0, atol=4e-15 * s2[0])
        np.testing.assert_allclose(rotation(U, Vt), rotation(U2, Vt2), atol=1e-12)
    for A in (np.zeros((3, 3)), np.outer([1.0, 2.0, 3.0], [0.0, 1.0, 1.0]), np.eye(3), np.diag([3.0, 2.0, 2.0])):
        U, s, Vt = _core_testing.svd3(A)     # rank < 2 and repeated values: still a valid factorisation
        np.testing.assert_allclose(U @ U.T, np.eye(3), atol=1e-15)
        np.testing.assert_allclose((U * s) @ Vt, A, atol=1e-15)


@pytest.mark.parametrize("case", ["per-point", "shared", "rigid", "ecef", "src-exact"])
def test_compiled_method_2_equals_stepwise_reference(case):
    """Method 2 in the core (checks, frame, FNS, J, first-order covariance) against the numpy
    reference (the same FNS on the normalised data, the numpy covariance formulas)."""
    from reference import fit_stepwise

    p = random_problem(47, n=25, noise=0.05, condition=100.0, offset=4e6 if case == "ecef" else 0.0,
                       extent=300.0 if case == "ecef" else 1.0, exact_src=case == "src-exact")
    Vs, Vd = (p.src_cov[0], p.dst_cov[0]) if case == "shared" else (p.src_cov, p.dst_cov)
    fix_scale = case == "rigid"
    a = sim3fit.fit_similarity(p.src, p.dst, Vs, Vd, method="ml-rotation", parameters="rigid" if fix_scale else "similarity")
    b = fit_stepwise(p.src, p.dst, Vs, Vd, "ml-rotation", fix_scale, None, 100, 0.0)
    assert a.converged and b.converged and a.iterations == b.iterations
    assert rotation_angle(a.R @ b.R.T) < 1e-11
    assert a.s == pytest.approx(b.s, rel=1e-13)
    scale = max(1.0, np.abs(p.dst).max())
    np.testing.assert_allclose(a.t, b.t, rtol=0, atol=1e-11 * scale)
    assert a.cost == pytest.approx(b.cost, rel=1e-9)
    np.testing.assert_allclose(a.covariance_apriori, b.covariance_apriori, rtol=1e-8,
                               atol=1e-11 * np.abs(b.covariance_apriori).max())
    assert a.warnings == b.warnings and a.message == b.message


@pytest.mark.parametrize("solver", ["lm", "fns"])
@pytest.mark.parametrize("exact_src", [False, True])
def test_compiled_rotation_fit_equals_stepwise_reference(solver, exact_src):
    from reference import fit_rotation_reference

    p = random_problem(49, n=20, noise=0.05, condition=100.0, scale=1.0, exact_src=exact_src)
    dst = p.dst - p.truth.t  # a pure rotation about the origin
    a = sim3fit.fit_rotation(p.src, dst, p.src_cov, p.dst_cov, solver=solver)
    b = fit_rotation_reference(p.src, dst, p.src_cov, p.dst_cov, solver=solver)
    assert a.converged and b.converged and a.iterations == b.iterations
    assert rotation_angle(a.R @ b.R.T) < 1e-12
    assert a.cost == pytest.approx(b.cost, rel=1e-10)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-8)
    assert a.warnings == b.warnings and a.message == b.message


@pytest.mark.parametrize("fix_scale", [False, True])
def test_compiled_kcr_bound_equals_reference(fix_scale):
    from reference import kcr_bound_reference

    p = random_problem(51, n=30, noise=0.0, condition=100.0, offset=4e6, extent=300.0)
    a = sim3fit.kcr_bound(p.src_true, p.src_cov, p.dst_cov, p.truth, parameters="rigid" if fix_scale else "similarity")
    b = kcr_bound_reference(p.src_true, p.src_cov, p.dst_cov, p.truth, fix_scale=fix_scale)
    np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-12 * np.abs(b).max())


def test_compiled_fit_from_init_equals_stepwise_reference():
    from reference import fit_stepwise

    p = random_problem(53, n=30, noise=0.05, condition=100.0)
    init = sim3fit.Similarity(p.truth.R, p.truth.t + 0.05, p.truth.s * 1.01)
    a = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, init=init)
    b = fit_stepwise(p.src, p.dst, p.src_cov, p.dst_cov, "ml", False, init, 100, 0.0)
    assert a.converged and b.converged and a.iterations == b.iterations
    assert rotation_angle(a.R @ b.R.T) < 1e-12
    assert a.cost == pytest.approx(b.cost, rel=1e-11)
    np.testing.assert_allclose(a.covariance_apriori, b.covariance_apriori, rtol=1e-9)


def test_a_small_negative_eigenvalue_is_refused_by_the_core_and_its_twin():
    # eigenvalues (1, 1e-5, −7e-8): every principal minor was above −1e-10 (det = −7e-13)
    Q = Rotation.from_rotvec([0.3, -0.8, 0.5]).as_matrix()
    C = Q @ np.diag([1.0, 1e-5, -7e-8]) @ Q.T
    C = 0.5 * (C + C.T)
    assert covariance_defects(C[None])[0] != 0
    assert _core_testing.covariance_defect(C) == _core.DefectKind.NOT_PSD and not _core_testing.covariance_ok(C)
    ok = Q @ np.diag([1.0, 1e-5, -1e-11]) @ Q.T  # within the tolerance, and exact rank 2 and 1
    for M in (0.5 * (ok + ok.T), np.diag([1.0, 1.0, 0.0]), np.outer([1.0, 2, 3], [1.0, 2, 3])):
        assert covariance_defects(M[None])[0] == 0 and _core_testing.covariance_ok(M)
    p = random_problem(2, n=6)
    with pytest.raises(ValueError, match=r"src_cov\[0\] is not positive semi-definite"):
        sim3fit.fit_similarity(p.src, p.dst, np.broadcast_to(C * 1e-4, (6, 3, 3)), p.dst_cov)
