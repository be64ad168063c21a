"""Readers of trajectory files: TUM, KITTI and EuRoC, each with optional position covariances.

Layouts (one pose a line; blank lines and lines starting with # are skipped):

* TUM: ``timestamp tx ty tz qx qy qz qw`` separated by blanks (spaces or tabs), timestamp in
  seconds, the unit quaternion scalar last (the orientation of the body in the world frame).
* KITTI: ``r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz``, the 3×4 pose [R | t] row by row,
  separated by blanks; no timestamps (poses are matched by their index).
* EuRoC (``mav0/state_groundtruth_estimate0/data.csv``): ``timestamp, px, py, pz, qw, qx, qy, qz``
  separated by commas, timestamp in integer nanoseconds, the quaternion scalar first; the ground
  truth's 9 further columns (velocity, gyroscope and accelerometer biases) are read and ignored.

Each format may end with six more values ``cxx cxy cxz cyy cyz czz``: the upper triangle of the
position's 3×3 covariance (length unit squared), and after them six more, ``oxx oxy oxz oyy oyz
ozz``: the upper triangle of the orientation's covariance [rad²], of δ in R = exp([δ]×)·R̄ (a left
perturbation in the world frame, the frame of the positions; ``Trajectory.orientation_covariances``).
So a TUM line has 8, 14 or 20 values, a KITTI line 12, 18 or 24, an EuRoC line 8, 14, 20, 17, 23 or
29 (8 or 17, + 6 position, + 6 orientation); every line of a file has the same count. Every problem
is a ValueError naming the file, the line and the column.

Timestamps must not decrease. A timestamp repeated on consecutive lines (real files have them:
TUM fr2_desk's ground truth once, an EuRoC V1_02 estimate four times) keeps the first of those
lines: when the lines are identical nothing is lost; when they hold different poses, the first is
the one a nearest-in-time association would pair anyway (evo's takes the first of equally near
poses). Either way a :class:`TrajectoryWarning` names the lines left out, and the Trajectory's
``warnings`` repeat it.
"""

from __future__ import annotations

import os
import re
import warnings as _warnings

import numpy as np

from .._numbers import parse_number
from .._validate import DEFECT_MESSAGES, RANGE_MAX, covariance_defects
from ..io import COV_COLUMNS
from ..io._text import data_lines, read_text
from ._trajectory import Trajectory, TrajectoryWarning

__all__ = ["read_tum", "read_kitti", "read_euroc", "read_trajectory", "FORMATS", "COV_COLUMNS",
           "ORIENTATION_COV_COLUMNS"]

#: The orientation covariance's upper triangle [rad²], after the position covariance's columns.
ORIENTATION_COV_COLUMNS = ("oxx", "oxy", "oxz", "oyy", "oyz", "ozz")

FORMATS = ("tum", "kitti", "euroc")
_TUM = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
_KITTI = ("r11", "r12", "r13", "tx", "r21", "r22", "r23", "ty", "r31", "r32", "r33", "tz")
_EUROC = ("timestamp", "px", "py", "pz", "qw", "qx", "qy", "qz")
_EUROC_GT = _EUROC + ("vx", "vy", "vz", "bwx", "bwy", "bwz", "bax", "bay", "baz")
# column names by count of values per line: (names, has covariances)
_BOTH = COV_COLUMNS + ORIENTATION_COV_COLUMNS
_LAYOUTS = {
    "tum": {8: _TUM, 14: _TUM + COV_COLUMNS, 20: _TUM + _BOTH},
    "kitti": {12: _KITTI, 18: _KITTI + COV_COLUMNS, 24: _KITTI + _BOTH},
    "euroc": {8: _EUROC, 14: _EUROC + COV_COLUMNS, 20: _EUROC + _BOTH, 17: _EUROC_GT, 23: _EUROC_GT + COV_COLUMNS,
              29: _EUROC_GT + _BOTH},
}
# a unit quaternion / rotation matrix is accepted up to this deviation (rounded files), then made exact
_UNIT_TOL = 1e-2
_INTEGER = re.compile(r"[+-]?[0-9]+")


def _text(path):
    if not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    return read_text(path, "trajectory")  # the CSV reader's: UTF-8 (BOM dropped), no NUL, errors naming the file


def _rows(path, text, fmt):
    """(line numbers, rows of field strings) of the data lines."""
    lines, rows = [], []
    for lineno, s in data_lines(text):
        if fmt == "euroc":
            fields = [f.strip() for f in s.split(",")]
            if len(fields) > 1 and fields[-1] == "":  # a comma at the end of the line
                fields.pop()
        else:
            fields = s.split()
        lines.append(lineno)
        rows.append(fields)
    if not rows:
        raise ValueError(f"{path}: no poses (the file is empty or has only comments)")
    return lines, rows


def _layout(path, fmt, lines, rows):
    counts = _LAYOUTS[fmt]
    first = len(rows[0])
    known = sorted(counts)
    expected = ", ".join(str(c) for c in known[:-1]) + f" or {known[-1]}"
    delim = "commas" if fmt == "euroc" else "blanks"
    if first not in counts:
        hint = ""
        if fmt != "euroc" and "," in rows[0][0] and len(rows[0]) == 1:
            hint = " (the values are separated by commas: is this an EuRoC file?)"
        elif fmt == "euroc" and first == 1 and len(rows[0][0].split()) > 1:
            hint = " (the values are separated by blanks: is this a TUM or KITTI file?)"
        raise ValueError(f"{path}: line {lines[0]}: {first} value(s) separated by {delim}, expected {expected} "
                         f"for the {fmt.upper()} format{hint}")
    for lineno, r in zip(lines, rows):
        if len(r) != first:
            raise ValueError(f"{path}: line {lineno}: {len(r)} value(s), expected {first} as on line {lines[0]}")
    return counts[first]


def _numbers(path, lines, rows, names):
    """(N, k) float64 of the fields; the first bad field named by line and column."""
    text_ok = all(f.isascii() and "_" not in f for r in rows for f in r)
    try:
        values = np.array(rows, dtype=str).astype(np.float64) if text_ok else None
    except ValueError:
        values = None
    if values is None:
        for lineno, r in zip(lines, rows):
            for name, f in zip(names, r):
                if parse_number(f) is None:
                    raise ValueError(f"{path}: line {lineno}, column {name}: {f!r} is not a number")
        values = np.array(rows, dtype=str).astype(np.float64)
    bad = ~np.isfinite(values)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ValueError(f"{path}: line {lines[i]}, column {names[j]}: {rows[i][j]!r} is not finite")
    big = np.abs(values) > RANGE_MAX
    if big.any():
        i, j = np.argwhere(big)[0]
        raise ValueError(f"{path}: line {lines[i]}, column {names[j]}: {rows[i][j]} is out of range "
                         f"(magnitude > {RANGE_MAX:g}); rescale the data")
    return values


def _covariances(path, lines, upper, what="covariance cxx..czz"):
    n = upper.shape[0]
    cov = np.empty((n, 3, 3))
    for k, (i, j) in enumerate(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))):
        cov[:, i, j] = cov[:, j, i] = upper[:, k]
    codes = covariance_defects(cov)
    if codes.any():
        r = int(np.argmax(codes > 0))
        detail = DEFECT_MESSAGES[int(codes[r])]
        if "positive" in detail:
            detail += f" (eigenvalues {np.array2string(np.linalg.eigvalsh(cov[r]), precision=4)})"
        raise ValueError(f"{path}: line {lines[r]}: {what} {detail}")
    return cov


def _check_increasing(path, lines, t):
    bad = np.flatnonzero(np.diff(t) < 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise ValueError(f"{path}: line {lines[i]}: timestamp {float(t[i])!r} s is before the previous pose's "
                         f"{float(t[i - 1])!r} s (line {lines[i - 1]}); timestamps must increase")


def _repeated_timestamps(path, lines, rows, t):
    """(rows to keep, warning or None): of consecutive rows with one timestamp, the first is kept."""
    repeat = np.flatnonzero(np.diff(t) == 0) + 1
    if not repeat.size:
        return None, None
    keep = np.ones(t.shape[0], dtype=bool)
    keep[repeat] = False
    same, different = [], []
    for k in repeat.tolist():
        first = k - 1
        while not keep[first]:
            first -= 1
        (same if rows[k] == rows[first] else different).append(f"{lines[k]} (as {lines[first]})")
    parts = []
    if same:
        parts.append(f"line(s) {_listed(same)} repeat a line exactly")
    if different:
        parts.append(f"line(s) {_listed(different)} give another pose at the timestamp of an earlier line")
    message = (f"{path}: {'; '.join(parts)}; each timestamp is read once, from its first line "
               f"({repeat.size} line(s) left out)")
    return keep, message


def _listed(items, limit=10):
    return ", ".join(items[:limit]) + (f" and {len(items) - limit} more" if len(items) > limit else "")


def _unit_quaternions(path, lines, q, order):
    from scipy.spatial.transform import Rotation

    norm = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(~(np.abs(norm - 1.0) <= _UNIT_TOL))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{path}: line {lines[i]}: the quaternion ({order}) has norm {norm[i]:.6g}, not 1 "
                         f"(accepted within {_UNIT_TOL:g})")
    return Rotation.from_quat(q / norm[:, None])


def _finish(path, lines, rows, values, names, t, q_cols, order):
    """(positions, orientations, covariances, timestamps, warnings, orientation covariances) of the
    rows read."""
    warned = ()
    if t is not None:
        _check_increasing(path, lines, t)
        keep, message = _repeated_timestamps(path, lines, rows, t)
        if keep is not None:
            values, t = values[keep], t[keep]
            lines = [no for no, k in zip(lines, keep.tolist()) if k]
            _warnings.warn(message, TrajectoryWarning, stacklevel=3)
            warned = (message,)
    n = values.shape[0]
    col = {name: k for k, name in enumerate(names)}
    positions = values[:, [col[c] for c in names if c in ("tx", "ty", "tz", "px", "py", "pz")]]
    cov = _covariances(path, lines, values[:, [col[c] for c in COV_COLUMNS]]) if "czz" in col else None
    ocov = None
    if "ozz" in col:
        ocov = _covariances(path, lines, values[:, [col[c] for c in ORIENTATION_COV_COLUMNS]],
                            "orientation covariance oxx..ozz")
    rot = None
    if q_cols is not None:
        rot = _unit_quaternions(path, lines, values[:, [col[c] for c in q_cols]], order)
    assert positions.shape == (n, 3)
    return positions, rot, cov, t, warned, ocov


def read_tum(path) -> Trajectory:
    """Read a TUM trajectory (``timestamp tx ty tz qx qy qz qw [cxx cxy cxz cyy cyz czz [oxx oxy oxz oyy
    oyz ozz]]``; see the module docstring). Timestamps in seconds, positions in the file's unit (metres)."""
    text = _text(path)
    lines, rows = _rows(path, text, "tum")
    names = _layout(path, "tum", lines, rows)
    values = _numbers(path, lines, rows, names)
    t = values[:, 0].copy()
    positions, rot, cov, t, warned, ocov = _finish(path, lines, rows, values, names, t, ("qx", "qy", "qz", "qw"),
                                                   "qx qy qz qw")
    return Trajectory(positions=positions, timestamps=t, orientations=rot, covariances=cov, name=str(path),
                      warnings=warned, orientation_covariances=ocov)


def read_kitti(path) -> Trajectory:
    """Read a KITTI pose file (the 3×4 [R | t] row by row, ``[cxx ... czz]``; see the module
    docstring). No timestamps: such trajectories are matched pose by pose. R must be a rotation
    to within 1e-2 (max |RᵀR − I|, det R > 0); it is replaced by the nearest rotation."""
    from scipy.spatial.transform import Rotation

    text = _text(path)
    lines, rows = _rows(path, text, "kitti")
    names = _layout(path, "kitti", lines, rows)
    values = _numbers(path, lines, rows, names)
    positions, _, cov, _, _, ocov = _finish(path, lines, rows, values, names, None, None, "")
    M = values[:, [0, 1, 2, 4, 5, 6, 8, 9, 10]].reshape(-1, 3, 3)
    dev = np.abs(np.einsum("nji,njk->nik", M, M) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(M)
    bad = np.flatnonzero(~((dev <= _UNIT_TOL) & (det > 0)))
    if bad.size:
        i = int(bad[0])
        what = "a reflection (det < 0)" if det[i] <= 0 and dev[i] <= _UNIT_TOL else f"max |RᵀR − I| = {dev[i]:.3g}"
        raise ValueError(f"{path}: line {lines[i]}: r11..r33 is not a rotation ({what}; accepted within "
                         f"{_UNIT_TOL:g})")
    return Trajectory(positions=positions, timestamps=None, orientations=Rotation.from_matrix(M), covariances=cov,
                      name=str(path), orientation_covariances=ocov)


def read_euroc(path) -> Trajectory:
    """Read EuRoC ground truth or an estimate in its layout (``timestamp, px, py, pz, qw, qx, qy, qz``,
    optionally 9 ignored columns, optionally ``cxx, ..., czz``; see the module docstring). Timestamps are integer
    nanoseconds, returned in seconds (ns / 10⁹ correctly rounded)."""
    text = _text(path)
    lines, rows = _rows(path, text, "euroc")
    names = _layout(path, "euroc", lines, rows)
    values = _numbers(path, lines, rows, names)
    # nanoseconds beyond 2⁵³ are not exact in float64: divide the integers exactly, then round once
    t = np.array([int(r[0]) / 10**9 if _INTEGER.fullmatch(r[0]) else float(r[0]) / 1e9 for r in rows])
    positions, rot, cov, t, warned, ocov = _finish(path, lines, rows, values, names, t, ("qx", "qy", "qz", "qw"),
                                                   "qw qx qy qz")
    return Trajectory(positions=positions, timestamps=t, orientations=rot, covariances=cov, name=str(path),
                      warnings=warned, orientation_covariances=ocov)


def read_trajectory(path, format="auto") -> Trajectory:
    """Read a trajectory file in `format` ("tum", "kitti", "euroc"), or find it ("auto"): values
    separated by commas are EuRoC, by blanks 12, 18 or 24 values KITTI, otherwise TUM."""
    if format not in FORMATS + ("auto",):
        raise ValueError(f"format must be one of {FORMATS + ('auto',)}, got {format!r}")
    if format == "auto":
        format = _guess_format(path)
    return {"tum": read_tum, "kitti": read_kitti, "euroc": read_euroc}[format](path)


def _guess_format(path):
    text = _text(path)
    for _, s in data_lines(text):
        if "," in s:
            return "euroc"
        return "kitti" if len(s.split()) in (12, 18, 24) else "tum"
    raise ValueError(f"{path}: no poses (the file is empty or has only comments)")
