"""The robust fit on contaminated data, side by side with the peers in one run (issue 12).

    python benchmarks/robust.py --out benchmarks/results [--quick] [--trials T]

Problems: the stereo scene of §6 (sim3fit.experiments.simulation, 121 points, σ = 1 px, the
triangulated points' own covariances) and random anisotropic problems (N = 100 and 200, per-point
covariances of condition 100 in both sets, noise ε = 0.01); gross blunders on 0, 20, 50, 80 and 90 %
of the points (sim3fit.problems.add_blunders), of 10–100σ of their own direction, placed along the
largest or across (along the smallest) axis of each point's covariance ellipsoid.

Contenders, on the same problems:
  * sim3fit.fit_similarity_robust with ε known, with ε unknown by its default (the a-contrario
    scale phase, no threshold), and with ε unknown and κ given (κ = 0.3; 0.1 from 80 %);
  * the ML fit on the true inliers (the oracle, the reference of the accuracy ratios);
  * GNC-TLS (Yang, Antonante, Tzoumas & Carlone 2020) with the same per-point metric and ε known:
    weighted ML fits (covariances divided by the weights) under the graduated TLS weights, a
    prototype in Python around the core's ML fit, measured for accuracy (its time is not the
    core's);
  * pycolmap.estimate_sim3d_robust (LO-RANSAC around Umeyama, one Euclidean max_error) and
    open3d's registration_ransac_based_on_correspondence with TransformationEstimationPointToPoint
    (with_scaling=True), each with the threshold that gave it the smallest RMS rotation error in
    each case out of {2, 4, 8, 16}·σ_ref (σ_ref: the median per-axis RMS noise of a point): tuned in
    their favour.
Metrics: inlier precision and recall, RMS rotation error (rad), its ratio to the oracle's,
success (rotation error < 5× the oracle's RMS), for sim3fit the wrong models returned as converged,
time per problem. Then the time per problem at N = 200 and 1000 (interleaved rounds), and the w- and τ-tests' false-rejection rates on 20 000 clean
problems. Writes DIR/robust.md, DIR/robust.json and DIR/robust.png.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from scipy import stats
from scipy.spatial.transform import Rotation

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import sim3fit  # noqa: E402
from sim3fit import _core_testing  # noqa: E402  (the per-point sizes of GNC-TLS: a building block)
from sim3fit.problems import add_blunders, random_problem, random_problems  # noqa: E402
from sim3fit.robust import fit_similarity_robust_batch  # noqa: E402

import common  # noqa: E402

RATIOS = (0.0, 0.2, 0.5, 0.8, 0.9)
PLACEMENTS = ("along", "across")
GRID = (2.0, 4.0, 8.0, 16.0)
CHI2 = float(stats.chi2.ppf(0.999, 3))


# --- problems ---------------------------------------------------------------------------------
def random_case(seed, n, ratio, placement, eps=0.01):
    p = random_problem(seed, n=n, noise=eps, condition=100.0)
    dst, out = add_blunders(seed + 7, p.dst, p.src_cov, p.dst_cov, p.truth, ratio, noise=eps, placement=placement)
    return dict(src=p.src, dst=dst, Vs=p.src_cov, Vd=p.dst_cov, out=out, R=p.truth.R, truth=p.truth, eps=eps)


def stereo_case(seed, ratio, placement, sigma=1.0):
    from sim3fit.experiments.simulation import default_scene, simulate_trial

    scene = default_scene()
    rng = np.random.default_rng(seed)
    src, dst, Vs, Vd = simulate_trial(scene, sigma, rng)
    truth = scene.similarity_true
    dst, out = add_blunders(rng, dst, Vs, Vd, truth, ratio, noise=sigma, placement=placement)
    return dict(src=src, dst=dst, Vs=Vs, Vd=Vd, out=out, R=truth.R, truth=truth, eps=sigma)


def sigma_ref(case):
    """The median per-axis RMS noise of a point, sqrt(tr(ε²·M_α)/3), M_α = s²RV0[r]Rᵀ + V0[r']."""
    t = case["truth"]
    M = t.s**2 * t.R @ case["Vs"] @ t.R.T + case["Vd"]
    return case["eps"] * float(np.median(np.sqrt(np.trace(M, axis1=1, axis2=2) / 3.0)))


def rotation_error(R, truth):
    return float(np.linalg.norm(Rotation.from_matrix(R @ truth.T).as_rotvec()))


# --- contenders -------------------------------------------------------------------------------
def oracle(case):
    keep = ~case["out"]
    f = sim3fit.fit_similarity(case["src"][keep], case["dst"][keep], case["Vs"][keep], case["Vd"][keep])
    return f.R, keep


def gnc_tls(case, max_rounds=300):
    """GNC-TLS with the per-point metric: weights of the truncated least squares cost
    Σ min(m_α/ε², c̄²) graduated by μ (Yang et al. 2020, eq. for TLS), each round a weighted ML fit."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sim3fit.GeometryWarning)  # wrong intermediate models may mirror
        return _gnc_tls(case, max_rounds)


def _gnc_tls(case, max_rounds):
    src, dst, Vs, Vd, eps = case["src"], case["dst"], case["Vs"], case["Vd"], case["eps"]
    c = CHI2
    fit = sim3fit.fit_similarity(src, dst, Vs, Vd)
    sizes = lambda f: _core_testing.robust_sizes(src, dst, Vs, Vd, np.ascontiguousarray(f.R), f.t, f.s) / eps**2
    m = sizes(fit)
    mu = c / max(2.0 * m.max() - c, 1e-12)
    w = np.ones(len(src))
    for _ in range(max_rounds):
        w_new = np.where(m >= (mu + 1) / mu * c, 0.0,
                         np.where(m <= mu / (mu + 1) * c, 1.0, np.sqrt(c * mu * (mu + 1) / np.maximum(m, 1e-300)) - mu))
        sel = w_new > 1e-9
        if sel.sum() < 4:
            break
        try:
            fit = sim3fit.fit_similarity(src[sel], dst[sel], Vs[sel] / w_new[sel, None, None],
                                         Vd[sel] / w_new[sel, None, None], init=fit.transform)
        except ValueError:
            break
        m = sizes(fit)
        done = np.all((w_new < 1e-9) | (w_new > 1 - 1e-9)) and np.array_equal(w_new > 0.5, w > 0.5)
        w = w_new
        if done:
            break
        mu *= 1.4
    keep = m <= c
    if keep.sum() >= 4:
        fit = sim3fit.fit_similarity(src[keep], dst[keep], Vs[keep], Vd[keep])
    return fit.R, keep


def pycolmap_fit(case, max_error):
    import pycolmap

    o = pycolmap.RANSACOptions()
    o.max_error = max_error
    o.random_seed = 0
    r = pycolmap.estimate_sim3d_robust(case["src"], case["dst"], o)
    if r is None:
        return np.eye(3), np.zeros(len(case["src"]), bool)
    return np.array(r["tgt_from_src"].rotation.matrix()), np.asarray(r["inlier_mask"], bool)


def open3d_fit(case, max_distance):
    import open3d as o3d

    reg = o3d.pipelines.registration
    a, b = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    a.points = o3d.utility.Vector3dVector(case["src"])
    b.points = o3d.utility.Vector3dVector(case["dst"])
    n = len(case["src"])
    corres = o3d.utility.Vector2iVector(np.stack([np.arange(n), np.arange(n)], 1).astype(np.int32))
    r = reg.registration_ransac_based_on_correspondence(
        a, b, corres, max_distance, reg.TransformationEstimationPointToPoint(with_scaling=True), 3, [],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    sR = np.asarray(r.transformation)[:3, :3]
    s = np.cbrt(max(np.linalg.det(sR), 1e-300))
    keep = np.zeros(n, bool)
    cs = np.asarray(r.correspondence_set)
    if cs.size:
        keep[cs[:, 0]] = True
    U, _, Vt = np.linalg.svd(sR / s)
    return U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt, keep


def have(module):
    try:
        __import__(module)
        return True
    except Exception:
        return False


# --- one case of the accuracy table ----------------------------------------------------------
def run_case(cases, ratio, peers, gnc):
    """Every contender on the problems `cases`: per contender its rotation errors, inlier masks,
    seconds per problem (and, for the tuned peers, the threshold chosen)."""
    B = len(cases)
    src = np.stack([c["src"] for c in cases])
    dst = np.stack([c["dst"] for c in cases])
    Vs, Vd = np.stack([c["Vs"] for c in cases]), np.stack([c["Vd"] for c in cases])
    eps = cases[0]["eps"]
    res = {}

    def record(name, Rs, masks, seconds, extra=None, converged=None):
        res[name] = dict(err=[rotation_error(R, c["R"]) for R, c in zip(Rs, cases)], masks=masks,
                         seconds=seconds / B, converged=converged, **(extra or {}))

    t0 = time.perf_counter()
    b = fit_similarity_robust_batch(src, dst, Vs, Vd, noise_level=eps, seed=1, threads=1)
    record("sim3fit robust (ε known)", b.R, np.asarray(b.inliers), time.perf_counter() - t0,
           converged=np.asarray(b.converged))
    t0 = time.perf_counter()
    b = fit_similarity_robust_batch(src, dst, Vs, Vd, seed=1, threads=1)
    record("sim3fit robust (ε unknown, default)", b.R, np.asarray(b.inliers), time.perf_counter() - t0,
           {"eps_median": float(np.median(b.noise_level) / eps)}, converged=np.asarray(b.converged))
    kappa = 0.1 if ratio > 0.6 else 0.3
    t0 = time.perf_counter()
    b = fit_similarity_robust_batch(src, dst, Vs, Vd, seed=1, threads=1, min_inlier_ratio=kappa)
    record("sim3fit robust (ε unknown, κ given)", b.R, np.asarray(b.inliers), time.perf_counter() - t0,
           {"eps_median": float(np.median(b.noise_level) / eps), "kappa": kappa}, converged=np.asarray(b.converged))
    t0 = time.perf_counter()
    out = [oracle(c) for c in cases]
    record("ML fit on the true inliers", [o[0] for o in out], np.stack([o[1] for o in out]), time.perf_counter() - t0)
    if gnc:
        t0 = time.perf_counter()
        out = [gnc_tls(c) for c in cases]
        record("GNC-TLS, per-point metric (Python prototype)", [o[0] for o in out], np.stack([o[1] for o in out]),
               time.perf_counter() - t0)
    for name, fn in peers.items():
        best = None
        for g in GRID:
            t0 = time.perf_counter()
            out = [fn(c, g * sigma_ref(c)) for c in cases]
            seconds = time.perf_counter() - t0
            err = np.array([rotation_error(o[0], c["R"]) for o, c in zip(out, cases)])
            rms = float(np.sqrt(np.mean(err**2)))
            if best is None or rms < best[0]:
                best = (rms, g, out, seconds)
        _, g, out, seconds = best
        record(name, [o[0] for o in out], np.stack([o[1] for o in out]), seconds, {"threshold": f"{g:g}·σ_ref"})
    truth_out = np.stack([c["out"] for c in cases])
    oracle_rms = float(np.sqrt(np.mean(np.square(res["ML fit on the true inliers"]["err"]))))
    rows = {}
    for name, r in res.items():
        err = np.array(r["err"])
        m = r["masks"]
        tp = int((m & ~truth_out).sum())
        fp = int((m & truth_out).sum())
        fn_ = int((~m & ~truth_out).sum())
        rms = float(np.sqrt(np.mean(err**2)))
        wrong = err >= 5 * oracle_rms
        rows[name] = {"precision": tp / max(tp + fp, 1), "recall": tp / max(tp + fn_, 1), "rms_rotation_error": rms,
                      "rms_ratio_to_oracle": rms / oracle_rms, "success": float(np.mean(~wrong)),
                      "seconds_per_problem": r["seconds"],
                      # the "never silently wrong": wrong models the fit returned as converged
                      "wrong_converged": None if r["converged"] is None else int(np.sum(wrong & r["converged"])),
                      **{k: v for k, v in r.items() if k in ("threshold", "eps_median", "kappa")}}
    return rows


def accuracy(trials, quick):
    peers = {}
    if have("pycolmap"):
        peers["pycolmap estimate_sim3d_robust"] = pycolmap_fit
    if have("open3d"):
        peers["open3d RANSAC (with scaling)"] = open3d_fit
    scenarios = {"stereo scene of §6 (N = 121, σ = 1 px)": lambda s, r, p: stereo_case(s, r, p),
                 "random, condition 100 (N = 100)": lambda s, r, p: random_case(s, 100, r, p),
                 "random, condition 100 (N = 200)": lambda s, r, p: random_case(s, 200, r, p)}
    if quick:
        scenarios.pop("random, condition 100 (N = 200)")
    table = []
    for scen, make in scenarios.items():
        for placement in PLACEMENTS:
            for ratio in RATIOS:
                t0 = time.perf_counter()
                cases = [make(10_000 * int(ratio * 10) + 100 * PLACEMENTS.index(placement) + k, ratio, placement)
                         for k in range(trials)]
                rows = run_case(cases, ratio, peers, gnc=not scen.startswith("stereo") or not quick)
                table.append({"scenario": scen, "placement": placement, "outlier_ratio": ratio, "trials": trials,
                              "rows": rows})
                print(f"{scen}, {placement}, {ratio:.0%}: {time.perf_counter() - t0:.1f} s", flush=True)
    return table


# --- time at N = 200 and 1000 ---------------------------------------------------------------
SPEED_CASES = ((200, 0.5), (1000, 0.2), (1000, 0.5), (1000, 0.8))


def speed(rounds):
    """Time per problem side by side (interleaved rounds) on random problems with blunders along,
    at the issue's N = 200 and 1000 with 50 % outliers, and at 20 and 80 %."""
    out = {}
    for n, ratio in SPEED_CASES:
        cases = [random_case(50_000 + k, n, ratio, "along") for k in range(3)]
        contenders = {
            "sim3fit robust (ε known)": lambda: [sim3fit.fit_similarity_robust(c["src"], c["dst"], c["Vs"], c["Vd"],
                                                                                noise_level=c["eps"]) for c in cases],
            "sim3fit robust (ε unknown, default)": lambda: [sim3fit.fit_similarity_robust(c["src"], c["dst"], c["Vs"],
                                                                                           c["Vd"]) for c in cases],
        }
        if have("pycolmap"):
            contenders["pycolmap estimate_sim3d_robust"] = lambda: [pycolmap_fit(c, 4 * sigma_ref(c)) for c in cases]
        if have("open3d"):
            contenders["open3d RANSAC (with scaling)"] = lambda: [open3d_fit(c, 4 * sigma_ref(c)) for c in cases]
        stats_ = common.interleaved(contenders, rounds=rounds, min_seconds=0.0)
        row = {name: {"seconds_per_problem": med / len(cases), "min": lo / len(cases), "max": hi / len(cases)}
               for name, (med, lo, hi, _) in stats_.items()}
        if "pycolmap estimate_sim3d_robust" in stats_:
            for name in row:
                row[name]["ratio_to_pycolmap"] = common.ratio(stats_, name, "pycolmap estimate_sim3d_robust")[0]
        out[f"N = {n}, {ratio:.0%}"] = row
        print(f"speed at N = {n}, {ratio:.0%} done", flush=True)
    return out


# --- the tests' false-rejection rates ---------------------------------------------------------
def calibration(B=20_000, n=10, eps=0.005):
    a = random_problems(20260112, B, n, noise=eps, condition=100.0)
    src, dst, Vs, Vd = a["src"], a["dst"], a["src_cov"], a["dst_cov"]
    t0 = time.perf_counter()
    fits = sim3fit.fit_similarity_batch(src, dst, Vs, Vd)
    d = fits.diagnostics(src, dst, Vs, Vd)
    seconds = time.perf_counter() - t0
    out = {"problems": B, "points": n, "tests": B * n, "seconds (fits + diagnostics)": seconds,
           "redundancy_sum_max_error": float(np.abs(d.redundancy_numbers.sum(1) - fits.dof).max())}
    for alpha in (0.05, 0.01, 0.001):
        w = np.asarray(d.w_test(alpha, noise_level=eps).rejected).mean()
        tau = np.asarray(d.tau_test(alpha).rejected).mean()
        se = np.sqrt(alpha * (1 - alpha) / (B * n))
        out[f"alpha {alpha:g}"] = {"w": w, "tau": tau, "binomial_se": se}
    return out


# --- report ------------------------------------------------------------------------------------
def markdown(res):
    m = res["machine"]
    L = ["# Robust fit on contaminated data (benchmarks/robust.py)", "",
         f"{m['date_utc']}, {res['seconds']:.0f} s in all. Machine: {m['cpu']}, {m['logical_cpus']} logical CPUs; "
         f"load average {m['load_average']:.2f} at the start, {res['load_end']:.2f} at the end. Commit {m['commit']}; "
         + ", ".join(f"{k} {v}" for k, v in m["versions"].items() if v) + (f", open3d {res['open3d']}" if res.get("open3d") else "")
         + ".", "",
         "Blunders of 10–100σ (their own direction's σ, log-uniform) on dst, along the largest or across (along the "
         "smallest) axis of each point's combined covariance s²RV0[r]Rᵀ + V0[r']. Success: rotation error < 5× the "
         "RMS error of the ML fit on the true inliers. The peers' thresholds are the best of "
         f"{', '.join(f'{g:g}' for g in GRID)}·σ_ref for each case (tuned in their favour). Times on one thread.", ""]
    for case in res["accuracy"]:
        L += [f"## {case['scenario']}, blunders {case['placement']}, {case['outlier_ratio']:.0%} outliers "
              f"({case['trials']} problems)", "",
              "| contender | precision | recall | RMS rotation error [rad] | × oracle | success | wrong and converged "
              "| time/problem |",
              "|---|---|---|---|---|---|---|---|"]
        for name, r in case["rows"].items():
            extra = f" (threshold {r['threshold']})" if "threshold" in r else ""
            extra += f" (κ = {r['kappa']:g})" if "kappa" in r else ""
            extra += f" (ε̂/ε median {r['eps_median']:.3f})" if "eps_median" in r else ""
            wrong = "—" if r.get("wrong_converged") is None else str(r["wrong_converged"])
            L.append(f"| {name}{extra} | {r['precision']:.4f} | {r['recall']:.4f} | {r['rms_rotation_error']:.3e} | "
                     f"{r['rms_ratio_to_oracle']:.3f} | {r['success']:.3f} | {wrong} | "
                     f"{common.fmt_time(r['seconds_per_problem'])} |")
        L.append("")
    L += ["## Time per problem (random, blunders along; median of interleaved rounds, one thread)", "",
          "| problem | contender | time/problem | × pycolmap |", "|---|---|---|---|"]
    for ratio, rows in res["speed"].items():
        for name, r in rows.items():
            L.append(f"| {ratio} | {name} | {common.fmt_time(r['seconds_per_problem'])} | "
                     f"{r.get('ratio_to_pycolmap', float('nan')):.2f} |")
    c = res["calibration"]
    L += ["", f"## False-rejection rates on clean data ({c['problems']} problems × {c['points']} points, "
          f"{c['seconds (fits + diagnostics)']:.2f} s for the fits and diagnostics)", "",
          f"Redundancy numbers sum to the dof to {c['redundancy_sum_max_error']:.1e}.", "",
          "| α | w-test | τ-test | binomial SE |", "|---|---|---|---|"]
    for k, v in c.items():
        if k.startswith("alpha"):
            L.append(f"| {k.split()[1]} | {v['w']:.5f} | {v['tau']:.5f} | {v['binomial_se']:.5f} |")
    return "\n".join(L) + "\n"


def plot(res, out):
    plt = common.pyplot()
    if plt is None:
        return None
    scen = sorted({c["scenario"] for c in res["accuracy"]})
    fig, axes = plt.subplots(len(scen), 2, figsize=(11, 3.2 * len(scen)), squeeze=False)
    for i, sname in enumerate(scen):
        for j, pl in enumerate(PLACEMENTS):
            ax = axes[i][j]
            cases = [c for c in res["accuracy"] if c["scenario"] == sname and c["placement"] == pl]
            names = list(cases[0]["rows"])
            for name in names:
                ax.semilogy([c["outlier_ratio"] * 100 for c in cases],
                            [c["rows"][name]["rms_rotation_error"] for c in cases], marker="o", label=name)
            ax.set_title(f"{sname}, blunders {pl}", fontsize=8)
            ax.set_xlabel("outliers [%]")
            ax.set_ylabel("RMS rotation error [rad]")
            ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    path = out / "robust.png"
    fig.savefig(path, dpi=110)
    return path


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(HERE / "results"))
    ap.add_argument("--trials", type=int, default=None, help="problems per case (default 200; --quick 30)")
    ap.add_argument("--quick", action="store_true", help="fewer problems and rounds, no N = 200 (a smoke run)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    trials = args.trials or (30 if args.quick else 200)
    t0 = time.perf_counter()
    res = {"machine": common.machine()}
    if have("open3d"):
        import open3d

        res["open3d"] = open3d.__version__
    res["accuracy"] = accuracy(trials, args.quick)
    res["speed"] = speed(3 if args.quick else 7)
    res["calibration"] = calibration(2_000 if args.quick else 20_000)
    res["seconds"] = time.perf_counter() - t0
    common.write_report(res, out, "robust", markdown, plot)


if __name__ == "__main__":
    main()
