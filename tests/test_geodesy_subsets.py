"""Parameter subsets: fit_similarity(parameters="translation" | "rigid" | "similarity").

The translation-only ML (R = I, s = 1) is the weighted mean t = (Σ W_α)⁻¹ Σ W_α (r'_α − r_α),
W_α = (V0[r_α] + V0[r'_α])⁻¹, with covariance (Σ W_α)⁻¹ (sim3fit/_translation.py): checked
against scipy on the cost written independently (per point and with (3N, 3N) covariances), the
block-diagonal (3N, 3N) input against the per-point one, and the covariance and the χ² test by a
seeded Monte Carlo."""

from __future__ import annotations

import math

import warnings

import numpy as np
import pytest
import scipy.linalg as sla
from scipy import optimize, stats

import sim3fit
from sim3fit.problems import random_covariances, sample_noise


def _problem(rng, n=8, sigma=0.005):
    src = rng.normal(size=(n, 3)) * 300.0 + [4.2e6, 2.3e6, 4.2e6]
    Vs = random_covariances(rng, n, sigma, condition=30)
    Vd = random_covariances(rng, n, sigma, condition=30)
    t = np.array([0.12, -0.05, 0.3])
    return src, Vs, Vd, t


def _cost_per_point(t, d, Vs, Vd):
    """J(t) of eq. (9) at R = I, s = 1, written out point by point."""
    return 0.5 * sum(float((dk - t) @ np.linalg.solve(a + b, dk - t)) for dk, a, b in zip(d, Vs, Vd))


def _correlated_covariance(rng, n, sigma, rho=0.4):
    """A dense (3N, 3N) covariance: per-point blocks plus a common-mode term (a network solution)."""
    blocks = random_covariances(rng, n, sigma, condition=10)
    C = sla.block_diag(*blocks)
    G = rng.normal(size=(3 * n, 4)) * sigma * math.sqrt(rho)
    return C + G @ G.T


def test_translation_is_the_minimum_scipy_finds_per_point():
    rng = np.random.default_rng(1)
    src, Vs, Vd, t = _problem(rng)
    dst = src + t + sample_noise(rng, Vs) + sample_noise(rng, Vd)
    fit = sim3fit.fit_similarity(src, dst, Vs, Vd, parameters="translation")
    d = dst - src
    res = optimize.minimize(_cost_per_point, d.mean(axis=0), args=(d, Vs, Vd), method="BFGS",
                            options={"gtol": 1e-12})
    assert abs(fit.cost - res.fun) <= 1e-9 * res.fun
    assert fit.cost <= res.fun * (1 + 1e-12)
    np.testing.assert_allclose(fit.t, res.x, rtol=0, atol=1e-4 * fit.std_errors[3:].min())  # what BFGS resolves
    # H = Σ W_α is the exact Hessian of the quadratic J: central differences of J
    H = np.linalg.inv(fit.covariance_apriori[3:, 3:])
    h = 1e-4
    fd = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            e_i, e_j = h * np.eye(3)[i], h * np.eye(3)[j]
            fd[i, j] = (_cost_per_point(fit.t + e_i + e_j, d, Vs, Vd) - _cost_per_point(fit.t + e_i - e_j, d, Vs, Vd)
                        - _cost_per_point(fit.t - e_i + e_j, d, Vs, Vd)
                        + _cost_per_point(fit.t - e_i - e_j, d, Vs, Vd)) / (4 * h * h)
    np.testing.assert_allclose(fd, H, rtol=1e-5)


def test_translation_with_correlated_covariances_is_the_minimum_scipy_finds():
    rng = np.random.default_rng(2)
    n = 10
    src, _, _, t = _problem(rng, n)
    V = _correlated_covariance(rng, n, 0.004)
    Vp = _correlated_covariance(rng, n, 0.003)
    noise = rng.multivariate_normal(np.zeros(3 * n), V + Vp).reshape(n, 3)
    dst = src + t + noise
    fit = sim3fit.fit_similarity(src, dst, V, Vp, parameters="translation")
    d = (dst - src).reshape(-1)
    Winv = np.linalg.inv(V + Vp)

    def cost(x):
        e = d - np.kron(np.ones(n), x)
        return 0.5 * float(e @ Winv @ e)

    res = optimize.minimize(cost, (dst - src).mean(axis=0), method="BFGS", options={"gtol": 1e-12})
    assert abs(fit.cost - res.fun) <= 1e-9 * res.fun
    A = np.kron(np.ones((n, 1)), np.eye(3))
    np.testing.assert_allclose(fit.covariance_apriori[3:, 3:], np.linalg.inv(A.T @ Winv @ A), rtol=1e-9)
    # one set dense, the other per point: the dense path builds the block diagonal
    blocks = random_covariances(rng, n, 0.003, condition=10)
    mixed = sim3fit.fit_similarity(src, dst, V, blocks, parameters="translation")
    Winv = np.linalg.inv(V + sla.block_diag(*blocks))
    res = optimize.minimize(cost, fit.t, method="BFGS", options={"gtol": 1e-12})
    assert abs(mixed.cost - res.fun) <= 1e-9 * res.fun


def test_block_diagonal_dense_input_gives_the_per_point_translation():
    rng = np.random.default_rng(3)
    src, Vs, Vd, t = _problem(rng, 12)
    dst = src + t + sample_noise(rng, Vs) + sample_noise(rng, Vd)
    per_point = sim3fit.fit_similarity(src, dst, Vs, Vd, parameters="translation")
    dense = sim3fit.fit_similarity(src, dst, sla.block_diag(*Vs), Vd, parameters="translation")
    np.testing.assert_allclose(dense.t, per_point.t, rtol=0, atol=1e-12)
    assert dense.cost == pytest.approx(per_point.cost, rel=1e-11)
    np.testing.assert_allclose(dense.covariance, per_point.covariance, rtol=1e-10, atol=0)


@pytest.mark.parametrize("correlated", [False, True])
def test_translation_covariance_and_chi2_by_monte_carlo(correlated):
    """3000 seeded refits with absolute covariances: t̂ − t whitened by the a-priori covariance has
    unit sample covariance (Wishart spread), 2J follows χ²(3N − 3) (its 95% quantile is exceeded
    5 ± 1.5% of the time), and the a-posteriori 95% regions of t cover 95 ± 1.5%."""
    rng = np.random.default_rng(20261216)
    n, B = 6, 3000
    src, Vs, Vd, t = _problem(rng, n)
    if correlated:
        Vs, Vd = _correlated_covariance(rng, n, 0.004), _correlated_covariance(rng, n, 0.003)
        L = np.linalg.cholesky(Vs + Vd)
        noise = (rng.normal(size=(B, 3 * n)) @ L.T).reshape(B, n, 3)
    else:
        L = np.linalg.cholesky(Vs + Vd)  # per point: r' − r has covariance V0[r] + V0[r']
        noise = np.einsum("aij,baj->bai", L, rng.normal(size=(B, n, 3)))
    z, chi2 = np.empty((B, 3)), np.empty(B)
    Linv = None
    dof = 3 * n - 3
    for b in range(B):
        f = sim3fit.fit_similarity(src, src + t + noise[b], Vs, Vd, parameters="translation")
        if Linv is None:  # the a-priori covariance does not depend on the data
            Linv = np.linalg.inv(np.linalg.cholesky(f.covariance_apriori[3:, 3:]))
            np.testing.assert_allclose(f.covariance, (2 * f.cost / dof) * f.covariance_apriori, rtol=1e-15)
        z[b] = Linv @ (f.t - t)
        chi2[b] = 2 * f.cost
    # the a-posteriori region (covariance = 2J/dof · the a-priori one): |z|²/3 / (2J/dof) ~ F(3, dof)
    covered = np.mean((z ** 2).sum(axis=1) / 3 / (chi2 / dof) <= stats.f.ppf(0.95, 3, dof))
    C = np.cov(z.T)
    assert np.abs(np.diag(C) - 1).max() < 5 * math.sqrt(2 / B)
    assert np.abs(C - np.diag(np.diag(C))).max() < 5 / math.sqrt(B)
    assert abs(np.mean(chi2 >= stats.chi2.ppf(0.95, dof)) - 0.05) < 0.015
    assert abs(covered - 0.95) < 0.015
    assert f.dof == dof and f.parameters == "translation"


def test_translation_result_layout():
    rng = np.random.default_rng(4)
    src, Vs, Vd, t = _problem(rng, 5)
    dst = src + t + sample_noise(rng, Vs) + sample_noise(rng, Vd)
    fit = sim3fit.fit_similarity(src, dst, Vs, Vd, parameters="translation")
    assert fit.parameters == "translation" and fit.fix_scale and fit.converged and fit.iterations == 0
    assert fit.dof == 12 and fit.s == 1.0 and np.array_equal(fit.R, np.eye(3))
    assert fit.covariance.shape == (6, 6) and fit.parameter_names == sim3fit.PARAMETER_NAMES[:6]
    assert not fit.covariance[:3].any() and not fit.covariance[:, :3].any()
    assert fit.std_errors[3:].min() > 0
    assert fit.to_dict()["parameters"] == "translation"
    with pytest.raises(ValueError):
        fit.covariance[3, 3] = 0.0  # read-only
    # Helmert parameters: the rotations and the scale are fixed (zero variance)
    est = fit.helmert(convention="position_vector", exact=True)
    assert est.fixed_rotation and est.fixed_scale
    assert not est.std_errors[3:].any() and est.std_errors[:3].min() > 0
    assert "(fixed: translation-only fit)" in str(est)
    # collinear and coincident points are no problem for a translation, nor are two points
    line = np.outer(np.arange(4.0), [1.0, 2.0, 3.0])
    assert sim3fit.fit_similarity(line, line + 1.0, parameters="translation").converged
    same = np.zeros((3, 3))
    np.testing.assert_allclose(sim3fit.fit_similarity(same, same + 2.0, parameters="translation").t, 2.0)
    assert sim3fit.fit_similarity(src[:2], dst[:2], Vs[:2], Vd[:2], parameters="translation").dof == 3


def test_parameters_and_fix_scale_agree():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(10, 3))
    dst = 2.0 * src + 1.0 + 0.01 * rng.normal(size=(10, 3))
    with pytest.warns(DeprecationWarning, match=r"^fit_similarity\(fix_scale=\.\.\.\) is deprecated: use "
                                                r"parameters='rigid' \(or 'similarity'\)"):
        rigid_old = sim3fit.fit_similarity(src, dst, fix_scale=True)
    rigid_new = sim3fit.fit_similarity(src, dst, parameters="rigid")
    np.testing.assert_array_equal(rigid_old.t, rigid_new.t)
    assert rigid_old.parameters == rigid_new.parameters == "rigid" and rigid_new.fix_scale and rigid_new.dof == 24
    assert sim3fit.fit_similarity(src, dst).parameters == "similarity"
    with pytest.warns(DeprecationWarning):
        assert sim3fit.fit_similarity(src, dst, parameters="translation", fix_scale=True).dof == 27
    assert sim3fit.fit_similarity_batch(src[None], dst[None])[0].parameters == "similarity"


@pytest.mark.parametrize("kwargs,match", [
    ({"parameters": "affine"}, r"^parameters must be one of \('similarity', 'rigid', 'translation'\), got 'affine'$"),
    ({"parameters": 3}, r"^parameters must be one of .*, got 3$"),
    ({"parameters": "similarity", "fix_scale": True},
     r"^fix_scale=True and parameters='similarity' disagree \(fix_scale=True is parameters='rigid'\); give "
     r"parameters only$"),
    ({"parameters": "translation", "method": "isotropic"},
     r"^parameters='translation' is fitted by method 'ml' \(the weighted mean, a closed form\); method "
     r"'isotropic' estimates a rotation$"),
    ({"parameters": "translation", "init": sim3fit.Similarity(np.eye(3), np.zeros(3))},
     r"^init is a starting value for an iterative fit; parameters='translation' is a closed form"),
    ({"parameters": "translation", "rotation_axis": (0, 0, 1)},
     r"^rotation_axis restricts the rotation, which parameters='translation' fixes at R = I$"),
    ({"parameters": "translation", "threads": 0}, r"^threads must be a positive integer or None"),
    ({"parameters": "translation", "max_iter": 0}, r"^max_iter must be a positive integer"),
])
def test_bad_parameter_options(kwargs, match):
    src = np.arange(12.0).reshape(4, 3) ** 1.5
    with pytest.raises(ValueError, match=match), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # fix_scale=: tested in test_vocabulary.py
        sim3fit.fit_similarity(src, src + 1.0, **kwargs)


def test_translation_input_errors():
    src = np.arange(12.0).reshape(4, 3)
    with pytest.raises(ValueError, match=r"^src has 1 points; at least 2 are needed$"):
        sim3fit.fit_similarity(src[:1], src[:1], parameters="translation")
    with pytest.raises(ValueError, match=r"^src_cov/dst_cov: V0\[r\] \+ V0\[r'\] is singular for 4 point\(s\)"):
        sim3fit.fit_similarity(src, src + 1, 0.0, 0.0, parameters="translation")
    flat = np.diag([1.0, 1.0, 0.0])
    with pytest.raises(ValueError, match=r"is singular for 4 point\(s\) \(both covariances vanish in a common"):
        sim3fit.fit_similarity(src, src + 1, flat, flat, parameters="translation")
    with pytest.raises(ValueError, match=r"^src_cov/dst_cov: V0\[src\] \+ V0\[dst\] is singular"):
        sim3fit.fit_similarity(src, src + 1, np.zeros((12, 12)), 0.0, parameters="translation")
    with pytest.raises(ValueError, match=r"^src_cov is None but dst_cov is given"):
        sim3fit.fit_similarity(src, src + 1, None, 1.0, parameters="translation")
    with pytest.raises(ValueError, match=r"^dst_cov\[2\] is not positive semi-definite"):
        bad = np.broadcast_to(np.eye(3), (4, 3, 3)).copy()
        bad[2, 0, 0] = -1.0
        sim3fit.fit_similarity(src, src + 1, 1.0, bad, parameters="translation")
    with pytest.raises(ValueError, match=r"^src and dst must have the same shape"):
        sim3fit.fit_similarity(src, src[:3], parameters="translation")


def test_translation_with_covariances_reevaluated():
    """covariance_model works with a closed form (each round refits; nothing to start from)."""
    rng = np.random.default_rng(6)
    src = rng.normal(size=(8, 3)) * 10

    def model(a, b):
        return 1e-4 * (1 + np.abs(a[:, 0])), 1e-4 * np.ones(len(b))

    dst = src + 0.5 + 0.01 * rng.normal(size=(8, 3))
    fit = sim3fit.fit_similarity(src, dst, parameters="translation", covariance_model=model)
    assert fit.converged and fit.parameters == "translation" and fit.reevaluations >= 1
