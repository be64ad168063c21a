"""Fuzzing (hypothesis, fixed budgets) of the CSV reader, the command line and fit_similarity's
argument handling.

The contract checked (docs/contract.md):
  * read_points_csv (with any delimiter= and id_column=) / match_points raise only ValueError,
    and what they return is well formed; what write_points_csv(like=) writes reads back the same;
  * `sim3fit fit` (with the reader options, --exact and --residuals) returns 0, 1 or 2, and
    `sim3fit apply` 0 or 2; neither prints a traceback, and every stderr line is its own;
  * fit_similarity / fit_similarity_batch raise only ValueError (numpy's LinAlgError is one), or
    return finite R, t, s; a non-finite cost only with converged False and a message saying so;
    covariances finite or inf (singular), never NaN.
Violations found by the fuzzing are pinned by regression tests at the end; the fuzz strategies stay clear of
exactly those inputs (denormal covariances, |x| ≳ 1e150), each place says so.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import tempfile
import warnings

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import sim3fit
from sim3fit.cli import main
from sim3fit.io import COV_COLUMNS, match_points, read_points_csv

import pytest

FUZZ = settings(max_examples=300, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# --- generated file contents -------------------------------------------------------------------

NAMES = ["x", "y", "z", "id", *COV_COLUMNS, "X", " z ", "w", "", "xx", "ID", "#x"]
NUMBER_TEXT = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.floats(-1e3, 1e3).map(lambda v: f"{v:.6g}"),
    st.integers(-10**6, 10**6).map(str),
    st.sampled_from(["nan", "NaN", "inf", "-inf", "Infinity", "1e400", "-1e-400", "1e308", "5e-324", "0",
                     "-0", "1_000", "0x10", "1,5", "1.5.2", "", " ", "+", "-", ".", "e5", "١٢", "½"]),
)
TOKENS = st.one_of(NUMBER_TEXT, st.sampled_from(NAMES), st.text(max_size=6),
                   st.sampled_from([",", '"', "'", ";", "#", "\t", " ", "\\", "\ufeff", "\x00"]))
NEWLINES = st.sampled_from(["\n", "\r\n", "\r", "\n\n"])


@st.composite
def csv_texts(draw):
    """Text that looks more or less like a point file."""
    kind = draw(st.sampled_from(["structured", "structured", "tokens", "text"]))
    if kind == "text":
        return draw(st.text(max_size=300))
    nl = draw(NEWLINES)
    if kind == "tokens":
        lines = draw(st.lists(st.lists(TOKENS, max_size=10).map("".join), max_size=12))
        return nl.join(lines)
    # a header from (mostly) known names, rows of (mostly) numbers with the same field count
    header = draw(st.lists(st.sampled_from(NAMES[:10] + NAMES[10:] * 1), min_size=1, max_size=10))
    if draw(st.booleans()):
        header = ["x", "y", "z"] + draw(st.sampled_from([[], ["id"], list(COV_COLUMNS), ["id", *COV_COLUMNS]]))
        draw(st.randoms(use_true_random=False)).shuffle(header)
    nrows = draw(st.integers(0, 10))
    rows = []
    for _ in range(nrows):
        width = len(header) + draw(st.sampled_from([0, 0, 0, 0, -1, 1]))
        fields = []
        for name in header[:max(width, 0)]:
            if name.strip().lower() == "id":
                fields.append(draw(st.sampled_from(["a", "b", "c", "d", "e", "", '"q,q"', "é"])))
            elif name.strip().lower() in COV_COLUMNS:
                fields.append(draw(st.one_of(st.sampled_from(["1", "0", "0.5", "-1", "1e-300"]), NUMBER_TEXT)))
            else:
                fields.append(draw(NUMBER_TEXT))
        fields += [draw(NUMBER_TEXT) for _ in range(max(width - len(header), 0))]
        rows.append(",".join(fields))
    quote = draw(st.booleans())
    head = ",".join(f'"{h}"' if quote else h for h in header)
    lines = [head] + rows
    if draw(st.booleans()):
        lines.insert(draw(st.integers(0, len(lines))), draw(st.sampled_from(["# comment", "", "  "])))
    return ("\ufeff" if draw(st.booleans()) else "") + nl.join(lines) + draw(st.sampled_from(["", nl]))


FILE_BYTES = st.one_of(st.binary(max_size=400), csv_texts().map(lambda t: t.encode("utf-8")),
                       csv_texts().map(lambda t: t.encode("utf-16", errors="ignore")))


@contextlib.contextmanager
def files(*contents):
    with tempfile.TemporaryDirectory() as d:
        paths = []
        for i, data in enumerate(contents):
            p = os.path.join(d, f"f{i}.csv")
            with open(p, "wb") as f:
                f.write(data)
            paths.append(p)
        yield paths


def assert_point_set(ps):
    n = len(ps)
    assert n >= 1
    assert ps.points.dtype == np.float64 and ps.points.shape == (n, 3) and np.isfinite(ps.points).all()
    if ps.cov is not None:
        assert ps.cov.shape == (n, 3, 3) and np.isfinite(ps.cov).all()
        assert np.array_equal(ps.cov, np.swapaxes(ps.cov, 1, 2))
        scale = np.abs(ps.cov).max(axis=(1, 2), initial=0.0)
        assert (np.linalg.eigvalsh(ps.cov).min(axis=1) >= -1e-9 * scale).all()
    if ps.ids is not None:
        assert len(ps.ids) == n and len(set(ps.ids)) == n and all(isinstance(i, str) and i for i in ps.ids)
    # 1-based file lines, one per point, increasing; every ignored column has a text per point
    assert len(ps.lines) == n and ps.lines[0] >= 2 and all(a < b for a, b in zip(ps.lines, ps.lines[1:]))
    assert ps.delimiter in (",", ";", "\t", " ") and "" not in ps.columns[-1:]
    assert len(ps.ignored_values) == n and all(len(v) == len(ps.ignored_columns) for v in ps.ignored_values)
    assert set(ps.ignored_columns) <= set(ps.columns)


# --- the reader ------------------------------------------------------------------------------


@FUZZ
@given(FILE_BYTES, FILE_BYTES)
def test_reader_raises_only_value_errors(a, b):
    with files(a, b) as (pa, pb):
        try:
            sa = read_points_csv(pa)
        except ValueError as exc:
            assert str(exc).startswith(pa) and "\n" not in str(exc)  # names the file, one line
            return
        assert_point_set(sa)
        try:
            sb = read_points_csv(pb)
        except ValueError:
            return
        assert_point_set(sb)
        for allow in (False, True):
            try:
                src, src_cov, dst, dst_cov, ids, unmatched = match_points(sa, sb, allow_unmatched=allow)
            except ValueError as exc:
                assert "\n" not in str(exc)
                continue
            assert src.shape == dst.shape
            assert (ids is None) == (sa.ids is None)
            if ids is not None:
                assert set(ids) == set(sa.ids) & set(sb.ids)
                assert len(unmatched) == len(set(sa.ids) ^ set(sb.ids))


@FUZZ
@given(st.text(max_size=200))
def test_reader_round_trips_what_it_writes_or_rejects_names(ident):
    # ids are arbitrary text: written with write_points_csv and read back unchanged (after the
    # documented stripping), unless they cannot be ids (empty after stripping, a comment, a
    # line break the reader treats as a row end)
    from sim3fit.io import write_points_csv

    pts = np.arange(12.0).reshape(4, 3) * [1.0, 2.0, 3.0] + [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    ids = [ident + str(k) for k in range(4)]
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "p.csv")
        write_points_csv(p, pts, ids=ids)
        try:
            ps = read_points_csv(p)
        except ValueError:
            return
        assert_point_set(ps)
        np.testing.assert_array_equal(ps.points, pts)
        if not any(c in ident for c in "\r\n\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029"):
            assert ps.ids == tuple(i.strip() for i in ids)


# mostly the valid values, so that the reader gets past its argument checks
DELIMITER_ARGUMENTS = st.one_of(st.none(), st.sampled_from(["auto", "comma", "semicolon", "tab", "whitespace", ",", ";",
                                                            "\t", " ", "|", "", "Tab", 3]))
ID_COLUMN_ARGUMENTS = st.one_of(st.none(), st.none(), st.sampled_from(["id", "station", "NAME", "x", "cxx", "", " ",
                                                                       "missing", 0]))
EXTRA_NAMES = ["name", "sigma", "epoch", "station", "", "id", "Station", "note"]
DELIMITER_TEXTS = st.sampled_from([",", ";", "\t", " ", "   ", " \t "])


def delimited_line(draw, fields, delimiter, trailing):
    return delimiter.join(fields) + draw(st.sampled_from(["", "", trailing]))


@st.composite
def delimited_texts(draw):
    """Point files with any of the delimiters, extra columns and trailing delimiters; about half
    of them valid, the others with one defect (header, a row's width, a number, a covariance, a
    stray line)."""
    defect = draw(st.sampled_from([None] * 5 + ["header", "width", "number", "covariance", "line"]))
    delimiter = draw(DELIMITER_TEXTS)
    header = ["x", "y", "z"] + draw(st.sampled_from([[], list(COV_COLUMNS)]))
    header += draw(st.lists(st.sampled_from(EXTRA_NAMES), max_size=3, unique=True))
    draw(st.randoms(use_true_random=False)).shuffle(header)
    if defect == "header":
        header = draw(st.lists(st.sampled_from(NAMES + EXTRA_NAMES), min_size=1, max_size=8))
    trailing = draw(st.sampled_from([delimiter, delimiter * 2]))
    station = st.sampled_from(["A", "B", "C", "D", "E", "F", "G", "H", "A B", '"q;q"', "é", "1", "long name"])
    n = draw(st.integers(3, 8) if defect != "width" else st.integers(0, 8))
    broken_row = draw(st.integers(0, max(n - 1, 0)))
    rows = []
    for r in range(n):
        width = len(header) + (draw(st.sampled_from([-1, 1, 2])) if defect == "width" and r == broken_row else 0)
        fields = []
        for name in header[:max(width, 0)]:
            key = name.strip().lower()
            here = r == broken_row and draw(st.booleans())
            if key in COV_COLUMNS:
                bad = defect == "covariance" and here
                valid = ["1", "2", "0.5"] if key in ("cxx", "cyy", "czz") else ["0", "1e-3", "0.1", "-0.2"]
                fields.append(draw(st.sampled_from(["-1", "1e300", "x", ""] if bad else valid)))
            elif key in ("x", "y", "z"):
                fields.append(draw(NUMBER_TEXT if defect == "number" and here else st.floats(-1e3, 1e3).map(repr)))
            else:
                fields.append(draw(station))
        fields += [draw(NUMBER_TEXT) for _ in range(max(width - len(header), 0))]
        rows.append(delimited_line(draw, fields, delimiter, trailing))
    lines = [delimited_line(draw, header, delimiter, trailing)] + rows
    if defect == "line" or draw(st.booleans()):
        stray = ["# comment", "", "  "] + (['"open', "1,2", "x;y;z", "\x0b"] if defect == "line" else [])
        lines.insert(draw(st.integers(0, len(lines))), draw(st.sampled_from(stray)))
    return (draw(NEWLINES).join(lines) + "\n").encode("utf-8")


@st.composite
def file_pairs(draw):
    """Two point files of the same points (with noise) under a similarity, each in its own layout:
    delimiter, extra columns, covariances or not, ids (rows shuffled) or not."""
    n = draw(st.integers(3, 8))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    src = rng.normal(size=(n, 3)) * 10
    T = sim3fit.Similarity.from_rotvec(rng.normal(size=3), rng.normal(size=3) * 100, float(rng.uniform(0.5, 2)))
    dst = T.apply(src) + rng.normal(size=(n, 3)) * draw(st.sampled_from([0.0, 1e-3, 0.1]))
    ids = draw(st.booleans())
    id_name = draw(st.sampled_from(["id", "station"]))
    out = []
    for points in (src, dst):
        delimiter = draw(DELIMITER_TEXTS)
        header = ["x", "y", "z"] + (list(COV_COLUMNS) if draw(st.booleans()) else [])
        header += draw(st.lists(st.sampled_from(["name", "sigma", "epoch", ""]), max_size=2, unique=True))
        if ids:
            header.append(id_name)
        draw(st.randoms(use_true_random=False)).shuffle(header)
        order = draw(st.permutations(range(n))) if ids else range(n)
        cov = draw(st.sampled_from(["1e-4", "0", "1", "2e-6"]))
        rows = []
        for k in order:
            value = {"x": repr(float(points[k, 0])), "y": repr(float(points[k, 1])), "z": repr(float(points[k, 2])),
                     id_name: f"P{k}", "cxx": cov, "cyy": cov, "czz": cov}
            rows.append(delimiter.join(value.get(h, "0" if h in COV_COLUMNS else "n/a") for h in header))
        trailing = draw(st.sampled_from(["", delimiter]))
        out.append(("\n".join([delimiter.join(header)] + rows) + trailing + "\n").encode())
    return out


def check_reader_error(exc, path):
    text = str(exc)
    assert "\n" not in text
    assert text.startswith(path) or text.startswith(("delimiter must be", "id_column must")), text


@FUZZ
@given(st.one_of(delimited_texts(), FILE_BYTES), DELIMITER_ARGUMENTS, ID_COLUMN_ARGUMENTS)
def test_reader_options_raise_only_value_errors(content, delimiter, id_column):
    with files(content) as (path,):
        try:
            ps = read_points_csv(path, delimiter=delimiter, id_column=id_column)
        except ValueError as exc:
            check_reader_error(exc, path)
            return
        assert_point_set(ps)
        if id_column not in (None, ""):
            assert ps.ids is not None and ps.id_column.lower() == id_column.strip().lower()


@FUZZ
@given(delimited_texts(), DELIMITER_ARGUMENTS)
def test_written_like_its_input_a_file_reads_back_the_same(content, delimiter):
    from sim3fit.io import write_points_csv

    with files(content) as (path,):
        try:
            ps = read_points_csv(path, delimiter=delimiter)
        except ValueError:
            return
        out = path + ".out"
        write_points_csv(out, ps.points, ps.cov, ps.ids, like=ps)
        back = read_points_csv(out)
    assert back.delimiter == ps.delimiter and back.columns == ps.columns and back.ids == ps.ids
    assert back.ignored_columns == ps.ignored_columns
    np.testing.assert_array_equal(back.points, ps.points)
    assert (back.cov is None) == (ps.cov is None)
    if ps.cov is not None:
        np.testing.assert_array_equal(back.cov, ps.cov)
    if ps.delimiter != " ":  # blank-separated files turn tabs inside fields into spaces
        assert back.ignored_values == ps.ignored_values


# --- the command line ------------------------------------------------------------------------


def run_cli(args):
    """main(args) with stdout/stderr captured; also returns the warnings that escaped it (each
    would be extra lines on a real terminal's stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
            warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code = main(args)
    return code, out.getvalue(), err.getvalue(), caught


def escaped(caught):
    # numpy's overflow RuntimeWarnings from the covariance check of huge covariances do escape
    # (test_cli_prints_no_numpy_warnings, xfail); anything else escaping is a new bug
    return [w for w in caught if not (issubclass(w.category, RuntimeWarning) and "overflow" in str(w.message))]


@st.composite
def point_files(draw):
    """Mostly valid point files with awkward numbers: huge, tiny, repeated, few rows."""
    n = draw(st.integers(1, 8))
    value = st.one_of(st.floats(-1e3, 1e3), st.sampled_from([0.0, 1e308, -1e308, 1e-308, 5e-324, 1e154, 1e-160]),
                      st.floats(allow_nan=False, allow_infinity=False))
    rows = draw(st.lists(st.tuples(value, value, value), min_size=n, max_size=n))
    with_cov = draw(st.booleans())
    header = "x,y,z" + (",cxx,cxy,cxz,cyy,cyz,czz" if with_cov else "")
    # (denormal covariances, 1e-320, are left to test_denormal_covariances_give_no_nan: a known bug)
    cov = draw(st.sampled_from(["1,0,0,1,0,1", "0,0,0,0,0,0", "1e-300,0,0,1e-300,0,1e-300", "1e300,0,0,1e300,0,1e300",
                                "1,0.5,0,1,0,1", "2,1,1,2,1,2"]))
    lines = [header] + [",".join(repr(v) for v in r) + ("," + cov if with_cov else "") for r in rows]
    return ("\n".join(lines) + "\n").encode()


FIT_OPTIONS = st.lists(st.sampled_from(["--rigid", "--json", "--allow-unmatched", "--method=isotropic",
                                        "--method=ml-rotation", "--max-iter=3", "--exact=src", "--exact=dst",
                                        "--residuals", "--delimiter=semicolon", "--delimiter=whitespace",
                                        "--id-column=station"]), max_size=4, unique=True)


@FUZZ
@given(st.one_of(file_pairs(), st.tuples(st.one_of(point_files(), FILE_BYTES, delimited_texts()),
                                         st.one_of(point_files(), FILE_BYTES, delimited_texts()))),
       FIT_OPTIONS)
def test_cli_exit_codes_and_messages(pair, options):
    a, b = pair
    with files(a, b) as (pa, pb):
        code, out, err, caught = run_cli(["fit", pa, pb, *options])
    assert code in (0, 1, 2), (code, err)
    assert not escaped(caught), [str(w.message) for w in caught]
    assert "Traceback" not in err and "Traceback" not in out
    lines = err.splitlines()
    assert all(line.startswith("sim3fit") for line in lines), err
    if code == 2:
        assert len(lines) == 1 and out == "", err  # bad input: one line, nothing else
    if code == 0:
        assert all(line.startswith("sim3fit: warning: ") for line in lines), err
        # success never shows NaN (JSON writes NaN as NaN, the table as nan); ids and the names of
        # ignored columns are the files' own text
        if "--json" in options:
            d = json.loads(out)
            numbers = [d["cost"], d["s"], *d["t"], *np.ravel(d["R"]), *np.ravel(d["covariance"])]
            numbers += [v for r in d.get("residuals", []) for v in (*r["e"], r["norm"])]
            assert not np.isnan(np.array(numbers, dtype=float)).any(), out
        else:
            numeric = [line for line in out.splitlines() if not line.startswith(("note", "unmatched"))]
            assert "nan" not in "\n".join(numeric).lower(), out
    if code == 1:
        assert lines and (lines[-1].startswith("sim3fit: the fit did not converge: ")
                          or lines[-1].startswith("sim3fit: degenerate geometry: ")), err


def mostly(draw, k=7):
    """True k times out of k + 1 (hypothesis draws small integers far more often than others)."""
    return draw(st.sampled_from([True] * k + [False]))


@st.composite
def transform_texts(draw):
    """JSON that looks more or less like `sim3fit fit --json`: R, t, s of any type and shape."""
    if not mostly(draw):
        return draw(st.one_of(st.binary(max_size=200), st.text(max_size=100).map(str.encode)))
    number = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**400, 10**400),
                       st.sampled_from([0, 1, -1, 0.5, 1e308]))
    anything = st.recursive(st.one_of(number, st.none(), st.booleans(), st.text(max_size=4)),
                            lambda inner: st.lists(inner, max_size=4), max_leaves=12)
    rotation = sim3fit.Similarity.from_rotvec(draw(st.lists(st.floats(-3, 3), min_size=3, max_size=3)), np.zeros(3)).R
    obj = {}
    # each of R, t, s: mostly present and valid, sometimes missing, sometimes anything
    if mostly(draw):
        obj["R"] = rotation.tolist() if mostly(draw, 3) else draw(anything)
    if mostly(draw):
        obj["t"] = draw(st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3)) if mostly(draw, 3) else draw(anything)
    if mostly(draw):
        obj["s"] = draw(st.floats(1e-3, 1e3)) if mostly(draw, 3) else draw(st.one_of(number, anything))
    text = json.dumps(obj if mostly(draw) else list(obj.values()))
    if not mostly(draw):
        text = text[:draw(st.integers(0, len(text)))]
    return text.encode("utf-8")


@FUZZ
@given(transform_texts(), st.one_of(point_files(), delimited_texts(), delimited_texts(), FILE_BYTES),
       st.lists(st.sampled_from(["--inverse", "--delimiter=tab", "--id-column=station"]), max_size=2, unique=True))
def test_cli_apply_exit_codes_and_messages(transform, points, options):
    with files(transform, points) as (pt, pp):
        code, out, err, caught = run_cli(["apply", pt, pp, *options])
    assert code in (0, 2), (code, err)
    assert not escaped(caught), [str(w.message) for w in caught]
    assert "Traceback" not in err and "Traceback" not in out
    if code == 2:
        assert len(err.splitlines()) == 1 and err.startswith("sim3fit") and out == "", err
    else:
        assert err == "" and out.count("\n") >= 2


# --- fit_similarity's arguments -----------------------------------------------------------------

FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([1e308, -1e308, 1e-308, 5e-324, 0.0]),
                   st.floats(-10, 10))


# The batch's compiled kernel misbehaves when sums of squares of the coordinates overflow
# (|x| ≳ 1e154): test_batch_overflow_is_reported, a known bug. Its fuzz stays below that.
MODERATE = st.one_of(st.floats(-1e150, 1e150), st.sampled_from([np.nan, np.inf, -np.inf, 1e-308, 5e-324, 0.0]),
                     st.floats(-10, 10))


@st.composite
def arrays(draw, base_shape, floats=FLOATS):
    """Something array-like: mostly the right shape, sometimes not; various dtypes and containers."""
    shape = draw(st.one_of(st.just(base_shape), st.lists(st.integers(0, 5), max_size=4).map(tuple)))
    size = int(np.prod(shape)) if shape else 1
    if size > 200:
        shape, size = base_shape, int(np.prod(base_shape))
    kind = draw(st.sampled_from(["float64", "float64", "float32", "int", "bool", "complex", "object", "str", "list", "ragged", "none"]))
    if kind == "none":
        return None
    values = np.array(draw(st.lists(floats, min_size=size, max_size=size)), dtype=float).reshape(shape)
    if kind == "float32":
        with np.errstate(over="ignore"):
            return values.astype(np.float32)
    if kind == "int":
        return np.nan_to_num(values, nan=0, posinf=1e6, neginf=-1e6).clip(-1e6, 1e6).astype(int)
    if kind == "bool":
        return values > 0
    if kind == "complex":
        return values + 1j * draw(st.floats(-1, 1))
    if kind == "object":
        return values.astype(object)
    if kind == "str":
        return values.astype(str)
    if kind == "list":
        return values.tolist()
    return [[1.0, 2.0, 3.0], [1.0, 2.0], [3.0]]


def assert_sane(f):
    for v in (f.R, f.t, f.s):
        assert np.all(np.isfinite(v)), f
    assert abs(np.linalg.det(f.R) - 1.0) < 1e-9
    assert not np.isnan(f.covariance).any() and not np.isnan(f.covariance_apriori).any()
    if not np.isfinite(f.cost):
        # documented: the LM reports a non-finite J at the start as such
        assert not f.converged and "not finite" in f.message, f


@FUZZ
@given(arrays((6, 3)), arrays((6, 3)), arrays((6, 3, 3)), arrays((3, 3)),
       st.sampled_from(["ml", "ml", "isotropic", "ml-rotation"]), st.booleans())
def test_fit_similarity_arguments(src, dst, src_cov, dst_cov, method, rigid):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # GeometryWarning and numpy's overflow notes are allowed
        try:
            f = sim3fit.fit_similarity(src, dst, src_cov, dst_cov, method=method, parameters="rigid" if rigid else "similarity")
        except ValueError:
            return
    assert_sane(f)


@FUZZ
@given(st.data())
def test_fit_similarity_near_valid_data(data):
    # valid shapes, values from the awkward end: offsets, magnitudes 1e-160..1e154, repeated
    # points, covariances that are zero, tiny or huge
    from sim3fit.problems import random_problem

    seed = data.draw(st.integers(0, 2**32 - 1))
    n = data.draw(st.integers(3, 10))
    # (magnitudes ≳ 1e150 overflow: test_closed_form_overflow_gives_no_nan, a known bug)
    mag = 10.0 ** data.draw(st.sampled_from([-160, -100, -20, 0, 20, 100, 140]))
    p = random_problem(seed, n=n, noise=0.01)
    src, dst = p.src * mag, p.dst * mag
    if data.draw(st.booleans()):
        src[1:] = src[0] if data.draw(st.booleans()) else src[1:]
    # (denormal scales, 1e-320: test_denormal_covariances_give_no_nan, a known bug)
    cov_scale = 10.0 ** data.draw(st.sampled_from([-300, -150, -20, 0, 20, 150, 300]))
    Vs = p.src_cov * cov_scale if data.draw(st.booleans()) else None
    Vd = p.dst_cov * cov_scale if data.draw(st.booleans()) else np.zeros((3, 3))
    method = data.draw(st.sampled_from(["ml", "isotropic", "ml-rotation"]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            f = sim3fit.fit_similarity(src, dst, Vs, Vd, method=method)
        except ValueError:
            return
    assert_sane(f)


@FUZZ
@given(arrays((4, 5, 3), MODERATE), arrays((4, 5, 3), MODERATE),
       st.one_of(st.none(), arrays((4, 5, 3, 3), MODERATE), arrays((3, 3), MODERATE)),
       st.sampled_from(["ml", "isotropic"]))
def test_batch_arguments(src, dst, cov, method):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            r = sim3fit.fit_similarity_batch(src, dst, cov, cov, method=method)
        except ValueError:
            return
    # documented: per-problem failures are NaN-free placeholders
    assert np.isfinite(r.R).all() and np.isfinite(r.t).all() and np.isfinite(r.s).all()
    assert not np.isnan(r.cost).any() and not np.isnan(r.covariance).any()
    assert set(np.unique(r.status)) <= {0, 1, 2, 3, 4, 5, 10, 11}
    assert all(isinstance(m, str) and m for m in r.message)


def test_cli_rejects_out_of_range_covariances_in_one_line(tmp_path):
    """(Was: numpy's RuntimeWarnings on stderr for a covariance of 1e300.) Covariances beyond
    float64's safe range are a bad input: one line, exit 2, no warnings."""
    import subprocess
    import sys
    from pathlib import Path

    corpus = Path(__file__).parent / "corpus"
    lines = (corpus / "good_dst.csv").read_text().splitlines()
    big = tmp_path / "big_cov.csv"
    big.write_text("\n".join(["x,y,z," + ",".join(COV_COLUMNS)] + [r + ",1e300,0,0,1e300,0,1e300" for r in lines[1:]]) + "\n")
    proc = subprocess.run([sys.executable, "-m", "sim3fit.cli", "fit", str(corpus / "good_src.csv"), str(big)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "outside [1e-150, 1e+150]" in proc.stderr, proc.stderr


def test_large_non_psd_covariance_is_rejected():
    """(Was: the minors overflowed to NaN and a non-PSD matrix of 1e200 passed.) The minors are
    now taken of the matrix scaled to unit size; beyond 1e150 the size itself is rejected."""
    from sim3fit._validate import as_covariances

    C = np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # eigenvalue -1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match=r"src_cov\[0\] is not positive semi-definite"):
            as_covariances(C * 1e140, "src_cov", 6)
        with pytest.raises(ValueError, match=r"src_cov\[0\] has entries outside"):
            as_covariances(C * 1e200, "src_cov", 6)
        for method in ("ml", "isotropic"):
            with pytest.raises(ValueError, match=r"src_cov\[0\] is not positive semi-definite"):
                sim3fit.fit_similarity(np.eye(3) * 5 + np.arange(9).reshape(3, 3), np.eye(3), C * 1e140,
                                       np.eye(3), method=method)


@pytest.mark.parametrize("method", ["ml", "isotropic", "ml-rotation"])
def test_denormal_covariances_are_rejected(method):
    """(Was: W overflowed and 'isotropic' returned converged=True with a NaN cost.)"""
    from sim3fit.problems import random_problem

    p = random_problem(0, n=3, noise=0.01)
    with pytest.raises(ValueError, match=r"src_cov\[0\] has entries outside \[1e-150, 1e\+150\]"):
        sim3fit.fit_similarity(p.src, p.dst, p.src_cov * 1e-320, np.zeros((3, 3)), method=method)


@pytest.mark.parametrize("method", ["ml", "isotropic", "ml-rotation"])
def test_huge_coordinates_are_rejected(method):
    """(Was: Method 1 at 1e154 returned converged=True with a NaN covariance.)"""
    from sim3fit.problems import random_problem

    p = random_problem(0, n=3, noise=0.01)
    with pytest.raises(ValueError, match=r"src has coordinates of magnitude .* > 1e\+150"):
        sim3fit.fit_similarity(p.src * 1e154, p.dst * 1e154, np.eye(3), np.zeros((3, 3)), method=method)


def test_batch_overflow_is_reported_per_problem():
    """(Was: SystemError, or status 0 with a non-rotation R, near ±1e308.)"""
    src = np.array([[1.9928662403478299, 1e308, 1.2297518927508762],
                    [8.457470697772823, -1e308, -1e308],
                    [3.250624394712925e16, -1e308, 5e-324],
                    [9.999999999999998, -6.082335972473229, 6.4889405707718424e16],
                    [5e-324, 1.7976931348623157e308, -3.2427257282858304]])
    dst = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 2, 3]])
    good = np.array([[0.0, 0, 0], [2, 0, 0], [0, 2, 0], [0, 0, 2], [2, 4, 6]])
    for _ in range(2):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            r = sim3fit.fit_similarity_batch(np.stack([src, good]), np.stack([dst, dst]))
        assert r.status[0] == sim3fit.batch.BAD_INPUT and "magnitude" in r.message[0]
        assert r.converged[1] and abs(r.s[1] - 0.5) < 1e-12
        assert np.isfinite(r.R).all() and np.isfinite(r.t).all() and not np.isnan(r.cost).any()


def test_batch_never_returns_nan_cost():
    """(Was: status 4 with a NaN cost for denormal covariances.) Now a per-problem bad input."""
    from sim3fit.problems import random_problem

    p = random_problem(0, n=6, noise=0.01)
    r = sim3fit.fit_similarity_batch(p.src[None], p.dst[None], p.src_cov[None] * 1e-320, p.dst_cov[None] * 1e-320)
    assert not r.converged[0]
    assert not math.isnan(r.cost[0]) and not np.isnan(r.covariance).any()
    assert r.status[0] == sim3fit.batch.BAD_INPUT and "outside" in r.message[0]
