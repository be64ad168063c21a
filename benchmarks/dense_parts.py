"""Where the time of a fit with (3N, 3N) covariances goes: the check of the given matrices (one
pass and one LAPACK factorisation each: dense_defect), the per-point start, and the core's LM
(dense.hpp: the factorisations of Σ and the sweeps of the split iteration it took), beside one
scipy Cholesky of the same size, for the four ways the two sides can be given.

    python benchmarks/dense_parts.py --out benchmarks/results [--sizes 1000 2000]

Writes DIR/dense_parts.md and DIR/dense_parts.json (with the machine's load average).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg as sla

import sim3fit
from sim3fit import _core
from sim3fit import _correlated as correlated
from sim3fit._validate import BLAS_LAPACK

sys.path.insert(0, str(Path(__file__).resolve().parent))
from correlated import timing_problem  # noqa: E402  (the network of benchmarks/correlated.py)


def parts(n):
    src, dst, Vs, Vd = timing_problem(n)
    M = Vd + np.eye(3 * n) * 1e-6
    t0 = time.perf_counter()
    sla.cho_factor(M, lower=True, check_finite=False)
    one_cholesky = time.perf_counter() - t0
    rows = []
    for label, a, b in (("dst (3N, 3N), src per point", Vs, Vd), ("both (3N, 3N)", 0.3 * Vd, Vd),
                        ("src (3N, 3N), dst exact", Vd, 0.0), ("src (3N, 3N), dst per point", Vd, Vs)):
        t0 = time.perf_counter()
        s_src, s_dst, side_s, side_d = correlated._sides(src, dst, a, b)
        t1 = time.perf_counter()
        R0, t_0, s0, _ = correlated._per_point_start(sim3fit.fit_similarity, s_src, s_dst, side_s, side_d,
                                                     "similarity", None, 100)
        t2 = time.perf_counter()
        fit = _core.fit_dense(s_src, s_dst, side_s.core, side_d.core, side_s.factor, side_d.factor, np.ascontiguousarray(R0), t_0, s0, 7, 100,
                              0.0, *BLAS_LAPACK)
        t3 = time.perf_counter()
        rows.append({"n": n, "sides": label, "check_s": t1 - t0, "start_s": t2 - t1, "core_s": t3 - t2,
                     "total_s": t3 - t0, "factorizations": fit.factorizations, "sweeps": fit.sweeps,
                     "iterations": fit.info.iterations, "converged": fit.info.status == _core.LmStatus.CONVERGED,
                     "one_cholesky_s": one_cholesky})
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 2000])
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()[0]
    rows = [r for n in args.sizes for r in parts(n)]
    md = ("| N | sides | check | start | core LM | total | factorisations | sweeps | LM iterations | one Cholesky |\n"
          "|---|---|---|---|---|---|---|---|---|---|\n")
    md += "".join(f"| {r['n']} | {r['sides']} | {r['check_s']:.2f} s | {r['start_s'] * 1e3:.0f} ms | "
                  f"{r['core_s']:.2f} s | {r['total_s']:.2f} s | {r['factorizations']} | {r['sweeps']} | "
                  f"{r['iterations']} | {r['one_cholesky_s']:.2f} s |\n" for r in rows)
    md += (f"\nLoad average {load:.2f} at the start, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
           f"{os.cpu_count()} CPUs.\n")
    (out / "dense_parts.md").write_text(md)
    (out / "dense_parts.json").write_text(json.dumps({"rows": rows, "load_average_1min": load}, indent=2) + "\n")
    print(md)


if __name__ == "__main__":
    main()
