"""fit_similarity with a full (3N, 3N) covariance: time per fit against N = 10 … 2000, and the
calibration of its uncertainties by seeded Monte Carlo with correlated noise.

    python benchmarks/correlated.py --out benchmarks/results [--quick]

Timing (interleaved rounds, common.interleaved): the correlated fit (dst_cov one (3N, 3N) matrix,
src_cov per point), the per-point core fit of the same data with the diagonal blocks, and one
LAPACK Cholesky factorisation of a 3N × 3N matrix (scipy.linalg.cho_factor), the cost that every
evaluation of J pays. Calibration: 4000 trials of a fixed correlated network (6 points,
per-point blocks plus a common-mode part twice as strong), absolute covariances: coverage of the
95% regions from covariance_apriori (χ²₇) and from covariance (7·F(7, dof)), KS of the χ² p-values,
variance ratios; and the same for the per-point fit that ignores the correlations.
Writes DIR/correlated.md, DIR/correlated.json and DIR/correlated.png.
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
from scipy import stats
from scipy.spatial.transform import Rotation
from tqdm import tqdm

import sim3fit
from common import fmt_time, interleaved, machine, pyplot

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from test_correlated import TRUTH, blocks, correlated_covariance  # noqa: E402  (the tests' network)

SIZES = (10, 30, 100, 300, 1000, 2000)


def timing_problem(n, seed=0):
    """A network of n points, per-point src covariances, a correlated (3N, 3N) dst covariance."""
    rng = np.random.default_rng(seed)
    src = rng.standard_normal((n, 3))
    Vs = np.stack([np.eye(3)] * n) * 1e-4
    Vd = correlated_covariance(rng, n, 0.01 * TRUTH.s)
    dst = TRUTH.apply(src) + (np.linalg.cholesky(Vd) @ rng.standard_normal(3 * n)).reshape(n, 3)
    src = src + 0.01 * rng.standard_normal((n, 3))
    return src, dst, Vs, Vd


def timing(sizes):
    rows = []
    for n in tqdm(sizes, desc="correlated fits", unit="N"):
        src, dst, Vs, Vd = timing_problem(n)
        Vd_blocks = blocks(Vd)
        M = Vd + np.eye(3 * n) * 1e-6
        fns = {"correlated (3N, 3N)": lambda: sim3fit.fit_similarity(src, dst, Vs, Vd),
               "per-point (diagonal blocks)": lambda: sim3fit.fit_similarity(src, dst, Vs, Vd_blocks),
               "one Cholesky of 3N × 3N": lambda: sla.cho_factor(M, lower=True, check_finite=False)}
        big = n >= 1000
        st = interleaved(fns, rounds=3 if big else 5, min_seconds=0.0 if big else 0.05)
        fit = sim3fit.fit_similarity(src, dst, Vs, Vd)
        rows.append({"n": n, "iterations": fit.iterations, "converged": bool(fit.converged),
                     "times": {k: {"median": v[0], "min": v[1], "max": v[2]} for k, v in st.items()}})
    return rows


def calibration(n_trials, n_points=6, seed=40, strength=2.0):
    rng = np.random.default_rng(seed)
    src_true = rng.standard_normal((n_points, 3))
    Vs = correlated_covariance(rng, n_points, 0.01, strength=strength)
    Vd = correlated_covariance(rng, n_points, 0.01 * TRUTH.s, strength=strength)
    Ls, Ld = np.linalg.cholesky(Vs), np.linalg.cholesky(Vd)
    dst_true = TRUTH.apply(src_true)
    res = {key: {"err": [], "cov": [], "post": [], "p": []} for key in ("correlated", "per-point")}
    for _ in tqdm(range(n_trials), desc="calibration", unit="trial"):
        src = src_true + (Ls @ rng.standard_normal(3 * n_points)).reshape(n_points, 3)
        dst = dst_true + (Ld @ rng.standard_normal(3 * n_points)).reshape(n_points, 3)
        for key, (a, b) in (("correlated", (Vs, Vd)), ("per-point", (blocks(Vs), blocks(Vd)))):
            f = sim3fit.fit_similarity(src, dst, a, b)
            omega = Rotation.from_matrix(f.R @ TRUTH.R.T).as_rotvec()
            r = res[key]
            r["err"].append(np.concatenate([omega, f.t - TRUTH.t, [f.s - TRUTH.s]]))
            r["cov"].append(f.covariance_apriori)
            r["post"].append(f.covariance)
            r["p"].append(f.p_value)
    dof = 3 * n_points - 7
    out = {"n_trials": n_trials, "n_points": n_points, "dof": dof, "strength": strength}
    for key, r in res.items():
        err, cov, post = np.array(r["err"]), np.array(r["cov"]), np.array(r["post"])
        d2 = np.einsum("bi,bij,bj->b", err, np.linalg.inv(cov), err)
        d2p = np.einsum("bi,bij,bj->b", err, np.linalg.inv(post), err)
        out[key] = {
            "coverage_apriori": float(np.mean(d2 <= stats.chi2.ppf(0.95, 7))),
            "coverage_aposteriori": float(np.mean(d2p <= 7 * stats.f.ppf(0.95, 7, dof))),
            "ks_p_of_p_values": float(stats.kstest(r["p"], "uniform").pvalue),
            "variance_over_claimed": (err.var(axis=0) / cov.mean(axis=0).diagonal()).tolist(),
            "variance": err.var(axis=0).tolist(),
        }
    out["per-point variance over correlated variance"] = (np.array(out["per-point"]["variance"]) /
                                                          np.array(out["correlated"]["variance"])).tolist()
    return out


def write(out_dir, rows, cal, info):
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "correlated.json").write_text(json.dumps({"machine": info, "timing": rows, "calibration": cal},
                                                       indent=2) + "\n")
    names = list(rows[0]["times"])
    lines = ["# Correlated (3N, 3N) covariances: time per fit and calibration", "",
             f"Machine: {info['cpu']}, {info['logical_cpus']} logical CPUs, load average {info['load_average']:.2f} "
             f"at the start, {info['load_average_end']:.2f} at the end; commit {info['commit']}; {info['date_utc']}; "
             f"BLAS threads {info['blas_threads']}.", "",
             "## Time per fit (median of interleaved rounds)", "",
             "| N | " + " | ".join(names) + " | LM iterations |", "|---|" + "---|" * (len(names) + 1)]
    for r in rows:
        lines.append(f"| {r['n']} | " + " | ".join(fmt_time(r["times"][k]["median"]) for k in names) +
                     f" | {r['iterations']} |")
    lines += ["", "Every evaluation of J factors the 3N × 3N matrix Σ once (O(N³)); a fit takes a few",
              "evaluations after the per-point start. Memory: a few 3N × 3N float64 arrays (72·N² bytes each).", "",
              f"## Calibration ({cal['n_trials']} trials, {cal['n_points']} points, dof {cal['dof']})", "",
              "| fit | 95% region (a priori) | 95% region (a posteriori) | KS p of the χ² p-values | "
              "spread / claimed variance (ω, t, s) |", "|---|---|---|---|---|"]
    for key in ("correlated", "per-point"):
        c = cal[key]
        lines.append(f"| {key} | {100 * c['coverage_apriori']:.2f}% | {100 * c['coverage_aposteriori']:.2f}% | "
                     f"{c['ks_p_of_p_values']:.3f} | " + ", ".join(f"{v:.2f}" for v in c["variance_over_claimed"]) +
                     " |")
    se = 100 * np.sqrt(0.95 * 0.05 / cal["n_trials"])
    lines += ["", f"Standard error of a coverage fraction: {se:.2f}%. Variance of the per-point fit over the "
              "correlated fit's: " + ", ".join(f"{v:.2f}" for v in cal["per-point variance over correlated variance"]),
              ""]
    (out_dir / "correlated.md").write_text("\n".join(lines))
    plt = pyplot()
    if plt is None:
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    ns = [r["n"] for r in rows]
    for k in names:
        ax.loglog(ns, [r["times"][k]["median"] for r in rows], "o-", label=k)
    ax.set_xlabel("N (points)")
    ax.set_ylabel("seconds per call")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    ax.set_title("fit_similarity with a (3N, 3N) covariance")
    fig.tight_layout()
    fig.savefig(out_dir / "correlated.png", dpi=120)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true", help="N <= 300 and 500 trials")
    args = ap.parse_args(argv)
    info = machine()
    info["blas_threads"] = {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    t0 = time.time()
    rows = timing(SIZES[:4] if args.quick else SIZES)
    cal = calibration(500 if args.quick else 4000)
    info["load_average_end"] = machine()["load_average"]
    info["seconds"] = time.time() - t0
    write(args.out, rows, cal, info)
    print((args.out / "correlated.md").read_text())


if __name__ == "__main__":
    main()
