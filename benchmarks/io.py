"""Point files end to end: `sim3fit fit A B` as a fresh process on two files of N points, beside
numpy.loadtxt reading the same two files in a fresh process, side by side in one run.

Cases: N = 10⁶ and 10⁴; files of x,y,z only, and files of id,x,y,z and the six covariance columns
with the destination's rows in another order (matched by id). Also, for reference: the same fit
from .npz files, pandas.read_csv of the two files (only if pandas is installed), `sim3fit fit` of
two 3-point files (the start-up: interpreter, numpy, scipy and sim3fit imported), and the time and
message of a file of 10⁶ points with a bad value in row 900 000.

Every contender runs once per round, in turn, for several rounds; the figures are medians over
rounds and the ratio is the median of the per-round ratios. Wall time and peak resident memory
are the operating system's for each child process (os.wait4).

Memory is counted as the peak resident memory of `sim3fit fit` minus that of the start-up run
(`sim3fit fit` of two 3-point files of the same columns), divided by the bytes of the arrays the
two files hold:
points (N, 3) and, with covariance columns, covariances (N, 3, 3) as float64, and the ids as
fixed-width unicode (4 bytes per character). The target is ≤ 3× those arrays; the time target is
≤ 4× numpy.loadtxt reading the two files (numbers only: usecols without the id column).

    python benchmarks/io.py --out benchmarks/results [--rounds 3] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import common  # noqa: E402

COV_COLUMNS = ("cxx", "cxy", "cxz", "cyy", "cyz", "czz")


def write_csv(path, points, cov=None, ids=None):
    """A point file as users have them: coordinates with 6 decimals (mm for metres),
    covariances with 6 significant digits."""
    columns = [points[:, k] for k in range(3)]
    fmt = ["%.6f"] * 3
    header = ["x", "y", "z"]
    if cov is not None:
        columns += [cov[:, i, j] for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))]
        fmt += ["%.6g"] * 6
        header += list(COV_COLUMNS)
    table = np.column_stack(columns)
    with open(path, "w") as f:
        f.write(",".join((["id"] if ids is not None else []) + header) + "\n")
        step = 1 << 16
        for lo in range(0, len(points), step):
            block = "\n".join(",".join(f % v for f, v in zip(fmt, row)) for row in table[lo:lo + step].tolist())
            if ids is not None:
                block = "\n".join(i + "," + line for i, line in zip(ids[lo:lo + step].tolist(), block.split("\n")))
            f.write(block + "\n")


def make_case(folder, n, with_cov, seed=0):
    """Two files of n points (dst = s·R·src + t + noise) in folder, their .npz twins, and the
    bytes of the arrays they hold."""
    rng = np.random.default_rng(seed)
    T = common.sim3fit.Similarity.from_rotvec([0.1, -0.2, 0.3], [100.0, -50.0, 20.0], 1.3)
    src = rng.normal(size=(n, 3)) * 100
    dst = T.apply(src) + rng.normal(size=(n, 3)) * 0.01
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    arrays = 2 * src.nbytes
    if with_cov:
        cov = np.zeros((n, 3, 3))
        cov[:, [0, 1, 2], [0, 1, 2]] = rng.uniform(1, 2, size=(n, 3)) * 1e-4
        cov[:, 0, 1] = cov[:, 1, 0] = rng.uniform(-0.3, 0.3, size=n) * 1e-4
        ids = np.char.add("P", np.arange(n).astype(str))
        ids = ids.astype(f"U{max(len(i) for i in ids[-1:].tolist() + ['P0'])}")  # as wide as the longest
        order = rng.permutation(n)
        write_csv(folder / "src.csv", src, cov, ids)
        write_csv(folder / "dst.csv", dst[order], cov[order], ids[order])
        np.savez(folder / "src.npz", points=src, cov=cov, ids=ids)
        np.savez(folder / "dst.npz", points=dst[order], cov=cov[order], ids=ids[order])
        arrays += 2 * cov.nbytes + 2 * ids.nbytes
    else:
        write_csv(folder / "src.csv", src)
        write_csv(folder / "dst.csv", dst)
        np.savez(folder / "src.npz", points=src)
        np.savez(folder / "dst.npz", points=dst)
    for name in ("src.csv", "dst.csv", "src.npz", "dst.npz"):
        paths[name] = str(folder / name)
    return paths, arrays


def sim3fit_command():
    script = Path(sys.executable).with_name("sim3fit")
    return [str(script)] if script.exists() else [sys.executable, "-m", "sim3fit.cli"]


# Runs the command in a grandchild and reports its wall time and rusage: a child forked from this
# benchmark process would count the benchmark's own pages in its peak resident memory (Linux
# keeps the high-water mark across exec), a child of this small launcher counts only its own.
LAUNCHER = """
import json, os, subprocess, sys, time
t = time.perf_counter()
p = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
err = p.stderr.read()
_, status, usage = os.wait4(p.pid, 0)
print(json.dumps({"wall": time.perf_counter() - t, "maxrss_kb": usage.ru_maxrss,
                  "code": os.waitstatus_to_exitcode(status), "stderr": err.decode(errors="replace")}))
"""


def run_process(argv, timeout=900):
    """(wall seconds, peak resident bytes, exit code, stderr) of one fresh process."""
    done = subprocess.run([sys.executable, "-c", LAUNCHER, *argv], capture_output=True, text=True,
                          timeout=timeout, check=True)
    r = json.loads(done.stdout)
    return r["wall"], r["maxrss_kb"] * 1024, r["code"], r["stderr"]


def loadtxt_code(paths, with_cov):
    usecols = "range(1, 10)" if with_cov else "None"
    return (f"import numpy as np\nfor p in {[paths['src.csv'], paths['dst.csv']]!r}:\n"
            f"    np.loadtxt(p, delimiter=',', skiprows=1, usecols={usecols})\n")


def pandas_code(paths):
    # the exact floats of float() (the reader's contract): pandas 3 rounds correctly by default,
    # pandas 2 with float_precision='round_trip' only
    return ("import pandas as pd\n"
            "kw = {} if int(pd.__version__.split('.')[0]) >= 3 else {'float_precision': 'round_trip'}\n"
            f"for p in {[paths['src.csv'], paths['dst.csv']]!r}:\n"
            "    pd.read_csv(p, na_filter=False, usecols=lambda c: c != 'id', **kw).to_numpy()\n")


def has_pandas():
    return subprocess.run([sys.executable, "-c", "import pandas"], capture_output=True).returncode == 0


def measure(contenders, rounds):
    """{name: {wall: [..], rss: [..]}}, each contender once per round, in turn (one warm-up round)."""
    out = {name: {"wall": [], "rss": []} for name in contenders}
    for r in range(rounds + 1):
        for name, argv in contenders.items():
            wall, rss, code, err = run_process(argv)
            if code != 0:
                raise RuntimeError(f"{name}: exit {code}: {err.strip()}")
            if r:  # round 0 warms the page cache
                out[name]["wall"].append(wall)
                out[name]["rss"].append(rss)
    return out


def summary(values):
    return {"median": statistics.median(values), "min": min(values), "max": max(values), "runs": values}


def run_case(n, with_cov, rounds, tmp):
    folder = tmp / f"{n}_{'cov_ids' if with_cov else 'xyz'}"
    paths, arrays = make_case(folder, n, with_cov)
    tiny, _ = make_case(folder / "tiny", 3, with_cov)
    fit = sim3fit_command() + ["fit"]
    contenders = {
        "sim3fit fit (CSV)": fit + [paths["src.csv"], paths["dst.csv"]],
        "start-up: sim3fit fit of 3 points": fit + [tiny["src.csv"], tiny["dst.csv"]],
        "numpy.loadtxt (the two files)": [sys.executable, "-c", loadtxt_code(paths, with_cov)],
        "sim3fit fit (.npz)": fit + [paths["src.npz"], paths["dst.npz"]],
    }
    if has_pandas():
        contenders["pandas.read_csv (the two files)"] = [sys.executable, "-c", pandas_code(paths)]
    raw = measure(contenders, rounds)
    ratios = [a / b for a, b in zip(raw["sim3fit fit (CSV)"]["wall"], raw["numpy.loadtxt (the two files)"]["wall"])]
    rss = statistics.median(raw["sim3fit fit (CSV)"]["rss"])
    startup = statistics.median(raw["start-up: sim3fit fit of 3 points"]["rss"])
    case = {"n": n, "columns": "id, x, y, z, cxx..czz (dst in another order)" if with_cov else "x, y, z",
            "file_bytes": os.path.getsize(paths["src.csv"]) + os.path.getsize(paths["dst.csv"]),
            "array_bytes": arrays,
            "contenders": {name: {"wall": summary(v["wall"]), "peak_rss": summary(v["rss"])} for name, v in raw.items()},
            "ratio_to_loadtxt": summary(ratios),
            "memory_above_startup": rss - startup,
            "memory_to_arrays": (rss - startup) / arrays}
    shutil.rmtree(folder)
    return case


def exact_reader(tmp, n):
    """Wall time of one file of n points with ids and covariances through the exact row-by-row
    reader alone (what a file with quotes spanning lines gets), beside the fast reader."""
    folder = tmp / "exact"
    paths, _ = make_case(folder, n, True)
    code = "import sys, sim3fit.io._csv as s; s._read_csv(sys.argv[1], None, None, fast={})"
    out = {}
    for name, fast in (("fast reader", True), ("exact reader", False)):
        wall, rss, rc, err = run_process([sys.executable, "-c", code.format(fast), paths["src.csv"]])
        out[name] = {"wall": wall, "peak_rss": rss}
    shutil.rmtree(folder)
    return {"n": n, **out}


def deep_error(tmp, n=1_000_000, row=900_000):
    """Time and message of `sim3fit fit` with a bad value in row `row` of an n-point file."""
    folder = tmp / "deep_error"
    paths, _ = make_case(folder, n, False)
    lines = Path(paths["src.csv"]).read_text().split("\n")
    fields = lines[row + 1].split(",")
    fields[1] = fields[1] + "x"
    lines[row + 1] = ",".join(fields)
    Path(paths["src.csv"]).write_text("\n".join(lines))
    wall, rss, code, err = run_process(sim3fit_command() + ["fit", paths["src.csv"], paths["dst.csv"]])
    shutil.rmtree(folder)
    return {"n": n, "row": row, "wall": wall, "peak_rss": rss, "exit": code,
            "stderr": err.strip().replace(str(folder) + "/", "")}


def mb(b):
    return f"{b / 1e6:.0f} MB"


def report(res):
    lines = ["# Point files end to end: `sim3fit fit` against numpy.loadtxt", "",
             f"Machine: {res['machine']['cpu']}, {res['machine']['logical_cpus']} logical CPUs; load average "
             f"{res['machine']['load_average']:.2f} at the start, {res['load_average_end']:.2f} at the end; "
             f"commit {res['machine']['commit']}; numpy {res['machine']['versions']['numpy']}; "
             f"{res['machine']['date_utc']}. Medians of {res['rounds']} rounds (min–max). Memory above "
             "start-up: the peak of `sim3fit fit` less that of `sim3fit fit` of two 3-point files of the "
             "same columns (interpreter, numpy, scipy, sim3fit; with covariances also scipy.stats, for "
             "the p-value).", ""]
    for case in res["cases"]:
        lines += [f"## N = {case['n']:,}: {case['columns']} ({mb(case['file_bytes'])} of CSV, "
                  f"{mb(case['array_bytes'])} of arrays)", "",
                  "| process | wall time | peak memory |", "|---|---|---|"]
        for name, c in case["contenders"].items():
            w, m = c["wall"], c["peak_rss"]
            lines.append(f"| {name} | {w['median']:.2f} s ({w['min']:.2f}–{w['max']:.2f}) | {mb(m['median'])} |")
        r = case["ratio_to_loadtxt"]
        lines += ["", f"`sim3fit fit` / numpy.loadtxt: **{r['median']:.2f}×** ({r['min']:.2f}–{r['max']:.2f}); "
                  f"memory above start-up {mb(case['memory_above_startup'])} = "
                  f"**{case['memory_to_arrays']:.2f}×** the arrays.", ""]
    d = res["deep_error"]
    lines += [f"## A bad value in row {d['row']:,} of {d['n']:,}", "",
              f"`sim3fit fit`: exit {d['exit']} after {d['wall']:.2f} s, {mb(d['peak_rss'])}: `{d['stderr']}`", "",
              ]
    e = res["exact_reader"]
    lines += [f"## The exact row-by-row reader alone ({e['n']:,} points with ids and covariances, one file)", "",
              f"{e['exact reader']['wall']:.2f} s, against {e['fast reader']['wall']:.2f} s for the fast reader "
              f"({e['exact reader']['wall'] / e['fast reader']['wall']:.1f}×): what a file with quotes that span "
              "lines gets.", "",
              "## Targets", "", "| target | figure | met |", "|---|---|---|"]
    for t in res["targets"]:
        lines.append(f"| {t['target']} | {t['figure']} | {'yes' if t['met'] else 'no'} |")
    return "\n".join(lines) + "\n"


def targets(res):
    out = []
    for case in res["cases"]:
        if case["n"] < 1_000_000:
            continue
        r = case["ratio_to_loadtxt"]["median"]
        out.append({"target": f"N = 10⁶, {case['columns']}: ≤ 4× numpy.loadtxt", "figure": f"{r:.2f}×", "met": r <= 4})
        m = case["memory_to_arrays"]
        out.append({"target": f"N = 10⁶, {case['columns']}: peak memory ≤ 3× the arrays",
                    "figure": f"{m:.2f}× ({mb(case['memory_above_startup'])} above start-up)", "met": m <= 3})
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder for io.md and io.json")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="N = 10⁴ only, and no deep-error run")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"machine": common.machine(), "rounds": args.rounds}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        sizes = [10_000] if args.quick else [1_000_000, 10_000]
        res["cases"] = [run_case(n, with_cov, args.rounds, tmp) for n in sizes for with_cov in (False, True)]
        res["deep_error"] = deep_error(tmp, n=10_000, row=9_000) if args.quick else deep_error(tmp)
        res["exact_reader"] = exact_reader(tmp, 10_000 if args.quick else 1_000_000)
    res["load_average_end"] = os.getloadavg()[0]
    res["targets"] = targets(res)
    (out / "io.json").write_text(json.dumps(res, indent=2) + "\n")
    (out / "io.md").write_text(report(res))
    print(report(res))


if __name__ == "__main__":
    main()
