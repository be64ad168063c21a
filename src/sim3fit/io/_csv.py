"""Point files in CSV: read_points_csv (the fast reader, and the exact one where it must) and
write_points_csv (the layout of a file read, or id, x, y, z, cxx..czz). The format is in the
docstring of sim3fit.io."""

from __future__ import annotations

import csv
import re

import numpy as np

from ._columns import _COV_ENTRIES, COORD_COLUMNS, COV_COLUMNS, cov_unit_factor, id_column_argument, with_cov_unit
from ._csv_exact import _read_csv_exact
from ._csv_fast import _read_csv_fast
from ._pointset import ColumnView, PointSet
from ._text import delimiter_argument, text_bytes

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
    data = text_bytes(path)
    result = _read_csv_fast(path, data, delimiter, wanted_id, id_column) if fast else None
    if result is None:
        result = _read_csv_exact(path, data.decode("utf-8"), delimiter, wanted_id, id_column)
    return result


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
