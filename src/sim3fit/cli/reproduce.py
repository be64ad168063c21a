"""``sim3fit reproduce table2|fig1|fig2``: the paper's experiments."""

from __future__ import annotations

import json

from ._common import EXIT_BAD_INPUT, EXIT_OK, _Parser, out_dir


def add_reproduce_parser(sub):
    """Register the ``reproduce`` sub-command; returns its parser (printed when no experiment is named)."""
    r = sub.add_parser("reproduce", help="reproduce the paper's experiments",
                       description="Reproduce the experiments of Hara, Niitsuma & Kanatani (2011).")
    rsub = r.add_subparsers(dest="experiment", metavar="EXPERIMENT", parser_class=_Parser)
    t2 = rsub.add_parser("table2", help="§7: the GPS data of Table 1, all methods beside the printed Table 2",
                         description="Fit the paper's GPS data (Table 1 with its covariances, shipped "
                         "with sim3fit) and print our results beside the printed Table 2.")
    t2.add_argument("--json", action="store_true", help="print the comparison as JSON")
    f2 = rsub.add_parser("fig2", help="§6: Monte Carlo of the stereo simulation, RMS errors vs σ with the KCR bound",
                         description="Run the stereo simulation of §6 (scene: sim3fit.experiments.simulation.StereoScene) "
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
    return r


def run_reproduce(args, out, parser):
    from ..experiments import reproduce

    if args.experiment == "table2":
        result = reproduce.table2()
        if args.json:
            out.write(json.dumps(result, indent=2) + "\n")
        else:
            out.write(reproduce.format_table2(result) + "\n")
        return EXIT_OK
    if args.experiment == "fig2":
        return _run_fig2(args, out)
    if args.experiment == "fig1":
        from ..experiments.montecarlo import plot_fig1

        if not (args.sigma > 0):
            raise ValueError(f"--sigma must be positive, got {args.sigma}")
        paths = plot_fig1(out_dir=out_dir(args.out), sigma=args.sigma)
        out.write("wrote " + ", ".join(str(p) for p in paths) + "\n")
        return EXIT_OK
    parser.print_help(out)
    return EXIT_BAD_INPUT


def _run_fig2(args, out):
    from ..experiments import montecarlo

    if args.trials is not None and args.trials < 1:
        raise ValueError(f"--trials must be a positive integer, got {args.trials}")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be a positive integer, got {args.workers}")
    if args.seed < 0:
        raise ValueError(f"--seed must be non-negative, got {args.seed}")
    d = out_dir(args.out)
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
