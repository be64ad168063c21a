"""All benchmarks of sim3fit in one run (`make bench`): single fits against N with the peers,
batch throughput, memory, fresh-process start-up, the build, and the issue's targets — written to
results/results.md, results.json and results/benchmarks.png. The Fig. 2 timing is fig2.py.

    python benchmarks/run.py --out benchmarks/results [--quick] [--skip-build]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import batch  # noqa: E402
import common  # noqa: E402
import single  # noqa: E402
import startup  # noqa: E402


def build_time():
    """Wall time of building the wheel from a clean build directory (pip, isolated build env)."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", tmp,
                        "--config-settings=build-dir=" + str(Path(tmp) / "build"), str(common.ROOT)],
                       check=True, capture_output=True, timeout=1200)
        return time.perf_counter() - t0


def memory_in_fresh_process():
    code = f"import sys, json; sys.path.insert(0, {str(HERE)!r}); import batch; print(json.dumps(batch.peak_memory()))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=600)
    return json.loads(done.stdout.strip().splitlines()[-1])


def targets(res):
    """The targets of issue 11, each with its figure and whether it is met."""
    rows = []
    by_n = {r["n"]: r for r in res["single"]}

    def add(what, figure, met):
        rows.append({"target": what, "figure": figure, "met": bool(met)})

    st = res["startup"]["import + first ml fit"]["median"]
    add("fresh process: import + first ML fit ≤ 0.5 s", f"{st:.3f} s (median of {len(res['startup']['import + first ml fit']['runs'])})", st <= 0.5)
    if res.get("build_seconds") is not None:
        add("building the package ≤ 2 min on 2 cores", f"{res['build_seconds']:.0f} s", res["build_seconds"] <= 120)
    r10 = by_n.get(10)
    if r10:
        t = r10["times"]["ml (per-point cov)"]["median"]
        u = r10["ratio_to_umeyama"]["ml (per-point cov)"][0]
        add("N = 10: ml ≤ 8 µs end to end", common.fmt_time(t), t <= 8e-6)
        add("N = 10: ml ≤ 0.25× numpy Umeyama", f"{u:.2f}×", u <= 0.25)
        if "ratio_to_pycolmap" in r10:
            c = r10["ratio_to_pycolmap"]["ml (per-point cov)"][0]
            ci = r10["ratio_to_pycolmap"]["isotropic (Method 1)"][0]
            add("N = 10: ml ≤ 3× pycolmap estimate_sim3d", f"{c:.2f}×", c <= 3)
            add("N = 10: isotropic ≤ 1× pycolmap", f"{ci:.2f}×", ci <= 1)
    r3 = by_n.get(1000)
    if r3 and "ratio_to_pycolmap" in r3:
        c = r3["ratio_to_pycolmap"]["ml (per-point cov)"][0]
        ci = r3["ratio_to_pycolmap"]["isotropic (Method 1)"][0]
        add("N = 10³: ml ≤ 2× pycolmap", f"{c:.2f}×", c <= 2)
        add("N = 10³: isotropic ≤ 1× pycolmap", f"{ci:.2f}×", ci <= 1)
    r6 = by_n.get(1_000_000)
    if r6:
        u2 = r6["ratio_to_umeyama"]["ml (per-point cov)"][0]
        u1 = r6["ratio_to_umeyama"]["ml (per-point cov, 1 thread)"][0]
        add(f"N = 10⁶ per-point: ml ≤ 1.0× numpy Umeyama on {res['batch']['threads']} threads", f"{u2:.2f}×", u2 <= 1.0)
        add("N = 10⁶ per-point: ml ≤ 2× numpy Umeyama on one thread", f"{u1:.2f}×", u1 <= 2.0)
    b = res["batch"]
    key = f"batch, {b['threads']} threads"
    add(f"batch N = 10: ≥ 300 000 ML fits/s on {b['threads']} threads", f"{b[key]['fits_per_second']:,.0f}/s (1 thread {b['batch, 1 thread']['fits_per_second']:,.0f}/s)",
        b[key]["fits_per_second"] >= 300_000)
    m = res["memory"]
    add("peak memory of an N = 10⁶ fit ≤ 2× its inputs", f"+{m['added_peak_mb']:.0f} MB over {m['inputs_mb']:.0f} MB", m["added_peak_mb"] <= 2 * m["inputs_mb"])
    return rows


def plot(res, out):
    plt = common.pyplot()
    if plt is None:
        return None
    fig, ax = plt.subplots(figsize=(7, 4.5))
    names = []
    for r in res["single"]:
        names += [k for k in r["times"] if k not in names]
    for name in names:
        pts = [(r["n"], r["times"][name]["median"]) for r in res["single"] if name in r["times"]]
        ax.loglog(*zip(*pts), marker="o", label=name)
    ax.set_xlabel("N (points)")
    ax.set_ylabel("time per fit [s]")
    ax.set_title(f"sim3fit single fits ({res['machine']['cpu']}, {res['machine']['logical_cpus']} CPUs)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = out / "benchmarks.png"
    fig.savefig(path, dpi=120)
    return path


def markdown(res):
    m = res["machine"]
    L = ["# sim3fit benchmarks", "",
         f"{m['date_utc']}, `python benchmarks/run.py`, {res['seconds']:.0f} s in all. Machine: {m['cpu']}, "
         f"{m['logical_cpus']} logical CPUs, {m['platform']}; load average {m['load_average']:.2f} at the start, "
         f"{res['load_end']:.2f} at the end (a shared machine). Commit {m['commit']}; "
         + ", ".join(f"{k} {v}" for k, v in m["versions"].items() if v) + ". BLAS: "
         + ("; ".join(f"{b['internal_api']} {b['version']} ({b['architecture']} kernel, {b['num_threads']} threads)"
                      for b in m["blas"]) if m.get("blas") else "unknown (threadpoolctl not installed)")
         + "; OPENBLAS_CORETYPE and OPENBLAS_L2_SIZE "
         + ("unset" if not any((m.get("openblas_env") or {}).values()) else f"set: {m['openblas_env']}") + ".", "",
         "## Targets (issue 11)", "", "| target | figure | |", "|---|---|---|"]
    for t in res["targets"]:
        L.append(f"| {t['target']} | {t['figure']} | {'met' if t['met'] else '**missed**'} |")
    L += ["", "## Time per fit", "", "Median over interleaved rounds (min–max below). Problems: noise 0.01, "
          "per-point anisotropic covariances of condition 100 in both sets (one (3, 3) per set for 'shared').", "",
          single.table(res["single"]), "", "## Batch (N = 10)", ""]
    b = res["batch"]
    for k, v in b.items():
        if isinstance(v, dict):
            L.append(f"* {k}: {v['fits_per_second']:,.0f} fits/s ({v['min']:,.0f}–{v['max']:,.0f})")
    L += ["", "## Fresh processes", ""]
    for k, v in res["startup"].items():
        L.append(f"* {k}: {v['median']:.3f} s (min {v['min']:.3f}, max {v['max']:.3f})")
    if res.get("build_seconds") is not None:
        L.append(f"* building the wheel from scratch (pip, isolated build env): {res['build_seconds']:.0f} s")
    mem = res["memory"]
    L += ["", f"Memory: an N = 10⁶ per-point fit ({mem['seconds'] * 1e3:.0f} ms) added {mem['added_peak_mb']:.0f} MB "
          f"of peak resident memory over its {mem['inputs_mb']:.0f} MB of inputs.", ""]
    return "\n".join(L)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(HERE / "results"))
    ap.add_argument("--quick", action="store_true", help="N up to 10⁴, fewer rounds (a smoke run)")
    ap.add_argument("--skip-build", action="store_true", help="do not time a wheel build")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res = {"machine": common.machine()}
    res["single"] = single.run(sizes=single.SIZES[:4] if args.quick else single.SIZES, rounds=3 if args.quick else 7)
    res["batch"] = batch.run(B=2_000 if args.quick else 20_000, rounds=3 if args.quick else 5)
    res["memory"] = memory_in_fresh_process()
    res["startup"] = startup.run(runs=3 if args.quick else 7)
    res["build_seconds"] = None if args.skip_build else build_time()
    res["targets"] = targets(res)
    res["seconds"] = time.perf_counter() - t0
    common.write_report(res, out, "results", markdown, plot)


if __name__ == "__main__":
    main()
