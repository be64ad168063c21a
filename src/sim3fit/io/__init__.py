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

Where it is done (private modules): ``_text`` (the one text reader: bytes, lines, comments,
delimiters), ``_pointset`` (PointSet, ColumnView, RowsView), ``_columns`` (the column names, the
covariances' check and unit), ``_csv`` (reading and writing CSV) over ``_csv_fast`` (numpy's parser
block by block) and ``_csv_exact`` (row by row, with the precise messages), ``_npy`` (.npy and
.npz), ``_points`` (read_points), ``_pairing`` (pair_rows, match_points) and ``_json``.
"""

from ._columns import COORD_COLUMNS, COV_COLUMNS, COV_UNITS, cov_unit_factor, id_column_argument, with_cov_unit
from ._csv import read_points_csv, write_points_csv
from ._json import read_similarity_json, write_json
from ._npy import read_points_npy, read_points_npz
from ._pairing import match_points, pair_rows
from ._pointset import ColumnView, PointSet, RowsView
from ._points import read_points
from ._text import DELIMITERS, delimiter_argument, read_text

__all__ = ["PointSet", "ColumnView", "RowsView", "read_points", "read_points_csv", "read_points_npy",
           "read_points_npz", "write_points_csv", "match_points", "pair_rows", "write_json", "read_similarity_json",
           "read_text", "COORD_COLUMNS", "COV_COLUMNS", "DELIMITERS", "COV_UNITS", "cov_unit_factor", "with_cov_unit",
           "delimiter_argument", "id_column_argument"]
