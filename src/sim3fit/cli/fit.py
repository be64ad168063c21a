"""``sim3fit fit SRC DST``: the fit of two point files, its report, JSON, residuals and the robust fit."""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings

import numpy as np

from .._validate import GeometryError, PointError
from ..results import no_p_value_note
from ._common import EXIT_FIT_FAILED, EXIT_OK, add_reader_options, read_points_of

_CSV_FORMAT = """\
CSV format: a header row, then one point per row. Columns x,y,z are required; an id column
(named id, or the one given by --id-column) matches points between the files by id (otherwise
rows are matched in order); optional columns cxx,cxy,cxz,cyy,cyz,czz give each point's
covariance (upper triangle, in the coordinates' unit squared). Other columns (name, sigma,
epoch, ...) are ignored and listed in the output. The delimiter (comma, semicolon, tab or runs of
blanks) is found from the header line unless --delimiter names it; a delimiter at the end of a
line is allowed. Lines starting with # are comments. Positions in messages are 1-based file
lines, and columns are named by their header.

Arrays: a .npy file holds the (N, 3) points; a .npz archive holds points (N, 3) and optionally
cov (N, 3, 3) or cxx..czz (N,) each, and ids (N,) strings or integers (or the array named by
--id-column). Positions in their messages are 0-based rows.
"""

_FIT_EPILOG = _CSV_FORMAT + """
The model is DST ≈ s·R·SRC + t. Covariances are taken as known up to one common factor ε²:
the a-posteriori standard errors (scaled by the estimated ε̂) are reported; the χ² p-value and the
a-priori covariance assume the covariances are absolute. When neither file has covariances, every
point gets the identity (equal isotropic noise) and no p-value is reported. When only one file has
them, the other's points must be declared exact with --exact.

exit status: 0 success, 1 no convergence or degenerate fit, 2 bad input
"""


def add_fit_parser(sub):
    """Register the ``fit`` sub-command on an argparse sub-parsers object."""
    f = sub.add_parser("fit", help="fit a similarity between two point files",
                       description="Fit DST ≈ s·R·SRC + t to two point files (CSV, .npy or .npz).",
                       epilog=_FIT_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    f.add_argument("src", metavar="SRC", help="point file (CSV, .npy or .npz) of the source points r")
    f.add_argument("dst", metavar="DST", help="point file (CSV, .npy or .npz) of the destination points r'")
    f.add_argument("--method", choices=["ml", "isotropic", "ml-rotation"], default="ml",
                   help="ml: Method 3, joint ML of R, t, s (default); isotropic: Method 1, closed form; "
                   "ml-rotation: Method 2, ML rotation with Method 1's t and s")
    f.add_argument("--parameters", choices=["similarity", "rigid", "translation"], default=None,
                   help="what to estimate: similarity (7: rotation, translation, scale; default), rigid (6: s = 1), "
                   "translation (3: R = I, s = 1; --method ml)")
    f.add_argument("--rigid", action="store_true", help="fix the scale s = 1: short for --parameters rigid")
    f.add_argument("--json", action="store_true", help="print the result as JSON")
    f.add_argument("--allow-unmatched", action="store_true",
                   help="with id columns, fit the ids present in both files and report the others "
                   "(default: unmatched ids are an error)")
    f.add_argument("--max-iter", type=int, default=100, help="iteration limit of the LM (default 100)")
    f.add_argument("--exact", choices=["src", "dst"], default=None,
                   help="the points of this file (which has no covariance columns) are exact: their "
                   "covariances are zero (needed when only the other file has covariances)")
    f.add_argument("--cov-unit", default=None, metavar="UNIT",
                   help="the unit of the covariance columns: m2, cm2, mm2 (coordinates in metres) or a factor to "
                   "the coordinates' unit squared (default: they are in it)")
    f.add_argument("--residuals", action="store_true",
                   help="also print each point's residual e = r' - (s·R·r + t), its norm and, with "
                   "covariances, eᵀWe with W = (s²·R·V0[r]·Rᵀ + V0[r'])⁻¹")
    f.add_argument("--robust", action="store_true",
                   help="robust fit: LO-RANSAC whose inlier test is each point's own covariance, then the "
                   "ML fit on the inliers; prints a table of every point (residual, test value, inlier)")
    f.add_argument("--noise-level", type=float, default=None, metavar="EPS",
                   help="with --robust: the noise level ε of the covariances (1: they are absolute); "
                   "default: estimated from the data")
    f.add_argument("--seed", type=int, default=0, help="with --robust: the seed of the sampler (default 0)")
    add_reader_options(f)
    return f


class _FitInput:
    """The two files, which of their rows are paired, and the covariances given to the fit."""

    def __init__(self, args):
        from ..io import id_column_argument, pair_rows

        id_column_argument(args.id_column, "--id-column")  # names the option, not the function's argument
        self.a, self.b = read_points_of(args.src, args), read_points_of(args.dst, args)
        self.rows_a, self.rows_b, self.ids, self.unmatched = pair_rows(self.a, self.b, args.allow_unmatched)
        n = len(self.rows_a)
        if n < 3:
            if self.ids is not None:
                raise ValueError(f"{self.a.source} and {self.b.source} have {n} id(s) in common; "
                                 "at least 3 points are needed")
            raise ValueError(f"{self.a.source} and {self.b.source} have {n} point(s); at least 3 are needed")
        self.src = _take(self.a.points, self.rows_a, self.ids is None)
        self.dst = _take(self.b.points, self.rows_b, self.ids is None)
        self._covariances(args.exact)

    def _covariances(self, exact):
        a, b = self.a, self.b
        for side, ps in (("src", a), ("dst", b)):
            if exact == side and ps.cov is not None:
                raise ValueError(f"--exact {side}: {ps.source} has covariance columns; --exact is for a "
                                 "file without them, whose points are then taken as exact")
        if (a.cov is None) != (b.cov is None) and exact is None:
            has, lacks, side = (a, b, "dst") if a.cov is not None else (b, a, "src")
            raise ValueError(f"{has.source} has covariance columns but {lacks.source} has none: add them "
                             f"to {lacks.source}, or pass --exact {side} if its points are exact")
        # a p-value and eᵀWe mean something only with covariances from a file, not the identity
        self.real_covariances = a.cov is not None or b.cov is not None
        self.covariance_origin = {}
        covs = []
        for side, ps, rows in (("src", a, self.rows_a), ("dst", b, self.rows_b)):
            if ps.cov is not None:
                covs.append(_take(ps.cov, rows, self.ids is None))
                self.covariance_origin[side] = "file"
            elif exact == side:
                covs.append(0.0)  # the library's "exact points"
                self.covariance_origin[side] = "exact"
            else:
                covs.append(None)
                self.covariance_origin[side] = "identity"
        if (covs[0] is None) != (covs[1] is None):  # the identity beside --exact: say it to the library
            covs = [1.0 if c is None else c for c in covs]
        self.src_cov, self.dst_cov = covs

    def ignored_note(self):
        ignored = [(ps.source, ps.ignored_columns) for ps in (self.a, self.b) if ps.ignored_columns]
        if not ignored:
            return None
        return "ignored column(s): " + "; ".join(
            f"{source}: {', '.join(map(repr, names))}" for source, names in ignored)

    def notes(self):
        """What the JSON output notes: the ignored columns, and why there is no p-value."""
        out = [self.ignored_note()] if self.ignored_note() else []
        if not self.real_covariances:
            out.append(no_p_value_note("no covariances in either file: every point was given the identity "
                                       "(equal isotropic noise)"))
        return out

    def locate(self, exc):
        """exc's message with the file and line of the point it names in front (None if it names
        none): a PointError of src, dst or their covariances carries the 0-based index of the
        paired arrays; the files' lines are 1-based."""
        if not isinstance(exc, PointError) or exc.argument not in ("src", "dst", "src_cov", "dst_cov"):
            return None
        ps, rows = (self.a, self.rows_a) if exc.argument.startswith("src") else (self.b, self.rows_b)
        i = exc.index
        if not 0 <= i < len(rows):
            return None
        if ps.lines is None:  # an array file: its 0-based row
            return f"{ps.source}: row {rows[i]}: {exc.located}"
        return f"{ps.source}: line {ps.lines[rows[i]]}: {exc.located}"


def _take(array, rows, in_order):
    """array[rows], C-contiguous; the array itself when the rows are all of its rows in order
    (in_order: paired by row order), so that a million paired points are not copied."""
    if in_order or (rows.shape[0] == array.shape[0] and (rows == np.arange(rows.shape[0])).all()):
        return np.ascontiguousarray(array)
    return np.ascontiguousarray(array[rows])


def _residuals(fit, inp):
    """Per point: e = r' - (s·R·r + t), |e| and, with covariances from a file, eᵀWe with
    W = (s²·R·V0[r]·Rᵀ + V0[r'])⁻¹ (inf where that matrix is singular)."""
    R, t, s = fit.R, fit.t, fit.s
    e = inp.dst - (s * inp.src @ R.T + t)
    norm = np.linalg.norm(e, axis=1)
    if not inp.real_covariances:
        return e, norm, None
    n = e.shape[0]
    as_stack = lambda V: np.broadcast_to(np.eye(3) if V is None else V, (n, 3, 3))
    V = s * s * R @ as_stack(inp.src_cov) @ R.T + as_stack(inp.dst_cov)
    try:
        weighted = np.einsum("ni,ni->n", e, np.linalg.solve(V, e[:, :, None])[:, :, 0])
    except np.linalg.LinAlgError:  # one singular matrix fails the stacked solve: go point by point
        weighted = np.empty(n)
        for k in range(n):
            try:
                weighted[k] = e[k] @ np.linalg.solve(V[k], e[k])
            except np.linalg.LinAlgError:
                weighted[k] = np.inf
    return e, norm, weighted


_SET_NOTES = {"similarity": "", "rigid": " (rigid, s = 1)", "translation": " (translation only, R = I, s = 1)"}


def _print_fit_table(fit, inp, out):
    axis, angle = fit.axis_angle
    se = fit.std_errors
    names = ["ω_x [rad]", "ω_y [rad]", "ω_z [rad]", "t_x", "t_y", "t_z", "s"][: len(se)]
    origin = {"file": "from the file", "exact": "exact (--exact)", "identity": "identity"}
    w = out.write
    w(f"method      {fit.method}{_SET_NOTES[fit.parameters]}\n")
    w(f"points      {fit.n_points}{'  matched by id' if inp.ids is not None else '  matched by row order'}\n")
    if inp.unmatched:
        w(f"unmatched   {len(inp.unmatched)} id(s) left out: {', '.join(inp.unmatched)}\n")
    w(f"covariances src: {origin[inp.covariance_origin['src']]}, dst: {origin[inp.covariance_origin['dst']]}\n")
    if inp.ignored_note():
        w(f"note        {inp.ignored_note()}\n")
    w(f"converged   {fit.converged} ({fit.message}; {fit.iterations} iterations)\n\n")
    w("R =\n")
    for row in fit.R:
        w("    " + "  ".join(f"{v: .12f}" for v in row) + "\n")
    w(f"t =  {'  '.join(f'{v:.10g}' for v in fit.t)}\n")
    w(f"s =  {fit.s:.12g}\n")
    w(f"axis = {'  '.join(f'{v:.8f}' for v in axis)},  angle = {np.degrees(angle):.10g} deg\n\n")
    w("standard errors (a posteriori, ε̂²·H⁻¹):\n")
    for n, v in zip(names, se):
        w(f"    {n:<10} {v:.4g}\n")
    w(f"\nJ = {fit.cost:.6g}   dof = {fit.dof}   ε̂ = {fit.noise_level:.4g}")
    if inp.real_covariances:
        w(f"   χ² p-value = {fit.p_value:.3g} (if the covariances are absolute)\n")
    else:
        w("\n(no χ² p-value: neither file has covariances, so the identity was used for every point)\n")


def _print_residual_table(fit, inp, out):
    e, norm, weighted = _residuals(fit, inp)
    w = out.write
    w("\nresiduals e = r' − (s·R·r + t)"
      + (", and eᵀWe with W = (s²·R·V0[r]·Rᵀ + V0[r'])⁻¹:\n" if weighted is not None else ":\n"))
    labels = list(inp.ids) if inp.ids is not None else None
    id_width = max([2] + [len(x) for x in labels]) if labels else 0
    head = (f"    {'id':<{id_width}}  " if labels else "    ") + f"{'src line':>8}  {'dst line':>8}"
    head += "".join(f"{h:>15}" for h in ("e_x", "e_y", "e_z", "|e|")) + (f"{'eᵀWe':>13}" if weighted is not None else "")
    w(head + "\n")
    for k in range(e.shape[0]):
        row = (f"    {labels[k]:<{id_width}}  " if labels else "    ")
        row += f"{inp.a.line_of(inp.rows_a[k]) or '-':>8}  {inp.b.line_of(inp.rows_b[k]) or '-':>8}"
        row += "".join(f"{v:>15.6g}" for v in (*e[k], norm[k]))
        if weighted is not None:
            row += f"{weighted[k]:>13.4g}"
        w(row + "\n")
    if weighted is not None:
        w(f"    Σ eᵀWe = {weighted.sum():.6g} (= 2J)\n")


def _residuals_json(fit, inp):
    e, norm, weighted = _residuals(fit, inp)
    finite_or_none = lambda v: float(v) if np.isfinite(v) else None
    return [{"id": inp.ids[k] if inp.ids is not None else None,
             "src_line": inp.a.line_of(inp.rows_a[k]), "dst_line": inp.b.line_of(inp.rows_b[k]),
             "e": e[k].tolist(), "norm": float(norm[k]),
             "mahalanobis_sq": finite_or_none(weighted[k]) if weighted is not None else None}
            for k in range(e.shape[0])]


def run_fit(args, out):
    from ..fit import fit_similarity

    if args.max_iter < 1:
        raise ValueError(f"--max-iter must be a positive integer, got {args.max_iter}")
    robust_options(args)
    inp = _FitInput(args)
    robust = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # reported from fit.warnings below, once, on one line each
            if args.robust:
                robust = robust_fit(args, inp)
                fit = robust.fit
            else:
                fit = fit_similarity(inp.src, inp.dst, inp.src_cov, inp.dst_cov, method=args.method,
                                     parameters=parameters(args), max_iter=args.max_iter)
    except GeometryError:
        raise
    except ValueError as exc:
        located = inp.locate(exc)
        if located is None:
            raise
        raise ValueError(located) from None
    if args.json:
        d = fit.to_dict()
        keep = ("R", "t", "s", "cost", "dof", "noise_level", "covariance", "covariance_apriori",
                "std_errors", "p_value", "iterations", "converged", "method", "message",
                "parameter_names", "n_points", "parameters", "fix_scale", "warnings")
        d = {k: d[k] for k in keep}
        if not inp.real_covariances:
            d["p_value"] = None
        d["ids"] = list(inp.ids) if inp.ids is not None else None
        d["unmatched_ids"] = inp.unmatched
        d["point_covariances"] = dict(inp.covariance_origin)  # not the estimate's "covariance"
        d["ignored_columns"] = {"src": list(inp.a.ignored_columns), "dst": list(inp.b.ignored_columns)}
        d["notes"] = inp.notes()
        if args.residuals:
            d["residuals"] = _residuals_json(fit, inp)
        if robust is not None:
            d["robust"], d["points"] = robust_json(robust, inp)
        out.write(json.dumps(d, indent=2) + "\n")
    else:
        _print_fit_table(fit, inp, out)
        if robust is not None:
            print_robust_table(robust, inp, out)
        if args.residuals:
            _print_residual_table(fit, inp, out)
    for w in fit.warnings:
        print(f"sim3fit: warning: {w}", file=sys.stderr)
    if not fit.converged:
        print(f"sim3fit: the fit did not converge: {fit.message}", file=sys.stderr)
        return EXIT_FIT_FAILED
    if robust is not None and not robust.refinement_converged:
        print(f"sim3fit: the robust fit did not settle: {robust.message}", file=sys.stderr)
        return EXIT_FIT_FAILED
    return EXIT_OK


def parameters(args):
    """The parameter set of --parameters and of its shorthand --rigid (which must agree)."""
    if args.rigid and args.parameters not in (None, "rigid"):
        raise ValueError(f"--rigid is short for --parameters rigid; give one of --rigid and --parameters "
                         f"{args.parameters}")
    return "rigid" if args.rigid else args.parameters or "similarity"


def robust_options(args):
    """The --robust options' own checks (before the files are read)."""
    if not args.robust:
        for flag, given in (("--noise-level", args.noise_level is not None), ("--seed", args.seed != 0)):
            if given:
                raise ValueError(f"{flag} is an option of --robust")
        return
    if args.method != "ml":
        raise ValueError(f"--robust fits by the ML method; --method {args.method} cannot be combined with it")
    if parameters(args) == "translation":
        raise ValueError("--robust estimates --parameters similarity or rigid, not translation")
    if args.noise_level is not None and not (math.isfinite(args.noise_level) and args.noise_level > 0):
        raise ValueError(f"--noise-level must be a finite number > 0, got {args.noise_level}")
    if args.seed < 0:
        raise ValueError(f"--seed must be non-negative, got {args.seed}")


def robust_fit(args, inp):
    """fit_similarity_robust of the paired points, with at least 4 of them."""
    from ..robust import fit_similarity_robust

    n = len(inp.src)
    if n < 4:
        raise ValueError(f"{inp.a.source} and {inp.b.source} have {n} paired point(s); --robust needs at least 4")
    return fit_similarity_robust(inp.src, inp.dst, inp.src_cov, inp.dst_cov, noise_level=args.noise_level,
                                 seed=args.seed, parameters=parameters(args),
                                 max_iter=args.max_iter)


def _robust_points(robust, inp):
    """Per paired point: |e|, eᵀWe, the test value and its p-value against the final fit (w-test
    with the given noise level, else τ-test; the outliers as points left out of the fit)."""
    d = robust.diagnostics(inp.src, inp.dst, inp.src_cov, inp.dst_cov)
    test = d.tau_test() if not robust.noise_level_given else d.w_test(noise_level=robust.noise_level)
    return d, test


def print_robust_table(robust, inp, out):
    d, test = _robust_points(robust, inp)
    w = out.write
    eps = f"ε = {robust.noise_level:.4g} ({'given' if robust.noise_level_given else 'estimated'})"
    w(f"\nrobust      {robust.n_inliers} of {robust.n_points} points are inliers (eᵀWe ≤ ε²·χ²₃("
      f"{robust.inlier_probability:g}) = {robust.threshold:.4g}, {eps}); {robust.trials} samples, "
      f"stopped by {robust.stop_reason.replace('_', ' ')}; seed {robust.seed}\n")
    kind = "w-test T/ε²" if test.kind == "w" else "τ-test τ²"
    w(f"\npoints against the fit on the inliers ({kind}, χ²₃-type, outliers as points left out):\n")
    labels = list(inp.ids) if inp.ids is not None else [str(k + 1) for k in range(len(inp.src))]
    width = max([2] + [len(x) for x in labels])
    w(f"    {'id':<{width}}  {'src line':>8}  {'dst line':>8}{'|e|':>14}{'eᵀWe':>12}{'test':>12}"
      f"{'p-value':>11}  inlier\n")
    for k in range(len(inp.src)):
        w(f"    {labels[k]:<{width}}  {inp.a.lines[inp.rows_a[k]]:>8}  {inp.b.lines[inp.rows_b[k]]:>8}"
          f"{np.linalg.norm(d.residuals[k]):>14.6g}{d.mahalanobis_sq[k]:>12.4g}{test.statistic[k]:>12.4g}"
          f"{test.p_value[k]:>11.3g}  {'yes' if robust.inliers[k] else 'NO'}\n")


def robust_json(robust, inp):
    d, test = _robust_points(robust, inp)
    summary = robust.to_dict()["robust"]
    summary.pop("inliers")
    summary["test"] = test.kind
    finite_or_none = lambda v: float(v) if np.isfinite(v) else None
    points = [{"id": inp.ids[k] if inp.ids is not None else None,
               "src_line": inp.a.lines[inp.rows_a[k]], "dst_line": inp.b.lines[inp.rows_b[k]],
               "residual": d.residuals[k].tolist(), "norm": float(np.linalg.norm(d.residuals[k])),
               "mahalanobis_sq": finite_or_none(d.mahalanobis_sq[k]),
               "statistic": finite_or_none(test.statistic[k]), "p_value": float(test.p_value[k]),
               "inlier": bool(robust.inliers[k])} for k in range(len(inp.src))]
    return summary, points
