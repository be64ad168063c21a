"""PointSet, what every reader of point files returns, and the array-backed sequences it holds:
ColumnView (ids, line numbers) and RowsView (the ignored columns' texts), with the text arrays
behind them and the finding of duplicate ids."""

from __future__ import annotations

import operator
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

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
    values = list(values) if not isinstance(values, np.ndarray) else values
    if not isinstance(values, np.ndarray):
        # numpy's text arrays drop trailing NULs ('p\x00' would be 'p'); files cannot hold them
        bad = next((v for v in values if isinstance(v, str) and "\x00" in v), None)
        if bad is not None:
            raise ValueError(f"ids must not contain NUL characters, got {bad!r}")
    return _text_column([np.array(values, dtype=_text_dtype()).reshape(-1)])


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
