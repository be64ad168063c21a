"""read_points: a point file of any kind, its reader chosen by the file's suffix."""

from __future__ import annotations

from pathlib import Path

from ._columns import cov_unit_factor, id_column_argument, with_cov_unit
from ._csv import read_points_csv
from ._npy import read_points_npy, read_points_npz
from ._pointset import PointSet
from ._text import delimiter_argument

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
