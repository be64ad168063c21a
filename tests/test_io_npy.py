""".npy / .npz point files: a corpus of malformed (and a few valid) files through the command line
(tests/corpus/npy/, written by its make_corpus.py), hypothesis fuzzing of the readers and of
`sim3fit fit` on arrays, and what the readers return against the arrays that were saved.

Contract (docs/contract.md, as for the CSV reader): any bytes give a PointSet or a one-line
ValueError that starts with the file's name, never another exception; the command line exits
0, 1 or 2 with one line on stderr for a failure and never a traceback. Arrays of Python objects
are never unpickled.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import pickle
import re
import tempfile
import zipfile
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim3fit.cli import main
from sim3fit.io import COV_COLUMNS, read_points, read_points_csv, read_points_npy, read_points_npz
from test_io_csv import named_files

CORPUS = Path(__file__).parent / "corpus" / "npy"
CSV = Path(__file__).parent / "corpus"
OK, FAILED, BAD = 0, 1, 2
ERROR = r"^sim3fit: error: "
MAGIC = r"not a \.npy array \(it does not start with NumPy's magic \\x93NUMPY\)$"
REAL = r"must be an \(N, 3\) array of real numbers \(a float or integer dtype\), got dtype "
OBJECTS = r"an array of Python objects, which is not read \(it would be unpickled; save numbers or strings\)$"

# (SRC, DST, extra arguments, exit code, regular expression of stderr; None: stderr empty)
EXPECTED = [
    # --- valid: the same fit as the CSV files ----------------------------------------------------
    ("good_src.npy", "good_dst.npy", [], OK, None),
    ("ok_int32.npy", "good_dst.npy", [], OK, None),
    ("ok_float32_fortran.npy", "good_dst.npy", [], OK, None),
    ("ok_big_endian.npy", "good_dst.npy", [], OK, None),
    ("ok_version_2.npy", "good_dst.npy", [], OK, None),
    ("good_src.npz", "good_dst.npz", [], OK, None),  # covariances (N, 3, 3) and as six columns, ids
    ("good_src.npz", "good_dst.npz", ["--residuals", "--json"], OK, None),
    ("ok_station.npz", "ok_station.npz", ["--id-column", "station"], OK, None),  # ids named; the other ignored
    ("ok_int_ids_extra_array.npz", "ok_int_ids_extra_array.npz", [], OK, None),  # integer ids, an extra array
    ("ok_int_ids_extra_array.npz", "ok_station.npz", ["--id-column", "station", "--allow-unmatched"], BAD,
     ERROR + r"ok_int_ids_extra_array\.npz: no id array 'station' \(the archive holds 'Points', 'ids', 'sigma'\)$"),
    ("good_src.npy", "../good_dst.csv", [], OK, None),  # one of each kind
    # --- .npy: not a .npy file, truncated ---------------------------------------------------------
    ("empty.npy", "good_dst.npy", [], BAD, ERROR + r"empty\.npy: " + MAGIC),
    ("not_npy.npy", "good_dst.npy", [], BAD, ERROR + r"not_npy\.npy: " + MAGIC),
    ("truncated_data.npy", "good_dst.npy", [], BAD,
     ERROR + r"truncated_data\.npy: truncated: the header announces shape \(6, 3\) of float64 \(144 bytes\), but 134 bytes follow$"),
    ("truncated_header.npy", "good_dst.npy", [], BAD,
     ERROR + r"truncated_header\.npy: the \.npy header cannot be read \(EOF: reading array header"),
    ("huge_shape.npy", "good_dst.npy", [], BAD,  # refused from its header, no memory taken
     ERROR + r"huge_shape\.npy: truncated: the header announces shape \(1000000000000, 3\) of float64 "
             r"\(24000000000000 bytes\), but 0 bytes follow$"),
    ("header_not_a_dict.npy", "good_dst.npy", [], BAD,
     ERROR + r"header_not_a_dict\.npy: the \.npy header cannot be read \(Header is not a dictionary"),
    ("header_negative_shape.npy", "good_dst.npy", [], BAD,
     ERROR + r"header_negative_shape\.npy: the \.npy header has an invalid shape \(-6, 3\)$"),
    ("version_9.npy", "good_dst.npy", [], BAD, ERROR + r"version_9\.npy: \.npy format version 9\.0 is not supported$"),
    # --- .npy: shape, dtype, values ------------------------------------------------------------------
    ("shape_two_columns.npy", "good_dst.npy", [], BAD,
     ERROR + r"shape_two_columns\.npy: a \.npy point file holds one \(N, 3\) array, got shape \(6, 2\)$"),
    ("shape_flat.npy", "good_dst.npy", [], BAD, ERROR + r"shape_flat\.npy: a \.npy point file holds one \(N, 3\) array, got shape \(18,\)$"),
    ("shape_3d.npy", "good_dst.npy", [], BAD, ERROR + r"shape_3d\.npy: a \.npy point file holds one \(N, 3\) array, got shape \(6, 3, 1\)$"),
    ("no_points.npy", "good_dst.npy", [], BAD, ERROR + r"no_points\.npy: no points \(shape \(0, 3\)\)$"),
    ("complex.npy", "good_dst.npy", [], BAD, ERROR + r"complex\.npy: points " + REAL + r"complex128$"),
    ("bool.npy", "good_dst.npy", [], BAD, ERROR + r"bool\.npy: points " + REAL + r"bool$"),
    ("strings.npy", "good_dst.npy", [], BAD, ERROR + r"strings\.npy: points " + REAL + r"<U32$"),
    ("structured.npy", "good_dst.npy", [], BAD, ERROR + r"structured\.npy: points " + REAL + r"\[\('a', '<f8'\)\]$"),
    ("object.npy", "good_dst.npy", [], BAD, ERROR + r"object\.npy: " + OBJECTS),
    ("nan.npy", "good_dst.npy", [], BAD, ERROR + r"nan\.npy: points\[4\] is not finite \(nan\)$"),
    ("inf.npy", "good_dst.npy", [], BAD, ERROR + r"inf\.npy: points\[2\] is not finite \(-inf\)$"),
    # --- .npz: the archive -----------------------------------------------------------------------------
    ("empty.npz", "good_dst.npz", [], BAD, ERROR + r"empty\.npz: not a \.npz file \(not a zip archive, or one cut short: "),
    ("not_a_zip.npz", "good_dst.npz", [], BAD, ERROR + r"not_a_zip\.npz: not a \.npz file \(not a zip archive"),
    ("truncated.npz", "good_dst.npz", [], BAD, ERROR + r"truncated\.npz: not a \.npz file \(not a zip archive, or one cut short"),
    ("corrupt_member.npz", "good_dst.npz", [], BAD,
     ERROR + r"corrupt_member\.npz: points: the archive's member cannot be read \(Bad CRC-32 for file 'points\.npy'\)$"),
    ("empty_archive.npz", "good_dst.npz", [], BAD,
     ERROR + r"empty_archive\.npz: no array 'points' \(the archive holds nothing; expected points \(N, 3\), "
             r"optional cov \(N, 3, 3\) or cxx\.\.czz \(N,\), and ids \(N,\)\)$"),
    ("member_not_npy.npz", "good_dst.npz", [], BAD, ERROR + r"member_not_npy\.npz: points: " + MAGIC),
    ("names_differ_in_case.npz", "good_dst.npz", [], BAD,
     ERROR + r"names_differ_in_case\.npz: the archive holds 'POINTS' twice \(names are case-insensitive\)$"),
    # --- .npz: its arrays -------------------------------------------------------------------------------
    ("missing_points.npz", "good_dst.npz", [], BAD, ERROR + r"missing_points\.npz: no array 'points' \(the archive holds 'pts', 'cov'; "),
    ("points_wrong_shape.npz", "good_dst.npz", [], BAD, ERROR + r"points_wrong_shape\.npz: points must have shape \(N, 3\), got \(3, 6\) \(the points as columns: save the transpose\)$"),
    ("points_object.npz", "good_dst.npz", [], BAD, ERROR + r"points_object\.npz: points: " + OBJECTS),
    ("cov_wrong_shape.npz", "good_dst.npz", [], BAD,
     ERROR + r"cov_wrong_shape\.npz: cov must have shape \(6, 3, 3\) for 6 points, got \(6, 3\)$"),
    ("cov_too_few.npz", "good_dst.npz", [], BAD, ERROR + r"cov_too_few\.npz: cov must have shape \(6, 3, 3\) for 6 points, got \(5, 3, 3\)$"),
    ("cov_partial_columns.npz", "good_dst.npz", [], BAD,
     ERROR + r"cov_partial_columns\.npz: covariance arrays must be all six or none; missing cxy, cxz, cyz$"),
    ("cov_twice.npz", "good_dst.npz", [], BAD, ERROR + r"cov_twice\.npz: both cov and cxx\.\.czz: give the covariances once$"),
    ("cov_not_psd.npz", "good_dst.npz", [], BAD,
     ERROR + r"cov_not_psd\.npz: cov\[2\] is not positive semi-definite \(eigenvalues \[-1\.  1\.  3\.\]\)$"),
    ("cov_nan.npz", "good_dst.npz", [], BAD, ERROR + r"cov_nan\.npz: cov\[1\] is not finite \(nan\)$"),
    ("cov_asymmetric.npz", "good_dst.npz", [], BAD, ERROR + r"cov_asymmetric\.npz: cov\[0\] is not symmetric \(\|C - Cᵀ\| = 0\.5\)$"),
    ("cov_text.npz", "good_dst.npz", [], BAD,
     ERROR + r"cov_text\.npz: cov must be a \(6, 3, 3\) array of real numbers \(a float or integer dtype\), got dtype <U32$"),
    ("columns_not_psd.npz", "good_dst.npz", [], BAD,
     ERROR + r"columns_not_psd\.npz: row 3: covariance cxx\.\.czz is not positive semi-definite"),
    ("columns_wrong_length.npz", "good_dst.npz", [], BAD,
     ERROR + r"columns_wrong_length\.npz: cyz must have shape \(6,\) for 6 points, got \(4,\)$"),
    ("ids_wrong_length.npz", "good_dst.npz", [], BAD, ERROR + r"ids_wrong_length\.npz: ids must have shape \(6,\) for 6 points, got \(5,\)$"),
    ("ids_duplicate.npz", "good_dst.npz", [], BAD, ERROR + r"ids_duplicate\.npz: ids\[4\]: duplicate id 'b' \(first at ids\[1\]\)$"),
    ("ids_empty.npz", "good_dst.npz", [], BAD, ERROR + r"ids_empty\.npz: ids\[2\] is an empty id$"),
    ("ids_float.npz", "good_dst.npz", [], BAD, ERROR + r"ids_float\.npz: ids must hold strings or integers, got dtype float64$"),
    ("ids_object.npz", "good_dst.npz", [], BAD, ERROR + r"ids_object\.npz: ids: " + OBJECTS),
    ("ids_bytes_not_utf8.npz", "good_dst.npz", [], BAD, ERROR + r"ids_bytes_not_utf8\.npz: ids holds bytes that are not UTF-8 text$"),
    # --- the kinds together ---------------------------------------------------------------------------------
    ("good_src.npz", "good_dst.npy", [], BAD,
     ERROR + r"good_src\.npz has an id column but good_dst\.npy does not: give ids in both files"),
    ("good_src.npy", "good_dst.npz", ["--id-column", "station"], BAD,
     ERROR + r"good_src\.npy: a \.npy file holds the points only, no id array 'station' \(ids need a \.npz: points and ids\)$"),
    ("good_src.npy", "no_such_file.npz", [], BAD, ERROR + r"no_such_file\.npz: no such file$"),
    ("good_src.npy", ".", [], BAD, ERROR + r"\.: is a directory, not a CSV file$"),  # no suffix: CSV
]


def case_id(case):
    return f"{case[0]}|{case[1]}{'|' + ' '.join(case[2]) if case[2] else ''}->{case[3]}"


@pytest.mark.parametrize("case", EXPECTED, ids=[case_id(c) for c in EXPECTED])
def test_corpus_through_main(cli, case, monkeypatch):
    src, dst, extra, expected_code, pattern = case
    monkeypatch.chdir(CORPUS)
    code, out, err = cli(["fit", src, dst, *extra])
    assert "Traceback" not in out + err
    assert code == expected_code, (code, err)
    if pattern is None:
        assert err == ""
        assert json.loads(out)["converged"] is True if out.startswith("{") else "converged   True" in out
    else:
        assert len(err.splitlines()) == 1 and out == "", err
        assert re.search(pattern, err.splitlines()[0]), err


def test_every_corpus_file_is_in_the_table():
    listed = {Path(name).name for case in EXPECTED for name in case[:2] if not name.startswith("..")}
    on_disk = {p.name for p in CORPUS.iterdir() if p.suffix in (".npy", ".npz")}
    assert on_disk - listed == set(), "corpus files without an expected outcome"


def test_arrays_give_the_fit_of_the_csv_files(cli, monkeypatch):
    monkeypatch.chdir(CORPUS)
    fits = [json.loads(cli(["fit", *pair, "--json"])[1])
            for pair in (("../good_src.csv", "../good_dst.csv"), ("good_src.npy", "good_dst.npy"),
                         ("ok_int32.npy", "good_dst.npy"))]
    assert fits[0]["R"] == fits[1]["R"] == fits[2]["R"] and fits[0]["s"] == fits[1]["s"]
    with_cov = json.loads(cli(["fit", "good_src.npz", "good_dst.npz", "--json", "--residuals"])[1])
    # good_dst.npz: rows reversed, covariances as six columns, ids matched
    assert with_cov["ids"] == ["a", "b", "c", "d", "e", "f"] and with_cov["point_covariances"] == {"src": "file", "dst": "file"}
    assert [r["src_line"] for r in with_cov["residuals"]] == [None] * 6  # arrays have rows, not lines
    src, dst = read_points_csv(CSV / "good_src.csv"), read_points_csv(CSV / "good_dst.csv")
    import sim3fit

    cov = np.stack([np.diag([1e-4, 2e-4, 3e-4])] * 6)
    f = sim3fit.fit_similarity(src.points, dst.points, cov, cov)
    np.testing.assert_allclose(with_cov["R"], f.R, rtol=0, atol=1e-13)
    assert with_cov["cost"] == pytest.approx(f.cost, rel=1e-10)


def test_what_the_readers_return():
    ps = read_points_npz(CORPUS / "good_dst.npz")
    assert ps.ids == ("f", "e", "d", "c", "b", "a") and ps.cov.shape == (6, 3, 3) and ps.lines is None
    assert not ps.points.flags.writeable and not ps.cov.flags.writeable and ps.id_column == "ids"
    ints = read_points(CORPUS / "ok_int_ids_extra_array.npz")
    assert ints.ids == ("0", "1", "2", "3", "4", "5") and ints.ignored_columns == ("sigma",) and ints.cov is None
    station = read_points(CORPUS / "ok_station.npz", id_column="Station")
    assert station.ids[0] == "a" and station.id_column == "station" and station.ignored_columns == ("ids",)
    big = read_points_npy(CORPUS / "ok_big_endian.npy")
    assert big.points.dtype == np.float64 and big.points.tolist() == read_points_csv(CSV / "good_src.csv").points.tolist()
    with pytest.raises(ValueError, match=r"^delimiter must be one of"):
        read_points(CORPUS / "good_src.npy", delimiter="pipe")


def test_object_arrays_are_never_unpickled(tmp_path):
    # an object array whose unpickling would run code: refused from its header
    class Boom:
        def __reduce__(self):
            return (os.system, ("touch " + str(tmp_path / "pwned"),))

    a = np.empty((2, 3), dtype=object)
    a[:] = Boom()
    np.save(tmp_path / "evil.npy", a, allow_pickle=True)
    np.savez(tmp_path / "evil.npz", points=np.zeros((2, 3)), ids=a[:, 0])
    with pytest.raises(ValueError, match=OBJECTS):
        read_points(tmp_path / "evil.npy")
    with pytest.raises(ValueError, match=r"ids: " + OBJECTS):
        read_points(tmp_path / "evil.npz")
    assert not (tmp_path / "pwned").exists()


def test_apply_writes_csv_from_arrays(cli, monkeypatch):
    monkeypatch.chdir(CORPUS)
    code, out, err = cli(["apply", "../transform_good.json", "good_src.npz"])
    assert code == OK and err == ""
    assert out.splitlines()[0] == "id,x,y,z," + ",".join(COV_COLUMNS) and len(out.splitlines()) == 7


# --- fuzzing -------------------------------------------------------------------------------------

FUZZ = settings(max_examples=100, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

DTYPES = ["<f8"] * 6 + [">f8", "<f4", "<f2", "<i4", "|u1", "|b1", "<c16", "<U3", "|S2", "|O", "<M8[s]", "|V8",
                        [("x", "<f8"), ("y", "<f8")]]


@st.composite
def arrays(draw):
    """Arrays of all kinds; about half of them (N, 3) arrays of finite numbers."""
    dtype = np.dtype(draw(st.sampled_from(DTYPES)))
    shape = draw(st.one_of(st.tuples(st.integers(0, 6), st.just(3)), st.tuples(st.integers(0, 6), st.just(3)),
                           st.lists(st.integers(0, 4), max_size=3).map(tuple),
                           st.tuples(st.integers(0, 4), st.just(3), st.just(3))))
    finite = st.floats(-1e3, 1e3)
    values = draw(st.lists(st.one_of(finite, finite, finite, st.sampled_from([np.nan, np.inf, 1e300])),
                           min_size=int(np.prod(shape)), max_size=int(np.prod(shape))))
    with np.errstate(all="ignore"), warnings_ignored():
        a = np.array(values, dtype=float).reshape(shape)
        if dtype.kind == "O":
            return a.astype(object)
        if dtype.names is not None or dtype.kind in "VM":
            return np.zeros(shape, dtype=dtype)
        return a.astype(dtype)


@contextlib.contextmanager
def warnings_ignored():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def npy_bytes(a, version=None):
    f = io.BytesIO()
    np.lib.format.write_array(f, a, version=version, allow_pickle=True)
    return f.getvalue()


@st.composite
def mutated(draw, data):
    """data cut short, or with bytes changed or inserted (mostly in the header)."""
    kind = draw(st.sampled_from(["as is", "as is", "as is", "cut", "change", "insert"]))
    if kind == "cut":
        return data[:draw(st.integers(0, len(data)))]
    if kind == "change" and data:
        k = draw(st.integers(0, min(len(data) - 1, 140)))
        return data[:k] + draw(st.binary(min_size=1, max_size=4)) + data[k + 1:]
    if kind == "insert":
        k = draw(st.integers(0, min(len(data), 140)))
        return data[:k] + draw(st.binary(max_size=8)) + data[k:]
    return data


HEADER_VALUES = st.sampled_from(["'<f8'", "'<i4'", "'|O'", "'<U0'", "'>f8'", "'xyz'", "5", "[('x', '<f8')]", "None"])
SHAPES = st.sampled_from(["(6, 3)", "(-1, 3)", "(10**9, 3)", "(3,)", "()", "(2, 3.0)", "'a'", "(99999999999999999999, 3)"])


@st.composite
def npy_files(draw):
    """Bytes that look more or less like a .npy file."""
    kind = draw(st.sampled_from(["array", "array", "header", "bytes"]))
    if kind == "bytes":
        return draw(st.binary(max_size=300))
    if kind == "header":
        header = (f"{{'descr': {draw(HEADER_VALUES)}, 'fortran_order': {draw(st.sampled_from(['False', 'True', '1']))}, "
                  f"'shape': {draw(SHAPES)}, }}")
        text = header.encode() + b" " * (-(len(header) + 11) % 64) + b"\n"
        return b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text + draw(st.binary(max_size=200))
    return draw(mutated(npy_bytes(draw(arrays()), version=draw(st.sampled_from([None, (2, 0), (3, 0)])))))


@st.composite
def npz_files(draw):
    """Bytes that look more or less like a .npz archive of point arrays: points, covariances (none,
    cov or the six columns), ids (none, strings, integers) and other arrays, each valid or not."""
    if not draw(st.integers(0, 9)):
        return draw(st.binary(max_size=300))
    n = draw(st.integers(0, 5))
    member = lambda valid: npy_bytes(valid) if draw(st.integers(0, 3)) else draw(npy_files())  # noqa: E731
    members = {}
    if draw(st.integers(0, 9)):
        members[draw(st.sampled_from(["points"] * 5 + ["Points"]))] = member(np.arange(3.0 * n).reshape(n, 3) + np.eye(max(n, 3))[:n, :3])
    cov = draw(st.sampled_from(["none", "cov", "cov", "six", "six", "partial"]))
    if cov == "cov":
        members["cov"] = member(np.stack([np.eye(3)] * n) if n else np.zeros((0, 3, 3)))
    elif cov in ("six", "partial"):
        for name in COV_COLUMNS[:3] if cov == "partial" else COV_COLUMNS:
            members[name] = member(np.ones(n) if name in ("cxx", "cyy", "czz") else np.zeros(n))
    ids = draw(st.sampled_from(["none", "ids", "ints", "station"]))
    if ids != "none":
        values = np.arange(n) if ids == "ints" else np.array([f"p{k % draw(st.integers(1, 6))}" for k in range(n)], dtype="U3")
        members["station" if ids == "station" else "ids"] = member(values)
    for name in draw(st.lists(st.sampled_from(["other", "x.txt", "other", "x.txt", "POINTS"]), max_size=2)):
        members[name] = draw(npy_files())
    f = io.BytesIO()
    with zipfile.ZipFile(f, "w", draw(st.sampled_from([zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED]))) as z:
        for name, content in members.items():
            z.writestr(name if "." in name else name + ".npy", content)
    return draw(mutated(f.getvalue())) if draw(st.integers(0, 3)) == 0 else f.getvalue()


def assert_point_set(ps):
    n = len(ps)
    assert n >= 1 and ps.points.shape == (n, 3) and ps.points.dtype == np.float64 and np.isfinite(ps.points).all()
    if ps.cov is not None:
        assert ps.cov.shape == (n, 3, 3) and np.isfinite(ps.cov).all() and np.array_equal(ps.cov, np.swapaxes(ps.cov, 1, 2))
    if ps.ids is not None:
        assert len(ps.ids) == n and len(set(ps.ids)) == n and all(isinstance(i, str) and i.strip() for i in ps.ids)
    assert ps.lines is None and ps.ignored_values is None


def check_read(path, **options):
    try:
        ps = read_points(path, **options)
    except ValueError as exc:
        assert str(exc).startswith(path) and "\n" not in str(exc), str(exc)
        return None
    assert_point_set(ps)
    return ps


@FUZZ
@given(npy_files())
def test_any_npy_bytes_give_points_or_a_value_error(data):
    with named_files(("f.npy", data)) as (path,), mock.patch.object(pickle, "loads", side_effect=AssertionError("unpickled")):
        check_read(path)


@FUZZ
@given(npz_files(), st.sampled_from([None, "station", "ids"]))
def test_any_npz_bytes_give_points_or_a_value_error(data, id_column):
    with named_files(("f.npz", data)) as (path,), mock.patch.object(pickle, "loads", side_effect=AssertionError("unpickled")):
        check_read(path, id_column=id_column)


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.tuples(st.sampled_from(["a.npz", "a.npy"]), st.one_of(npz_files(), npy_files())),
       st.tuples(st.sampled_from(["b.npz", "b.npy"]), st.one_of(npz_files(), npy_files())),
       st.lists(st.sampled_from(["--json", "--residuals", "--allow-unmatched", "--id-column=station", "--exact=src"]),
                max_size=3, unique=True))
def test_cli_on_arrays_exits_0_1_or_2_with_one_line(a, b, options):
    with named_files(a, b) as (pa, pb):
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings_ignored():
            code = main(["fit", pa, pb, *options])
    assert code in (OK, FAILED, BAD), (code, err.getvalue())
    assert "Traceback" not in err.getvalue() and "internal error" not in err.getvalue(), err.getvalue()
    if code == BAD:
        assert len(err.getvalue().splitlines()) == 1 and out.getvalue() == ""


@settings(max_examples=25, deadline=None, derandomize=True)
@given(st.integers(1, 40), st.booleans(), st.booleans(), st.integers(0, 2**32 - 1))
def test_arrays_read_back_as_saved(n, with_cov, compressed, seed):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3))
    A = rng.normal(size=(n, 3, 3))
    cov = A @ np.swapaxes(A, 1, 2) + np.eye(3)
    ids = np.array([f"id {k}" for k in rng.permutation(n)])
    save = np.savez_compressed if compressed else np.savez
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "p.npz")
        save(p, points=points, ids=ids, **({"cov": cov} if with_cov else {}))
        ps = read_points_npz(p)
        np.save(os.path.join(d, "p.npy"), points.astype(np.float32))
        flat = read_points_npy(os.path.join(d, "p.npy"))
    assert ps.points.tobytes() == points.tobytes() and ps.ids == tuple(ids.tolist())
    assert (ps.cov is None) != with_cov and (not with_cov or np.array_equal(ps.cov, cov))
    assert flat.points.tolist() == points.astype(np.float32).astype(np.float64).tolist()
