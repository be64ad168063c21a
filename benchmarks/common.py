"""What the benchmarks share: the machine record, interleaved timing, the problems and the peers.

Timings are ratios measured side by side: every contender runs once per round, in turn, for
several rounds, so that a slow phase of a shared machine hits all of them alike. Reported: the
median over rounds and its min–max.
"""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np

import sim3fit
from sim3fit.problems import random_problem

ROOT = Path(__file__).resolve().parent.parent


def machine():
    """The machine and software a result came from."""
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=10).stdout.strip()
    except Exception:
        commit = "unknown"
    versions = {"python": platform.python_version(), "numpy": np.__version__, "sim3fit": sim3fit.__version__}
    for name in ("scipy", "skimage", "pycolmap"):
        try:
            versions[name] = __import__(name).__version__
        except Exception:
            versions[name] = None
    return {"cpu": cpu, "logical_cpus": os.cpu_count(), "platform": platform.platform(), "commit": commit,
            "load_average": os.getloadavg()[0], "versions": versions, "blas": blas(),
            "openblas_env": {k: os.environ.get(k) for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")},
            "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def blas():
    """The BLAS numpy runs on (threadpoolctl: library, version, kernel, threads), or None."""
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return None
    return [{k: d.get(k) for k in ("internal_api", "version", "architecture", "num_threads")}
            for d in threadpool_info() if d.get("user_api") == "blas"]


def interleaved(contenders, rounds=7, min_seconds=0.05):
    """{name: (median seconds per call, min, max)} over `rounds` rounds, each contender timed once per
    round for at least min_seconds of repeated calls (repetitions fixed after a calibration)."""
    reps = {}
    for name, fn in contenders.items():
        fn()  # warm-up
        k = 1
        while True:
            t0 = time.perf_counter()
            for _ in range(k):
                fn()
            t = time.perf_counter() - t0
            if t >= min_seconds or k >= 1 << 20:
                break
            k = max(2 * k, int(k * min_seconds / max(t, 1e-9)) + 1)
        reps[name] = k
    times = {name: [] for name in contenders}
    for _ in range(rounds):
        for name, fn in contenders.items():
            t0 = time.perf_counter()
            for _ in range(reps[name]):
                fn()
            times[name].append((time.perf_counter() - t0) / reps[name])
    return {name: (statistics.median(v), min(v), max(v), v) for name, v in times.items()}


def ratio(stats, name, ref):
    """Median of the per-round ratios name/ref, and their min and max."""
    r = [a / b for a, b in zip(stats[name][3], stats[ref][3])]
    return statistics.median(r), min(r), max(r)


def problem(n, seed=0, shared=False):
    """The benchmark problem: noise 0.01, per-point anisotropic covariances of condition 100 in both
    sets (one (3, 3) per set when shared)."""
    p = random_problem(seed, n=n, noise=0.0, condition=100.0)
    rng = np.random.default_rng(seed + 1)
    Vs, Vd = (p.src_cov[:1], p.dst_cov[:1]) if shared else (p.src_cov, p.dst_cov)
    Vs_all = np.broadcast_to(Vs, (n, 3, 3))
    Vd_all = np.broadcast_to(Vd, (n, 3, 3))
    src = p.src + 0.01 * sim3fit.problems.sample_noise(rng, np.ascontiguousarray(Vs_all))
    dst = p.dst + 0.01 * sim3fit.problems.sample_noise(rng, np.ascontiguousarray(Vd_all))
    return src, dst, (Vs[0] if shared else Vs), (Vd[0] if shared else Vd)


def umeyama(src, dst):
    """Umeyama (1991), plain numpy: the reference of the ratios."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    X, Y = src - mu_s, dst - mu_d
    U, D, Vt = np.linalg.svd(Y.T @ X / len(src))
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1
    R = (U * S) @ Vt
    s = (D * S).sum() / (X**2).sum(1).mean()
    return R, mu_d - s * R @ mu_s, s


def pycolmap_sim3d():
    """pycolmap.estimate_sim3d (COLMAP's Umeyama in C++), or None if pycolmap is not installed."""
    try:
        import pycolmap
    except ImportError:
        return None
    return pycolmap.estimate_sim3d


def skimage_similarity():
    try:
        from skimage.transform import SimilarityTransform
    except ImportError:
        return None
    if hasattr(SimilarityTransform, "from_estimate"):
        return lambda s, d: SimilarityTransform.from_estimate(s, d)

    def estimate(s, d):
        tf = SimilarityTransform(dimensionality=3)
        tf.estimate(s, d)
        return tf
    return estimate


def least_squares_ml(src, dst, Vs, Vd):
    """The generic route: scipy.optimize.least_squares on the same ML cost (9), residuals L_αᵀe_α
    with W_α = L_α L_αᵀ, over (rotation vector, t, log s), started from Method 1. Returns its J."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    n = len(src)
    Vs = np.broadcast_to(Vs, (n, 3, 3))
    Vd = np.broadcast_to(Vd, (n, 3, 3))
    R0, t0, s0 = umeyama(src, dst)

    def residuals(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        s = np.exp(x[6])
        e = dst - s * src @ R.T - x[3:6]
        M = s**2 * R @ Vs @ R.T + Vd
        L = np.linalg.cholesky(np.linalg.inv(M))
        return np.einsum("nij,ni->nj", L, e).ravel()

    x0 = np.concatenate([Rotation.from_matrix(R0).as_rotvec(), t0, [np.log(s0)]])
    res = least_squares(residuals, x0, method="trf", x_scale="jac")
    return 0.5 * float(res.fun @ res.fun)


def fmt_time(t):
    if t < 1e-3:
        return f"{t * 1e6:.1f} µs"
    if t < 1:
        return f"{t * 1e3:.2f} ms"
    return f"{t:.2f} s"


def pyplot():
    """matplotlib.pyplot on the Agg backend (files only), or None without matplotlib: the figure
    of a report is then left out, not the run."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def write_report(res, out, stem, markdown, plot=None):
    """Finish a benchmark run: the load at its end into res, then out/<stem>.json, the figure
    (plot(res, out)) and out/<stem>.md (markdown(res)), which is also printed."""
    import json

    res["load_end"] = os.getloadavg()[0]
    (out / f"{stem}.json").write_text(json.dumps(res, indent=1, default=float) + "\n")
    if plot is not None:
        plot(res, out)
    text = markdown(res)
    (out / f"{stem}.md").write_text(text)
    print(text)
