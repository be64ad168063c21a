"""The ``sim3fit`` command line: one module per command (fit, apply, reproduce, traj, helmert),
``main`` here.

Exit codes: 0 success; 1 the fit ran but did not converge (or the geometry is degenerate);
2 bad input (files, arguments, data); 3 a bug; 130 interrupted. Errors are one line on stderr,
never a traceback.
"""

from __future__ import annotations

import sys

from .._validate import GeometryError, OptionError
from ._common import EXIT_BAD_INPUT, EXIT_FIT_FAILED, EXIT_INTERNAL, EXIT_OK, _Parser, _UsageError
from .apply import add_apply_parser, run_apply
from .fit import add_fit_parser, run_fit
from .helmert import add_helmert_parser, run_helmert
from .reproduce import add_reproduce_parser, run_reproduce
from .traj import add_traj_parser, run_traj

__all__ = ["main", "OPTION_FLAGS"]


def _build_parser():
    from .. import __version__

    p = _Parser(
        prog="sim3fit",
        description="Maximum-likelihood 3-D similarity (dst ≈ s·R·src + t) from points with "
        "per-point anisotropic covariances (Hara, Niitsuma & Kanatani 2011).",
        epilog="Run 'sim3fit COMMAND --help' for each command's options.",
    )
    p.add_argument("--version", action="version", version=f"sim3fit {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    add_fit_parser(sub)
    add_apply_parser(sub)
    r = add_reproduce_parser(sub)
    add_traj_parser(sub)
    add_helmert_parser(sub)
    return p, r


# The command line's flag for each option that an OptionError of the library names, by command
# (tests/test_cli_messages.py: every OptionError the library raises has one where it can occur).
OPTION_FLAGS = {
    ("fit", "allow_unmatched"): "--allow-unmatched",
    ("helmert", "allow_no_matrix"): "--allow-no-matrix",
    ("helmert", "allow_unmatched"): "--allow-unmatched",
    ("apply", "orthonormalize"): "--orthonormalize",
    ("traj", "all_pairs"): "--all-pairs",
}


def main(argv=None) -> int:
    parser, reproduce_parser = _build_parser()
    out = sys.stdout
    try:
        args = parser.parse_args(argv)
        if args.command == "fit":
            return run_fit(args, out)
        if args.command == "apply":
            return run_apply(args, out)
        if args.command == "reproduce":
            return run_reproduce(args, out, reproduce_parser)
        if args.command == "traj":
            return run_traj(args, out)
        if args.command == "helmert":
            return run_helmert(args, out)
        parser.print_help(out)
        return EXIT_BAD_INPUT
    except _UsageError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_BAD_INPUT
    except GeometryError as exc:
        print(f"sim3fit: degenerate geometry: {exc}", file=sys.stderr)
        return EXIT_FIT_FAILED
    except OptionError as exc:  # the remedy named as this command line's flag
        flag = OPTION_FLAGS.get((args.command, exc.option))
        print(f"sim3fit: error: {exc.naming(flag) if flag else exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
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
