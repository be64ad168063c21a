"""Time the full Fig. 2 run (§6: 10 σ × 1000 trials, triangulation included), twice over: the
paper's three methods (Methods 1–3; target 8 s, issue 11) and the five curves of the default
run (the paper's three, Method 3 with covariances re-evaluated at its estimated true points, and
the oracle with the true points' covariances; target 13 s, issue 22).

    python benchmarks/fig2.py --out benchmarks/results      # writes fig2_timing.md / .json

Each run is repeated (default twice) after a warm-up and the median wall time is reported, with
the machine's load average, since these machines are shared.
"""

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from sim3fit.experiments import montecarlo

RUNS = (("paper's three methods", montecarlo.PAPER_METHODS, 8.0),
        ("five curves (default)", montecarlo.DEFAULT_METHODS, 13.0))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--trials", type=int, default=None, help="trials per σ (default: the scene's 1000)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    montecarlo.run_fig2(sigmas=(0.5,), trials=20, workers=1)  # warm-up (imports, page cache)
    records, md = [], "| run | methods | wall time | workers | load avg |\n|---|---|---|---|---|\n"
    for label, methods, target in RUNS:
        times, loads, result = [], [], None
        for k in range(args.repeats):
            loads.append(os.getloadavg()[0])
            t0 = time.perf_counter()
            result = montecarlo.run_fig2(trials=args.trials, methods=methods, progress=montecarlo.TqdmProgress())
            times.append(time.perf_counter() - t0)
            print(f"\n{label}, run {k + 1}: {times[-1]:.1f} s", flush=True)
            md += f"| {k + 1} | {label} | {times[-1]:.1f} s | {result.workers} ({result.backend}) | {loads[-1]:.2f} |\n"
        n_trials = len(result.sigmas) * result.trials
        records.append({
            "what": f"run_fig2: {len(result.sigmas)} sigmas x {result.trials} trials x {len(result.methods)} methods "
                    f"({', '.join(result.methods)})",
            "wall_seconds": times, "median_seconds": statistics.median(times),
            "trials_per_second": n_trials / statistics.median(times),
            "workers": result.workers, "backend": result.backend, "load_average_1min": loads,
            "target_seconds": target, "met": statistics.median(times) <= target,
            "max_ratio_to_kcr_method3_sigma_le_1": float(np.max(result.method_ratios("ml")[result.sigmas <= 1.0])),
        })
    machine = {"cpu_count": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
               "numpy": np.__version__}
    (out / "fig2_timing.json").write_text(json.dumps({"runs": records, "machine": machine}, indent=2) + "\n")
    for r, (label, _, target) in zip(records, RUNS):
        md += (f"\n{label}: median {r['median_seconds']:.1f} s for {r['what']} ({r['trials_per_second']:.0f} "
               f"trials/s); target ≤ {target:g} s: {'met' if r['met'] else 'missed'}.\n")
    (out / "fig2_timing.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
