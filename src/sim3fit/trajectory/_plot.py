"""A figure of an evaluation: top view and per-axis positions, the estimate coloured by its error."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot"]


def plot(evaluation, path):
    """Write a figure of a :class:`TrajectoryEvaluation` to `path` (.png, .svg, .pdf: by its suffix):
    the top view (x–y) of the reference and of the aligned estimate coloured by the translation
    error, and x, y, z against time (or pose index) below. Needs matplotlib (sim3fit[plot]).
    Returns the path."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.collections import LineCollection
        from matplotlib.figure import Figure
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("plotting needs matplotlib: pip install sim3fit[plot]") from exc
    path = Path(path)
    ref, est, err = evaluation.ref.positions, evaluation.est_aligned.positions, evaluation.ate.translation
    t = evaluation.ref.timestamps
    x_axis, x_label = (t - t[0], "time [s]") if t is not None else (np.arange(len(ref)), "pose")
    fig = Figure(figsize=(11, 8), layout="constrained")
    grid = fig.add_gridspec(3, 2, width_ratios=(1.3, 1))
    top = fig.add_subplot(grid[:, 0])
    top.plot(ref[:, 0], ref[:, 1], color="0.45", lw=1.2, ls="--", label="reference")
    segments = np.stack([est[:-1, :2], est[1:, :2]], axis=1)
    lines = LineCollection(segments, cmap="viridis", linewidths=2.0)
    lines.set_array(0.5 * (err[:-1] + err[1:]) if len(err) > 1 else err)
    top.add_collection(lines)
    top.autoscale()
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("x [m]")
    top.set_ylabel("y [m]")
    rmse = evaluation.ate.translation_stats.rmse
    top.set_title(f"top view: align {evaluation.kind} ({evaluation.method}), ATE rmse {rmse:.4g} m")
    top.legend(loc="best")
    fig.colorbar(lines, ax=top, label="translation error [m]", shrink=0.8)
    for k, name in enumerate("xyz"):
        ax = fig.add_subplot(grid[k, 1])
        ax.plot(x_axis, ref[:, k], color="0.45", lw=1.0, ls="--")
        ax.scatter(x_axis, est[:, k], c=err, cmap="viridis", s=3)
        ax.set_ylabel(f"{name} [m]")
        if k == 2:
            ax.set_xlabel(x_label)
    FigureCanvasAgg(fig)
    try:
        fig.savefig(path, dpi=120)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot write the figure ({exc})") from None
    return path
