"""Time the full default Fig. 2 run (§6: 10 σ × 1000 trials × Methods 1–3, triangulation included).

    python benchmarks/fig2.py --out benchmarks/results      # writes fig2_timing.md / .json

The target (issue 11) is 8 s on a 2-core machine. The run is repeated (default twice)
after a warm-up and the median wall time is reported, with the machine's load average, since
these machines are shared.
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


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--trials", type=int, default=None, help="trials per σ (default: the scene's 1000)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    montecarlo.run_fig2(sigmas=(0.5,), trials=20, workers=1)  # warm-up (imports, page cache)
    times, loads = [], []
    result = None
    for k in range(args.repeats):
        loads.append(os.getloadavg()[0])
        t0 = time.perf_counter()
        result = montecarlo.run_fig2(trials=args.trials, progress=montecarlo.TqdmProgress())
        times.append(time.perf_counter() - t0)
        print(f"\nrun {k + 1}: {times[-1]:.1f} s", flush=True)
    n_trials = len(result.sigmas) * result.trials
    record = {
        "what": f"run_fig2 default: {len(result.sigmas)} sigmas x {result.trials} trials x {len(result.methods)} methods",
        "wall_seconds": times, "median_seconds": statistics.median(times),
        "trials_per_second": n_trials / statistics.median(times),
        "workers": result.workers, "backend": result.backend, "load_average_1min": loads,
        "target_seconds": 8.0, "met": statistics.median(times) <= 8.0,
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                    "python": platform.python_version(), "numpy": np.__version__},
        "max_ratio_to_kcr_method3_sigma_le_1": float(np.max(result.method_ratios("ml")[result.sigmas <= 1.0])),
    }
    (out / "fig2_timing.json").write_text(json.dumps(record, indent=2) + "\n")
    md = ("| run | wall time | workers | load avg |\n|---|---|---|---|\n"
          + "".join(f"| {i + 1} | {t:.1f} s | {result.workers} ({result.backend}) | {l:.2f} |\n"
                    for i, (t, l) in enumerate(zip(times, loads)))
          + f"\nMedian {record['median_seconds']:.1f} s for {record['what']} "
          f"({record['trials_per_second']:.0f} trials/s); target ≤ 8 s: "
          f"{'met' if record['met'] else 'missed'}.\n")
    (out / "fig2_timing.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
