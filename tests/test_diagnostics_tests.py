"""Baarda's w-test, Pope's τ-test and data snooping (sim3fit.diagnostics) on seeded Monte Carlo.

Clean data, first-order regime (noise 0.5 % of the extent, covariances of condition 100):
  * the w-test's statistic T_α/ε² is χ²₃ (Kolmogorov–Smirnov) and its false-rejection rate is
    α within 4 Monte-Carlo standard errors, over 3000 problems × 10 points (the points of one
    problem are slightly correlated; the standard error is taken as binomial over the 30 000
    tests, sqrt(α(1 − α)/30000) = 0.13 % at α = 0.05);
  * the τ-test's τ²/dof is Beta(3/2, (dof − 3)/2) and its rate is α, on the same problems given V0
    only;
  * a point left out of the fit: T/ε² is χ²₃ and τ²/3 is F(3, dof), over 1000 single fits.
(The full claim at 2000+ trials is this test; benchmarks/robust.py repeats it at larger sizes.)
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

import sim3fit
from sim3fit.problems import random_problem, random_problems

pytestmark = pytest.mark.slow

N_POINTS = 10
EPS = 0.005


def clean_problems(seed, count, n=N_POINTS):
    """count problems of n points, covariances of condition 100 in both sets, noise ε = EPS."""
    return random_problems(seed, count, n, noise=EPS, condition=100.0)


@pytest.fixture(scope="module")
def clean():
    a = clean_problems(20260108, 3000)
    fits = sim3fit.fit_similarity_batch(a["src"], a["dst"], a["src_cov"], a["dst_cov"])
    assert fits.converged.all()
    return fits.diagnostics(a["src"], a["dst"], a["src_cov"], a["dst_cov"])


def rate_within(rejected, alpha, k=4.0):
    n = rejected.size
    rate = rejected.mean()
    se = np.sqrt(alpha * (1 - alpha) / n)
    return abs(rate - alpha) < k * se, rate, se


@pytest.mark.parametrize("alpha", [0.05, 0.01])
def test_w_test_rejects_alpha_of_clean_points(clean, alpha):
    test = clean.w_test(alpha, noise_level=EPS)
    ok, rate, se = rate_within(np.asarray(test.rejected), alpha)
    assert ok, (rate, alpha, se)
    assert (test.test_dof == 3).all()


def test_w_statistic_is_chi2_3(clean):
    stat = np.asarray(clean.w_test(noise_level=EPS).statistic).ravel()
    assert stats.kstest(stat, stats.chi2(3).cdf).pvalue > 0.001
    # and it is not χ² of the plain Mahalanobis size, which ignores the estimated parameters
    naive = np.asarray(clean.mahalanobis_sq).ravel() / EPS**2
    assert stats.kstest(naive, stats.chi2(3).cdf).pvalue < 1e-10


@pytest.mark.parametrize("alpha", [0.05, 0.01])
def test_tau_test_rejects_alpha_of_clean_points(clean, alpha):
    test = clean.tau_test(alpha)
    ok, rate, se = rate_within(np.asarray(test.rejected), alpha)
    assert ok, (rate, alpha, se)


def test_tau_statistic_is_beta(clean):
    dof = clean.dof
    x = np.asarray(clean.tau_test().statistic).ravel() / dof
    assert stats.kstest(x, stats.beta(1.5, (dof - 3) / 2).cdf).pvalue > 0.001
    # the χ²₃ of the w-test would be the wrong reference here (ε̂ is estimated from the same fit)
    assert stats.kstest(x * dof, stats.chi2(3).cdf).pvalue < 1e-6


def test_points_left_out_are_chi2_known_and_f_estimated():
    a = clean_problems(20260109, 1000)
    keep = np.arange(N_POINTS) != 0
    T, J = [], []
    for b in range(1000):
        src, dst, Vs, Vd = a["src"][b], a["dst"][b], a["src_cov"][b], a["dst_cov"][b]
        fit = sim3fit.fit_similarity(src[keep], dst[keep], Vs[keep], Vd[keep])
        d = fit.diagnostics(src, dst, Vs, Vd, in_fit=keep)
        T.append(d.statistic[0])
        J.append(fit.cost)
    dof = 3 * (N_POINTS - 1) - 7
    T, J = np.array(T), np.array(J)
    w, tau = T / EPS**2, T / (2 * J / dof)  # the statistics of the w- and τ-tests
    assert stats.kstest(w, stats.chi2(3).cdf).pvalue > 0.001
    assert stats.kstest(tau / 3, stats.f(3, dof).cdf).pvalue > 0.001
    # the tests compute the same statistics, and the p-values of those distributions
    t_w, t_tau = d.w_test(0.01, noise_level=EPS), d.tau_test(0.01)
    assert t_w.statistic[0] == pytest.approx(w[-1], rel=1e-12) and t_tau.statistic[0] == pytest.approx(tau[-1], rel=1e-12)
    assert t_w.p_value[0] == pytest.approx(stats.chi2.sf(w[-1], 3), rel=1e-9)
    assert t_tau.p_value[0] == pytest.approx(stats.f.sf(tau[-1] / 3, 3, dof), rel=1e-9)
    assert t_tau.critical_value[0] == pytest.approx(3 * stats.f.isf(0.01, 3, dof), rel=1e-9)
    assert t_tau.critical_value[1] == pytest.approx(dof * stats.beta.isf(0.01, 1.5, (dof - 3) / 2), rel=1e-9)


def blundered(seed, n=15, size=12.0, which=(3,)):
    """A clean problem with blunders of `size` σ on dst along the largest axis of W⁻¹."""
    p = random_problem(seed, n=n, noise=EPS, condition=100.0)
    dst = p.dst.copy()
    for k, i in enumerate(which):
        M = p.truth.s**2 * p.truth.R @ p.src_cov[i] @ p.truth.R.T + p.dst_cov[i]
        lam, E = np.linalg.eigh(M)
        dst[i] += (size + 4 * k) * EPS * np.sqrt(lam[-1]) * E[:, -1]
    return p, dst


def test_a_blunder_of_twelve_sigma_is_rejected_by_both_tests():
    p, dst = blundered(4)
    d = sim3fit.fit_similarity(p.src, dst, p.src_cov, p.dst_cov).diagnostics(p.src, dst, p.src_cov, p.dst_cov)
    for t in (d.w_test(0.001, noise_level=EPS), d.tau_test(0.001)):
        assert t.worst() == 3 and t.rejected[3]


def test_data_snooping_removes_the_blunders_largest_first_and_stops():
    p, dst = blundered(6, n=20, which=(3, 11))
    for kind in ("tau", "w"):
        r = sim3fit.data_snooping(p.src, dst, p.src_cov, p.dst_cov, alpha=0.001, test=kind, noise_level=EPS)
        assert r.removed == (11, 3)  # 11 carries the larger blunder
        assert [s.rejected for s in r.steps] == [True, True, False]
        assert [s.n_points for s in r.steps] == [20, 19, 18]
        assert r.inliers.sum() == 18 and not r.inliers[[3, 11]].any()
        assert r.fit.n_points == 18
        # the final test keeps the removed points as points left out: still rejected
        assert r.test.rejected[[3, 11]].all() and not r.test.in_fit[[3, 11]].any()
        np.testing.assert_array_equal(r.test.rejected[r.inliers], False)
        # the last step is the worst accepted point, and its p-value is above alpha
        assert r.steps[-1].p_value > 0.001


def test_data_snooping_on_clean_data_removes_little():
    """Per round, P(the worst of N clean points is rejected) ≤ N·α: over 300 clean problems of 10
    points at α = 0.01 the first round rejects in 10 % or fewer (here: measured)."""
    a = clean_problems(20260110, 300)
    first = [sim3fit.data_snooping(a["src"][b], a["dst"][b], a["src_cov"][b], a["dst_cov"][b], alpha=0.01,
                                   max_removals=0).steps[0].rejected for b in range(300)]
    rate = np.mean(first)
    # Šidák: 1 − (1 − α)^N = 9.6 % for independent tests; SE at 300 problems 1.7 %
    assert 0.02 < rate < 0.16, rate


def test_tau_test_needs_more_dof_than_the_blunder():
    p = random_problem(1, n=3, noise=EPS)
    fit = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)  # dof = 2
    d = fit.diagnostics(p.src, p.dst, p.src_cov, p.dst_cov)
    with pytest.raises(ValueError, match="the τ-test needs more degrees of freedom"):
        d.tau_test()
    t = d.w_test(noise_level=EPS)  # the w-test is defined: on the ranks the data can show
    assert (t.test_dof <= 2).all() and np.isfinite(t.p_value).all()


def test_bad_options():
    p = random_problem(1, n=8, noise=EPS)
    d = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov).diagnostics(p.src, p.dst, p.src_cov, p.dst_cov)
    for alpha in (0, 1, -0.1, float("nan"), True, "0.05"):
        with pytest.raises(ValueError, match=r"alpha must be a number in \(0, 1\)"):
            d.w_test(alpha)
    for eps in (0, -1, float("inf")):
        with pytest.raises(ValueError, match="noise_level must be a finite number > 0"):
            d.w_test(0.01, noise_level=eps)
    # None is "ε unknown, estimated" (docs/conventions.md): that test is the τ-test
    with pytest.raises(ValueError, match=r"^noise_level=None: the w-test needs the noise level ε known .*use the "
                                         r"τ-test \(tau_test, test='tau'\)$"):
        d.w_test(0.01, noise_level=None)
    with pytest.raises(ValueError, match=r"^noise_level=None: the w-test needs"):
        sim3fit.data_snooping(p.src, p.dst, p.src_cov, p.dst_cov, test="w", noise_level=None)
    with pytest.raises(ValueError, match=r"test must be one of \('w', 'tau'\)"):
        sim3fit.data_snooping(p.src, p.dst, p.src_cov, p.dst_cov, test="baarda")
    with pytest.raises(ValueError, match="max_removals must be an integer >= 0 or None"):
        sim3fit.data_snooping(p.src, p.dst, p.src_cov, p.dst_cov, max_removals=-1)


def test_gps_stations_the_tau_test_accuses_p1():
    """docs/outliers.md: with ε estimated, P1 (τ² = 6.81, p = 0.016) is removed at α = 0.05 and
    the worst of the other four is then accepted; at α = 0.01 none is removed; the w-test with the
    covariances taken as absolute rejects all five (they are too optimistic by ε̂ ≈ 12.7)."""
    from sim3fit.experiments.reproduce import gps_data

    a, b = gps_data()
    r = sim3fit.data_snooping(a.points, b.points, a.cov, b.cov, alpha=0.05)
    assert [a.ids[i] for i in r.removed] == ["P1"]
    assert r.steps[0].statistic == pytest.approx(6.813, abs=1e-3) and r.steps[0].p_value == pytest.approx(0.0163, abs=1e-4)
    assert a.ids[r.steps[1].index] == "P2" and not r.steps[1].rejected
    assert r.fit.noise_level == pytest.approx(6.17, abs=0.01)
    assert sim3fit.data_snooping(a.points, b.points, a.cov, b.cov, alpha=0.01).removed == ()
    d = sim3fit.fit_similarity(a.points, b.points, a.cov, b.cov).diagnostics(a.points, b.points, a.cov, b.cov)
    assert d.w_test(0.001).rejected.all()
    # the in-fit τ of P1 and its F against the fit without it are one test (to first order: 1e-5 here)
    keep = np.arange(5) != 0
    out = sim3fit.fit_similarity(a.points[keep], b.points[keep], a.cov[keep], b.cov[keep])
    left_out = out.diagnostics(a.points, b.points, a.cov, b.cov, in_fit=keep).tau_test()
    assert left_out.p_value[0] == pytest.approx(d.tau_test().p_value[0], rel=1e-4)  # equal to first order
