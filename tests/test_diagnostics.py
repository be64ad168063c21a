"""Per-point diagnostics of an ML fit (sim3fit.diagnostics, cpp/include/sim3fit/diagnostics.hpp):
the compiled kernel against a slow numpy twin in the user's frame, the adjusted coordinates
against an independent optimiser, the residuals' covariance Q_e against a seeded Monte Carlo, and
the redundancy numbers against the dof. The tests' statistical behaviour (w, τ, data snooping) is
in test_diagnostics_tests.py."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

import sim3fit
from sim3fit.problems import random_problem, sample_noise

from reference import skew
from twins import gauss_newton_hessian



def twin_diagnostics(src, dst, Vs, Vd, R, t, s, npar, in_fit=None):
    """Slow numpy diagnostics in the user's frame: e, m, r̂, r̂', Q, redundancy, T, q, w."""
    n = len(src)
    Vs = np.broadcast_to(Vs, (n, 3, 3))
    Vd = np.broadcast_to(Vd, (n, 3, 3))
    fit_mask = np.ones(n, bool) if in_fit is None else in_fit
    H = gauss_newton_hessian(src[fit_mask], dst[fit_mask], Vs[fit_mask], Vd[fit_mask], R, t, s)[:npar, :npar]
    Hinv = np.linalg.inv(H)
    out = {k: [] for k in ("e", "m", "src_adj", "dst_adj", "Q", "red", "T", "q", "w")}
    for a in range(n):
        e = dst[a] - s * R @ src[a] - t
        Minv = s**2 * R @ Vs[a] @ R.T + Vd[a]
        W = np.linalg.inv(Minv)
        q = R @ src[a]
        A = np.hstack([s * skew(q), -np.eye(3), -q[:, None]])[:, :npar]
        B = A @ Hinv @ A.T
        Q = Minv - B if fit_mask[a] else Minv + B
        lam, E = np.linalg.eigh(W)
        Wh = E @ np.diag(np.sqrt(lam)) @ E.T
        mu, G = np.linalg.eigh(Wh @ Q @ Wh)
        keep = mu > 1e-9
        z = Wh @ e
        gz = G.T @ z
        out["e"].append(e)
        out["m"].append(e @ W @ e)
        out["src_adj"].append(src[a] + s * Vs[a] @ R.T @ W @ e)
        out["dst_adj"].append(dst[a] - Vd[a] @ W @ e)
        out["Q"].append(Q)
        out["red"].append(Q @ W if fit_mask[a] else np.zeros((3, 3)))
        out["T"].append(np.sum(gz[keep] ** 2 / mu[keep]))
        out["q"].append(keep.sum())
        out["w"].append(G[:, keep] @ (gz[keep] / np.sqrt(mu[keep])))
    return {k: np.array(v) for k, v in out.items()}


def problem(seed=3, n=12, condition=30.0, noise=0.02):
    return random_problem(seed, n=n, noise=noise, condition=condition)


@pytest.mark.parametrize("fix_scale", [False, True])
def test_kernel_equals_its_numpy_twin(fix_scale):
    p = problem()
    fit = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, parameters="rigid" if fix_scale else "similarity")
    d = fit.diagnostics(p.src, p.dst, p.src_cov, p.dst_cov)
    tw = twin_diagnostics(p.src, p.dst, p.src_cov, p.dst_cov, fit.R, fit.t, fit.s, 6 if fix_scale else 7)
    np.testing.assert_allclose(d.residuals, tw["e"], rtol=0, atol=1e-14)
    np.testing.assert_allclose(d.mahalanobis_sq, tw["m"], rtol=1e-10)
    np.testing.assert_allclose(d.src_adjusted, tw["src_adj"], rtol=0, atol=1e-13)
    np.testing.assert_allclose(d.dst_adjusted, tw["dst_adj"], rtol=0, atol=1e-13)
    scale = np.abs(tw["Q"]).max()
    np.testing.assert_allclose(d.residual_covariance, tw["Q"], rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(d.redundancy_matrices, tw["red"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(d.statistic, tw["T"], rtol=1e-8)
    np.testing.assert_array_equal(d.test_dof, tw["q"])
    np.testing.assert_allclose(d.standardized, tw["w"], rtol=0, atol=1e-8 * np.abs(tw["w"]).max())
    # |w|² = T, and Σ eᵀWe = 2J
    np.testing.assert_allclose((d.standardized**2).sum(1), d.statistic, rtol=1e-12)
    assert d.mahalanobis_sq.sum() == pytest.approx(2 * fit.cost, rel=1e-12)


def test_points_left_out_of_the_fit_equal_the_twin():
    p = problem(seed=5, n=14)
    keep = np.ones(14, bool)
    keep[[2, 9]] = False
    fit = sim3fit.fit_similarity(p.src[keep], p.dst[keep], p.src_cov[keep], p.dst_cov[keep])
    d = fit.diagnostics(p.src, p.dst, p.src_cov, p.dst_cov, in_fit=keep)
    tw = twin_diagnostics(p.src, p.dst, p.src_cov, p.dst_cov, fit.R, fit.t, fit.s, 7, in_fit=keep)
    scale = np.abs(tw["Q"]).max()
    np.testing.assert_allclose(d.residual_covariance, tw["Q"], rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(d.statistic, tw["T"], rtol=1e-8)
    np.testing.assert_array_equal(d.in_fit, keep)
    assert not d.redundancy_matrices[~keep].any()
    # a point left out is predicted, not fitted: its residual covariance exceeds W⁻¹ (eigenvalues of W½QW½ ≥ 1)
    assert d.dof == 3 * 12 - 7
    assert d.redundancy_numbers[keep].sum() == pytest.approx(d.dof, abs=1e-10)


@pytest.mark.parametrize("fix_scale,n", [(False, 12), (True, 12), (False, 3), (False, 4), (True, 3)])
def test_redundancy_numbers_sum_to_the_dof(fix_scale, n):
    p = problem(seed=11, n=n)
    fit = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, parameters="rigid" if fix_scale else "similarity")
    d = fit.diagnostics(p.src, p.dst, p.src_cov, p.dst_cov)
    assert d.dof == fit.dof == 3 * n - (6 if fix_scale else 7)
    assert d.redundancy_numbers.sum() == pytest.approx(fit.dof, abs=1e-10)
    # each is in [0, 3]: the eigenvalues of W½QW½ lie in [0, 1]
    assert (d.redundancy_numbers > -1e-12).all() and (d.redundancy_numbers < 3 + 1e-12).all()
    # with dof = 2 (N = 3 similarity) no point can show a 3-D blunder: rank ≤ 2
    assert d.test_dof.max() <= min(3, fit.dof)


def test_adjusted_points_satisfy_the_model_and_minimise_the_cost_of_eq1():
    p = problem(seed=7, n=10, condition=100.0, noise=0.05)
    fit = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    d = fit.diagnostics(p.src, p.dst, p.src_cov, p.dst_cov)
    R, t, s = fit.R, fit.t, fit.s
    # r̂' = s·R·r̂ + t exactly (to rounding)
    np.testing.assert_allclose(d.dst_adjusted, s * d.src_adjusted @ R.T + t, rtol=0, atol=1e-13)
    # eq. (1) at the adjusted points is J (9)
    j1 = 0.0
    for a in range(10):
        ds, dd = p.src[a] - d.src_adjusted[a], p.dst[a] - d.dst_adjusted[a]
        j1 += 0.5 * (ds @ np.linalg.solve(p.src_cov[a], ds) + dd @ np.linalg.solve(p.dst_cov[a], dd))
    assert j1 == pytest.approx(fit.cost, rel=1e-9)
    # an independent optimiser of eq. (1) under the constraint (2), point by point, finds r̂
    for a in (0, 4):
        Vi, Vdi = np.linalg.inv(p.src_cov[a]), np.linalg.inv(p.dst_cov[a])

        def cost(x, a=a, Vi=Vi, Vdi=Vdi):
            ds, dd = p.src[a] - x, p.dst[a] - (s * R @ x + t)
            return 0.5 * (ds @ Vi @ ds + dd @ Vdi @ dd)

        res = minimize(cost, p.src[a], method="BFGS", options={"gtol": 1e-12})
        np.testing.assert_allclose(res.x, d.src_adjusted[a], rtol=0, atol=1e-7)


def test_residual_covariance_against_a_seeded_monte_carlo():
    """Q_α = W⁻¹ − A·H⁻¹·Aᵀ is the covariance of the ML residuals: 4000 noisy copies of one
    configuration, fitted in a batch. The whitened empirical covariance W½·Σ̂·W½ of each point
    agrees with W½·Q·W½ within 4.5 standard errors of a sample covariance (n = 4000: SE ≈
    sqrt((1 + ρ²)/n) ≈ 0.016 per entry); the naive W⁻¹, which forgets that (R, t, s) were
    estimated from the same data, is rejected by the same test."""
    rng = np.random.default_rng(20260107)
    base = random_problem(rng, n=8, noise=0.0, condition=100.0)
    eps, B = 0.003, 4000
    src = base.src_true + eps * np.stack([sample_noise(rng, base.src_cov) for _ in range(B)])
    dst = base.dst_true + eps * np.stack([sample_noise(rng, base.dst_cov) for _ in range(B)])
    fits = sim3fit.fit_similarity_batch(src, dst, base.src_cov, base.dst_cov)
    assert fits.converged.all()
    d = fits.diagnostics(src, dst, base.src_cov, base.dst_cov)
    e = np.array(d.residuals) / eps  # per unit ε
    # the prediction at the truth (first order: the same as at the estimates)
    truth_fit = sim3fit.fit_similarity(base.src_true, base.dst_true, base.src_cov, base.dst_cov)
    pred = truth_fit.diagnostics(base.src_true, base.dst_true, base.src_cov, base.dst_cov)
    R, s = base.truth.R, base.truth.s
    worst_q, worst_naive = 0.0, 0.0
    for a in range(8):
        Minv = s**2 * R @ base.src_cov[a] @ R.T + base.dst_cov[a]
        lam, E = np.linalg.eigh(np.linalg.inv(Minv))
        Wh = E @ np.diag(np.sqrt(lam)) @ E.T
        emp = Wh @ np.cov(e[:, a].T) @ Wh
        for model, name in ((Wh @ pred.residual_covariance[a] @ Wh, "q"), (np.eye(3), "naive")):
            d_ = np.sqrt(np.outer(np.diag(model), np.diag(model)))
            se = np.sqrt((d_**2 + model**2) / B)
            z = np.abs(emp - model) / se
            if name == "q":
                worst_q = max(worst_q, z.max())
            else:
                worst_naive = max(worst_naive, z.max())
    assert worst_q < 4.5
    assert worst_naive > 10


def test_batch_diagnostics_equal_the_single_ones():
    rng = np.random.default_rng(2)
    ps = [random_problem(rng, n=9, noise=0.01, condition=50.0) for _ in range(5)]
    src, dst = np.stack([p.src for p in ps]), np.stack([p.dst for p in ps])
    Vs, Vd = np.stack([p.src_cov for p in ps]), np.stack([p.dst_cov for p in ps])
    fits = sim3fit.fit_similarity_batch(src, dst, Vs, Vd)
    d = fits.diagnostics(src, dst, Vs, Vd)
    for b in range(5):
        one = fits[b].diagnostics(src[b], dst[b], Vs[b], Vd[b])
        for name in ("residuals", "mahalanobis_sq", "statistic", "residual_covariance", "standardized"):
            np.testing.assert_array_equal(getattr(d, name)[b], getattr(one, name))
        assert d.noise_level[b] == pytest.approx(one.noise_level, rel=1e-15)
    np.testing.assert_allclose(d.redundancy_numbers.sum(1), fits.dof, atol=1e-10)


def test_gps_diagnostics_at_ecef_scale():
    """The centred frame keeps Q well conditioned at 6.4·10⁶ m, where t and ω are almost perfectly
    correlated: the redundancy numbers still sum to dof = 8 and r̂' = sRr̂ + t to the coordinates'
    rounding."""
    from sim3fit.experiments.reproduce import gps_data

    a, b = gps_data()
    fit = sim3fit.fit_similarity(a.points, b.points, a.cov, b.cov)
    d = fit.diagnostics(a.points, b.points, a.cov, b.cov)
    assert d.redundancy_numbers.sum() == pytest.approx(8.0, abs=1e-8)
    np.testing.assert_allclose(d.dst_adjusted, fit.s * d.src_adjusted @ fit.R.T + fit.t, rtol=0, atol=1e-7)
    assert d.mahalanobis_sq.sum() == pytest.approx(2 * fit.cost, rel=1e-9)
    # the twin, in a frame centred on the stations (so that numpy's H⁻¹ does not lose the digits)
    c, cp = a.points.mean(0), b.points.mean(0)
    t_c = fit.t + fit.s * fit.R @ c - cp
    tw = twin_diagnostics(a.points - c, b.points - cp, a.cov, b.cov, fit.R, t_c, fit.s, 7)
    np.testing.assert_allclose(d.statistic, tw["T"], rtol=1e-6)
    np.testing.assert_allclose(d.redundancy_numbers, np.trace(tw["red"], axis1=1, axis2=2), rtol=0, atol=1e-8)


def test_diagnostics_refuse_data_that_are_not_the_fits():
    p = problem()
    fit = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    with pytest.raises(ValueError, match="not the data of the fit"):
        fit.diagnostics(p.src, p.dst)  # the identity instead of the covariances
    with pytest.raises(ValueError, match="the fit is of 12 points, but 11 are given"):
        fit.diagnostics(p.src[:11], p.dst[:11], p.src_cov[:11], p.dst_cov[:11])
    with pytest.raises(ValueError, match=r"in_fit must be a boolean array of shape \(12,\)"):
        fit.diagnostics(p.src, p.dst, p.src_cov, p.dst_cov, in_fit=np.ones(12))
    with pytest.raises(ValueError, match="in_fit selects them"):
        fit.diagnostics(p.src, p.dst, p.src_cov, p.dst_cov, in_fit=np.arange(12) > 0)
    iso = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method="isotropic")
    with pytest.raises(ValueError, match=r"need the ML estimate \(method='ml'\)"):
        iso.diagnostics(p.src, p.dst, p.src_cov, p.dst_cov)
    with pytest.raises(ValueError, match=r"src_cov\[1\] is not positive semi-definite"):
        bad = p.src_cov.copy()
        bad[1] = -bad[1]
        fit.diagnostics(p.src, p.dst, bad, p.dst_cov)
