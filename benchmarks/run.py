"""Benchmarks of the issue "Speed: the optimal fit at the cost of the closed form".

    python benchmarks/run.py --out benchmarks/results            # full suite (~7 min, 2 cores)
    python benchmarks/run.py --out /tmp/bench --quick            # smoke run (~1 min)

Everything compared is measured side by side in one process: the repetitions of the methods are
interleaved (round r times every method once, in a rotated order), so that the noise of a shared
machine falls on all of them alike; medians and the min–max spread over the rounds are reported,
and ratios are medians of the per-round ratios. Writes results.md, results.json and benchmarks.png
to --out; a full run into benchmarks/results also refreshes the table in benchmarks/README.md.
See benchmarks/README.md for what is measured and how to read it.
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import hashlib
import io
import json
import math
import os
import platform
import pstats
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
T_START = time.perf_counter()


def log(msg):
    print(f"[{time.perf_counter() - T_START:6.1f} s] {msg}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------------
# The compared methods
# ------------------------------------------------------------------------------------------------

def umeyama(src, dst):
    """Plain numpy Umeyama (1991): centroids, cross-covariance, SVD; returns (R, t, s)."""
    n = src.shape[0]
    mu_s = src.mean(axis=0)
    mu_d = dst.mean(axis=0)
    X = src - mu_s
    Y = dst - mu_d
    C = Y.T @ X / n
    U, D, Vt = np.linalg.svd(C)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    s = float(D @ S) / (np.einsum("ij,ij->", X, X) / n)
    return R, mu_d - s * (R @ mu_s), s


def skimage_similarity(src, dst):
    """scikit-image's SimilarityTransform estimate (from_estimate in skimage >= 0.26)."""
    from skimage.transform import SimilarityTransform

    if hasattr(SimilarityTransform, "from_estimate"):
        tf = SimilarityTransform.from_estimate(src, dst)
    else:
        tf = SimilarityTransform(dimensionality=3)
        tf.estimate(src, dst)
    return tf.params


def method1_numpy(src, dst):
    """Method 1 of the paper (centroids, RMS scale, SVD rotation): the start of the generic route."""
    c = src.mean(axis=0)
    cp = dst.mean(axis=0)
    X = src - c
    Y = dst - cp
    U, _, Vt = np.linalg.svd(Y.T @ X)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    s = math.sqrt(np.einsum("ij,ij->", Y, Y) / np.einsum("ij,ij->", X, X))
    return R, cp - s * (R @ c), s


def ml_residuals(x, src, dst, Vs, Vd):
    """r_α = L_αᵀ e_α with W_α = (s²R V_α Rᵀ + V'_α)⁻¹ = L_α L_αᵀ, so ½‖r‖² is J of eq. (9)."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(x[:3]).as_matrix()
    s = x[6]
    e = dst - s * (src @ R.T) - x[3:6]
    M = (s * s) * (R @ Vs @ R.T) + Vd
    L = np.linalg.cholesky(np.linalg.inv(M))
    return np.einsum("nji,nj->ni", L, e).ravel()


def least_squares_ml(src, dst, Vs, Vd, x_scale="jac"):
    """The generic route: scipy.optimize.least_squares (trf, 2-point Jacobian) from Method 1."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    R0, t0, s0 = method1_numpy(src, dst)
    x0 = np.concatenate([Rotation.from_matrix(R0).as_rotvec(), t0, [s0]])
    return least_squares(ml_residuals, x0, args=(src, dst, Vs, Vd), x_scale=x_scale)


def rotation_error_deg(R, R_true):
    c = (np.trace(R @ R_true.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# ------------------------------------------------------------------------------------------------
# Problems
# ------------------------------------------------------------------------------------------------

NOISE = 0.01
CONDITION = 100.0


def make_problems(n, seed):
    """A per-point problem from sim3fit.problems and its shared-covariance twin (same truth and
    true points; noise drawn from one (3, 3) covariance per set)."""
    from sim3fit import problems

    rng = np.random.default_rng([seed, n])
    p = problems.random_problem(rng, n, noise=NOISE, condition=CONDITION)
    Vs0 = problems.random_covariances(rng, 1, 1.0, CONDITION)[0]
    Vd0 = problems.random_covariances(rng, 1, p.truth.s, CONDITION)[0]
    src_sh = p.src_true + NOISE * rng.standard_normal((n, 3)) @ np.linalg.cholesky(Vs0).T
    dst_sh = p.dst_true + NOISE * rng.standard_normal((n, 3)) @ np.linalg.cholesky(Vd0).T
    return p, (np.ascontiguousarray(src_sh), np.ascontiguousarray(dst_sh), Vs0, Vd0)


METHODS = {
    "ml": "sim3fit ml (per-point cov)",
    "ml_shared": "sim3fit ml (shared cov)",
    "isotropic": "sim3fit isotropic (Method 1)",
    "umeyama": "numpy Umeyama",
    "skimage": "scikit-image SimilarityTransform",
    "lstsq": "scipy least_squares (ML cost)",
}


def method_calls(p, shared):
    import sim3fit

    src, dst, Vs, Vd = p.src, p.dst, p.src_cov, p.dst_cov
    s_src, s_dst, Vs0, Vd0 = shared
    return {
        "ml": lambda: sim3fit.fit_similarity(src, dst, Vs, Vd),
        "ml_shared": lambda: sim3fit.fit_similarity(s_src, s_dst, Vs0, Vd0),
        "isotropic": lambda: sim3fit.fit_similarity(src, dst, Vs, Vd, method="isotropic"),
        "umeyama": lambda: umeyama(src, dst),
        "skimage": lambda: skimage_similarity(src, dst),
        "lstsq": lambda: least_squares_ml(src, dst, Vs, Vd),
    }


# ------------------------------------------------------------------------------------------------
# Timing
# ------------------------------------------------------------------------------------------------

def round_ratio(timing, a, b):
    """Median (min, max) over the rounds of time(a) / time(b), both measured in the same round."""
    ta, tb = timing[a]["times"], timing[b]["times"]
    k = min(len(ta), len(tb))
    r = np.array(ta[:k]) / np.array(tb[:k])
    return float(np.median(r)), float(r.min()), float(r.max())


def time_once(fn, number):
    """Seconds per call of fn, looping `number` times (gc off, as timeit does)."""
    gc_was = gc.isenabled()
    gc.disable()
    try:
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        return (time.perf_counter() - t0) / number
    finally:
        if gc_was:
            gc.enable()


def calibrate(fn, min_time):
    """Loop count that makes one measurement last at least min_time (fn already warm)."""
    t1 = time_once(fn, 1)
    if t1 >= min_time:
        return 1, t1
    number = 1
    while True:
        t = time_once(fn, number) * number
        if t >= min_time:
            return number, t / number
        number = max(number * 2, int(math.ceil(number * min_time / max(t, 1e-9) * 1.2)))


def interleaved(calls, rounds, min_time, reference=None, slow=1.0, slow_rounds=3, first=None):
    """Time every callable of `calls` in `rounds` interleaved rounds (rotated order each round).

    A method whose single call exceeds `slow` seconds takes part in the first `slow_rounds` only;
    `first` (name -> seconds of a warm call already made) spares the calibration of slow methods.
    Returns {name: {median, min, max, times, number, ratio_*}} (ratios to `reference` per round;
    times[i] is round i, so per-round ratios of any two methods can be formed later)."""
    names = list(calls)
    number = {}
    nrounds = {}
    for name in names:
        if first and first.get(name, 0.0) >= max(min_time, slow):
            number[name], t1 = 1, first[name]
        else:
            number[name], t1 = calibrate(calls[name], min_time)
        nrounds[name] = min(rounds, slow_rounds) if t1 > slow else rounds
    times = {name: [] for name in names}
    per_round = []
    for r in range(rounds):
        order = names[r % len(names):] + names[:r % len(names)]
        this = {}
        for name in order:
            if r < nrounds[name]:
                this[name] = time_once(calls[name], number[name])
                times[name].append(this[name])
        per_round.append(this)
    out = {}
    for name in names:
        t = np.array(times[name])
        res = {"median": float(np.median(t)), "min": float(t.min()), "max": float(t.max()),
               "times": [float(x) for x in t], "number": number[name], "rounds": nrounds[name]}
        if reference is not None and reference in calls:
            ratios = np.array([pr[name] / pr[reference] for pr in per_round
                               if name in pr and reference in pr])
            res.update(ratio_median=float(np.median(ratios)), ratio_min=float(ratios.min()),
                       ratio_max=float(ratios.max()))
        out[name] = res
    return out


# ------------------------------------------------------------------------------------------------
# Environment
# ------------------------------------------------------------------------------------------------

def machine_info():
    info = {"platform": platform.platform(), "cpu_count": os.cpu_count(),
            "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None}
    try:
        text = Path("/proc/cpuinfo").read_text()
        for line in text.splitlines():
            if line.startswith("model name"):
                info["cpu_model"] = line.split(":", 1)[1].strip()
                break
        for line in text.splitlines():
            if line.startswith("flags"):
                flags = line.split(":", 1)[1].split()
                info["simd"] = [f for f in ("sse4_2", "avx", "avx2", "fma", "avx512f") if f in flags]
                break
    except OSError:
        pass
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                info["memory_gb"] = round(int(line.split()[1]) * 1024 / 1e9, 1)
    except OSError:
        pass
    return info


def versions():
    import numba
    import scipy
    import skimage

    import sim3fit

    v = {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
         "numba": numba.__version__, "scikit-image": skimage.__version__,
         "sim3fit": getattr(sim3fit, "__version__", "?")}
    try:
        import matplotlib
        v["matplotlib"] = matplotlib.__version__
    except ImportError:
        pass
    try:
        blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        v["numpy_blas"] = f"{blas.get('name')} {blas.get('version')}"
    except Exception:  # the config layout differs between numpy versions
        pass
    return v


def source_state():
    """The library version measured: commit, dirty files, hash of the kernels' source (others
    edit the library concurrently; a changed _kernels.py also invalidates numba's cache)."""
    out = {}
    try:
        out["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO,
                                       capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "src"], cwd=REPO,
                               capture_output=True, text=True).stdout.split("\n")
        out["dirty_src"] = [d.strip() for d in dirty if d.strip()]
    except OSError:
        pass
    pkg = REPO / "src" / "sim3fit"
    k = pkg / "_kernels.py"
    if k.exists():
        out["kernels_sha1"] = hashlib.sha1(k.read_bytes()).hexdigest()[:12]
    h = hashlib.sha1()
    for f in sorted(pkg.rglob("*.py")):
        h.update(f.read_bytes())
    out["sources_sha1"] = h.hexdigest()[:12]
    return out


def thread_info():
    import numba

    import sim3fit.fit as F

    info = {"numba_num_threads": numba.get_num_threads(),
            "numba_config_threads": numba.config.NUMBA_NUM_THREADS,
            # single fits split their passes over threads above this many points (None: serial)
            "single_fit_parallel_from": getattr(F, "THREADS_MIN_POINTS", None)}
    try:
        info["numba_threading_layer"] = numba.threading_layer()
    except ValueError:
        info["numba_threading_layer"] = "not initialised (no parallel call yet)"
    info["env"] = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                   "MKL_NUM_THREADS", "NUMBA_NUM_THREADS",
                                                   "NUMBA_THREADING_LAYER", "NUMBA_CACHE_DIR")}
    try:
        import threadpoolctl
        info["threadpoolctl"] = [{k: d.get(k) for k in ("internal_api", "version", "num_threads",
                                                       "threading_layer")}
                                 for d in threadpoolctl.threadpool_info()]
    except ImportError:
        info["threadpoolctl"] = "not installed"
    return info


def parallel_check():
    """How many cores this process gets right now: a compute-bound numba prange loop on 1 thread
    and on all of them (on a shared machine other work takes cores away from the threads)."""
    import numba

    @numba.njit(parallel=True, cache=False)
    def burn(n, k):
        out = np.zeros(n)
        for i in numba.prange(n):
            x = 0.0
            for j in range(k):
                x += math.sin(i + j * 1e-3)
            out[i] = x
        return out.sum()

    burn(4, 10)
    threads = numba.get_num_threads()
    t = {1: [], threads: []}
    for _ in range(2):
        for th in (1, threads):
            numba.set_num_threads(th)
            t0 = time.perf_counter()
            burn(1024, 10000)
            t[th].append(time.perf_counter() - t0)
    numba.set_num_threads(threads)
    sp = float(np.median(t[1]) / np.median(t[threads]))
    log(f"parallel check: {threads} threads run a compute-bound loop {sp:.2f}x faster than 1")
    return {"threads": threads, "speedup": sp, "loadavg": os.getloadavg()}


# ------------------------------------------------------------------------------------------------
# Fresh-subprocess measurements: import time, first call (cold / warm numba cache), memory
# ------------------------------------------------------------------------------------------------

IMPORT_CMD = "import time; t=time.perf_counter(); import sim3fit; print(time.perf_counter()-t)"
IMPORT_NUMBA_CMD = ("import time; t=time.perf_counter(); import numpy, scipy.spatial, numba; "
                    "print(time.perf_counter()-t)")

FIRST_CALL_CHILD = r"""
import json, time, warnings
warnings.simplefilter("ignore")
t = time.perf_counter(); import sim3fit; t_import = time.perf_counter() - t
import numpy as np, numba
from sim3fit import problems
p = problems.random_problem(0, 100, noise=0.01, condition=100.0)
B = [problems.random_problem(i, 10, noise=0.01, condition=100.0) for i in range(8)]
bs = np.stack([q.src for q in B]); bd = np.stack([q.dst for q in B])
bvs = np.stack([q.src_cov for q in B]); bvd = np.stack([q.dst_cov for q in B])
out = {"import": t_import}
def clock(name, fn):
    t = time.perf_counter(); fn(); out[name] = time.perf_counter() - t
clock("ml_first", lambda: sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov))
clock("ml_second", lambda: sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov))
big = problems.random_problem(1, sim3fit.fit.THREADS_MIN_POINTS, noise=0.01, condition=100.0)
clock("ml_threads_first", lambda: sim3fit.fit_similarity(big.src, big.dst, big.src_cov, big.dst_cov))
clock("ml_shared_first", lambda: sim3fit.fit_similarity(p.src, p.dst, p.src_cov[0], p.dst_cov[0]))
clock("isotropic_first", lambda: sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method="isotropic"))
clock("isotropic_second", lambda: sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method="isotropic"))
clock("batch_first", lambda: sim3fit.fit_similarity_batch(bs, bd, bvs, bvd))
clock("batch_second", lambda: sim3fit.fit_similarity_batch(bs, bd, bvs, bvd))
try:
    from sim3fit import _kernels as K
    stats = {}
    for name in ("fit_ml", "fit_ml_threads", "fit_ml_batch", "evaluate_at"):
        st = getattr(K, name).stats
        stats[name] = {"hits": sum(st.cache_hits.values()), "misses": sum(st.cache_misses.values())}
    out["cache_stats"] = stats
    out["cache_path"] = K.fit_ml.stats.cache_path
except Exception as exc:
    out["cache_stats"] = repr(exc)
try:
    out["threading_layer"] = numba.threading_layer()
except ValueError:
    out["threading_layer"] = None
print(json.dumps(out))
"""

MEMORY_CHILD = r"""
import json, resource, sys, time, warnings
warnings.simplefilter("ignore")
sys.path.insert(0, sys.argv[3])
import numpy as np
import sim3fit
from run import umeyama
method, d = sys.argv[1], sys.argv[2]
src = np.load(d + "/src.npy"); dst = np.load(d + "/dst.npy")
if method == "ml_shared":
    src = np.load(d + "/src_sh.npy"); dst = np.load(d + "/dst_sh.npy")
    Vs = np.load(d + "/Vs0.npy"); Vd = np.load(d + "/Vd0.npy")
elif method in ("ml", "isotropic"):
    Vs = np.load(d + "/Vs.npy"); Vd = np.load(d + "/Vd.npy")
else:
    Vs = Vd = None
fit = {"ml": lambda a, b, c, e: sim3fit.fit_similarity(a, b, c, e),
       "ml_shared": lambda a, b, c, e: sim3fit.fit_similarity(a, b, c, e),
       "isotropic": lambda a, b, c, e: sim3fit.fit_similarity(a, b, c, e, method="isotropic"),
       "umeyama": lambda a, b, c, e: umeyama(a, b)}[method]
inputs = src.nbytes + dst.nbytes + (Vs.nbytes + Vd.nbytes if Vs is not None else 0)
m = 30000  # above the parallel threshold: the warm-up loads every kernel and starts the threads
cut = lambda V: V if V is None or V.ndim == 2 else V[:m]
for _ in range(2):
    fit(src[:m], dst[:m], cut(Vs), cut(Vd))
def status_kb(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1])
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
hwm_before = status_kb("VmHWM")
rss_before = status_kb("VmRSS")
t = time.perf_counter(); fit(src, dst, Vs, Vd); dt = time.perf_counter() - t
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
hwm_after = status_kb("VmHWM")
print(json.dumps({"maxrss_before_kb": before, "maxrss_after_kb": after, "rss_before_kb": rss_before,
                  "hwm_before_kb": hwm_before, "hwm_after_kb": hwm_after,
                  "input_bytes": int(inputs), "time": dt}))
"""

# Writes the memory test's inputs, so that the parent never holds them: Linux carries a process's
# ru_maxrss over fork + exec into the child, and a big parent would mask the child's peak.
GEN_CHILD = r"""
import sys
import numpy as np
sys.path.insert(0, sys.argv[3])
from run import make_problems
p, shared = make_problems(int(sys.argv[1]), int(sys.argv[2]))
d = sys.argv[4]
for name, a in (("src", p.src), ("dst", p.dst), ("Vs", p.src_cov), ("Vd", p.dst_cov),
                ("src_sh", shared[0]), ("dst_sh", shared[1]), ("Vs0", shared[2]), ("Vd0", shared[3])):
    np.save(f"{d}/{name}.npy", np.ascontiguousarray(a))
print("ok")
"""


def run_child(code, env=None, args=(), timeout=600):
    e = dict(os.environ)
    if env:
        e.update(env)
    r = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                       env=e, timeout=timeout, cwd=REPO)
    if r.returncode != 0:
        hint = (" (segmentation fault: probably a stale numba cache after an edit of _kernels.py; "
                "delete src/sim3fit/__pycache__/*.nb* and rerun)" if r.returncode == -11 else "")
        raise RuntimeError(f"child failed with code {r.returncode}{hint}: {r.stderr.strip()[-800:]}")
    return r.stdout.strip().splitlines()[-1]


def import_times(repeats):
    t = [float(run_child(IMPORT_CMD)) for _ in range(repeats)]
    base = [float(run_child(IMPORT_NUMBA_CMD)) for _ in range(max(1, repeats // 2))]
    return {"sim3fit": {"median": float(np.median(t)), "min": min(t), "max": max(t), "times": t},
            "numpy+scipy.spatial+numba": {"median": float(np.median(base)), "times": base}}


def first_call(cold):
    """First-call times in fresh subprocesses: cold (empty NUMBA_CACHE_DIR) and warm (the
    package's own cache, run twice: the first run may still have to (re)build it)."""
    out = {}
    if cold:
        d = tempfile.mkdtemp(prefix="sim3fit-cold-cache-")
        try:
            log("first call, cold numba cache (compiles everything, ~2 min)")
            t = time.perf_counter()
            out["cold"] = json.loads(run_child(FIRST_CALL_CHILD, env={"NUMBA_CACHE_DIR": d}))
            out["cold"]["wall"] = time.perf_counter() - t
        finally:
            shutil.rmtree(d, ignore_errors=True)
    for k in ("warm_1", "warm"):
        log(f"first call, default numba cache ({k})")
        t = time.perf_counter()
        out[k] = json.loads(run_child(FIRST_CALL_CHILD))
        out[k]["wall"] = time.perf_counter() - t
    return out


def memory(n, seed, methods):
    """Peak-memory increase of one fit in a fresh process (run while this process is small)."""
    d = tempfile.mkdtemp(prefix="sim3fit-mem-")
    try:
        log(f"memory: writing the N = {n:.0e} inputs")
        run_child(GEN_CHILD, args=(str(n), str(seed), str(HERE), d))
        out = {"parent_maxrss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}
        for m in methods:
            log(f"memory: {METHODS[m]}, N = {n:.0e}")
            r = json.loads(run_child(MEMORY_CHILD, args=(m, d, str(HERE))))
            inc = (r["maxrss_after_kb"] - r["maxrss_before_kb"]) * 1024
            hwm = (r["hwm_after_kb"] - r["hwm_before_kb"]) * 1024
            # ru_maxrss before the fit must be the child's own peak, not one inherited at fork
            r.update(increase_bytes=inc, increase_ratio=inc / r["input_bytes"],
                     hwm_increase_bytes=hwm,
                     maxrss_is_own=abs(r["maxrss_before_kb"] - r["hwm_before_kb"]) <= 0.05 * r["hwm_before_kb"])
            out[m] = r
        return out
    finally:
        shutil.rmtree(d, ignore_errors=True)


# ------------------------------------------------------------------------------------------------
# Sections run in this process
# ------------------------------------------------------------------------------------------------

def scaling(ns, cfg, seed):
    import sim3fit

    results = {}
    ls_max = cfg["ls_max"]
    for n in ns:
        t = time.perf_counter()
        p, shared = make_problems(n, seed)
        log(f"N = {n:.0e}: problems generated in {time.perf_counter() - t:.1f} s")
        calls = method_calls(p, shared)
        if n > ls_max:
            calls.pop("lstsq")
        # warm-up (compilation or cache load, first touch of the arrays, imports); fast methods
        # twice, and the last warm call's time spares slow methods a calibration call
        outputs, first = {}, {}
        for name, fn in calls.items():
            t = time.perf_counter()
            outputs[name] = fn()
            first[name] = time.perf_counter() - t
            if first[name] < 0.5:
                t = time.perf_counter()
                outputs[name] = fn()
                first[name] = time.perf_counter() - t
        rounds = cfg["rounds_small"] if n <= 10**4 else cfg["rounds_large"]
        t = time.perf_counter()
        timing = interleaved(calls, rounds, cfg["min_time"], reference="umeyama", first=first)
        log(f"N = {n:.0e}: timed {len(calls)} methods x {rounds} rounds in {time.perf_counter() - t:.1f} s: "
            + ", ".join(f"{k} {v['median'] * 1e3:.3g} ms" for k, v in timing.items()))
        R_true = p.truth.R
        fit = outputs["ml"]
        info = {"timing": timing, "ml_iterations": fit.iterations, "ml_converged": fit.converged,
                "ml_shared_iterations": outputs["ml_shared"].iterations,
                "ml_cost": fit.cost,
                "rotation_error_deg": {
                    "ml": rotation_error_deg(fit.R, R_true),
                    "isotropic": rotation_error_deg(outputs["isotropic"].R, R_true),
                    "umeyama": rotation_error_deg(outputs["umeyama"][0], R_true),
                    "skimage": rotation_error_deg(outputs["skimage"][:3, :3] /
                                                  np.cbrt(np.linalg.det(outputs["skimage"][:3, :3])), R_true)}}
        if "lstsq" in outputs:
            ls = outputs["lstsq"]
            sp = round_ratio(timing, "lstsq", "ml")
            info["lstsq"] = {"cost": float(ls.cost), "nfev": int(ls.nfev), "njev": int(ls.njev),
                             "status": int(ls.status),
                             "rel_cost_diff": float((ls.cost - fit.cost) / fit.cost),
                             "speedup_of_ml": sp[0], "speedup_of_ml_range": sp[1:]}
            # the "if it helps" of x_scale="jac": one untimed-in-the-table comparison
            if n <= 10**3:
                tj = time_once(lambda: least_squares_ml(p.src, p.dst, p.src_cov, p.dst_cov, "jac"), 3)
                t1 = time_once(lambda: least_squares_ml(p.src, p.dst, p.src_cov, p.dst_cov, 1.0), 3)
                info["lstsq"]["x_scale_jac_over_default"] = tj / t1
        results[n] = info
        del p, shared, calls, outputs
        if n == 10**4 and ls_max == 10**4 and cfg["ls_allow_1e5"]:
            # run 10^5 only if the generic route would take less than 60 s there
            t4 = results[n]["timing"]["lstsq"]["median"]
            predicted = 12 * t4  # ~linear in N, with margin
            results["lstsq_1e5_predicted_s"] = predicted
            if predicted < 60.0:
                ls_max = 10**5
    return results


def on_one_thread(fn, threads):
    """fn run with numba.set_num_threads(1), then `threads` again."""
    import numba

    def run():
        numba.set_num_threads(1)
        try:
            return fn()
        finally:
            numba.set_num_threads(threads)
    return run


def batch_in_fresh_process(B, ns, cfg, seed):
    """batch() in a fresh interpreter. In the same process as the sections before it the batch ran
    2-3x slower than on its own (25 000 against 72 000 fits/s, the Python loop likewise): those
    sections leave thread pools behind (OpenBLAS's after least_squares, numba's after the threaded
    fits) whose spinning competes for the two cores. A user's batch starts from a clean process."""
    code = (f"import json, sys; sys.path.insert(0, {str(HERE)!r}); import run; "
            f"print('@@' + json.dumps(run.batch({B}, {list(ns)!r}, {cfg!r}, {seed}), default=float))")
    done = subprocess.run([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, check=True)
    line = [ln for ln in done.stdout.splitlines() if ln.startswith("@@")][-1]
    return {int(k): v for k, v in json.loads(line[2:]).items()}


def batch(B, ns, cfg, seed):
    import numba

    import sim3fit
    from sim3fit import problems

    out = {}
    threads = numba.get_num_threads()
    for n in ns:
        t = time.perf_counter()
        ps = [problems.random_problem(np.random.default_rng([seed, n, b]), n, noise=NOISE,
                                      condition=CONDITION) for b in range(B)]
        src = np.stack([q.src for q in ps])
        dst = np.stack([q.dst for q in ps])
        vs = np.stack([q.src_cov for q in ps])
        vd = np.stack([q.dst_cov for q in ps])
        del ps
        log(f"batch N = {n}: {B} problems generated in {time.perf_counter() - t:.1f} s")

        def run_batch():
            return sim3fit.fit_similarity_batch(src, dst, vs, vd)

        run_batch_1 = on_one_thread(run_batch, threads)

        run_batch(), run_batch_1()
        # the Python loop: on a subset when the whole batch would take long
        for b in range(20):
            sim3fit.fit_similarity(src[b], dst[b], vs[b], vd[b])
        per_fit = time_once(lambda: [sim3fit.fit_similarity(src[b], dst[b], vs[b], vd[b])
                                     for b in range(200)], 1) / 200
        m = B if per_fit * B <= cfg["loop_budget"] else max(200, int(cfg["loop_budget"] / per_fit))

        def run_loop():
            return [sim3fit.fit_similarity(src[b], dst[b], vs[b], vd[b]) for b in range(m)]

        calls = {"batch": run_batch, "batch_1thread": run_batch_1, "loop": run_loop}
        timing = interleaved(calls, cfg["batch_rounds"], 0.0)
        res = run_batch()
        loop = run_loop()
        costs = np.array([f.cost for f in loop])
        out[n] = {
            "problems": B, "threads": threads, "loop_subset": m, "loop_extrapolated": m < B,
            "batch_fits_per_s": B / timing["batch"]["median"],
            "batch_fits_per_s_range": [B / timing["batch"]["max"], B / timing["batch"]["min"]],
            "batch_1thread_fits_per_s": B / timing["batch_1thread"]["median"],
            "loop_fits_per_s": m / timing["loop"]["median"],
            "loop_fits_per_s_range": [m / timing["loop"]["max"], m / timing["loop"]["min"]],
            "loop_time_for_B_s": timing["loop"]["median"] * B / m,
            "batch_time_s": timing["batch"]["median"],
            "all_converged": bool(np.all(res.converged)),
            "max_rel_cost_diff_batch_vs_loop": float(np.max(np.abs(res.cost[:m] - costs) / costs)),
            "timing": timing,
        }
        log(f"batch N = {n}: {out[n]['batch_fits_per_s']:.0f} fits/s (1 thread "
            f"{out[n]['batch_1thread_fits_per_s']:.0f}), loop {out[n]['loop_fits_per_s']:.0f} fits/s")
        del src, dst, vs, vd
    return out


PROFILE_ROWS = ("numba threads", "fit_similarity", "fit_similarity, numba.set_num_threads(1)",
                "K.fit_ml (serial)", "K.fit_ml_threads", "python wrapper (fit_similarity - kernel used)",
                "checks (REQ_CHECK, serial)", "frame (REQ_SCATTER + REQ_ALONG, serial)",
                "one J/g/H pass (evaluate_at, serial)", "iterations", "implied J/g/H passes (serial)",
                "numpy Umeyama", "read all inputs once (numpy sums)", "ml shared: fit_similarity")


def profile(ns, seed, rounds=9, min_time=0.05):
    """Where the time of an "ml" fit goes: the compiled pipeline's stages timed one by one,
    interleaved in rounds like the main timings (private kernels of sim3fit._kernels; a stage
    is left out if its kernel changed beyond use)."""
    import numba

    import sim3fit
    from sim3fit import _kernels as K

    out = {}
    threads = numba.get_num_threads()
    for n in ns:
        p, shared = make_problems(n, seed)
        src, dst, Vs, Vd = p.src, p.dst, p.src_cov, p.dst_cov
        threaded = n >= sim3fit.fit.THREADS_MIN_POINTS and threads > 1

        one_thread = on_one_thread(lambda: sim3fit.fit_similarity(src, dst, Vs, Vd), threads)

        cs, cd = src.mean(0), dst.mean(0)
        R = np.array(p.truth.R, dtype=float)  # writable: read-only arrays compile other overloads
        zero = np.zeros(3)
        row = {"numba threads": threads}
        calls = {"fit_similarity": lambda: sim3fit.fit_similarity(src, dst, Vs, Vd),
                 "fit_similarity, numba.set_num_threads(1)": one_thread}
        try:
            nch = K.n_chunks(n)
            parts = np.empty((nch, K.NACC))
            rv = np.zeros((K.NRV, 3))
            rv[K.RV_C], rv[K.RV_CP] = cs, cd
            rR = np.zeros((3, 3, 3))
            rR[1] = rR[2] = np.eye(3)

            def passes(*kinds):
                for kind in kinds:
                    K._ask_pass(kind, True, src, dst, Vs, Vd, rv, rR, parts, nch)

            stages = {
                "K.fit_ml (serial)": lambda: K.fit_ml(src, dst, Vs, Vd, 7, 100, 0.0),
                "checks (REQ_CHECK, serial)": lambda: passes(K.REQ_CHECK),
                "frame (REQ_SCATTER + REQ_ALONG, serial)": lambda: passes(K.REQ_SCATTER, K.REQ_ALONG),
                "one J/g/H pass (evaluate_at, serial)":
                    lambda: K.evaluate_at(src, dst, Vs, Vd, cs, 1.0, cd, 1.0, R, zero, 1.0),
            }
            if threaded:  # below the threshold the threads' spinning would slow the other rows
                stages["K.fit_ml_threads"] = lambda: K.fit_ml_threads(src, dst, Vs, Vd, 7, 100, 0.0)
            for name, fn in stages.items():  # warm up; drop what no longer runs
                try:
                    fn()
                    calls[name] = fn
                except Exception as exc:
                    row.setdefault("errors", []).append(f"{name}: {exc!r}")
        except Exception as exc:
            row.setdefault("errors", []).append(repr(exc))
        calls["numpy Umeyama"] = lambda: umeyama(src, dst)
        calls["read all inputs once (numpy sums)"] = lambda: (src.sum(), dst.sum(), Vs.sum(), Vd.sum())
        calls["ml shared: fit_similarity"] = lambda: sim3fit.fit_similarity(*shared)
        for fn in calls.values():
            fn()
        timing = interleaved(calls, rounds, min_time, slow=10.0)
        # min over rounds: contention only ever adds time, and this table is about intrinsic costs
        row.update({k: v["min"] for k, v in timing.items()})
        try:
            row["iterations"] = int(calls["K.fit_ml (serial)"]()[0][K.I_ITER])
            rest = (row["K.fit_ml (serial)"] - row["checks (REQ_CHECK, serial)"]
                    - row["frame (REQ_SCATTER + REQ_ALONG, serial)"])
            row["implied J/g/H passes (serial)"] = rest / row["one J/g/H pass (evaluate_at, serial)"]
            used = row["K.fit_ml_threads"] if threaded else row["K.fit_ml (serial)"]
            row["python wrapper (fit_similarity - kernel used)"] = row["fit_similarity"] - used
        except Exception as exc:
            row.setdefault("errors", []).append(repr(exc))
        out[n] = row
        del p, shared, calls
    # Method 1 ("isotropic"): a Python-level profile of its numpy path
    p, _ = make_problems(10**5, seed)
    sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method="isotropic")
    pr = cProfile.Profile()
    pr.enable()
    sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method="isotropic")
    pr.disable()
    st = pstats.Stats(pr, stream=io.StringIO())
    total = sum(v[2] for v in st.stats.values())
    top = sorted(st.stats.items(), key=lambda kv: -kv[1][2])[:8]
    out["isotropic_1e5_tottime"] = {"total_s": total, "top": [
        {"function": f"{Path(k[0]).name}:{k[1]}({k[2]})", "tottime_s": v[2], "calls": v[1]}
        for k, v in top]}
    return out


# ------------------------------------------------------------------------------------------------
# Targets, report, plot
# ------------------------------------------------------------------------------------------------

def targets(res):
    S = res["scaling"]
    rows = []

    def add(name, figure, met, detail=""):
        rows.append({"target": name, "figure": figure, "met": met, "detail": detail})

    big = max(n for n in S if isinstance(n, int))
    for key, label in (("ml", "per-point"), ("ml_shared", "shared")):
        r = S[big]["timing"][key]
        ratio = r["ratio_median"]
        add(f'"ml" ({label} cov) at N = {big:.0e} <= 2x numpy Umeyama',
            f"{ratio:.2f}x (rounds {r['ratio_min']:.2f}-{r['ratio_max']:.2f}; {r['median'] * 1e3:.1f} ms vs "
            f"{S[big]['timing']['umeyama']['median'] * 1e3:.1f} ms)",
            ratio <= 2.0, "" if ratio <= 2.0 else f"missed by {ratio / 2:.2f}x")
    for key, label in (("ml", "per-point"), ("ml_shared", "shared")):
        r = S[10]["timing"][key]
        ratio = r["ratio_median"]
        add(f'"ml" ({label} cov) at N = 10 no slower than Umeyama',
            f"{ratio:.2f}x (rounds {r['ratio_min']:.2f}-{r['ratio_max']:.2f}; {r['median'] * 1e6:.1f} µs vs "
            f"{S[10]['timing']['umeyama']['median'] * 1e6:.1f} µs)",
            ratio <= 1.0, "" if ratio <= 1.0 else f"missed by {ratio:.2f}x"
            + (" (N = 10 <= 12: the shared path is not taken)" if key == "ml_shared" else ""))
    if 10**4 in S and "lstsq" in S[10**4]["timing"]:
        r = S[10**4]["timing"]
        speedup = S[10**4]["lstsq"]["speedup_of_ml"]
        rel = S[10**4]["lstsq"]["rel_cost_diff"]
        same = abs(rel) <= 1e-6
        lo, hi = S[10**4]["lstsq"]["speedup_of_ml_range"]
        add('"ml" >= 100x faster than scipy least_squares at N = 1e4, same cost',
            f"{speedup:.0f}x (rounds {lo:.0f}-{hi:.0f}x; {r['ml']['median'] * 1e3:.2f} ms vs "
            f"{r['lstsq']['median'] * 1e3:.0f} ms); "
            f"relative cost difference {rel:+.1e}",
            speedup >= 100 and same,
            "" if speedup >= 100 else f"missed by {100 / speedup:.2f}x")
    if "batch" in res and 10 in res["batch"]:
        b = res["batch"][10]
        f = b["batch_fits_per_s"]
        pc = [res[k]["speedup"] for k in ("parallel_start", "parallel_end") if k in res]
        add(f"batch >= 50 000 ML fits/s of N = 10 on {b['threads']} threads",
            f"{f:,.0f} fits/s (rounds {b['batch_fits_per_s_range'][0]:,.0f}-{b['batch_fits_per_s_range'][1]:,.0f}; "
            f"1 thread {b['batch_1thread_fits_per_s']:,.0f}; the machine gave "
            + "/".join(f"{x:.2f}" for x in pc) + f"x on {b['threads']} threads in a compute-bound check)",
            f >= 50000, "" if f >= 50000 else f"missed by {50000 / f:.2f}x")
    if res.get("memory", {}).get("ml"):
        m = res["memory"]["ml"]
        if not m["maxrss_is_own"]:  # fall back on the per-process high-water mark
            m = dict(m, increase_bytes=m["hwm_increase_bytes"],
                     increase_ratio=m["hwm_increase_bytes"] / m["input_bytes"])
        add(f"peak memory of an N = {res['memory_n']:.0e} per-point fit <= 2x its inputs",
            f"+{m['increase_bytes'] / 1e6:.0f} MB over {m['input_bytes'] / 1e6:.0f} MB of inputs "
            f"= {m['increase_ratio']:.2f}x",
            m["increase_ratio"] <= 2.0, "" if m["increase_ratio"] <= 2.0 else
            f"missed by {m['increase_ratio'] / 2:.2f}x")
    it = res["import"]["sim3fit"]["median"]
    add("import sim3fit < 1 s", f"{it:.2f} s (median of {len(res['import']['sim3fit']['times'])})",
        it < 1.0, "" if it < 1.0 else f"missed by {it:.2f}x")
    w = res["first_call"].get("warm", {})
    stats = w.get("cache_stats", {})
    misses = sum(v["misses"] for v in stats.values()) if isinstance(stats, dict) else None
    ok = misses == 0 and w.get("ml_first", 99) < 1.0
    add("no recompilation after the first run (warm cache)",
        f"{misses} cache misses; first ml fit {w.get('ml_first', float('nan')) * 1e3:.0f} ms, "
        f"first batch {w.get('batch_first', float('nan')) * 1e3:.0f} ms after import",
        ok, "" if ok else "recompiled (was _kernels.py edited during the run?)")
    return rows


def fmt_t(t):
    if t < 1e-3:
        return f"{t * 1e6:.1f} µs"
    if t < 1:
        return f"{t * 1e3:.2f} ms"
    return f"{t:.2f} s"


def report(res):
    S = res["scaling"]
    ns = [n for n in S if isinstance(n, int)]
    L = []
    mode = "QUICK smoke run (not the reference results)" if res["config"]["quick"] else "full run"
    m = res["machine"]
    L.append(f"# sim3fit benchmarks — {mode}")
    L.append("")
    L.append(f"{res['date']}, `{res['command']}`, {res['wall_s']:.0f} s in all. Machine: "
             f"{m.get('cpu_model', '?')}, {m['cpu_count']} logical CPUs, {m.get('memory_gb', '?')} GB; "
             f"load average {res['loadavg_start'][0]:.2f} at the start, {res['loadavg_end'][0]:.2f} at "
             f"the end (a shared machine). sim3fit at commit {res['source'].get('commit')}"
             + (f" with local changes in {', '.join(res['source']['dirty_src'])}" if res['source'].get('dirty_src') else "")
             + f", `_kernels.py` sha1 {res['source'].get('kernels_sha1')}"
             + (" (the package's sources unchanged during the run)."
                if res['source'].get('sources_sha1') == res['source_end'].get('sources_sha1') else
                f" — **the library changed during the run** (at the end: commit {res['source_end'].get('commit')}, "
                f"kernels {res['source_end'].get('kernels_sha1')}, local changes {res['source_end'].get('dirty_src')})."))
    L.append("")
    L.append("## Targets")
    L.append("")
    L.append("| target | figure | status |")
    L.append("|---|---|---|")
    for t in res["targets"]:
        L.append(f"| {t['target']} | {t['figure']} | {'met' if t['met'] else '**missed**'}"
                 f"{' — ' + t['detail'] if t['detail'] else ''} |")
    L.append("")
    L.append("## Time per fit")
    L.append("")
    L.append("Median over interleaved rounds, with the min–max over the rounds below it. Random "
             f"problems from `sim3fit.problems` (noise {NOISE}, covariance condition {CONDITION:g}, per-point "
             "anisotropic covariances in both sets; the shared column draws its noise from one (3, 3) "
             "covariance per set).")
    L.append("")
    names = [k for k in METHODS if any(k in S[n]["timing"] for n in ns)]
    L.append("| N | " + " | ".join(METHODS[k] for k in names) + " |")
    L.append("|---:|" + "---:|" * len(names))
    for n in ns:
        cells = []
        for k in names:
            r = S[n]["timing"].get(k)
            cells.append("—" if r is None else
                         f"{fmt_t(r['median'])}<br><sub>{fmt_t(r['min'])}–{fmt_t(r['max'])}</sub>")
        L.append(f"| {n:.0e} | " + " | ".join(cells) + " |")
    L.append("")
    L.append("Ratio to numpy Umeyama (median of the per-round ratios; min–max below):")
    L.append("")
    L.append("| N | " + " | ".join(METHODS[k] for k in names if k != "umeyama") + " | ml iterations (per-point / shared) |")
    L.append("|---:|" + "---:|" * (len(names)))
    for n in ns:
        cells = []
        for k in names:
            if k == "umeyama":
                continue
            r = S[n]["timing"].get(k)
            cells.append("—" if r is None else
                         f"{r['ratio_median']:.2f}<br><sub>{r['ratio_min']:.2f}–{r['ratio_max']:.2f}</sub>")
        L.append(f"| {n:.0e} | " + " | ".join(cells) +
                 f" | {S[n]['ml_iterations']} / {S[n]['ml_shared_iterations']} |")
    L.append("")
    L.append("## scipy least_squares on the same ML cost")
    L.append("")
    L.append("`least_squares(method='trf', x_scale='jac')`, 2-point Jacobian, vectorised numpy residuals "
             "r_α = L_αᵀ e_α, started from Method 1 (computed inside the timed call). Its final cost "
             "½‖r‖² against sim3fit's J at the optimum:")
    L.append("")
    L.append("| N | least_squares | sim3fit ml | speed-up | J (least_squares) | J (sim3fit) | relative difference | nfev / njev |")
    L.append("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n in ns:
        if "lstsq" not in S[n]:
            continue
        ls = S[n]["lstsq"]
        r = S[n]["timing"]
        L.append(f"| {n:.0e} | {fmt_t(r['lstsq']['median'])} | {fmt_t(r['ml']['median'])} | "
                 f"{ls['speedup_of_ml']:.0f}x | {ls['cost']:.10g} | "
                 f"{S[n]['ml_cost']:.10g} | {ls['rel_cost_diff']:+.1e} | {ls['nfev']} / {ls['njev']} |")
    xs = [S[n]["lstsq"].get("x_scale_jac_over_default") for n in ns if "lstsq" in S[n]]
    xs = [x for x in xs if x is not None]
    if xs:
        L.append("")
        L.append(f"`x_scale='jac'` takes {min(xs):.2f}–{max(xs):.2f}x the time of the default "
                 "`x_scale=1` (measured at N ≤ 1e3), so it is used.")
    if "lstsq_1e5_predicted_s" in S:
        L.append(f"At N = 1e5 least_squares was predicted to take {S['lstsq_1e5_predicted_s']:.0f} s "
                 f"per fit: {'run' if S['lstsq_1e5_predicted_s'] < 60 else 'not run (> 60 s)'}.")
    L.append("")
    if "batch" in res:
        L.append("## Batch throughput")
        L.append("")
        L.append("`fit_similarity_batch` on B problems with per-point covariances (B, N, 3, 3), against "
                 "a Python loop of `fit_similarity` over the same problems.")
        L.append("")
        L.append("| N | B | batch, all threads | batch, 1 thread | Python loop | loop time for B | batch speed-up | max rel. cost diff |")
        L.append("|---:|---:|---:|---:|---:|---:|---:|---:|")
        for n, b in res["batch"].items():
            sub = (f" (on {b['loop_subset']} of them, extrapolated)" if b["loop_extrapolated"] else "")
            L.append(f"| {n} | {b['problems']} | {b['batch_fits_per_s']:,.0f} fits/s ({b['threads']} threads) | "
                     f"{b['batch_1thread_fits_per_s']:,.0f} fits/s | {b['loop_fits_per_s']:,.0f} fits/s{sub} | "
                     f"{b['loop_time_for_B_s']:.2f} s | {b['batch_fits_per_s'] / b['loop_fits_per_s']:.0f}x | "
                     f"{b['max_rel_cost_diff_batch_vs_loop']:.1e} |")
        L.append("")
    L.append("## Import, first call and the numba cache")
    L.append("")
    imp = res["import"]
    L.append(f"`import sim3fit` in a fresh interpreter: median {imp['sim3fit']['median']:.2f} s "
             f"(min {imp['sim3fit']['min']:.2f}, max {imp['sim3fit']['max']:.2f}); "
             f"`import numpy, scipy.spatial, numba` alone: {imp['numpy+scipy.spatial+numba']['median']:.2f} s.")
    L.append("")
    fc = res["first_call"]
    cols = [k for k in ("cold", "warm_1", "warm") if k in fc]
    lab = {"cold": "cold (empty NUMBA_CACHE_DIR)", "warm_1": "default cache, 1st process",
           "warm": "default cache, 2nd process (warm)"}
    L.append("| fresh process | " + " | ".join(lab[c] for c in cols) + " |")
    L.append("|---|" + "---:|" * len(cols))
    for key, label in (("import", "import sim3fit"), ("ml_first", "first ml fit (N = 100)"),
                       ("ml_second", "second ml fit"),
                       ("ml_threads_first", "first threaded ml fit (N = 20 000)"), ("ml_shared_first", "first ml fit, shared cov"),
                       ("isotropic_first", "first isotropic fit"), ("isotropic_second", "second isotropic fit"),
                       ("batch_first", "first batch (8 x N = 10)"), ("batch_second", "second batch")):
        L.append(f"| {label} | " + " | ".join(fmt_t(fc[c][key]) if key in fc[c] else "—" for c in cols) + " |")
    L.append("| numba cache hits / misses (" + ", ".join(next(iter(fc.values()))["cache_stats"]) + ") | " + " | ".join(
        ", ".join(f"{v['hits']}/{v['misses']}" for v in fc[c]["cache_stats"].values())
        if isinstance(fc[c]["cache_stats"], dict) else str(fc[c]["cache_stats"]) for c in cols) + " |")
    if "cold" not in fc:
        L.append("")
        L.append("(cold compile not measured in a quick run)")
    L.append("")
    if "memory" in res:
        L.append(f"## Peak memory at N = {res['memory_n']:.0e}")
        L.append("")
        L.append("Fresh subprocess: inputs loaded from .npy, a warm-up fit on 30 000 points, then "
                 "`ru_maxrss` before and after the fit (cross-checked with VmHWM of /proc/self/status). "
                 "The increase is what the fit itself allocates at its peak.")
        L.append("")
        L.append("| method | inputs | RSS before the fit | peak increase (ru_maxrss) | increase / inputs | peak increase (VmHWM) | time |")
        L.append("|---|---:|---:|---:|---:|---:|---:|")
        for k, r in res["memory"].items():
            if not isinstance(r, dict):
                continue
            own = "" if r["maxrss_is_own"] else " (ru_maxrss inherited from the parent!)"
            L.append(f"| {METHODS[k]} | {r['input_bytes'] / 1e6:.0f} MB | {r['rss_before_kb'] * 1024 / 1e6:.0f} MB | "
                     f"{r['increase_bytes'] / 1e6:.1f} MB{own} | {r['increase_ratio']:.2f}x | "
                     f"{r['hwm_increase_bytes'] / 1e6:.1f} MB | {fmt_t(r['time'])} |")
        L.append("")
    if "profile" in res:
        L.append("## Where the time of an ml fit goes")
        L.append("")
        L.append("Stages of the compiled pipeline timed one by one, interleaved in 9 rounds, the best "
                 "round of each (contention only adds time; this table is about intrinsic costs), "
                 "per-point covariances. \"implied passes\" = (serial K.fit_ml - checks - frame) / one "
                 "serial J/g/H pass (at N = 10 call overheads blur it); the wrapper is fit_similarity "
                 "minus the kernel it calls (serial below sim3fit.fit.THREADS_MIN_POINTS, threaded from "
                 "there), a difference of two timings.")
        L.append("")
        prof = {k: v for k, v in res["profile"].items() if isinstance(k, int)}
        keys = list(PROFILE_ROWS) + [k for row in prof.values() for k in row if k not in PROFILE_ROWS]
        keys = [k for i, k in enumerate(keys) if k not in keys[:i] and k != "errors"
                and any(k in r for r in prof.values())]
        L.append("| | " + " | ".join(f"N = {n:.0e}" for n in prof) + " |")
        L.append("|---|" + "---:|" * len(prof))
        for k in keys:
            cells = []
            for row in prof.values():
                v = row.get(k)
                cells.append("—" if v is None else (str(v) if isinstance(v, (int, str)) else
                             (f"{v:.1f}" if "passes" in k else fmt_t(v))))
            L.append(f"| {k} | " + " | ".join(cells) + " |")
        errs = [f"N = {n:.0e}: {e}" for n, row in prof.items() for e in row.get("errors", [])]
        if errs:
            L.append("")
            L.append("Left out (internal kernels changed): " + "; ".join(errs))
        iso = res["profile"].get("isotropic_1e5_tottime")
        if iso:
            L.append("")
            L.append(f"`method=\"isotropic\"` at N = 1e5 under cProfile ({iso['total_s']:.2f} s), top functions by own time: "
                     + "; ".join(f"`{t['function']}` {t['tottime_s']:.3f} s" for t in iso["top"][:5]) + ".")
        L.append("")
    L.append("## Environment")
    L.append("")
    v = res["versions"]
    L.append("Versions: " + ", ".join(f"{k} {x}" for k, x in v.items()) + ".")
    L.append("")
    th = res["threads"]
    L.append(f"Threads: numba {th['numba_num_threads']} threads (`numba.get_num_threads()`), threading "
             f"layer `{th['numba_threading_layer']}` (after a parallel call); environment "
             + ", ".join(f"{k}={x}" for k, x in th["env"].items()) + f"; threadpoolctl: {th['threadpoolctl']}. "
             + (f"sim3fit's single fits use numba's threads from {th['single_fit_parallel_from']:,} points on; "
                if th.get("single_fit_parallel_from") else "sim3fit's single fits are serial; ")
             + "the batch spreads its problems over numba's threads.")
    L.append("")
    pcs = [(k, res[k]) for k in ("parallel_start", "parallel_end") if k in res]
    if pcs:
        L.append("Cores actually available: a compute-bound numba `prange` loop ran "
                 + " and ".join(f"{pc['speedup']:.2f}x faster on {pc['threads']} threads than on 1 "
                                f"({'before the timings' if k == 'parallel_start' else 'after the batch'}, "
                                f"load average {pc['loadavg'][0]:.2f})" for k, pc in pcs)
                 + f" — {pcs[0][1]['threads']:.0f}x would mean the cores were free.")
        L.append("")
    return "\n".join(L) + "\n"


def plot(res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    S = res["scaling"]
    ns = [n for n in S if isinstance(n, int)]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 5))
    markers = dict(zip(METHODS, "osD^vx"))
    colors = dict(zip(METHODS, plt.rcParams["axes.prop_cycle"].by_key()["color"]))  # same in both panels
    for k, label in METHODS.items():
        xs = [n for n in ns if k in S[n]["timing"]]
        if not xs:
            continue
        med = np.array([S[n]["timing"][k]["median"] for n in xs])
        lo = np.array([S[n]["timing"][k]["min"] for n in xs])
        hi = np.array([S[n]["timing"][k]["max"] for n in xs])
        a1.errorbar(xs, med, yerr=[med - lo, hi - med], marker=markers[k], color=colors[k],
                    label=label, capsize=3)
        if k != "umeyama":
            rm = np.array([S[n]["timing"][k]["ratio_median"] for n in xs])
            rlo = np.array([S[n]["timing"][k]["ratio_min"] for n in xs])
            rhi = np.array([S[n]["timing"][k]["ratio_max"] for n in xs])
            a2.errorbar(xs, rm, yerr=[rm - rlo, rhi - rm], marker=markers[k], color=colors[k],
                        label=label, capsize=3)
    a1.set(xscale="log", yscale="log", xlabel="N (points)", ylabel="time per fit [s]",
           title="Time per fit (median, min–max over rounds)")
    a2.axhline(1.0, color="k", lw=0.8)
    a2.axhline(2.0, color="k", lw=0.8, ls="--", label="target: 2x Umeyama")
    a2.set(xscale="log", yscale="log", xlabel="N (points)", ylabel="time / numpy Umeyama time",
           title="Ratio to numpy Umeyama (per round)")
    for a in (a1, a2):
        a.grid(True, which="both", alpha=0.3)
    a1.legend(fontsize=8)
    a2.legend(fontsize=8)
    m = res["machine"]
    fig.suptitle(f"sim3fit benchmarks — {m.get('cpu_model', '?')}, {m['cpu_count']} CPUs"
                 + (" (quick run)" if res["config"]["quick"] else ""), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def update_readme(md):
    """Replace the results between the markers of benchmarks/README.md (full runs only)."""
    readme = HERE / "README.md"
    if not readme.exists():
        return
    text = readme.read_text()
    start, end = "<!-- results:start -->", "<!-- results:end -->"
    if start in text and end in text:
        head, rest = text.split(start, 1)
        _, tail = rest.split(end, 1)
        body = md.replace("\n# ", "\n### ").replace("\n## ", "\n#### ")
        body = "### " + body[2:] if body.startswith("# ") else body
        readme.write_text(f"{head}{start}\n{body}{end}{tail}")


def jsonable(x):
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return x


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(HERE / "results"), help="output directory")
    ap.add_argument("--quick", action="store_true", help="short smoke run (N <= 1e4, few rounds, no cold compile)")
    ap.add_argument("--seed", type=int, default=2011)
    ap.add_argument("--no-cold", action="store_true", help="skip the cold-cache compile (~2 min)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    warnings.simplefilter("ignore")  # GeometryWarnings etc. are not what is measured

    if args.quick:
        cfg = dict(quick=True, ns=[10, 100, 1000, 10**4], min_time=0.02, rounds_small=3, rounds_large=3,
                   ls_max=10**3, ls_allow_1e5=False, batch_B=1000, batch_rounds=3, loop_budget=0.5,
                   memory_n=10**5, import_repeats=2, cold=False)
    else:
        cfg = dict(quick=False, ns=[10, 100, 1000, 10**4, 10**5, 10**6], min_time=0.2, rounds_small=7,
                   rounds_large=5, ls_max=10**4, ls_allow_1e5=True, batch_B=10**4, batch_rounds=5,
                   loop_budget=3.0, memory_n=10**6, import_repeats=5, cold=not args.no_cold)

    res = {"date": time.strftime("%Y-%m-%d %H:%M %Z"),
           "command": "python benchmarks/run.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "config": cfg, "loadavg_start": os.getloadavg(), "machine": machine_info(),
           "source": source_state()}
    log(f"machine: {res['machine'].get('cpu_model')}, {res['machine']['cpu_count']} CPUs; "
        f"load {res['loadavg_start'][0]:.2f}")

    # fresh processes first: the warm run also (re)builds the package's cache for this process
    log("import time in fresh interpreters")
    res["import"] = import_times(cfg["import_repeats"])
    res["first_call"] = first_call(cfg["cold"])
    res["memory_n"] = cfg["memory_n"]
    res["memory"] = memory(cfg["memory_n"], args.seed, ("ml", "ml_shared", "isotropic", "umeyama"))
    res["versions"] = versions()
    res["parallel_start"] = parallel_check()

    res["scaling"] = scaling(cfg["ns"], cfg, args.seed)
    res["batch"] = batch_in_fresh_process(cfg["batch_B"], (10, 100), cfg, args.seed)
    res["threads"] = thread_info()  # after parallel calls: the threading layer is known
    res["parallel_end"] = parallel_check()
    log("profile of the ml pipeline")
    res["profile"] = profile((10, cfg["memory_n"] // 10, cfg["memory_n"]), args.seed)
    res["targets"] = targets(res)
    res["loadavg_end"] = os.getloadavg()
    res["source_end"] = source_state()
    res["wall_s"] = time.perf_counter() - T_START

    md = report(res)
    (out / "results.md").write_text(md)
    (out / "results.json").write_text(json.dumps(jsonable(res), indent=1))
    plot(res, out / "benchmarks.png")
    if not cfg["quick"] and out.resolve() == (HERE / "results").resolve():
        update_readme(md)
    log(f"done in {res['wall_s']:.0f} s: {out / 'results.md'}")
    for t in res["targets"]:
        log(f"{'met   ' if t['met'] else 'MISSED'} {t['target']}: {t['figure']}")


if __name__ == "__main__":
    main()
