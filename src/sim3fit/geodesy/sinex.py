"""SINEX solutions: station positions with their full, correlated covariance.

Reads the station coordinates of a SINEX file (Solution INdependent EXchange format, IERS,
version 2.x; the layout of SINEX 2.02, Appendix I), pairs two solutions by site, and writes
small solutions (for tests and examples):

* ``+SOLUTION/ESTIMATE``: the STAX, STAY, STAZ rows (1-based columns: index 2–6, type 8–13,
  site code 15–18, point code 20–21, solution number 23–26, epoch 28–39 as YY:DDD:SSSSS, unit
  41–44, constraint code 46, estimate 48–68, standard deviation 70–80; a row whose epoch has a
  four-digit year, YYYY:DDD:SSSSS as SINEX 2.10 and later write it, has the epoch at 28–41 and
  every later field two columns to the right); VELX, VELY, VELZ rows (unit ``m/y``, the same
  layout) are the velocities when every station has all three, and counted among the unused
  parameters otherwise; rows of other types (XPO, LOD, ...) are counted and not used;
* ``+SOLUTION/MATRIX_ESTIMATE {L|U} {COVA|CORR|INFO}`` (row index 2–6, column index 8–12, up to
  three values at 14–34, 36–56, 58–78; missing entries are zero): COVA is the covariance; CORR
  has the standard deviations on the diagonal and the correlations off it; INFO is the normal
  matrix N, inverted here over *all* the parameters (the stations' block of N⁻¹, not the inverse
  of N's station block);
* ``+SOLUTION/STATISTICS``: the ``VARIANCE FACTOR`` s0;
* ``+SOLUTION/EPOCHS`` (optional): each station solution's data start and end, its validity
  interval (blank-separated: site, point, solution, technique, start, end, mean epoch).

The variance factor (SINEX 2.02, Appendix II, eq. (9): K = s0·N⁻¹; Appendix I: the same factor
scales MATRIX_ESTIMATE and the standard deviations of ESTIMATE). COVA and CORR hold K itself and
are used as written; INFO holds N and gives K = s0·N⁻¹ (s0 = 1 when the file has no variance
factor). The standard deviations of ESTIMATE are compared with the square root of the matrix's
diagonal; where they disagree (some producers scale one and not the other, e.g. ITRF2005's files,
whose STD_DEV column carries sqrt(s0) and whose matrices do not) the solution carries a warning
saying so, and the matrix is still used as written.

Units: coordinates in metres (unit ``m``, the only one accepted for STA*), velocities in metres
per year (``m/y``, the only one accepted for VEL*), covariances in m², m²/y, m²/y².
Layout of the covariance (3N, 3N): point-major, rows 3α..3α+2 are X, Y, Z of station α, stations
in the order of their first STAX/STAY/STAZ row; the form ``fit_similarity`` takes.

Blocks the reader does not use (FILE/COMMENT, SITE/ID, ...) are skipped as the format allows,
free text included (Bernese writes FILE/COMMENT lines without the leading blank); only their
start and end lines are checked. The blocks above are read strictly.

Every problem is a ValueError that starts with the file's name and gives the 1-based line.
"""

from __future__ import annotations

import datetime as _dt
import gzip
import io as _io
import math
import os
import re
import warnings as _warnings
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.linalg as sla

from .. import _core
from .._numbers import parse_number
from .._validate import RANGE_MAX, RANGE_MIN, OptionError, _as_float_array
from .epochs import StationStates, _pair_rows, decimal_year

__all__ = ["SinexSolution", "SinexParameter", "SinexWarning", "read_sinex", "parse_sinex", "match_sinex",
           "diagonal_blocks", "station_parameters", "write_sinex"]

STATION_TYPES = ("STAX", "STAY", "STAZ")
VELOCITY_TYPES = ("VELX", "VELY", "VELZ")
_UNITS = {"STA": "m", "VEL": "m/y"}
MATRIX_KINDS = ("COVA", "CORR", "INFO")

# Tolerances: asymmetry/negative eigenvalues relative to the largest entry (as fit_similarity's),
# the agreement of STD_DEV with sqrt(diag) (STD_DEV is printed with ~6 digits), |correlation| ≤ 1.
_PSD_TOL = _core.PSD_TOL
_STD_AGREEMENT = 1e-3
_CORR_TOL = 1e-9
_PIVOT_TOL = _core.PIVOT_TOL  # a unit-diagonal matrix's Cholesky pivot² at or below it: singular


class SinexWarning(UserWarning):
    """Something in a SINEX file that the reader took as written but the user should know (the
    standard deviations disagree with the matrix, ...). Also listed in ``SinexSolution.warnings``."""


@dataclass(frozen=True, eq=False)
class SinexSolution:
    """The station positions of a SINEX solution and their full covariance, and the velocities
    where the file has them: :meth:`states` gives positions and velocities as
    :class:`~sim3fit.geodesy.epochs.StationStates`.

    Attributes
    ----------
    sites, point_codes, solution_numbers : tuple of str, one per station (as written, stripped).
    epochs : tuple of datetime.datetime (UTC) or None (epoch 00:000:00000), one per station.
    points : (N, 3) X, Y, Z [m], read-only.
    covariance : (3N, 3N) [m²], point-major (rows 3α..3α+2 are station α), read-only; K of the
        file (COVA, CORR) or s0·N⁻¹ (INFO).
    std_devs : (N, 3) the STD_DEV column of SOLUTION/ESTIMATE [m], as written.
    variance_factor : s0 of SOLUTION/STATISTICS, or None.
    matrix_kind, triangle : "COVA"/"CORR"/"INFO" and "L"/"U" (None without a matrix).
    lines : the 1-based line of each station's first row in SOLUTION/ESTIMATE.
    other_parameters : ((type, count), ...) of the parameters read but not used (XPO, ...;
        VELX, VELY, VELZ when not every station has all three).
    warnings : what the reader noticed and took as written (also issued as SinexWarning).
    source : the file's name as given.
    velocities : (N, 3) VELX, VELY, VELZ [m/y], read-only, or None (not every station has them).
    velocity_std_devs : (N, 3) their STD_DEV column [m/y], or None.
    pv_covariance : (6N, 6N) over the positions, then the velocities (sim3fit.geodesy.epochs)
        [m², m²/y, m²/y²], read-only, or None without velocities; ``covariance`` is its leading
        (3N, 3N) block.
    validity : per station, (data start, data end) of SOLUTION/EPOCHS (datetime, None where the
        file writes 00:000:00000), None for a station the block does not list; None without
        the block.
    """

    sites: tuple
    point_codes: tuple
    solution_numbers: tuple
    epochs: tuple
    points: np.ndarray
    covariance: np.ndarray
    std_devs: np.ndarray
    variance_factor: float | None
    matrix_kind: str | None
    triangle: str | None
    lines: tuple
    other_parameters: tuple = ()
    warnings: tuple = ()
    source: str = "<memory>"
    velocities: np.ndarray | None = None
    velocity_std_devs: np.ndarray | None = None
    pv_covariance: np.ndarray | None = None
    validity: tuple | None = None
    #: what besides the site code keys a station for pairing (sim3fit.geodesy.epochs.pair_stations)
    station_key = "point code"

    def __post_init__(self):
        for name in ("points", "covariance", "std_devs", "velocities", "velocity_std_devs", "pv_covariance"):
            if getattr(self, name) is None:
                continue
            a = np.array(getattr(self, name), dtype=float)
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @property
    def epoch_years(self) -> np.ndarray:
        """(N,) the stations' epochs as decimal years (sim3fit.geodesy.epochs); ValueError where a
        station has none (00:000:00000)."""
        missing = [i for i, e in enumerate(self.epochs) if e is None]
        if missing:
            i = missing[0]
            raise ValueError(f"{self.source}: line {self.lines[i]}: station {self.ids[i]} has no epoch "
                             "(00:000:00000), so its position cannot be moved in time")
        return np.array([decimal_year(e) for e in self.epochs])

    def states(self) -> StationStates:
        """The positions and velocities at the stations' epochs, with their (6N, 6N) covariance."""
        if self.velocities is None:
            counted = {t: c for t, c in self.other_parameters if t in VELOCITY_TYPES}
            how = (f" (it has {', '.join(f'{c} {t}' for t, c in counted.items())} rows, not all three for every "
                   "station)" if counted else "")
            raise ValueError(f"{self.source}: no velocities (VELX, VELY, VELZ of every station){how}")
        return StationStates(self.points, self.velocities, self.epoch_years, self.pv_covariance, self.ids)

    def __len__(self):
        return self.points.shape[0]

    @property
    def ids(self) -> tuple:
        """'SITE PT SOLN' of each station (site code, point code, solution number)."""
        return tuple(f"{s} {p} {n}" for s, p, n in zip(self.sites, self.point_codes, self.solution_numbers))

    @property
    def point_covariances(self) -> np.ndarray:
        """(N, 3, 3) the diagonal blocks of the covariance: what is left when the correlations
        between stations are ignored [m²]."""
        return diagonal_blocks(self.covariance)

    def line_of(self, row):
        return self.lines[row]

    def __repr__(self):
        return (f"SinexSolution(source={self.source!r}, stations={len(self)}, matrix={self.triangle} "
                f"{self.matrix_kind}, variance_factor={self.variance_factor})")


def diagonal_blocks(covariance) -> np.ndarray:
    """(N, 3, 3) the diagonal 3×3 blocks of a point-major (3N, 3N) covariance: each point's own
    covariance, without its correlations with the others."""
    C = _as_float_array(covariance, "covariance")
    n = C.shape[0] // 3 if C.ndim else 0
    if C.shape != (3 * n, 3 * n):
        raise ValueError(f"covariance must have shape (3N, 3N), got {C.shape}")
    return np.ascontiguousarray(C.reshape(n, 3, n, 3)[np.arange(n), :, np.arange(n), :])


# --- reading -------------------------------------------------------------------------------------

def _decode(data, source):
    """The text of a file's bytes (gzip-compressed or not), line ends kept."""
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError, zlib.error) as exc:
            raise ValueError(f"{source}: not a valid gzip file ({exc})") from None
    elif data[:2] == b"\x1f\x9d":
        raise ValueError(f"{source}: compressed with Unix compress (.Z), which Python cannot read; "
                         "decompress it first (uncompress or gzip -d)")
    if b"\x00" in data:
        raise ValueError(f"{source}: not a text file (contains NUL bytes)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")  # SINEX is ASCII; other bytes can only be in free text


_EPOCH = re.compile(r"(\d\d|\d\d\d\d):(\d\d\d):(\d\d\d\d\d)\Z", re.ASCII)  # ASCII digits only
_EPOCH_4 = re.compile(r"\d\d\d\d:\d\d\d:\d\d\d\d\d", re.ASCII)  # SINEX 2.10+: YYYY:DDD:SSSSS


def _lines(text):
    """(1-based number, text without its line end) of every line; \\n, \\r\\n and \\r end a line."""
    from ..io._text import numbered_lines  # the io package's text reader (imported here: not at start-up)

    return numbered_lines(text)


class _Block:
    def __init__(self, title, line):
        self.title = title
        self.line = line
        self.read = title.split()[0] in _READ_BLOCKS
        self.rows = []  # (line number, text)
        self.end = None


def _title(text):
    return " ".join(text[1:].split())


# The blocks whose lines the reader interprets: their lines must follow the format strictly. The
# lines of other blocks are not read, so they may hold free text (FILE/COMMENT of Bernese files).
_READ_BLOCKS = ("SOLUTION/ESTIMATE", "SOLUTION/MATRIX_ESTIMATE", "SOLUTION/STATISTICS", "SOLUTION/EPOCHS")
_BLOCK_TITLE = re.compile(r"[A-Z0-9_]+/[A-Z0-9_/]+")


def _structural(text, block):
    """Whether a line inside `block` (one the reader does not use) starts or ends a block or the
    file's end; any other line there is free text ("+/- 2 mm", "LOCAL_GEODETIC_DATUM: IGS20")."""
    if text.startswith("%ENDSNX"):
        return True
    if text[0] in "+-":
        title = _title(text)
        return title == block.title or bool(title and _BLOCK_TITLE.fullmatch(title.split(" ")[0]))
    return False


def _structure(lines, source):
    """The blocks of a SINEX file by title (a list each), after checking the header, the footer
    and that every block is closed."""
    if not lines or all(not t.strip() for _, t in lines):
        raise ValueError(f"{source}: empty file (expected a SINEX file starting with %=SNX)")
    first_no, first = next((n, t) for n, t in lines if t.strip())
    if not first.startswith("%=SNX"):
        raise ValueError(f"{source}: line {first_no}: not a SINEX file (the first line must start with "
                         f"'%=SNX', got {first[:20]!r})")
    blocks = {}
    current = None
    for no, text in lines:
        if no <= first_no:
            continue
        if not text.strip() or text[0] == "*":
            continue
        head = text[0]
        if current is not None and not current.read and not _structural(text, current):
            continue  # free text of a block the reader does not use
        if text.startswith("%ENDSNX"):
            if current is not None:
                raise ValueError(f"{source}: line {current.line}: block +{current.title} is not closed before "
                                 f"%ENDSNX (line {no})")
            rest = [n for n, t in lines if n > no and t.strip()]
            if rest:
                raise ValueError(f"{source}: line {rest[0]}: text after %ENDSNX (line {no}), the end of the file")
            return blocks
        if head == "+":
            title = _title(text)
            if current is not None:
                raise ValueError(f"{source}: line {current.line}: block +{current.title} is not closed before "
                                 f"+{title} (line {no})")
            if not title:
                raise ValueError(f"{source}: line {no}: a block start '+' without a title")
            current = _Block(title, no)
            blocks.setdefault(title.split()[0], []).append(current)
        elif head == "-":
            title = _title(text)
            if current is None:
                raise ValueError(f"{source}: line {no}: -{title} ends a block that was not started")
            if title != current.title:
                raise ValueError(f"{source}: line {no}: -{title} does not end the block +{current.title} "
                                 f"started on line {current.line}")
            current.end = no
            current = None
        elif head == " ":
            if current is None:
                raise ValueError(f"{source}: line {no}: a data line outside any block")
            current.rows.append((no, text))
        elif head == "%":
            raise ValueError(f"{source}: line {no}: {text[:8]!r} where only %ENDSNX, the last line, may start "
                             "with '%'")
        else:
            raise ValueError(f"{source}: line {no}: unexpected {head!r} in column 1 (a SINEX line starts with "
                             "'+', '-', '*', '%' or a blank)")
    if current is not None:
        raise ValueError(f"{source}: line {current.line}: block +{current.title} is never closed (the file "
                         "ends first)")
    raise ValueError(f"{source}: no %ENDSNX line at the end: the file is truncated")


def _number(field, source, no, columns, what, minimum=None):
    text = field.strip()
    v = parse_number(text, fortran_exponent=True, nonfinite=False)
    if v is None:
        shown = f"{text!r}" if text else "an empty field"
        raise ValueError(f"{source}: line {no}, columns {columns} ({what}): {shown} is not a number")
    if not math.isfinite(v):
        raise ValueError(f"{source}: line {no}, columns {columns} ({what}): {text!r} is beyond float64's range")
    if minimum is not None and v < minimum:
        raise ValueError(f"{source}: line {no}, columns {columns} ({what}): {text!r} must be >= {minimum:g}")
    return v


def _index(field, source, no, columns, what):
    text = field.strip()
    if not text.isdigit() or not text.isascii() or int(text) == 0:
        shown = f"{text!r}" if text else "an empty field"
        raise ValueError(f"{source}: line {no}, columns {columns} ({what}): {shown} is not a parameter index "
                         "(a positive integer)")
    return int(text)


def _epoch(field, source, no, columns="28-39"):
    text = field.strip()
    m = _EPOCH.match(text)
    if not m:
        raise ValueError(f"{source}: line {no}, columns {columns} (epoch): {text!r} is not an epoch YY:DDD:SSSSS "
                         "(or YYYY:DDD:SSSSS)")
    yy, doy, sec = (int(g) for g in m.groups())
    if yy == 0 and doy == 0 and sec == 0:
        return None
    if len(m.group(1)) == 4:
        year = yy
    else:
        year = 2000 + yy if yy <= 50 else 1900 + yy  # SINEX: YY <= 50 is 20YY, YY > 50 is 19YY
    days = 366 if (year % 4 == 0 and year % 100 != 0) or year % 400 == 0 else 365
    if not (1 <= doy <= days) or sec > 86400 or year < 1:
        raise ValueError(f"{source}: line {no}, columns {columns} (epoch): {text!r} has no such day or second "
                         f"(day of year 1-{days}, seconds 0-86400)")
    return _dt.datetime(year, 1, 1) + _dt.timedelta(days=doy - 1, seconds=sec)


# Blank separator columns (0-based) of the fixed layouts.
_ESTIMATE_BLANKS = (0, 6, 13, 18, 21, 26, 39, 44, 46, 68)
_ESTIMATE_LAYOUT = ("index 2-6, type 8-13, site 15-18, point 20-21, solution 23-26, epoch 28-39, unit 41-44, "
                    "constraint 46, estimate 48-68, std 70-80")
# With a four-digit year (YYYY:DDD:SSSSS, SINEX 2.10+) the epoch takes 28-41 and what follows
# moves two columns right.
_ESTIMATE_BLANKS_4 = (0, 6, 13, 18, 21, 26, 41, 46, 48, 70)
_ESTIMATE_LAYOUT_4 = ("index 2-6, type 8-13, site 15-18, point 20-21, solution 23-26, epoch 28-41 (YYYY:DDD:SSSSS), "
                      "unit 43-46, constraint 48, estimate 50-70, std 72-82")
_MATRIX_BLANKS = (0, 6, 12, 34, 56)
_MATRIX_FIELDS = ((13, 34, "14-34"), (35, 56, "36-56"), (57, 78, "58-78"))


def _layout_error(source, no, text, blanks, layout, block):
    for k in blanks:
        if k < len(text) and text[k] != " ":
            return ValueError(f"{source}: line {no}: not in the column layout of {block} (column {k + 1} should "
                              f"be blank; {layout})")
    return None


# The SOLUTION/ESTIMATE fields of a station that the reader takes by column (0-based [lo, hi)) and
# the writer must fit into them; the reader refuses the empty ones of _REQUIRED_FIELDS.
_ESTIMATE_FIELDS = {"type": (7, 13), "site": (14, 18), "point": (19, 21), "solution": (22, 26), "unit": (40, 44)}
_REQUIRED_FIELDS = ("type", "site")


def _field(text, name):
    lo, hi = _ESTIMATE_FIELDS[name]
    return text[lo:hi].strip()


class _Estimates:
    """The parsed SOLUTION/ESTIMATE block."""

    def __init__(self, block, source):
        self.index_line = {}  # parameter index -> line
        self.stations = {}  # (site, point, solution) -> {type: (index, value, std, line, epoch)}
        self.velocities = {}  # the same for VELX, VELY, VELZ
        self.order = []
        self.other = {}
        for no, text in block.rows:
            err = _layout_error(source, no, text, _ESTIMATE_BLANKS[:2], _ESTIMATE_LAYOUT, "SOLUTION/ESTIMATE")
            if err:
                raise err
            idx = _index(text[1:6], source, no, "2-6", "parameter index")
            if idx in self.index_line:
                raise ValueError(f"{source}: line {no}: parameter index {idx} repeated (first on line "
                                 f"{self.index_line[idx]})")
            self.index_line[idx] = no
            ptype = _field(text, "type")
            if not ptype:
                raise ValueError(f"{source}: line {no}, columns 8-13 (parameter type): an empty field")
            if ptype not in STATION_TYPES and ptype not in VELOCITY_TYPES:
                self.other[ptype] = self.other.get(ptype, 0) + 1
                continue
            shift = 2 if _EPOCH_4.fullmatch(text[27:41]) else 0  # the four-digit year of SINEX 2.10+
            blanks, layout = (_ESTIMATE_BLANKS_4, _ESTIMATE_LAYOUT_4) if shift else (_ESTIMATE_BLANKS,
                                                                                   _ESTIMATE_LAYOUT)
            err = _layout_error(source, no, text, blanks, layout, "SOLUTION/ESTIMATE")
            if err:
                raise err
            site = _field(text, "site")
            if not site:
                raise ValueError(f"{source}: line {no}, columns 15-18 (site code): an empty field")
            key = (site, _field(text, "point") or "-", _field(text, "solution") or "-")
            epoch = _epoch(text[27:39 + shift], source, no, f"28-{39 + shift}")
            unit = text[40 + shift:44 + shift].strip()
            expected = _UNITS[ptype[:3]]
            if unit != expected:
                raise ValueError(f"{source}: line {no}, columns {41 + shift}-{44 + shift} (unit): {ptype} is in "
                                 f"{unit!r}; expected {expected}")
            value = _number(text[47 + shift:68 + shift], source, no, f"{48 + shift}-{68 + shift}", "estimate")
            std = _number(text[69 + shift:], source, no, f"{70 + shift}-{80 + shift}", "standard deviation",
                          minimum=0.0)
            table = self.stations if ptype in STATION_TYPES else self.velocities
            if key not in table:
                table[key] = {}
                if table is self.stations:
                    self.order.append(key)
            comps = table[key]
            if ptype in comps:
                raise ValueError(f"{source}: line {no}: a second {ptype} for station {' '.join(key)} (first on line "
                                 f"{comps[ptype][3]})")
            comps[ptype] = (idx, value, std, no, epoch)


def _station_rows(est, source):
    """Per station (in file order): indices (3,), values (3,), stds (3,), epoch, first line."""
    out = []
    for key in est.order:
        comps = est.stations[key]
        first = min(c[3] for c in comps.values())
        missing = [t for t in STATION_TYPES if t not in comps]
        if missing:
            raise ValueError(f"{source}: line {first}: station {' '.join(key)} has "
                             f"{', '.join(t for t in STATION_TYPES if t in comps)} but no {', '.join(missing)}")
        epochs = {comps[t][4] for t in STATION_TYPES}
        if len(epochs) > 1:
            raise ValueError(f"{source}: line {first}: STAX, STAY, STAZ of station {' '.join(key)} have different "
                             "epochs")
        out.append((key, [comps[t][0] for t in STATION_TYPES], [comps[t][1] for t in STATION_TYPES],
                    [comps[t][2] for t in STATION_TYPES], comps["STAX"][4], first))
    return out


def _velocity_rows(est, source):
    """(indices (N, 3), values (N, 3), stds (N, 3), lines (N, 3)) of every station's VELX, VELY, VELZ, in the
    stations' order — or None, with the rows counted among the unused parameters, unless every
    station has all three (a velocity field covers the whole solution or is not one)."""
    vel = est.velocities
    for key in vel:
        if key not in est.stations:
            row = min(c[3] for c in vel[key].values())
            raise ValueError(f"{source}: line {row}: velocity of station {' '.join(key)}, which has no STAX, STAY, "
                             "STAZ")
    complete = bool(vel) and all(key in vel and len(vel[key]) == 3 for key in est.order)
    if not complete:
        for comps in vel.values():
            for t in comps:
                est.other[t] = est.other.get(t, 0) + 1
        return None
    rows = [[vel[key][t] for t in VELOCITY_TYPES] for key in est.order]
    return (np.array([[c[0] for c in r] for r in rows], dtype=np.int64),
            np.array([[c[1] for c in r] for r in rows], dtype=float),
            np.array([[c[2] for c in r] for r in rows], dtype=float),
            [[c[3] for c in r] for r in rows])


def _variance_factor(blocks, source):
    found = None
    for block in blocks.get("SOLUTION/STATISTICS", []):
        for no, text in block.rows:
            if text[1:31].strip().upper() != "VARIANCE FACTOR":
                continue
            if found is not None:
                raise ValueError(f"{source}: line {no}: a second VARIANCE FACTOR (first on line {found[1]})")
            v = _number(text[31:], source, no, "33-54", "VARIANCE FACTOR")
            if not v > 0.0:
                raise ValueError(f"{source}: line {no}, columns 33-54 (VARIANCE FACTOR): {v!r} must be positive")
            found = (v, no)
    return None if found is None else found[0]


_VALUE_CHARS = np.frombuffer(b" 0123456789+-.Ee", dtype=np.uint8)


def _matrix_entries_fast(block, triangle, index_line):
    """The entries of a well-formed matrix block, parsed column-wise by numpy (a large file has
    hundreds of thousands of lines); None at the first sign of anything unusual, which the
    line-by-line parser then reports with its line (it accepts exactly what this one does, and
    Fortran's D exponents besides)."""
    texts = [t for _, t in block.rows]
    if not texts or max(map(len, texts)) > 78:
        return None
    try:
        data = "".join(t.ljust(78) for t in texts).encode("ascii")
    except UnicodeEncodeError:
        return None
    m = len(texts)
    chars = np.frombuffer(data, dtype=np.uint8).reshape(m, 78)
    if (chars[:, list(_MATRIX_BLANKS)] != 32).any():
        return None
    fields = [chars[:, lo:hi] for lo, hi, _ in _MATRIX_FIELDS]
    present = np.stack([(f != 32).any(axis=1) for f in fields], axis=1)  # (m, 3)
    if not present[:, 0].all() or (present[:, 2] & ~present[:, 1]).any():
        return None
    if not np.isin(np.concatenate([f[p] for f, p in zip(fields, present.T)]).ravel(), _VALUE_CHARS).all():
        return None
    digits = chars[:, list(range(1, 6)) + list(range(7, 12))]
    if not np.isin(digits, np.frombuffer(b" 0123456789", dtype=np.uint8)).all():
        return None
    try:
        r = np.array(_fields(chars, 1, 6), dtype=np.int64)
        c = np.array(_fields(chars, 7, 12), dtype=np.int64)
        values = [np.array(_fields(chars[p], lo, hi), dtype=float) for (lo, hi, _), p in
                  zip(_MATRIX_FIELDS, present.T)]
    except ValueError:
        return None
    rows = np.concatenate([r[p] for p in present.T])
    cols = np.concatenate([c[p] + k for k, p in enumerate(present.T)])
    vals = np.concatenate(values)
    known = np.array(sorted(index_line), dtype=np.int64)
    if (r == 0).any() or (c == 0).any() or not np.all(np.isfinite(vals)):
        return None
    if not (np.isin(rows, known).all() and np.isin(cols, known).all()):
        return None
    if (triangle == "L" and (cols > rows).any()) or (triangle == "U" and (cols < rows).any()):
        return None
    key = np.sort(rows * (int(known.max()) + 3) + cols)
    if (key[1:] == key[:-1]).any():  # an entry given twice
        return None
    return rows, cols, vals


def _fields(chars, lo, hi):
    """The byte strings of columns [lo, hi) of a (m, 78) character array."""
    return np.ascontiguousarray(chars[:, lo:hi]).view(f"S{hi - lo}").ravel()


def _matrix_entries(block, source, triangle, index_line):
    """(rows, cols, values) of the matrix block (1-based parameter indices), checked."""
    fast = _matrix_entries_fast(block, triangle, index_line)
    if fast is not None:
        return fast
    seen = {}
    rows, cols, vals = [], [], []
    known = max(index_line) if index_line else 0
    for no, text in block.rows:
        err = _layout_error(source, no, text, _MATRIX_BLANKS, "row 2-6, column 8-12, values 14-34, 36-56, 58-78",
                            "SOLUTION/MATRIX_ESTIMATE")
        if err:
            raise err
        r = _index(text[1:6], source, no, "2-6", "row index")
        c = _index(text[7:12], source, no, "8-12", "column index")
        values = []
        for k, (lo, hi, cols_text) in enumerate(_MATRIX_FIELDS):
            field = text[lo:hi] if k < 2 else text[lo:]
            if not field.strip():
                rest = text[hi:] if k < 2 else ""
                if rest.strip():
                    raise ValueError(f"{source}: line {no}, columns {cols_text}: a blank value before further values")
                break
            values.append(_number(field, source, no, cols_text, "matrix value"))
        if not values:
            raise ValueError(f"{source}: line {no}: a matrix row without values (columns 14-34)")
        for k, v in enumerate(values):
            cc = c + k
            for what, i in (("row", r), ("column", cc)):
                if i not in index_line:
                    raise ValueError(f"{source}: line {no}: {what} index {i} is not a parameter of SOLUTION/ESTIMATE "
                                     f"({len(index_line)} parameters, indices up to {known})")
            if triangle == "L" and cc > r:
                raise ValueError(f"{source}: line {no}: entry ({r}, {cc}) lies above the diagonal, but the block is "
                                 "L (the lower triangle); is it a U matrix?")
            if triangle == "U" and cc < r:
                raise ValueError(f"{source}: line {no}: entry ({r}, {cc}) lies below the diagonal, but the block is "
                                 "U (the upper triangle); is it an L matrix?")
            if (r, cc) in seen:
                raise ValueError(f"{source}: line {no}: entry ({r}, {cc}) given twice (first on line {seen[(r, cc)]})")
            seen[(r, cc)] = no
            rows.append(r)
            cols.append(cc)
            vals.append(v)
    return np.array(rows, dtype=np.int64), np.array(cols, dtype=np.int64), np.array(vals, dtype=float)


def _first_failing_pivot(M):
    """0-based position of the first non-positive pivot of M's Cholesky factorisation, or None."""
    _, info = sla.lapack.dpotrf(np.array(M, dtype=float, order="F"), lower=1, clean=0, overwrite_a=1)
    return None if info == 0 else int(info) - 1


def _describe_param(stations, k):
    """Parameter k of the stations' (3N) positions, then (3N) velocities."""
    n = len(stations)
    key = stations[(k % (3 * n)) // 3][0]
    types = STATION_TYPES if k < 3 * n else VELOCITY_TYPES
    return f"{types[k % 3]} of station {' '.join(key)}"


def _station_matrix(block, source, est, stations, velocity_index=None):
    """The stations' (3N, 3N) covariance from the matrix block [m², m²/y, m²/y²] — (6N, 6N) over
    positions then velocities with velocity_index (N, 3) — with the block's kind and triangle."""
    words = block.title.split()
    if len(words) != 3 or words[1] not in ("L", "U") or words[2] not in MATRIX_KINDS:
        raise ValueError(f"{source}: line {block.line}: the matrix block must be titled SOLUTION/MATRIX_ESTIMATE "
                         f"L|U COVA|CORR|INFO, got +{block.title}")
    triangle, kind = words[1], words[2]
    r, c, v = _matrix_entries(block, source, triangle, est.index_line)
    sta_index = np.array([i for s in stations for i in s[1]], dtype=np.int64)  # (3N,) parameter indices
    if velocity_index is not None:
        sta_index = np.concatenate([sta_index, velocity_index.reshape(-1)])  # (6N,)
    if kind == "INFO":
        all_index = np.array(sorted(est.index_line), dtype=np.int64)
        pos = np.full(int(all_index.max()) + 1, -1, dtype=np.int64)
        pos[all_index] = np.arange(all_index.size)
        m = all_index.size
    else:
        pos = np.full(max(est.index_line) + 1, -1, dtype=np.int64)
        pos[sta_index] = np.arange(sta_index.size)
        m = sta_index.size
    pr, pc = pos[r], pos[c]
    keep = (pr >= 0) & (pc >= 0)
    pr, pc, v = pr[keep], pc[keep], v[keep]
    M = np.zeros((m, m))
    M[pr, pc] = v
    M[pc, pr] = v
    diag_given = np.zeros(m, dtype=bool)
    diag_given[pr[pr == pc]] = True
    station_pos = pos[sta_index]
    missing = np.flatnonzero(~diag_given[station_pos])
    if missing.size:
        k = int(missing[0])
        raise ValueError(f"{source}: line {est.index_line[int(sta_index[k])]}: parameter {int(sta_index[k])} "
                         f"({_describe_param(stations, k)}) has no diagonal entry in +{block.title} (line "
                         f"{block.line})")
    if kind == "CORR":
        sd = np.diag(M).copy()
        if (sd < 0).any():
            k = int(np.flatnonzero(sd < 0)[0])
            raise ValueError(f"{source}: +{block.title} (line {block.line}): the standard deviation of parameter "
                             f"{int(sta_index[k])} ({_describe_param(stations, k)}) is negative ({sd[k]:g})")
        off = M - np.diag(sd)
        worst = float(np.abs(off).max()) if m > 1 else 0.0
        if worst > 1.0 + _CORR_TOL:
            i, j = np.unravel_index(int(np.argmax(np.abs(off))), off.shape)
            raise ValueError(f"{source}: +{block.title} (line {block.line}): the correlation of parameters "
                             f"{int(sta_index[i])} and {int(sta_index[j])} is {off[i, j]:.6g}, outside [-1, 1]")
        M = off * sd[:, None] * sd[None, :] + np.diag(sd * sd)
    elif kind == "INFO":
        d = np.diag(M).copy()
        bad = np.flatnonzero(~(d > 0))
        inv_order = {int(p): i for i, p in enumerate(all_index)}
        if bad.size:
            p = int(all_index[bad[0]])
            raise ValueError(f"{source}: line {est.index_line[p]}: the normal matrix (INFO, line {block.line}) has "
                             f"diagonal {d[bad[0]]:g} for parameter {p}; it must be positive to be inverted")
        Lf, isd, k = _equilibrated_cholesky(M)
        if k is not None:
            p = int(all_index[k])
            raise ValueError(f"{source}: +{block.title} (line {block.line}): the normal matrix is not positive "
                             "definite, so it has no inverse (a network without datum constraints?); the first "
                             f"failing pivot is at parameter {p} (line {est.index_line[p]})")
        cf = (Lf, True)
        cols_sta = np.array([inv_order[int(p)] for p in sta_index], dtype=np.int64)
        E = np.zeros((m, sta_index.size))
        E[cols_sta, np.arange(sta_index.size)] = isd[cols_sta]
        X = sla.cho_solve(cf, E, check_finite=False)
        M = X[cols_sta] * isd[cols_sta][:, None]
        M = 0.5 * (M + M.T)
    return M, kind, triangle


def _equilibrated_cholesky(M):
    """(L, 1/sqrt(diag M), None) with L the Cholesky factor of M scaled to unit diagonal, or
    (None, None, k) when M (a normal matrix, or a covariance to invert) is not positive definite
    to float64's precision, k the 0-based position of the first failing pivot."""
    d = np.diag(M)
    if not np.all(d > 0):
        return None, None, int(np.flatnonzero(~(d > 0))[0])
    isd = 1.0 / np.sqrt(d)
    Lf, info = sla.lapack.dpotrf(np.asfortranarray(M * isd[:, None] * isd[None, :]), lower=1, clean=1)
    if info != 0:
        return None, None, int(info) - 1
    pivots = np.diag(Lf) ** 2
    if not pivots.min() > _PIVOT_TOL:
        return None, None, int(np.argmin(pivots))
    return Lf, isd, None


def _psd_failure(M):
    """0-based position of the first parameter through which the covariance M is not positive
    semi-definite beyond rounding (tested on M over its largest entry), or None."""
    big = float(np.abs(M).max()) if M.size else 0.0
    if big == 0.0:
        return None
    return _first_failing_pivot(M / big + _PSD_TOL * np.eye(M.shape[0]))


def _size_failure(M):
    """The largest |entry| of M when M is not finite or outside [RANGE_MIN, RANGE_MAX] (where float64
    products and inverses over- or underflow) and not zero, else None."""
    size = float(np.abs(M).max()) if M.size else 0.0
    if not np.all(np.isfinite(M)) or not (size == 0.0 or RANGE_MIN <= size <= RANGE_MAX):
        return size
    return None


def _check_psd(M, source, block, stations, velocity_lines=None):
    fail = _psd_failure(M)
    if fail is not None:
        n3 = 3 * len(stations)
        line = (stations[fail // 3][5] if fail < n3 or velocity_lines is None else
                velocity_lines[(fail - n3) // 3][(fail - n3) % 3])
        raise ValueError(f"{source}: +{block.title} (line {block.line}): the covariance of the stations is not "
                         f"positive semi-definite (its leading block through {_describe_param(stations, fail)}, "
                         f"line {line}, has a negative eigenvalue)")


def _std_warning(cov, stds, vf):
    """A warning when the STD_DEV column disagrees with sqrt(diag(cov)), else None."""
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    given = stds.reshape(-1)
    use = (sd > 0) & (given > 0)
    if not use.any():
        return None
    with np.errstate(over="ignore"):
        ratio = given[use] / sd[use]
    lo, hi = float(ratio.min()), float(ratio.max())
    if hi - 1.0 <= _STD_AGREEMENT and 1.0 - lo <= _STD_AGREEMENT:
        return None
    text = (f"the STD_DEV column of SOLUTION/ESTIMATE is {lo:.6g} to {hi:.6g} times the square root of the "
            "matrix's diagonal (expected 1: SINEX scales both by the same variance factor)")
    med = float(np.median(ratio))
    if vf is not None and abs(med * med / vf - 1.0) <= 10 * _STD_AGREEMENT:
        text += (f"; the ratio is the square root of the VARIANCE FACTOR {vf:g}, so the matrix seems not to be "
                 "scaled by it")
    elif vf is not None and abs(med * med * vf - 1.0) <= 10 * _STD_AGREEMENT:
        text += f"; the ratio is 1/sqrt of the VARIANCE FACTOR {vf:g}"
    return text + ". The matrix is used as written"


def _solution_epochs(blocks, source, stations):
    """Per station, (data start, data end) of SOLUTION/EPOCHS (datetime or None for 00:000:00000),
    or None for a station the block does not list; None when the file has no such block. A row:
    site code, point code, solution number, technique, start, end, mean epoch (blank separated)."""
    found = blocks.get("SOLUTION/EPOCHS", [])
    if not found:
        return None
    if len(found) > 1:
        raise ValueError(f"{source}: line {found[1].line}: a second +SOLUTION/EPOCHS block (first on line "
                         f"{found[0].line})")
    table = {}
    for no, text in found[0].rows:
        spans = [(m.group(), f"{m.start() + 1}-{m.end()}") for m in re.finditer(r"\S+", text)]
        words = [w for w, _ in spans]
        if len(words) != 7:
            raise ValueError(f"{source}: line {no}: a SOLUTION/EPOCHS row has 7 fields (site, point, solution, "
                             f"technique, data start, data end, mean epoch), got {len(words)}")
        key = (words[0], words[1], words[2])
        if key in table:
            raise ValueError(f"{source}: line {no}: station {' '.join(key)} is listed twice in SOLUTION/EPOCHS "
                             f"(first on line {table[key][2]})")
        start = _epoch(words[4], source, no, spans[4][1])
        end = _epoch(words[5], source, no, spans[5][1])
        _epoch(words[6], source, no, spans[6][1])
        if start is not None and end is not None and end < start:
            raise ValueError(f"{source}: line {no}: station {' '.join(key)} ends ({words[5]}) before it starts "
                             f"({words[4]})")
        table[key] = (start, end, no)
    return tuple((table[s[0]][0], table[s[0]][1]) if s[0] in table else None for s in stations)


def parse_sinex(data, source="<data>", *, allow_no_matrix=False) -> SinexSolution:
    """The station positions and covariance of a SINEX file's contents (bytes, gzip-compressed or
    not, or str). See :func:`read_sinex`."""
    if not isinstance(data, (str, bytes, bytearray, memoryview)):
        raise ValueError(f"data must be bytes or str (the contents of a SINEX file), got {type(data).__name__}")
    text = data if isinstance(data, str) else _decode(bytes(data), source)
    if "\x00" in text:
        raise ValueError(f"{source}: not a text file (contains NUL bytes)")
    blocks = _structure(_lines(text), source)
    found = blocks.get("SOLUTION/ESTIMATE", [])
    if not found:
        raise ValueError(f"{source}: no +SOLUTION/ESTIMATE block: the file holds no estimates")
    if len(found) > 1:
        raise ValueError(f"{source}: line {found[1].line}: a second +SOLUTION/ESTIMATE block (first on line "
                         f"{found[0].line})")
    est = _Estimates(found[0], source)
    stations = _station_rows(est, source)
    if not stations:
        raise ValueError(f"{source}: line {found[0].line}: SOLUTION/ESTIMATE has no station coordinates "
                         "(STAX, STAY, STAZ)")
    velocity = _velocity_rows(est, source)
    velocity_index, velocities, velocity_stds, velocity_lines = velocity if velocity is not None else (None,) * 4
    vf = _variance_factor(blocks, source)
    mats = blocks.get("SOLUTION/MATRIX_ESTIMATE", [])
    notes = []
    if len(mats) > 1:
        raise ValueError(f"{source}: line {mats[1].line}: a second +SOLUTION/MATRIX_ESTIMATE block (first on line "
                         f"{mats[0].line}); expected one")
    stds = np.array([s[3] for s in stations], dtype=float)
    all_stds = stds if velocity is None else np.concatenate([stds.reshape(-1), velocity_stds.reshape(-1)])
    points = np.array([s[2] for s in stations], dtype=float)
    big = float(np.abs(points).max())
    if big > RANGE_MAX:
        k = int(np.argmax(np.abs(points).max(axis=1)))
        raise ValueError(f"{source}: line {stations[k][5]}: station {' '.join(stations[k][0])} has a coordinate of "
                         f"{big:.3g} m, beyond what float64 can square safely")
    if mats:
        with np.errstate(all="ignore"):
            cov, kind, triangle = _station_matrix(mats[0], source, est, stations, velocity_index)
            if kind == "INFO" and vf is not None:
                cov = vf * cov  # K = s0·N⁻¹ (SINEX 2.02, Appendix II, eq. (9))
        size = _size_failure(cov)
        if size is not None:
            raise ValueError(f"{source}: +{mats[0].title} (line {mats[0].line}): the covariance of the stations has "
                             f"entries of size {size:.3g} m², outside [{RANGE_MIN:g}, {RANGE_MAX:g}], where float64 "
                             "products and inverses over- or underflow")
        if kind != "INFO":
            _check_psd(cov, source, mats[0], stations, velocity_lines)
        w = _std_warning(cov, all_stds, vf)
        if w:
            notes.append(w)
    elif allow_no_matrix:
        with np.errstate(over="ignore"):
            cov = np.diag((all_stds ** 2).reshape(-1))
        size = float(cov.max())
        if not (size == 0.0 or RANGE_MIN <= size <= RANGE_MAX):
            raise ValueError(f"{source}: the standard deviations of SOLUTION/ESTIMATE give variances of size "
                             f"{size:.3g} m², outside [{RANGE_MIN:g}, {RANGE_MAX:g}]")
        kind = triangle = None
        notes.append("no SOLUTION/MATRIX_ESTIMATE block: the covariance is diagonal, from the STD_DEV column "
                     "(the correlations, within and between stations, are unknown)")
    else:
        raise OptionError(f"{source}: no +SOLUTION/MATRIX_ESTIMATE block, so no covariance of the stations "
                          "({how} to use the standard deviations of SOLUTION/ESTIMATE alone, without "
                          "correlations)", "allow_no_matrix")
    n3 = 3 * len(stations)
    pv_cov = cov if velocity is not None else None
    if pv_cov is not None:
        cov = pv_cov[:n3, :n3]
    for w in notes:
        _warnings.warn(f"{source}: {w}", SinexWarning, stacklevel=3)
    return SinexSolution(
        sites=tuple(s[0][0] for s in stations), point_codes=tuple(s[0][1] for s in stations),
        solution_numbers=tuple(s[0][2] for s in stations), epochs=tuple(s[4] for s in stations),
        points=points, covariance=cov, std_devs=stds,
        variance_factor=vf, matrix_kind=kind, triangle=triangle, lines=tuple(s[5] for s in stations),
        other_parameters=tuple(sorted(est.other.items())), warnings=tuple(f"{source}: {w}" for w in notes),
        source=source, velocities=velocities, velocity_std_devs=velocity_stds, pv_covariance=pv_cov,
        validity=_solution_epochs(blocks, source, stations))


def read_sinex(path, *, allow_no_matrix=False) -> SinexSolution:
    """Read the station positions of a SINEX file (plain or gzip-compressed) with their full
    covariance.

    Returns a :class:`SinexSolution`: points (N, 3) [m] and covariance (3N, 3N) [m²] point-major
    (rows 3α..3α+2 are station α), with site codes, point codes, solution numbers and epochs.
    COVA and CORR matrices are used as written; INFO (the normal matrix N) gives s0·N⁻¹, s0 the
    VARIANCE FACTOR (1 without one). Without a matrix block the file is refused unless
    ``allow_no_matrix``, which takes the standard deviations of SOLUTION/ESTIMATE alone (a
    diagonal covariance, with a warning).

    Raises ValueError, starting with the path and giving the line, for anything malformed:
    missing or unterminated blocks, numbers, indices out of range, entries given twice or on the
    wrong side of the diagonal, a matrix that is not positive (semi-)definite, stations without
    all of STAX, STAY, STAZ, ...
    """
    if not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    from ..io._text import read_bytes  # the CSV reader's, with its messages (imported here: not at start-up)

    return parse_sinex(read_bytes(path, "SINEX"), str(path), allow_no_matrix=allow_no_matrix)


# --- pairing two solutions -----------------------------------------------------------------------

def match_sinex(a: SinexSolution, b: SinexSolution, *, allow_unmatched=False):
    """Pair the stations of two solutions by site.

    The rule (sim3fit.geodesy.epochs.pair_stations's): stations are keyed by (site code, point
    code). A key with one solution in each file pairs those two, whatever their solution numbers
    (a station renumbered between two campaigns is still one station). A key with several
    solutions in either file (a site split at discontinuities: equipment changes, earthquakes)
    pairs solution with solution: by overlapping validity intervals (SOLUTION/EPOCHS) where both
    files give them, else by solution number; the others are unmatched. Unmatched stations are an
    error unless ``allow_unmatched``.

    Returns (a_points, a_cov, b_points, b_cov, ids, unmatched) in the order of ``a``: points
    (M, 3) [m], covariances (3M, 3M) [m²] point-major — the rows and columns of the common
    stations, correlations among them kept; ids 'SITE PT' (with ' SOLN' where paired by solution
    number); unmatched as 'SITE PT SOLN (only in {file}, line {n})'.
    """
    for name, sol in (("a", a), ("b", b)):
        if not isinstance(sol, SinexSolution):
            raise ValueError(f"{name} must be a SinexSolution (from read_sinex or parse_sinex), got "
                             f"{type(sol).__name__}")
    rows_a, rows_b, ids, unmatched = _pair_rows(a, b)
    if unmatched and not allow_unmatched:
        shown = ", ".join(unmatched[:10]) + (" ..." if len(unmatched) > 10 else "")
        raise OptionError(f"{len(unmatched)} unmatched station(s): {shown}; "
                          "{how} to fit the common ones", "allow_unmatched")

    def take(sol, rows):
        k = (3 * rows[:, None] + np.arange(3)).reshape(-1)
        return np.ascontiguousarray(sol.points[rows]), np.ascontiguousarray(sol.covariance[np.ix_(k, k)])

    pa, ca = take(a, rows_a)
    pb, cb = take(b, rows_b)
    return pa, ca, pb, cb, ids, unmatched


# --- writing -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SinexParameter:
    """One row of SOLUTION/ESTIMATE: type (STAX, VELX, ...), site code, point code, solution
    number, epoch (datetime or None), unit and value."""

    type: str
    site: str
    value: float
    point: str = "A"
    solution: str = "1"
    epoch: _dt.datetime | None = None
    unit: str = "m"


def station_parameters(sites, points, *, point_codes=None, solution_numbers=None, epochs=None, velocities=None):
    """The STAX, STAY, STAZ parameters of stations (points (N, 3) [m]), in point-major order;
    with ``velocities`` (N, 3) [m/y], then their VELX, VELY, VELZ in the same order — the layout
    of a (6N, 6N) states covariance (sim3fit.geodesy.epochs)."""
    points = _as_float_array(points, "points").reshape(-1, 3)
    n = points.shape[0]
    is_sequence = hasattr(sites, "__len__") and not isinstance(sites, str)
    if not is_sequence or len(sites) != n:
        got = len(sites) if is_sequence else type(sites).__name__
        raise ValueError(f"sites must be a sequence of {n} site code(s), got {got}")
    pcs = point_codes or ["A"] * n
    sns = solution_numbers or ["1"] * n
    eps = epochs or [None] * n
    out = [SinexParameter(t, sites[i], float(points[i, k]), pcs[i], str(sns[i]), eps[i])
           for i in range(n) for k, t in enumerate(STATION_TYPES)]
    if velocities is not None:
        v = _as_float_array(velocities, "velocities")
        if v.shape != points.shape:
            raise ValueError(f"velocities must have the shape of points, {points.shape}, got {v.shape}")
        out += [SinexParameter(t, sites[i], float(v[i, k]), pcs[i], str(sns[i]), eps[i], unit="m/y")
                for i in range(n) for k, t in enumerate(VELOCITY_TYPES)]
    return out


def _fmt_epoch(epoch):
    if epoch is None:
        return "00:000:00000"
    start = _dt.datetime(epoch.year, 1, 1)
    delta = epoch - start
    return f"{epoch.year % 100:02d}:{delta.days + 1:03d}:{int(round(delta.seconds + delta.microseconds * 1e-6)):05d}"


def _fmt(v, width=21, digits=14):
    text = f"{v:{width}.{digits}E}"
    if len(text) > width:
        raise ValueError(f"{v!r} does not fit the {width}-character field of SINEX")
    return text


def _check_writable(parameters, K, kind):
    """Refuse what read_sinex would refuse in the file write_sinex writes, by the reader's tests."""
    for i, q in enumerate(parameters):
        for name in _ESTIMATE_FIELDS:
            text = str(getattr(q, name))
            lo, hi = _ESTIMATE_FIELDS[name]
            if len(text) > hi - lo:
                raise ValueError(f"parameters[{i}]: {name} {text!r} does not fit the SINEX field of {hi - lo} "
                                 f"characters (columns {lo + 1}-{hi})")
            if name in _REQUIRED_FIELDS and not text.strip():
                raise ValueError(f"parameters[{i}]: {name} {text!r} is empty (columns {lo + 1}-{hi})")

    def describe(k):
        return f"parameter {k + 1}, {parameters[k].type} of station {parameters[k].site}"

    if not np.all(np.isfinite(K)):
        i, j = (int(v) for v in np.argwhere(~np.isfinite(K))[0])
        raise ValueError(f"covariance contains NaN or Inf (first at row {i}, column {j})")
    size = _size_failure(K)
    if size is not None:
        raise ValueError(f"covariance has entries of size {size:.3g}, outside [{RANGE_MIN:g}, {RANGE_MAX:g}], "
                         "where float64 products and inverses over- or underflow")
    if kind == "INFO":
        k = _equilibrated_cholesky(K)[2]
        if k is not None:
            raise ValueError(f"covariance is not positive definite, so kind='INFO' cannot write its inverse (the "
                             f"first failing pivot is at {describe(k)})")
    else:
        k = _psd_failure(K)
        if k is not None:
            raise ValueError(f"covariance is not positive semi-definite (its leading block through {describe(k)}, "
                             "has a negative eigenvalue)")


def write_sinex(path_or_file, parameters, covariance, *, kind="COVA", triangle="L", variance_factor=None,
                omit_zeros=False, solution_epochs=None):
    """Write a SINEX 2.02 file: SOLUTION/STATISTICS (with the VARIANCE FACTOR, if given),
    SOLUTION/ESTIMATE (the parameters, STD_DEV = sqrt of the covariance's diagonal) and
    SOLUTION/MATRIX_ESTIMATE {triangle} {kind} of the (P, P) covariance K [unit²] of the P
    parameters: COVA writes K, CORR the standard deviations on the diagonal and the correlations
    off it, INFO the normal matrix N = s0·K⁻¹ (so that read_sinex gives K back). ``omit_zeros``
    leaves out the lines whose values are all zero (SINEX reads missing entries as zero).
    ``solution_epochs``: rows (site, point, solution, data start, data end) of a SOLUTION/EPOCHS
    block (datetimes, None for 00:000:00000; technique P, mean epoch the middle)."""
    if kind not in MATRIX_KINDS or triangle not in ("L", "U"):
        raise ValueError(f"kind must be one of {MATRIX_KINDS} and triangle 'L' or 'U', got {kind!r}, {triangle!r}")
    K = np.asarray(covariance, dtype=float)
    p = len(parameters)
    if K.shape != (p, p):
        raise ValueError(f"covariance must have shape ({p}, {p}) for {p} parameters, got {K.shape}")
    _check_writable(parameters, K, kind)
    sd = np.sqrt(np.clip(np.diag(K), 0.0, None))
    if kind == "COVA":
        M = K
    elif kind == "CORR":
        with np.errstate(divide="ignore", invalid="ignore"):
            M = np.where(np.outer(sd, sd) > 0, K / np.outer(sd, sd), 0.0)
        M[np.diag_indices(p)] = sd
    else:
        M = (1.0 if variance_factor is None else variance_factor) * np.linalg.inv(K)
        M = 0.5 * (M + M.T)
    out = _io.StringIO()
    out.write(f"%=SNX 2.02 SIM 00:000:00000 SIM 00:000:00000 00:000:00000 P {p:05d} 2 S\n")
    out.write("*-------------------------------------------------------------------------------\n")
    if variance_factor is not None:
        out.write("+SOLUTION/STATISTICS\n")
        out.write(f" {'VARIANCE FACTOR':30s} {variance_factor:22.15E}\n")
        out.write("-SOLUTION/STATISTICS\n")
    if solution_epochs is not None:
        out.write("+SOLUTION/EPOCHS\n")
        out.write("*CODE PT SOLN T _DATA_START_ __DATA_END__ _MEAN_EPOCH_\n")
        for site, point, soln, start, end in solution_epochs:
            mean = start + (end - start) / 2 if start is not None and end is not None else None
            out.write(f" {site:4s} {point:>2s} {soln:>4s} P {_fmt_epoch(start)} {_fmt_epoch(end)} "
                      f"{_fmt_epoch(mean)}\n")
        out.write("-SOLUTION/EPOCHS\n")
    out.write("+SOLUTION/ESTIMATE\n")
    out.write("*INDEX TYPE__ CODE PT SOLN _REF_EPOCH__ UNIT S __ESTIMATED VALUE____ _STD_DEV__\n")
    for i, q in enumerate(parameters):
        out.write(f" {i + 1:5d} {q.type:6s} {q.site:4s} {q.point:>2s} {q.solution:>4s} {_fmt_epoch(q.epoch)} "
                  f"{q.unit:4s} 2 {_fmt(q.value)} {_fmt(sd[i], 11, 5)}\n")
    out.write("-SOLUTION/ESTIMATE\n")
    title = f"SOLUTION/MATRIX_ESTIMATE {triangle} {kind}"
    out.write(f"+{title}\n")
    out.write("*PARA1 PARA2 ____PARA2+0__________ ____PARA2+1__________ ____PARA2+2__________\n")
    for r in range(p):
        cols = range(0, r + 1) if triangle == "L" else range(r, p)
        cols = list(cols)
        for k in range(0, len(cols), 3):
            chunk = cols[k:k + 3]
            vals = [M[r, c] for c in chunk]
            if omit_zeros and not any(vals):
                continue
            out.write(f" {r + 1:5d} {chunk[0] + 1:5d} " + " ".join(_fmt(v) for v in vals) + "\n")
    out.write(f"-{title}\n")
    out.write("%ENDSNX\n")
    text = out.getvalue()
    if hasattr(path_or_file, "write"):
        path_or_file.write(text)
    else:
        Path(path_or_file).write_text(text, encoding="ascii")
