"""Station positions and velocities at their epochs: decimal years, propagation to an epoch, and
the pairing of two solutions' stations.

Time: decimal years throughout, as PROJ's ``t_epoch`` and the fourth coordinate of its
time-dependent operations are: the calendar year plus the fraction of that year elapsed,
``year + (day_of_year − 1 + seconds/86400) / days_in_year`` (365 or 366), UTC. Velocities are in
metres per (decimal) year, the ``m/y`` of SINEX; an interval between two epochs is the
difference of their decimal years. (Against Julian years of 365.25 days, an interval of a decade
differs by at most 0.75 day, 0.04 mm at 20 mm/yr.)

Layout of a states covariance, (6N, 6N) [m², m²/yr, m²/yr²]: the 3N positions first, point-major
(X₁, Y₁, Z₁, …, Z_N), then the 3N velocities in the same order — so that its leading (3N, 3N)
block is the positions' covariance as ``fit_similarity`` takes it. Stations that are not
correlated with each other (an SSC file's, which gives sigmas only) may instead have one (N, 6, 6)
matrix each, over (X, Y, Z, VX, VY, VZ) of that station: the fits then cost O(N), not O(N³).
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass

import numpy as np

from .._arrays import read_only
from .._validate import OptionError, _as_float_array

__all__ = ["decimal_year", "from_decimal_year", "StationStates", "pair_stations"]


def _days_in(year):
    return 366 if (year % 4 == 0 and year % 100 != 0) or year % 400 == 0 else 365


def decimal_year(when) -> float:
    """A datetime (naive: UTC) as a decimal year, year + (elapsed days)/days_in_year; a real
    number is returned as it is."""
    if isinstance(when, _dt.datetime):
        if when.tzinfo is not None:  # an aware datetime: its instant, in UTC
            when = when.astimezone(_dt.timezone.utc).replace(tzinfo=None)
        start = _dt.datetime(when.year, 1, 1)
        return when.year + (when - start).total_seconds() / (86400.0 * _days_in(when.year))
    if isinstance(when, _dt.date):
        return decimal_year(_dt.datetime(when.year, when.month, when.day))
    try:
        value = float(when)
    except (TypeError, ValueError):
        raise ValueError(f"an epoch must be a decimal year or a datetime, got {when!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"an epoch must be finite, got {when!r}")
    return value


def from_decimal_year(year) -> _dt.datetime:
    """The naive UTC datetime of a decimal year (the inverse of :func:`decimal_year`, to the
    microsecond)."""
    y = decimal_year(year)
    whole = math.floor(y)
    if not 1 <= whole <= 9998:
        raise ValueError(f"epoch {year!r} is outside the years 1-9998")
    return _dt.datetime(whole, 1, 1) + _dt.timedelta(seconds=(y - whole) * 86400.0 * _days_in(whole))


def _epoch_array(epochs, n, name):
    if isinstance(epochs, (str, bytes, _dt.date)) or np.ndim(epochs) == 0:
        return np.full(n, decimal_year(epochs))
    values = [decimal_year(e) for e in epochs]
    if len(values) != n:
        raise ValueError(f"{name} must be one epoch or {n} (one per station), got {len(values)}")
    return np.array(values, dtype=float)


@dataclass(frozen=True, eq=False)
class StationStates:
    """Positions and velocities of N stations, each at its own epoch, with their joint covariance.
    Every array is read-only; :meth:`at` moves the positions to another epoch.

    Attributes
    ----------
    positions : (N, 3) X, Y, Z [m] at ``epochs``.
    velocities : (N, 3) [m/yr].
    epochs : (N,) decimal years.
    covariance : (6N, 6N) over the positions, then the velocities, or (N, 6, 6) per station over
        its (X, Y, Z, VX, VY, VZ) (module docstring) [m², m²/yr, m²/yr²].
    ids : one label per station.
    """

    positions: np.ndarray
    velocities: np.ndarray
    epochs: np.ndarray
    covariance: np.ndarray
    ids: tuple = ()

    def __post_init__(self):
        p = _as_float_array(self.positions, "positions")
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
            raise ValueError(f"positions must have shape (N, 3), got {p.shape}")
        n = p.shape[0]
        v = _as_float_array(self.velocities, "velocities")
        if v.shape != p.shape:
            raise ValueError(f"velocities must have the shape of positions, {p.shape}, got {v.shape}")
        C = _as_float_array(self.covariance, "covariance")
        if C.shape not in ((6 * n, 6 * n), (n, 6, 6)):
            raise ValueError(f"covariance must have shape ({6 * n}, {6 * n}) for {n} stations (positions, then "
                             f"velocities) or ({n}, 6, 6) (one per station), got {C.shape}")
        for name, a in (("positions", p), ("velocities", v), ("covariance", C)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} contains NaN or Inf")
        ids = tuple(self.ids) if self.ids else tuple(str(i) for i in range(n))
        if len(ids) != n:
            raise ValueError(f"ids must have one label per station ({n}), got {len(ids)}")
        object.__setattr__(self, "positions", read_only(p))
        object.__setattr__(self, "velocities", read_only(v))
        object.__setattr__(self, "epochs", read_only(_epoch_array(self.epochs, n, "epochs")))
        object.__setattr__(self, "covariance", read_only(0.5 * (C + np.swapaxes(C, -1, -2))))
        object.__setattr__(self, "ids", ids)

    def __len__(self):
        return self.positions.shape[0]

    @property
    def per_station(self) -> bool:
        """Whether the covariance is (N, 6, 6), one per station (the stations uncorrelated)."""
        return self.covariance.ndim == 3

    def propagation(self, epoch) -> np.ndarray:
        """The (6N, 6N) matrix that maps these states to the same states at ``epoch``:
        x(t) = x(tᵢ) + v·(t − tᵢ), v unchanged."""
        n = len(self)
        dt = decimal_year(epoch) - self.epochs
        J = np.eye(6 * n)
        J[np.arange(3 * n), 3 * n + np.arange(3 * n)] = np.repeat(dt, 3)
        return J

    def at(self, epoch) -> "StationStates":
        """These states at one epoch (decimal year or datetime): positions x(t) = x(tᵢ) + v·(t − tᵢ),
        velocities unchanged, covariance J·C·Jᵀ with J = :meth:`propagation`."""
        t = decimal_year(epoch)
        dt = (t - self.epochs)[:, None]
        n = len(self)
        C = self.covariance
        if self.per_station:
            J = np.tile(np.eye(6), (n, 1, 1))
            J[:, [0, 1, 2], [3, 4, 5]] = dt
            out = np.einsum("nij,njk,nlk->nil", J, C, J)
            return StationStates(self.positions + self.velocities * dt, self.velocities, np.full(n, t), out,
                                 self.ids)
        d = np.repeat(t - self.epochs, 3)
        # J C Jᵀ with J = [[I, D], [0, I]], D = diag(d): written out, not as two (6N)² products
        P, X, V = C[:3 * n, :3 * n], C[:3 * n, 3 * n:], C[3 * n:, 3 * n:]
        XD = X * d[None, :]
        top = P + XD + XD.T + d[:, None] * V * d[None, :]
        cross = X + d[:, None] * V
        out = np.block([[top, cross], [cross.T, V]])
        return StationStates(self.positions + self.velocities * dt, self.velocities, np.full(n, t), out, self.ids)

    def subset(self, rows) -> "StationStates":
        """The states of the stations ``rows`` (indices), correlations among them kept."""
        n = len(self)
        rows = np.arange(n)[np.asarray(rows, dtype=int).reshape(-1)]  # negative indices as numpy reads them
        if self.per_station:
            return StationStates(self.positions[rows], self.velocities[rows], self.epochs[rows], self.covariance[rows],
                                 tuple(self.ids[r] for r in rows))
        k = np.concatenate([(3 * rows[:, None] + np.arange(3)).reshape(-1),
                            (3 * n + 3 * rows[:, None] + np.arange(3)).reshape(-1)])
        return StationStates(self.positions[rows], self.velocities[rows], self.epochs[rows],
                             self.covariance[np.ix_(k, k)], tuple(self.ids[r] for r in rows))


def _overlap(a, b):
    """Length of the overlap of two validity intervals (start, end), None meaning open; 0 when
    they do not overlap. Unknown intervals (None) overlap everything."""
    if a is None or b is None:
        return math.inf
    lo = max(-math.inf if a[0] is None else a[0], -math.inf if b[0] is None else b[0])
    hi = min(math.inf if a[1] is None else a[1], math.inf if b[1] is None else b[1])
    return hi - lo if hi > lo else 0.0


def _pair_rows(a, b):
    """(rows_a, rows_b, ids, unmatched): the pairing rule of :func:`pair_stations`."""
    # a SINEX file keys a station by (site code, point code) and an SSC file by (site id, DOMES
    # number); between the two kinds the 4-character site code is what they share
    by_site = getattr(a, "station_key", "point code") != getattr(b, "station_key", "point code")

    def groups(sol):
        g = {}
        for row, key in enumerate(zip(sol.sites, sol.point_codes)):
            g.setdefault(key[:1] if by_site else key, []).append(row)
        return g

    def validity(sol, row):
        v = getattr(sol, "validity", None)
        if v is None or v[row] is None:
            return None
        return tuple(None if e is None else decimal_year(e) for e in v[row])

    def describe(sol, row, why=None):
        where = f"{sol.source}, line {sol.lines[row]}"
        return f"{sol.ids[row]} ({why}; {where})" if why else f"{sol.ids[row]} (only in {where})"

    ga, gb = groups(a), groups(b)
    rows_a, rows_b, ids, unmatched = [], [], [], []
    for key, ra in ga.items():
        rb = gb.get(key, [])
        if not rb:
            unmatched.extend(describe(a, r) for r in ra)
            continue
        if len(ra) == 1 and len(rb) == 1:
            rows_a.append(ra[0])
            rows_b.append(rb[0])
            ids.append(" ".join(key))
            continue
        taken = set()
        for r in ra:
            same = [q for q in rb if b.solution_numbers[q] == a.solution_numbers[r]]
            overlapping = [q for q in rb if _overlap(validity(a, r), validity(b, q)) > 0]
            known = validity(a, r) is not None and all(validity(b, q) is not None for q in rb)
            # validity intervals, where both files give them, decide; else the solution number
            candidates = overlapping if known else same
            if len(candidates) == 1 and candidates[0] not in taken:
                q = candidates[0]
                back = [p for p in ra if _overlap(validity(a, p), validity(b, q)) > 0] if known else [r]
                if back == [r]:
                    taken.add(q)
                    rows_a.append(r)
                    rows_b.append(q)
                    ids.append(" ".join(key) + f" {a.solution_numbers[r]}")
                    continue
            if not known and not same:
                why = f"no solution with its number in {b.source}"
            elif not known:
                why = (f"several solutions with its number in {b.source}" if len(same) > 1 else
                       f"the solution with its number in {b.source} is paired already")
            elif not candidates:
                why = f"its validity overlaps no solution in {b.source}"
            elif len(candidates) > 1:
                why = f"its validity overlaps several solutions in {b.source}"
            else:
                why = (f"the one solution it overlaps in {b.source}, {b.ids[candidates[0]]}, also overlaps another "
                       "one here")
            unmatched.append(describe(a, r, why))
        unmatched.extend(describe(b, q, f"paired with no solution in {a.source}") for q in rb if q not in taken)
    unmatched.extend(describe(b, q) for key, rb in gb.items() if key not in ga for q in rb)
    return np.array(rows_a, dtype=int), np.array(rows_b, dtype=int), tuple(ids), unmatched


def pair_stations(a, b, *, allow_unmatched=False):
    """Pair the stations of two solutions (``SinexSolution`` with velocities) for a comparison of
    positions and velocities.

    The rule: stations are keyed by (site code, point code) — (site id, DOMES number) in SSC
    files, and the site code alone between a SINEX and an SSC file. A key with one solution in
    each file pairs those two. A key with several solutions in either (a site split at
    discontinuities: each solution is a station of its own) pairs solution with solution: by
    their validity intervals (SOLUTION/EPOCHS) where both files give them — a pair is two
    solutions whose intervals overlap, and only each other's — else by solution number. What
    cannot be paired so is unmatched, an error unless ``allow_unmatched``.

    Returns (a_states, b_states, ids, unmatched): :class:`StationStates` of the paired stations
    in the order of ``a``, each at its own epochs; ids 'SITE PT' (with ' SOLN' where a key had
    several solutions); unmatched as 'SITE PT SOLN (only in {file}, line {n})' or, for a site in
    both files whose solutions do not pair, 'SITE PT SOLN ({why}; {file}, line {n})'.
    """
    for name, sol in (("a", a), ("b", b)):
        if not hasattr(sol, "states") or not hasattr(sol, "sites"):
            raise ValueError(f"{name} must be a solution with positions and velocities (read_sinex), got "
                             f"{type(sol).__name__}")
    sa, sb = a.states(), b.states()
    rows_a, rows_b, ids, unmatched = _pair_rows(a, b)
    if unmatched and not allow_unmatched:
        shown = ", ".join(unmatched[:10]) + (" ..." if len(unmatched) > 10 else "")
        raise OptionError(f"{len(unmatched)} unmatched station(s): {shown}; {{how}} to fit the common ones",
                          "allow_unmatched")
    if rows_a.size == 0:
        raise ValueError(f"{a.source} and {b.source} have no station in common")
    pa, pb = sa.subset(rows_a), sb.subset(rows_b)
    return (StationStates(pa.positions, pa.velocities, pa.epochs, pa.covariance, ids),
            StationStates(pb.positions, pb.velocities, pb.epochs, pb.covariance, ids), ids, unmatched)
