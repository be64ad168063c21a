"""Batch throughput of two sim3fit source trees, in alternating fresh processes.

    python benchmarks/ab_batch.py OLD_SRC NEW_SRC [--rounds 3] [--out benchmarks/results]

OLD_SRC and NEW_SRC are `src` directories (e.g. of a `git worktree` of another commit). Each round
runs one fresh interpreter per tree, in turn, on the same 10⁴ problems of N = 10 (the suite's seed),
timing `fit_similarity_batch` on all numba threads and on one (median of 7 calls each) and a
Python loop of `fit_similarity` over 3000 of them. On a shared machine whose speed drifts over
minutes, only such alternation compares two versions fairly; run.py's single figure cannot.
Each tree keeps its own numba cache (NUMBA_CACHE_DIR under the output directory's parent temp).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

CHILD = r"""
import json, time, numpy as np, numba
import sim3fit
from sim3fit import problems
ps = [problems.random_problem(np.random.default_rng([2011, 10, b]), 10, noise=0.01, condition=100.0)
      for b in range(10000)]
src = np.stack([q.src for q in ps]); dst = np.stack([q.dst for q in ps])
vs = np.stack([q.src_cov for q in ps]); vd = np.stack([q.dst_cov for q in ps])
f = lambda: sim3fit.fit_similarity_batch(src, dst, vs, vd)
f()
threads = numba.get_num_threads()
out = {}
for th in (threads, 1):
    numba.set_num_threads(th)
    ts = []
    for _ in range(7):
        t = time.perf_counter(); f(); ts.append(time.perf_counter() - t)
    out["batch_%d" % th] = 10000 / float(np.median(ts))
numba.set_num_threads(threads)
t = time.perf_counter()
for b in range(3000):
    sim3fit.fit_similarity(src[b], dst[b], vs[b], vd[b])
out["loop"] = 3000 / (time.perf_counter() - t)
print("@@" + json.dumps(out))
"""


def run_child(src_dir, cache_dir):
    env = dict(os.environ, PYTHONPATH=str(src_dir), NUMBA_CACHE_DIR=str(cache_dir))
    done = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, env=env,
                          check=True, timeout=1800)
    return json.loads([ln for ln in done.stdout.splitlines() if ln.startswith("@@")][-1][2:])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None, help="write ab_batch.md and .json here")
    args = ap.parse_args()
    trees = {"old": args.old.resolve(), "new": args.new.resolve()}
    caches = {k: Path(tempfile.mkdtemp(prefix=f"sim3fit-ab-{k}-")) for k in trees}
    for k in trees:  # warm the caches (compiles once per tree)
        print(f"warming {k} ({trees[k]})", file=sys.stderr, flush=True)
        run_child(trees[k], caches[k])
    rows = {k: [] for k in trees}
    for r in range(args.rounds):
        for k in trees:
            rows[k].append(run_child(trees[k], caches[k]))
            print(f"round {r + 1} {k}: " + ", ".join(f"{m} {v:,.0f}/s" for m, v in rows[k][-1].items()),
                  file=sys.stderr, flush=True)
    keys = list(rows["old"][0])
    lines = ["| tree | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]
    for k in trees:
        cells = [f"{np.median([x[m] for x in rows[k]]):,.0f}/s ({min(x[m] for x in rows[k]):,.0f}–"
                 f"{max(x[m] for x in rows[k]):,.0f})" for m in keys]
        lines.append(f"| {k}: `{trees[k]}` | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    print(table)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "ab_batch.json").write_text(json.dumps({"trees": {k: str(v) for k, v in trees.items()},
                                                           "rounds": rows}, indent=1))
        load = os.getloadavg()[0]
        (args.out / "ab_batch.md").write_text(
            "# Batch throughput, two trees in alternating fresh processes\n\n"
            f"`python benchmarks/ab_batch.py OLD NEW --rounds {args.rounds}`; fits/s of N = 10 problems, "
            f"median (min–max) over the rounds; load average {load:.2f} at the end.\n\n" + table + "\n")


if __name__ == "__main__":
    main()
