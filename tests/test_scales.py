"""Right numbers at the scales users have: ECEF metres with millimetre noise, 100 km networks.

Issue 10: with one shared covariance the ML fit reported J = 18 180 where the true J at its own
estimate was 48.98 (a shortcut through a 6×6 second moment lost the millimetres below float64's
resolution of 6·10⁶ m²). Every covariance form must give the per-point path's numbers to rounding,
and those numbers must be the twin's J at the estimate.
"""

import numpy as np
import pytest

import sim3fit
from twins import cost as twin_cost

SIGMA = 2e-3  # 2 mm


def geodetic_problem(seed, radius, n=30, sigma=SIGMA):
    """n stations on a sphere of `radius` metres, a datum shift of a few ppm and arc-seconds, and
    isotropic noise of `sigma` in both sets."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    src_true = radius * d / np.linalg.norm(d, axis=1)[:, None]
    truth = sim3fit.Similarity.from_rotvec([1e-5, 2e-5, -1e-5], t=[10.0, 20.0, 30.0], s=1 + 1e-6)
    dst = truth.apply(src_true) + rng.normal(scale=sigma, size=(n, 3))
    src = src_true + rng.normal(scale=sigma, size=(n, 3))
    return src, dst, truth


def twin_cost_and_rounding(src, dst, V, T):
    """The twin's J at T for one shared V, and the size of J's change from rounding the stored
    estimate and the coordinates (each residual is known to ~eps·(‖sRr‖ + ‖t‖ + ‖r'‖) at best:
    at 6.4·10⁶ m that is ~10⁻⁹ m against millimetre residuals)."""
    J = twin_cost(src, dst, V, V, T.R, T.t, T.s)
    e = dst - T.apply(src)
    W = np.linalg.inv((T.s**2 + 1.0) * V)  # R V Rᵀ = V for an isotropic V
    size = (T.s * np.linalg.norm(src, axis=1) + np.linalg.norm(T.t) + np.linalg.norm(dst, axis=1))
    return J, 8 * np.finfo(float).eps * float(np.sum(np.linalg.norm(e @ W, axis=1) * size))


def forms(n, sigma=SIGMA):
    """The covariance forms of one isotropic σ² per point, each as (src_cov, dst_cov)."""
    V = sigma**2 * np.eye(3)
    per_point = np.broadcast_to(V, (n, 3, 3)).copy()
    return {"per-point": (per_point, per_point.copy()), "shared": (V, V), "scalar": (sigma**2, sigma**2),
            "per-point variances (N,)": (np.full(n, sigma**2), np.full(n, sigma**2)),
            "per-axis variances (N, 3)": (np.full((n, 3), sigma**2), np.full((n, 3), sigma**2))}


@pytest.mark.parametrize("radius", [6371e3, 100e3])
def test_anisotropic_per_axis_variances_equal_their_matrices(radius):
    """(N, 3) per-axis and (N,) variances at ECEF scale are the diagonal matrices they stand for."""
    src, dst, _ = geodetic_problem(5, radius)
    rng = np.random.default_rng(2)
    axes_s = (1e-3 * rng.uniform(1, 5, size=(len(src), 3))) ** 2
    axes_d = (1e-3 * rng.uniform(1, 5, size=(len(src), 3))) ** 2
    a = sim3fit.fit_similarity(src, dst, axes_s, axes_d)
    b = sim3fit.fit_similarity(src, dst, np.einsum("ni,ij->nij", axes_s, np.eye(3)),
                               np.einsum("ni,ij->nij", axes_d, np.eye(3)))
    assert a.cost == pytest.approx(b.cost, rel=1e-12)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-10)
    var_s, var_d = axes_s[:, 0], axes_d[:, 1]
    a = sim3fit.fit_similarity(src, dst, var_s, var_d)
    b = sim3fit.fit_similarity(src, dst, var_s[:, None, None] * np.eye(3), var_d[:, None, None] * np.eye(3))
    assert a.cost == pytest.approx(b.cost, rel=1e-12)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-10)


def test_exact_points_by_a_scalar_zero():
    """src_cov = 0: the source points are exact; the same as zero matrices."""
    src, dst, _ = geodetic_problem(6, 6371e3)
    a = sim3fit.fit_similarity(src, dst, 0.0, SIGMA**2)
    b = sim3fit.fit_similarity(src, dst, np.zeros((len(src), 3, 3)), np.full(len(src), SIGMA**2))
    assert a.converged and a.cost == pytest.approx(b.cost, rel=1e-12)


def test_a_3x3_array_is_one_matrix_also_for_three_points():
    src, dst, _ = geodetic_problem(7, 1e3, n=3)
    V = np.diag([1.0, 2.0, 3.0]) * SIGMA**2  # not three per-axis rows
    a = sim3fit.fit_similarity(src, dst, V, V, method="isotropic")
    b = sim3fit.fit_similarity(src, dst, np.stack([V] * 3), np.stack([V] * 3), method="isotropic")
    assert a.cost == pytest.approx(b.cost, rel=1e-12)


@pytest.mark.parametrize("radius", [6371e3, 100e3, 1e3])
@pytest.mark.parametrize("method", ["ml", "isotropic"])
@pytest.mark.parametrize("fix_scale", [False, True])
def test_shared_covariance_equals_per_point_at_geodetic_scale(radius, method, fix_scale):
    src, dst, _ = geodetic_problem(1, radius)
    fits = {name: sim3fit.fit_similarity(src, dst, Vs, Vd, method=method, parameters="rigid" if fix_scale else "similarity")
            for name, (Vs, Vd) in forms(len(src)).items()}
    ref = fits["per-point"]
    assert ref.converged
    # the per-point number is J at the estimate, by the twin, to the rounding of the estimate
    J, rounding = twin_cost_and_rounding(src, dst, SIGMA**2 * np.eye(3), ref.transform)
    assert abs(ref.cost - J) <= rounding
    for name, f in fits.items():
        assert f.converged, name
        assert f.cost == pytest.approx(ref.cost, rel=1e-12), name
        assert f.noise_level == pytest.approx(ref.noise_level, rel=1e-12), name
        assert f.p_value == pytest.approx(ref.p_value, rel=1e-9, abs=1e-15), name
        np.testing.assert_allclose(f.covariance, ref.covariance, rtol=1e-10,
                                   atol=1e-14 * np.abs(ref.covariance).max(), err_msg=name)
        np.testing.assert_allclose(f.t, ref.t, rtol=0, atol=1e-9 * radius, err_msg=name)


def test_shared_covariance_statistics_are_calibrated_at_ecef_scale():
    """Seeded Monte Carlo: with correctly specified noise, 2J ~ χ²(dof) — mean ε̂² ≈ 1 and the
    p-values uniform — on the shared-covariance path at the Earth's radius."""
    eps2, p = [], []
    for seed in range(200):
        src, dst, _ = geodetic_problem(100 + seed, 6371e3, n=20)
        f = sim3fit.fit_similarity(src, dst, SIGMA**2 * np.eye(3), SIGMA**2 * np.eye(3))
        assert f.converged
        eps2.append(f.noise_level**2)
        p.append(f.p_value)
    dof = 3 * 20 - 7
    # mean of 200 draws of χ²(53)/53: standard error sqrt(2/53/200) = 0.0137; 4 σ
    assert abs(np.mean(eps2) - 1.0) < 4 * np.sqrt(2 / dof / 200)
    assert 0.3 < np.mean(p) < 0.7


def test_paper_example_of_issue_10():
    """The figures of the report: 30 points, R = 6371 km, 2 mm in both sets: J at the estimate,
    ε̂ near 1 and a p-value that is not 0 on the shared path."""
    src, dst, truth = geodetic_problem(1, 6371e3)
    V = SIGMA**2 * np.eye(3)
    f = sim3fit.fit_similarity(src, dst, V, V)
    J, rounding = twin_cost_and_rounding(src, dst, V, f.transform)
    assert abs(f.cost - J) <= rounding and rounding < 1e-4 * J
    assert 0.5 < f.noise_level < 1.5
    assert f.p_value > 1e-3
    # the standard errors of t are those of the per-point path, not 15-35 times larger
    g = sim3fit.fit_similarity(src, dst, np.broadcast_to(V, (30, 3, 3)), np.broadcast_to(V, (30, 3, 3)))
    np.testing.assert_allclose(f.std_errors, g.std_errors, rtol=1e-9)


def test_no_covariances_is_the_identity_at_scale():
    """None for both sets means V0 = I (equal isotropic noise of unknown size): the same numbers
    as the identity given per point, at 100 km."""
    src, dst, _ = geodetic_problem(3, 100e3)
    a = sim3fit.fit_similarity(src, dst)
    I = np.broadcast_to(np.eye(3), (len(src), 3, 3))
    b = sim3fit.fit_similarity(src, dst, I, I)
    assert a.cost == pytest.approx(b.cost, rel=1e-12)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-10)


@pytest.mark.parametrize("radius", [6371e3, 100e3])
def test_batch_shared_covariance_equals_per_point(radius):
    problems = [geodetic_problem(10 + b, radius) for b in range(8)]
    src = np.stack([p[0] for p in problems])
    dst = np.stack([p[1] for p in problems])
    V = SIGMA**2 * np.eye(3)
    shared = sim3fit.fit_similarity_batch(src, dst, V, V)
    full = np.broadcast_to(V, src.shape[:2] + (3, 3)).copy()
    per_point = sim3fit.fit_similarity_batch(src, dst, full, full)
    B, N = src.shape[:2]
    for form in (SIGMA**2, np.full(N, SIGMA**2), np.full((N, 3), SIGMA**2), np.full((B, N), SIGMA**2),
                 np.full((B, N, 3), SIGMA**2), np.broadcast_to(V, (B, 1, 3, 3))):
        other = sim3fit.fit_similarity_batch(src, dst, form, form)
        np.testing.assert_allclose(other.cost, per_point.cost, rtol=1e-12, err_msg=str(np.shape(form)))
        np.testing.assert_allclose(other.covariance, per_point.covariance, rtol=1e-10,
                                   atol=1e-14 * np.abs(per_point.covariance).max())
    assert shared.converged.all() and per_point.converged.all()
    np.testing.assert_allclose(shared.cost, per_point.cost, rtol=1e-12)
    np.testing.assert_allclose(shared.covariance, per_point.covariance, rtol=1e-10,
                               atol=1e-14 * np.abs(per_point.covariance).max())
    for b in range(len(src)):
        single = sim3fit.fit_similarity(src[b], dst[b], V, V)
        assert shared.cost[b] == pytest.approx(single.cost, rel=1e-12)
    # correctly specified noise: ε̂ near 1 (the report: median 24)
    assert 0.6 < np.median(shared.noise_level) < 1.4
