"""§7: the GPS data of Table 1 and the printed Table 2."""

import numpy as np
import pytest
from scipy.optimize import minimize

import sim3fit
from sim3fit.experiments.reproduce import gps_data, paper_table2, table2

import twins


@pytest.fixture(scope="module")
def data():
    return gps_data()


@pytest.fixture(scope="module")
def result():
    return table2()


def test_shipped_data_is_table_1(data):
    src, dst = data
    assert src.ids == dst.ids == ("P1", "P2", "P3", "P4", "P5")
    np.testing.assert_array_equal(src.points[0], [4233187.8344, 2308228.6785, 4161469.1229])
    np.testing.assert_array_equal(dst.points[4], [4233770.4534, 2308340.5219, 4160740.3181])
    np.testing.assert_allclose(src.cov[1] * 1e8, [[234, 83, 136], [83, 97, 58], [136, 58, 245]])
    np.testing.assert_allclose(dst.cov[3] * 1e8, [[141, 47, 70], [47, 49, 38], [70, 38, 96]])


def test_method_1_reproduces_the_printed_column(result):
    """Every printed digit of s, the axis (with the l3 erratum) and Ω. For t the 8th decimal is
    float64 rounding noise amplified by the geometry (see TABLE2_NOTES): 40-digit arithmetic on
    the same float64 inputs gives t = (-199.86035619965, 42.525302924777, 143.65787064123), so t
    is checked to one unit of the last printed digit plus that noise (2e-8 m)."""
    m = result["methods"]["isotropic"]
    paper = m["paper"]
    assert round(m["s"], 8) == pytest.approx(paper["s"], abs=1e-12)
    for i in range(3):
        assert round(m["axis"][i], 8) == pytest.approx(paper["l"][i], abs=1e-12)
    assert round(m["angle_deg"], 8) == pytest.approx(paper["angle_deg"], abs=1e-12)
    np.testing.assert_allclose(m["t"], paper["t"], atol=2e-8, rtol=0)
    np.testing.assert_allclose(m["t"], [-199.86035619965, 42.525302924777, 143.65787064123], atol=1e-8, rtol=0)


def test_printed_erratum_l3_is_not_a_unit_vector():
    printed = np.array(paper_table2()["columns"]["isotropic"]["l"])
    assert abs(np.linalg.norm(printed) - 1) > 0.03  # |l| = 0.969, far beyond 8-digit rounding
    corrected = printed.copy()
    corrected[2] = -0.35684003
    assert np.linalg.norm(corrected) == pytest.approx(1.0, abs=1e-8)


def test_method_3_is_a_verified_minimum_near_the_paper(data, result):
    src, dst = data
    f = sim3fit.fit_similarity(src.points, dst.points, src.cov, dst.cov)
    assert f.converged
    iso = sim3fit.fit_similarity(src.points, dst.points, src.cov, dst.cov, method="isotropic")
    assert f.cost < iso.cost
    # an independent optimiser on J (twin, user frame, relative parameters scaled to their std errors)
    se = f.std_errors
    J = lambda x: twins.cost(src.points, dst.points, src.cov, dst.cov, *twins.perturbed(f.R, f.t, f.s, x * se))
    for start in (np.zeros(7), 0.3 * np.ones(7), -0.5 * np.ones(7)):
        res = minimize(J, start, method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 20000, "maxfev": 20000})
        assert res.fun >= f.cost - 1e-7 * f.cost
    # within its standard errors of the printed column, in every parameter
    m = result["methods"]["ml"]
    assert max(m["difference_in_std_errors"]) < 0.1
    # the statistics reported with it
    assert f.dof == 8
    assert f.noise_level == pytest.approx(np.sqrt(2 * f.cost / 8))
    assert f.p_value < 1e-100  # the similarity does not explain the motion at the given covariances


def test_table2_json_is_serialisable(result):
    import json

    text = json.dumps(result)
    back = json.loads(text)
    assert set(back["methods"]) >= {"isotropic", "ml"}


def t_resolution(data, method):
    """How far t moves when one input coordinate moves by one ulp (the largest over all of
    them): the float64 resolution of t for these data (the rotation about the Earth's centre
    multiplies ulp-level changes of the centred data by |r_c| = 6.4e6 m)."""
    src, dst = data
    ref = sim3fit.fit_similarity(src.points, dst.points, src.cov, dst.cov, method=method).t
    moves = []
    for i in range(len(src.points)):
        for k in range(3):
            x = src.points.copy()
            x[i, k] = np.nextafter(x[i, k], np.inf)
            moves.append(np.abs(sim3fit.fit_similarity(x, dst.points, src.cov, dst.cov, method=method).t - ref).max())
    return max(moves)


def test_method_2_reproduces_the_printed_column(result, data):
    """All printed digits of s, l, Ω, with the sign erratum of t2; t within its float64
    resolution (docs/gps.md: Method 2's t moves by 9e-7 m with a one-ulp change of the src
    centroid, and the core's centroid is the exactly rounded one)."""
    m = result["methods"]["ml-rotation"]
    paper = m["paper"]
    assert m["paper_as_printed"]["t"][1] == pytest.approx(-paper["t"][1])
    assert round(m["s"], 8) == pytest.approx(paper["s"], abs=1e-12)
    for i in range(3):
        assert round(m["axis"][i], 8) == pytest.approx(paper["l"][i], abs=1e-12)
    assert round(m["angle_deg"], 8) == pytest.approx(paper["angle_deg"], abs=1e-12)
    resolution = t_resolution(data, "ml-rotation")
    assert 1e-7 < resolution < 1e-5  # measured: 7.8e-6 m
    np.testing.assert_allclose(m["t"], paper["t"], atol=resolution, rtol=0)
    assert result["methods"]["ml"]["cost"] < m["cost"] < result["methods"]["isotropic"]["cost"]
