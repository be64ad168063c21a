"""``sim3fit traj REF EST``: associate, align and measure the absolute trajectory error, and with
``--metric rpe`` the relative pose error, with ``--metric kitti`` the KITTI odometry metric."""

from __future__ import annotations

import argparse
import json
import sys
import warnings

import numpy as np

_TRAJ_EPILOG = """\
Formats (--format for both files, or --ref-format / --est-format for each; default auto: commas ->
euroc, 12, 18 or 24 blank-separated values -> kitti, otherwise tum); lines starting with # are comments:
  tum    timestamp tx ty tz qx qy qz qw           seconds, quaternion scalar last
  kitti  r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz   no timestamps: poses matched by index
  euroc  timestamp,px,py,pz,qw,qx,qy,qz[,9 ignored]     nanoseconds, quaternion scalar first
Each may end with cxx cxy cxz cyy cyz czz, the position covariance (m²), used by --method ml, and
then oxx oxy oxz oyy oyz ozz, the orientation covariance (rad², a left perturbation in the world
frame), used by --use-orientations.
A timestamp repeated on consecutive lines is read once, from its first line (a warning names them).

The estimate is aligned to the reference, REF ≈ s·R·EST + t, on the first --n-align pose pairs
(default all); the ATE is over all pairs. --metric rpe adds the relative pose error of the aligned
pairs, evo_rpe's: pairs --delta apart in --delta-unit (f frames, m metres of path, d degrees, r
radians of rotation; consecutive, or from every pose with --all-pairs), chosen on EST's poses; the
alignment changes it only through the scale (--align sim3 is evo_rpe -as, se3 or none evo_rpe).
--metric kitti adds the KITTI odometry metric of the aligned pairs, the devkit's: segments of
100, 200, ..., 800 m of REF's path from every 10th pose, their translation error in % of the
length and rotation error in deg/m, in all and per length. Pairs: one-to-one and in time order, nearest in time
first, within --max-diff seconds after adding --offset to EST's timestamps; or, with --associate
interpolate, every EST pose within REF's time span with REF interpolated there (docs/trajectory.md).
--estimate-time-offset estimates the offset jointly with the alignment (its ML: the alignment's J
minimised over the offset too), with its standard deviation from J's curvature.

exit status: 0 success, 1 degenerate geometry or no convergence, 2 bad input
"""


def add_traj_parser(sub):
    """Register the ``traj`` sub-command on an argparse sub-parsers object."""
    t = sub.add_parser("traj", help="align an estimated trajectory to a reference and report the ATE",
                       description="Associate the poses of EST with those of REF by time, align EST to REF "
                       "(REF ≈ s·R·EST + t) and report the absolute trajectory error.",
                       epilog=_TRAJ_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    t.add_argument("ref", metavar="REF", help="reference trajectory (ground truth)")
    t.add_argument("est", metavar="EST", help="estimated trajectory")
    t.add_argument("--align", choices=["sim3", "se3", "posyaw", "none"], default="sim3",
                   help="rpg_trajectory_evaluation's / evo's names: sim3: rotation, translation and scale "
                   "(parameters similarity; default); se3: rigid (parameters rigid); posyaw: yaw about z and "
                   "translation (rigid about rotation axis z; with --scale similarity about it); none: as they are")
    t.add_argument("--scale", action="store_true", help="with --align posyaw: also fit the scale")
    t.add_argument("--method", "--estimator", dest="estimator", choices=["isotropic", "ml", "robust"],
                   default="isotropic",
                   help="isotropic: least squares on the positions (Umeyama, as evo; default); ml: maximum "
                   "likelihood with the files' position covariances; robust: the ML fit on the poses LO-RANSAC "
                   "keeps in each pose's own metric (sim3, se3); --estimator is its older name")
    t.add_argument("--seed", type=int, default=0, help="seed of the robust alignment's sampler (default 0)")
    t.add_argument("--n-align", type=int, default=None, metavar="N",
                   help="align on the first N pose pairs only (default: all)")
    t.add_argument("--max-diff", type=float, default=None, metavar="S",
                   help="largest time difference of a pair, seconds (default 0.01)")
    t.add_argument("--offset", type=float, default=0.0, metavar="S",
                   help="seconds added to EST's timestamps before pairing (default 0)")
    t.add_argument("--associate", choices=["nearest", "interpolate"], default=None,
                   help="nearest: pair each pose with the nearest in time within --max-diff (default; interpolate "
                   "with --estimate-time-offset); "
                   "interpolate: REF interpolated at EST's timestamps (positions linearly, orientations by slerp), "
                   "never extrapolated: EST poses outside REF's time span are left out and counted")
    t.add_argument("--use-orientations", action="store_true",
                   help="align the orientations too (each pair's rotation residual weighted by --orientation-std), "
                   "so that the roll about a nearly straight trajectory is determined; sim3 and se3 only")
    t.add_argument("--orientation-std", type=float, default=None, metavar="RAD",
                   help="--use-orientations: the orientation standard deviation of a pose pair, radians, in the "
                   "positions' scale (with --method ml and the files' absolute position covariances: absolute)")
    t.add_argument("--estimate-time-offset", action="store_true",
                   help="estimate the offset of EST's clock (REF interpolated at EST's times + offset) jointly with "
                   "the alignment, within --offset ± --time-offset-range; JSON key time_offset (value, std in s)")
    t.add_argument("--time-offset-range", type=float, default=None, metavar="S",
                   help="--estimate-time-offset: search the offset within --offset ± S seconds (default 0.5)")
    t.add_argument("--max-gap", type=float, default=None, metavar="S",
                   help="--associate interpolate: leave out EST poses between REF poses more than S seconds apart "
                   "(default: no limit)")
    formats = ["auto", "tum", "kitti", "euroc"]
    t.add_argument("--format", choices=formats, default=None,
                   help="format of both files (default auto; --ref-format / --est-format for each)")
    t.add_argument("--ref-format", choices=formats, default=None, help="format of REF (default: --format)")
    t.add_argument("--est-format", choices=formats, default=None, help="format of EST (default: --format)")
    t.add_argument("--metric", choices=["ate", "rpe", "kitti"], default="ate",
                   help="ate: the absolute trajectory error (default); rpe: also the relative pose error; kitti: "
                   "also the KITTI odometry metric (segments of 100..800 m on REF's path)")
    t.add_argument("--delta", type=float, default=1.0, metavar="D",
                   help="--metric rpe: the distance of a pair's poses, in --delta-unit (default 1)")
    t.add_argument("--delta-unit", choices=["f", "m", "d", "r"], default="f",
                   help="--metric rpe: frames (default), metres of travelled path, degrees or radians of rotation")
    t.add_argument("--all-pairs", action="store_true",
                   help="--metric rpe: pairs from every pose, not only consecutive ones")
    t.add_argument("--plot", metavar="FILE", default=None,
                   help="write a figure (top view and x, y, z, coloured by the error; .png/.svg/.pdf)")
    t.add_argument("--json", action="store_true", help="print the result as JSON")
    return t


def run_traj(args, out):
    """Run ``sim3fit traj``; returns the exit code (errors raise ValueError / GeometryError)."""
    from ..trajectory import TrajectoryWarning, evaluate, kind_parameters, plot, read_trajectory

    if args.n_align is not None and args.n_align < 3:
        raise ValueError(f"--n-align must be an integer >= 3, got {args.n_align}")
    if args.scale and args.align != "posyaw":
        raise ValueError("--scale is for --align posyaw (sim3 always fits the scale, se3 never)")
    alignment = kind_parameters(args.align, args.scale)  # rpg/evo's names -> parameters, rotation_axis
    ref_format, est_format = (_file_format(args, "ref"), _file_format(args, "est"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TrajectoryWarning)  # printed below from ..warnings, one line each
        ref = read_trajectory(args.ref, ref_format)
        est = read_trajectory(args.est, est_format)
    for w in ref.warnings + est.warnings:
        print(f"sim3fit: warning: {w}", file=sys.stderr)
    if args.use_orientations:
        has = ref.orientation_covariances is not None or est.orientation_covariances is not None
        if args.orientation_std is None and not has:
            raise ValueError("--use-orientations needs --orientation-std RAD, or the orientation covariance columns "
                             "oxx..ozz in REF or EST")
        if args.orientation_std is not None and has:
            raise ValueError("--orientation-std and the files' orientation covariances (oxx..ozz) both weigh the "
                             "orientations: the orientation weight is given twice; give one of them")
    if args.estimator == "ml" and args.align != "none" and ref.covariances is None and est.covariances is None:
        raise ValueError("--method ml needs position covariances (cxx..czz columns) in REF or EST")
    parameters, axis = alignment if alignment is not None else (None, None)
    max_diff_given, range_given = args.max_diff is not None, args.time_offset_range is not None
    args.max_diff = 0.01 if args.max_diff is None else args.max_diff
    args.time_offset_range = 0.5 if args.time_offset_range is None else args.time_offset_range
    for flag, value, least in (("--max-diff", args.max_diff, 0.0), ("--offset", args.offset, None)):
        if not (np.isfinite(value) and (least is None or value >= least)):
            raise ValueError(f"{flag} must be a finite number of seconds{' >= 0' if least is not None else ''}, "
                             f"got {value:g}")
    if args.orientation_std is not None and not args.use_orientations:
        raise ValueError("--orientation-std is an option of --use-orientations")
    if args.use_orientations:
        if args.orientation_std is not None and not (np.isfinite(args.orientation_std) and args.orientation_std > 0):
            raise ValueError(f"--orientation-std must be a finite number of radians > 0, got {args.orientation_std:g}")
        if alignment is None or alignment[1] is not None or args.estimator == "robust":
            raise ValueError("--use-orientations is for --align sim3 or se3 with --method isotropic or ml")
        if args.estimate_time_offset:
            raise ValueError("--use-orientations and --estimate-time-offset do not go together yet: the offset is "
                             "estimated from the positions")
    if args.associate is None:
        args.associate = "interpolate" if args.estimate_time_offset else "nearest"
    if args.estimate_time_offset:
        if args.associate != "interpolate":
            raise ValueError("--estimate-time-offset interpolates REF at EST's times plus the offset: it takes "
                             "--associate interpolate (the default with it), not nearest")
        if alignment is None:
            raise ValueError("--estimate-time-offset estimates the offset jointly with the alignment: not with "
                             "--align none")
        if args.estimator == "robust":
            raise ValueError("--estimate-time-offset works with --method isotropic or ml, not robust")
        if not (np.isfinite(args.time_offset_range) and args.time_offset_range > 0):
            raise ValueError(f"--time-offset-range must be a finite number of seconds > 0, got "
                             f"{args.time_offset_range:g}")
    elif range_given:
        raise ValueError("--time-offset-range is an option of --estimate-time-offset")
    if args.associate == "interpolate" and max_diff_given:
        raise ValueError("--max-diff is the nearest association's: --associate interpolate pairs every EST pose "
                         "within REF's time span (--max-gap limits the gaps it interpolates across)")
    if args.max_gap is not None and args.associate != "interpolate":
        raise ValueError("--max-gap is an option of --associate interpolate")
    if args.max_gap is not None and not (np.isfinite(args.max_gap) and args.max_gap >= 0):
        raise ValueError(f"--max-gap must be a finite number of seconds >= 0, got {args.max_gap:g}")
    ev = evaluate(ref, est, parameters=parameters, rotation_axis=axis, align=alignment is not None,
                  method=args.estimator, n_align=args.n_align, seed=args.seed, max_diff=args.max_diff,
                  offset=args.offset, association=args.associate, max_gap=args.max_gap,
                  estimate_time_offset=args.estimate_time_offset,
                  time_offset_search=(-args.time_offset_range, args.time_offset_range),
                  use_orientations=args.use_orientations, orientation_std=args.orientation_std)
    converged = ev.alignment is None or ev.alignment.converged
    if ev.time_offset is not None and not ev.time_offset.converged:
        converged = False
    relative = None
    if args.metric == "rpe":
        _check_delta(args.delta, args.delta_unit)
        from ..trajectory import rpe

        relative = rpe(ev.ref, ev.est_aligned, delta=args.delta, delta_unit=args.delta_unit, all_pairs=args.all_pairs,
                       alignment=ev.alignment)
    elif args.all_pairs or args.delta != 1.0 or args.delta_unit != "f":
        raise ValueError("--delta, --delta-unit and --all-pairs are options of --metric rpe")
    kitti = None
    if args.metric == "kitti":
        from ..trajectory import kitti_error

        kitti = kitti_error(ev.ref, ev.est_aligned, alignment=ev.alignment)
    if args.plot:
        plot(ev, args.plot, rpe=relative, kitti=kitti)
    if args.json:
        d = ev.to_dict()
        d["ref"], d["est"] = args.ref, args.est
        d["warnings"] = list(ref.warnings + est.warnings)
        if relative is not None:
            d["rpe"] = relative.to_dict()
        if kitti is not None:
            d["kitti"] = kitti.to_dict()
        if args.plot:
            d["plot"] = args.plot
        out.write(json.dumps(d, indent=2) + "\n")
    else:
        out.write(_report(ev, args, relative, kitti))
    if not converged:  # as `sim3fit fit`: the report is printed, and one line says why it failed
        if ev.time_offset is not None and not ev.time_offset.converged:
            print(f"sim3fit: the time offset was not determined: {ev.time_offset.message}", file=sys.stderr)
        else:
            print(f"sim3fit: the alignment did not converge: {ev.alignment.message}", file=sys.stderr)
        return 1
    return 0


def _check_delta(delta, unit):
    """--delta for its --delta-unit, in the command line's words."""
    if not (np.isfinite(delta) and delta >= 0):
        raise ValueError(f"--delta must be a finite number >= 0, got {delta:g}")
    if unit == "f" and (delta != int(delta) or delta < 1):
        raise ValueError(f"--delta in frames (--delta-unit f) must be a whole number >= 1, got {delta:g}")
    if unit in ("d", "r") and delta > (180.0 if unit == "d" else np.pi):
        raise ValueError(f"--delta must be an angle within [0, {'180' if unit == 'd' else 'pi'}] "
                         f"(--delta-unit {unit}), got {delta:g}")


def _file_format(args, which):
    own = getattr(args, f"{which}_format")
    if own is not None and args.format is not None and own != args.format:
        raise ValueError(f"--{which}-format {own} contradicts --format {args.format}: give one of them")
    return own or args.format or "auto"


def _report(ev, args, relative=None, kitti=None):
    a = ev.association
    if a.method == "interpolate":
        how = (f" (reference interpolated at the estimate's times, offset {a.offset:g} s; left out: {a.n_outside} "
               f"outside its time span" + (f", {a.n_in_gaps} in gaps over {a.max_gap:g} s" if a.max_gap is not None
                                           else "") + ")")
    else:
        how = "" if a.max_diff is None else f" (max diff {a.max_diff:g} s, offset {a.offset:g} s)"
    lines = [f"pairs: {len(a)} of {a.n_ref} reference and {a.n_est} estimated poses" + how]
    if ev.time_offset is not None:
        to = ev.time_offset
        lines.append(f"time offset: {to.value:.6g} ± {to.std:.3g} s (REF at EST's time + offset; searched "
                     f"[{to.search[0]:g}, {to.search[1]:g}] s on {to.n_poses} poses; {to.message})")
    fit = ev.alignment
    if fit is None:
        lines.append("alignment: none")
    else:
        se = fit.std_errors
        lines.append(f"alignment: {ev.kind} ({ev.method}) on {fit.n_points} pairs, REF ≈ s·R·EST + t; "
                     f"{fit.message}")
        if ev.robust is not None:
            out_pairs = np.flatnonzero(~ev.robust.inliers)
            rob = ev.robust
            lines.append(f"  robust: {rob.n_inliers} of {rob.n_points} pairs kept (ε {rob.noise_level:.3g}, "
                         f"{rob.trials} trials); left out: "
                         + (", ".join(str(int(i)) for i in out_pairs[:20]) + (" ..." if out_pairs.size > 20 else "")
                            if out_pairs.size else "none"))
        lines.append(f"  rotation vector [rad]: {_vec(fit.transform.rotvec)}  ± {_vec(se[:3])}")
        lines.append(f"  t [m]:                 {_vec(fit.t)}  ± {_vec(se[3:6])}")
        if fit.parameters == "similarity":
            lines.append(f"  s:                     {fit.s:.9g}  ± {se[6]:.3g}")
    for name, stats, unit in (("translation", ev.ate.translation_stats, "m"),
                              ("rotation", ev.ate.rotation_stats, "deg")):
        if stats is None:
            continue
        lines.append(f"ATE {name} [{unit}]: " + _stats_text(stats))
    if ev.nees is not None:
        n = ev.nees
        lines.append(f"NEES of EST's covariances: mean {n['mean']:.4g} (3 if consistent), χ²({n['dof']}) p-value "
                     f"{n['p_value']:.3g} over {n['poses']} poses")
    if relative is not None:
        unit = {"f": "frames", "m": "m", "d": "deg", "r": "rad"}[relative.delta_unit]
        lines.append(f"RPE: {relative.pairs.shape[0]} pairs, delta {relative.delta:g} {unit}"
                     + (" (all pairs)" if relative.all_pairs else ""))
        for name, stats, u in (("translation", relative.translation_stats, "m"),
                               ("rotation", relative.rotation_stats, "deg")):
            lines.append(f"RPE {name} [{u}]: " + _stats_text(stats))
    if kitti is not None:
        sd = kitti.stds or {}
        pm = {k: f" ± {v:.2g}" for k, v in sd.items()}
        lines.append(f"KITTI: translation {kitti.translation_percent:.6g}{pm.get('translation_percent', '')} %  "
                     f"rotation {kitti.rotation_deg_per_m:.6g}{pm.get('rotation_deg_per_m', '')} deg/m over "
                     f"{kitti.first.size} segments of {min(kitti.lengths):g}-{max(kitti.lengths):g} m")
        for length, v in kitti.per_length.items():
            lines.append(f"  {length:g} m: translation {v['translation_percent']:.6g} %  rotation "
                         f"{v['rotation_deg_per_m']:.6g} deg/m  ({v['segments']} segments)")
    if args.plot:
        lines.append(f"wrote {args.plot}")
    return "\n".join(lines) + "\n"


def _stats_text(stats):
    """The statistics on one line, the rmse with its standard deviation when there is one."""
    parts = []
    for k, v in stats.values().items():
        if k == "sse":
            continue
        pm = f" ± {stats.stds[k]:.2g}" if stats.stds is not None and k == "rmse" else ""
        parts.append(f"{k} {v:.6g}{pm}")
    return "  ".join(parts)


def _vec(v):
    return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"
