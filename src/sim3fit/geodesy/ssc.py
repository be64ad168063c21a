"""IERS/ITRF SSC files: station positions and velocities as the ITRF itself is published
(``ITRF2014_GNSS.SSC.txt``, ``ITRF2020_GNSS.SSC.txt``, …).

The layout, as the ITRF files write it:

* a header: a title with the reference epoch (``ITRF2014 STATION POSITIONS AT EPOCH 2010.0 AND
  VELOCITIES``), column titles, units (m and m/y) and a dashed line;
* each station solution on two lines. The first: the DOMES number (``10002M006``: five digits,
  a letter, three digits), the site name (free text, may hold blanks), the technique (GNSS,
  GPS, DORIS, SLR, VLBI), the 4-character site id, X, Y, Z [m] and their three sigmas [m], and
  — where the site has several solutions (discontinuities) — the solution number and the data
  start and end (``YY:DDD:SSSSS``, ``00:000:00000`` for open; a day 000 with a year, as in
  ``94:000:00000`` of ITRF2008, is the day before that year's January 1). The second: the DOMES number
  again, VX, VY, VZ [m/y] and their sigmas.

Fields are separated by blanks and read from both ends of the line (the site name, in between,
is whatever is left). Numbers may omit the leading zero (``-.01305``). A station solution is
keyed by (site id, DOMES number, solution number); one without a solution number has solution
"1" and is valid throughout.

The files give sigmas, not correlations: the covariance is diagonal, one (6, 6) block per
station. A sigma printed as zero (``.0000``: below the file's last digit) is taken as the
standard deviation of rounding to that digit, 10⁻ᵈ/√12, and the solution says how many it
replaced — a zero variance would make the fit treat that value as exact.

Every problem is a ValueError that starts with the file's name and gives the 1-based line.
"""

from __future__ import annotations

import datetime as _dt
import math
import re
import warnings as _warnings
from dataclasses import dataclass

import numpy as np

from .._numbers import parse_number
from .epochs import StationStates
from .sinex import _decode
from .sinex import _epoch as _sinex_epoch  # the same YY:DDD:SSSSS rule and messages

__all__ = ["SscSolution", "SscWarning", "read_ssc", "parse_ssc"]

_DOMES = re.compile(r"\d{5}[A-Z]\d{3}\Z", re.ASCII)
_SSC_EPOCH = re.compile(r"\d\d:\d\d\d:\d\d\d\d\d\Z", re.ASCII)
_HEADER_EPOCH = re.compile(r"AT\s+EPOCH\s+(\d{4}(?:\.\d*)?)", re.ASCII)
_SOLN = re.compile(r"\d{1,4}\Z", re.ASCII)


class SscWarning(UserWarning):
    """Something in an SSC file the reader took with a stated rule (zero sigmas). Also listed in
    ``SscSolution.warnings``."""


@dataclass(frozen=True, eq=False)
class SscSolution:
    """The station solutions of an SSC file.

    Attributes
    ----------
    epoch : the reference epoch of every position [decimal year], from the header.
    domes, names, techniques, sites, solution_numbers : tuple of str, one per station solution
        (``sites`` are the 4-character ids).
    point_codes : the DOMES numbers again: with the site id they key a station for pairing
        (sim3fit.geodesy.epochs.pair_stations).
    validity : per solution, (data start, data end) as datetimes, None where open.
    positions, position_sigmas : (N, 3) [m]; velocities, velocity_sigmas : (N, 3) [m/y];
        read-only.
    lines : the 1-based line of each solution's position line.
    warnings : what the reader replaced (also issued as SscWarning).
    source : the file's name as given.
    """

    epoch: float
    domes: tuple
    names: tuple
    techniques: tuple
    sites: tuple
    solution_numbers: tuple
    validity: tuple
    positions: np.ndarray
    position_sigmas: np.ndarray
    velocities: np.ndarray
    velocity_sigmas: np.ndarray
    lines: tuple
    warnings: tuple = ()
    source: str = "<memory>"
    #: what besides the site code keys a station for pairing (sim3fit.geodesy.epochs.pair_stations)
    station_key = "DOMES"

    def __post_init__(self):
        for name in ("positions", "position_sigmas", "velocities", "velocity_sigmas"):
            a = np.array(getattr(self, name), dtype=float)
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def __len__(self):
        return self.positions.shape[0]

    @property
    def point_codes(self) -> tuple:
        return self.domes

    @property
    def ids(self) -> tuple:
        """'SITE DOMES SOLN' of each solution."""
        return tuple(f"{s} {d} {n}" for s, d, n in zip(self.sites, self.domes, self.solution_numbers))

    def states(self) -> StationStates:
        """Positions and velocities at ``epoch``, with the diagonal (N, 6, 6) covariance of the sigmas."""
        var = np.concatenate([self.position_sigmas, self.velocity_sigmas], axis=1) ** 2
        cov = np.zeros((len(self), 6, 6))
        cov[:, np.arange(6), np.arange(6)] = var
        return StationStates(self.positions, self.velocities, self.epoch, cov, self.ids)

    def __repr__(self):
        return f"SscSolution(source={self.source!r}, epoch={self.epoch}, solutions={len(self)})"


def _number(token, source, no, what, minimum=None):
    v = parse_number(token, nonfinite=False)
    if v is None:
        raise ValueError(f"{source}: line {no}: {what} {token!r} is not a number")
    if not math.isfinite(v):
        raise ValueError(f"{source}: line {no}: {what} {token!r} is beyond float64's range")
    if minimum is not None and v < minimum:
        raise ValueError(f"{source}: line {no}: {what} {token!r} must be >= {minimum:g}")
    return v


def _resolution(token):
    """10⁻ᵈ for a number printed with d digits after the point (1 without a point)."""
    head, _, tail = token.partition(".")
    digits = len(re.match(r"\d*", tail).group()) if tail else 0
    return 10.0 ** (-digits)


def _epoch(token, source, no, columns):
    yy, doy, sec = token.split(":") if _SSC_EPOCH.fullmatch(token) else ("", "", "")
    if doy == "000" and yy != "00":
        # day 0 of a year (ITRF2008 writes 94:000:00000): the day before its January 1
        day_one = _sinex_epoch(f"{yy}:001:{sec}", source, no, columns)
        return day_one - _dt.timedelta(days=1)
    return _sinex_epoch(token, source, no, columns)


def _position_line(text, source, no):
    spans = [f"{m.start() + 1}-{m.end()}" for m in re.finditer(r"\S+", text)]
    words = text.split()
    domes = words[0]
    rest = words[1:]
    soln, start, end = "1", None, None
    if len(rest) >= 3 and (":" in rest[-1] or ":" in rest[-2]):  # solution number, data start and end
        if not _SOLN.fullmatch(rest[-3]):
            raise ValueError(f"{source}: line {no}: solution number {rest[-3]!r} is not a positive integer")
        soln = str(int(rest[-3]))
        start = _epoch(rest[-2], source, no, spans[-2])
        end = _epoch(rest[-1], source, no, spans[-1])
        if start is not None and end is not None and end < start:
            raise ValueError(f"{source}: line {no}: the data end {rest[-1]} is before the data start {rest[-2]}")
        rest = rest[:-3]
    if len(rest) < 8:
        raise ValueError(f"{source}: line {no}: a position line has the DOMES number, the site name, the "
                         f"technique, the site id, X, Y, Z and three sigmas (then optionally the solution number, "
                         f"data start and end); got {len(words)} fields")
    numbers = rest[-6:]
    technique, site = rest[-8], rest[-7]
    name = " ".join(rest[:-8])
    what = ("X", "Y", "Z", "sigma X", "sigma Y", "sigma Z")
    values = [_number(t, source, no, w, minimum=0.0 if w.startswith("sigma") else None)
              for t, w in zip(numbers, what)]
    if not re.fullmatch(r"[A-Za-z0-9_]{4}", site, re.ASCII):
        raise ValueError(f"{source}: line {no}: site id {site!r} is not 4 letters or digits")
    return dict(domes=domes, name=name, technique=technique, site=site, soln=soln, validity=(start, end),
                position=values[:3], sigmas=values[3:], sigma_text=numbers[3:], line=no)


def _velocity_line(text, source, no, domes):
    words = text.split()
    if words[0] != domes:
        raise ValueError(f"{source}: line {no}: the velocity line of {domes} (line {no - 1}) must start with the same "
                         f"DOMES number, got {words[0]!r}")
    if len(words) != 7:
        raise ValueError(f"{source}: line {no}: a velocity line has the DOMES number, VX, VY, VZ and three sigmas; "
                         f"got {len(words)} fields")
    what = ("VX", "VY", "VZ", "sigma VX", "sigma VY", "sigma VZ")
    values = [_number(t, source, no, w, minimum=0.0 if w.startswith("sigma") else None)
              for t, w in zip(words[1:], what)]
    return values[:3], values[3:], words[4:]


def parse_ssc(data, source="<data>") -> SscSolution:
    """The station solutions of an SSC file's contents (str, or bytes gzip-compressed or not). See
    :func:`read_ssc`."""
    if isinstance(data, (bytes, bytearray, memoryview)):
        text = _decode(bytes(data), source)  # SINEX's: gzip, NUL bytes, UTF-8 or latin-1 (site names)
    elif isinstance(data, str):
        text = data
    else:
        raise ValueError(f"data must be bytes or str (the contents of an SSC file), got {type(data).__name__}")
    lines = text.splitlines()
    epoch = None
    records = []
    first_data = None
    k = 0
    while k < len(lines):
        raw_line = lines[k]
        no = k + 1
        k += 1
        stripped = raw_line.strip()
        words = stripped.split()
        if not words or (words[0][0] in "-*" and first_data is None):
            continue
        if not _DOMES.fullmatch(words[0]):
            if first_data is None:
                found = _HEADER_EPOCH.search(stripped.upper())
                if found and epoch is None:
                    epoch = float(found.group(1))
                continue
            raise ValueError(f"{source}: line {no}: expected a station line starting with a DOMES number "
                             f"(such as 10002M006), got {stripped[:30]!r}")
        if epoch is None:
            raise ValueError(f"{source}: line {no}: no reference epoch before the first station (the header's "
                             "'STATION POSITIONS AT EPOCH YYYY.Y'): not an SSC file?")
        if first_data is None:
            first_data = no
        rec = _position_line(raw_line.rstrip(), source, no)
        while k < len(lines) and not lines[k].strip():
            k += 1
        if k >= len(lines):
            raise ValueError(f"{source}: line {no}: the position line of {rec['domes']} has no velocity line after it "
                             "(the file ends)")
        vel, vsig, vsig_text = _velocity_line(lines[k].strip(), source, k + 1, rec["domes"])
        k += 1
        rec.update(velocity=vel, velocity_sigmas=vsig, velocity_sigma_text=vsig_text)
        records.append(rec)
    if not records:
        raise ValueError(f"{source}: no station solutions (lines starting with a DOMES number such as 10002M006)")
    seen = {}
    for r in records:
        key = (r["site"], r["domes"], r["soln"])
        if key in seen:
            raise ValueError(f"{source}: line {r['line']}: solution {r['soln']} of {r['site']} {r['domes']} is given "
                             f"twice (first on line {seen[key]})")
        seen[key] = r["line"]
    notes = []
    zeros = 0
    psig = np.array([r["sigmas"] for r in records])
    vsig = np.array([r["velocity_sigmas"] for r in records])
    for i, r in enumerate(records):
        for c in range(3):
            if psig[i, c] == 0.0:
                psig[i, c] = _resolution(r["sigma_text"][c]) / math.sqrt(12.0)
                zeros += 1
            if vsig[i, c] == 0.0:
                vsig[i, c] = _resolution(r["velocity_sigma_text"][c]) / math.sqrt(12.0)
                zeros += 1
    if zeros:
        notes.append(f"{zeros} sigma(s) printed as zero (below the file's last digit) taken as the standard deviation "
                     "of rounding to that digit, 10^-d/sqrt(12)")
    for w in notes:
        _warnings.warn(f"{source}: {w}", SscWarning, stacklevel=3)
    return SscSolution(
        epoch=epoch, domes=tuple(r["domes"] for r in records), names=tuple(r["name"] for r in records),
        techniques=tuple(r["technique"] for r in records), sites=tuple(r["site"] for r in records),
        solution_numbers=tuple(r["soln"] for r in records), validity=tuple(r["validity"] for r in records),
        positions=np.array([r["position"] for r in records]), position_sigmas=psig,
        velocities=np.array([r["velocity"] for r in records]), velocity_sigmas=vsig,
        lines=tuple(r["line"] for r in records), warnings=tuple(f"{source}: {w}" for w in notes), source=source)


def read_ssc(path) -> SscSolution:
    """Read an IERS/ITRF SSC file (plain or gzip-compressed): station positions at the header's
    epoch and velocities, with their sigmas, DOMES numbers, solution numbers and validity
    intervals (the module's docstring has the layout and the rules).

    Returns an :class:`SscSolution`; its ``states()`` are the StationStates that
    sim3fit.geodesy.epochs.pair_stations and sim3fit.geodesy.rates.fit_helmert_rates take.
    Raises ValueError, starting with the path and giving the line, for anything malformed.
    """
    import os

    if not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"path must be a str or os.PathLike, got {type(path).__name__}")
    from ..io._text import read_bytes  # the CSV reader's, with its messages

    return parse_ssc(read_bytes(path, "SSC"), str(path))
