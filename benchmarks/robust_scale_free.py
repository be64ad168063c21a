"""The robust fit without a threshold (issue 25): ε unknown with the default options, beside κ = 0.1
and ε known, on the same problems.

    python benchmarks/robust_scale_free.py --out benchmarks/results [--trials T]

Problems (T per case, default 20): random anisotropic problems (N = 200, covariances of condition
100 in both sets, ε = 0.01) and the §6 stereo scene (N = 121, σ = 1 px), with blunders of 10–100σ
of their own direction along or across each ellipsoid (benchmarks/robust.py's generators) on 0,
20, 50, 80 and 90 % of the points; and the stereo-like scene of the issue
(sim3fit.problems.ray_problem: 200 points, ray covariances 10:1, 80 % blunders of 0.2–1 m across).
Per contender and case: success (rotation error < 5× the RMS error of the ML fit on the true
inliers), inlier precision and recall (means), the RMS rotation error of the successes over the
oracle's, the share returned as converged, the count of wrong models returned as converged (the
issue's "never silently wrong"), and the median time per problem. Writes DIR/robust_scale_free.md,
.json and .png.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import sim3fit  # noqa: E402
from sim3fit.problems import ray_problem  # noqa: E402

import common  # noqa: E402
from robust import oracle, random_case, rotation_error, stereo_case  # noqa: E402

RATIOS = (0.0, 0.2, 0.5, 0.8, 0.9)
CONTENDERS = {"ε unknown (default)": {}, "ε unknown, κ = 0.1": {"min_inlier_ratio": 0.1}, "ε known": None}


def ray_case(seed):
    p, out = ray_problem(seed)
    return dict(src=p.src, dst=p.dst, Vs=p.src_cov, Vd=p.dst_cov, out=out, R=p.truth.R, truth=p.truth, eps=1.0)


def cases():
    """(name, make(seed)) of every case."""
    for kind, make in (("random N=200", lambda s, r, pl: random_case(s, 200, r, pl)),
                       ("stereo N=121", lambda s, r, pl: stereo_case(s, r, pl))):
        for ratio in RATIOS:
            for placement in ("along", "across"):
                yield (f"{kind}, {ratio:.0%} {placement}",
                       lambda s, make=make, ratio=ratio, placement=placement: make(s, ratio, placement))
    yield ("issue 25 scene, 80 % of 0.2–1 m across", ray_case)


def run_case(make, trials):
    problems = [make(seed) for seed in range(trials)]
    oracle_err = np.array([rotation_error(oracle(c)[0], c["R"]) for c in problems])
    rms_oracle = float(np.sqrt(np.mean(oracle_err**2)))
    row = {"rms_oracle": rms_oracle}
    for name, options in CONTENDERS.items():
        err, precision, recall, converged, seconds = [], [], [], [], []
        for seed, c in enumerate(problems):
            kw = {"noise_level": c["eps"]} if options is None else options
            t0 = time.perf_counter()
            r = sim3fit.fit_similarity_robust(c["src"], c["dst"], c["Vs"], c["Vd"], seed=seed, **kw)
            seconds.append(time.perf_counter() - t0)
            good = ~c["out"]
            err.append(rotation_error(r.R, c["R"]))
            precision.append((r.inliers & good).sum() / max(r.n_inliers, 1))
            recall.append((r.inliers & good).sum() / good.sum())
            converged.append(r.converged)
        err, converged = np.array(err), np.array(converged)
        ok = err < 5 * rms_oracle
        row[name] = {"success": float(ok.mean()), "precision": float(np.mean(precision)),
                     "recall": float(np.mean(recall)),
                     "rms_ratio": float(np.sqrt(np.mean(err[ok] ** 2)) / rms_oracle) if ok.any() else None,
                     "converged": float(converged.mean()), "wrong_converged": int((converged & ~ok).sum()),
                     "seconds": float(np.median(seconds))}
    return row


def markdown(res):
    m = res["machine"]
    lines = [f"# The robust fit without a threshold (benchmarks/robust_scale_free.py, {res['trials']} problems per case)",
             "", f"{m['date_utc']}, {res['seconds']:.0f} s in all. Machine: {m['cpu']}, {m['logical_cpus']} logical CPUs; "
             f"load average {m['load_average']:.2f} at the start, {res['load_end']:.2f} at the end. Commit {m['commit']}.",
             "", "Success: rotation error < 5× the RMS error of the ML fit on the true inliers. Wrong and converged: "
             "not a success and returned with converged=True.", ""]
    for name in CONTENDERS:
        lines += [f"## {name}", "",
                  "| case | success | precision | recall | RMS / oracle | converged | wrong and converged | ms |",
                  "|---|---|---|---|---|---|---|---|"]
        for case, row in res["cases"].items():
            r = row[name]
            ratio = "–" if r["rms_ratio"] is None else f"{r['rms_ratio']:.3f}"
            lines.append(f"| {case} | {r['success']:.3f} | {r['precision']:.4f} | {r['recall']:.4f} | {ratio} | "
                         f"{r['converged']:.2f} | {r['wrong_converged']} | {1e3 * r['seconds']:.2f} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def plot(res, out):
    plt = common.pyplot()
    if plt is None:
        return None
    names = list(res["cases"])
    y = np.arange(len(names))
    fig, axes = plt.subplots(1, 2, figsize=(13, 0.32 * len(names) + 1.5), sharey=True)
    for k, name in enumerate(CONTENDERS):
        rows = [res["cases"][c][name] for c in names]
        axes[0].barh(y + 0.27 * (k - 1), [r["success"] for r in rows], height=0.27, label=name)
        axes[1].barh(y + 0.27 * (k - 1), [r["wrong_converged"] / res["trials"] for r in rows], height=0.27, label=name)
    axes[0].set_yticks(y, names, fontsize=7)
    axes[0].set_xlabel("success")
    axes[1].set_xlabel("wrong and returned as converged (share)")
    axes[0].legend(fontsize=7)
    axes[0].invert_yaxis()
    fig.tight_layout()
    path = out / "robust_scale_free.png"
    fig.savefig(path, dpi=110)
    return path


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(HERE / "results"))
    ap.add_argument("--trials", type=int, default=20, help="problems per case (default 20)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res = {"machine": common.machine(), "trials": args.trials, "cases": {}}
    for name, make in tqdm(list(cases()), desc="cases", unit="case"):
        res["cases"][name] = run_case(make, args.trials)
    res["seconds"] = time.perf_counter() - t0
    common.write_report(res, out, "robust_scale_free", markdown, plot)


if __name__ == "__main__":
    main()
