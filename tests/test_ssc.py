"""The IERS/ITRF SSC reader (sim3fit.geodesy.ssc): the malformed-file corpus (tests/corpus/ssc/,
written here in the shape of the ITRF2014 and ITRF2008 GNSS files), the valid variants, zero
sigmas, the states it gives, pairing two SSC files by validity interval, fuzzing, and the
14-parameter fit from two SSC files."""

from __future__ import annotations

import datetime as dt
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from sim3fit.geodesy.epochs import from_decimal_year, pair_stations
from sim3fit.geodesy.rates import fit_helmert_rates
from sim3fit.geodesy.ssc import SscWarning, parse_ssc, read_ssc
from test_sinex import mutations

CORPUS = Path(__file__).parent / "corpus" / "ssc"

CORPUS_ERRORS = [
    ("no_epoch.ssc", r"line 8: no reference epoch before the first station \(the header's 'STATION POSITIONS AT "
                     r"EPOCH YYYY\.Y'\): not an SSC file\?"),
    ("velocity_other_domes.ssc", r"line 17: the velocity line of 20101S003 \(line 16\) must start with the same DOMES "
                                 r"number, got '20101S004'"),
    ("velocity_fields.ssc", r"line 9: a velocity line has the DOMES number, VX, VY, VZ and three sigmas; got 6 fields"),
    ("position_fields.ssc", r"line 8: a position line has the DOMES number, the site name, the technique, the site id, "
                            r"X, Y, Z and three sigmas .* got 8 fields"),
    ("bad_number.ssc", r"line 8: Y '512345\.67x9' is not a number"),
    ("negative_sigma.ssc", r"line 18: sigma X '-0\.0010' must be >= 0"),
    ("bad_site_id.ssc", r"line 8: site id 'AB\?D' is not 4 letters or digits"),
    ("bad_solution_number.ssc", r"line 10: solution number 'x' is not a positive integer"),
    ("bad_epoch.ssc", r"line 12, columns 104-115 \(epoch\): '05:1x0:00000' is not an epoch YY:DDD:SSSSS"),
    ("end_before_start.ssc", r"line 12: the data end 04:250:43200 is before the data start 05:120:00000"),
    ("duplicate_solution.ssc", r"line 14: solution 2 of EFGH 12346M002 is given twice \(first on line 12\)"),
    ("missing_velocity.ssc", r"line 18: the position line of 40101M004 has no velocity line after it \(the file ends\)"),
    ("text_after_data.ssc", r"line 20: expected a station line starting with a DOMES number \(such as 10002M006\), "
                            r"got 'END OF FILE'"),
    ("empty.ssc", r"no station solutions \(lines starting with a DOMES number"),
    ("header_only.ssc", r"no station solutions"),
    ("binary.ssc", r"not a text file \(contains NUL bytes\)"),
]
CORPUS_OK = ["ok_itrf_layout.ssc", "ok_gzip.ssc.gz", "ok_zero_sigmas_latin1.ssc"]


@pytest.mark.parametrize("name,match", CORPUS_ERRORS, ids=[c[0] for c in CORPUS_ERRORS])
def test_corpus_errors_name_the_file_and_the_line(name, match):
    path = CORPUS / name
    with pytest.raises(ValueError) as info:
        read_ssc(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and "\n" not in message
    assert re.search(match, message), message


def test_corpus_is_complete():
    assert {p.name for p in CORPUS.iterdir()} == {c[0] for c in CORPUS_ERRORS} | set(CORPUS_OK)


def test_the_itrf_layout():
    """Names with blanks, single solutions without SOLN, a site with three solutions and their
    validity intervals, leading-dot numbers; gzip gives the same."""
    sol = read_ssc(CORPUS / "ok_itrf_layout.ssc")
    assert len(sol) == 6 and sol.epoch == 2015.0 and sol.warnings == ()
    assert sol.names[1] == "Two Words Here" and sol.names[4] == "Far-Away (Obs.)"
    assert sol.sites[:2] == ("ABCD", "EFGH") and sol.domes[1] == "12346M002" and sol.techniques[0] == "GNSS"
    assert sol.solution_numbers == ("1", "1", "2", "3", "1", "1")
    assert sol.validity[0] == (None, None)
    assert sol.validity[2] == (dt.datetime(2005, 4, 30), dt.datetime(2012, 9, 6, 12))
    np.testing.assert_array_equal(sol.positions[5], [-5123456.9876, -512345.1234, 3512345.6789])
    np.testing.assert_array_equal(sol.velocities[0], [-0.01234, 0.01876, 0.01011])
    np.testing.assert_array_equal(sol.velocity_sigmas[0], [3e-5, 4e-5, 4e-5])
    assert sol.ids[2] == "EFGH 12346M002 2" and sol.lines[2] == 12
    gz = read_ssc(CORPUS / "ok_gzip.ssc.gz")
    np.testing.assert_array_equal(gz.positions, sol.positions)
    assert gz.validity == sol.validity
    states = sol.states()
    assert states.per_station and states.covariance.shape == (6, 6, 6)
    np.testing.assert_allclose(np.diagonal(states.covariance, axis1=1, axis2=2)[0],
                               np.r_[sol.position_sigmas[0], sol.velocity_sigmas[0]] ** 2)
    assert np.all(states.epochs == 2015.0)


def test_zero_sigmas_day_000_latin1_and_crlf():
    """ITRF2008's shape: sigmas printed as .0000 are the standard deviation of rounding to that
    digit (1e-4/√12), with a warning; a day 000 is the day before January 1."""
    with pytest.warns(SscWarning, match=r"3 sigma\(s\) printed as zero"):
        sol = read_ssc(CORPUS / "ok_zero_sigmas_latin1.ssc")
    assert sol.epoch == 2005.0 and sol.names[1] == "Zürich" and len(sol.warnings) == 1
    np.testing.assert_allclose(sol.velocity_sigmas[0], [1e-4, 1e-4 / np.sqrt(12), 1e-4])
    np.testing.assert_allclose(sol.velocity_sigmas[1], [1e-4 / np.sqrt(12)] * 2 + [1e-4])
    assert sol.validity[1] == (dt.datetime(1993, 12, 31), dt.datetime(2005, 4, 30))


# --- writing SSC text (for the tests) ---------------------------------------------------------------

def ssc_text(states, epoch, sites=None, validity=None, numbers=None, sigmas=None, domes=None):
    """The SSC text of StationStates at one epoch, sigmas from their covariance's diagonal."""
    n = len(states)
    sites = sites or [f"S{i:03d}" for i in range(n)]
    domes = domes or [f"{10000 + i:05d}M001" for i in range(n)]
    if sigmas is None:
        cov = states.covariance
        var = np.diagonal(cov, axis1=1, axis2=2) if cov.ndim == 3 else np.c_[
            np.diag(cov)[:3 * n].reshape(n, 3), np.diag(cov)[3 * n:].reshape(n, 3)]
        sigmas = np.sqrt(var)
    out = [f"     TEST STATION POSITIONS AT EPOCH {epoch:.1f} AND VELOCITIES", "", "-" * 80]

    def fmt(e):
        if e is None:
            return "00:000:00000"
        day = e.timetuple().tm_yday
        secs = e.hour * 3600 + e.minute * 60 + e.second
        return f"{e.year % 100:02d}:{day:03d}:{secs:05d}"

    for i in range(n):
        p, v, s = states.positions[i], states.velocities[i], sigmas[i]
        tail = ""
        if validity is not None:
            tail = f" {numbers[i]:>2s} {fmt(validity[i][0])} {fmt(validity[i][1])}"
        out.append(f"{domes[i]} Site {i:<11d} GNSS {sites[i]} {p[0]:14.5f} {p[1]:13.5f} {p[2]:13.5f} "
                   f"{s[0]:.7f} {s[1]:.7f} {s[2]:.7f}{tail}")
        out.append(f"{domes[i]}                       {v[0]:13.6f} {v[1]:13.6f} {v[2]:13.6f} "
                   f"{s[3]:.8f} {s[4]:.8f} {s[5]:.8f}")
    return "\n".join(out) + "\n"


def test_two_ssc_files_give_the_14_parameters():
    """Two SSC files of one network ten years apart, B a known 14-parameter transformation of A,
    diagonal covariances: read, paired (by id and DOMES), fitted in O(N) — every parameter within
    4.5 of its standard errors, and 2J in the χ² range."""
    from scipy import stats

    from sim3fit.geodesy.epochs import StationStates
    from test_helmert_rates import TRUTH, _model, _TO_SI, network

    rng = np.random.default_rng(41)
    n = 40
    X, V = network(rng, n)
    sig = np.c_[rng.uniform(1e-3, 3e-3, (n, 3)), rng.uniform(1e-4, 4e-4, (n, 3))]

    def diag(s):
        C = np.zeros((n, 6, 6))
        C[:, np.arange(6), np.arange(6)] = s ** 2
        return C

    true_a = StationStates(X, V, 2005.0, diag(sig))
    at0 = true_a.at(TRUTH.t_epoch)
    XB, VB = _model(TRUTH.values * _TO_SI, at0.positions, at0.velocities, "position_vector", False)
    true_b = StationStates(XB, VB, TRUTH.t_epoch, diag(sig)).at(2015.0)

    def noisy(s):
        z = rng.standard_normal((n, 6)) * sig
        return StationStates(s.positions + z[:, :3], s.velocities + z[:, 3:], s.epochs, diag(sig))

    a = parse_ssc(ssc_text(noisy(true_a), 2005.0, sigmas=sig), "a.ssc")
    b = parse_ssc(ssc_text(noisy(true_b), 2015.0, sigmas=sig), "b.ssc")
    sa, sb, ids, unmatched = pair_stations(a, b)
    assert len(ids) == n and unmatched == []
    est = fit_helmert_rates(sa, sb, convention="position_vector", t_epoch=2010.0)
    z = (est.parameters.values - TRUTH.values) / np.sqrt(np.diag(est.covariance))
    assert est.converged and np.all(np.abs(z) < 4.5), z
    assert stats.chi2.sf(2 * est.cost, est.dof) > 1e-3


def test_pairing_two_ssc_files_by_validity():
    """A site with three solutions in one file and two in the other: the solutions whose
    intervals overlap only each other pair; the one spanning two is unmatched."""
    from sim3fit.geodesy.epochs import StationStates

    d = dt.datetime
    states = StationStates(np.full((3, 3), 4e6) + np.arange(9).reshape(3, 3), np.zeros((3, 3)), 2010.0,
                           np.tile(np.eye(6) * 1e-6, (3, 1, 1)))
    one = ["12346M002"] * 3
    a = parse_ssc(ssc_text(states, 2010.0, sites=["EFGH"] * 3, numbers=["1", "2", "3"], domes=one,
                           validity=[(None, d(2005, 4, 30)), (d(2005, 4, 30), d(2012, 9, 6)), (d(2012, 9, 6), None)]),
                  "a.ssc")
    b = parse_ssc(ssc_text(states.subset([0, 1]), 2010.0, sites=["EFGH"] * 2, numbers=["4", "5"], domes=one,
                           validity=[(None, d(2005, 4, 30)), (d(2005, 4, 30), None)]), "b.ssc")
    sa, sb, ids, unmatched = pair_stations(a, b, allow_unmatched=True)
    assert ids == ("EFGH 12346M002 1",) and len(sa) == len(sb) == 1
    np.testing.assert_array_equal(sb.positions[0], states.positions[0])
    assert unmatched[0] == ("EFGH 12346M002 2 (the one solution it overlaps in b.ssc, EFGH 12346M002 5, also overlaps "
                            "another one here; a.ssc, line 6)")
    assert len(unmatched) == 3  # a's 2 and 3, b's 5


# --- fuzzing --------------------------------------------------------------------------------------

FUZZ = settings(max_examples=150, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
GOOD = [(CORPUS / "ok_itrf_layout.ssc").read_text(),
        (CORPUS / "ok_zero_sigmas_latin1.ssc").read_bytes().decode("latin-1")]


@FUZZ
@given(mutations(GOOD, "0123456789 .-+:Mx"))
def test_fuzz_mutated_files(text):
    """A mutated SSC file reads to a consistent solution or a ValueError naming the file."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SscWarning)
            sol = parse_ssc(text, "fuzz.ssc")
    except ValueError as exc:
        assert str(exc).startswith("fuzz.ssc: ") and "\n" not in str(exc)
        return
    n = len(sol)
    assert sol.positions.shape == sol.velocities.shape == (n, 3)
    assert np.all(sol.position_sigmas > 0) and np.all(sol.velocity_sigmas > 0)
    assert len(sol.validity) == len(sol.ids) == n and len(set(sol.ids)) == n
    states = sol.states().at(from_decimal_year(2020.0))
    assert np.all(np.isfinite(states.positions))
