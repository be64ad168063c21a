"""The paper's experiments: Table 2 (§7, GPS data of Table 1); Fig. 1 and Fig. 2 (§6) live in
:mod:`sim3fit.experiments.montecarlo`."""

from __future__ import annotations

import json
from importlib import resources

import numpy as np

from ..fit import fit_similarity
from ..io import read_points_csv
from ..transform import Similarity

__all__ = ["gps_data", "paper_table2", "table2", "format_table2", "TABLE2_NOTES"]

_METHOD_LABELS = {"isotropic": "Method 1", "ml-rotation": "Method 2", "ml": "Method 3"}

TABLE2_NOTES = (
    "Method 1 reproduces the printed column; the 8th decimal of t is at the rounding noise of float64 "
    "for this geometry (the stations are nearly coplanar, so R, and t = r'_c - sRr_c with |r_c| = "
    "6.4e6 m, amplify rounding by ~4000): recomputed in 40-digit arithmetic from the float64 inputs, "
    "t = (-199.86035620, 42.52530292, 143.65787064), and from the exact decimal inputs of Table 1 "
    "t moves by 2.3e-6 m. The printed l3 = -0.25684003 is an erratum for -0.35684003 (unit axis).",
    "Method 2's printed t2 = -85.279 has the wrong sign (erratum; the data give +85.279). Its t "
    "differs from the printed one by up to 9e-7 m, within t's float64 resolution for these data "
    "(one ulp of one input coordinate moves t by up to 7.8e-6 m): the centroid is the exactly "
    "rounded one; the plain float64 mean, one ulp off, gives the printed digits.",
    "Method 3: our result is a verified minimum of J (9) (zero gradient, no lower J found by an "
    "independent optimiser in the tests). The printed column differs from it by much less than one "
    "standard error in every parameter; the printed ∂J/∂s (20) lacks the term from W's dependence "
    "on s and LM on raw ECEF coordinates stalls (see docs/gps.md), which explains a slightly different stop.",
    "Goodness of fit: 2J is far above its chi-square expectation (dof = 8), so with the covariances "
    "as given the similarity does not explain the motion (p ≈ 0): either the covariances are too "
    "optimistic by the factor ε̂, or the ground deformed — the question the geodesists ask. The "
    "a-posteriori standard errors (scaled by ε̂) are the ones to use.",
)


def gps_data():
    """The paper's Table 1 with its covariances: (src, dst) PointSets, 1997-10 -> 1998-03 (metres)."""
    base = resources.files("sim3fit.experiments") / "data"
    with resources.as_file(base / "istanbul_1997.csv") as p1, resources.as_file(base / "istanbul_1998.csv") as p2:
        return read_points_csv(p1), read_points_csv(p2)


def paper_table2():
    """The printed Table 2 (with the list of its errata), as a dict."""
    text = (resources.files("sim3fit.experiments") / "data" / "table2_paper.json").read_text()
    return json.loads(text)


def _paper_corrected(paper):
    cols = json.loads(json.dumps(paper["columns"]))
    for key, fix in paper["errata"].items():
        method, field = key.split(".")
        name, idx = field.split("[")
        cols[method][name][int(idx.rstrip("]"))] = fix["corrected"]
    return cols


def _paper_transform(col):
    axis = np.asarray(col["l"], dtype=float)
    axis = axis / np.linalg.norm(axis)
    return Similarity.from_rotvec(np.radians(col["angle_deg"]) * axis, col["t"], col["s"])


def table2(methods=("isotropic", "ml-rotation", "ml")):
    """Fit the GPS data with each method and compare with the printed Table 2.

    Returns a JSON-ready dict: for each method our estimate (t, s, axis, angle in degrees, J, ε̂,
    standard errors, χ² p-value, ...), the printed column (errata corrected, and as printed), the
    differences, and their size in our standard errors."""
    src, dst = gps_data()
    paper = paper_table2()
    corrected = _paper_corrected(paper)
    out = {"data": "Table 1 (5 GPS stations near Istanbul, 1997-10 -> 1998-03), ECEF metres",
           "methods": {}, "notes": list(TABLE2_NOTES)}
    for method in methods:
        try:
            f = fit_similarity(src.points, dst.points, src.cov, dst.cov, method=method)
        except NotImplementedError as exc:
            out["methods"][method] = {"label": _METHOD_LABELS[method], "unavailable": str(exc)}
            continue
        axis, angle = f.axis_angle
        se = f.std_errors
        col = corrected[method]
        ref = _paper_transform(col)
        d_omega = Similarity(f.R @ ref.R.T, np.zeros(3)).rotvec  # left difference, radians
        # Per parameter only: a joint (Mahalanobis) distance would be dominated by the rounding of
        # the printed s (1e-8 moves a station by 6 cm at 6.4e6 m) along the near-singular t–ω direction.
        delta = np.concatenate([d_omega, f.t - ref.t, [f.s - ref.s]])
        out["methods"][method] = {
            "label": _METHOD_LABELS[method],
            "t": f.t.tolist(), "s": f.s, "axis": axis.tolist(), "angle_deg": float(np.degrees(angle)),
            "cost": f.cost, "dof": f.dof, "noise_level": f.noise_level, "p_value": f.p_value,
            "std_errors": {"omega_deg": np.degrees(se[:3]).tolist(), "t": se[3:6].tolist(), "s": float(se[6])},
            "std_errors_apriori": {
                "omega_deg": np.degrees(np.sqrt(np.diag(f.covariance_apriori)[:3])).tolist(),
                "t": np.sqrt(np.diag(f.covariance_apriori)[3:6]).tolist(),
                "s": float(np.sqrt(f.covariance_apriori[6, 6]))},
            "iterations": f.iterations, "converged": f.converged, "message": f.message,
            "paper": col, "paper_as_printed": paper["columns"][method],
            "difference": {"t": (f.t - ref.t).tolist(), "s": f.s - ref.s,
                           "rotation_deg": float(np.degrees(np.linalg.norm(d_omega)))},
            "difference_in_std_errors": (np.abs(delta) / se).tolist(),
        }
    return out


def format_table2(result) -> str:
    """A readable side-by-side table of table2()'s result."""
    methods = [m for m in result["methods"] if "unavailable" not in result["methods"][m]]
    lines = [f"Table 2 reproduced — {result['data']}", ""]
    head = f"{'':>10}" + "".join(f"{result['methods'][m]['label'] + ' (ours)':>19}{'paper':>15}" for m in methods)
    lines.append(head)

    def row(name, ours, theirs, fmt="{:.8f}"):
        cells = "".join(f"{fmt.format(o):>19}{fmt.format(p):>15}" for o, p in zip(ours, theirs))
        lines.append(f"{name:>10}" + cells)

    R = result["methods"]
    for i in range(3):
        row(f"t{i + 1} [m]", [R[m]["t"][i] for m in methods], [R[m]["paper"]["t"][i] for m in methods])
    row("s", [R[m]["s"] for m in methods], [R[m]["paper"]["s"] for m in methods])
    for i in range(3):
        row(f"l{i + 1}", [R[m]["axis"][i] for m in methods], [R[m]["paper"]["l"][i] for m in methods])
    row("Ω [deg]", [R[m]["angle_deg"] for m in methods], [R[m]["paper"]["angle_deg"] for m in methods])
    lines.append("")
    lines.append(f"{'':>10}" + "".join(f"{R[m]['label']:>19}{'':>15}" for m in methods))

    def stat(name, values, fmt):
        lines.append(f"{name:>10}" + "".join(f"{fmt.format(v):>19}{'':>15}" for v in values))

    stat("J", [R[m]["cost"] for m in methods], "{:.6g}")
    stat("ε̂", [R[m]["noise_level"] for m in methods], "{:.4g}")
    stat("χ² p", [R[m]["p_value"] for m in methods], "{:.3g}")
    for i in range(3):
        stat(f"se t{i + 1}", [R[m]["std_errors"]["t"][i] for m in methods], "{:.4g}")
    stat("se s", [R[m]["std_errors"]["s"] for m in methods], "{:.3g}")
    for i in range(3):
        stat(f"se ω{i + 1} °", [R[m]["std_errors"]["omega_deg"][i] for m in methods], "{:.3g}")
    stat("Δ/se max", [max(R[m]["difference_in_std_errors"]) for m in methods], "{:.3g}")
    stat("iters", [R[m]["iterations"] for m in methods], "{}")
    stat("converged", [R[m]["converged"] for m in methods], "{}")
    missing = [m for m in result["methods"] if "unavailable" in result["methods"][m]]
    for m in missing:
        lines.append(f"{result['methods'][m]['label']}: not computed ({result['methods'][m]['unavailable']})")
    lines.append("")
    lines.append("Paper columns with the errata of Table 2 corrected; 'se' are a-posteriori standard "
                 "errors (ε̂²·H⁻¹); Δ/se max is the largest difference from the paper in our standard errors.")
    for note in result["notes"]:
        lines.append("* " + note)
    return "\n".join(lines)
