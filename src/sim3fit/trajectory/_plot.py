"""A figure of an evaluation: top view and per-axis positions, the estimate coloured by its error;
below, a row per further metric (the RPE per pair, the KITTI errors against segment length)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot"]


def plot(evaluation, path, *, rpe=None, kitti=None):
    """Write a figure of a :class:`TrajectoryEvaluation` to `path` (.png, .svg, .pdf: by its suffix):
    the top view (the plane of the reference's two widest axes) of the reference and of the aligned
    estimate coloured by the translation
    error, and x, y, z against time (or pose index) beside it. Below, for an :class:`RPE` (`rpe`),
    its translation and rotation error per pair against the pair's second pose, and for a
    :class:`KittiError` (`kitti`), each segment's translation [%] and rotation [deg/m] error
    against its length with the mean per length. Needs matplotlib (sim3fit[plot]). Returns the
    path."""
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
    extra = [m for m in (rpe, kitti) if m is not None]
    fig = Figure(figsize=(11, 8 + 2.8 * len(extra)), layout="constrained")
    grid = fig.add_gridspec(3 + len(extra), 2, width_ratios=(1.3, 1), height_ratios=(1, 1, 1) + (1.4,) * len(extra))
    top = fig.add_subplot(grid[:3, 0])
    # the top view is the plane of the reference's two widest axes (x–y for TUM, x–z for KITTI's
    # camera frame, whose y points down)
    a, b = sorted(np.argsort(np.ptp(ref, axis=0))[-2:].tolist())
    top.plot(ref[:, a], ref[:, b], color="0.45", lw=1.2, ls="--", label="reference")
    segments = np.stack([est[:-1][:, [a, b]], est[1:][:, [a, b]]], axis=1)
    lines = LineCollection(segments, cmap="viridis", linewidths=2.0)
    lines.set_array(0.5 * (err[:-1] + err[1:]) if len(err) > 1 else err)
    top.add_collection(lines)
    top.autoscale()
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel(f"{'xyz'[a]} [m]")
    top.set_ylabel(f"{'xyz'[b]} [m]")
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
    row = 3
    if rpe is not None:
        at = x_axis[rpe.pairs[:, 1]]
        for col, (values, label) in enumerate(((rpe.translation, "RPE translation [m]"),
                                               (rpe.rotation, "RPE rotation [deg]"))):
            ax = fig.add_subplot(grid[row, col])
            ax.plot(at, values, lw=0.8, color="C0")
            ax.set_xlabel(x_label)
            ax.set_ylabel(label)
        ax.set_title(f"{rpe.pairs.shape[0]} pairs, delta {rpe.delta:g} {rpe.delta_unit}"
                     + (" (all pairs)" if rpe.all_pairs else ""))
        row += 1
    if kitti is not None:
        means = sorted(kitti.per_length.items())
        for col, (values, scale, key, label) in enumerate((
                (kitti.translation, 100.0, "translation_percent", "translation error [%]"),
                (kitti.rotation, 1.0, "rotation_deg_per_m", "rotation error [deg/m]"))):
            ax = fig.add_subplot(grid[row, col])
            ax.scatter(kitti.length, scale * values, s=4, alpha=0.3, color="C0", label="segments")
            ax.plot([L for L, _ in means], [v[key] for _, v in means], "o-", color="C3", label="mean per length")
            ax.set_xlabel("segment length [m]")
            ax.set_ylabel(label)
            ax.set_title(f"KITTI {kitti.translation_percent:.3g} % ({kitti.first.size} segments)" if col == 0
                         else f"KITTI {kitti.rotation_deg_per_m:.3g} deg/m")
        ax.legend(loc="best")
    FigureCanvasAgg(fig)
    try:
        fig.savefig(path, dpi=120)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: cannot write the figure ({exc})") from None
    return path
