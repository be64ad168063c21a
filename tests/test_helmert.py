"""Helmert parameters of a Similarity: the matrices, both conventions and modes, conversions,
the small-angle choice, the exact Jacobian (central differences) and the propagated covariance
(a seeded Monte Carlo of fits). PROJ itself (through pyproj) is in test_helmert_proj.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import sim3fit
from sim3fit.geodesy import geodetic_to_ecef
from sim3fit.geodesy.helmert import (ARCSEC, CONVENTIONS, HELMERT_NAMES, HelmertEstimate, HelmertParameters,
                                      helmert_jacobian, helmert_matrix)
from reference import skew

MODES = [(c, e) for c in CONVENTIONS for e in (True, False)]



def _transform(arcsec=(20.0, -35.0, 50.0), t=(100.0, -50.0, 30.0), ppm=8.0):
    return sim3fit.Similarity.from_rotvec(np.asarray(arcsec) * ARCSEC, t, 1 + ppm * 1e-6)


# --- the matrices, written independently of helmert.py ------------------------------------------

@pytest.mark.parametrize("r_arcsec", [(20.0, -35.0, 50.0), (3600.0, 0.0, 0.0), (0.0, -3600.0, 1800.0),
                                      (4000.0, 2500.0, -3600.0)])
def test_exact_matrices_are_scipy_euler_rotations(r_arcsec):
    r = np.asarray(r_arcsec) * ARCSEC
    pv = helmert_matrix(r, "position_vector", True)
    cf = helmert_matrix(r, "coordinate_frame", True)
    # position_vector: Rx(rx)·Ry(ry)·Rz(rz) = scipy's intrinsic 'XYZ'
    np.testing.assert_allclose(pv, Rotation.from_euler("XYZ", r).as_matrix(), atol=1e-15)
    # coordinate_frame: Rz(−rz)·Ry(−ry)·Rx(−rx), the transpose — not position_vector of −r
    np.testing.assert_allclose(cf, Rotation.from_euler("ZYX", -r[::-1]).as_matrix(), atol=1e-15)
    np.testing.assert_allclose(cf, pv.T, atol=1e-15)
    # (negating the angles converts between conventions only up to second order, in products of
    # angles about different axes: the order of the rotations is reversed)
    two_largest = np.sort(np.abs(r))[-2:]
    difference = np.abs(cf - helmert_matrix(-r, "position_vector", True)).max()
    assert difference > 0.1 * two_largest.prod() if two_largest.min() > 0 else difference < 1e-16


def test_small_angle_matrices():
    r = np.array([20.0, -35.0, 50.0]) * ARCSEC
    np.testing.assert_array_equal(helmert_matrix(r, "position_vector", False), np.eye(3) + skew(r))
    np.testing.assert_array_equal(helmert_matrix(r, "coordinate_frame", False), np.eye(3) - skew(r))


def test_scale_and_translation_definitions():
    p = HelmertParameters(1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 12.5, "position_vector", True)
    assert p.scale == 1 + 12.5e-6
    X = np.array([[4e6, 1e6, 4.5e6]])
    np.testing.assert_array_equal(p.apply(X), (1 + 12.5e-6) * X + [1.0, 2.0, 3.0])


# --- conversions ------------------------------------------------------------------------------

@pytest.mark.parametrize("convention,exact", MODES)
def test_parameters_round_trip(convention, exact):
    T = _transform()
    p = T.to_helmert(convention=convention, exact=exact)
    back = p.to_similarity(orthonormalize=not exact)
    np.testing.assert_allclose(back.R, T.R, atol=1e-15)
    np.testing.assert_array_equal(back.t, T.t)
    assert abs(back.s - T.s) <= 2e-16
    # and the parameters again, bit for bit close
    p2 = back.to_helmert(convention=convention, exact=exact)
    np.testing.assert_allclose(p2.values, p.values, rtol=1e-12, atol=1e-12)


def test_exact_parameters_apply_as_the_similarity():
    T = _transform((7200.0, -3600.0, 1800.0))  # 2°, 1°, 0.5°: far from small
    X = geodetic_to_ecef([41.0, -33.9, 64.1], [29.0, 151.2, -21.9], [100.0, 50.0, 10.0])
    for convention in CONVENTIONS:
        p = T.to_helmert(convention=convention, exact=True)
        np.testing.assert_allclose(p.apply(X), T.apply(X), rtol=0, atol=1e-8)


def test_conventions_of_a_small_rotation_are_nearly_opposite():
    T = _transform()
    pv = T.to_helmert(convention="position_vector", exact=True).rotation_arcsec
    cf = T.to_helmert(convention="coordinate_frame", exact=True).rotation_arcsec
    # opposite signs to first order; the exact angles differ at second order (θ²/2 ≈ 1e-8 rad here)
    np.testing.assert_allclose(pv, -cf, atol=0.01)
    assert np.abs(pv + cf).max() > 1e-4
    small_pv = T.to_helmert(convention="position_vector", exact=False).rotation_arcsec
    small_cf = T.to_helmert(convention="coordinate_frame", exact=False).rotation_arcsec
    np.testing.assert_array_equal(small_pv, -small_cf)


def test_small_angle_set_is_tan_of_the_rotation_vector():
    # the documented pairing: the small-angle set r = tan θ · n has R as its nearest rotation
    T = _transform((3600.0, 1800.0, -900.0))
    v = T.rotvec
    theta = np.linalg.norm(v)
    p = T.to_helmert(convention="position_vector", exact=False)
    np.testing.assert_allclose(p.rotation_arcsec * ARCSEC, math.tan(theta) / theta * v, rtol=1e-14)
    # and R is the polar factor of M = I + [r]× (nearest rotation in the Frobenius norm)
    U, _, Vt = np.linalg.svd(p.matrix())
    np.testing.assert_allclose(U @ Vt, T.R, atol=1e-15)


def test_small_angle_set_is_refused_as_a_similarity_without_orthonormalize():
    p = HelmertParameters(1.0, 2.0, 3.0, 0.5, 0.0, 0.0, 1.0, "position_vector", False)
    with pytest.raises(ValueError, match=r"small-angle \(exact=False\).*not a rotation.*orthonormalize=True"):
        p.to_similarity()
    # a small-angle set without rotation is a similarity as it stands
    q = HelmertParameters(1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, "coordinate_frame", False)
    assert q.to_similarity() == sim3fit.Similarity(np.eye(3), [1, 2, 3], 1 + 1e-6)


def test_to_helmert_requires_convention_and_mode():
    T = _transform()
    with pytest.raises(ValueError, match="convention must be given"):
        T.to_helmert(exact=True)
    with pytest.raises(ValueError, match="exact must be given"):
        T.to_helmert(convention="position_vector")
    with pytest.raises(ValueError, match="convention must be 'position_vector' or 'coordinate_frame', got 'pv'"):
        T.to_helmert(convention="pv", exact=True)
    with pytest.raises(ValueError, match="exact must be True or False, got 1"):
        T.to_helmert(convention="position_vector", exact=1)
    with pytest.raises(ValueError, match="90°"):
        sim3fit.Similarity.from_rotvec([0, 2.0, 0], np.zeros(3)).to_helmert(convention="position_vector",
                                                                            exact=False)


@pytest.mark.parametrize("kwargs,match", [
    (dict(tx=float("nan")), "tx must be finite"),
    (dict(rx="1"), "rx must be a real number, got str"),
    (dict(s=True), "s must be a real number, got bool"),
    (dict(s=-1e6), r"s must be > -1e6 ppm"),
    (dict(convention="frame"), "convention must be 'position_vector' or 'coordinate_frame'"),
    (dict(exact="yes"), "exact must be True or False"),
])
def test_parameters_validate(kwargs, match):
    base = dict(tx=0.0, ty=0.0, tz=0.0, rx=0.0, ry=0.0, rz=0.0, s=0.0, convention="position_vector",
                exact=True)
    with pytest.raises(ValueError, match=match):
        HelmertParameters(**{**base, **kwargs})


@pytest.mark.parametrize("points,match", [
    ([np.nan, 0.0, 0.0], r"^points contains NaN or Inf \(first at point 0\)$"),
    ([[1.0, 2.0, 3.0], [0.0, np.inf, 0.0]], r"^points contains NaN or Inf \(first at point 1\)$"),
    ([[1e300, 0.0, 0.0]], r"^points has coordinates of magnitude 1e\+300 > 1e\+150, beyond what float64"),
    ([1.0, 2.0], r"^points must have a last dimension of 3, got shape \(2,\)$"),
])
@pytest.mark.parametrize("reference_point", [None, (1.0, 2.0, 3.0)])
def test_apply_refuses_points_it_cannot_map(points, match, reference_point):
    p = HelmertParameters(1.0, 2.0, 3.0, 0.1, 0.2, 0.3, 1.5, "position_vector", True, reference_point)
    with pytest.raises(ValueError, match=match):
        p.apply(points)


@pytest.mark.parametrize("convention,exact", MODES)
def test_inverse_is_the_inverse_map(convention, exact):
    p = _transform().to_helmert(convention=convention, exact=exact)
    X = geodetic_to_ecef([41.0, -33.9], [29.0, 151.2], [100.0, 50.0])
    Y = p.apply(X)
    # PROJ's inverse: Mᵀ(Y − T)/scale, in both modes
    M = p.matrix()
    np.testing.assert_allclose(p.inverse().apply(Y), (Y - p.translation) @ M / p.scale, rtol=0, atol=2e-9)
    if exact:
        np.testing.assert_allclose(p.inverse().apply(Y), X, rtol=0, atol=2e-9)


# --- the Jacobian and the propagated covariance ---------------------------------------------------

def _helmert_values(T, convention, exact, reference_point=None):
    return np.array(T.to_helmert(convention=convention, exact=exact, reference_point=reference_point).values)


@pytest.mark.parametrize("convention,exact", MODES)
@pytest.mark.parametrize("arcsec", [(20.0, -35.0, 50.0), (3600.0, -1800.0, 7200.0)])
@pytest.mark.parametrize("reference_point", [None, (4233367.564, 2308135.011, 4161278.32)])  # Molodensky–Badekas
def test_jacobian_against_central_differences(convention, exact, arcsec, reference_point):
    T = _transform(arcsec)
    J = helmert_jacobian(T, convention, exact, reference_point)
    h = 1e-7
    fd = np.zeros((7, 7))
    for k in range(7):
        def at(step):
            d = np.zeros(7)
            d[k] = step
            # through the retraction of docs/conventions.md: R <- exp([ω]×)R, t + δt, s + δs
            R = Rotation.from_rotvec(d[:3]).as_matrix() @ T.R
            return _helmert_values(sim3fit.Similarity(R, T.t + d[3:6], T.s + d[6]), convention, exact, reference_point)
        fd[:, k] = (at(h) - at(-h)) / (2 * h)
    scale = np.abs(J).max(axis=1, keepdims=True)
    np.testing.assert_allclose(J / scale, fd / scale, atol=1e-7)


def _network(rng, n=8):
    """Stations within ~300 km around Istanbul, on the ellipsoid (ECEF, metres)."""
    lat = 41.0 + rng.uniform(-1.5, 1.5, n)
    lon = 29.0 + rng.uniform(-2.0, 2.0, n)
    return geodetic_to_ecef(lat, lon, rng.uniform(0, 500, n))


@pytest.mark.parametrize("convention,exact", [("position_vector", True), ("coordinate_frame", False)])
def test_propagated_covariance_against_monte_carlo(convention, exact):
    """Seeded Monte Carlo of 4000 ML fits of a 300-km network with 5-mm anisotropic noise: the
    Helmert parameters' sample covariance equals the propagated one (whitened: ≈ I)."""
    rng = np.random.default_rng(20261215)
    src = _network(rng)
    n = len(src)
    truth = _transform((1.5, -0.8, 2.2), (0.5, -0.3, 0.2), 3.0)
    dst_true = truth.apply(src)
    Vs = sim3fit.problems.random_covariances(rng, n, 0.005, condition=10)
    Vd = sim3fit.problems.random_covariances(rng, n, 0.005, condition=10)
    B = 4000
    S = src + np.stack([sim3fit.problems.sample_noise(rng, Vs) for _ in range(B)])
    D = dst_true + np.stack([sim3fit.problems.sample_noise(rng, Vd) for _ in range(B)])
    batch = sim3fit.fit_similarity_batch(S, D, np.broadcast_to(Vs, (B, n, 3, 3)),
                                         np.broadcast_to(Vd, (B, n, 3, 3)))
    assert batch.converged.all()
    h = np.array([_helmert_values(sim3fit.Similarity(batch.R[i], batch.t[i], batch.s[i]), convention, exact)
                  for i in range(B)]) * 1e3  # mm, mas, ppb
    h_true = _helmert_values(truth, convention, exact) * 1e3
    # the prediction: a priori (the covariances are absolute), at the truth's Jacobian
    bound = sim3fit.kcr_bound(src, Vs, Vd, truth)
    J = 1e3 * helmert_jacobian(truth, convention, exact)
    predicted = J @ bound @ J.T
    L = np.linalg.cholesky(predicted)
    z = np.linalg.solve(L, (h - h_true).T).T
    C = np.cov(z.T)
    # Wishart spreads at B = 4000: diagonal ±sqrt(2/B) = 0.022, off-diagonal ±1/sqrt(B) = 0.016
    assert np.abs(np.diag(C) - 1).max() < 5 * math.sqrt(2 / B)
    assert np.abs(C - np.diag(np.diag(C))).max() < 5 / math.sqrt(B)
    assert np.abs(z.mean(axis=0)).max() < 5 / math.sqrt(B)
    # and a single fit's HelmertEstimate (a priori) gives the same covariance as the truth's
    est = batch[0].helmert(convention=convention, exact=exact, apriori=True)
    np.testing.assert_allclose(est.covariance, predicted, rtol=0.02, atol=1e-6 * np.abs(predicted).max())


def test_estimate_on_the_gps_data():
    """Table 1: the a-posteriori standard errors in mm, mas, ppb are those of the fit, converted."""
    from sim3fit.experiments.reproduce import gps_data
    from sim3fit.io import match_points

    src, src_cov, dst, dst_cov, _, _ = match_points(*gps_data())
    fit = sim3fit.fit_similarity(src, dst, src_cov, dst_cov)
    est = fit.helmert(convention="position_vector", exact=True)
    assert isinstance(est, HelmertEstimate) and not est.apriori and not est.fixed_scale
    se = est.std_errors
    np.testing.assert_allclose(se[:3], 1e3 * fit.std_errors[3:6], rtol=1e-12)   # mm
    np.testing.assert_allclose(se[6], 1e9 * fit.std_errors[6], rtol=1e-12)      # ppb
    # rotations: for angles of ~10″ the exact angles' Jacobian is I to 1e-4
    np.testing.assert_allclose(se[3:6], fit.std_errors[:3] / ARCSEC * 1e3, rtol=1e-4)
    corr = est.correlation
    np.testing.assert_allclose(np.diag(corr), 1.0)
    np.testing.assert_allclose(corr, corr.T)
    # the geocentric rotation and translation are strongly correlated (docs/errata.md)
    assert np.abs(corr[:3, 3:6]).max() > 0.9
    text = str(est)
    assert "tx" in text and "± " in text and "+proj=helmert" in text
    d = est.to_dict()
    assert d["error_units"]["rx"] == "mas" and set(d["std_errors"]) == set(HELMERT_NAMES)
    # rigid fits: s is fixed at 0 ppm with zero variance and zero correlations
    rigid = sim3fit.fit_similarity(src, dst, src_cov, dst_cov, parameters="rigid")
    est = rigid.helmert(convention="coordinate_frame", exact=False)
    assert est.fixed_scale and est.parameters.s == 0.0 and est.std_errors[6] == 0.0
    np.testing.assert_array_equal(est.correlation[6, :6], 0.0)
    assert "(fixed: rigid fit)" in str(est)


def test_estimate_refuses_bad_arguments():
    prob = sim3fit.problems.random_problem(0, 10)
    fit = sim3fit.fit_similarity(prob.src, prob.dst, prob.src_cov, prob.dst_cov)
    with pytest.raises(ValueError, match="convention must be given"):
        fit.helmert(exact=True)
    with pytest.raises(ValueError, match="apriori must be True or False"):
        fit.helmert(convention="position_vector", exact=True, apriori="no")
    from sim3fit.geodesy.helmert import helmert_estimate
    with pytest.raises(ValueError, match="fit must be a sim3fit.SimilarityFit, got Similarity"):
        helmert_estimate(fit.transform, "position_vector", True)


def test_docs_example_prints_what_the_docs_show():
    """docs/helmert.md's GPS example runs and prints its two output blocks (up to the last digit's
    rounding, the PROJ string by its action: tests/printed.py)."""
    import contextlib
    import io
    import pathlib

    from printed import assert_prints_as_shown

    text = (pathlib.Path(__file__).parent.parent / "docs" / "helmert.md").read_text()
    example = text[text.index("## Example"):]
    blocks, current, lang = [], None, None
    for line in example.splitlines():
        if line.startswith("```"):
            if current is None:
                current, lang = [], line[3:]
            else:
                blocks.append((lang, current))
                current = None
        elif current is not None:
            current.append(line)
    code = "\n".join(next(lines for lang, lines in blocks if lang == "python"))
    shown = [line for lang, lines in blocks if lang == "" for line in lines]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, "docs/helmert.md", "exec"), {})
    assert_prints_as_shown(out.getvalue(), "\n".join(shown) + "\n")


def test_estimate_of_a_failed_fit_is_refused():
    # the batch's placeholder for a problem it could not fit carries infinite covariances
    prob = sim3fit.problems.random_problem(1, 6)
    S = np.stack([prob.src, np.zeros((6, 3))])  # the second problem: all points coincide
    D = np.stack([prob.dst, np.zeros((6, 3))])
    batch = sim3fit.fit_similarity_batch(S, D)
    assert not batch.converged[1]
    with pytest.raises(ValueError, match="the fit's covariance is not finite"):
        batch[1].helmert(convention="position_vector", exact=True)
    with pytest.raises(ValueError, match="points must have a last dimension of 3"):
        HelmertParameters(0, 0, 0, 0, 0, 0, 0, "position_vector", True).apply([1.0, 2.0])
