"""The ``sim3fit`` command line.

Exit codes: 0 success; 1 the fit ran but did not converge (or the geometry is degenerate);
2 bad input (files, arguments, data). Errors are one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings

import numpy as np

from ._validate import GeometryError

EXIT_OK, EXIT_FIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERNAL = 0, 1, 2, 3

_FIT_EPILOG = """\
CSV format: a header row, then one point per row. Columns x,y,z are required; an optional id
column matches points between the files by id (otherwise rows are matched in order); optional
columns cxx,cxy,cxz,cyy,cyz,czz give each point's covariance (upper triangle, in the coordinates'
unit squared; omitted means the identity, i.e. equal isotropic noise). Lines starting with # are
comments.

The model is DST ≈ s·R·SRC + t. Covariances are taken as known up to one common factor ε²:
the a-posteriori standard errors (scaled by the estimated ε̂) are reported; the χ² p-value and the
a-priori covariance assume the covariances are absolute.

exit status: 0 success, 1 no convergence or degenerate fit, 2 bad input
"""


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors in one line with exit status 2."""

    def error(self, message):
        raise _UsageError(f"{self.prog}: error: {message}")


class _UsageError(Exception):
    pass


def _build_parser():
    p = _Parser(
        prog="sim3fit",
        description="Maximum-likelihood 3-D similarity (dst ≈ s·R·src + t) from points with "
        "per-point anisotropic covariances (Hara, Niitsuma & Kanatani 2011).",
        epilog="Run 'sim3fit COMMAND --help' for each command's options.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    f = sub.add_parser("fit", help="fit a similarity between two point files",
                       description="Fit DST ≈ s·R·SRC + t to two CSV point files.",
                       epilog=_FIT_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    f.add_argument("src", metavar="SRC", help="CSV file of the source points r")
    f.add_argument("dst", metavar="DST", help="CSV file of the destination points r'")
    f.add_argument("--method", choices=["ml", "isotropic", "ml-rotation"], default="ml",
                   help="ml: Method 3, joint ML of R, t, s (default); isotropic: Method 1, closed form; "
                   "ml-rotation: Method 2, ML rotation with Method 1's t and s")
    f.add_argument("--rigid", action="store_true", help="fix the scale s = 1 (rigid motion)")
    f.add_argument("--json", action="store_true", help="print the result as JSON")
    f.add_argument("--allow-unmatched", action="store_true",
                   help="with id columns, fit the ids present in both files and report the others "
                   "(default: unmatched ids are an error)")
    f.add_argument("--max-iter", type=int, default=100, help="iteration limit of the LM (default 100)")

    r = sub.add_parser("reproduce", help="reproduce the paper's experiments",
                       description="Reproduce the experiments of Hara, Niitsuma & Kanatani (2011).")
    rsub = r.add_subparsers(dest="experiment", metavar="EXPERIMENT", parser_class=_Parser)
    t2 = rsub.add_parser("table2", help="§7: the GPS data of Table 1, all methods beside the printed Table 2",
                         description="Fit the paper's GPS data (Table 1 with its covariances, shipped "
                         "with sim3fit) and print our results beside the printed Table 2.")
    t2.add_argument("--json", action="store_true", help="print the comparison as JSON")
    f2 = rsub.add_parser("fig2", help="§6: Monte Carlo of the stereo simulation, RMS errors vs σ with the KCR bound",
                         description="Run the stereo simulation of §6 (scene: sim3fit.simulation.StereoScene) "
                         "and write the RMS errors of eq. (34) for Methods 1-3 and the KCR lower bound as "
                         "fig2.csv, fig2.json, fig2.png and fig2.svg.")
    f2.add_argument("--trials", type=int, default=None, help="trials per σ (default 1000, as in the paper)")
    f2.add_argument("--sigmas", type=float, nargs="+", default=None, metavar="SIGMA",
                    help="image noise levels in pixels (default: the scene's 10 values)")
    f2.add_argument("--seed", type=int, default=0, help="random seed (default 0); results do not depend on --workers")
    f2.add_argument("--workers", type=int, default=None, help="parallel worker processes (default: all cores)")
    f2.add_argument("--out", default="out", help="output folder (default ./out)")
    f2.add_argument("--json", action="store_true", help="also print the table as JSON on stdout")
    f2.add_argument("--no-plot", action="store_true", help="skip the figure (no matplotlib needed)")
    f1 = rsub.add_parser("fig1", help="§6: the grid in both epochs with its error ellipsoids, and the stereo images",
                         description="Draw the simulated scene like the paper's Fig. 1: fig1.png and fig1.svg.")
    f1.add_argument("--out", default="out", help="output folder (default ./out)")
    f1.add_argument("--sigma", type=float, default=1.0, help="image noise (px) for the ellipsoids (default 1)")
    return p, r


def _print_fit_table(fit, ids, unmatched, out):
    axis, angle = fit.axis_angle
    se = fit.std_errors
    names = ["ω_x [rad]", "ω_y [rad]", "ω_z [rad]", "t_x", "t_y", "t_z", "s"][: len(se)]
    w = out.write
    w(f"method      {fit.method}{' (rigid, s = 1)' if fit.fix_scale else ''}\n")
    w(f"points      {fit.n_points}{'  matched by id' if ids is not None else '  matched by row order'}\n")
    if unmatched:
        w(f"unmatched   {len(unmatched)} id(s) left out: {', '.join(unmatched)}\n")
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
    w(f"\nJ = {fit.cost:.6g}   dof = {fit.dof}   ε̂ = {fit.noise_level:.4g}   "
      f"χ² p-value = {fit.p_value:.3g} (if the covariances are absolute)\n")


def _cmd_fit(args, out):
    from .fit import fit_similarity
    from .io import match_points, read_points_csv

    if args.max_iter < 1:
        raise ValueError(f"--max-iter must be a positive integer, got {args.max_iter}")
    a = read_points_csv(args.src)
    b = read_points_csv(args.dst)
    src, src_cov, dst, dst_cov, ids, unmatched = match_points(a, b, args.allow_unmatched)
    # A file without covariance columns next to one with them: the identity, as before, until
    # the command line asks which is meant (the library refuses None beside given covariances).
    if (src_cov is None) != (dst_cov is None):
        src_cov = np.eye(3) if src_cov is None else src_cov
        dst_cov = np.eye(3) if dst_cov is None else dst_cov
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # reported from fit.warnings below, once, on one line each
        fit = fit_similarity(src, dst, src_cov, dst_cov, method=args.method, fix_scale=args.rigid,
                             max_iter=args.max_iter)
    if args.json:
        d = fit.to_dict()
        keep = ("R", "t", "s", "cost", "dof", "noise_level", "covariance", "covariance_apriori",
                "std_errors", "p_value", "iterations", "converged", "method", "message",
                "parameter_names", "n_points", "fix_scale", "warnings")
        d = {k: d[k] for k in keep}
        d["ids"] = list(ids) if ids is not None else None
        d["unmatched_ids"] = unmatched
        out.write(json.dumps(d, indent=2) + "\n")
    else:
        _print_fit_table(fit, ids, unmatched, out)
    for w in fit.warnings:
        print(f"sim3fit: warning: {w}", file=sys.stderr)
    if not fit.converged:
        print(f"sim3fit: the fit did not converge: {fit.message}", file=sys.stderr)
        return EXIT_FIT_FAILED
    return EXIT_OK


def _cmd_reproduce(args, out, parser):
    from . import reproduce

    if args.experiment == "table2":
        result = reproduce.table2()
        if args.json:
            out.write(json.dumps(result, indent=2) + "\n")
        else:
            out.write(reproduce.format_table2(result) + "\n")
        return EXIT_OK
    if args.experiment == "fig2":
        return _cmd_fig2(args, out)
    if args.experiment == "fig1":
        from .montecarlo import plot_fig1

        if not (args.sigma > 0):
            raise ValueError(f"--sigma must be positive, got {args.sigma}")
        paths = plot_fig1(out_dir=_out_dir(args.out), sigma=args.sigma)
        out.write("wrote " + ", ".join(str(p) for p in paths) + "\n")
        return EXIT_OK
    parser.print_help(out)
    return EXIT_BAD_INPUT


def _out_dir(path):
    from pathlib import Path

    d = Path(path)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"--out {path}: cannot create the folder ({exc.strerror})") from None
    return d


def _cmd_fig2(args, out):
    from . import montecarlo

    if args.trials is not None and args.trials < 1:
        raise ValueError(f"--trials must be a positive integer, got {args.trials}")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be a positive integer, got {args.workers}")
    if args.seed < 0:
        raise ValueError(f"--seed must be non-negative, got {args.seed}")
    d = _out_dir(args.out)
    result = montecarlo.run_fig2(sigmas=args.sigmas, trials=args.trials, seed=args.seed,
                                 workers=args.workers, progress=montecarlo.TqdmProgress())
    result.to_csv(d / "fig2.csv")
    result.to_json(d / "fig2.json")
    written = [d / "fig2.csv", d / "fig2.json"]
    if not args.no_plot:
        written += list(montecarlo.plot_fig2(result, d))
    if args.json:
        out.write(json.dumps(result.to_dict(), indent=2) + "\n")
    else:
        out.write(result.table() + "\n")
    out.write("wrote " + ", ".join(str(p) for p in written) + "\n")
    return EXIT_OK


def main(argv=None) -> int:
    parser, reproduce_parser = _build_parser()
    out = sys.stdout
    try:
        args = parser.parse_args(argv)
        if args.command == "fit":
            return _cmd_fit(args, out)
        if args.command == "reproduce":
            return _cmd_reproduce(args, out, reproduce_parser)
        parser.print_help(out)
        return EXIT_BAD_INPUT
    except _UsageError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_BAD_INPUT
    except GeometryError as exc:
        print(f"sim3fit: degenerate geometry: {exc}", file=sys.stderr)
        return EXIT_FIT_FAILED
    except (ValueError, NotImplementedError) as exc:
        print(f"sim3fit: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("sim3fit: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return EXIT_OK
    except Exception as exc:  # a bug: still one line, no traceback
        print(f"sim3fit: internal error ({type(exc).__name__}: {exc}); please report it", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
