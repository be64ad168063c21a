"""The SINEX reader (sim3fit.geodesy.sinex): files written by hand and by write_sinex, with L and U
triangles, COVA, CORR with standard deviations and INFO, other parameter types in the matrix, the
variance factor; pairing two solutions by site; the malformed-file corpus (tests/corpus/sinex/)
and hypothesis fuzzing (any bytes: a result or a ValueError).
"""

from __future__ import annotations

import datetime as dt
import gzip
import io
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import sim3fit
from sim3fit.geodesy.sinex import (SinexParameter, SinexWarning, match_sinex, parse_sinex, read_sinex, station_parameters,
                           write_sinex)

CORPUS = Path(__file__).parent / "corpus" / "sinex"

# --- files written by hand (the layout of SINEX 2.02, Appendix I, column by column) -------------

#            index type   site pt soln epoch        unit c estimate              std
#           |2-6 |8-13  |15-18|20-21|23-26|28-39    |41-44|46|48-68            |70-80
HAND_CORR = """\
%=SNX 2.02 TST 10:001:00000 TST 10:001:00000 10:001:00000 P 00006 2 S
* two stations, the correlation matrix with the standard deviations on its diagonal
+SOLUTION/ESTIMATE
*INDEX TYPE__ CODE PT SOLN _REF_EPOCH__ UNIT S __ESTIMATED VALUE____ _STD_DEV__
     1 STAX   AAAA  A    1 10:001:43200 m    2  4.00000000000000E+06 1.00000E-03
     2 STAY   AAAA  A    1 10:001:43200 m    2  1.00000000000000E+06 2.00000E-03
     3 STAZ   AAAA  A    1 10:001:43200 m    2  4.50000000000000E+06 3.00000E-03
     4 STAX   BBBB  A    1 10:001:43200 m    2  4.00100000000000E+06 1.00000E-03
     5 STAY   BBBB  A    1 10:001:43200 m    2  1.00200000000000E+06 1.00000E-03
     6 STAZ   BBBB  A    1 10:001:43200 m    2 -4.49900000000000E+06 2.00000E-03
-SOLUTION/ESTIMATE
+SOLUTION/MATRIX_ESTIMATE L CORR
*PARA1 PARA2 ____PARA2+0__________ ____PARA2+1__________ ____PARA2+2__________
     1     1  1.00000000000000E-03
     2     1  5.00000000000000E-01  2.00000000000000E-03
     3     3  3.00000000000000E-03
     4     1  2.50000000000000E-01
     4     4  1.00000000000000E-03
     5     5  1.00000000000000E-03
     6     3 -5.00000000000000E-01
     6     6  2.00000000000000E-03
-SOLUTION/MATRIX_ESTIMATE L CORR
%ENDSNX
"""


def test_hand_written_corr_matrix():
    """Missing entries are zero; CORR: cov_ij = ρ_ij σ_i σ_j, σ_i on the diagonal."""
    sol = parse_sinex(HAND_CORR, "hand.snx")
    assert sol.sites == ("AAAA", "BBBB") and sol.point_codes == ("A", "A") and sol.solution_numbers == ("1", "1")
    assert sol.ids == ("AAAA A 1", "BBBB A 1") and len(sol) == 2 and sol.lines == (5, 8)
    assert sol.epochs == (dt.datetime(2010, 1, 1, 12), dt.datetime(2010, 1, 1, 12))
    np.testing.assert_array_equal(sol.points, [[4e6, 1e6, 4.5e6], [4.001e6, 1.002e6, -4.499e6]])
    expected = np.zeros((6, 6))
    sd = np.array([1e-3, 2e-3, 3e-3, 1e-3, 1e-3, 2e-3])
    expected[np.diag_indices(6)] = sd ** 2
    for (i, j), rho in {(1, 0): 0.5, (3, 0): 0.25, (5, 2): -0.5}.items():
        expected[i, j] = expected[j, i] = rho * sd[i] * sd[j]
    np.testing.assert_allclose(sol.covariance, expected, rtol=1e-14, atol=0)
    assert sol.covariance[2, 5] == pytest.approx(-3e-6, rel=1e-14)
    np.testing.assert_array_equal(sol.std_devs, sd.reshape(2, 3))
    assert sol.matrix_kind == "CORR" and sol.triangle == "L" and sol.variance_factor is None
    assert sol.warnings == () and sol.other_parameters == ()
    np.testing.assert_array_equal(sol.point_covariances[1], expected[3:, 3:])
    with pytest.raises(ValueError, match="read-only"):
        sol.covariance[0, 0] = 0.0


HAND_INFO = """\
%=SNX 2.02 TST 10:001:00000 TST 10:001:00000 10:001:00000 P 00004 2 S
+SOLUTION/STATISTICS
*_STATISTICAL PARAMETER________ __VALUE(S)____________
 NUMBER OF OBSERVATIONS                           1000
 VARIANCE FACTOR                 2.000000000000000E+00
-SOLUTION/STATISTICS
+SOLUTION/ESTIMATE
     1 STAX   AAAA  A    1 10:001:00000 m    2  4.00000000000000E+06 8.16497E-01
     2 STAY   AAAA  A    1 10:001:00000 m    2  1.00000000000000E+06 7.07107E-01
     3 STAZ   AAAA  A    1 10:001:00000 m    2  4.50000000000000E+06 7.07107E-01
     4 VELX   AAAA  A    1 10:001:00000 m/y  2  1.00000000000000E-02 1.63299E+00
-SOLUTION/ESTIMATE
+SOLUTION/MATRIX_ESTIMATE U INFO
     1     1  4.00000000000000E+00  0.00000000000000E+00  0.00000000000000E+00
     1     4  1.00000000000000E+00
     2     2  4.00000000000000E+00
     3     3  4.00000000000000E+00
     4     4  1.00000000000000E+00
-SOLUTION/MATRIX_ESTIMATE U INFO
%ENDSNX
"""


def test_hand_written_info_matrix_is_inverted_over_all_parameters():
    """N couples STAX with VELX: the covariance of STAX is s0·(N⁻¹)₁₁ = 2·(1/3), not
    s0/N₁₁ = 2/4 (the inverse of the stations' block of N); STAY, STAZ are 2/4."""
    sol = parse_sinex(HAND_INFO, "info.snx")
    np.testing.assert_allclose(sol.covariance, np.diag([2 / 3, 0.5, 0.5]), rtol=1e-14, atol=1e-16)
    assert sol.variance_factor == 2.0 and sol.matrix_kind == "INFO" and sol.triangle == "U"
    assert sol.other_parameters == (("VELX", 1),) and sol.warnings == ()
    assert sol.epochs == (dt.datetime(2010, 1, 1),)


# --- files written by write_sinex: every triangle and kind, other parameters among the stations ---

def network(seed=0, n=6, extra=True):
    """Stations near Istanbul (ECEF), velocities of two of them and an EOP among them in the
    parameter list, a full covariance K over all parameters [m², m²/y², ...]."""
    rng = np.random.default_rng(seed)
    points = np.array([4208830.7, 2334850.0, 4171267.1]) + rng.normal(size=(n, 3)) * 3e4
    params = station_parameters([f"S{i:03d}" for i in range(n)], points,
                                epochs=[dt.datetime(1998, 7, 1)] * n)
    if extra:
        params.insert(3, SinexParameter("VELX", "S000", 0.012, unit="m/y"))
        params.insert(7, SinexParameter("VELZ", "S001", -0.004, unit="m/y"))
        params.append(SinexParameter("XPO", "----", 0.1, point="--", solution="----", unit="mas"))
    p = len(params)
    G = rng.standard_normal((p, 5))
    K = (np.diag(rng.uniform(1, 4, p)) + G @ G.T / 5) * 1e-6
    stations = [i for i, q in enumerate(params) if q.type.startswith("STA")]
    return params, K, points, stations


@pytest.mark.parametrize("kind", ["COVA", "CORR", "INFO"])
@pytest.mark.parametrize("triangle", ["L", "U"])
@pytest.mark.parametrize("variance_factor", [None, 1.7])
def test_written_solutions_read_back(kind, triangle, variance_factor):
    """The stations' submatrix of K comes back for every kind (INFO: s0·N⁻¹ of the N = s0·K⁻¹ the
    writer put there), to the 15 digits the file holds (INFO: inverted, 1e-12)."""
    params, K, points, stations = network()
    buf = io.StringIO()
    write_sinex(buf, params, K, kind=kind, triangle=triangle, variance_factor=variance_factor,
                omit_zeros=kind != "INFO")
    sol = parse_sinex(buf.getvalue(), "w.snx")
    tol = 1e-12 if kind == "INFO" else 1e-14
    np.testing.assert_allclose(sol.covariance, K[np.ix_(stations, stations)], rtol=0, atol=tol * np.abs(K).max())
    np.testing.assert_allclose(sol.points, points, rtol=1e-15 * 10, atol=0)
    assert sol.matrix_kind == kind and sol.triangle == triangle and sol.variance_factor == variance_factor
    assert sol.other_parameters == (("VELX", 1), ("VELZ", 1), ("XPO", 1))
    assert sol.warnings == ()
    assert sol.epochs[0] == dt.datetime(1998, 7, 1)
    np.testing.assert_allclose(sol.std_devs.reshape(-1), np.sqrt(np.diag(K))[stations], rtol=1e-5)


def test_the_column_wise_matrix_parser_equals_the_line_by_line_one(monkeypatch):
    """Large blocks are parsed column-wise by numpy; the line-by-line parser (which reports
    errors) gives the same entries, for every kind and triangle, zeros omitted or not."""
    import sim3fit.geodesy.sinex as sx

    params, K, _, _ = network()
    texts = []
    for kind in ("COVA", "CORR", "INFO"):
        for triangle in "LU":
            buf = io.StringIO()
            write_sinex(buf, params, K, kind=kind, triangle=triangle, omit_zeros=triangle == "U")
            texts.append(buf.getvalue())
    original, used = sx._matrix_entries_fast, []
    monkeypatch.setattr(sx, "_matrix_entries_fast", lambda *a: used.append(original(*a)) or used[-1])
    fast = [parse_sinex(t).covariance for t in texts]
    assert len(used) == len(texts) and all(u is not None for u in used)  # the fast path read them all
    calls = []
    monkeypatch.setattr(sx, "_matrix_entries_fast", lambda *a: calls.append(1))
    slow = [parse_sinex(t).covariance for t in texts]
    assert len(calls) == len(texts)
    for a, b in zip(fast, slow):
        np.testing.assert_array_equal(a, b)


def test_variance_factor_does_not_rescale_a_covariance_matrix():
    params, K, _, stations = network(extra=False)
    a, b = io.StringIO(), io.StringIO()
    write_sinex(a, params, K, kind="COVA")
    write_sinex(b, params, K, kind="COVA", variance_factor=4.0)
    np.testing.assert_array_equal(parse_sinex(a.getvalue()).covariance, parse_sinex(b.getvalue()).covariance)


def test_standard_deviations_that_disagree_with_the_matrix_are_reported():
    """As in ITRF2005's files: STD_DEV scaled by sqrt(s0), the matrix not. The matrix is used as
    written, with a SinexWarning that names the variance factor."""
    params, K, _, stations = network(extra=False)
    buf = io.StringIO()
    write_sinex(buf, params, K, kind="COVA", variance_factor=0.477)
    text = buf.getvalue()
    lines = text.split("\n")
    for i, line in enumerate(lines):
        if line[7:10] == "STA":
            lines[i] = line[:69] + f"{float(line[69:]) * np.sqrt(0.477):11.5E}"
    with pytest.warns(SinexWarning, match=r"STD_DEV column .* 0\.69\d+ to 0\.69\d+ times .* square root of the "
                                          r"VARIANCE FACTOR 0\.477, so the matrix seems not to be scaled by it"):
        sol = parse_sinex("\n".join(lines), "itrf.snx")
    assert len(sol.warnings) == 1 and sol.warnings[0].startswith("itrf.snx: the STD_DEV column")
    np.testing.assert_allclose(sol.covariance, K, atol=1e-14 * np.abs(K).max(), rtol=0)


def test_file_without_matrix():
    params, K, _, _ = network(extra=False)
    buf = io.StringIO()
    write_sinex(buf, params, K)
    text = re.sub(r"\+SOLUTION/MATRIX_ESTIMATE.*-SOLUTION/MATRIX_ESTIMATE L COVA\n", "", buf.getvalue(), flags=re.S)
    with pytest.raises(ValueError, match=r"x\.snx: no \+SOLUTION/MATRIX_ESTIMATE block, .* allow_no_matrix=True"):
        parse_sinex(text, "x.snx")
    with pytest.warns(SinexWarning, match="the covariance is diagonal, from the STD_DEV column"):
        sol = parse_sinex(text, "x.snx", allow_no_matrix=True)
    np.testing.assert_allclose(np.diag(sol.covariance), np.diag(K), rtol=1e-5)
    assert sol.matrix_kind is None and not np.any(sol.covariance - np.diag(np.diag(sol.covariance)))


def test_read_sinex_from_files(tmp_path):
    params, K, points, _ = network(extra=False)
    path = tmp_path / "a.snx"
    write_sinex(path, params, K, kind="CORR", triangle="U")
    gz = tmp_path / "a.snx.gz"
    gz.write_bytes(gzip.compress(path.read_bytes()))
    a, b = read_sinex(path), read_sinex(gz)
    np.testing.assert_array_equal(a.covariance, b.covariance)
    assert a.source == str(path) and b.source == str(gz)
    with pytest.raises(ValueError, match=r"nope\.snx: no such file"):
        read_sinex(tmp_path / "nope.snx")
    with pytest.raises(ValueError, match="is a directory, not a SINEX file"):
        read_sinex(tmp_path)


# --- pairing two solutions -------------------------------------------------------------------------

def two_solutions():
    """a: ISTA, TUBI, KANT (one solution each) and MERS with solutions 1 and 2; b: KANT renumbered
    3, ISTA, MERS 2 only and a new NEWS."""
    rng = np.random.default_rng(5)

    def solution(keys):
        n = len(keys)
        params = station_parameters([k[0] for k in keys], 4e6 + rng.normal(size=(n, 3)) * 1e4,
                                    solution_numbers=[k[1] for k in keys])
        G = rng.standard_normal((3 * n, 3 * n))
        buf = io.StringIO()
        write_sinex(buf, params, (G @ G.T + np.eye(3 * n)) * 1e-6)
        return parse_sinex(buf.getvalue(), "a.snx" if keys[0][0] == "ISTA" else "b.snx")

    a = solution([("ISTA", "1"), ("TUBI", "1"), ("KANT", "1"), ("MERS", "1"), ("MERS", "2")])
    b = solution([("KANT", "3"), ("ISTA", "1"), ("MERS", "2"), ("NEWS", "1")])
    return a, b


def test_match_by_site_and_by_solution_number_where_a_site_has_several():
    a, b = two_solutions()
    with pytest.raises(ValueError, match=r"^3 unmatched station\(s\): TUBI A 1 \(only in a\.snx, line 8\), MERS A 1 "
                                         r"\(no solution with its number in b\.snx; a\.snx, line 14\), NEWS A 1 "
                                         r"\(only in b\.snx, line 14\); pass allow_unmatched=True"):
        match_sinex(a, b)
    pa, ca, pb, cb, ids, unmatched = match_sinex(a, b, allow_unmatched=True)
    assert ids == ("ISTA A", "KANT A", "MERS A 2") and len(unmatched) == 3
    rows_a, rows_b = [0, 2, 4], [1, 0, 2]
    np.testing.assert_array_equal(pa, a.points[rows_a])
    np.testing.assert_array_equal(pb, b.points[rows_b])
    ka = np.concatenate([np.arange(3 * r, 3 * r + 3) for r in rows_a])
    kb = np.concatenate([np.arange(3 * r, 3 * r + 3) for r in rows_b])
    np.testing.assert_array_equal(ca, a.covariance[np.ix_(ka, ka)])  # correlations among them kept
    np.testing.assert_array_equal(cb, b.covariance[np.ix_(kb, kb)])
    assert ca.shape == (9, 9) and ca[0, 8] != 0


def test_matched_solutions_fit_with_the_full_covariance():
    """End to end: a network moved by a small Helmert transformation, written as two SINEX
    files, read, paired, fitted with the correlated covariances (exact truth recovered from exact
    data)."""
    params, K, points, stations = network(n=8, extra=False)
    T = sim3fit.Similarity.from_rotvec([1e-7, -2e-7, 5e-8], [0.05, -0.02, 0.01], 1 + 3e-9)
    moved = station_parameters([q.site for q in params[::3]], T.apply(points))
    a, b = io.StringIO(), io.StringIO()
    write_sinex(a, params, K, kind="COVA")
    write_sinex(b, moved, K * 2, kind="INFO", triangle="U", variance_factor=0.8)
    src, src_cov, dst, dst_cov, ids, _ = match_sinex(parse_sinex(a.getvalue()), parse_sinex(b.getvalue()))
    fit = sim3fit.fit_similarity(src, dst, src_cov, dst_cov)
    assert fit.converged
    assert np.abs(fit.transform.apply(src) - dst).max() < 1e-7  # the files' 15 digits: 5e-9 of 4e6 m
    assert abs(fit.s - T.s) < 1e-13 and np.abs(fit.t - T.t).max() < 1e-6


@pytest.mark.parametrize("old,new,match", [
    ("     1     1  1.00000000000000E-03", "     1     1  1.0000000000000E+200", r"entries of size inf m²"),
    (" 4.00000000000000E+06 1.00000E-03", " 4.0000000000000E+306 1.00000E-03", r"line 5: station AAAA A 1 has a "
                                                                              r"coordinate of 4e\+306 m"),
])
def test_numbers_beyond_float64_are_refused(old, new, match):
    """Found by hand beyond the fuzzing (three-digit exponents need a shorter mantissa to fit)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy overflow warnings either
        with pytest.raises(ValueError, match=match):
            parse_sinex(HAND_CORR.replace(old, new), "big.snx")


def test_tiny_normal_matrix_entries_are_refused():
    text = HAND_INFO.replace("     2     2  4.00000000000000E+00", "     2     2  4.0000000000000E-310")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match=r"\(line 13\): the covariance of the stations has entries of size inf"):
            parse_sinex(text, "tiny.snx")


# --- the malformed-file corpus ---------------------------------------------------------------------

CORPUS_ERRORS = [
    ("missing_estimate.snx", r"no \+SOLUTION/ESTIMATE block: the file holds no estimates"),
    ("missing_matrix.snx", r"no \+SOLUTION/MATRIX_ESTIMATE block, so no covariance of the stations"),
    ("unterminated_block.snx", r"line 3: block \+SOLUTION/ESTIMATE is not closed before \+SOLUTION/MATRIX_ESTIMATE "
                               r"L COVA \(line 15\)"),
    ("truncated_in_block.snx", r"line 16: block \+SOLUTION/MATRIX_ESTIMATE L COVA is never closed \(the file ends"),
    ("wrong_end.snx", r"line 40: -SOLUTION/MATRIX_ESTIMATE U COVA does not end the block \+SOLUTION/MATRIX_ESTIMATE "
                      r"L COVA started on line 16"),
    ("no_footer.snx", r"no %ENDSNX line at the end: the file is truncated"),
    ("no_header.snx", r"line 1: not a SINEX file \(the first line must start with '%=SNX'"),
    ("text_after_end.snx", r"line 42: text after %ENDSNX \(line 41\)"),
    ("data_outside_block.snx", r"line 3: a data line outside any block"),
    ("empty.snx", r"empty file"),
    ("binary.snx", r"not a text file \(contains NUL bytes\)"),
    ("bad_gzip.snx.gz", r"not a valid gzip file"),
    ("compress_z.snx.Z", r"compressed with Unix compress \(\.Z\)"),
    ("bad_number_estimate.snx", r"line 5, columns 48-68 \(estimate\): '4\.20883072400000X\+06' is not a number"),
    ("bad_number_matrix.snx", r"line 19, columns 14-34 \(matrix value\): '4,49738090726478E-08' is not a number"),
    ("bad_index.snx", r"line 6, columns 2-6 \(parameter index\): 'x2' is not a parameter index"),
    ("bad_epoch.snx", r"line 5, columns 28-39 \(epoch\): '97:1x2:43200' is not an epoch YY:DDD:SSSSS \(or "
                      r"YYYY:DDD:SSSSS\)"),
    ("four_digit_year_not_shifted.snx", r"line 5: not in the column layout of SOLUTION/ESTIMATE \(column 49 should be "
                                        r"blank; .* epoch 28-41 \(YYYY:DDD:SSSSS\), unit 43-46"),
    ("free_text_wrong_end.snx", r"line 4: -SITE/ID does not end the block \+FILE/COMMENT started on line 2"),
    ("bad_epoch_day.snx", r"line 5, columns 28-39 \(epoch\): '97:366:43200' has no such day"),
    ("bad_unit.snx", r"line 5, columns 41-44 \(unit\): STAX is in 'mm'; expected m"),
    ("negative_std.snx", r"line 5, columns 70-80 \(standard deviation\): '-1\.0000E-03' must be >= 0"),
    ("misaligned.snx", r"line 5: not in the column layout of SOLUTION/ESTIMATE \(column 7 should be blank"),
    ("bad_variance_factor.snx", r"line 4, columns 33-54 \(VARIANCE FACTOR\): -1\.0 must be positive"),
    ("bad_matrix_title.snx", r"line 16: the matrix block must be titled SOLUTION/MATRIX_ESTIMATE L\|U "
                             r"COVA\|CORR\|INFO, got \+SOLUTION/MATRIX_ESTIMATE X COVA"),
    ("index_out_of_range.snx", r"line 19: row index 99 is not a parameter of SOLUTION/ESTIMATE \(10 parameters"),
    ("duplicate_index.snx", r"line 6: parameter index 1 repeated \(first on line 5\)"),
    ("duplicate_parameter.snx", r"line 6: a second STAX for station ISTA A 1 \(first on line 5\)"),
    ("duplicate_matrix_entry.snx", r"line 40: entry \(10, 10\) given twice \(first on line 39\)"),
    ("upper_entry_in_l.snx", r"line 18: entry \(1, 2\) lies above the diagonal, but the block is L .* a U matrix\?"),
    ("lower_entry_in_u.snx", r"line 19: entry \(3, 1\) lies below the diagonal, but the block is U .* an L matrix\?"),
    ("two_matrices.snx", r"line 41: a second \+SOLUTION/MATRIX_ESTIMATE block \(first on line 16\)"),
    ("missing_component.snx", r"line 5: station ISTA A 1 has STAX, STAY but no STAZ"),
    ("missing_diagonal.snx", r"line 6: parameter 2 \(STAY of station ISTA A 1\) has no diagonal entry"),
    ("not_psd.snx", r"\(line 16\): the covariance of the stations is not positive semi-definite \(its leading block "
                    r"through STAY of station ISTA A 1, line 5"),
    ("corr_out_of_range.snx", r"the correlation of parameters 1 and 2 is 1\.2, outside \[-1, 1\]"),
    ("info_not_positive_definite.snx", r"the normal matrix is not positive definite, so it has no inverse .* "
                                       r"parameter 2 \(line 9\)"),
    ("info_zero_diagonal.snx", r"line 11: the normal matrix \(INFO, line 19\) has diagonal -1 for parameter 4"),
    # velocities (VELX, VELY, VELZ in m/y) and SOLUTION/EPOCHS
    ("velocity_bad_unit.snx", r"line 20, columns 41-44 \(unit\): VELX is in 'mm/y'; expected m/y"),
    ("velocity_duplicate.snx", r"line 21: a second VELX for station ISTA A 1 \(first on line 20\)"),
    ("velocity_without_station.snx", r"line 26: velocity of station ANKR A 1, which has no STAX, STAY, STAZ"),
    ("velocity_missing_diagonal.snx", r"line 20: parameter 10 \(VELX of station ISTA A 1\) has no diagonal entry"),
    ("velocity_not_psd.snx", r"not positive semi-definite \(its leading block through VELY of station TUBI A 1, "
                             r"line 24,"),
    ("epochs_bad_fields.snx", r"line 5: a SOLUTION/EPOCHS row has 7 fields .* got 6"),
    ("epochs_bad_epoch.snx", r"line 5, columns 17-28 \(epoch\): '08:4x1:00000' is not an epoch"),
    ("epochs_end_before_start.snx", r"line 5: station ISTA A 1 ends \(07:181:00000\) before it starts"),
    ("epochs_duplicate.snx", r"line 6: station ISTA A 1 is listed twice in SOLUTION/EPOCHS \(first on line 5\)"),
]
CORPUS_OK = ["good_cova_l.snx", "good_cova_u.snx", "good_corr_u.snx", "good_info_l.snx", "ok_crlf.snx",
             "ok_gzip.snx.gz", "ok_fortran_d_exponent.snx", "ok_comments_blank_lines.snx", "ok_zeros_omitted.snx",
             # SINEX 2.10+ epochs (YYYY:DDD:SSSSS, later fields two columns right); free text in
             # FILE/COMMENT without the leading blank, as Bernese writes it, and in other unread blocks
             "ok_four_digit_year.snx", "ok_free_text_comment.snx"]
# with velocities and SOLUTION/EPOCHS (tests/test_sinex_velocities.py compares them)
CORPUS_VELOCITIES = ["ok_velocities.snx", "ok_velocities_info.snx", "ok_velocities_four_digit_year.snx"]


@pytest.mark.parametrize("name,match", CORPUS_ERRORS, ids=[c[0] for c in CORPUS_ERRORS])
def test_corpus_errors_name_the_file_and_the_line(name, match):
    path = CORPUS / name
    with pytest.raises(ValueError) as info:
        read_sinex(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and "\n" not in message
    assert re.search(match, message), message


def test_corpus_is_complete():
    named = {c[0] for c in CORPUS_ERRORS} | set(CORPUS_OK) | set(CORPUS_VELOCITIES)
    assert {p.name for p in CORPUS.iterdir() if p.name != "README.md"} == named


def test_corpus_valid_files_agree():
    """The valid variants hold the same stations: layouts (L, U, CORR, INFO with a variance
    factor, CRLF, gzip, Fortran's D exponent, comments and blank lines) do not change the result
    beyond the files' 15 digits (INFO: inverted)."""
    ref = read_sinex(CORPUS / "good_cova_l.snx")
    for name in CORPUS_OK:
        sol = read_sinex(CORPUS / name)
        assert sol.ids == ref.ids and sol.warnings == () and sol.epochs == ref.epochs
        np.testing.assert_allclose(sol.points, ref.points, rtol=0, atol=1e-8)
        if name == "ok_zeros_omitted.snx":
            assert sol.covariance[6:, :3].max() == 0.0
            continue
        np.testing.assert_allclose(sol.covariance, ref.covariance, rtol=0, atol=1e-12 * np.abs(ref.covariance).max())


# --- fuzzing -------------------------------------------------------------------------------------

FUZZ = settings(max_examples=150, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
GOOD = (CORPUS / "good_cova_l.snx").read_text()
GOOD_INFO = (CORPUS / "good_info_l.snx").read_text()
GOOD_YYYY = (CORPUS / "ok_four_digit_year.snx").read_text()
GOOD_FREE_TEXT = (CORPUS / "ok_free_text_comment.snx").read_text()


def check_result_or_value_error(data):
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SinexWarning)
            sol = parse_sinex(data, "fuzz.snx")
    except ValueError as exc:
        assert str(exc).startswith("fuzz.snx: ") and "\n" not in str(exc)
        return
    n = len(sol)
    assert sol.points.shape == (n, 3) and np.all(np.isfinite(sol.points))
    assert sol.covariance.shape == (3 * n, 3 * n) and np.all(np.isfinite(sol.covariance))
    assert np.array_equal(sol.covariance, sol.covariance.T)
    assert len(sol.sites) == len(sol.epochs) == len(sol.lines) == n


@FUZZ
@given(st.binary(max_size=400))
def test_fuzz_any_bytes(data):
    check_result_or_value_error(data)


@FUZZ
@given(st.binary(max_size=200))
def test_fuzz_bytes_after_a_header(data):
    check_result_or_value_error(b"%=SNX 2.02\n" + data)


def mutations(texts, characters):
    """A strategy: one of ``texts`` with a few line-level and character-level changes."""

    @st.composite
    def mutated(draw):
        lines = draw(st.sampled_from(texts)).split("\n")
        for _ in range(draw(st.integers(1, 4))):
            op = draw(st.sampled_from(["delete", "duplicate", "swap", "char", "truncate", "blank"]))
            i = draw(st.integers(0, len(lines) - 1))
            if op == "delete" and len(lines) > 1:
                del lines[i]
            elif op == "duplicate":
                lines.insert(i, lines[i])
            elif op == "swap":
                j = draw(st.integers(0, len(lines) - 1))
                lines[i], lines[j] = lines[j], lines[i]
            elif op == "char" and lines[i]:
                k = draw(st.integers(0, len(lines[i]) - 1))
                c = draw(st.sampled_from(list(characters) + ["", "  "]))
                lines[i] = lines[i][:k] + c + lines[i][k + 1:]
            elif op == "truncate":
                lines[i] = lines[i][:draw(st.integers(0, 80))]
            elif op == "blank":
                lines[i] = ""
        return "\n".join(lines)

    return mutated()


@FUZZ
@given(mutations([GOOD, GOOD_INFO, GOOD_YYYY, GOOD_FREE_TEXT], "0123456789 .-+EDx*%\t\x00é"))
def test_fuzz_mutated_files(text):
    check_result_or_value_error(text)
    check_result_or_value_error(text.encode("utf-8"))


# --- bad arguments (not files): a ValueError naming the argument, never another exception ---------

def _one_station(site="AAAA"):
    return station_parameters([site], [[4e6, 1e6, 4.5e6]])


@pytest.mark.parametrize("call,match", [
    (lambda: parse_sinex(None), r"^data must be bytes or str \(the contents of a SINEX file\), got NoneType$"),
    (lambda: read_sinex(None), r"^path must be a str or os.PathLike, got NoneType$"),
    (lambda: sim3fit.sinex.diagonal_blocks(None), r"^covariance is required, got None$"),
    (lambda: sim3fit.sinex.diagonal_blocks(np.ones(6)), r"^covariance must have shape \(3N, 3N\), got \(6,\)$"),
    (lambda: station_parameters(None, [[1.0, 2.0, 3.0]]), r"^sites must be a sequence of 1 site code\(s\), got NoneType$"),
    (lambda: station_parameters(["A", "B"], [[1.0, 2.0, 3.0]]), r"^sites must be a sequence of 1 site code\(s\), got 2$"),
    (lambda: station_parameters(["A"], None), r"^points is required, got None$"),
    (lambda: match_sinex(None, None), r"^a must be a SinexSolution \(from read_sinex or parse_sinex\), got NoneType$"),
    (lambda: write_sinex(io.StringIO(), _one_station("ABCDEFG"), np.eye(3)),
     r"^parameters\[0\]: site 'ABCDEFG' does not fit the SINEX field of 4 characters \(columns 15-18\)$"),
    (lambda: write_sinex(io.StringIO(), _one_station(""), np.eye(3)),
     r"^parameters\[0\]: site '' is empty \(columns 15-18\)$"),
    (lambda: write_sinex(io.StringIO(), _one_station(), np.diag([1.0, np.nan, 1.0])),
     r"^covariance contains NaN or Inf \(first at row 1, column 1\)$"),
    (lambda: write_sinex(io.StringIO(), _one_station(), np.diag([1.0, -1.0, 1.0])),
     r"^covariance is not positive semi-definite \(its leading block through parameter 2, STAY of station "
     r"AAAA, has a negative eigenvalue\)$"),
    (lambda: write_sinex(io.StringIO(), _one_station(), np.diag([1.0, 1e-300, 1.0]) * 1e-160),
     r"^covariance has entries of size 1e-160, outside \[1e-150, 1e\+150\]"),
    (lambda: write_sinex(io.StringIO(), _one_station(), np.diag([1.0, 0.0, 1.0]), kind="INFO"),
     r"^covariance is not positive definite, so kind='INFO' cannot write its inverse \(the first failing "
     r"pivot is at parameter 2, STAY of station AAAA\)$"),
])
def test_bad_arguments_are_value_errors_naming_them(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_what_the_writer_accepts_the_reader_reads():
    """Zero and rank-deficient (PSD) covariances are written as COVA and read back."""
    for K in (np.zeros((3, 3)), np.diag([1e-6, 0.0, 1e-6])):
        buf = io.StringIO()
        write_sinex(buf, _one_station("AB"), K)
        np.testing.assert_array_equal(parse_sinex(buf.getvalue()).covariance, K)
