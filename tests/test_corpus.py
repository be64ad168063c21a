"""A corpus of malformed (and a few unusual but valid) point files through the command line.

Every case runs through sim3fit.cli.main (stdout/stderr captured); a selection also through a
real `python -m sim3fit.cli` subprocess. Asserted: the documented exit code (0 success, 1 no
convergence or degenerate geometry, 2 bad input), exactly one line on stderr for a failure (none
for a clean success, one per warning), the message, and never a traceback.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest


CORPUS = Path(__file__).parent / "corpus"
GOOD_SRC, GOOD_DST = "good_src.csv", "good_dst.csv"
OK, FAILED, BAD = 0, 1, 2

ERROR = r"^sim3fit: error: "
DEGENERATE = r"^sim3fit: degenerate geometry: "

# (SRC, DST, extra arguments, exit code, regular expression of stderr; None: stderr empty)
EXPECTED = [
    # --- valid variants: must work ------------------------------------------------------------
    (GOOD_SRC, GOOD_DST, [], OK, None),
    ("good_src_ids.csv", "good_dst_ids.csv", [], OK, None),  # matched by id, rows in another order
    ("ok_crlf.csv", GOOD_DST, [], OK, None),  # Windows line endings
    ("ok_cr_only.csv", GOOD_DST, [], OK, None),  # old Mac line endings
    ("ok_bom.csv", GOOD_DST, [], OK, None),  # UTF-8 byte-order mark
    ("ok_quoted.csv", GOOD_DST, [], OK, None),  # every field quoted
    ("ok_comments_blank_lines.csv", GOOD_DST, [], OK, None),
    ("ok_uppercase_spaces.csv", GOOD_DST, [], OK, None),  # " X , Y , Z ", padded numbers
    ("ok_columns_reordered_cov.csv", "good_dst_cov.csv", [], OK, None),
    ("ok_semicolons.csv", GOOD_DST, [], OK, None),  # delimiters found from the header line
    ("ok_tab.csv", GOOD_DST, [], OK, None),
    ("ok_whitespace.csv", GOOD_DST, [], OK, None),  # runs of blanks, a tab among them, leading blanks
    ("ok_trailing_comma.csv", GOOD_DST, [], OK, None),  # a delimiter at the end of every line
    ("ok_trailing_semicolon.csv", GOOD_DST, [], OK, None),
    ("ok_trailing_comma_rows_only.csv", GOOD_DST, [], OK, None),  # ... or of some rows only
    ("ok_extra_columns.csv", GOOD_DST, [], OK, None),  # name, sigma, epoch ignored
    ("ok_unnamed_index_column.csv", GOOD_DST, [], OK, None),  # pandas' to_csv: an unnamed first column
    ("ok_repeated_ignored_columns.csv", GOOD_DST, [], OK, None),
    # covariances in one file only: the other file's points declared exact
    (GOOD_SRC, "good_dst_cov.csv", ["--exact", "src"], OK, None),
    ("good_dst_cov.csv", GOOD_SRC, ["--exact", "dst", "--residuals"], OK, None),
    ("dst_cov_zero.csv", GOOD_SRC, ["--exact", "dst"], BAD,  # both exact: nothing to weigh them by
     ERROR + r"src_cov/dst_cov: s²·R·V0\[r\]·Rᵀ \+ V0\[r'\] is singular for 6 point\(s\)"),
    (GOOD_SRC, GOOD_DST, ["--exact", "dst", "--residuals"], OK, None),  # identity for src, exact dst
    # the id column chosen by name; the other 'id' column (not unique) is then ignored
    ("ok_station_src.csv", "ok_station_dst.csv", ["--id-column", "station"], OK, None),
    ("ok_station_src.csv", "ok_station_dst.csv", ["--id-column", "STATION", "--residuals", "--json"], OK, None),
    ("ok_semicolons.csv", "ok_trailing_semicolon.csv", ["--delimiter", "semicolon"], OK, None),
    ("ok_semicolons.csv", "ok_station_dst.csv", ["--delimiter", ";"], OK, None),
    ("ok_whitespace.csv", GOOD_DST, ["--delimiter", "auto", "--residuals"], OK, None),
    ("good_src_ids.csv", "ids_unmatched_dst.csv", ["--allow-unmatched"], OK, None),
    ("good_src.csv", "good_dst.csv", ["--rigid", "--method", "isotropic"], OK, None),
    # a mirrored destination is fitted (best proper rotation) with one warning line
    (GOOD_SRC, "geometry_mirrored_dst.csv", [], OK, r"^sim3fit: warning: dst looks like a mirror image of src"),
    # --- headers --------------------------------------------------------------------------------
    # unknown columns are ignored, and named when a required one is missing (a typo shows)
    ("header_unknown_column.csv", GOOD_DST, [], BAD,
     ERROR + r"header_unknown_column\.csv: line 1: missing column\(s\) z; unknown column\(s\) 'w' are ignored "
     r"\(expected x, y, z, optional id and cxx, cxy, cxz, cyy, cyz, czz\)$"),
    ("header_unknown_and_extra_columns.csv", GOOD_DST, [], BAD,
     ERROR + r"header_unknown_and_extra_columns\.csv: line 1: missing column\(s\) z; unknown column\(s\) 'w', 'name' are ignored"),
    ("header_duplicate_with_extra.csv", GOOD_DST, [], BAD, ERROR + r"header_duplicate_with_extra\.csv: line 1: duplicate column\(s\) x$"),
    ("header_absent_trailing_comma.csv", GOOD_DST, [], BAD,
     ERROR + r"header_absent_trailing_comma\.csv: line 1: no header row \(expected column names x,y,z\)$"),
    ("header_missing_z.csv", GOOD_DST, [], BAD, ERROR + r"header_missing_z\.csv: line 1: missing column\(s\) z$"),
    ("header_duplicate.csv", GOOD_DST, [], BAD, ERROR + r"header_duplicate\.csv: line 1: duplicate column\(s\) x$"),
    ("header_absent.csv", GOOD_DST, [], BAD, ERROR + r"header_absent\.csv: line 1: no header row \(expected column names x,y,z\)$"),
    ("header_partial_covariance.csv", GOOD_DST, [], BAD,
     ERROR + r"header_partial_covariance\.csv: line 1: covariance columns must be all six or none; missing cxy, cxz, cyz$"),
    # --- numbers ----------------------------------------------------------------------------------
    ("text_in_number.csv", GOOD_DST, [], BAD, ERROR + r"text_in_number\.csv: line 4, column y: 'ten' is not a number$"),
    ("empty_field.csv", GOOD_DST, [], BAD, ERROR + r"empty_field\.csv: line 6, column y: '' is not a number$"),
    ("nan.csv", GOOD_DST, [], BAD, ERROR + r"nan\.csv: line 5, column z: 'nan' is not finite$"),
    ("inf.csv", GOOD_DST, [], BAD, ERROR + r"inf\.csv: line 3, column x: '-inf' is not finite$"),
    ("overflow.csv", GOOD_DST, [], BAD, ERROR + r"overflow\.csv: line 7, column z: '1e400' is not finite$"),
    ("decimal_comma.csv", GOOD_DST, [], BAD,
     ERROR + r"decimal_comma\.csv: line 7, column x: '3,5' is not a number \(decimal commas are not read; write 3\.5\)$"),
    ("semicolon_decimal_comma.csv", GOOD_DST, [], BAD,
     ERROR + r"semicolon_decimal_comma\.csv: line 7, column x: '3,5' is not a number \(decimal commas are not read; write 3\.5\)$"),
    # quoted fields spanning lines: positions are the file's lines, not the rows' count (was line 7)
    ("multiline_field_then_bad_number.csv", GOOD_DST, [], BAD,
     ERROR + r"multiline_field_then_bad_number\.csv: line 10, column z: 'two' is not a number$"),
    # --- rows --------------------------------------------------------------------------------------
    ("row_missing_field.csv", GOOD_DST, [], BAD, ERROR + r"row_missing_field\.csv: line 4: 2 fields, but the header has 3$"),
    ("row_extra_field.csv", GOOD_DST, [], BAD, ERROR + r"row_extra_field\.csv: line 6: 4 fields, but the header has 3$"),
    ("rows_ragged.csv", GOOD_DST, [], BAD, ERROR + r"rows_ragged\.csv: line 2: 1 fields?, but the header has 3$"),
    ("whitespace_row_missing_field.csv", GOOD_DST, [], BAD,
     ERROR + r"whitespace_row_missing_field\.csv: line 4: 2 fields, but the header has 3$"),
    ("unterminated_quote.csv", GOOD_DST, [], BAD,
     ERROR + r"unterminated_quote\.csv: line 7: a quoted field is not closed \(a \" without its closing \" takes in the rest of the file\)$"),
    ("too_few_points.csv", GOOD_DST, [], BAD, ERROR + r"too_few_points\.csv has 2 points and good_dst\.csv has 6"),
    (GOOD_SRC, "dst_five_rows.csv", [], BAD, ERROR + r"good_src\.csv has 6 points and dst_five_rows\.csv has 5; without an id column"),
    # --- empty or not text --------------------------------------------------------------------------
    ("empty.csv", GOOD_DST, [], BAD, ERROR + r"empty\.csv: empty file"),
    ("only_header.csv", GOOD_DST, [], BAD, ERROR + r"only_header\.csv: no data rows after the header$"),
    ("comments_only.csv", GOOD_DST, [], BAD, ERROR + r"comments_only\.csv: empty file"),
    ("whitespace_only.csv", GOOD_DST, [], BAD, ERROR + r"whitespace_only\.csv: empty file"),
    ("binary.bin", GOOD_DST, [], BAD, ERROR + r"binary\.bin: not a text file \(invalid UTF-8\)$"),
    ("nul_bytes.csv", GOOD_DST, [], BAD, ERROR + r"nul_bytes\.csv: not a text file \(contains NUL bytes\)$"),
    ("latin1.csv", GOOD_DST, [], BAD, ERROR + r"latin1\.csv: not a text file \(invalid UTF-8\)$"),
    ("utf16.csv", GOOD_DST, [], BAD, ERROR + r"utf16\.csv: not a text file \(invalid UTF-8\)$"),
    (".", GOOD_DST, [], BAD, ERROR + r"\.: is a directory, not a CSV file$"),
    ("no_such_file.csv", GOOD_DST, [], BAD, ERROR + r"no_such_file\.csv: no such file$"),
    (GOOD_SRC, "no_such_file.csv", [], BAD, ERROR + r"no_such_file\.csv: no such file$"),
    # --- ids ---------------------------------------------------------------------------------------
    ("ids_duplicate.csv", GOOD_DST, [], BAD, ERROR + r"ids_duplicate\.csv: line 5: duplicate id 'b' \(first on line 3\)$"),
    ("ids_empty.csv", GOOD_DST, [], BAD, ERROR + r"ids_empty\.csv: line 4, column id: empty id$"),
    ("good_src_ids.csv", "ids_unmatched_dst.csv", [], BAD,
     ERROR + r"2 unmatched id\(s\): f \(only in good_src_ids\.csv, line 7\), g \(only in ids_unmatched_dst\.csv, line 7\); "
     r"give --allow-unmatched to fit the common ones$"),
    ("good_src_ids.csv", GOOD_DST, [], BAD, ERROR + r"good_src_ids\.csv has an id column but good_dst\.csv does not"),
    (GOOD_SRC, "good_dst_ids.csv", [], BAD, ERROR + r"good_dst_ids\.csv has an id column but good_src\.csv does not"),
    # only 2 ids in common: too few points after matching (the message names the argument, not the files)
    ("good_src_ids.csv", "ids_too_few_common_dst.csv", ["--allow-unmatched"], BAD,
     ERROR + r"good_src_ids\.csv and ids_too_few_common_dst\.csv have 2 id\(s\) in common; at least 3 points are needed$"),
    ("too_few_points.csv", "too_few_points.csv", [], BAD, ERROR + r"too_few_points\.csv and too_few_points\.csv have 2 point\(s\); at least 3 are needed$"),
    # the fit's own range check, mapped to the file line of the point it refuses (dst row 3 = line 4)
    ("good_src_ids.csv", "coordinate_too_large_dst_ids.csv", [], BAD,
     ERROR + r"coordinate_too_large_dst_ids\.csv: line 4: dst has coordinates of magnitude 1e\+200 > 1e\+150, beyond"),
    ("ok_station_src.csv", "ok_station_dst.csv", [], BAD, ERROR + r"ok_station_src\.csv: line 3: duplicate id '1' \(first on line 2\)$"),
    ("good_src_ids.csv", "ok_station_dst.csv", ["--id-column", "station"], BAD,
     ERROR + r"good_src_ids\.csv: line 1: no id column 'station' \(the header has 'id', 'x', 'y', 'z'\)$"),
    # --- covariances -------------------------------------------------------------------------------
    ("cov_not_psd.csv", GOOD_DST, [], BAD,
     ERROR + r"cov_not_psd\.csv: line 5: covariance cxx\.\.czz is not positive semi-definite \(eigenvalues \[-1\.  1\.  3\.\]\)$"),
    ("cov_negative_variance.csv", GOOD_DST, [], BAD,
     ERROR + r"cov_negative_variance\.csv: line 7: covariance cxx\.\.czz is not positive semi-definite"),
    ("cov_text.csv", GOOD_DST, [], BAD, ERROR + r"cov_text\.csv: line 3, column cyy: 'big' is not a number$"),
    ("cov_zero_both.csv", "dst_cov_zero.csv", [], BAD, ERROR + r"src_cov/dst_cov: s²·R·V0\[r\]·Rᵀ \+ V0\[r'\] is singular for 6 point\(s\)"),
    # covariances in one file only: refused, unless the other's points are declared exact
    (GOOD_SRC, "dst_cov_zero.csv", [], BAD,
     ERROR + r"dst_cov_zero\.csv has covariance columns but good_src\.csv has none: add them to good_src\.csv, "
     r"or pass --exact src if its points are exact$"),
    ("cov_zero_both.csv", GOOD_DST, [], BAD,
     ERROR + r"cov_zero_both\.csv has covariance columns but good_dst\.csv has none: add them to good_dst\.csv, "
     r"or pass --exact dst if its points are exact$"),
    ("good_dst_cov.csv", GOOD_SRC, ["--exact", "src"], BAD,
     ERROR + r"--exact src: good_dst_cov\.csv has covariance columns; --exact is for a file without them, whose points are then taken as exact$"),
    (GOOD_SRC, GOOD_DST, ["--exact", "both"], BAD, r"^sim3fit fit: error: argument --exact: invalid choice: 'both' \(choose from 'src', 'dst'\)$"),
    # --- geometry: exit 1 ------------------------------------------------------------------------------
    ("geometry_collinear.csv", GOOD_DST, [], FAILED, DEGENERATE + r"src: the points lie on a line"),
    ("geometry_two_distinct_points.csv", GOOD_DST, [], FAILED, DEGENERATE + r"src: the points lie on a line"),
    ("geometry_coincident.csv", GOOD_DST, [], FAILED, DEGENERATE + r"src: all points coincide"),
    (GOOD_SRC, "geometry_collinear.csv", [], FAILED, DEGENERATE + r"dst: the points lie on a line"),
    # --- arguments ----------------------------------------------------------------------------------
    (GOOD_SRC, GOOD_DST, ["--max-iter", "0"], BAD, ERROR + r"--max-iter must be a positive integer, got 0$"),
    (GOOD_SRC, GOOD_DST, ["--max-iter", "ten"], BAD, r"^sim3fit fit: error: argument --max-iter: invalid int value: 'ten'$"),
    (GOOD_SRC, GOOD_DST, ["--method", "umeyama"], BAD, r"^sim3fit fit: error: argument --method: invalid choice: 'umeyama'"),
    (GOOD_SRC, GOOD_DST, ["--frobnicate"], BAD, r"^sim3fit: error: unrecognized arguments: --frobnicate$"),
    (GOOD_SRC, GOOD_DST, ["--delimiter", "pipe"], BAD, r"^sim3fit fit: error: argument --delimiter: invalid choice: 'pipe'"),
    (GOOD_SRC, GOOD_DST, ["--delimiter", "semicolon"], BAD,
     ERROR + r"good_src\.csv: line 2: missing column\(s\) x, y, z; unknown column\(s\) 'x,y,z' are ignored \(.*\); "
     r"the header was split at semicolons: is the delimiter a comma\?$"),
    (GOOD_SRC, GOOD_DST, ["--id-column", "x"], BAD,
     ERROR + r"--id-column must name a column other than x, y, z and cxx, cxy, cxz, cyy, cyz, czz, got 'x'$"),
    (GOOD_SRC, GOOD_DST, ["--id-column", " "], BAD, ERROR + r"--id-column must be a column name, got ' '$"),
]


def case_id(case):
    src, dst, extra, code, _ = case
    return f"{src}|{dst}{'|' + ' '.join(extra) if extra else ''}->{code}"


def check(code, out, err, expected_code, pattern):
    assert "Traceback" not in out and "Traceback" not in err, err
    assert code == expected_code, (code, err)
    lines = err.splitlines()
    if pattern is None:
        assert lines == [], err
    else:
        assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}: {err!r}"
        assert re.search(pattern, lines[0]), lines[0]
    if expected_code == OK:
        assert json.loads(out)["converged"] is True if out.startswith("{") else "converged   True" in out


@pytest.mark.parametrize("case", EXPECTED, ids=[case_id(c) for c in EXPECTED])
def test_corpus_through_main(cli, case, monkeypatch):
    src, dst, extra, expected_code, pattern = case
    monkeypatch.chdir(CORPUS)  # messages name the files as given
    code, out, err = cli(["fit", src, dst, *extra])
    check(code, out, err, expected_code, pattern)


@pytest.mark.parametrize("src", ["ok_crlf.csv", "ok_cr_only.csv", "ok_bom.csv", "ok_quoted.csv",
                                 "ok_comments_blank_lines.csv", "ok_uppercase_spaces.csv", "ok_semicolons.csv",
                                 "ok_tab.csv", "ok_whitespace.csv", "ok_trailing_comma.csv",
                                 "ok_trailing_semicolon.csv", "ok_trailing_comma_rows_only.csv",
                                 "ok_extra_columns.csv", "ok_unnamed_index_column.csv",
                                 "ok_repeated_ignored_columns.csv"])
def test_valid_variants_give_the_same_fit(cli, src, monkeypatch):
    # CRLF, BOM, quotes, comments, padding, other delimiters, extra columns: the same numbers as
    # the plain file, so the same fit
    monkeypatch.chdir(CORPUS)
    fits = []
    for name in (GOOD_SRC, src):
        code, out, err = cli(["fit", name, GOOD_DST, "--json"])
        assert code == OK, err
        fits.append(json.loads(out))
    assert fits[0]["R"] == fits[1]["R"] and fits[0]["t"] == fits[1]["t"] and fits[0]["s"] == fits[1]["s"]


def test_json_output_is_complete_and_errors_stay_on_stderr(cli, monkeypatch):
    monkeypatch.chdir(CORPUS)
    code, out, err = cli(["fit", "good_src_ids.csv", "ids_unmatched_dst.csv", "--allow-unmatched", "--json"])
    assert code == OK and err == ""
    d = json.loads(out)
    assert d["converged"] is True and d["n_points"] == 5 and len(d["unmatched_ids"]) == 2
    assert len(d["covariance"]) == 7 and d["parameter_names"][-1] == "s" and d["warnings"] == []
    code, out, err = cli(["fit", "nan.csv", GOOD_DST, "--json"])
    assert code == BAD and out == "" and len(err.splitlines()) == 1


def test_iteration_limit_is_reported_as_such(cli, monkeypatch):
    # Used to say "J is not finite at the initial estimate": _kernels.py rebound NONFINITE (LM
    # status 4) to the covariance defect code 1 (= MAX_ITER).
    monkeypatch.chdir(CORPUS)
    code, out, err = cli(["fit", GOOD_SRC, GOOD_DST, "--max-iter", "1"])
    assert code == FAILED and len(err.splitlines()) == 1
    assert re.search(r"^sim3fit: the fit did not converge: maximum number of iterations \(1\) reached", err), err


def test_no_command_prints_help_and_fails(cli):
    code, out, err = cli([])
    assert code == BAD and "usage:" in out and "Traceback" not in err


# --- real processes ----------------------------------------------------------------------------

SUBPROCESS_CASES = [c for c in EXPECTED if c[0] in
                    (GOOD_SRC, "ok_crlf.csv", "binary.bin", "text_in_number.csv", "geometry_collinear.csv", ".")
                    and c[1] == GOOD_DST and not c[2]]


@pytest.mark.parametrize("case", SUBPROCESS_CASES, ids=[case_id(c) for c in SUBPROCESS_CASES])
def test_corpus_through_a_subprocess(case):
    src, dst, extra, expected_code, pattern = case
    env = dict(os.environ, PYTHONWARNINGS="default")  # a stray warning would show as an extra line
    proc = subprocess.run([sys.executable, "-m", "sim3fit.cli", "fit", src, dst, *extra], cwd=CORPUS,
                          capture_output=True, text=True, timeout=300, env=env)
    check(proc.returncode, proc.stdout, proc.stderr, expected_code, pattern)


# --- the reader as a library: delimiter=, id_column=, what the PointSet records ------------------

from sim3fit.io import (PointSet, match_points, pair_rows, read_points_csv, read_similarity_json,  # noqa: E402
                        write_points_csv)

POINTS = [[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10], [10, 10, 10], [3, 7, 2]]


def write_text(tmp_path, name, text):
    p = tmp_path / name
    p.write_bytes(text.encode("utf-8"))
    return str(p)


@pytest.mark.parametrize("name,delimiter", [("ok_semicolons.csv", ";"), ("ok_tab.csv", "\t"),
                                            ("ok_whitespace.csv", " "), ("good_src.csv", ","),
                                            ("ok_trailing_semicolon.csv", ";")])
def test_the_delimiter_is_found_from_the_header(name, delimiter):
    ps = read_points_csv(CORPUS / name)
    assert ps.delimiter == delimiter and ps.columns == ("x", "y", "z") and ps.ignored_columns == ()
    assert ps.points.tolist() == POINTS


@pytest.mark.parametrize("given,name", [(",", "good_src.csv"), ("comma", "good_src.csv"), (";", "ok_semicolons.csv"),
                                        ("Semicolon", "ok_semicolons.csv"), ("tab", "ok_tab.csv"), ("\t", "ok_tab.csv"),
                                        ("whitespace", "ok_whitespace.csv"), (" ", "ok_whitespace.csv"),
                                        ("auto", "ok_tab.csv"), (None, "ok_whitespace.csv")])
def test_every_documented_delimiter_value_is_accepted(given, name):
    assert read_points_csv(CORPUS / name, delimiter=given).points.tolist() == POINTS


@pytest.mark.parametrize("bad", ["|", "", "spaces", 1, b","])
def test_an_unknown_delimiter_is_refused(bad):
    with pytest.raises(ValueError, match=r"^delimiter must be one of 'auto', 'comma', 'semicolon', 'tab', "
                                         r"'whitespace' \(or the character ',', ';', '\\t', ' '\), got "):
        read_points_csv(CORPUS / GOOD_SRC, delimiter=bad)


def test_a_wrong_delimiter_says_what_the_header_looks_like():
    with pytest.raises(ValueError, match=r"ok_semicolons\.csv: line 1: missing column\(s\) x, y, z; unknown column\(s\) "
                                         r"'x;y;z' are ignored \(.*\); the header was split at commas: is the "
                                         r"delimiter a semicolon\?$"):
        read_points_csv(CORPUS / "ok_semicolons.csv", delimiter="comma")
    with pytest.raises(ValueError, match=r"ok_whitespace\.csv: line 2: missing column\(s\) x, y, z; .*; the header was "
                                         r"split at commas: is the delimiter whitespace\?$"):
        read_points_csv(CORPUS / "ok_whitespace.csv", delimiter=",")
    with pytest.raises(ValueError, match=r"good_src\.csv: line 2: missing column\(s\) x, y, z; .*; the header was "
                                         r"split at runs of blanks: is the delimiter a comma\?$"):
        read_points_csv(CORPUS / GOOD_SRC, delimiter="whitespace")
    # no hint when the names hold no other delimiter
    with pytest.raises(ValueError, match=r"header_unknown_column\.csv: line 1: missing column\(s\) z; unknown column\(s\) "
                                         r"'w' are ignored \([^)]*\)$"):
        read_points_csv(CORPUS / "header_unknown_column.csv")


def test_extra_columns_are_recorded_and_kept_verbatim():
    ps = read_points_csv(CORPUS / "ok_extra_columns.csv")
    assert ps.ids is None and ps.id_column is None
    assert ps.columns == ("name", "x", "y", "z", "sigma", "epoch")
    assert ps.ignored_columns == ("name", "sigma", "epoch")
    assert ps.ignored_values[2] == ("east", "0.02", "2011.5")
    assert ps.lines == (2, 3, 4, 5, 6, 7)
    unnamed = read_points_csv(CORPUS / "ok_unnamed_index_column.csv")
    assert unnamed.ignored_columns == ("",) and unnamed.ignored_values[5] == ("5",)
    repeated = read_points_csv(CORPUS / "ok_repeated_ignored_columns.csv")
    assert repeated.ignored_columns == ("name", "name")  # the ',,' at the end of the lines are no columns


def test_the_id_column_can_be_chosen(tmp_path):
    text = "Station,id,x,y,z\nP1,9,0,0,0\nP2,8,10,0,0\nP3,7,0,10,0\n"
    p = write_text(tmp_path, "s.csv", text)
    assert read_points_csv(p).ids == ("9", "8", "7")  # default: the column named id
    ps = read_points_csv(p, id_column="station")  # case-insensitive
    assert ps.ids == ("P1", "P2", "P3") and ps.id_column == "Station" and ps.ignored_columns == ("id",)
    with pytest.raises(ValueError, match=r"s\.csv: line 1: no id column 'name' \(the header has 'Station', 'id', "
                                         r"'x', 'y', 'z'\)$"):
        read_points_csv(p, id_column="name")
    with pytest.raises(ValueError, match=r"^id_column must name a column other than x, y, z and cxx, cxy, cxz, "
                                         r"cyy, cyz, czz, got 'X'$"):
        read_points_csv(p, id_column="X")
    for bad in ("", "  ", 3):
        with pytest.raises(ValueError, match=r"^id_column must be a column name, got "):
            read_points_csv(p, id_column=bad)
    empty = write_text(tmp_path, "e.csv", "x,y,z,station\n0,0,0,A\n1,0,0,\n")
    with pytest.raises(ValueError, match=r"e\.csv: line 3, column station: empty id$"):
        read_points_csv(empty, id_column="station")
    dup = write_text(tmp_path, "d.csv", "x,y,z,station\n0,0,0,A\n1,0,0,B\n# note\n2,0,0,A\n")
    with pytest.raises(ValueError, match=r"d\.csv: line 5: duplicate id 'A' \(first on line 2\)$"):
        read_points_csv(dup, id_column="station")


def test_positions_are_file_lines_whatever_the_line_ends(tmp_path):
    # \r\n, \r and \n end lines; \x0b, \x0c, \x1c, \x85 and \u2028 do not (str.splitlines would
    # split there and shift every later line number)
    text = "x,y,z,name\r\n0,0,0,a\x0bb\r1,0,0,c\x0cd\n0,1,0,e\x85f\u2028g\n0,0,1,h\x1ci\n1,1,oops,j\n"
    p = write_text(tmp_path, "lines.csv", text)
    with pytest.raises(ValueError, match=r"lines\.csv: line 6, column z: 'oops' is not a number$"):
        read_points_csv(p)
    ps = read_points_csv(write_text(tmp_path, "ok.csv", text.replace("oops", "1")))
    assert ps.lines == (2, 3, 4, 5, 6) and ps.ignored_values[2] == ("e\x85f\u2028g",)


def test_a_quoted_field_keeps_its_line_break_and_the_lines_are_counted(tmp_path):
    text = (CORPUS / "multiline_field_then_bad_number.csv").read_text().replace("two", "2")
    ps = read_points_csv(write_text(tmp_path, "m.csv", text))
    assert ps.lines == (2, 4, 5, 8, 9, 10)
    assert ps.ignored_values[0] == ("first\nsecond line",) and ps.ignored_values[2] == ("also\nmulti\nline",)


def test_csv_module_errors_name_the_line(tmp_path):
    p = write_text(tmp_path, "big.csv", "x,y,z\n1,2,3\n4,5," + "6" * 200_000 + "\n")
    with pytest.raises(ValueError, match=r"big\.csv: line 3: malformed CSV \(field larger than field limit"):
        read_points_csv(p)


def test_covariance_defects_name_the_line_not_a_row_index(tmp_path):
    p = write_text(tmp_path, "c.csv", "x,y,z,cxx,cxy,cxz,cyy,cyz,czz\n0,0,0,1,0,0,1,0,1\n# a comment\n"
                                      "1,0,0,1e200,0,0,1e200,0,1e200\n")
    with pytest.raises(ValueError, match=r"c\.csv: line 4: covariance cxx\.\.czz has entries outside \[1e-150, "
                                         r"1e\+150\] in size"):
        read_points_csv(p)


def test_unmatched_ids_name_file_and_line():
    a = read_points_csv(CORPUS / "good_src_ids.csv")
    b = read_points_csv(CORPUS / "ids_unmatched_dst.csv")
    rows_a, rows_b, ids, unmatched = pair_rows(a, b, allow_unmatched=True)
    assert ids == ("a", "b", "c", "d", "e") and rows_a.tolist() == [0, 1, 2, 3, 4] and rows_b.tolist() == [0, 1, 2, 3, 4]
    assert unmatched == ["f (only in %s, line 7)" % a.source, "g (only in %s, line 7)" % b.source]
    assert match_points(a, b, allow_unmatched=True)[5] == unmatched
    # sets made in memory have no lines to name
    m = PointSet(np.zeros((3, 3)), None, ("p", "q", "r"), source="mem")
    n = PointSet(np.zeros((3, 3)), None, ("p", "q", "s"), source="mem2")
    with pytest.raises(ValueError, match=r"^2 unmatched id\(s\): r \(only in mem\), s \(only in mem2\); pass"):
        match_points(m, n)


@pytest.mark.parametrize("name", ["ok_extra_columns.csv", "ok_semicolons.csv", "ok_whitespace.csv", "ok_tab.csv",
                                  "ok_unnamed_index_column.csv", "multiline_field_then_bad_number.csv",
                                  "ok_columns_reordered_cov.csv", "good_src_ids.csv"])
def test_written_like_the_input_it_reads_back_the_same(name, tmp_path):
    source = CORPUS / name
    if name.startswith("multiline"):
        source = Path(write_text(tmp_path, "in.csv", source.read_text().replace("two", "2")))
    ps = read_points_csv(source)
    out = tmp_path / "out.csv"
    write_points_csv(out, ps.points * 2, None if ps.cov is None else ps.cov * 4, ps.ids, like=ps)
    back = read_points_csv(out)
    assert back.columns == ps.columns and back.delimiter == ps.delimiter and back.ids == ps.ids
    assert back.ignored_columns == ps.ignored_columns and back.ignored_values == ps.ignored_values
    np.testing.assert_array_equal(back.points, ps.points * 2)
    if ps.cov is not None:
        np.testing.assert_array_equal(back.cov, ps.cov * 4)


def test_written_with_blanks_empty_and_spaced_fields_are_quoted(tmp_path):
    p = write_text(tmp_path, "w.csv", 'name   x y z  note\n"station one" 0 0 0 ""\nb 1 0 0 "a ""q"""\n')
    ps = read_points_csv(p)
    assert ps.delimiter == " " and ps.ignored_values == (("station one", ""), ("b", 'a "q"'))
    out = tmp_path / "o.csv"
    write_points_csv(out, ps.points, like=ps)
    assert out.read_text().splitlines()[1] == '"station one" 0.0 0.0 0.0 ""'
    assert read_points_csv(out).ignored_values == ps.ignored_values


def test_write_points_csv_without_a_template(tmp_path):
    import io as _io

    buf = _io.StringIO()
    write_points_csv(buf, np.eye(3), np.stack([np.eye(3)] * 3), ["a", "b", "c"])
    assert buf.getvalue().splitlines()[:2] == ["id,x,y,z,cxx,cxy,cxz,cyy,cyz,czz",
                                               "a,1.0,0.0,0.0,1.0,0.0,0.0,1.0,0.0,1.0"]
    with pytest.raises(ValueError, match=r"^like has 6 points, but points has 3$"):
        write_points_csv(buf, np.eye(3), like=read_points_csv(CORPUS / GOOD_SRC))


def test_read_similarity_json(tmp_path):
    import sim3fit

    T = sim3fit.Similarity.from_rotvec([0.1, 0.2, 0.3], [1, 2, 3], 1.5)
    p = write_text(tmp_path, "t.json", json.dumps({"R": T.R.tolist(), "t": T.t.tolist(), "s": T.s, "other": 1}))
    assert read_similarity_json(p) == T


# --- `sim3fit apply TRANSFORM POINTS`: malformed transforms and point files -------------------------

TRANSFORM = "transform_good.json"  # written by `sim3fit fit good_src.csv good_dst.csv --json`
NOT_A_SIMILARITY = r" \(expected the output of 'sim3fit fit --json'\)$"

# (TRANSFORM, POINTS, extra arguments, exit code, regular expression of stderr; None: stderr empty)
APPLY_EXPECTED = [
    (TRANSFORM, GOOD_SRC, [], OK, None),
    ("transform_minimal.json", GOOD_SRC, ["--inverse"], OK, None),  # R, t and s are enough
    ("transform_bom.json", "good_dst_cov.csv", [], OK, None),
    (TRANSFORM, "ok_station_dst.csv", ["--inverse", "--id-column", "station"], OK, None),
    (TRANSFORM, "ok_whitespace.csv", ["--delimiter", "whitespace"], OK, None),
    (TRANSFORM, "too_few_points.csv", [], OK, None),  # any number of points can be transformed
    # --- the transform ------------------------------------------------------------------------------
    ("transform_missing_R.json", GOOD_SRC, [], BAD,
     ERROR + r"transform_missing_R\.json: the JSON object lacks R: not a similarity" + NOT_A_SIMILARITY),
    ("transform_missing_t_s.json", GOOD_SRC, [], BAD,
     ERROR + r"transform_missing_t_s\.json: the JSON object lacks t and s: not a similarity" + NOT_A_SIMILARITY),
    ("transform_table2.json", GOOD_SRC, [], BAD,  # the JSON of `reproduce table2`
     ERROR + r"transform_table2\.json: the JSON object lacks R, t and s: not a similarity" + NOT_A_SIMILARITY),
    ("transform_list.json", GOOD_SRC, [], BAD,
     ERROR + r"transform_list\.json: expected a JSON object with R, t and s \(as written by 'sim3fit fit --json'\), got a list$"),
    ("transform_not_json.json", GOOD_SRC, [], BAD, ERROR + r"transform_not_json\.json: line 1, column 1: not valid JSON \(Expecting value\)$"),
    ("transform_truncated.json", GOOD_SRC, [], BAD, ERROR + r"transform_truncated\.json: line 5, column 24: not valid JSON \(Expecting value\)$"),
    ("transform_empty.json", GOOD_SRC, [], BAD, ERROR + r"transform_empty\.json: line 1, column 1: not valid JSON \(Expecting value\)$"),
    ("transform_deep.json", GOOD_SRC, [], BAD, ERROR + r"transform_deep\.json: not valid JSON \(nested too deeply\)$"),
    ("transform_R_2x2.json", GOOD_SRC, [], BAD, ERROR + r"transform_R_2x2\.json: R must be a 3x3 array of numbers, got a list of shape \(2, 2\)$"),
    ("transform_R_ragged.json", GOOD_SRC, [], BAD, ERROR + r"transform_R_ragged\.json: R must be a 3x3 array of numbers, got a ragged list$"),
    ("transform_R_text.json", GOOD_SRC, [], BAD, ERROR + r"transform_R_text\.json: R must be a 3x3 array of numbers, got a string$"),
    ("transform_R_holds_null.json", GOOD_SRC, [], BAD,
     ERROR + r"transform_R_holds_null\.json: R must be a 3x3 array of numbers, got a list holding null$"),
    ("transform_R_not_rotation.json", GOOD_SRC, [], BAD,
     ERROR + r"transform_R_not_rotation\.json: R is not orthonormal \(max \|RᵀR - I\| = 3\.00e\+00, expected <= 1e-09\), "
             r"and too far from any rotation for rounding \(orthonormalize=True projects only up to 0\.01\)$"),
    ("transform_R_reflection.json", GOOD_SRC, [], BAD,
     ERROR + r"transform_R_reflection\.json: R is a reflection \(det = -1\), not a rotation: expected det = \+1$"),
    ("transform_t_two.json", GOOD_SRC, [], BAD, ERROR + r"transform_t_two\.json: t must be a list of 3 numbers, got a list of shape \(2,\)$"),
    ("transform_nan.json", GOOD_SRC, [], BAD, ERROR + r"transform_nan\.json: t contains NaN or Inf$"),
    ("transform_huge_int.json", GOOD_SRC, [], BAD, ERROR + r"transform_huge_int\.json: t holds a number too large for float64$"),
    ("transform_s_negative.json", GOOD_SRC, [], BAD, ERROR + r"transform_s_negative\.json: s must be a finite positive number, got -1\.5$"),
    ("transform_s_text.json", GOOD_SRC, [], BAD, ERROR + r"transform_s_text\.json: s must be a number, got a string$"),
    ("transform_s_true.json", GOOD_SRC, [], BAD, ERROR + r"transform_s_true\.json: s must be a number, got a boolean$"),
    ("binary.bin", GOOD_SRC, [], BAD, ERROR + r"binary\.bin: not a text file \(invalid UTF-8\)$"),
    ("nul_bytes.csv", GOOD_SRC, [], BAD, ERROR + r"nul_bytes\.csv: not a text file \(contains NUL bytes\)$"),
    (".", GOOD_SRC, [], BAD, ERROR + r"\.: is a directory, not a JSON file$"),
    ("no_such_file.json", GOOD_SRC, [], BAD, ERROR + r"no_such_file\.json: no such file$"),
    # --- the points: the reader's messages ----------------------------------------------------------
    (TRANSFORM, "text_in_number.csv", [], BAD, ERROR + r"text_in_number\.csv: line 4, column y: 'ten' is not a number$"),
    (TRANSFORM, "cov_not_psd.csv", [], BAD, ERROR + r"cov_not_psd\.csv: line 5: covariance cxx\.\.czz is not positive semi-definite"),
    (TRANSFORM, "only_header.csv", [], BAD, ERROR + r"only_header\.csv: no data rows after the header$"),
    (TRANSFORM, "ok_station_src.csv", [], BAD, ERROR + r"ok_station_src\.csv: line 3: duplicate id '1' \(first on line 2\)$"),
    (TRANSFORM, TRANSFORM, [], BAD, ERROR + r"transform_good\.json: line 1: missing column\(s\) x, y, z; unknown column\(s\) '\{' are ignored"),
    (TRANSFORM, "no_such_file.csv", [], BAD, ERROR + r"no_such_file\.csv: no such file$"),
    # --- arguments ----------------------------------------------------------------------------------
    (TRANSFORM, GOOD_SRC, ["-o", "no_such_folder/out.csv"], BAD,
     ERROR + r"-o no_such_folder/out\.csv: cannot write \(No such file or directory\)$"),
    (TRANSFORM, GOOD_SRC, ["--id-column", "z"], BAD, ERROR + r"--id-column must name a column other than x, y, z"),
    (TRANSFORM, GOOD_SRC, ["--inverted"], BAD, r"^sim3fit: error: unrecognized arguments: --inverted$"),
]


def test_every_corpus_file_is_in_a_table():
    listed = {name for case in EXPECTED + APPLY_EXPECTED for name in case[:2]}
    on_disk = {p.name for p in CORPUS.iterdir() if p.is_file()}  # subfolders: other readers' corpora
    assert on_disk - listed == set(), "corpus files without an expected outcome"


@pytest.mark.parametrize("case", APPLY_EXPECTED, ids=[case_id(c) for c in APPLY_EXPECTED])
def test_apply_corpus_through_main(cli, case, monkeypatch):
    transform, points, extra, expected_code, pattern = case
    monkeypatch.chdir(CORPUS)
    code, out, err = cli(["apply", transform, points, *extra])
    assert "Traceback" not in out and "Traceback" not in err, err
    assert code == expected_code, (code, err)
    if pattern is None:
        assert err == ""
        assert out.count("\n") == len(read_points_csv(points)) + 1  # the header and one line a point
    else:
        assert len(err.splitlines()) == 1 and out == "", err
        assert re.search(pattern, err.splitlines()[0]), err
