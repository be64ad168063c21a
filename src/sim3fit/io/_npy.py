"""Point files of numpy arrays: .npy (one (N, 3) array) and .npz (points, cov or cxx..czz, ids),
read without unpickling (allow_pickle=False semantics), every header checked before any memory is
taken for the data."""

from __future__ import annotations

import math
import os
import tokenize
import zipfile
import zlib

import numpy as np

from .._validate import points_shape_message
from ._columns import COV_COLUMNS, _covariance_matrices, _covariance_message, _first_covariance_defect, id_column_argument
from ._pointset import ColumnView, PointSet, _first_duplicate, _read_only, _strip, _text_array
from ._text import open_binary

_NPZ_LAYOUT = "points (N, 3), optional cov (N, 3, 3) or cxx..czz (N,), and ids (N,)"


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
    with open_binary(path, ".npy") as f:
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
    with open_binary(path, ".npz") as f:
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
