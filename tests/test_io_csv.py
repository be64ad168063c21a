"""The fast CSV reader (numpy's parser over plain blocks of rows) against the exact row-by-row
reader it falls back to: the same PointSet or the same message for any file; what a large file's
errors say and how much of the file the exact reader re-reads; the array-backed sequences of a
PointSet; matching by id against a dictionary.

The exact reader is the reference: it is the reader the corpus and fuzz tests (test_corpus.py,
test_fuzz.py) were written against, row by row with the csv module and float().
"""

from __future__ import annotations

import gc
import io
import os
import tempfile
from contextlib import contextmanager
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import sim3fit.io._csv as csv_reader
import sim3fit.io._csv_exact as exact_reader
import sim3fit.io._csv_fast as fast_reader
import sim3fit.io._pointset as pointset
from sim3fit.io import ColumnView, PointSet, RowsView, match_points, pair_rows, read_points_csv
from sim3fit.io import COV_COLUMNS
from test_fuzz import FILE_BYTES, csv_texts, delimited_texts

DIFFERENTIAL = settings(max_examples=120, deadline=None, derandomize=True,
                        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@contextmanager
def named_files(*named):
    """Paths of files (name, bytes) written in a temporary folder."""
    with tempfile.TemporaryDirectory() as d:
        paths = [os.path.join(d, name) for name, _ in named]
        for path, (_, data) in zip(paths, named):
            with open(path, "wb") as f:
                f.write(data)
        yield paths


@contextmanager
def a_file(data, name="f.csv"):
    with named_files((name, data)) as (path,):
        yield path


def outcome(path, fast, **options):
    """('ok', PointSet) or ('error', message) of one reader."""
    try:
        return "ok", csv_reader._read_csv(path, options.get("delimiter"), options.get("id_column"), fast=fast)
    except ValueError as exc:
        return "error", str(exc)


def assert_same_point_sets(a, b):
    assert a.points.tobytes() == b.points.tobytes() and a.points.shape == b.points.shape
    assert (a.cov is None) == (b.cov is None)
    if a.cov is not None:
        assert a.cov.tobytes() == b.cov.tobytes()
    for field in ("ids", "lines", "columns", "id_column", "ignored_columns", "ignored_values", "delimiter", "source"):
        assert getattr(a, field) == getattr(b, field), field


def assert_readers_agree(data, block_bytes, **options):
    with a_file(data) as path, mock.patch.object(fast_reader, "_BLOCK_BYTES", block_bytes):
        fast, exact = outcome(path, True, **options), outcome(path, False, **options)
    assert fast[0] == exact[0], (fast, exact)
    if fast[0] == "error":
        assert fast[1] == exact[1]
    else:
        assert_same_point_sets(fast[1], exact[1])
    return fast


# blocks of one line, of a few lines, and of the default megabyte: every cut between blocks
BLOCK_BYTES = st.sampled_from([1, 9, 40, 1 << 20])


# characters that are blanks, line ends or delimiters to one reader or another
WEIRD = " \t\r\x0b\x0c\x1c\x1f\x7f\x85\xa0\u2028\u3000\ufeff#,;.e+-019_é١"


@st.composite
def many_rows(draw):
    """Longer files of mostly plain rows, with the odd line that is not: a comment, a blank
    line, a bad number, an empty id, a trailing delimiter, padded fields, quotes, CRLF."""
    delimiter = draw(st.sampled_from([",", ";", "\t", " "]))
    header = ["x", "y", "z"] + draw(st.sampled_from([[], ["id"], ["id", *COV_COLUMNS], ["name"], list(COV_COLUMNS)]))
    draw(st.randoms(use_true_random=False)).shuffle(header)
    newline = draw(st.sampled_from(["\n", "\r\n"]))
    n = draw(st.integers(1, 60))
    odd = st.one_of(st.sampled_from(["# note", "", "   ", "1,2", "nan", "1_000", "", "é", "x", '"q"', "\x0b", "1e400",
                                     "trailing", "pad", "P1", "\xa0", "quote", "quote", "quote"]),
                    st.text(alphabet=WEIRD, max_size=5))
    rows = []
    for r in range(n):
        fields = []
        for name in header:
            if name == "id":
                fields.append(f"P{r}")
            elif name == "name":
                fields.append(draw(st.sampled_from(["a", "é", "b c" if delimiter != " " else "bc", "#1"])))
            elif name in ("cxx", "cyy", "czz"):
                fields.append("1")
            elif name in COV_COLUMNS:
                fields.append("0")
            else:
                fields.append(repr(draw(st.floats(-1e6, 1e6))))
        line = delimiter.join(fields)
        if draw(st.integers(0, 9)) == 0:
            kind = draw(odd)
            k = draw(st.integers(0, len(fields) - 1))
            if kind == "trailing":
                line += delimiter * draw(st.integers(1, 3))
            elif kind == "quote":  # quoted as spreadsheets write it, or in one of the ways they do not
                quoting = draw(st.sampled_from(['"{}"', '"{}"', ' "{}"', '"{}" ', '"#{}"', '"{}\nx"', '"{}',
                                                '"a""{}"', '"{},1"', 'a"{}"']))
                fields[k] = quoting.format(fields[k])
                line = delimiter.join(fields)
            elif kind == "pad":
                line = " " + line.replace(delimiter, " " + delimiter + " ") + " "
            elif kind.startswith("#") or kind.strip() == "" and kind:
                rows.append(kind)
            else:
                fields[k] = kind
                line = delimiter.join(fields)
        rows.append(line)
    text = newline.join([delimiter.join(header)] + rows) + draw(st.sampled_from(["", newline]))
    return text.encode("utf-8")


@DIFFERENTIAL
@given(st.one_of(many_rows(), delimited_texts(), FILE_BYTES, csv_texts().map(str.encode)), BLOCK_BYTES,
       st.sampled_from([None, None, "auto", "comma", "semicolon", "whitespace", "tab"]),
       st.sampled_from([None, None, "id", "name"]))
def test_the_fast_reader_gives_what_the_exact_reader_gives(data, block_bytes, delimiter, id_column):
    # the same PointSet (bit for bit), or the same message, whatever the file and options
    assert_readers_agree(data, block_bytes, delimiter=delimiter, id_column=id_column)


@pytest.mark.parametrize("first", ['#x', ' #x', '"#x"', '" #x"', '\xa0#x', '"\xa0#x"', '\u3000#x', '\u2028 #x'])
def test_rows_the_exact_reader_takes_for_comments(first):
    # the first field, unquoted and stripped (of Unicode blanks too), starts with #: a comment
    data = f"name,x,y,z\na,1,2,3\n{first},4,5,6\nb,7,8,9\n".encode()
    outcome = assert_readers_agree(data, 1 << 20)
    assert outcome[0] == "ok" and outcome[1].lines == (2, 4)


@pytest.mark.parametrize("late", ["1,2," + "3" * 200_000, '4,5,"6', '"7\n8",9,10', '11,"12"x,13'])
@pytest.mark.parametrize("early", ["1,two,3", "x,y", "1,2,3"])
def test_the_csv_module_s_errors_come_first_as_in_the_exact_reader(early, late):
    # a bad row early, a long field or a quote the csv module reads apart late: each reader says
    # what the exact reader says (the csv module's error first), whatever the blocks
    rows = ["x,y,z"] + [f"{k},0,0" for k in range(300)]
    rows[5] = early
    rows[250] = late
    for block_bytes in (64, 1 << 20):
        assert_readers_agree(("\n".join(rows) + "\n").encode(), block_bytes)
    rows[0] = "x,y,w"  # a header error first
    assert_readers_agree(("\n".join(rows) + "\n").encode(), 64)


def test_plain_files_do_not_go_through_the_exact_reader():
    # a plain file with ids, covariances and an ignored column: numpy's parser throughout
    rng = np.random.default_rng(1)
    rows = "".join(f"P{k},{x!r},{y!r},{z!r},1,0,0,2,0,3,note {k}\n" for k, (x, y, z) in enumerate(rng.normal(size=(500, 3)).tolist()))
    data = ("id,x,y,z," + ",".join(COV_COLUMNS) + ",name\n# a comment\n\n" + rows).encode()
    with a_file(data) as path, mock.patch.object(fast_reader, "_BLOCK_BYTES", 2000), \
            mock.patch.object(exact_reader, "_convert_records", side_effect=AssertionError("exact reader used")):
        ps = read_points_csv(path)
    assert len(ps) == 500 and ps.lines[0] == 4 and ps.ids[499] == "P499" and ps.ignored_values[7] == ("note 7",)
    assert ps.cov[3].tolist() == [[1, 0, 0], [0, 2, 0], [0, 0, 3]]


# --- a large file: positions of its errors, and how much the exact reader re-reads ----------------

ROWS = 80_000  # about 3 MB: three blocks


@pytest.fixture(scope="module")
def large_file_lines():
    rng = np.random.default_rng(0)
    values = rng.normal(size=(ROWS, 3)) * 1000
    out = io.BytesIO()
    np.savetxt(out, values, fmt="%.6f", delimiter=",")
    body = out.getvalue().decode().splitlines()
    return ["id,x,y,z"] + [f"S{k},{line}" for k, line in enumerate(body)]


def read_lines(lines, exact_rows=None):
    """read_points_csv of the lines; exact_rows, a list, gets the rows the exact reader read."""
    with a_file(("\n".join(lines) + "\n").encode()) as path:
        if exact_rows is None:
            return read_points_csv(path)
        real = exact_reader._convert_records

        def counting(path_, records, layout):
            records = list(records)
            exact_rows.append(len(records))
            return real(path_, records, layout)

        with mock.patch.object(exact_reader, "_convert_records", counting):
            return read_points_csv(path)


@pytest.mark.parametrize("row,edit,message", [
    (72_000, lambda f: [f[0], f[1], "1.5x", f[3]], r"line 72002, column y: '1\.5x' is not a number$"),
    (79_999, lambda f: [f[0], f[1], f[2], "inf"], r"line 80001, column z: 'inf' is not finite$"),
    (60_000, lambda f: ["", *f[1:]], r"line 60002, column id: empty id$"),
    (50_000, lambda f: [f[0], f[1], f[2]], r"line 50002: 3 fields, but the header has 4$"),
    (70_000, lambda f: ["S3", *f[1:]], r"line 70002: duplicate id 'S3' \(first on line 5\)$"),
])
def test_an_error_deep_in_a_large_file_names_its_line_and_column(large_file_lines, row, edit, message):
    lines = list(large_file_lines)
    lines[row + 1] = ",".join(edit(lines[row + 1].split(",")))
    exact_rows = []
    with pytest.raises(ValueError, match=message):
        read_lines(lines, exact_rows)
    # the exact reader re-read the failing block only (about 30 000 rows), not the file
    assert sum(exact_rows) < ROWS / 2, exact_rows


def test_a_large_file_with_comments_and_a_covariance_defect(large_file_lines):
    lines = ["id,x,y,z," + ",".join(COV_COLUMNS)] + [line + ",1,0,0,1,0,1" for line in large_file_lines[1:]]
    lines.insert(40_000, "# a comment in the middle")
    lines.insert(40_001, "")
    lines[75_000] = lines[75_000][: -len("1,0,0,1,0,1")] + "1,2,0,1,0,1"  # eigenvalues -1, 1, 3
    with pytest.raises(ValueError, match=r"line 75001: covariance cxx\.\.czz is not positive semi-definite"):
        read_lines(lines)
    lines[75_000] = lines[75_000][: -len("1,2,0,1,0,1")] + "1,0,0,1,0,1"
    exact_rows = []
    ps = read_lines(lines, exact_rows)
    assert exact_rows == [] and len(ps) == ROWS and ps.cov.shape == (ROWS, 3, 3)
    assert ps.lines[39_998] == 40_000 and ps.lines[39_999] == 40_003  # the comment and blank line counted
    assert ps.ids.index("S70000") == 70_000


def test_no_python_object_per_row(large_file_lines):
    lines = [large_file_lines[0] + ",name"] + [line + f",n{k}" for k, line in enumerate(large_file_lines[1:50_001])]
    gc.collect()
    before = len(gc.get_objects())
    ps = read_lines(lines)
    after = len(gc.get_objects())
    assert len(ps) == 50_000 and after - before < 1000, after - before
    assert isinstance(ps.ids.array, np.ndarray) and isinstance(ps.lines.array, np.ndarray)
    assert ps.ignored_values.column(0).shape == (50_000,) and ps.ignored_values[49_999] == ("n49999",)


# --- the sequences of a PointSet --------------------------------------------------------------------


def test_column_and_rows_views_behave_as_the_tuples_they_stand_for():
    ids = ColumnView(np.array(["a", "b", "c"]))
    assert ids == ("a", "b", "c") and ("a", "b", "c") == ids and ids == ["a", "b", "c"] and ids != ("a", "b")
    assert list(ids) == ["a", "b", "c"] and type(ids[0]) is str and ids[-1] == "c" and ids[1:] == ("b", "c")
    assert ids.index("c") == 2 and "b" in ids and "z" not in ids and 3 not in ids
    assert ids[:2] + ("q",) == ("a", "b", "q") and ["q"] + ids == ("q", "a", "b", "c")  # concatenates as a tuple
    with pytest.raises(ValueError):
        ids.index("z")
    with pytest.raises(ValueError):
        ids.array[0] = "z"  # read-only
    lines = ColumnView(np.array([2, 4, 5]))
    assert lines == (2, 4, 5) and type(lines[np.int64(1)]) is int and lines.index(5) == 2
    rows = RowsView([np.array(["x", "y"]), np.array(["1", "2"])], 2)
    assert rows == (("x", "1"), ("y", "2")) and rows[1] == ("y", "2") and list(rows) == [("x", "1"), ("y", "2")]
    assert RowsView([], 2) == ((), ()) and len(RowsView([], 2)) == 2
    with pytest.raises(TypeError):
        hash(ids)


def test_a_point_set_made_in_memory_takes_tuples():
    ps = PointSet(np.zeros((2, 3)), None, ("p", "q"), lines=(3, 9), ignored_columns=("name",),
                  ignored_values=(("one",), ("two",)))
    assert isinstance(ps.ids, ColumnView) and ps.ids == ("p", "q") and ps.line_of(1) == 9
    assert ps.ignored_values == (("one",), ("two",))


# --- matching by id --------------------------------------------------------------------------------


def matched_by_dict(ids_a, ids_b):
    index_b = {ident: k for k, ident in enumerate(ids_b)}
    pairs = [(k, index_b[ident]) for k, ident in enumerate(ids_a) if ident in index_b]
    return [p[0] for p in pairs], [p[1] for p in pairs]


_IDS = st.text(alphabet=st.characters(blacklist_characters="\x00"), min_size=1, max_size=4)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.lists(_IDS, unique=True, max_size=30), st.lists(_IDS, unique=True, max_size=30), st.booleans())
def test_matching_by_id_equals_a_dictionary(ids_a, ids_b, weak_hash):
    # also with a hash that collides for every text of a length: then the texts decide
    a = PointSet(np.zeros((len(ids_a), 3)), None, tuple(ids_a), source="a")
    b = PointSet(np.zeros((len(ids_b), 3)), None, tuple(ids_b), source="b")
    weak = (lambda texts: np.array([len(t) for t in texts.tolist()], dtype=np.uint64)) if weak_hash else pointset._text_hashes
    with mock.patch.object(pointset, "_text_hashes", weak):
        rows_a, rows_b, ids, unmatched = pair_rows(a, b, allow_unmatched=True)
    expected_a, expected_b = matched_by_dict(ids_a, ids_b)
    assert rows_a.tolist() == expected_a and rows_b.tolist() == expected_b
    assert ids == tuple(ids_a[k] for k in expected_a)
    assert len(unmatched) == len(ids_a) + len(ids_b) - 2 * len(expected_a)


def test_matching_many_ids_in_another_order():
    n = 100_000
    rng = np.random.default_rng(3)
    ids = np.char.add("P", np.arange(n).astype(str))
    order = rng.permutation(n)
    a = PointSet(rng.normal(size=(n, 3)), None, ColumnView(ids), source="a")
    b = PointSet(a.points[order] * 2, None, ColumnView(ids[order][:-1]), source="b")  # one id only in a
    src, _, dst, _, common, unmatched = match_points(a, b, allow_unmatched=True)
    assert len(common) == n - 1 and unmatched == [f"{ids[order[-1]]} (only in a)"]
    np.testing.assert_array_equal(dst, src * 2)
    with pytest.raises(ValueError, match=r"^1 unmatched id\(s\): P\d+ \(only in a\); pass allow_unmatched=True"):
        match_points(a, b)


def test_ids_with_a_nul_character_are_refused():
    # numpy's text arrays would drop a trailing NUL and make 'p\x00' the id 'p'
    with pytest.raises(ValueError, match=r"^ids must not contain NUL characters, got 'p\\x00'"):
        PointSet(np.zeros((2, 3)), None, ("p\x00", "q"), source="mem")


def test_duplicate_ids_of_a_set_made_in_memory_are_refused():
    a = PointSet(np.zeros((3, 3)), None, ("p", "q", "p"), source="mem")
    with pytest.raises(ValueError, match=r"^mem: duplicate id 'p' \(rows 0 and 2\); ids must be unique"):
        match_points(a, a)
