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

import pytest

from sim3fit.cli import main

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
    ("ok_columns_reordered_cov.csv", GOOD_DST, [], OK, None),
    (GOOD_SRC, "dst_cov_zero.csv", [], OK, None),  # exact dst points, src noisy
    ("cov_zero_both.csv", GOOD_DST, [], OK, None),  # exact src points, dst identity covariances
    ("good_src_ids.csv", "ids_unmatched_dst.csv", ["--allow-unmatched"], OK, None),
    ("good_src.csv", "good_dst.csv", ["--rigid", "--method", "isotropic"], OK, None),
    # a mirrored destination is fitted (best proper rotation) with one warning line
    (GOOD_SRC, "geometry_mirrored_dst.csv", [], OK, r"^sim3fit: warning: dst looks like a mirror image of src"),
    # --- headers --------------------------------------------------------------------------------
    ("header_unknown_column.csv", GOOD_DST, [], BAD, ERROR + r"header_unknown_column\.csv: line 1: unknown column\(s\) 'w' \(expected x, y, z"),
    ("header_missing_z.csv", GOOD_DST, [], BAD, ERROR + r"header_missing_z\.csv: line 1: missing column\(s\) z$"),
    ("header_duplicate.csv", GOOD_DST, [], BAD, ERROR + r"header_duplicate\.csv: line 1: duplicate column\(s\) x$"),
    ("header_absent.csv", GOOD_DST, [], BAD, ERROR + r"header_absent\.csv: line 1: no header row \(expected column names x,y,z\)$"),
    ("header_semicolons.csv", GOOD_DST, [], BAD, ERROR + r"header_semicolons\.csv: line 1: unknown column\(s\) 'x;y;z'"),
    ("header_trailing_comma.csv", GOOD_DST, [], BAD, ERROR + r"header_trailing_comma\.csv: line 1: unknown column\(s\) ''"),
    ("header_partial_covariance.csv", GOOD_DST, [], BAD,
     ERROR + r"header_partial_covariance\.csv: line 1: covariance columns must be all six or none; missing cxy, cxz, cyz$"),
    # --- numbers ----------------------------------------------------------------------------------
    ("text_in_number.csv", GOOD_DST, [], BAD, ERROR + r"text_in_number\.csv: line 4, column y: 'ten' is not a number$"),
    ("empty_field.csv", GOOD_DST, [], BAD, ERROR + r"empty_field\.csv: line 6, column y: '' is not a number$"),
    ("nan.csv", GOOD_DST, [], BAD, ERROR + r"nan\.csv: line 5, column z: 'nan' is not finite$"),
    ("inf.csv", GOOD_DST, [], BAD, ERROR + r"inf\.csv: line 3, column x: '-inf' is not finite$"),
    ("overflow.csv", GOOD_DST, [], BAD, ERROR + r"overflow\.csv: line 7, column z: '1e400' is not finite$"),
    ("decimal_comma.csv", GOOD_DST, [], BAD, ERROR + r"decimal_comma\.csv: line 7, column x: '3,5' is not a number$"),
    # --- rows --------------------------------------------------------------------------------------
    ("row_missing_field.csv", GOOD_DST, [], BAD, ERROR + r"row_missing_field\.csv: line 4: 2 fields, but the header has 3$"),
    ("row_extra_field.csv", GOOD_DST, [], BAD, ERROR + r"row_extra_field\.csv: line 6: 4 fields, but the header has 3$"),
    ("rows_ragged.csv", GOOD_DST, [], BAD, ERROR + r"rows_ragged\.csv: line 2: 1 fields?, but the header has 3$"),
    ("unterminated_quote.csv", GOOD_DST, [], BAD, ERROR + r"unterminated_quote\.csv: line 7"),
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
    ("ids_empty.csv", GOOD_DST, [], BAD, ERROR + r"ids_empty\.csv: line 4: empty id$"),
    ("good_src_ids.csv", "ids_unmatched_dst.csv", [], BAD,
     ERROR + r"2 unmatched id\(s\): f \(only in good_src_ids\.csv\), g \(only in ids_unmatched_dst\.csv\); pass --allow-unmatched"),
    ("good_src_ids.csv", GOOD_DST, [], BAD, ERROR + r"good_src_ids\.csv has an id column but good_dst\.csv does not"),
    (GOOD_SRC, "good_dst_ids.csv", [], BAD, ERROR + r"good_dst_ids\.csv has an id column but good_src\.csv does not"),
    # only 2 ids in common: too few points after matching (the message names the argument, not the files)
    ("good_src_ids.csv", "ids_too_few_common_dst.csv", ["--allow-unmatched"], BAD, ERROR + r"src has 2 points; at least 3 are needed$"),
    # --- covariances -------------------------------------------------------------------------------
    ("cov_not_psd.csv", GOOD_DST, [], BAD, ERROR + r"cov_not_psd\.csv: line 5: covariance\[3\] is not positive semi-definite \(eigenvalues"),
    ("cov_negative_variance.csv", GOOD_DST, [], BAD, ERROR + r"cov_negative_variance\.csv: line 7: covariance\[5\] is not positive semi-definite"),
    ("cov_text.csv", GOOD_DST, [], BAD, ERROR + r"cov_text\.csv: line 3, column cyy: 'big' is not a number$"),
    ("cov_zero_both.csv", "dst_cov_zero.csv", [], BAD, ERROR + r"src_cov/dst_cov: s²·R·V0\[r\]·Rᵀ \+ V0\[r'\] is singular for 6 point\(s\)"),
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
]


def case_id(case):
    src, dst, extra, code, _ = case
    return f"{src}|{dst}{'|' + ' '.join(extra) if extra else ''}->{code}"


def run_main(args, capsys):
    code = main(args)
    out, err = capsys.readouterr()
    return code, out, err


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
        assert "converged   True" in out


def test_every_corpus_file_is_in_the_table():
    listed = {name for case in EXPECTED for name in case[:2]}
    on_disk = {p.name for p in CORPUS.iterdir()}
    assert on_disk - listed == set(), "corpus files without an expected outcome"


@pytest.mark.parametrize("case", EXPECTED, ids=[case_id(c) for c in EXPECTED])
def test_corpus_through_main(case, capsys, monkeypatch):
    src, dst, extra, expected_code, pattern = case
    monkeypatch.chdir(CORPUS)  # messages name the files as given
    code, out, err = run_main(["fit", src, dst, *extra], capsys)
    check(code, out, err, expected_code, pattern)


@pytest.mark.parametrize("src", ["ok_crlf.csv", "ok_cr_only.csv", "ok_bom.csv", "ok_quoted.csv",
                                 "ok_comments_blank_lines.csv", "ok_uppercase_spaces.csv"])
def test_valid_variants_give_the_same_fit(src, capsys, monkeypatch):
    # CRLF, BOM, quotes, comments, padding: the same numbers as the plain file, so the same fit
    monkeypatch.chdir(CORPUS)
    fits = []
    for name in (GOOD_SRC, src):
        code, out, err = run_main(["fit", name, GOOD_DST, "--json"], capsys)
        assert code == OK, err
        fits.append(json.loads(out))
    assert fits[0]["R"] == fits[1]["R"] and fits[0]["t"] == fits[1]["t"] and fits[0]["s"] == fits[1]["s"]


def test_json_output_is_complete_and_errors_stay_on_stderr(capsys, monkeypatch):
    monkeypatch.chdir(CORPUS)
    code, out, err = run_main(["fit", "good_src_ids.csv", "ids_unmatched_dst.csv", "--allow-unmatched", "--json"], capsys)
    assert code == OK and err == ""
    d = json.loads(out)
    assert d["converged"] is True and d["n_points"] == 5 and len(d["unmatched_ids"]) == 2
    assert len(d["covariance"]) == 7 and d["parameter_names"][-1] == "s" and d["warnings"] == []
    code, out, err = run_main(["fit", "nan.csv", GOOD_DST, "--json"], capsys)
    assert code == BAD and out == "" and len(err.splitlines()) == 1


def test_iteration_limit_is_reported_as_such(capsys, monkeypatch):
    # Used to say "J is not finite at the initial estimate": _kernels.py rebound NONFINITE (LM
    # status 4) to the covariance defect code 1 (= MAX_ITER).
    monkeypatch.chdir(CORPUS)
    code, out, err = run_main(["fit", GOOD_SRC, GOOD_DST, "--max-iter", "1"], capsys)
    assert code == FAILED and len(err.splitlines()) == 1
    assert re.search(r"^sim3fit: the fit did not converge: maximum number of iterations \(1\) reached", err), err


def test_no_command_prints_help_and_fails(capsys):
    code, out, err = run_main([], capsys)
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
