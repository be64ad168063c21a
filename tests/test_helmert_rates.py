"""The 14-parameter Helmert transformation (sim3fit.geodesy.rates): the model against PROJ (pyproj
applies the package's PROJ strings with rates), the cost's gradient against central differences,
the optimum against an independent optimiser, the estimate's calibration by seeded Monte Carlo
(15 stations worldwide, full covariances over positions and velocities, two epochs), the
decorrelating epoch, the parameter subsets, the residuals' τ-tests, and bad arguments."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import optimize, stats

from sim3fit.geodesy.enu import geodetic_to_ecef
from sim3fit.geodesy.epochs import StationStates
from sim3fit.geodesy.helmert import HelmertParameters, helmert_matrix
from sim3fit.geodesy.rates import (HELMERT14_NAMES, HelmertRates, _matrix_and_derivatives, _model, _Problem,
                                   _TO_SI, fit_helmert_rates)

# a transformation of the size between ITRF realisations (mm, tens of µas, ppb and per year)
TRUTH = HelmertRates([0.0012, -0.0004, 0.0031, 0.00012, -0.00015, 0.0003, 0.0021,
                      0.0002, 0.0001, -0.0019, 0.000011, -0.000019, 0.000007, 0.00012], 2010.0, "position_vector")


def network(rng, n=15):
    """n stations spread over the globe, heights 0–2 km, velocities of plate size (cm/yr)."""
    lat = np.degrees(np.arcsin(rng.uniform(-1, 1, n)))
    lon = rng.uniform(-180, 180, n)
    return geodetic_to_ecef(lat, lon, rng.uniform(0, 2000, n)), rng.normal(size=(n, 3)) * 0.02


def states_covariance(rng, n, sp=3e-3, sv=5e-4):
    """A full (6N, 6N) covariance: mm positions, 0.5 mm/yr velocities, correlated among all."""
    G = rng.standard_normal((6 * n, 6 * n)) / np.sqrt(6 * n)
    D = np.diag(np.r_[np.full(3 * n, sp), np.full(3 * n, sv)])
    return D @ (0.5 * np.eye(6 * n) + G @ G.T) @ D


def problem(rng, truth=TRUTH, n=15, epochs=(2005.0, 2015.0), convention="position_vector", exact=False):
    """Two noisy solutions of one network: A at epochs[0], B = the truth applied (at its t_epoch,
    then moved) at epochs[1], each with its own full covariance."""
    X, V = network(rng, n)
    CA, CB = states_covariance(rng, n), states_covariance(rng, n)
    true_a = StationStates(X, V, epochs[0], np.eye(6 * n))
    at0 = true_a.at(truth.t_epoch)
    XB, VB = _model(truth.values * _TO_SI, at0.positions, at0.velocities, convention, exact)
    true_b = StationStates(XB, VB, truth.t_epoch, np.eye(6 * n)).at(epochs[1])

    def noisy(s, C):
        z = np.linalg.cholesky(C) @ rng.standard_normal(6 * n)
        return StationStates(s.positions + z[:3 * n].reshape(n, 3), s.velocities + z[3 * n:].reshape(n, 3),
                             s.epochs, C)

    return noisy(true_a, CA), noisy(true_b, CB)


# --- the model ------------------------------------------------------------------------------------

@pytest.mark.parametrize("convention", ["position_vector", "coordinate_frame"])
@pytest.mark.parametrize("exact", [False, True])
def test_matrix_is_helmerts_and_its_derivatives_central_differences(convention, exact):
    r = np.array([2e-5, -3e-5, 1.5e-5]) * (1e3 if exact else 1)  # exact: angles where they matter
    M, dM = _matrix_and_derivatives(r, convention, exact)
    np.testing.assert_allclose(M, helmert_matrix(r, convention, exact), rtol=0, atol=1e-15)
    h = 1e-7
    for k in range(3):
        e = np.eye(3)[k] * h
        fd = (helmert_matrix(r + e, convention, exact) - helmert_matrix(r - e, convention, exact)) / (2 * h)
        np.testing.assert_allclose(dM[k], fd, rtol=0, atol=1e-8)


@pytest.mark.parametrize("convention", ["position_vector", "coordinate_frame"])
@pytest.mark.parametrize("exact", [False, True])
def test_pyproj_applies_the_proj_string_with_rates_as_the_package_does(convention, exact):
    """pyproj's time-dependent helmert, from to_proj(), equals HelmertRates.apply at several
    epochs (before, at and after t_epoch) to 1 µm; parameters 1000× TRUTH's (arc-seconds),
    rates 100×, where the exact and small-angle forms differ by far more than that."""
    pyproj = pytest.importorskip("pyproj")
    H = HelmertRates(TRUTH.values * np.r_[np.full(7, 1e3), np.full(7, 1e2)], 2010.5, convention, exact)
    transformer = pyproj.Transformer.from_pipeline(H.to_proj())
    X, _ = network(np.random.default_rng(3), 20)
    for t in (1995.0, 2010.5, 2024.25):
        x, y, z, _ = transformer.transform(X[:, 0], X[:, 1], X[:, 2], np.full(len(X), t))
        np.testing.assert_allclose(np.c_[x, y, z], H.apply(X, t), rtol=0, atol=1e-6)
    # at one epoch it is the seven-parameter set P + Ṗ(t − t₀)
    P = H.at(2020.5)
    assert isinstance(P, HelmertParameters)
    np.testing.assert_allclose(P.values, H.values[:7] + 10 * H.values[7:], rtol=1e-15)


def test_velocities_map_by_the_time_derivative():
    """_model's velocity is d/dt of the position map along the states' motion (central
    differences in time of X_B(t) = T(t) + (1 + D(t))·M(r(t))·X_A(t))."""
    rng = np.random.default_rng(2)
    X, V = network(rng, 5)
    q = TRUTH.values * np.r_[np.full(7, 1e4), np.full(7, 1e3)] * _TO_SI  # large: every term counts

    def position(t):
        qt = q.copy()
        qt[:7] = q[:7] + q[7:] * t
        return _model(qt, X + V * t, V, "position_vector", True)[0]

    h = 1.0  # a year: X_B(t) is nearly quadratic in t, and ECEF rounding (1e-9 m) over 2h stays small
    fd = (position(h) - position(-h)) / (2 * h)
    np.testing.assert_allclose(_model(q, X, V, "position_vector", True)[1], fd, rtol=0, atol=1e-8)


# --- the estimator --------------------------------------------------------------------------------

def _cost_gradient_check(convention, exact):
    rng = np.random.default_rng(4)
    a, b = problem(rng, convention=convention, exact=exact, n=6)
    prob = _Problem(a.at(2010.0), b.at(2010.0), np.arange(14), convention, exact)
    q = TRUTH.values * _TO_SI * 1.3 + 1e-9
    J, g, H, *_ = prob.evaluate(q)
    assert J == pytest.approx(prob.cost(q), rel=1e-12)
    # a tenth of a standard error: J is all but quadratic in q, while the residuals' rounding at
    # ECEF size (1e-9 m of mm errors) puts ~3e-6 into each J, too much for smaller steps
    steps = np.sqrt(1.0 / np.diag(H)) * 0.1
    fd = np.array([(prob.cost(q + np.eye(14)[k] * steps[k]) - prob.cost(q - np.eye(14)[k] * steps[k]))
                   / (2 * steps[k]) for k in range(14)])
    return g, fd, H


@pytest.mark.parametrize("convention,exact", [("position_vector", False), ("coordinate_frame", True)])
def test_gradient_against_central_differences(convention, exact):
    g, fd, H = _cost_gradient_check(convention, exact)
    scale = np.sqrt(np.diag(H))  # gradient per standard error
    np.testing.assert_allclose(g / scale, fd / scale, rtol=1e-5, atol=1e-4)


def test_the_minimum_is_the_one_an_independent_optimiser_finds():
    """Powell's derivative-free method on J (Σ re-evaluated at every point; J carries ~3e-6 of
    rounding from the ECEF residuals, too much for finite-difference gradients), in coordinates whitened by the estimate's covariance (q = q̂ + L·z, L its
    Cholesky factor, so that J is ≈ ½|z|² there) from 3 units away in every one, finds J and
    the parameters of the Gauss–Newton estimate."""
    rng = np.random.default_rng(5)
    a, b = problem(rng, n=8)
    est = fit_helmert_rates(a, b, convention="position_vector", t_epoch=2010.0)
    assert est.converged, est.message
    prob = _Problem(a.at(2010.0), b.at(2010.0), np.arange(14), "position_vector", False)
    L = np.linalg.cholesky(est.covariance * np.outer(_TO_SI, _TO_SI))
    q_hat = est.parameters.values * _TO_SI

    def cost(z):
        return prob.cost(q_hat + L @ z)

    res = optimize.minimize(cost, np.full(14, 3.0), method="Powell",
                            options=dict(xtol=1e-6, ftol=1e-15, maxfev=50000))
    assert res.fun >= est.cost - 1e-5  # J's rounding
    assert res.fun == pytest.approx(est.cost, rel=1e-7)
    np.testing.assert_allclose(res.x, 0.0, atol=1e-2)  # within 1e-2 of a standard error


@pytest.fixture(scope="module")
def monte_carlo():
    rng = np.random.default_rng(2024)
    z, chi2 = [], []
    for _ in range(150):
        a, b = problem(rng)
        est = fit_helmert_rates(a, b, convention="position_vector", t_epoch=2010.0)
        assert est.converged, est.message
        z.append((est.parameters.values - TRUTH.values) / np.sqrt(np.diag(est.covariance)))
        chi2.append(2 * est.cost)
    return np.array(z), np.array(chi2), est.dof


def test_monte_carlo_each_parameter_within_its_standard_error(monte_carlo):
    """150 seeded problems: the normalised errors of all 14 parameters have mean 0 (|mean| ≤ 4
    standard errors of a mean over 150) and unit spread (each within the 99.9 % range of a χ²
    variance estimate), and the pooled errors are normal (KS)."""
    z, _, _ = monte_carlo
    m = z.shape[0]
    assert np.all(np.abs(z.mean(axis=0)) <= 4 / np.sqrt(m)), z.mean(axis=0)
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], m - 1) / (m - 1)
    var = z.var(axis=0, ddof=1)
    assert np.all((lo <= var) & (var <= hi)), var
    assert stats.kstest(z.reshape(-1), "norm").pvalue > 1e-3


def test_monte_carlo_2J_is_chi_square(monte_carlo):
    _, chi2, dof = monte_carlo
    assert dof == 6 * 15 - 14
    assert stats.kstest(chi2, "chi2", args=(dof,)).pvalue > 1e-3


def test_decorrelating_epoch():
    """t_epoch=None: the parameters at the chosen epoch are less correlated with their rates (sum of
    squared correlations) than at the fixed epochs either side, and it is the same estimate moved
    in time: P(t*) = P(t₀) + Ṗ(t* − t₀) with unchanged rates."""
    rng = np.random.default_rng(6)
    a, b = problem(rng, epochs=(2001.0, 2019.0))

    def total(est):
        c = est.correlation
        return float(np.sum(c[np.arange(7), np.arange(7) + 7] ** 2))

    best = fit_helmert_rates(a, b, convention="position_vector")
    t = best.parameters.t_epoch
    assert 2001.0 < t < 2019.0
    for other in (t - 3.0, t + 3.0):
        assert total(best) < total(fit_helmert_rates(a, b, convention="position_vector", t_epoch=other))
    fixed = fit_helmert_rates(a, b, convention="position_vector", t_epoch=2010.0)
    moved = fixed.parameters.values[:7] + fixed.parameters.values[7:] * (t - 2010.0)
    sd = fixed.std_errors / 1e3
    np.testing.assert_allclose(best.parameters.values[:7], moved, rtol=0, atol=1e-6 * sd[:7].max())
    np.testing.assert_allclose(best.parameters.values[7:], fixed.parameters.values[7:], rtol=0,
                               atol=1e-6 * sd[7:].max())


@pytest.mark.parametrize("parameters,free", [("translation", ("tx", "ty", "tz", "dx", "dy", "dz")),
                                             ("rigid", tuple(n for n in HELMERT14_NAMES if n not in ("s", "ds"))),
                                             (("tx", "ty", "tz", "s"), ("tx", "ty", "tz", "s"))])
def test_parameter_subsets_hold_the_others_at_zero(parameters, free):
    rng = np.random.default_rng(7)
    truth = HelmertRates(np.where(np.isin(HELMERT14_NAMES, free), TRUTH.values, 0.0), 2010.0, "position_vector")
    a, b = problem(rng, truth=truth)
    est = fit_helmert_rates(a, b, convention="position_vector", t_epoch=2010.0, parameters=parameters)
    assert est.estimated == free and est.dof == 90 - len(free)
    fixed = ~np.isin(HELMERT14_NAMES, free)
    assert np.all(est.parameters.values[fixed] == 0.0) and np.all(est.covariance[fixed] == 0.0)
    z = (est.parameters.values[~fixed] - truth.values[~fixed]) / np.sqrt(np.diag(est.covariance)[~fixed])
    assert np.all(np.abs(z) < 5)


def test_coordinate_frame_is_position_vector_with_rotations_negated():
    rng = np.random.default_rng(8)
    a, b = problem(rng)
    pv = fit_helmert_rates(a, b, convention="position_vector", t_epoch=2010.0)
    cf = fit_helmert_rates(a, b, convention="coordinate_frame", t_epoch=2010.0)
    sign = np.ones(14)
    sign[[3, 4, 5, 10, 11, 12]] = -1
    np.testing.assert_allclose(cf.parameters.values, sign * pv.parameters.values, rtol=0,
                               atol=1e-9 * np.abs(pv.parameters.values).max())
    assert cf.cost == pytest.approx(pv.cost, rel=1e-10)


def test_residuals_flag_a_station_bad_only_in_its_vertical_velocity():
    """A 5 mm/yr error in one station's up velocity (10σ): its τ there exceeds the critical value
    and no other component of any station does; the residuals are in east/north/up."""
    rng = np.random.default_rng(9)
    a, b = problem(rng)
    n = len(b)
    from sim3fit.geodesy.enu import ecef_to_geodetic, enu_rotation
    lat, lon, _ = ecef_to_geodetic(b.positions[3])
    up = enu_rotation(lat, lon)[2]
    V = b.velocities.copy()
    V[3] += 0.005 * up
    bad = StationStates(b.positions, V, b.epochs, b.covariance, b.ids)
    est = fit_helmert_rates(a, bad, convention="position_vector", t_epoch=2010.0)
    r = est.residuals
    assert r.position_enu.shape == r.velocity_enu.shape == (n, 3)
    assert ("3", "velocity up") in r.flagged
    assert all(sid == "3" for sid, _ in r.flagged), r.flagged
    clean = fit_helmert_rates(a, b, convention="position_vector", t_epoch=2010.0).residuals
    assert clean.flagged == ()
    assert np.abs(clean.position_tau).max() < clean.tau_critical


def test_proj_string_and_json_of_the_estimate():
    pytest.importorskip("pyproj")
    import json

    import pyproj

    rng = np.random.default_rng(10)
    a, b = problem(rng)
    est = fit_helmert_rates(a, b, convention="coordinate_frame")
    d = json.loads(json.dumps(est.to_dict()))
    h = d["helmert"]
    for name in HELMERT14_NAMES:
        assert name in h and f"sigma_{name}" in h
    assert h["t_epoch"] == est.parameters.t_epoch and "+t_epoch=" in d["proj"]
    assert h["sigma_units"]["drx"] == "mas/yr" and h["units"]["ds"] == "ppm/yr"
    # the string moves A's positions at its epoch as the estimate does
    tr = pyproj.Transformer.from_pipeline(d["proj"])
    x, y, z, _ = tr.transform(*a.positions.T, a.epochs)
    np.testing.assert_allclose(np.c_[x, y, z], est.parameters.apply(a.positions, a.epochs), rtol=0, atol=1e-6)


@pytest.mark.parametrize("kwargs,match", [
    (dict(convention="position"), r"convention must be 'position_vector' or 'coordinate_frame', got 'position'"),
    (dict(convention="position_vector", parameters="affine"), r"parameters must be one of"),
    (dict(convention="position_vector", parameters=("tx", "tx")), r"distinct names"),
    (dict(convention="position_vector", alpha=1.5), r"alpha must be in \(0, 1\)"),
    (dict(convention="position_vector", max_iter=0), r"max_iter must be a positive integer"),
    (dict(convention="position_vector", t_epoch="soon"), r"an epoch must be a decimal year or a datetime"),
])
def test_bad_arguments_are_named(kwargs, match):
    a, b = problem(np.random.default_rng(11), n=4)
    with pytest.raises(ValueError, match=match):
        fit_helmert_rates(a, b, **kwargs)


def test_too_few_stations_and_mismatched_solutions():
    a, b = problem(np.random.default_rng(12), n=4)
    with pytest.raises(ValueError, match=r"1 station\(s\) give 6 equations for 14 parameters: at least 3"):
        fit_helmert_rates(a.subset([0]), b.subset([0]), convention="position_vector")
    with pytest.raises(ValueError, match=r"a and b must have the same stations, got 4 and 3"):
        fit_helmert_rates(a, b.subset([0, 1, 2]), convention="position_vector")
    with pytest.raises(ValueError, match=r"a and b must be StationStates"):
        fit_helmert_rates(a.positions, b, convention="position_vector")


def test_per_station_covariances_give_the_dense_fit():
    """Uncorrelated stations given as (N, 6, 6) blocks (the O(N) path) and the same covariance as
    one (6N, 6N) matrix give the same estimate, covariance and residuals; also after at()."""
    rng = np.random.default_rng(13)
    n = 9
    X, V = network(rng, n)

    def blocks():
        G = rng.standard_normal((n, 6, 6)) * np.r_[np.full(3, 3e-3), np.full(3, 4e-4)][None, :, None]
        return G @ G.transpose(0, 2, 1) + np.diag(np.r_[np.full(3, 1e-6), np.full(3, 1e-8)])

    def dense(B):
        C = np.zeros((6 * n, 6 * n))
        for i in range(n):
            k = np.r_[3 * i:3 * i + 3, 3 * n + 3 * i:3 * n + 3 * i + 3]
            C[np.ix_(k, k)] = B[i]
        return C

    BA, BB = blocks(), blocks()
    a_dense, b_dense = problem(rng, n=n)  # only for its data
    a_blk = StationStates(a_dense.positions, a_dense.velocities, rng.uniform(2000, 2010, n), BA)
    b_blk = StationStates(b_dense.positions, b_dense.velocities, rng.uniform(2012, 2020, n), BB)
    a_full = StationStates(a_blk.positions, a_blk.velocities, a_blk.epochs, dense(BA))
    b_full = StationStates(b_blk.positions, b_blk.velocities, b_blk.epochs, dense(BB))
    np.testing.assert_allclose(dense(a_blk.at(2011.0).covariance), a_full.at(2011.0).covariance, rtol=1e-13,
                               atol=1e-22)
    fb = fit_helmert_rates(a_blk, b_blk, convention="position_vector", t_epoch=2011.0)
    fd = fit_helmert_rates(a_full, b_full, convention="position_vector", t_epoch=2011.0)
    np.testing.assert_allclose(fb.parameters.values, fd.parameters.values, rtol=0,
                               atol=1e-9 * np.abs(fd.parameters.values).max())
    np.testing.assert_allclose(fb.covariance, fd.covariance, rtol=1e-9, atol=1e-30)
    assert fb.cost == pytest.approx(fd.cost, rel=1e-10)
    np.testing.assert_allclose(fb.residuals.velocity_tau, fd.residuals.velocity_tau, rtol=1e-8, atol=1e-10)


def test_from_proj_reads_what_to_proj_writes_and_proj_init_files():
    for H in (TRUTH, HelmertRates(TRUTH.values * 7.0, 2015.25, "coordinate_frame", True)):
        back = HelmertRates.from_proj(H.to_proj())
        np.testing.assert_array_equal(back.values, H.values)
        assert (back.t_epoch, back.convention, back.exact) == (H.t_epoch, H.convention, H.exact)
    pub = HelmertRates.from_proj("+proj=helmert +x=0.0016 +y=0.0019 +z=0.0024 +s=-0.00002 +dz=-0.0001 +ds=0.00003 "
                                 "+t_epoch=2010.0 +convention=position_vector")
    assert pub.tx == 0.0016 and pub.dz == -0.0001 and pub.ds == 0.00003 and pub.rx == 0.0 and pub.t_epoch == 2010.0
    with pytest.raises(ValueError, match=r"\+inv of a time-dependent Helmert is not a Helmert with rates"):
        HelmertRates.from_proj("+proj=helmert +x=1 +dx=0.1 +t_epoch=2010 +inv")
    with pytest.raises(ValueError, match=r"text must be one \+proj=helmert step"):
        HelmertRates.from_proj("+proj=pipeline +step +proj=helmert +x=1")
    with pytest.raises(ValueError, match=r"convention= is missing; PROJ requires"):
        HelmertRates.from_proj("+proj=helmert +drx=1 +t_epoch=2010")
    with pytest.raises(ValueError, match=r"convention"):
        HelmertRates.from_proj("+proj=helmert +rx=1 +convention=sideways")


def test_degenerate_inputs_are_named():
    """A station whose covariance vanishes in both solutions is named (dense and per station);
    stations all at one place are a GeometryError; stations in another order are refused; a
    numpy alpha is a number."""
    import sim3fit

    rng = np.random.default_rng(14)
    a, b = problem(rng, n=6)
    ids = tuple(f"S{i}" for i in range(6))

    def zeroed(s, k):
        C = s.covariance.copy()
        idx = np.r_[3 * k:3 * k + 3, 18 + 3 * k:18 + 3 * k + 3]
        C[idx, :] = 0.0
        C[:, idx] = 0.0
        return StationStates(s.positions, s.velocities, s.epochs, C, ids)

    with pytest.raises(ValueError, match=r"the combined covariance of station S2 .* is singular"):
        fit_helmert_rates(zeroed(a, 2), zeroed(b, 2), convention="position_vector")
    blocks = np.tile(np.eye(6) * 1e-6, (6, 1, 1))
    blocks[4] = 0.0
    pa = StationStates(a.positions, a.velocities, a.epochs, blocks, ids)
    pb = StationStates(b.positions, b.velocities, b.epochs, blocks, ids)
    with pytest.raises(ValueError, match=r"the combined covariance of station S4 .* is singular"):
        fit_helmert_rates(pa, pb, convention="position_vector")
    one = StationStates(np.tile(a.positions[:1], (6, 1)), a.velocities, a.epochs, a.covariance)
    with pytest.raises(sim3fit.GeometryError, match=r"the stations do not determine the parameters"):
        fit_helmert_rates(one, StationStates(np.tile(b.positions[:1], (6, 1)), b.velocities, b.epochs,
                                             b.covariance), convention="position_vector")
    swapped = StationStates(b.positions, b.velocities, b.epochs, b.covariance, ids[::-1])
    with pytest.raises(ValueError, match=r"a and b must list the same stations in the same order .* station 0 is "
                                         r"'S0' in a and 'S5' in b"):
        fit_helmert_rates(StationStates(a.positions, a.velocities, a.epochs, a.covariance, ids), swapped,
                          convention="position_vector")
    assert fit_helmert_rates(a, b, convention="position_vector", alpha=np.float32(0.01)).residuals.alpha == \
        pytest.approx(0.01)


def test_epochs_given_as_text_arrays_and_aware_datetimes():
    import datetime as dt

    from sim3fit.geodesy.epochs import decimal_year

    X = np.ones((3, 3)) * 4e6
    for epochs in ("2010.5", np.array(2010.5), 2010.5):
        np.testing.assert_array_equal(StationStates(X, np.zeros((3, 3)), epochs, np.eye(18)).epochs, 2010.5)
    plus_one = dt.timezone(dt.timedelta(hours=1))
    aware = dt.datetime(2010, 1, 1, 0, 30, tzinfo=plus_one)  # 2009-12-31 23:30 UTC
    assert decimal_year(aware) == pytest.approx(decimal_year(dt.datetime(2009, 12, 31, 23, 30)), abs=1e-12)
    s = StationStates(X + np.arange(9).reshape(3, 3), np.zeros((3, 3)), 2000.0, np.diag(np.arange(1.0, 19.0)))
    np.testing.assert_array_equal(s.subset([-1]).covariance, s.subset([2]).covariance)
