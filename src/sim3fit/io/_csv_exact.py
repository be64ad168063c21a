"""The exact CSV reader, row by row (the csv module and the number grammar of _numbers): the
header's layout, each row checked and converted, with the precise message for the first bad one;
and what both CSV readers share, the arrays they fill and the checks that need every row. The
fast reader (_csv_fast) must give what this one gives, and hands it what it cannot read."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from .._numbers import parse_number
from ._columns import _COV_ENTRIES, COORD_COLUMNS, COV_COLUMNS, _covariance_message, _first_covariance_defect
from ._pointset import ColumnView, PointSet, RowsView, _first_duplicate, _read_only, _text_array, _text_column
from ._text import read_records

# how the missing-column message names a delimiter: (what the header was split at, the other one)
_DELIMITER_WORDS = {",": ("commas", "a comma"), ";": ("semicolons", "a semicolon"), "\t": ("tabs", "a tab"),
                    " ": ("runs of blanks", "whitespace")}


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
    delimiter, rows = read_records(path, text, delimiter)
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
