"""Point files: CSV in, CSV/JSON out.

CSV format (one point per row, comma separated, a header row first):

* columns ``x, y, z`` (required), in any unit — the fit reports t in the destination's unit;
* an optional ``id`` column (any text, unique within the file); with ids in both files the points
  are matched by id, otherwise by row order;
* optional covariance columns ``cxx, cxy, cxz, cyy, cyz, czz`` (all six or none), the upper
  triangle of each point's covariance, in the coordinates' unit squared;
* lines starting with ``#`` and blank lines are ignored; header names are case-insensitive.

Every problem is a ValueError naming the file, the line and the column.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._validate import as_covariances

__all__ = ["PointSet", "read_points_csv", "write_points_csv", "match_points", "COV_COLUMNS"]

COORD_COLUMNS = ("x", "y", "z")
COV_COLUMNS = ("cxx", "cxy", "cxz", "cyy", "cyz", "czz")
_KNOWN = set(COORD_COLUMNS) | set(COV_COLUMNS) | {"id"}


@dataclass(frozen=True, eq=False)
class PointSet:
    """Points read from a file: (N, 3) coordinates, optional (N, 3, 3) covariances and ids."""

    points: np.ndarray
    cov: np.ndarray | None
    ids: tuple[str, ...] | None
    source: str = "<memory>"

    def __len__(self):
        return self.points.shape[0]


def _rows(path):
    """(line number, fields) of the non-comment, non-blank lines."""
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a directory, not a CSV file") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file (invalid UTF-8)") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror})") from None
    if "\x00" in text:
        raise ValueError(f"{path}: not a text file (contains NUL bytes)")
    out = []
    try:
        for lineno, fields in enumerate(csv.reader(text.splitlines()), start=1):
            if not fields or all(not f.strip() for f in fields) or fields[0].lstrip().startswith("#"):
                continue
            out.append((lineno, [f.strip() for f in fields]))
    except csv.Error as exc:
        raise ValueError(f"{path}: malformed CSV ({exc})") from None
    return out


def read_points_csv(path) -> PointSet:
    """Read a point file in the format of this module's docstring."""
    rows = _rows(path)
    if not rows:
        raise ValueError(f"{path}: empty file (expected a header row with x,y,z and data rows)")
    header_line, header = rows[0]
    names = [h.lower() for h in header]
    unknown = [h for h in names if h not in _KNOWN]
    if unknown:
        if all(_is_number(h) for h in header):
            raise ValueError(f"{path}: line {header_line}: no header row (expected column names x,y,z)")
        raise ValueError(
            f"{path}: line {header_line}: unknown column(s) {', '.join(map(repr, unknown))} "
            f"(expected x, y, z, optional id and {', '.join(COV_COLUMNS)})"
        )
    dup = sorted({h for h in names if names.count(h) > 1})
    if dup:
        raise ValueError(f"{path}: line {header_line}: duplicate column(s) {', '.join(dup)}")
    missing = [c for c in COORD_COLUMNS if c not in names]
    if missing:
        raise ValueError(f"{path}: line {header_line}: missing column(s) {', '.join(missing)}")
    cov_present = [c for c in COV_COLUMNS if c in names]
    if cov_present and len(cov_present) != len(COV_COLUMNS):
        lacking = [c for c in COV_COLUMNS if c not in names]
        raise ValueError(
            f"{path}: line {header_line}: covariance columns must be all six or none; "
            f"missing {', '.join(lacking)}"
        )
    data = rows[1:]
    if not data:
        raise ValueError(f"{path}: no data rows after the header")
    col = {h: i for i, h in enumerate(names)}
    numeric = list(COORD_COLUMNS) + (list(COV_COLUMNS) if cov_present else [])
    values = np.empty((len(data), len(numeric)))
    ids = [] if "id" in col else None
    lines = []
    for r, (lineno, fields) in enumerate(data):
        if len(fields) != len(names):
            raise ValueError(
                f"{path}: line {lineno}: {len(fields)} fields, but the header has {len(names)}"
            )
        for k, name in enumerate(numeric):
            text = fields[col[name]]
            try:
                v = float(text)
            except ValueError:
                raise ValueError(f"{path}: line {lineno}, column {name}: {text!r} is not a number") from None
            if not np.isfinite(v):
                raise ValueError(f"{path}: line {lineno}, column {name}: {text!r} is not finite")
            values[r, k] = v
        if ids is not None:
            ident = fields[col["id"]]
            if not ident:
                raise ValueError(f"{path}: line {lineno}: empty id")
            ids.append(ident)
        lines.append(lineno)
    if ids is not None:
        seen = {}
        for ident, lineno in zip(ids, lines):
            if ident in seen:
                raise ValueError(f"{path}: line {lineno}: duplicate id {ident!r} (first on line {seen[ident]})")
            seen[ident] = lineno
    points = np.ascontiguousarray(values[:, :3])
    cov = None
    if cov_present:
        c = values[:, 3:]
        cov = np.empty((len(data), 3, 3))
        cov[:, 0, 0], cov[:, 0, 1], cov[:, 0, 2] = c[:, 0], c[:, 1], c[:, 2]
        cov[:, 1, 1], cov[:, 1, 2], cov[:, 2, 2] = c[:, 3], c[:, 4], c[:, 5]
        cov[:, 1, 0], cov[:, 2, 0], cov[:, 2, 1] = c[:, 1], c[:, 2], c[:, 4]
        try:
            cov = as_covariances(cov, "covariance", len(data))
        except ValueError as exc:
            i = getattr(exc, "index", None)
            where = f"line {lines[i]}" if i is not None else "covariance columns"
            raise ValueError(f"{path}: {where}: {exc}") from None
    return PointSet(points=points, cov=cov, ids=tuple(ids) if ids is not None else None, source=str(path))


def _is_number(text):
    try:
        float(text)
        return True
    except ValueError:
        return False


def match_points(a: PointSet, b: PointSet, allow_unmatched=False):
    """Pair two point sets: by id when both have ids, else by row order.

    Returns (a_points, a_cov, b_points, b_cov, ids, unmatched) where unmatched lists the ids found
    in one file only (they are dropped when allow_unmatched, an error otherwise)."""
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
        return a.points, a.cov, b.points, b.cov, None, []
    index_b = {ident: i for i, ident in enumerate(b.ids)}
    common = [ident for ident in a.ids if ident in index_b]
    only_a = [ident for ident in a.ids if ident not in index_b]
    set_a = set(a.ids)
    only_b = [ident for ident in b.ids if ident not in set_a]
    unmatched = [f"{i} (only in {a.source})" for i in only_a] + [f"{i} (only in {b.source})" for i in only_b]
    if unmatched and not allow_unmatched:
        shown = ", ".join(unmatched[:10]) + (" ..." if len(unmatched) > 10 else "")
        raise ValueError(f"{len(unmatched)} unmatched id(s): {shown}; pass --allow-unmatched to fit the common ones")
    index_a = {ident: i for i, ident in enumerate(a.ids)}
    ia = np.array([index_a[i] for i in common], dtype=int)
    ib = np.array([index_b[i] for i in common], dtype=int)
    take = lambda arr, idx: None if arr is None else np.ascontiguousarray(arr[idx])
    return (take(a.points, ia), take(a.cov, ia), take(b.points, ib), take(b.cov, ib),
            tuple(common), unmatched)


def write_points_csv(path, points, cov=None, ids=None):
    """Write points (and optional covariances and ids) in the format read_points_csv reads."""
    points = np.asarray(points, dtype=float)
    header = (["id"] if ids is not None else []) + list(COORD_COLUMNS) + (list(COV_COLUMNS) if cov is not None else [])
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for i in range(points.shape[0]):
            row = ([ids[i]] if ids is not None else []) + [repr(float(v)) for v in points[i]]
            if cov is not None:
                C = cov[i]
                row += [repr(float(C[j, k])) for j, k in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))]
            w.writerow(row)


def write_json(path, obj):
    Path(path).write_text(json.dumps(obj, indent=2) + "\n")
