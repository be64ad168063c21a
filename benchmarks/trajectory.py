"""A 10⁵-pose trajectory, end to end: read two TUM files, associate by time, align (sim3), ATE —
sim3fit beside evo, in one run (interleaved rounds), and the results checked to agree; and the RPE
(10 frames, consecutive and all pairs; 10 m of path) of the associated, aligned poses beside evo's.

    python benchmarks/trajectory.py --out DIR   # writes DIR/trajectory.md and DIR/trajectory.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import fmt_time, interleaved, machine  # noqa: E402

import sim3fit  # noqa: E402
from sim3fit import trajectory as tj  # noqa: E402


def make_files(d, n, seed=0):
    """A loop sampled at 200 Hz (ref) and an estimate at its own jittered stamps with gaps, in
    another frame and scale; also with drift covariances (14-column TUM, which evo does not read)."""
    rng = np.random.default_rng(seed)
    t = 1.4e9 + 0.005 * np.arange(n)
    th = np.linspace(0, 6 * np.pi, n)
    pos = np.c_[30 * np.cos(th), 20 * np.sin(th), 2 * np.sin(5 * th)]
    rot = Rotation.from_rotvec(np.c_[0.05 * np.sin(th), 0.05 * np.cos(th), th])
    np.savetxt(d / "ref.txt", np.c_[t, pos, rot.as_quat()], fmt="%.9f %.6f %.6f %.6f %.9f %.9f %.9f %.9f")
    G = sim3fit.Similarity.from_rotvec([0.1, -0.2, 0.8], [4.0, -1.0, 2.0], 0.7)
    keep = rng.random(n) > 0.05
    sd = 0.01 + 0.1 * np.arange(n) / n
    est = G.apply(pos + sd[:, None] * rng.normal(size=(n, 3)))
    cov = (0.7 * sd) ** 2
    upper = np.c_[cov, 0 * cov, 0 * cov, cov, 0 * cov, cov]
    rows = np.c_[t + rng.uniform(-0.002, 0.002, n), est, (Rotation.from_matrix(G.R) * rot).as_quat(), upper][keep]
    np.savetxt(d / "est_cov.txt", rows, fmt="%.9f")  # evo reads 8 columns only
    np.savetxt(d / "est.txt", rows[:, :8], fmt="%.9f")
    return d / "ref.txt", d / "est.txt", d / "est_cov.txt"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--poses", type=int, default=100_000)
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args(argv)
    from evo.core import metrics, sync
    from evo.tools import file_interface

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        ref_path, est_path, est_cov_path = make_files(Path(tmp), args.poses)

        def ours(method="isotropic"):
            est_file = est_path if method == "isotropic" else est_cov_path
            return tj.evaluate(tj.read_tum(ref_path), tj.read_tum(est_file), parameters="similarity", method=method)

        def theirs():
            r = file_interface.read_tum_trajectory_file(str(ref_path))
            e = file_interface.read_tum_trajectory_file(str(est_path))
            r, e = sync.associate_trajectories(r, e, max_diff=0.01)
            e.align(r, correct_scale=True)
            ape = metrics.APE(metrics.PoseRelation.translation_part)
            ape.process_data((r, e))
            return ape

        # stages of ours, to see where the time goes
        ref, est = tj.read_tum(ref_path), tj.read_tum(est_cov_path)
        assoc = tj.associate(ref, est)
        r, e = assoc.apply(ref, est)
        fit = tj.align(r, e)
        contenders = {
            "sim3fit: read, associate, align (isotropic), ATE": ours,
            "sim3fit: the same with covariances and the ML alignment": lambda: ours("ml"),
            "evo: read, associate, align, APE": theirs,
            "sim3fit: read the two files": lambda: (tj.read_tum(ref_path), tj.read_tum(est_path)),
            "sim3fit: associate": lambda: tj.associate(ref, est),
            "sim3fit: align (isotropic)": lambda: tj.align(r, e),
            "sim3fit: align (ML)": lambda: tj.align(r, e, method="ml"),
            "sim3fit: ATE": lambda: tj.ate(r, e.transformed(fit.transform)),
        }
        # the RPE of the same associated, aligned poses (sim3fit's pairs are evo's: tests/test_trajectory_rpe.py)
        ev0 = ours()
        r_evo = file_interface.read_tum_trajectory_file(str(ref_path))
        e_evo = file_interface.read_tum_trajectory_file(str(est_path))
        r_evo, e_evo = sync.associate_trajectories(r_evo, e_evo, max_diff=0.01)
        e_evo.align(r_evo, correct_scale=True)
        rpe_cases = {"10 frames": dict(delta=10, delta_unit="f", all_pairs=False),
                     "10 frames, all pairs": dict(delta=10, delta_unit="f", all_pairs=True),
                     "10 m of path": dict(delta=10.0, delta_unit="m", all_pairs=False)}
        units = {"f": metrics.Unit.frames, "m": metrics.Unit.meters}

        def evo_rpe(case):
            rp = metrics.RPE(metrics.PoseRelation.translation_part, delta=case["delta"],
                             delta_unit=units[case["delta_unit"]], all_pairs=case["all_pairs"])
            rp.process_data((r_evo, e_evo))
            return rp

        for name, case in rpe_cases.items():
            contenders[f"sim3fit: RPE, {name}"] = (lambda c=case: tj.rpe(ev0.ref, ev0.est_aligned, **c))
            contenders[f"evo: RPE, {name}"] = (lambda c=case: evo_rpe(c))
        stats = interleaved(contenders, rounds=args.rounds, min_seconds=0.0)
        rpe_agree = {}
        for name, case in rpe_cases.items():
            a, b = tj.rpe(ev0.ref, ev0.est_aligned, **case), evo_rpe(case)
            rpe_agree[name] = {"pairs": [int(a.pairs.shape[0]), int(b.error.size)],
                               "rmse": [a.translation_stats.rmse, float(b.get_statistic(metrics.StatisticsType.rmse))],
                               "speedup": stats[f"evo: RPE, {name}"][0] / stats[f"sim3fit: RPE, {name}"][0]}
        ev, ape = ours(), theirs()
        agree = {"pairs": [len(ev.association), int(ape.error.size)],
                 "rmse": [ev.ate.translation_stats.rmse, float(ape.get_statistic(metrics.StatisticsType.rmse))]}
        n_est = len(est)
    ref_time = stats["evo: read, associate, align, APE"][0]
    rows = [(name, fmt_time(med), f"{fmt_time(lo)}–{fmt_time(hi)}", f"{med / ref_time:.3f}")
            for name, (med, lo, hi, _) in stats.items()]
    result = {"machine": machine(), "poses": {"ref": args.poses, "est": n_est}, "pairs": agree["pairs"],
              "rmse": agree["rmse"], "rpe": rpe_agree, "seconds": {k: list(v) for k, v in stats.items()}}
    try:
        import evo

        result["machine"]["versions"]["evo"] = evo.__version__
    except Exception:
        pass
    (out / "trajectory.json").write_text(json.dumps(result, indent=2) + "\n")
    m = result["machine"]
    lines = [f"# A {args.poses:,}-pose trajectory end to end, sim3fit beside evo", "",
             f"{m['date_utc']}, {m['cpu']} ({m['logical_cpus']} logical CPUs), load {m['load_average']:.2f}, "
             f"commit {m['commit']}, evo {m['versions'].get('evo')}.", "",
             f"TUM files: {args.poses:,} reference poses, {n_est:,} estimated (jittered stamps, 5 % gaps, "
             "covariance columns); max_diff 0.01 s; sim3 alignment. Median of "
             f"{args.rounds} interleaved rounds (min–max).", "",
             "| what | median | range | / evo end to end |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    lines += ["", f"Both found {agree['pairs'][0]:,} / {agree['pairs'][1]:,} pairs and ATE rmse "
              f"{agree['rmse'][0]:.12g} / {agree['rmse'][1]:.12g} m (sim3fit's evaluate includes the ATE's error "
              "bars)."]
    lines += ["", "RPE (translation part) of the associated, aligned poses, sim3fit / evo:", "",
              "| delta | pairs | rmse [m] | evo / sim3fit time |", "|---|---|---|---|"]
    lines += [f"| {k} | {v['pairs'][0]:,} / {v['pairs'][1]:,} | {v['rmse'][0]:.12g} / {v['rmse'][1]:.12g} | "
              f"{v['speedup']:.1f}× |" for k, v in rpe_agree.items()]
    (out / "trajectory.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
