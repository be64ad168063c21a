"""The columns of a point file, by name: the coordinates x, y, z, the six of the covariance's upper
triangle cxx..czz and the id column; the check of the covariances read from them, and their unit."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .._validate import ASYMMETRIC, DEFECT_MESSAGES, NOT_PSD, OUT_OF_RANGE, covariance_defects
from ._pointset import PointSet

COORD_COLUMNS = ("x", "y", "z")
COV_COLUMNS = ("cxx", "cxy", "cxz", "cyy", "cyz", "czz")
# (row, column) of each covariance column in the 3x3 matrix
_COV_ENTRIES = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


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
    cov = ps.cov * factor
    codes = covariance_defects(cov)
    if (codes == OUT_OF_RANGE).any():
        r = int(np.argmax(codes == OUT_OF_RANGE))
        line = ps.line_of(r)
        where = f"{ps.source}: line {line}" if line is not None else f"{ps.source}: point {r}"
        raise ValueError(f"{where}: covariance {COV_COLUMNS[0]}..{COV_COLUMNS[-1]} converted by {factor:g} "
                         f"{DEFECT_MESSAGES[OUT_OF_RANGE]}")
    return replace(ps, cov=cov)
