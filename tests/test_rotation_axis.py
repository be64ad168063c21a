"""A fixed rotation axis (fit_similarity(rotation_axis=...)): one rotation parameter in the core's LM,
lines of points that an axis makes determined, ECEF-scale data, axes near a coordinate axis, and the
re-evaluated covariances about an axis."""

import warnings

import numpy as np
import pytest

import sim3fit
from sim3fit.experiments.anisotropic import ray_covariance
from sim3fit.problems import random_problem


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


def test_a_line_of_points_determines_a_rotation_about_another_axis():
    n = 20
    line = np.c_[np.linspace(0, 10, n), 0.5 * np.linspace(0, 10, n), np.zeros(n)]
    T = sim3fit.Similarity.from_rotvec([0, 0, 0.7], [1, 2, 0.3], 1.0)
    rng = np.random.default_rng(0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no collinearity warning either
        f = sim3fit.fit_similarity(line, T.apply(line) + 1e-3 * rng.normal(size=(n, 3)), 1e-6, 1e-6,
                                   rotation_axis=[0, 0, 1], parameters="rigid")
    assert f.converged and abs(f.transform.rotvec[2] - 0.7) < 1e-3
    vertical = np.c_[np.full(n, 2.0), np.full(n, -1.0), np.linspace(0, 10, n)]  # along the axis
    with pytest.raises(sim3fit.GeometryError, match="the points lie on a line"):
        sim3fit.fit_similarity(vertical, T.apply(vertical), 1e-6, 1e-6, rotation_axis=[0, 0, 1], parameters="rigid")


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
