"""SimilarityFit.apply_with_covariance: further stations transformed with their covariance
propagated — their own (s²·R·V·Rᵀ) and the estimate's (A·Cθ·Aᵀ, A = ∂(s·R·x + t)/∂(ω, t, s)).
The Jacobian against central differences through the retraction, and the propagated covariance
(per station and the full cross-covariance) against a seeded Monte Carlo over refits."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as sla
from scipy import stats
from scipy.spatial.transform import Rotation

import sim3fit
from sim3fit.geodesy import geodetic_to_ecef
from sim3fit.geodesy.helmert import ARCSEC
from sim3fit.problems import random_covariances


def _fit_with_covariance(C, R=None, t=(0.3, -0.2, 0.1), s=1 + 3e-6):
    """A SimilarityFit holding a chosen covariance (to test the propagation alone)."""
    R = Rotation.from_rotvec(np.array([2.0, -1.0, 1.5]) * ARCSEC).as_matrix() if R is None else R
    n = C.shape[0]
    return sim3fit.SimilarityFit(R=R, t=np.array(t), s=s, cost=1.0, dof=10, covariance=C, covariance_apriori=C / 2,
                                 iterations=1, converged=True, message="converged", method="ml", n_points=5,
                                 parameters="rigid" if n == 6 else "similarity")


@pytest.mark.parametrize("npar", [7, 6])
def test_parameter_jacobian_against_central_differences(npar):
    rng = np.random.default_rng(1)
    G = rng.normal(size=(npar, npar))
    C = G @ G.T * 1e-6
    fit = _fit_with_covariance(C)
    x = geodetic_to_ecef([41.0, 40.2], [28.6, 30.1], [100.0, 50.0])
    y, cov = fit.apply_with_covariance(x, full=True)
    np.testing.assert_allclose(y, fit.transform.apply(x), rtol=0, atol=1e-9)
    h = 1e-6
    J = np.empty((6, npar))
    for k in range(npar):
        def at(step):
            d = np.zeros(7)
            d[k] = step
            R = Rotation.from_rotvec(d[:3]).as_matrix() @ fit.R  # R <- exp([ω]×)R
            return sim3fit.Similarity(R, fit.t + d[3:6], fit.s + d[6]).apply(x).reshape(-1)
        J[:, k] = (at(h) - at(-h)) / (2 * h)
    np.testing.assert_allclose(cov, J @ C @ J.T, rtol=1e-6, atol=1e-9 * np.abs(cov).max())
    # the blocks are the per-station covariances
    _, blocks = fit.apply_with_covariance(x)
    np.testing.assert_allclose(blocks, [cov[:3, :3], cov[3:, 3:]], rtol=1e-14, atol=0)
    # a priori: the fit's covariance_apriori (C/2 here)
    _, ap = fit.apply_with_covariance(x, apriori=True)
    np.testing.assert_allclose(ap, blocks / 2, rtol=1e-12)


def test_own_covariance_in_every_form():
    fit = _fit_with_covariance(np.zeros((7, 7)))
    x = geodetic_to_ecef([41.0, 40.2, 40.5], [28.6, 30.1, 29.0], 0.0)
    V = random_covariances(np.random.default_rng(2), 3, 0.003, condition=10)
    sR = fit.s * fit.R
    expected = sR @ V @ sR.T
    for form in (V, sla.block_diag(*V)):
        _, cov = fit.apply_with_covariance(x, form)
        np.testing.assert_allclose(cov, expected, rtol=1e-12, atol=0)
    # the off-diagonal blocks of a (3N, 3N) covariance are rotated too, and kept with full=True
    G = np.random.default_rng(3).normal(size=(9, 2)) * 0.002
    D = sla.block_diag(*V) + G @ G.T
    _, full = fit.apply_with_covariance(x, D, full=True)
    K = np.kron(np.eye(3), sR)
    np.testing.assert_allclose(full, K @ D @ K.T, rtol=1e-12, atol=1e-20)
    _, scalar = fit.apply_with_covariance(x, 1e-6)
    np.testing.assert_allclose(scalar, np.broadcast_to(fit.s ** 2 * 1e-6 * np.eye(3), (3, 3, 3)), rtol=0, atol=1e-20)


def _network(rng, n, spread=0.3):
    lat = 41.0 + rng.uniform(-spread, spread, n)
    lon = 28.6 + rng.uniform(-spread, spread, n)
    return geodetic_to_ecef(lat, lon, rng.uniform(0, 300, n))


def test_propagated_covariance_against_monte_carlo_over_refits():
    """3000 seeded ML refits of an 8-station, ~50-km network (5-mm anisotropic noise, absolute),
    each applied to 3 further stations up to 150 km outside it (their own 3-mm noise): the errors
    of the transformed stations, whitened by the predicted (9, 9) covariance at the truth, have
    unit sample covariance, and its 95% regions cover 95 ± 1.5% per station (χ²₃) and for all
    three together (χ²₉: the full cross-covariance); the station's own covariance alone would not
    (the estimate's uncertainty dominates out there); each fit's own a-priori prediction is the
    truth's to first order."""
    rng = np.random.default_rng(20261217)
    n, m, B = 8, 3, 3000
    src = _network(rng, n)
    truth = sim3fit.Similarity.from_rotvec(np.array([1.5, -0.8, 2.2]) * ARCSEC, [0.5, -0.3, 0.2], 1 + 3e-6)
    Vs = random_covariances(rng, n, 0.005, condition=10)
    Vd = random_covariances(rng, n, 0.005, condition=10)
    x_new = geodetic_to_ecef([42.2, 39.8, 41.0], [28.6, 29.5, 30.4], [10.0, 200.0, 50.0])
    V_new = random_covariances(rng, m, 0.003, condition=10)
    Ls, Ld, Ln = (np.linalg.cholesky(V) for V in (Vs, Vd, V_new))
    S = src + np.einsum("aij,baj->bai", Ls, rng.normal(size=(B, n, 3)))
    D = truth.apply(src) + np.einsum("aij,baj->bai", Ld, rng.normal(size=(B, n, 3)))
    X = x_new + np.einsum("aij,baj->bai", Ln, rng.normal(size=(B, m, 3)))
    batch = sim3fit.fit_similarity_batch(S, D, Vs, Vd)
    assert batch.converged.all()
    y_hat = batch.s[:, None, None] * np.einsum("bij,baj->bai", batch.R, X) + batch.t[:, None, :]
    err = (y_hat - truth.apply(x_new)).reshape(B, 3 * m)
    # the prediction at the truth: A·H̄⁻¹·Aᵀ + s²RVRᵀ (H̄⁻¹ the KCR bound: absolute covariances)
    at_truth = _fit_with_covariance(sim3fit.kcr_bound(src, Vs, Vd, truth), truth.R, truth.t, truth.s)
    predicted = at_truth.apply_with_covariance(x_new, V_new, full=True)[1]
    z = np.linalg.solve(np.linalg.cholesky(predicted), err.T).T
    C = np.cov(z.T)
    assert np.abs(np.diag(C) - 1).max() < 5 * math.sqrt(2 / B)
    assert np.abs(C - np.diag(np.diag(C))).max() < 5 / math.sqrt(B)
    # 95% regions: per station (χ²₃) and of all three together (χ²₉, the cross-covariance)
    joint = np.mean((z ** 2).sum(axis=1) <= stats.chi2.ppf(0.95, 3 * m))
    assert abs(joint - 0.95) < 0.015
    for k in range(m):
        block = predicted[3 * k:3 * k + 3, 3 * k:3 * k + 3]
        e = err[:, 3 * k:3 * k + 3]
        inside = np.einsum("bi,bi->b", e, np.linalg.solve(block, e.T).T) <= stats.chi2.ppf(0.95, 3)
        assert abs(inside.mean() - 0.95) < 0.015
    own = truth.s ** 2 * truth.R @ V_new[0] @ truth.R.T  # the station's own covariance alone
    inside = np.einsum("bi,bi->b", err[:, :3], np.linalg.solve(own, err[:, :3].T).T) <= stats.chi2.ppf(0.95, 3)
    assert inside.mean() < 0.8
    # each fit's own prediction, as a user computes it, is the truth's to first order
    for b in range(200):
        _, full = batch[b].apply_with_covariance(X[b], V_new, apriori=True, full=True)
        np.testing.assert_allclose(full, predicted, rtol=0.05, atol=0.05 * np.abs(predicted).max())
    # the estimate's share is larger than the station's own one at every further station
    _, without = at_truth.apply_with_covariance(x_new, None)
    own_blocks = truth.s ** 2 * truth.R @ V_new @ truth.R.T
    assert (np.trace(without, axis1=1, axis2=2) > np.trace(own_blocks, axis1=1, axis2=2)).all()


def test_rigid_and_translation_fits_propagate_their_own_parameters():
    rng = np.random.default_rng(3)
    src = _network(rng, 6)
    Vs = random_covariances(rng, 6, 0.004)
    dst = src + [0.1, 0.2, 0.3] + np.einsum("aij,aj->ai", np.linalg.cholesky(2 * Vs), rng.normal(size=(6, 3)))
    x = _network(rng, 2, 1.0)
    tr = sim3fit.fit_similarity(src, dst, Vs, Vs, parameters="translation")
    y, cov = tr.apply_with_covariance(x, None)
    np.testing.assert_allclose(y, x + tr.t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(cov, np.broadcast_to(tr.covariance[3:, 3:], (2, 3, 3)), rtol=1e-12)
    rigid = sim3fit.fit_similarity(src, dst, Vs, Vs, parameters="rigid")
    assert rigid.apply_with_covariance(x)[1].shape == (2, 3, 3)


@pytest.mark.parametrize("call,match", [
    (lambda f: f.apply_with_covariance(np.zeros((2, 2))), r"^points must have shape \(N, 3\), got \(2, 2\)$"),
    (lambda f: f.apply_with_covariance([[np.nan, 0, 0]]), r"^points contains NaN or Inf \(first at point 0\)$"),
    (lambda f: f.apply_with_covariance(np.ones((2, 3)), np.ones((3, 3, 3))),
     r"^cov must be a scalar variance, .* or \(2, 3, 3\) for 2 points, got shape \(3, 3, 3\)$"),
    (lambda f: f.apply_with_covariance(np.ones((2, 3)), -1.0), r"^cov as a scalar is a variance and must be"),
    (lambda f: f.apply_with_covariance(np.ones((3, 3)), -np.eye(9)), r"^cov is not positive semi-definite"),
    (lambda f: f.apply_with_covariance(np.ones((2, 3)), full="yes"), r"^apriori and full must be True or False"),
])
def test_bad_input(call, match):
    fit = _fit_with_covariance(np.eye(7) * 1e-8)
    with pytest.raises(ValueError, match=match):
        call(fit)


def test_a_fit_without_a_finite_covariance_is_refused():
    fit = _fit_with_covariance(np.full((7, 7), np.inf))
    with pytest.raises(ValueError, match=r"^the fit's covariance is not finite \(converged\): the estimate's "
                                         r"uncertainty cannot be propagated$"):
        fit.apply_with_covariance(np.ones((1, 3)))
