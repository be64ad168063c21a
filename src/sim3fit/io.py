"""Point files: CSV, .npy and .npz in; CSV and JSON out.

CSV format (one point per row, a header row first):

* columns ``x, y, z`` (required), in any unit — the fit reports t in the destination's unit;
* an id column (any text, unique within the file): ``id`` if there is one, or the column named by
  ``id_column=``; with ids in both files the points are matched by id, otherwise by row order;
* optional covariance columns ``cxx, cxy, cxz, cyy, cyz, czz`` (all six or none), the upper
  triangle of each point's covariance, in the coordinates' unit squared;
* any other column (``name``, ``sigma``, ``epoch``, an unnamed index column, ...) is ignored and
  listed in ``PointSet.ignored_columns``;
* the delimiter is a comma, a semicolon, a tab or a run of blanks, found from the header line
  unless ``delimiter=`` names it; a delimiter at the end of a line does not start a column;
* lines starting with ``#`` and blank lines are ignored; header names are case-insensitive.

Every problem is a ValueError that starts with the file's name. Positions are counted the way an
editor shows them: ``line {n}`` is the 1-based line of the file (of a row's first line, if a quoted
field spans lines) and a column is named by its header, as written in the file.

Arrays, for data already held as numpy arrays (:func:`read_points` picks the reader by the file's
suffix):

* ``.npy`` (``np.save``): one (N, 3) array of real numbers (any float or integer dtype), the points;
* ``.npz`` (``np.savez`` / ``np.savez_compressed``): ``points`` (N, 3); optionally ``cov``
  (N, 3, 3), or the six (N,) arrays ``cxx, cxy, cxz, cyy, cyz, czz``; optionally ``ids`` (N,)
  strings or integers (or the array named by ``id_column=``); any other array is ignored and listed
  in ``PointSet.ignored_columns``. Names are case-insensitive.

Arrays of Python objects are refused (files are read with ``allow_pickle=False``). Positions in
their messages are 0-based rows, ``points[5]``, as numpy indexes them.

How the CSV reader is fast: the rows after the header are cut into blocks of whole lines (about
1 MB); a block whose rows all have the header's field count, and whose quotes (if any) each
enclose a whole field on one line, goes to numpy's C parser (``np.loadtxt``). A block that is not
so plain, that the parser refuses, or that holds a value that is not finite or an empty id, is
read by the exact row-by-row reader (``csv`` and the number grammar of ``_numbers``: what
``np.loadtxt`` reads too), which raises the precise message.
A file with other quotes after its header (a field spanning lines, a quote inside a field), bare
\r line ends or lines over 100 000 bytes is read by the exact reader throughout. Both readers
give the same result for every file (tests/test_io_csv.py checks it).
"""

from __future__ import annotations

import codecs
import csv
import io as _io
import json
import math
import operator
import os
import re
import tokenize
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._numbers import parse_number
from ._validate import ASYMMETRIC, DEFECT_MESSAGES, NOT_PSD, OUT_OF_RANGE, OptionError, covariance_defects, points_shape_message
from .transform import Similarity

__all__ = ["PointSet", "ColumnView", "RowsView", "read_points", "read_points_csv", "read_points_npy",
           "read_points_npz", "write_points_csv", "match_points", "write_json", "read_similarity_json",
           "COV_COLUMNS", "DELIMITERS", "COV_UNITS", "cov_unit_factor", "with_cov_unit"]

COORD_COLUMNS = ("x", "y", "z")
COV_COLUMNS = ("cxx", "cxy", "cxz", "cyy", "cyz", "czz")
# (row, column) of each covariance column in the 3x3 matrix
_COV_ENTRIES = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))

#: Accepted values of ``delimiter=`` (and of the CLI's ``--delimiter``): a name or the character
#: itself. None / "auto" detects it from the header line; "whitespace" (or " ") splits at runs of
#: spaces and tabs.
DELIMITERS = {"auto": None, "comma": ",", "semicolon": ";", "tab": "\t", "whitespace": " ",
              ",": ",", ";": ";", "\t": "\t", " ": " "}
# how the missing-column message names a delimiter: (what the header was split at, the other one)
_DELIMITER_WORDS = {",": ("commas", "a comma"), ";": ("semicolons", "a semicolon"), "\t": ("tabs", "a tab"),
                    " ": ("runs of blanks", "whitespace")}

# Texts (ids, ignored columns) are numpy string arrays: fixed-width unicode, quick to sort, take
# and compare, when the longest has at most _SHORT_TEXT characters; else numpy's variable-width
# StringDType (numpy 2), so that one long text does not widen every row. np.loadtxt reads texts
# as StringDType, with a new instance for every call: given one instance twice, it makes two
# arrays share its string arena, and freeing one corrupts the other (numpy 2.4, "MemoryError:
# Failed to load string").
_SHORT_TEXT = 64
try:
    from numpy.dtypes import StringDType as _text_dtype

    _strip, _str_len = np.strings.strip, np.strings.str_len
except ImportError:  # numpy < 2: fixed-width unicode only
    _text_dtype = lambda: np.str_  # noqa: E731
    _strip, _str_len = np.char.strip, np.char.str_len


def _width(texts):
    """The length of the longest text of a non-empty text array."""
    return texts.dtype.itemsize // 4 if texts.dtype.kind == "U" else int(_str_len(texts).max())


def _text_column(parts):
    """One text array from blocks of texts, fixed-width when short enough (see _SHORT_TEXT)."""
    parts = [p for p in parts if p.shape[0]] or [np.array([], dtype="U1")]
    longest = max(_width(p) for p in parts) if parts[0].shape[0] else 1
    if longest <= _SHORT_TEXT or not hasattr(np, "strings"):
        return np.concatenate([p if p.dtype.kind == "U" else p.astype(f"U{max(longest, 1)}") for p in parts])
    return np.concatenate([p.astype(_text_dtype()) for p in parts])


def _text_array(values):
    return _text_column([np.array(list(values) if not isinstance(values, np.ndarray) else values,
                                  dtype=_text_dtype()).reshape(-1)])


# A polynomial hash of the code points modulo 2**64, sum of c_k·B**k: zeros (the padding of
# fixed-width arrays) add nothing, so a text hashes alike in arrays of any width.
_HASH_BASE = 0x9E3779B97F4A7C15


def _text_hashes(texts):
    """A uint64 hash of every text of a 1-D text array: equal texts have equal hashes, and texts
    with equal hashes are compared before they are taken to be equal."""
    n = texts.shape[0]
    out = np.zeros(n, dtype=np.uint64)
    if n == 0:
        return out
    step = n if texts.dtype.kind == "U" else max(1, (1 << 22) // max(1, _width(texts)))
    term = np.empty(min(step, n), dtype=np.uint64)
    for lo in range(0, n, step):
        block = texts[lo:lo + step]
        if block.dtype.kind != "U":
            block = block.astype(f"U{max(1, _width(block))}")
        codes = np.ascontiguousarray(block).view(np.uint32).reshape(block.shape[0], -1)
        h, t = out[lo:lo + step], term[:block.shape[0]]
        power = 1
        for k in range(codes.shape[1]):
            np.multiply(codes[:, k], np.uint64(power), out=t, dtype=np.uint64)
            h += t
            power = power * _HASH_BASE % (1 << 64)
    return out


def _read_only(a):
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a


def _python_value(v):
    return v.item() if isinstance(v, np.generic) else v


class ColumnView(Sequence):
    """A read-only sequence over a 1-D numpy array, its items as Python values (str or int).

    ``PointSet.ids`` and ``PointSet.lines`` are ColumnViews: a million points hold one array, not
    a million Python objects, until items are asked for. A ColumnView is equal to a tuple or list
    of the same items; ``.array`` is the read-only array itself."""

    __slots__ = ("_array", "_hashes", "_first_duplicate")

    def __init__(self, array):
        a = np.asarray(array)
        if a.ndim != 1:
            raise ValueError(f"a ColumnView holds a 1-D array, got shape {a.shape}")
        self._array = _read_only(a)
        self._hashes = self._first_duplicate = None

    def _text_hashes(self):
        """The hashes of the texts (computed once): for finding duplicates and matching by id."""
        if self._hashes is None:
            self._hashes = _text_hashes(self._array)
        return self._hashes

    @property
    def array(self):
        return self._array

    def __len__(self):
        return self._array.shape[0]

    def __getitem__(self, i):
        if isinstance(i, slice):
            return ColumnView(self._array[i])
        return _python_value(self._array[operator.index(i)])

    def __iter__(self):
        a = self._array
        for k in range(0, a.shape[0], 1 << 16):
            yield from a[k:k + (1 << 16)].tolist()

    def __add__(self, other):  # concatenation as with the tuple it replaces
        if isinstance(other, (tuple, list, ColumnView)):
            return tuple(self) + tuple(other)
        return NotImplemented

    def __radd__(self, other):
        if isinstance(other, (tuple, list)):
            return tuple(other) + tuple(self)
        return NotImplemented

    def index(self, value, start=0, stop=None):
        a = self._array
        vectorised = (isinstance(value, str) and a.dtype.kind in "TU") or (
            isinstance(value, int) and not isinstance(value, bool) and a.dtype.kind in "iu")
        if not vectorised:
            return super().index(value, start, len(self) if stop is None else stop)
        span = range(len(self))[start:stop]
        hits = np.flatnonzero(a[span.start:span.stop] == value)
        if hits.size == 0:
            raise ValueError(f"{value!r} is not in the sequence")
        return span.start + int(hits[0])

    def __contains__(self, value):
        try:
            self.index(value)
        except ValueError:
            return False
        return True

    def __eq__(self, other):
        if isinstance(other, (ColumnView, tuple, list)):
            return len(self) == len(other) and all(a == b for a, b in zip(self, other))
        return NotImplemented

    __hash__ = None

    def __repr__(self):
        return f"ColumnView({self._array!r})"


class RowsView(Sequence):
    """A read-only sequence of per-row tuples over columns held as 1-D numpy arrays:
    ``PointSet.ignored_values``, row i being the texts of the ignored columns on that point's row.
    Equal to a tuple or list of the same tuples; ``.column(k)`` is the k-th column's array."""

    __slots__ = ("_columns", "_n")

    def __init__(self, columns, n):
        self._columns = tuple(_read_only(np.asarray(c)) for c in columns)
        if any(c.shape != (n,) for c in self._columns):
            raise ValueError(f"every column of a RowsView must have shape ({n},)")
        self._n = n

    @classmethod
    def from_rows(cls, rows, width):
        rows = list(rows)
        if any(len(r) != width for r in rows):
            raise ValueError(f"every row must have {width} values")
        return cls([_text_array([r[k] for r in rows]) for k in range(width)], len(rows))

    def column(self, k):
        return self._columns[k]

    def __len__(self):
        return self._n

    def __getitem__(self, i):
        if isinstance(i, slice):
            return RowsView([c[i] for c in self._columns], len(range(self._n)[i]))
        i = range(self._n)[operator.index(i)]
        return tuple(_python_value(c[i]) for c in self._columns)

    def __iter__(self):
        step = 1 << 16
        for k in range(0, self._n, step):
            cols = [c[k:k + step].tolist() for c in self._columns]
            if cols:
                yield from zip(*cols)
            else:
                yield from (() for _ in range(min(step, self._n - k)))

    def __eq__(self, other):
        if isinstance(other, (RowsView, tuple, list)):
            return len(self) == len(other) and all(tuple(a) == tuple(b) for a, b in zip(self, other))
        return NotImplemented

    __hash__ = None

    def __repr__(self):
        return f"RowsView({len(self._columns)} column(s) x {self._n} row(s))"


@dataclass(frozen=True, eq=False)
class PointSet:
    """Points read from a file: (N, 3) coordinates, optional (N, 3, 3) covariances and ids.

    What the reader also records, to report positions and to write the file back in its own
    layout: ``lines`` (the 1-based file line of each point), ``columns`` (the header's names as
    written), ``id_column`` (the name of the id column, as written), ``ignored_columns`` (the
    names of the columns that were not used, in file order; an unnamed column is ``""``),
    ``ignored_values`` (per point, the texts of those columns) and ``delimiter``
    (",", ";", "\\t" or " " for runs of blanks).

    ``ids`` and ``lines`` are :class:`ColumnView` s and ``ignored_values`` a :class:`RowsView`:
    sequences backed by numpy arrays, equal to the tuples they stand for (a tuple given here is
    converted). Sets read from .npy / .npz files have no lines, columns or ignored values (None)."""

    points: np.ndarray
    cov: np.ndarray | None
    ids: ColumnView | None
    source: str = "<memory>"
    lines: ColumnView | None = None
    columns: tuple[str, ...] | None = None
    id_column: str | None = None
    ignored_columns: tuple[str, ...] = ()
    ignored_values: RowsView | None = None
    delimiter: str = ","

    def __post_init__(self):
        if self.ids is not None and not isinstance(self.ids, ColumnView):
            object.__setattr__(self, "ids", ColumnView(_text_array(self.ids)))
        if self.lines is not None and not isinstance(self.lines, ColumnView):
            object.__setattr__(self, "lines", ColumnView(np.asarray(self.lines, dtype=np.int64).reshape(-1)))
        if self.ignored_values is not None and not isinstance(self.ignored_values, RowsView):
            object.__setattr__(self, "ignored_values", RowsView.from_rows(self.ignored_values,
                                                                          len(self.ignored_columns)))

    def __len__(self):
        return self.points.shape[0]

    def line_of(self, row):
        """The file line of point `row` (0-based), or None for points not read from a text file."""
        return self.lines[row] if self.lines is not None else None


# --- arguments --------------------------------------------------------------------------------


def delimiter_argument(value, name="delimiter"):
    """The delimiter character (None: detect it) for one of the DELIMITERS keys."""
    if value is None or (isinstance(value, str) and value.lower() in DELIMITERS):
        return None if value is None else DELIMITERS[value.lower()]
    raise ValueError(f"{name} must be one of 'auto', 'comma', 'semicolon', 'tab', 'whitespace' "
                     f"(or the character ',', ';', '\\t', ' '), got {value!r}")


def id_column_argument(value, name="id_column"):
    """The id column's name, lower case (None: 'id' if the file has one)."""
    if value is None:
        return None
    if not isinstance(value, str) or not value.strip():
        raise ValueError(f"{name} must be a column name, got {value!r}")
    key = value.strip().lower()
    if key in COORD_COLUMNS or key in COV_COLUMNS:
        raise ValueError(f"{name} must name a column other than x, y, z and {', '.join(COV_COLUMNS)}, "
                         f"got {value!r}")
    return key


# --- reading: the file's bytes ------------------------------------------------------------------

_BOM = codecs.BOM_UTF8


def _open_binary(path, kind):
    """The file opened for reading bytes; ValueErrors naming the file."""
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a directory, not a {kind} file") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from None


def _read_bytes(path, kind):
    """The bytes of a file; ValueErrors naming the file."""
    with _open_binary(path, kind) as f:
        try:
            return f.read()
        except OSError as exc:
            raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from None


def _text_bytes(path, kind="CSV"):
    """The bytes of a UTF-8 text file without its byte-order mark, checked to decode (in pieces,
    so that a large file is never held twice) and to hold no NUL."""
    data = _read_bytes(path, kind)
    if data.startswith(_BOM):
        data = data[len(_BOM):]
    if not data.isascii():
        decoder = codecs.getincrementaldecoder("utf-8")()
        step = 1 << 20
        try:
            for k in range(0, len(data), step):
                decoder.decode(data[k:k + step], final=k + step >= len(data))
        except UnicodeDecodeError:
            raise ValueError(f"{path}: not a text file (invalid UTF-8)") from None
    if b"\x00" in data:
        raise ValueError(f"{path}: not a text file (contains NUL bytes)")
    return data


def read_text(path, kind="CSV"):
    """The text of a UTF-8 file (a byte-order mark is dropped); ValueErrors naming the file."""
    return _text_bytes(path, kind).decode("utf-8")


# --- reading CSV: the exact row-by-row reader ----------------------------------------------------

# A physical line with its ending: \r\n, \n or \r end a line (what editors count), nothing else
# does (str.splitlines would also split at \x0b, \x1c, \u2028, ... and shift the line numbers).
_PHYSICAL_LINE = re.compile(r"[^\r\n]*(?:\r\n|\r|\n)|[^\r\n]+\Z")


def _is_comment_or_blank(line):
    stripped = line.strip()
    return not stripped or stripped.startswith("#")


def _detect_delimiter(header_line):
    """The delimiter of a header line: the most frequent of , ; and tab outside quotes (ties in
    that order), else runs of blanks if the line has several names, else a comma."""
    outside_quotes = re.sub(r'"[^"]*"?', '""', header_line.strip())
    counts = {d: outside_quotes.count(d) for d in (",", ";", "\t")}
    best = max(counts, key=counts.get)
    if counts[best]:
        return best
    if re.search(r"\S\s+\S", outside_quotes):
        return " "
    return ","


def _tokenize(path, physical, delimiter, first_line=1, state=None):
    """Yield (first line number, stripped fields) of the records of `physical` (an iterable of
    physical lines, the first being line `first_line`) that are not comments or blank.

    state (a dict), if given, receives "last": the first line of the last record read (also a
    skipped one), for the check of an unclosed quote."""
    if delimiter == " ":
        # runs of blanks: tabs count as spaces, and blanks at the start of a line delimit nothing
        physical = (line.replace("\t", " ").lstrip(" ") for line in physical)
    reader = csv.reader(physical, delimiter=delimiter, skipinitialspace=True)
    offset = first_line - 1
    record_line = next_line = first_line
    try:
        for fields in reader:
            record_line, next_line = next_line, offset + reader.line_num + 1
            if state is not None:
                state["last"] = record_line
            if not fields or all(not f.strip() for f in fields) or fields[0].lstrip().startswith("#"):
                continue
            yield record_line, [f.strip() for f in fields]
    except csv.Error as exc:
        raise ValueError(f"{path}: line {next_line}: malformed CSV ({exc})") from None


def _records(path, text, delimiter):
    """(delimiter, [(first line number, stripped fields)]) of the rows that are not comments or
    blank: the whole file, read by the csv module."""
    physical = _PHYSICAL_LINE.findall(text)
    if delimiter is None:
        header = next((line for line in physical if not _is_comment_or_blank(line)), ",")
        delimiter = _detect_delimiter(header)
    state = {"last": 1}
    out = list(_tokenize(path, physical, delimiter, 1, state))
    lineno = state["last"]
    if physical and _ends_in_open_quote(physical[lineno - 1:], delimiter):
        raise ValueError(f"{path}: line {lineno}: a quoted field is not closed (a \" without its "
                         "closing \" takes in the rest of the file)")
    return delimiter, out


def _ends_in_open_quote(last_record, delimiter):
    """Whether the last record's quoted field runs to the end of the file (the lenient reader
    then returns it as one field, which would show as a wrong field count)."""
    if delimiter == " ":
        last_record = [line.replace("\t", " ").lstrip(" ") for line in last_record]
    try:
        for _ in csv.reader(last_record, delimiter=delimiter, skipinitialspace=True, strict=True):
            pass
    except csv.Error as exc:
        return "unexpected end of data" in str(exc)
    return False


def _is_number(text):
    return parse_number(text) is not None


def _number_error(path, lineno, column, text):
    hint = ""
    if re.fullmatch(r"[+-]?\d*,\d+", text):
        hint = f" (decimal commas are not read; write {text.replace(',', '.')})"
    return ValueError(f"{path}: line {lineno}, column {column}: {text!r} is not a number{hint}")


@dataclass(frozen=True)
class _Layout:
    """What the header says: the delimiter, the names as written, and which fields hold what."""

    header: tuple[str, ...]
    line: int
    delimiter: str
    numeric: tuple[int, ...]  # fields of x, y, z and (if any) cxx..czz, in that order
    has_cov: bool
    id_field: int | None
    ignored: tuple[int, ...]

    @property
    def width(self):
        return len(self.header)

    @property
    def text(self):
        """The fields read as text: the id (if any), then the ignored ones."""
        return ((self.id_field,) if self.id_field is not None else ()) + self.ignored


def _layout(path, header_line, header, delimiter, wanted_id, id_column):
    """The _Layout of a header row (its stripped fields), or the header's error."""
    header = list(header)
    while header and header[-1] == "":
        header.pop()  # a delimiter at the end of the line: no column after it
    names = [h.lower() for h in header]
    if not any(c in names for c in COORD_COLUMNS) and all(_is_number(h) for h in header if h):
        raise ValueError(f"{path}: line {header_line}: no header row (expected column names x,y,z)")
    id_key = wanted_id if wanted_id is not None else ("id" if "id" in names else None)
    if wanted_id is not None and wanted_id not in names:
        raise ValueError(f"{path}: line {header_line}: no id column {id_column.strip()!r} "
                         f"(the header has {', '.join(map(repr, header))})")
    used = set(COORD_COLUMNS) | set(COV_COLUMNS) | ({id_key} if id_key else set())
    dup = sorted({h for h in names if h in used and names.count(h) > 1})
    if dup:
        raise ValueError(f"{path}: line {header_line}: duplicate column(s) {', '.join(dup)}")
    ignored = [k for k, h in enumerate(names) if h not in used]
    missing = [c for c in COORD_COLUMNS if c not in names]
    if missing:
        raise ValueError(_missing_message(path, header_line, missing, [header[k] for k in ignored], delimiter))
    cov_present = [c for c in COV_COLUMNS if c in names]
    if cov_present and len(cov_present) != len(COV_COLUMNS):
        lacking = [c for c in COV_COLUMNS if c not in names]
        raise ValueError(
            f"{path}: line {header_line}: covariance columns must be all six or none; "
            f"missing {', '.join(lacking)}"
        )
    numeric = list(COORD_COLUMNS) + (list(COV_COLUMNS) if cov_present else [])
    return _Layout(header=tuple(header), line=header_line, delimiter=delimiter,
                   numeric=tuple(names.index(c) for c in numeric), has_cov=bool(cov_present),
                   id_field=names.index(id_key) if id_key else None, ignored=tuple(ignored))


def _missing_message(path, header_line, missing, ignored, delimiter):
    text = f"{path}: line {header_line}: missing column(s) {', '.join(missing)}"
    if ignored:
        text += (f"; unknown column(s) {', '.join(map(repr, ignored))} are ignored "
                 f"(expected x, y, z, optional id and {', '.join(COV_COLUMNS)})")
        # a name holding another delimiter: the header was most likely split at the wrong one
        others = [d for d in (",", ";", "\t") if d != delimiter and any(d in name for name in ignored)]
        if delimiter != " " and any(re.search(r"\S[ \t]+\S", name) for name in ignored):
            others.append(" ")
        if others:
            text += (f"; the header was split at {_DELIMITER_WORDS[delimiter][0]}: is the delimiter "
                     f"{_DELIMITER_WORDS[others[0]][1]}?")
    return text


def _convert_records(path, records, layout):
    """The rows of `records` (first line, fields) checked and converted one by one:
    (values (n, k) float64, [text arrays (n,)], lines (n,)), or the first row's error."""
    width = layout.width
    header = layout.header
    numeric_at = [(i, header[i]) for i in layout.numeric]
    id_field = layout.id_field
    text_fields = layout.text
    values, texts, lines = [], [], []
    for lineno, fields in records:
        if len(fields) > width and not any(fields[width:]):
            fields = fields[:width]  # delimiters at the end of the line
        if len(fields) != width:
            raise ValueError(f"{path}: line {lineno}: {len(fields)} fields, but the header has {width}")
        for i, column in numeric_at:
            text = fields[i]
            v = parse_number(text)
            if v is None:
                raise _number_error(path, lineno, column, text)
            if not math.isfinite(v):
                raise ValueError(f"{path}: line {lineno}, column {column}: {text!r} is not finite")
            values.append(v)
        if id_field is not None and not fields[id_field]:
            raise ValueError(f"{path}: line {lineno}, column {header[id_field]}: empty id")
        texts.append([fields[i] for i in text_fields])
        lines.append(lineno)
    n = len(lines)
    return (np.array(values, dtype=np.float64).reshape(n, len(numeric_at)),
            [_text_array([t[k] for t in texts]) for k in range(len(text_fields))],
            np.array(lines, dtype=np.int64))


def _read_csv_exact(path, text, delimiter, wanted_id, id_column):
    """The whole file through the row-by-row reader: the reference the fast reader must equal."""
    delimiter, rows = _records(path, text, delimiter)
    if not rows:
        raise ValueError(f"{path}: empty file (expected a header row with x,y,z and data rows)")
    header_line, header = rows[0]
    layout = _layout(path, header_line, header, delimiter, wanted_id, id_column)
    if len(rows) == 1:
        raise ValueError(f"{path}: no data rows after the header")
    values, texts, lines = _convert_records(path, rows[1:], layout)
    sink = _Sink(layout, values.shape[0], int(lines[-1]) if lines.size else 1)
    sink.add(values, texts, lines)
    return _point_set(path, layout, sink)


class _Sink:
    """The arrays a reader fills block by block: points (n, 3), covariances (n, 3, 3) assembled
    from their six columns as they come (no (n, 9) table of all the numbers), texts, lines."""

    def __init__(self, layout, capacity, last_line):
        self.layout = layout
        self.points = np.empty((capacity, 3))
        self.cov = np.empty((capacity, 3, 3)) if layout.has_cov else None
        self.lines = np.empty(capacity, dtype=np.int32 if last_line < 1 << 31 else np.int64)
        self.texts = [[] for _ in layout.text]
        self.n = 0

    def add(self, values, texts, lines):
        lo, hi = self.n, self.n + values.shape[0]
        self.points[lo:hi] = values[:, :3]
        if self.cov is not None:
            for k, (i, j) in enumerate(_COV_ENTRIES):
                self.cov[lo:hi, i, j] = self.cov[lo:hi, j, i] = values[:, 3 + k]
        self.lines[lo:hi] = lines
        for parts, part in zip(self.texts, texts):
            parts.append(part)
        self.n = hi

    def arrays(self):
        """(points, cov or None, [text arrays], lines) of the rows added."""
        n = self.n
        trim = (lambda a: a if a.shape[0] == n else a[:n].copy())
        texts = [_text_column(parts) for parts in self.texts]
        return (trim(self.points), None if self.cov is None else trim(self.cov), texts, trim(self.lines))


# --- reading CSV: the fast reader -----------------------------------------------------------------

_BLOCK_BYTES = 1 << 20  # about 30 000 rows of x,y,z: what the exact reader re-reads on an error
_LONGEST_LINE = 100_000  # longer lines are left to the exact reader (the csv module's field limit is 131 072)
_ONE_PASS_TEXT_BYTES = 1 << 26  # the most a block's texts may take as fixed-width fields in one pass


def _byte_table(chars):
    table = np.zeros(256, dtype=bool)
    table[list(chars)] = True
    return table


_BLANK = _byte_table(b" \t")


def _has_control_characters(arr, n_newlines):
    """Whether bytes hold control characters other than tab and line ends: blanks to str.strip()
    and float() (and to np.loadtxt's splitting at whitespace), left to the exact reader."""
    plain = n_newlines + np.count_nonzero(arr == 9) + np.count_nonzero(arr == 13)
    return np.count_nonzero(arr < 32) != plain or bool((arr == 127).any())


def _advance(arr, pos, end, table):
    """pos moved forward over the bytes in `table`, not past end (per line, vectorised)."""
    pos = pos.copy()
    active = np.flatnonzero(pos < end)
    while active.size:
        active = active[table[arr[pos[active]]]]
        pos[active] += 1
        active = active[pos[active] < end[active]]
    return pos


def _trailing_delimiters(arr, start, end, table, delimiter_byte):
    """Per line: how many delimiters the run of `table` bytes at the end of [start, end) holds."""
    pos = end.copy()
    count = np.zeros(pos.shape, dtype=np.int64)
    active = np.flatnonzero(pos > start)
    while active.size:
        b = arr[pos[active] - 1]
        keep = table[b]
        active, b = active[keep], b[keep]
        count[active] += b == delimiter_byte
        pos[active] -= 1
        active = active[pos[active] > start[active]]
    return count


def _loadtxt(block, delimiter, usecols, dtype, quoted, ndmin=2):
    return np.loadtxt(_io.BytesIO(block), delimiter=None if delimiter == " " else delimiter, usecols=usecols,
                      dtype=dtype, comments=None, quotechar='"' if quoted else None, ndmin=ndmin, encoding="utf-8")


class _NotPlain(Exception):
    """Something in a block the fast reader cannot read apart from the rest of the file: a quote
    that may open a field spanning lines, a line that may hold a field beyond the csv module's
    limit. The exact reader then reads the whole file."""


def _simply_quoted(arr, newline, delimiter):
    """Whether every quote of the block opens a field right after a delimiter or a line's start
    and closes it right before a delimiter or the line's end, with no delimiter or line end
    between: quotes that np.loadtxt(quotechar='"') and the csv module read alike (what spreadsheet
    programs and R's write.csv write)."""
    d = ord(delimiter)
    quotes = np.flatnonzero(arr == 34)
    if quotes.size % 2:
        return False
    opening, closing = quotes[0::2], quotes[1::2]
    before = arr[np.maximum(opening - 1, 0)]
    after = arr[np.minimum(closing + 1, arr.size - 1)]
    if not (((opening == 0) | (before == d) | (before == 10)).all()
            and ((closing + 1 == arr.size) | (after == d) | (after == 10) | (after == 13)).all()):
        return False
    delimiters = np.flatnonzero(arr == d)
    return not ((np.searchsorted(delimiters, closing) - np.searchsorted(delimiters, opening)).any()
                or (np.searchsorted(newline, closing) - np.searchsorted(newline, opening)).any())


def _count(arr, byte, step=1 << 20):
    """How many times `byte` occurs in a uint8 array (in slices: no temporary of its size)."""
    return sum(int(np.count_nonzero(arr[k:k + step] == byte)) for k in range(0, arr.size, step))


def _check_plain(arr, newline, delimiter):
    """(line starts, line ends, whether it has quotes) of a block, or _NotPlain if the block holds
    what the csv module could raise an error for: a line over _LONGEST_LINE bytes, a quote other
    than around a whole field on one line."""
    starts = np.concatenate(([0], newline + 1))
    if starts[-1] == arr.size:
        starts = starts[:-1]
    stops = newline if newline.size == starts.size else np.concatenate((newline, [arr.size]))
    if (stops - starts).max() > _LONGEST_LINE:
        raise _NotPlain
    quoted = _count(arr, 34) > 0
    if quoted and (delimiter == " " or not _simply_quoted(arr, newline, delimiter)):
        raise _NotPlain
    return starts, stops, quoted


# lead bytes of the UTF-8 of the blanks beyond ASCII (\x85, \xa0, \u1680, \u2000-\u200a, \u2028,
# \u2029, \u202f, \u205f, \u3000)
_UNICODE_BLANK_LEADS = (0xC2, 0xE1, 0xE2, 0xE3)


def _may_be_a_comment(arr, first, content_end, delimiter, quoted):
    """Whether a line the fast reader takes for a row may be a comment to the exact reader, whose
    test is that the first field, quotes taken off and stripped by str.strip, starts with #:
    '"#...', '" #...', '\xa0#...' (the lines starting with an ASCII # are found as comments)."""
    head = first.copy()
    if quoted:  # after an opening quote and blanks
        opened = (first < content_end) & (arr[np.minimum(first, arr.size - 1)] == 34)
        head[opened] = _advance(arr, first[opened] + 1, content_end[opened], _BLANK)
        if ((head > first) & (head < content_end) & (arr[np.minimum(head, arr.size - 1)] == ord("#"))).any():
            return True
    lead = arr[np.minimum(head, arr.size - 1)]
    for i in np.flatnonzero((head < content_end) & np.isin(lead, _UNICODE_BLANK_LEADS)).tolist():
        field = arr[head[i]:content_end[i]].tobytes().decode("utf-8", errors="replace").split(delimiter, 1)[0]
        if field.lstrip().startswith("#"):
            return True
    return False


def _fast_block(arr, newline, layout):
    """The rows of the bytes `arr` (whole lines, no bare \r; `newline` the positions of its \n)
    read by numpy's parser: (values (n, k), [texts (n,)], 0-based line offsets of the
    rows), or None when the block is not plain enough for the parser to give what the exact
    reader gives."""
    delimiter, width = layout.delimiter, layout.width
    starts, stops, quoted = _check_plain(arr, newline, delimiter)
    if _has_control_characters(arr, newline.size):
        return None
    non_ascii = arr.max() >= 128
    if delimiter == " " and non_ascii:
        return None  # np.loadtxt splits at \xa0 and \u2028 too, the exact reader at spaces and tabs only
    longest = int((stops - starts).max())
    content_end = stops - ((stops > starts) & (arr[np.maximum(stops - 1, 0)] == 13))  # before \r\n
    first = _advance(arr, starts, content_end, _BLANK)
    comment = (first < content_end) & (arr[np.minimum(first, arr.size - 1)] == ord("#"))
    if _may_be_a_comment(arr, first, content_end, delimiter, quoted):
        return None
    blank_or_delimiter = _BLANK.copy()
    if delimiter != " ":
        blank_or_delimiter[ord(delimiter)] = True
    blank = _advance(arr, first, content_end, blank_or_delimiter) == content_end
    is_row = ~(comment | blank)
    rows = np.flatnonzero(is_row)
    if rows.size == 0:
        return np.empty((0, len(layout.numeric))), [_text_array([]) for _ in layout.text], rows
    if rows.size == is_row.size:
        block_arr = arr
    else:  # the rows only, without the comments and blank lines
        block_arr = arr[np.repeat(is_row, np.diff(np.concatenate((starts, [arr.size]))))]
    block = block_arr.tobytes()
    # Every field is a number or a text. Given one dtype field per column and no usecols,
    # np.loadtxt refuses a row of another width: that is the fast way when the rows have the
    # header's width (blank-separated: np.loadtxt drops a trailing blank as the exact reader
    # drops the empty field after it), and its texts fit in fixed-width fields of a few MB.
    # Else (delimiters at the ends of lines, very long texts) the texts and the numbers are read
    # apart with usecols, the rows' fields counted first.
    exact_width = delimiter == " " or _count(block_arr, ord(delimiter)) == rows.size * (width - 1)
    text_bytes = rows.size * max(longest, 1) * 4 * len(layout.text)  # fields of U{longest line}
    try:
        if exact_width and text_bytes <= _ONE_PASS_TEXT_BYTES:
            if layout.text:
                kinds = [(f"f{i}", f"U{max(longest, 1)}" if i in layout.text else "f8") for i in range(width)]
                table = _loadtxt(block, delimiter, None, np.dtype(kinds), quoted, ndmin=1)
                values = np.column_stack([table[f"f{i}"] for i in layout.numeric])
                texts = [table[f"f{i}"] for i in layout.text]
            else:
                values = _loadtxt(block, delimiter, None, np.float64, quoted)
                if values.shape[1] != width:
                    return None
                if list(layout.numeric) != list(range(width)):
                    values = values[:, list(layout.numeric)]
                texts = []
        else:
            if not exact_width and not _rows_have_the_width(arr, starts, content_end, rows, layout):
                return None
            values = _loadtxt(block, delimiter, layout.numeric, np.float64, quoted)
            table = _loadtxt(block, delimiter, layout.text, _text_dtype(), quoted) if layout.text else None
            texts = [table[:, k] for k in range(table.shape[1])] if table is not None else []
            if table is not None and table.shape != (rows.size, len(layout.text)):
                return None
    except ValueError:  # the parser refuses a value or a row: the exact reader says which
        return None
    if values.shape != (rows.size, len(layout.numeric)) or not np.isfinite(values).all():
        return None
    if texts:
        padded = non_ascii or _count(block_arr, 32) or _count(block_arr, 9)  # else no field has blanks to strip
        texts = [_strip(t) if padded else t for t in texts]
        if layout.id_field is not None and (texts[0] == "").any():
            return None
        # as wide as the block's longest text, not its longest line
        texts = [t.astype(f"U{max(1, int(_str_len(t).max()))}") if t.dtype.kind == "U" else t for t in texts]
    return values, texts, rows


def _rows_have_the_width(arr, starts, content_end, rows, layout):
    """Whether each row has the header's fields, or more that are all empty (delimiters at the end
    of the line): counted per line (comma, semicolon or tab delimited)."""
    d = ord(layout.delimiter)
    blank_or_delimiter = _BLANK.copy()
    blank_or_delimiter[d] = True
    fields = np.add.reduceat(arr == d, starts, dtype=np.int64) + 1
    # fields past the header's last one must be empty: inside the line's trailing run of blanks
    # and delimiters
    trailing = _trailing_delimiters(arr, starts, content_end, blank_or_delimiter, d)
    width = layout.width
    return bool(((fields == width) | ((fields > width) & (trailing >= fields - width)))[rows].all())


def _read_csv_fast(path, data, delimiter, wanted_id, id_column):
    """The file through numpy's parser, block by block, a block that is not plain through the
    exact reader; None (the exact reader throughout) if the file holds bare \\r line ends, or
    after its header quotes other than whole fields on one line, or very long lines."""
    if b"\r" in data and data.count(b"\r") != data.count(b"\r\n"):
        return None
    # the header: the exact reader's tokenizer over the first physical lines, up to the header row
    at = {"byte": 0, "line": 0}

    def physical():
        while at["byte"] < len(data):
            k = data.find(b"\n", at["byte"])
            k = len(data) if k < 0 else k + 1
            line = data[at["byte"]:k].decode("utf-8")
            at["byte"], at["line"] = k, at["line"] + 1
            yield line

    if delimiter is None:
        delimiter = _detect_delimiter(next((line for line in physical() if not _is_comment_or_blank(line)), ","))
        at.update(byte=0, line=0)
    header = next(_tokenize(path, physical(), delimiter), None)
    start, line = at["byte"], at["line"] + 1
    if header is None or start >= len(data) or (delimiter == " " and data.find(b'"', start) >= 0):
        return None
    # The exact reader raises the csv module's errors (an unclosed quote, a field over its limit)
    # before any about the header or a row: after the first of those, the rest of the file is
    # checked for what could cause one, and if it could, the exact reader reads the file.
    first_error = None
    try:
        layout = _layout(path, header[0], header[1], delimiter, wanted_id, id_column)
        n_lines = _count(np.frombuffer(data, dtype=np.uint8)[start:], 10) + 1
        sink = _Sink(layout, n_lines, line + n_lines)
    except ValueError as exc:
        first_error = exc
    beg = start
    while beg < len(data):
        end = data.find(b"\n", min(beg + _BLOCK_BYTES, len(data)) - 1)
        end = len(data) if end < 0 else end + 1
        arr = np.frombuffer(data, dtype=np.uint8, count=end - beg, offset=beg)
        newline = np.flatnonzero(arr == 10)
        try:
            if first_error is not None:
                _check_plain(arr, newline, delimiter)
            else:
                block = _fast_block(arr, newline, layout)
                if block is None:
                    physical_lines = _PHYSICAL_LINE.findall(data[beg:end].decode("utf-8"))
                    sink.add(*_convert_records(path, _tokenize(path, physical_lines, delimiter, line), layout))
                else:
                    values, texts, rows = block
                    sink.add(values, texts, line + rows)
        except _NotPlain:
            return None
        except ValueError as exc:
            first_error = exc
        beg, line = end, line + newline.size + (not data.endswith(b"\n", beg, end))
    if first_error is not None:
        raise first_error
    if sink.n == 0:
        raise ValueError(f"{path}: no data rows after the header")
    return _point_set(path, layout, sink)


# --- reading CSV: what both readers share ---------------------------------------------------------


def _point_set(path, layout, sink):
    """The PointSet of the converted rows, after the checks that need all of them: unique ids and
    the covariances."""
    points, cov, texts, lines = sink.arrays()
    header = layout.header
    ids = None
    if layout.id_field is not None:
        ids, texts = ColumnView(texts[0]), texts[1:]
        first, later = _first_duplicate(ids)
        if later is not None:
            raise ValueError(f"{path}: line {lines[later]}: duplicate id {ids[later]!r} "
                             f"(first on line {lines[first]})")
    if cov is not None:
        bad = _first_covariance_defect(cov)
        if bad is not None:
            r, code = bad
            where = f"{path}: line {lines[r]}: covariance {COV_COLUMNS[0]}..{COV_COLUMNS[-1]}"
            raise ValueError(_covariance_message(where, cov[r], code))
        cov = _read_only(cov)
    return PointSet(points=_read_only(points), cov=cov, ids=ids,
                    source=str(path), lines=ColumnView(lines), columns=header,
                    id_column=header[layout.id_field] if layout.id_field is not None else None,
                    ignored_columns=tuple(header[k] for k in layout.ignored),
                    ignored_values=RowsView(texts, points.shape[0]), delimiter=layout.delimiter)


def _first_duplicate(ids):
    """(first row, later row) of the earliest row of a ColumnView of texts whose text an earlier
    row has, or (None, None); found once per ColumnView."""
    if ids._first_duplicate is None:
        ids._first_duplicate = _find_first_duplicate(ids)
    return ids._first_duplicate


def _find_first_duplicate(ids):
    h = ids._text_hashes()
    order = np.argsort(h)
    ordered = h[order]
    same = np.flatnonzero(ordered[1:] == ordered[:-1])
    if same.size == 0:
        return None, None
    # the rows that share a hash with another: equal texts among them, compared as texts
    seen = {}
    for row in np.unique(np.concatenate((order[same], order[same + 1]))).tolist():
        text = ids[row]
        if text in seen:
            return seen[text], row
        seen[text] = row
    return None, None


def _covariance_matrices(upper):
    """(N, 3, 3) symmetric matrices from the six upper-triangle columns."""
    cov = np.empty((upper.shape[0], 3, 3))
    for k, (i, j) in enumerate(_COV_ENTRIES):
        cov[:, i, j] = cov[:, j, i] = upper[:, k]
    return cov


def _first_covariance_defect(cov, step=1 << 16):
    """(row, defect code) of the first matrix the fit would refuse (not PSD, out of range, not
    finite, not symmetric), checked block by block so that the check's temporaries stay small;
    or None."""
    for k in range(0, cov.shape[0], step):
        codes = covariance_defects(cov[k:k + step])
        if codes.any():
            r = int(np.argmax(codes > 0))
            return k + r, int(codes[r])
    return None


def _covariance_message(where, matrix, code):
    if code == NOT_PSD:
        ev = np.linalg.eigvalsh(matrix)
        return f"{where} is not positive semi-definite (eigenvalues {np.array2string(ev, precision=4)})"
    if code == ASYMMETRIC:
        return f"{where} is not symmetric (|C - Cᵀ| = {np.abs(matrix - matrix.T).max():.3g})"
    return f"{where} {DEFECT_MESSAGES[code]}"


def read_points_csv(path, *, delimiter=None, id_column=None, cov_unit=None) -> PointSet:
    """Read a point file in the format of this module's docstring.

    delimiter: None or "auto" (detect from the header line), "comma", "semicolon", "tab",
    "whitespace" (runs of spaces and tabs), or the character itself (",", ";", "\\t", " ").
    id_column: the name of the id column (case-insensitive); None: "id" if the file has one.
    cov_unit: the unit of the covariance columns, converted to the coordinates' unit squared
    (:func:`with_cov_unit`); None: they are already in it.

    Coordinates are returned as read (the file's unit), covariances in that unit squared.
    """
    if cov_unit is not None:  # the unit, kept apart from the parsing (with_cov_unit)
        factor = cov_unit_factor(cov_unit)
        return with_cov_unit(_read_csv(path, delimiter, id_column, fast=True), factor)
    return _read_csv(path, delimiter, id_column, fast=True)


def _read_csv(path, delimiter, id_column, fast):
    """read_points_csv; fast=False: the exact row-by-row reader only (the tests' reference)."""
    delimiter = delimiter_argument(delimiter)
    wanted_id = id_column_argument(id_column)
    data = _text_bytes(path)
    result = _read_csv_fast(path, data, delimiter, wanted_id, id_column) if fast else None
    if result is None:
        result = _read_csv_exact(path, data.decode("utf-8"), delimiter, wanted_id, id_column)
    return result


# --- reading arrays: .npy and .npz ----------------------------------------------------------------

_NPZ_LAYOUT = "points (N, 3), optional cov (N, 3, 3) or cxx..czz (N,), and ids (N,)"


def read_points(path, *, delimiter=None, id_column=None, cov_unit=None) -> PointSet:
    """Read a point file of any supported kind, chosen by its suffix: ``.npy``
    (:func:`read_points_npy`), ``.npz`` (:func:`read_points_npz`), anything else CSV
    (:func:`read_points_csv`). ``delimiter`` is for CSV files only (checked for every kind);
    ``id_column`` names the id column or array; ``cov_unit`` converts the covariances
    (:func:`with_cov_unit`)."""
    if cov_unit is not None:
        factor = cov_unit_factor(cov_unit)
        return with_cov_unit(read_points(path, delimiter=delimiter, id_column=id_column), factor)
    delimiter = delimiter_argument(delimiter)
    suffix = Path(str(path)).suffix.lower()
    if suffix == ".npy":
        if id_column_argument(id_column) is not None:
            raise ValueError(f"{path}: a .npy file holds the points only, no id array {id_column.strip()!r} "
                             "(ids need a .npz: points and ids)")
        return read_points_npy(path)
    if suffix == ".npz":
        return read_points_npz(path, id_column=id_column)
    return read_points_csv(path, delimiter=delimiter, id_column=id_column)


def _one_line(exc):
    return " ".join(str(exc).split()) or type(exc).__name__


def _read_npy(path, f, size, member=None):
    """The array of the .npy stream f (`size` bytes from its start), read with allow_pickle=False
    semantics: the header is checked (an array of numbers or strings whose data the stream holds
    in full) before any memory is taken for the data. member: the array's name in a .npz."""
    at = f"{path}: {member}: " if member else f"{path}: "
    fmt = np.lib.format
    try:
        version = fmt.read_magic(f)
    except (ValueError, EOFError):
        raise ValueError(f"{at}not a .npy array (it does not start with NumPy's magic \\x93NUMPY)") from None
    if version not in ((1, 0), (2, 0), (3, 0)):
        raise ValueError(f"{at}.npy format version {version[0]}.{version[1]} is not supported")
    try:
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(f)
        else:  # 3.0 is 2.0 with a UTF-8 header (for the names of structured fields)
            shape, fortran, dtype = fmt.read_array_header_2_0(f)
    except (ValueError, EOFError, TypeError, SyntaxError, UnicodeDecodeError, OverflowError, tokenize.TokenError,
            RecursionError, MemoryError) as exc:  # what numpy's header parser (ast, tokenize) raises
        raise ValueError(f"{at}the .npy header cannot be read ({_one_line(exc)})") from None
    if not all(isinstance(d, int) and d >= 0 for d in shape):
        raise ValueError(f"{at}the .npy header has an invalid shape {shape}")
    if dtype.hasobject:
        raise ValueError(f"{at}an array of Python objects, which is not read (it would be unpickled; "
                         "save numbers or strings)")
    if dtype.itemsize == 0:
        raise ValueError(f"{at}an array of the empty dtype {dtype}")
    count = math.prod(shape)
    needed = count * dtype.itemsize
    present = size - f.tell()
    truncated = f"{at}truncated: the header announces shape {shape} of {dtype} ({needed} bytes), but {{}} bytes follow"
    if present < needed:
        raise ValueError(truncated.format(max(present, 0)))
    try:
        out = np.empty(count, dtype=dtype)
    except (MemoryError, ValueError):
        raise ValueError(f"{at}too large to read into memory ({needed} bytes)") from None
    view = memoryview(out.view(np.uint8)).cast("B") if needed else memoryview(b"")
    done = 0
    while done < needed:
        k = f.readinto(view[done:])
        if not k:
            raise ValueError(truncated.format(done))
        done += k
    while f.read(1 << 20):  # to the end, so that a zip member's checksum is verified
        pass
    return out.reshape(shape, order="F" if fortran else "C")


def _real_array(path, what, a, shape_text):
    """a as a C-contiguous float64 array of finite numbers, or a ValueError naming `what`."""
    if a.dtype.names is not None or a.dtype.kind not in "fiu":
        raise ValueError(f"{path}: {what} must be {shape_text} of real numbers (a float or integer dtype), "
                         f"got dtype {a.dtype}")
    with np.errstate(over="ignore", invalid="ignore"):  # float128 beyond float64: not finite, reported below
        out = np.ascontiguousarray(a, dtype=np.float64)
    bad = ~np.isfinite(out)
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{path}: {what}[{index[0]}] is not finite ({float(out[index])!r})")
    return out


def read_points_npy(path) -> PointSet:
    """Read a .npy file (np.save) holding one (N, 3) array of real numbers (a float or integer
    dtype): the points, returned as float64 in the file's unit. Arrays of Python objects are
    refused (the file is read with allow_pickle=False semantics)."""
    with _open_binary(path, ".npy") as f:
        a = _read_npy(path, f, os.fstat(f.fileno()).st_size)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{path}: a .npy point file holds one (N, 3) array, got shape {a.shape}")
    if a.shape[0] == 0:
        raise ValueError(f"{path}: no points (shape {a.shape})")
    points = _real_array(path, "points", a, "an (N, 3) array")
    return PointSet(points=_read_only(points), cov=None, ids=None, source=str(path))


def read_points_npz(path, *, id_column=None) -> PointSet:
    """Read a .npz archive (np.savez / np.savez_compressed) of arrays named (case-insensitively)
    ``points`` (N, 3); optionally ``cov`` (N, 3, 3) or the six (N,) arrays ``cxx, cxy, cxz, cyy,
    cyz, czz``; optionally ``ids`` (N,) strings or integers, or the array named by ``id_column``.
    Other arrays are ignored and listed in ``ignored_columns``. Coordinates are returned as
    float64 in the file's unit, covariances in that unit squared; arrays of Python objects are
    refused (allow_pickle=False semantics)."""
    wanted_id = id_column_argument(id_column)
    with _open_binary(path, ".npz") as f:
        try:
            archive = zipfile.ZipFile(f)
            members = archive.infolist()
        except (zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, EOFError, OSError,
                NotImplementedError) as exc:
            raise ValueError(f"{path}: not a .npz file (not a zip archive, or one cut short: {_one_line(exc)})") from None
        return _npz_point_set(path, archive, members, wanted_id, id_column)


def _npz_point_set(path, archive, members, wanted_id, id_column):
    names = {}
    for info in members:
        key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
        if key.lower() in names:
            raise ValueError(f"{path}: the archive holds {key!r} twice (names are case-insensitive)")
        names[key.lower()] = (key, info)
    held = ", ".join(repr(k) for k, _ in names.values()) or "nothing"
    if "points" not in names:
        raise ValueError(f"{path}: no array 'points' (the archive holds {held}; expected {_NPZ_LAYOUT})")
    id_key = wanted_id if wanted_id is not None else ("ids" if "ids" in names else None)
    if wanted_id is not None and wanted_id not in names:
        raise ValueError(f"{path}: no id array {id_column.strip()!r} (the archive holds {held})")
    six = [c for c in COV_COLUMNS if c in names]
    if six and len(six) != len(COV_COLUMNS):
        raise ValueError(f"{path}: covariance arrays must be all six or none; missing "
                         f"{', '.join(c for c in COV_COLUMNS if c not in names)}")
    if six and "cov" in names:
        raise ValueError(f"{path}: both cov and {COV_COLUMNS[0]}..{COV_COLUMNS[-1]}: give the covariances once")

    def load(key):
        name, info = names[key]
        try:
            with archive.open(info) as member:
                return name, _read_npy(path, member, info.file_size, name)
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError, RuntimeError) as exc:
            raise ValueError(f"{path}: {name}: the archive's member cannot be read ({_one_line(exc)})") from None

    name, a = load("points")
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{path}: " + points_shape_message(name, a.shape, in_file=True))
    n = a.shape[0]
    if n == 0:
        raise ValueError(f"{path}: no points ({name} has shape {a.shape})")
    points = _real_array(path, name, a, "an (N, 3) array")
    cov = where = None
    if "cov" in names:
        cname, c = load("cov")
        if c.shape != (n, 3, 3):
            raise ValueError(f"{path}: {cname} must have shape ({n}, 3, 3) for {n} points, got {c.shape}")
        cov = _real_array(path, cname, c, f"a ({n}, 3, 3) array")
        where = lambda r: f"{path}: {cname}[{r}]"
    elif six:
        upper = np.empty((n, 6))
        for k, c in enumerate(COV_COLUMNS):
            cname, column = load(c)
            if column.shape != (n,):
                raise ValueError(f"{path}: {cname} must have shape ({n},) for {n} points, got {column.shape}")
            upper[:, k] = _real_array(path, cname, column, f"a ({n},) array")
        cov = _covariance_matrices(upper)
        where = lambda r: f"{path}: row {r}: covariance {COV_COLUMNS[0]}..{COV_COLUMNS[-1]}"
    if cov is not None:
        bad = _first_covariance_defect(cov)
        if bad is not None:
            raise ValueError(_covariance_message(where(bad[0]), cov[bad[0]], bad[1]))
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))  # exactly symmetric (the check allows rounding)
        cov = _read_only(cov)
    ids = _npz_ids(path, *load(id_key), n) if id_key is not None else None
    used = {"points", "cov", id_key, *COV_COLUMNS}
    return PointSet(points=_read_only(points), cov=cov, ids=ids, source=str(path),
                    id_column=names[id_key][0] if id_key else None,
                    ignored_columns=tuple(k for low, (k, _) in names.items() if low not in used))


def _npz_ids(path, name, a, n):
    """The ids array of a .npz as a ColumnView of str, checked: (n,), strings or integers,
    not blank, unique."""
    if a.shape != (n,):
        raise ValueError(f"{path}: {name} must have shape ({n},) for {n} points, got {a.shape}")
    if a.dtype.names is None and a.dtype.kind in "iu":
        text = _text_array(a.astype(str))
    elif a.dtype.kind == "U":
        text = _text_array(a)
    elif a.dtype.kind == "S":
        try:
            text = _text_array([b.decode("utf-8") for b in a.tolist()])
        except UnicodeDecodeError:
            raise ValueError(f"{path}: {name} holds bytes that are not UTF-8 text") from None
    else:
        raise ValueError(f"{path}: {name} must hold strings or integers, got dtype {a.dtype}")
    empty = np.flatnonzero(_strip(text) == "")
    if empty.size:
        raise ValueError(f"{path}: {name}[{int(empty[0])}] is an empty id")
    ids = ColumnView(text)
    first, later = _first_duplicate(ids)
    if later is not None:
        raise ValueError(f"{path}: {name}[{later}]: duplicate id {ids[later]!r} (first at {name}[{first}])")
    return ids


# --- reading a similarity -------------------------------------------------------------------------


def read_similarity_json(path, *, orthonormalize=False) -> Similarity:
    """The similarity (R, t, s) of a JSON object such as `sim3fit fit --json` writes
    (``orthonormalize``: as :class:`Similarity`'s, for an R printed with few digits)."""
    text = read_text(path, kind="JSON")
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: line {exc.lineno}, column {exc.colno}: not valid JSON ({exc.msg})") from None
    except RecursionError:
        raise ValueError(f"{path}: not valid JSON (nested too deeply)") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: expected a JSON object with R, t and s (as written by "
                         f"'sim3fit fit --json'), got {_json_kind(obj)}")
    missing = [k for k in ("R", "t", "s") if k not in obj]
    if missing:
        lacks = missing[0] if len(missing) == 1 else ", ".join(missing[:-1]) + " and " + missing[-1]
        raise ValueError(f"{path}: the JSON object lacks {lacks}: not a similarity (expected the "
                         "output of 'sim3fit fit --json')")
    R = _json_numbers(path, obj["R"], "R", (3, 3))
    t = _json_numbers(path, obj["t"], "t", (3,))
    s = obj["s"]
    if isinstance(s, bool) or not isinstance(s, (int, float)):
        raise ValueError(f"{path}: s must be a number, got {_json_kind(s)}")
    try:
        return Similarity(R, t, s, orthonormalize=orthonormalize)
    except OptionError as exc:
        raise OptionError(f"{path}: {exc.template}", exc.option, exc.value) from None
    except (ValueError, OverflowError) as exc:
        raise ValueError(f"{path}: {exc}") from None


def _json_kind(value):
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean",
            type(None): "null"}.get(type(value), f"the number {value!r}")


def _json_numbers(path, value, name, shape):
    """value (parsed JSON) as a float array of the given shape, or a ValueError saying what it is."""
    what = "a 3x3 array of numbers" if len(shape) == 2 else "a list of 3 numbers"
    if not isinstance(value, list):
        raise ValueError(f"{path}: {name} must be {what}, got {_json_kind(value)}")
    pending = [value]  # a loop, not a recursion: the nesting depth is the file's choice
    while pending:
        v = pending.pop()
        if isinstance(v, list):
            pending.extend(v)
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{path}: {name} must be {what}, got a list holding {_json_kind(v)}")
    try:
        a = np.array(value, dtype=float)
    except ValueError:
        raise ValueError(f"{path}: {name} must be {what}, got a ragged list") from None
    except OverflowError:
        raise ValueError(f"{path}: {name} holds a number too large for float64") from None
    if a.shape != shape:
        raise ValueError(f"{path}: {name} must be {what}, got a list of shape {a.shape}")
    return a


# --- pairing ----------------------------------------------------------------------------------


def _describe(ident, row, ps):
    line = ps.line_of(row)
    return f"{ident} (only in {ps.source}{f', line {line}' if line is not None else ''})"


def pair_rows(a: PointSet, b: PointSet, allow_unmatched=False):
    """Which rows of a and b correspond: (rows_a, rows_b, ids, unmatched), rows as 0-based index
    arrays; by id when both have ids (ids then lists the common ones, in a's order, as a
    ColumnView), else by row order (ids None).

    unmatched describes the ids found in one file only, with file and line; they are dropped when
    allow_unmatched, an error otherwise. The ids are matched by sorting (no per-row Python
    objects); ids must be unique within each set."""
    if (a.ids is None) != (b.ids is None):
        has, lacks = (a, b) if a.ids is not None else (b, a)
        raise ValueError(
            f"{has.source} has an id column but {lacks.source} does not: give ids in both files "
            "(matched by id) or in neither (matched by row order)"
        )
    if a.ids is None:
        if len(a) != len(b):
            raise ValueError(
                f"{a.source} has {len(a)} points and {b.source} has {len(b)}; without an id column "
                "points are matched by row order, so the counts must agree"
            )
        rows = np.arange(len(a))
        return rows, rows.copy(), None, []
    for ps in (a, b):
        first, later = _first_duplicate(ps.ids)
        if later is not None:
            raise ValueError(f"{ps.source}: duplicate id {ps.ids[later]!r} (rows {first} and {later}); "
                             "ids must be unique to be matched")
    rows_a, rows_b = _common_rows(a.ids, b.ids)
    na, nb = len(a.ids), len(b.ids)
    matched_a, matched_b = np.zeros(na, dtype=bool), np.zeros(nb, dtype=bool)
    matched_a[rows_a] = matched_b[rows_b] = True
    only_a, only_b = np.flatnonzero(~matched_a), np.flatnonzero(~matched_b)
    n_unmatched = only_a.size + only_b.size
    ida, idb = a.ids, b.ids
    if n_unmatched and not allow_unmatched:
        first = [_describe(ida[r], r, a) for r in only_a[:10].tolist()]
        first += [_describe(idb[r], r, b) for r in only_b[:10 - len(first)].tolist()]
        shown = ", ".join(first) + (" ..." if n_unmatched > 10 else "")
        raise OptionError(f"{n_unmatched} unmatched id(s): {shown}; {{how}} to fit the common ones", "allow_unmatched")
    unmatched = ([_describe(ida[r], r, a) for r in only_a.tolist()]
                 + [_describe(idb[r], r, b) for r in only_b.tolist()])
    return rows_a, rows_b, ColumnView(ida.array[rows_a]), unmatched


def _common_rows(ids_a, ids_b):
    """(rows of a, rows of b) of the texts two ColumnViews of unique texts have in common, in a's
    order: matched by their hashes (one sort of integers), each match then compared as texts."""
    na = len(ids_a)
    both = np.concatenate((ids_a._text_hashes(), ids_b._text_hashes()))
    order = np.argsort(both)
    ordered = both[order]
    starts = np.concatenate(([True], ordered[1:] != ordered[:-1]))
    group = np.cumsum(starts) - 1
    size = np.bincount(group)
    pair = np.flatnonzero(~starts[1:])  # order[pair] and order[pair + 1] share a hash
    simple = pair[size[group[pair]] == 2]
    i, j = np.minimum(order[simple], order[simple + 1]), np.maximum(order[simple], order[simple + 1])
    cross = (i < na) & (j >= na)
    i, j = i[cross], j[cross] - na
    same = ids_a.array[i] == ids_b.array[j]
    rows_a, rows_b = [i[same]], [j[same]]
    crowded = np.flatnonzero(size > 2)  # three or more texts with one hash: compared as texts
    if crowded.size:
        members = order[np.isin(group, crowded)].tolist()
        in_a = {ids_a[r]: r for r in members if r < na}
        hits = [(in_a[ids_b[r - na]], r - na) for r in members if r >= na and ids_b[r - na] in in_a]
        rows_a.append(np.array([h[0] for h in hits], dtype=np.intp))
        rows_b.append(np.array([h[1] for h in hits], dtype=np.intp))
    rows_a, rows_b = np.concatenate(rows_a), np.concatenate(rows_b)
    in_a_order = np.argsort(rows_a)
    return rows_a[in_a_order], rows_b[in_a_order]


def match_points(a: PointSet, b: PointSet, allow_unmatched=False):
    """Pair two point sets: by id when both have ids, else by row order.

    Returns (a_points, a_cov, b_points, b_cov, ids, unmatched) where unmatched lists the ids found
    in one file only, as "{id} (only in {file}, line {n})" (they are dropped when allow_unmatched,
    an error otherwise). Points and covariances are in their files' units."""
    rows_a, rows_b, ids, unmatched = pair_rows(a, b, allow_unmatched)
    take = lambda arr, idx: None if arr is None else np.ascontiguousarray(arr[idx])
    return (take(a.points, rows_a), take(a.cov, rows_a), take(b.points, rows_b), take(b.cov, rows_b),
            ids, unmatched)


# --- writing ----------------------------------------------------------------------------------


def _write_layout(like, with_ids, with_cov):
    """The columns of a file to write: [(header name, what it holds)], what being ("id",),
    ("coord", k), ("cov", k) or ("ignored", k) (the k-th ignored column of `like`)."""
    coords = [(c, ("coord", k)) for k, c in enumerate(COORD_COLUMNS)]
    covs = [(c, ("cov", k)) for k, c in enumerate(COV_COLUMNS)]
    if like is None or like.columns is None:
        return ([("id", ("id",))] if with_ids else []) + coords + (covs if with_cov else [])
    id_key = like.id_column.lower() if like.id_column is not None else None
    out = []
    n_ignored = 0
    for name in like.columns:
        key = name.lower()
        if key in COORD_COLUMNS:
            out.append((name, ("coord", COORD_COLUMNS.index(key))))
        elif key in COV_COLUMNS:
            if with_cov:
                out.append((name, ("cov", COV_COLUMNS.index(key))))
        elif key == id_key:
            if with_ids:
                out.append((name, ("id",)))
        else:  # the reader's ignored columns are the others, in this order
            out.append((name, ("ignored", n_ignored)))
            n_ignored += 1
    if with_cov and not any(what[0] == "cov" for _, what in out):
        out += covs
    if with_ids and id_key is None:
        out.insert(0, ("id", ("id",)))
    return out


def write_points_csv(path, points, cov=None, ids=None, *, like=None):
    """Write points (and optional (N, 3, 3) covariances and ids) in the format read_points_csv
    reads, to a path or an open text file; numbers as Python's repr (read back exactly).

    like: a PointSet whose layout to copy — its column names and order, id column, delimiter,
    and the texts of its ignored columns, copied unchanged (it must have as many points). Without
    it: columns id (if ids), x, y, z and the covariance's upper triangle (if cov), comma separated."""
    points = np.asarray(points, dtype=float)
    n = points.shape[0]
    if like is not None and len(like) != n:
        raise ValueError(f"like has {len(like)} points, but points has {n}")
    layout = _write_layout(like, ids is not None, cov is not None)
    delimiter = like.delimiter if like is not None else ","
    ignored_values = like.ignored_values if like is not None else None
    if cov is not None:
        cov = np.asarray(cov, dtype=float)
    id_array = ids.array if isinstance(ids, ColumnView) else (None if ids is None else list(ids))

    def column(what, lo, hi):
        """The texts of one column for rows lo..hi."""
        kind = what[0]
        if kind == "id":
            part = id_array[lo:hi]
            return part.tolist() if isinstance(part, np.ndarray) else list(part)
        if kind == "coord":
            return list(map(repr, points[lo:hi, what[1]].tolist()))
        if kind == "cov":
            i, j = _COV_ENTRIES[what[1]]
            return list(map(repr, cov[lo:hi, i, j].tolist()))
        if ignored_values is None:
            return [""] * (hi - lo)
        return ignored_values.column(what[1])[lo:hi].tolist()

    def write(f):
        if delimiter == " ":
            w = _BlankSeparatedWriter(f)
        else:
            w = csv.writer(f, delimiter=delimiter, lineterminator="\n")
        w.writerow([name for name, _ in layout])
        step = 1 << 14
        for lo in range(0, n, step):
            hi = min(lo + step, n)
            w.writerows(zip(*[column(what, lo, hi) for _, what in layout]))

    if hasattr(path, "write"):
        write(path)
    else:
        with open(path, "w", newline="", encoding="utf-8") as f:
            write(f)


class _BlankSeparatedWriter:
    """Rows separated by single spaces; fields that are empty or hold blanks or quotes are quoted
    (csv.writer leaves an empty field bare, which a run-of-blanks reader cannot see)."""

    def __init__(self, f):
        self.f = f

    def writerow(self, fields):
        self.f.write(" ".join(_quote_blank_separated(v) for v in fields) + "\n")

    def writerows(self, rows):
        for fields in rows:
            self.writerow(fields)


def _quote_blank_separated(text):
    if text and not re.search(r'[\s"]', text):
        return text
    return '"' + text.replace('"', '""') + '"'


def write_json(path, obj):
    """Write obj as indented JSON (a trailing newline) to a path."""
    Path(path).write_text(json.dumps(obj, indent=2) + "\n")


# --- the unit of covariance columns -------------------------------------------------------------

#: Units of covariance columns for ``cov_unit=`` / ``--cov-unit`` when the coordinates are in
#: metres: the factor taking each to m². (A number instead is the factor itself, e.g. 1e-8 for
#: covariances written in units of 10⁻⁸ m², as the paper's §7 gives them.)
COV_UNITS = {"m2": 1.0, "dm2": 1e-2, "cm2": 1e-4, "mm2": 1e-6}


def cov_unit_factor(cov_unit, name="cov_unit") -> float:
    """The factor taking covariances in ``cov_unit`` to the coordinates' unit squared: a name of
    COV_UNITS ("m2", "dm2", "cm2", "mm2"; also written "mm^2" or "mm²"; the coordinates are then
    metres) or a positive finite number (the factor itself)."""
    if isinstance(cov_unit, str):
        key = cov_unit.strip().lower().replace("²", "2").replace("^2", "2")
        if key in COV_UNITS:
            return COV_UNITS[key]
        try:
            value = float(key)
        except ValueError:
            value = None
    elif isinstance(cov_unit, (int, float, np.integer, np.floating)) and not isinstance(cov_unit, bool):
        value = float(cov_unit)
    else:
        value = None
    if value is None or not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be one of {', '.join(COV_UNITS)} (coordinates in metres) or a positive "
                         f"factor to the coordinates' unit squared, got {cov_unit!r}")
    return value


def with_cov_unit(ps: PointSet, cov_unit) -> PointSet:
    """The point set with its covariances converted from ``cov_unit`` (see cov_unit_factor) to
    the coordinates' unit squared; the same set when it has no covariances."""
    factor = cov_unit_factor(cov_unit)
    if ps.cov is None or factor == 1.0:
        return ps
    from dataclasses import replace

    cov = ps.cov * factor
    codes = covariance_defects(cov)
    if (codes == OUT_OF_RANGE).any():
        r = int(np.argmax(codes == OUT_OF_RANGE))
        line = ps.line_of(r)
        where = f"{ps.source}: line {line}" if line is not None else f"{ps.source}: point {r}"
        raise ValueError(f"{where}: covariance {COV_COLUMNS[0]}..{COV_COLUMNS[-1]} converted by {factor:g} "
                         f"{DEFECT_MESSAGES[OUT_OF_RANGE]}")
    return replace(ps, cov=cov)
