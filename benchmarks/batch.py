"""Batch throughput: B problems of N = 10 in one fit_similarity_batch call, on 1 and 2 threads,
beside a Python loop over fit_similarity (the same problems)."""

from __future__ import annotations

import time

import numpy as np

import sim3fit
from common import interleaved, problem


def problems(B, n=10, seed=100):
    data = [problem(n, seed=seed + b) for b in range(B)]
    return tuple(np.stack([d[k] for d in data]) for k in range(4))


def run(B=20_000, rounds=5):
    src, dst, Vs, Vd = problems(B)
    threads = sim3fit.get_num_threads()
    loop_n = 2_000
    stats = interleaved({
        f"batch, {threads} threads": lambda: sim3fit.fit_similarity_batch(src, dst, Vs, Vd),
        "batch, 1 thread": lambda: sim3fit.fit_similarity_batch(src, dst, Vs, Vd, threads=1),
        f"loop of fit_similarity ({loop_n})": lambda: [sim3fit.fit_similarity(src[b], dst[b], Vs[b], Vd[b])
                                                       for b in range(loop_n)],
    }, rounds=rounds, min_seconds=0.0)
    out = {"B": B, "n": 10, "threads": threads}
    for name, (med, lo, hi, _) in stats.items():
        count = loop_n if name.startswith("loop") else B
        out[name] = {"fits_per_second": count / med, "min": count / hi, "max": count / lo}
    res = sim3fit.fit_similarity_batch(src, dst, Vs, Vd)
    out["converged"] = int(res.converged.sum())
    return out


def peak_memory(n=1_000_000):
    """Peak resident memory added by one N = 10⁶ per-point fit, against the size of its inputs
    (run in a fresh process by run.py, so that the peak is this fit's)."""
    import resource

    src, dst, Vs, Vd = problem(n)
    inputs = sum(a.nbytes for a in (src, dst, Vs, Vd))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    t0 = time.perf_counter()
    sim3fit.fit_similarity(src, dst, Vs, Vd)
    seconds = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {"inputs_mb": inputs / 1e6, "added_peak_mb": max(after - before, 0) / 1e6, "seconds": seconds}


if __name__ == "__main__":
    print(run())
