"""``sim3fit apply TRANSFORM POINTS``: points and their covariances moved by a similarity."""

from __future__ import annotations

import argparse

import numpy as np

from ._common import EXIT_OK, add_reader_options, read_points_of

_APPLY_EPILOG = """\
TRANSFORM is the JSON written by 'sim3fit fit --json' (its R, t and s are used). POINTS is a CSV
file in the format of 'sim3fit fit' (see 'sim3fit fit --help'); the output has the same columns,
delimiter and ids, with x,y,z transformed, covariances propagated as s²·R·V·Rᵀ and the other
columns copied unchanged.

exit status: 0 success, 2 bad input
"""


def add_apply_parser(sub):
    """Register the ``apply`` sub-command on an argparse sub-parsers object."""
    a = sub.add_parser("apply", help="transform points by a similarity written by 'sim3fit fit --json'",
                       description="Transform the points of a CSV file by the similarity of TRANSFORM\n"
                       "(x -> s·R·x + t, or its inverse), propagating their covariances.",
                       epilog=_APPLY_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    a.add_argument("transform", metavar="TRANSFORM", help="JSON file with R, t and s ('sim3fit fit --json')")
    a.add_argument("points", metavar="POINTS", help="point file (CSV, .npy or .npz) of the points to transform")
    a.add_argument("-o", "--output", metavar="OUT", default=None,
                   help="write the transformed points to this CSV file (default: standard output)")
    a.add_argument("--orthonormalize", action="store_true",
                   help="take the nearest rotation of an R printed with few digits (up to 1e-2 off a rotation)")
    a.add_argument("--inverse", action="store_true",
                   help="apply the inverse, x -> (1/s)·Rᵀ·(x - t): from DST's frame back to SRC's")
    add_reader_options(a)
    return a


def run_apply(args, out):
    from ..io import id_column_argument, read_similarity_json, write_points_csv

    id_column_argument(args.id_column, "--id-column")
    transform = read_similarity_json(args.transform, orthonormalize=args.orthonormalize)
    ps = read_points_of(args.points, args)
    if args.inverse:
        transform = transform.inverse()
    R, s = transform.R, transform.s
    with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported below, per line
        points = transform.apply(ps.points)
        cov = None
        if ps.cov is not None:
            cov = s * s * (R @ ps.cov @ R.T)
            cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))  # exactly symmetric, as written
    bad = ~np.isfinite(points).all(axis=1)
    if cov is not None:
        bad |= ~np.isfinite(cov).all(axis=(1, 2))
    if bad.any():
        r = int(np.argmax(bad))
        where = f"line {ps.lines[r]}" if ps.lines is not None else f"row {r}"
        raise ValueError(f"{ps.source}: {where}: the transformed point or covariance is beyond "
                         "float64's range")
    if args.output is None:
        write_points_csv(out, points, cov, ps.ids, like=ps)
        return EXIT_OK
    try:
        f = open(args.output, "w", newline="", encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"-o {args.output}: cannot write ({exc.strerror or exc})") from None
    with f:
        write_points_csv(f, points, cov, ps.ids, like=ps)
    out.write(f"wrote {args.output}: {len(ps)} point(s)"
              + (", covariances propagated" if cov is not None else "") + "\n")
    return EXIT_OK
