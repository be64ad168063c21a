"""Time per single fit against N, side by side with the peers, on the same problems.

Contenders: sim3fit "ml" (per-point and shared covariances), "isotropic" (Method 1 with J and its
covariance), pycolmap.estimate_sim3d (COLMAP's Umeyama in C++: the compiled closed-form anchor),
a numpy Umeyama (the reference of the ratios), scikit-image, and scipy least_squares on the same
ML cost (N ≤ 10⁴; its J is compared with ours). Threads: sim3fit's default (all CPUs) and one.
"""

from __future__ import annotations

from tqdm import tqdm

import sim3fit
from common import (fmt_time, interleaved, least_squares_ml, problem, pycolmap_sim3d, ratio,
                    skimage_similarity, umeyama)

SIZES = (10, 100, 1_000, 10_000, 100_000, 1_000_000)


def contenders(n):
    src, dst, Vs, Vd = problem(n)
    _, _, Vs1, Vd1 = problem(n, shared=True)
    out = {
        "ml (per-point cov)": lambda: sim3fit.fit_similarity(src, dst, Vs, Vd),
        "ml (per-point cov, 1 thread)": lambda: sim3fit.fit_similarity(src, dst, Vs, Vd, threads=1),
        "ml (shared cov)": lambda: sim3fit.fit_similarity(src, dst, Vs1, Vd1),
        "isotropic (Method 1)": lambda: sim3fit.fit_similarity(src, dst, Vs, Vd, method="isotropic"),
        "numpy Umeyama": lambda: umeyama(src, dst),
    }
    colmap = pycolmap_sim3d()
    if colmap is not None:
        out["pycolmap estimate_sim3d"] = lambda: colmap(src, dst)
    sk = skimage_similarity()
    if sk is not None and n <= 100_000:
        out["scikit-image"] = lambda: sk(src, dst)
    if n <= 10_000:
        out["scipy least_squares (ML cost)"] = lambda: least_squares_ml(src, dst, Vs, Vd)
    return out, (src, dst, Vs, Vd)


def run(sizes=SIZES, rounds=7):
    rows = []
    for n in tqdm(sizes, desc="single fits", unit="N"):
        fns, data = contenders(n)
        slow = {k: v for k, v in fns.items() if k.startswith("scipy")}
        fast = {k: v for k, v in fns.items() if k not in slow}
        stats = interleaved(fast, rounds=rounds if n < 1_000_000 else 5)
        if slow:
            stats.update(interleaved({**slow, "numpy Umeyama": fast["numpy Umeyama"]}, rounds=3, min_seconds=0.0))
        fit = sim3fit.fit_similarity(*data)
        row = {"n": n, "iterations": fit.iterations, "converged": bool(fit.converged),
               "times": {k: {"median": v[0], "min": v[1], "max": v[2]} for k, v in stats.items()},
               "ratio_to_umeyama": {k: ratio(stats, k, "numpy Umeyama") for k in stats if k != "numpy Umeyama"}}
        if "pycolmap estimate_sim3d" in stats:
            row["ratio_to_pycolmap"] = {k: ratio(stats, k, "pycolmap estimate_sim3d") for k in stats
                                        if k.startswith(("ml", "isotropic"))}
        if "scipy least_squares (ML cost)" in fns:
            J_ls = least_squares_ml(*data)
            row["least_squares_cost_relative_difference"] = (J_ls - fit.cost) / fit.cost
        rows.append(row)
    return rows


def table(rows):
    names = list(rows[0]["times"])
    for r in rows:
        names += [k for k in r["times"] if k not in names]
    L = ["| N | " + " | ".join(names) + " |", "|---:|" + "---:|" * len(names)]
    for r in rows:
        cells = []
        for k in names:
            t = r["times"].get(k)
            cells.append("—" if t is None else f"{fmt_time(t['median'])}<br><sub>{fmt_time(t['min'])}–{fmt_time(t['max'])}</sub>")
        L.append(f"| {r['n']:.0e} | " + " | ".join(cells) + " |")
    L += ["", "Ratios (median of per-round ratios; min–max) to numpy Umeyama and to pycolmap:", "",
          "| N | contender | / Umeyama | / pycolmap |", "|---:|---|---:|---:|"]
    for r in rows:
        for k in names:
            if not k.startswith(("ml", "isotropic")) or k not in r["times"]:
                continue
            u = r["ratio_to_umeyama"][k]
            c = r.get("ratio_to_pycolmap", {}).get(k)
            cs = "—" if c is None else f"{c[0]:.2f} ({c[1]:.2f}–{c[2]:.2f})"
            L.append(f"| {r['n']:.0e} | {k} | {u[0]:.2f} ({u[1]:.2f}–{u[2]:.2f}) | {cs} |")
    return "\n".join(L)


if __name__ == "__main__":
    print(table(run()))
