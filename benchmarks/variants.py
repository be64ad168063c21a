"""The compiled core's variants side by side: base (any CPU of the architecture), x86-64-v3 (AVX2,
FMA) and, when a native build is given (--native-python), native (-march=native).

Each round runs one worker process per variant, in turn (SIM3FIT_CORE chooses the variant), and
each worker times the same calls; reported are the medians over rounds of each variant's time and
of its ratio to base. Cases: the ML fit (Method 3) at N = 10, 10³ and 10⁶ with per-point
covariances, Method 1 at N = 10⁶, and a batch of 20 000 ML fits of N = 10 on all threads.

    python benchmarks/variants.py --out benchmarks/results [--native-python .venv-native/bin/python]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

CASES = ["ml, N = 10", "ml, N = 1000", "ml, N = 10^6", "isotropic, N = 10^6", "batch ml, 20 000 × N = 10"]

WORKER = r"""
import json, sys, time
sys.path.insert(0, {here!r})
import numpy as np
import sim3fit
from common import problem

def per_call(fn, min_seconds):
    fn()
    k, t = 1, 0.0
    while True:
        t0 = time.perf_counter()
        for _ in range(k):
            fn()
        t = time.perf_counter() - t0
        if t >= min_seconds:
            return t / k
        k *= 2

out = {{"variant": sim3fit._core.VARIANT}}
for n, key in ((10, "ml, N = 10"), (1000, "ml, N = 1000"), (10**6, "ml, N = 10^6")):
    src, dst, Vs, Vd = problem(n)
    out[key] = per_call(lambda: sim3fit.fit_similarity(src, dst, Vs, Vd), 0.3)
    if n == 10**6:
        out["isotropic, N = 10^6"] = per_call(lambda: sim3fit.fit_similarity(src, dst, Vs, Vd,
                                                                             method="isotropic"), 0.3)
data = [problem(10, seed=100 + b) for b in range(20000)]
S, D, VS, VD = (np.stack([d[k] for d in data]) for k in range(4))
out["batch ml, 20 000 × N = 10"] = per_call(lambda: sim3fit.fit_similarity_batch(S, D, VS, VD), 0.3)
print(json.dumps(out))
"""


def worker(python, variant):
    env = dict(os.environ, SIM3FIT_CORE=variant)
    proc = subprocess.run([python, "-c", WORKER.format(here=str(HERE))], env=env, capture_output=True, text=True,
                          timeout=1800)
    if proc.returncode != 0:
        raise RuntimeError(f"{variant}: {proc.stderr.strip().splitlines()[-1] if proc.stderr else proc.returncode}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run(rounds=5, native_python=None):
    from sim3fit import _cpu

    contenders = {"base": sys.executable}
    if _cpu.supports_x86_64_v3():
        contenders["x86-64-v3"] = sys.executable
    if native_python:
        contenders["native"] = native_python
    times = {v: {c: [] for c in CASES} for v in contenders}
    for _ in range(rounds):
        for variant, python in contenders.items():
            got = worker(python, variant)
            assert got["variant"] == variant, got
            for c in CASES:
                times[variant][c].append(got[c])
    res = {"rounds": rounds, "variants": list(contenders), "cases": {}}
    for c in CASES:
        res["cases"][c] = {}
        for v in contenders:
            ratios = [a / b for a, b in zip(times[v][c], times["base"][c])]
            res["cases"][c][v] = {"median": statistics.median(times[v][c]), "min": min(times[v][c]),
                                  "max": max(times[v][c]), "ratio_to_base": statistics.median(ratios)}
    return res


def markdown(res):
    from common import fmt_time

    m = res["machine"]
    lines = [f"# The core's variants side by side ({m['date_utc']})", "",
             f"{m['cpu']}, {m['logical_cpus']} logical CPUs, load {m['load_average']:.2f} → {res['load_end']:.2f}; "
             f"commit {m['commit']}; {res['rounds']} rounds, each variant once per round in its own process.", "",
             "| case | " + " | ".join(res["variants"]) + " |", "|---|" + "---|" * len(res["variants"])]
    for c, row in res["cases"].items():
        cells = [f"{fmt_time(row[v]['median'])} ({row[v]['ratio_to_base']:.2f}× base)" for v in res["variants"]]
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    lines += ["", "Time per call (the batch: per call of 20 000 fits), median over rounds; the ratio is the median "
              "of the per-round ratios to base."]
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--native-python", default=None, help="the python of a SIM3FIT_NATIVE=ON build (make test-native)")
    args = ap.parse_args()
    sys.path.insert(0, str(HERE))
    from common import machine, write_report

    args.out.mkdir(parents=True, exist_ok=True)
    res = run(args.rounds, args.native_python)
    res["machine"] = machine()
    write_report(res, args.out, "variants", markdown)


if __name__ == "__main__":
    main()
