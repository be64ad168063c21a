"""Regressions of the review of 2026-12-15: each test failed before its fix."""

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import sim3fit
from sim3fit import _core
from sim3fit._validate import covariance_defects
from sim3fit.experiments.anisotropic import ray_covariance
from sim3fit.problems import random_problem

da = pytest.importorskip("dask.array")
import sim3fit.dask as sd  # noqa: E402


def test_reevaluation_about_an_axis_with_a_zero_component_settles():
    # ω has no direction but the axis: its other components' standard errors are 0, and the move
    # is measured in θ (it was inf, and every such fit fell back at round 1)
    rng = np.random.default_rng(0)
    src = rng.uniform(-0.4, 0.4, (20, 3)) + [0, 0, 1]
    axis = np.array([0.6, 0.0, 0.8])
    T = sim3fit.Similarity.from_rotvec(0.3 * axis, [0.1, 0, 0.05], 1.1)
    dst = T.apply(src)
    noisy = [x + 0.005 * np.einsum("nij,nj->ni", np.linalg.cholesky(ray_covariance(x)), rng.normal(size=x.shape))
             for x in (src, dst)]
    f = sim3fit.fit_similarity(*noisy, ray_covariance(noisy[0]), ray_covariance(noisy[1]), rotation_axis=axis,
                               covariance_model=lambda a, b: (ray_covariance(a), ray_covariance(b)))
    assert f.converged and f.message == "converged" and f.reevaluations >= 2


def test_the_model_gets_read_only_copies_and_its_defects_are_its_own():
    p = random_problem(1, n=8, noise=0.01)
    seen = []

    def model(a, b):
        seen.append((a, b))
        return p.src_cov, p.dst_cov

    src = p.src.copy()
    sim3fit.fit_similarity(src, p.dst, p.src_cov, p.dst_cov, covariance_model=model)
    a, b = seen[0]
    assert not a.flags.writeable and not b.flags.writeable and not np.shares_memory(a, src)
    bad = p.src_cov.copy()
    bad[3] = -bad[3]
    with pytest.raises(ValueError, match=r"^covariance_model returned a bad src_cov: src_cov\[3\] is not positive"):
        sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, covariance_model=lambda a, b: (bad, p.dst_cov))
    nan = p.dst_cov.copy()
    nan[2, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"^covariance_model returned a bad dst_cov: dst_cov contains NaN"):
        sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, covariance_model=lambda a, b: (p.src_cov, nan))


def test_a_small_negative_eigenvalue_is_refused_by_the_core_and_its_twin():
    # eigenvalues (1, 1e-5, −7e-8): every principal minor was above −1e-10 (det = −7e-13)
    Q = Rotation.from_rotvec([0.3, -0.8, 0.5]).as_matrix()
    C = Q @ np.diag([1.0, 1e-5, -7e-8]) @ Q.T
    C = 0.5 * (C + C.T)
    assert covariance_defects(C[None])[0] != 0
    assert _core.covariance_defect(C) == _core.DefectKind.NOT_PSD and not _core.covariance_ok(C)
    ok = Q @ np.diag([1.0, 1e-5, -1e-11]) @ Q.T  # within the tolerance, and exact rank 2 and 1
    for M in (0.5 * (ok + ok.T), np.diag([1.0, 1.0, 0.0]), np.outer([1.0, 2, 3], [1.0, 2, 3])):
        assert covariance_defects(M[None])[0] == 0 and _core.covariance_ok(M)
    p = random_problem(2, n=6)
    with pytest.raises(ValueError, match=r"src_cov\[0\] is not positive semi-definite"):
        sim3fit.fit_similarity(p.src, p.dst, np.broadcast_to(C * 1e-4, (6, 3, 3)), p.dst_cov)


def test_a_line_of_points_determines_a_rotation_about_another_axis():
    n = 20
    line = np.c_[np.linspace(0, 10, n), 0.5 * np.linspace(0, 10, n), np.zeros(n)]
    T = sim3fit.Similarity.from_rotvec([0, 0, 0.7], [1, 2, 0.3], 1.0)
    rng = np.random.default_rng(0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no collinearity warning either
        f = sim3fit.fit_similarity(line, T.apply(line) + 1e-3 * rng.normal(size=(n, 3)), 1e-6, 1e-6,
                                   rotation_axis=[0, 0, 1], fix_scale=True)
    assert f.converged and abs(f.transform.rotvec[2] - 0.7) < 1e-3
    vertical = np.c_[np.full(n, 2.0), np.full(n, -1.0), np.linspace(0, 10, n)]  # along the axis
    with pytest.raises(sim3fit.GeometryError, match="the points lie on a line"):
        sim3fit.fit_similarity(vertical, T.apply(vertical), 1e-6, 1e-6, rotation_axis=[0, 0, 1], fix_scale=True)


def _exact_cost_isotropic(src, dst, R, t, s, var):
    """J of eq. (9) at the float64 (R, t, s) in exact rational arithmetic (V0 = var·I on both sides)."""
    from fractions import Fraction as F

    Rq, tq, sq = [[F(float(x)) for x in row] for row in R], [F(float(x)) for x in t], F(float(s))
    total = F(0)
    for p, q in zip(src.tolist(), dst.tolist()):
        for i in range(3):
            e = F(q[i]) - sq * sum(Rq[i][k] * F(p[k]) for k in range(3)) - tq[i]
            total += e * e
    return float(total / (2 * (sq * sq * F(var) + F(var))))


def test_an_oblique_axis_at_ecef_scale_reports_the_cost_of_its_own_estimate():
    # fit.cost equals J at the returned (R, t, s), evaluated exactly, to what float64 can hold here.
    # J is poorly conditioned at this geometry: residuals of 1e-5 m at lever arms of 5e4 m from the
    # centroid, so one rounding of s·R·x (eps·|x| ≈ 1e-11 m) moves a residual by 1e-6 of itself;
    # the first-order bound eps·Σ|e_α|(s|x̃_α| + |x̃'_α|)/σ² is 2.2e-6 of J. Measured: the core is
    # 0.03 (axis) and 0.10 (free) of that bound from the exact J on a native AVX2 build, 0.01 and
    # 0.07 on the portable (SSE2) build, and a numpy recomputation in the centred frame 0.01-0.03;
    # so the 2.8e-7 of J by which an earlier version of this test (numpy against fit.cost, 1e-7)
    # failed on another CPU was this rounding, the core's and the test's, not a loss of precision
    # in the core. Rotating the raw ECEF coordinates had moved J by 2e-5 of it,
    # 10x the bound, which this test catches.
    rng = np.random.default_rng(3)
    n, offset, var = 20, np.array([4e6, 3e6, 3.5e6]), 1e-10
    axis = np.array([0.3, -0.2, 0.9]) / np.linalg.norm([0.3, -0.2, 0.9])
    T = sim3fit.Similarity.from_rotvec(0.2 * axis, [5.0, -3.0, 2.0], 1.0 + 3e-6)
    src = rng.uniform(-5e4, 5e4, (n, 3)) + offset
    dst = T.apply(src) + 1e-5 * rng.normal(size=(n, 3))
    V = np.full(n, var)
    for a in (axis, None):
        f = sim3fit.fit_similarity(src, dst, V, V, rotation_axis=a)
        c, cp = src.mean(axis=0), dst.mean(axis=0)
        e = (dst - cp) - f.s * (src - c) @ f.R.T - (f.t + f.s * f.R @ c - cp)
        lever = f.s * np.linalg.norm(src - c, axis=1) + np.linalg.norm(dst - cp, axis=1)
        bound = np.finfo(float).eps * np.sum(np.linalg.norm(e, axis=1) * lever) / (f.s ** 2 * var + var)
        J = _exact_cost_isotropic(src, dst, f.R, f.t, f.s, var)
        assert f.converged and abs(f.cost - J) <= bound, (a, f.cost, J, bound)
    assert np.abs(sim3fit.fit_similarity(src, dst, V, V, rotation_axis=axis).R @ axis - axis).max() < 1e-15


def test_an_axis_almost_along_z_is_not_taken_for_z():
    p = random_problem(4, n=10, noise=0.01)
    axis = np.array([1e-9, 0.0, 1.0])
    f = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, rotation_axis=axis)
    a = axis / np.linalg.norm(axis)
    assert np.abs(f.R @ a - a).max() < 1e-15


def test_batch_shapes_that_are_ambiguous_at_three_problems_of_three_points_are_refused():
    p = [random_problem(10 + b, n=3, noise=0.01) for b in range(3)]
    src, dst = np.stack([q.src for q in p]), np.stack([q.dst for q in p])
    for shape in ((3, 3), (3, 3, 3)):
        with pytest.raises(ValueError, match=r"is ambiguous for a batch of 3 problems of 3 points"):
            sim3fit.fit_similarity_batch(src, dst, np.ones(shape), 1.0)
        with pytest.raises(ValueError, match=r"is ambiguous for a batch of 3 problems of 3 points"):
            sd.fit_similarity_batch(src, dst, np.ones(shape), 1.0)
    r = sim3fit.fit_similarity_batch(src, dst, np.broadcast_to(np.eye(3), (1, 1, 3, 3)), 1.0)  # unambiguous
    assert r.converged.all()


def test_dask_takes_a_shared_covariance_held_by_dask_as_one_matrix_for_every_block():
    ps = [random_problem(20 + b, n=8, noise=0.01) for b in range(12)]
    src, dst = np.stack([q.src for q in ps]), np.stack([q.dst for q in ps])
    shared = ps[0].src_cov  # (N, 3, 3) shared by the problems
    ref = sim3fit.fit_similarity_batch(src, dst, shared, ps[0].dst_cov)
    for chunks in ((8, 3, 3), (2, 3, 3), (1, 3, 3)):
        got = sd.fit_similarity_batch(src, dst, da.from_array(shared, chunks=chunks), ps[0].dst_cov,
                                      chunks=4).compute(scheduler="sync")
        assert np.array_equal(got.R, ref.R) and np.array_equal(got.covariance, ref.covariance)


@pytest.mark.parametrize("kw, message", [
    (dict(threads=0), "threads must be a positive integer"),
    (dict(n_points=[3, 99, 3]), r"n_points\[1\] = 99 is outside \[0, 5\]"),
    (dict(chunks=0), "chunks must be a positive integer"),
])
def test_dask_checks_options_when_called(kw, message):
    src = np.zeros((3, 5, 3))
    with pytest.raises(ValueError, match=message):
        sd.fit_similarity_batch(src, src, **kw)


@pytest.mark.parametrize("src, message", [(None, "src is required, got None"), ("abc", "src must be numeric")])
def test_dask_names_a_bad_src(src, message):
    with pytest.raises(ValueError, match=message):
        sd.fit_similarity_batch(src, np.zeros((3, 5, 3)))


def test_a_huge_problem_size_is_reported_as_given_and_failed_rows_have_no_nan_statistics():
    src = np.zeros((2, 4, 3))
    with pytest.raises(ValueError, match=r"n_points\[0\] = 9223372036854775808 is outside"):
        sim3fit.fit_similarity_batch(src, src, n_points=np.array([2**63, 3], dtype=np.uint64))
    r = sim3fit.fit_similarity_batch(src, src, n_points=[2, 0])
    assert np.all(r.noise_level == np.inf) and np.all(r.p_value == 0.0)
    assert r[0].noise_level == np.inf and r[0].p_value == 0.0
    assert not r.noise_level.flags.writeable and not r.std_errors.flags.writeable
