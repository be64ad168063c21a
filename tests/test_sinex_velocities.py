"""Velocities in SINEX (VELX, VELY, VELZ and the (6N, 6N) covariance over positions and velocities,
every matrix form), SOLUTION/EPOCHS, decimal years, epoch propagation of StationStates against a
plain loop, the pairing of two solutions by validity intervals, fuzzing of files with velocities,
and the whole path: two SINEX files years apart → pair_stations → fit_helmert_rates."""

from __future__ import annotations

import datetime as dt
import io
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from test_sinex import mutations

from sim3fit._validate import OptionError
from sim3fit.geodesy.epochs import StationStates, decimal_year, from_decimal_year, pair_stations
from sim3fit.geodesy.rates import fit_helmert_rates
from sim3fit.geodesy.sinex import SinexWarning, parse_sinex, read_sinex, station_parameters, write_sinex

CORPUS = Path(__file__).parent / "corpus" / "sinex"


def solution(rng, n=4, sites=None, epoch=dt.datetime(2015, 1, 1), solution_numbers=None, validity=None):
    """(parameters, K, points, velocities) of a solution with velocities; K (6N, 6N) full."""
    sites = sites or [f"S{i:03d}" for i in range(n)]
    P = np.array([4208830.7, 2334850.0, 4171267.1]) + rng.normal(size=(n, 3)) * 3e4
    V = rng.normal(size=(n, 3)) * 0.02
    params = station_parameters(sites, P, velocities=V, epochs=[epoch] * n, solution_numbers=solution_numbers)
    G = rng.standard_normal((6 * n, 6 * n)) / 3
    D = np.diag(np.r_[np.full(3 * n, 2e-3), np.full(3 * n, 3e-4)])
    return params, D @ (np.eye(6 * n) + G @ G.T) @ D, P, V


@pytest.mark.parametrize("kind", ["COVA", "CORR", "INFO"])
@pytest.mark.parametrize("triangle", ["L", "U"])
def test_velocities_and_their_covariance_read_back(kind, triangle):
    params, K, P, V = solution(np.random.default_rng(1))
    buf = io.StringIO()
    write_sinex(buf, params, K, kind=kind, triangle=triangle, variance_factor=1.4 if kind == "INFO" else None)
    sol = parse_sinex(buf.getvalue(), "v.snx")
    tol = (1e-11 if kind == "INFO" else 1e-14) * np.abs(K).max()
    np.testing.assert_allclose(sol.pv_covariance, K, rtol=0, atol=tol)
    np.testing.assert_array_equal(sol.covariance, sol.pv_covariance[:12, :12])
    np.testing.assert_allclose(sol.velocities, V, rtol=1e-14, atol=0)
    np.testing.assert_allclose(sol.velocity_std_devs.reshape(-1), np.sqrt(np.diag(K))[12:], rtol=1e-5)
    assert sol.other_parameters == () and sol.warnings == () and sol.validity is None
    states = sol.states()
    np.testing.assert_allclose(states.epochs, 2015.0)
    assert states.ids == sol.ids and not states.velocities.flags.writeable


def test_partial_velocities_are_counted_not_used():
    """VELX of one station only (tests/corpus/sinex/good_cova_l.snx): no velocity field, the rows
    counted, and states() says why it cannot give one."""
    sol = read_sinex(CORPUS / "good_cova_l.snx")
    assert sol.velocities is None and sol.pv_covariance is None and sol.other_parameters == (("VELX", 1),)
    with pytest.raises(ValueError, match=r"no velocities \(VELX, VELY, VELZ of every station\) \(it has 1 VELX "
                                         r"rows, not all three for every station\)"):
        sol.states()


def test_corpus_files_with_velocities_agree():
    """COVA with SOLUTION/EPOCHS, INFO with a variance factor, and four-digit years (SINEX 2.10+,
    in ESTIMATE and EPOCHS) hold the same solution."""
    ref = read_sinex(CORPUS / "ok_velocities.snx")
    assert ref.validity[0] == (dt.datetime(2008, 3, 1), dt.datetime(2021, 6, 30))
    for name in ("ok_velocities_info.snx", "ok_velocities_four_digit_year.snx"):
        sol = read_sinex(CORPUS / name)
        assert sol.ids == ref.ids and sol.epochs == ref.epochs and sol.validity == ref.validity
        np.testing.assert_allclose(sol.velocities, ref.velocities, rtol=0, atol=1e-16)
        np.testing.assert_allclose(sol.pv_covariance, ref.pv_covariance, rtol=0,
                                   atol=1e-11 * np.abs(ref.pv_covariance).max())


# --- decimal years and propagation ----------------------------------------------------------------

@pytest.mark.parametrize("when,year", [(dt.datetime(2010, 1, 1), 2010.0), (dt.datetime(2020, 7, 2), 2020.5),
                                       (dt.datetime(2019, 7, 2, 12), 2019.5), (dt.date(2000, 12, 31), 2000 + 365 / 366)])
def test_decimal_years(when, year):
    assert decimal_year(when) == pytest.approx(year, abs=1e-12)
    back = from_decimal_year(decimal_year(when))
    assert abs((back - dt.datetime(when.year, when.month, when.day, getattr(when, "hour", 0))).total_seconds()) < 1e-3


def test_propagation_against_a_loop():
    """at(t): each station moved by its own interval, the covariance J·C·Jᵀ of the (6N, 6N)
    propagation matrix; there and back is the identity."""
    rng = np.random.default_rng(2)
    n = 5
    _, K, P, V = solution(rng, n)
    epochs = rng.uniform(2000, 2020, n)
    s = StationStates(P, V, epochs, K)
    moved = s.at(2012.25)
    for i in range(n):
        np.testing.assert_allclose(moved.positions[i], P[i] + V[i] * (2012.25 - epochs[i]), rtol=1e-15)
    J = np.eye(6 * n)
    for i in range(n):
        for c in range(3):
            J[3 * i + c, 3 * n + 3 * i + c] = 2012.25 - epochs[i]
    np.testing.assert_allclose(s.propagation(2012.25), J)
    np.testing.assert_allclose(moved.covariance, J @ K @ J.T, rtol=1e-12, atol=1e-20)
    back = StationStates(moved.positions, V, moved.epochs, moved.covariance).at(2012.25)
    np.testing.assert_allclose(back.covariance, moved.covariance, rtol=1e-14)


@pytest.mark.parametrize("kwargs,match", [
    (dict(positions=np.zeros((2, 2))), r"positions must have shape \(N, 3\), got \(2, 2\)"),
    (dict(velocities=np.zeros((3, 3))), r"velocities must have the shape of positions, \(2, 3\), got \(3, 3\)"),
    (dict(covariance=np.eye(6)), r"covariance must have shape \(12, 12\) for 2 stations"),
    (dict(epochs=[2000.0]), r"epochs must be one epoch or 2 \(one per station\), got 1"),
    (dict(epochs=float("nan")), r"an epoch must be finite"),
    (dict(velocities=np.full((2, 3), np.nan)), r"velocities contains NaN or Inf"),
])
def test_bad_states_are_named(kwargs, match):
    args = dict(positions=np.ones((2, 3)), velocities=np.zeros((2, 3)), epochs=2000.0, covariance=np.eye(12))
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        StationStates(**args)


# --- pairing --------------------------------------------------------------------------------------

def _file(rng, sites, numbers, validity, epoch):
    params, K, P, V = solution(rng, len(sites), sites=sites, epoch=epoch, solution_numbers=numbers)
    rows = [(s, "A", n, a, b) for s, n, (a, b) in zip(sites, numbers, validity)] if validity else None
    buf = io.StringIO()
    write_sinex(buf, params, K, solution_epochs=rows)
    return buf.getvalue()


def test_pairing_by_validity_intervals():
    """A site split at a discontinuity is two stations: its solutions pair by overlapping validity,
    whatever their numbers (B renumbered them); a solution overlapping two is unmatched."""
    rng = np.random.default_rng(3)
    d = dt.datetime
    a = parse_sinex(_file(rng, ["AAAA", "BBBB", "BBBB", "CCCC"], ["1", "1", "2", "1"],
                          [(None, None), (None, d(2010, 5, 1)), (d(2010, 5, 1), None), (None, None)],
                          d(2012, 1, 1)), "a.snx")
    b = parse_sinex(_file(rng, ["AAAA", "BBBB", "BBBB", "CCCC"], ["3", "7", "8", "1"],
                          [(None, None), (None, d(2010, 5, 1)), (d(2010, 5, 1), None), (None, None)],
                          d(2018, 1, 1)), "b.snx")
    sa, sb, ids, unmatched = pair_stations(a, b)
    assert ids == ("AAAA A", "BBBB A 1", "BBBB A 2", "CCCC A") and unmatched == []
    np.testing.assert_array_equal(sa.positions, a.points)
    np.testing.assert_array_equal(sb.positions, b.points)
    assert sa.ids == sb.ids == ids
    # B splits BBBB once more, in the middle of A's second solution: that one overlaps two
    c = parse_sinex(_file(rng, ["AAAA", "BBBB", "BBBB", "BBBB", "CCCC"], ["1", "1", "2", "3", "1"],
                          [(None, None), (None, d(2010, 5, 1)), (d(2010, 5, 1), d(2015, 1, 1)), (d(2015, 1, 1), None),
                           (None, None)], d(2018, 1, 1)), "c.snx")
    with pytest.raises(OptionError, match=r"3 unmatched station\(s\): BBBB A 2 \(its validity overlaps several "
                                          r"solutions in c\.snx; a\.snx, line \d+\)"):
        pair_stations(a, c)
    sa, sc, ids, unmatched = pair_stations(a, c, allow_unmatched=True)
    assert ids == ("AAAA A", "BBBB A 1", "CCCC A") and len(unmatched) == 3
    # without SOLUTION/EPOCHS, solution numbers pair (b's 7 and 8 are then unmatched)
    a2 = parse_sinex(_file(rng, ["AAAA", "BBBB", "BBBB"], ["1", "1", "2"], None, d(2012, 1, 1)), "a2.snx")
    b2 = parse_sinex(_file(rng, ["AAAA", "BBBB", "BBBB"], ["1", "2", "7"], None, d(2012, 1, 1)), "b2.snx")
    _, _, ids, unmatched = pair_stations(a2, b2, allow_unmatched=True)
    assert ids == ("AAAA A", "BBBB A 2")
    assert unmatched[0].startswith("BBBB A 1 (no solution with its number in b2.snx; a2.snx, line")


def test_two_sinex_files_years_apart_give_the_14_parameters():
    """The whole path: B = a known 14-parameter transformation of A's network, both written as
    SINEX with full covariances at epochs ten years apart, read, paired and fitted: every
    parameter within 4.5 of its standard errors."""
    from test_helmert_rates import TRUTH, problem

    rng = np.random.default_rng(4)
    a, b = problem(rng, n=12)

    def write(states, name, epoch):
        sites = [f"S{i:03d}" for i in range(len(states))]
        params = station_parameters(sites, states.positions, velocities=states.velocities,
                                    epochs=[from_decimal_year(epoch)] * len(states))
        buf = io.StringIO()
        write_sinex(buf, params, states.covariance)
        return parse_sinex(buf.getvalue(), name)

    sa, sb, ids, _ = pair_stations(write(a, "a.snx", 2005.0), write(b, "b.snx", 2015.0))
    est = fit_helmert_rates(sa, sb, convention="position_vector", t_epoch=2010.0)
    z = (est.parameters.values - TRUTH.values) / np.sqrt(np.diag(est.covariance))
    assert est.converged and np.all(np.abs(z) < 4.5), z
    assert est.ids == ids


# --- fuzzing --------------------------------------------------------------------------------------

FUZZ = settings(max_examples=120, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
GOOD = [(CORPUS / n).read_text() for n in ("ok_velocities.snx", "ok_velocities_four_digit_year.snx")]


@FUZZ
@given(mutations(GOOD, "0123456789 .-+E:/xy*"))
def test_fuzz_files_with_velocities(text):
    """A mutated file with velocities reads to a consistent solution or a ValueError naming the
    file; where it has velocities, states() and a move in time work on them."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SinexWarning)
            sol = parse_sinex(text, "fuzz.snx")
    except ValueError as exc:
        assert str(exc).startswith("fuzz.snx: ") and "\n" not in str(exc)
        return
    n = len(sol)
    if sol.velocities is None:
        return
    assert sol.velocities.shape == (n, 3) and sol.pv_covariance.shape == (6 * n, 6 * n)
    assert np.all(np.isfinite(sol.pv_covariance)) and np.array_equal(sol.pv_covariance, sol.pv_covariance.T)
    assert sol.validity is None or len(sol.validity) == n
    try:
        states = sol.states()
    except ValueError as exc:  # a station without an epoch
        assert "has no epoch" in str(exc)
        return
    moved = states.at(2020.0)
    assert np.all(np.isfinite(moved.positions)) and np.all(np.isfinite(moved.covariance))
