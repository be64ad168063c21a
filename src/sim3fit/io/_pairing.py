"""Which points of two sets correspond: by id when both have ids (matched by sorting their hashes,
no per-row Python objects), else by row order."""

from __future__ import annotations

import numpy as np

from .._validate import OptionError
from ._pointset import ColumnView, PointSet, _first_duplicate

def _describe(ident, row, ps):
    line = ps.line_of(row)
    return f"{ident} (only in {ps.source}{f', line {line}' if line is not None else ''})"


def pair_rows(a: PointSet, b: PointSet, allow_unmatched=False):
    """Which rows of a and b correspond: (rows_a, rows_b, ids, unmatched), rows as 0-based index
    arrays; by id when both have ids (ids then lists the common ones, in a's order, as a
    ColumnView), else by row order (ids None).

    unmatched describes the ids found in one file only, with file and line; they are dropped when
    allow_unmatched, an error otherwise. The ids are matched by sorting (no per-row Python
    objects); ids must be unique within each set."""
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
        rows = np.arange(len(a))
        return rows, rows.copy(), None, []
    for ps in (a, b):
        first, later = _first_duplicate(ps.ids)
        if later is not None:
            raise ValueError(f"{ps.source}: duplicate id {ps.ids[later]!r} (rows {first} and {later}); "
                             "ids must be unique to be matched")
    rows_a, rows_b = _common_rows(a.ids, b.ids)
    na, nb = len(a.ids), len(b.ids)
    matched_a, matched_b = np.zeros(na, dtype=bool), np.zeros(nb, dtype=bool)
    matched_a[rows_a] = matched_b[rows_b] = True
    only_a, only_b = np.flatnonzero(~matched_a), np.flatnonzero(~matched_b)
    n_unmatched = only_a.size + only_b.size
    ida, idb = a.ids, b.ids
    if n_unmatched and not allow_unmatched:
        first = [_describe(ida[r], r, a) for r in only_a[:10].tolist()]
        first += [_describe(idb[r], r, b) for r in only_b[:10 - len(first)].tolist()]
        shown = ", ".join(first) + (" ..." if n_unmatched > 10 else "")
        raise OptionError(f"{n_unmatched} unmatched id(s): {shown}; {{how}} to fit the common ones", "allow_unmatched")
    unmatched = ([_describe(ida[r], r, a) for r in only_a.tolist()]
                 + [_describe(idb[r], r, b) for r in only_b.tolist()])
    return rows_a, rows_b, ColumnView(ida.array[rows_a]), unmatched


def _common_rows(ids_a, ids_b):
    """(rows of a, rows of b) of the texts two ColumnViews of unique texts have in common, in a's
    order: matched by their hashes (one sort of integers), each match then compared as texts."""
    na = len(ids_a)
    both = np.concatenate((ids_a._text_hashes(), ids_b._text_hashes()))
    order = np.argsort(both)
    ordered = both[order]
    starts = np.concatenate(([True], ordered[1:] != ordered[:-1]))
    group = np.cumsum(starts) - 1
    size = np.bincount(group)
    pair = np.flatnonzero(~starts[1:])  # order[pair] and order[pair + 1] share a hash
    simple = pair[size[group[pair]] == 2]
    i, j = np.minimum(order[simple], order[simple + 1]), np.maximum(order[simple], order[simple + 1])
    cross = (i < na) & (j >= na)
    i, j = i[cross], j[cross] - na
    same = ids_a.array[i] == ids_b.array[j]
    rows_a, rows_b = [i[same]], [j[same]]
    crowded = np.flatnonzero(size > 2)  # three or more texts with one hash: compared as texts
    if crowded.size:
        members = order[np.isin(group, crowded)].tolist()
        in_a = {ids_a[r]: r for r in members if r < na}
        hits = [(in_a[ids_b[r - na]], r - na) for r in members if r >= na and ids_b[r - na] in in_a]
        rows_a.append(np.array([h[0] for h in hits], dtype=np.intp))
        rows_b.append(np.array([h[1] for h in hits], dtype=np.intp))
    rows_a, rows_b = np.concatenate(rows_a), np.concatenate(rows_b)
    in_a_order = np.argsort(rows_a)
    return rows_a[in_a_order], rows_b[in_a_order]


def match_points(a: PointSet, b: PointSet, allow_unmatched=False):
    """Pair two point sets: by id when both have ids, else by row order.

    Returns (a_points, a_cov, b_points, b_cov, ids, unmatched) where unmatched lists the ids found
    in one file only, as "{id} (only in {file}, line {n})" (they are dropped when allow_unmatched,
    an error otherwise). Points and covariances are in their files' units."""
    rows_a, rows_b, ids, unmatched = pair_rows(a, b, allow_unmatched)
    take = lambda arr, idx: None if arr is None else np.ascontiguousarray(arr[idx])
    return (take(a.points, rows_a), take(a.cov, rows_a), take(b.points, rows_b), take(b.cov, rows_b),
            ids, unmatched)
