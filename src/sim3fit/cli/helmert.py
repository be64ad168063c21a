"""``sim3fit helmert A B``: the Helmert (or Molodensky–Badekas) transformation from station
coordinates A to B — two SINEX files or two CSV files — in geodesists' units, with its PROJ
string and the stations' residuals in east/north/up (docs/geodesy.md)."""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np

from ..results import no_p_value_note
from ._common import add_reader_options

_EPILOG = """\
Inputs: two SINEX files (plain or .gz; SOLUTION/ESTIMATE STAX/STAY/STAZ with SOLUTION/MATRIX_ESTIMATE,
stations paired by site code and point code; covariances in m² by the format, with their
correlations across stations), or two CSV files as 'sim3fit fit' reads them (x, y, z in metres,
ECEF; optional id column and cxx,cxy,cxz,cyy,cyz,czz). The kind is found from the contents
(--format to say it). CSV covariance columns must be given a unit: --cov-unit m2, cm2, mm2 or a
factor to m² (e.g. 1e-8); a wrong unit changes the χ² test and the a-priori errors by that factor.

The model is B ≈ s·R·A + t, the maximum-likelihood fit with the covariances of both files; the
parameters are printed as PROJ applies them, X_B = T + (1 + s·10⁻⁶)·M·X_A (tx, ty, tz in m,
rx, ry, rz in arc-seconds, s in ppm), with standard errors in mm, mas and ppb (a posteriori,
scaled by the estimated noise level ε̂, unless --apriori). --centroid adds the same
transformation referred to the centroid P of A's stations (Molodensky–Badekas, PROJ's
+proj=molobadekas, P rounded to 1 mm): X_B = T_P + P + (1 + s·10⁻⁶)·M·(X_A − P), whose
translation is not correlated with the rotation as t about the geocentre is. The residuals
e = B − (s·R·A + t) are given per station in its local east/north/up frame, in mm.

exit status: 0 success, 1 no convergence or degenerate geometry, 2 bad input
"""

_FORMATS = ("auto", "sinex", "csv")


def add_helmert_parser(sub):
    """Register the ``helmert`` sub-command on an argparse sub-parsers object."""

    h = sub.add_parser("helmert", help="Helmert parameters between two station solutions (SINEX or CSV)",
                       description="Estimate the 7-parameter Helmert transformation B ≈ s·R·A + t between two "
                       "station solutions, print it in geodesists' units with its PROJ string and the "
                       "stations' residuals in east/north/up.",
                       epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    h.add_argument("a", metavar="A", help="the source solution (SINEX or CSV), ECEF metres")
    h.add_argument("b", metavar="B", help="the destination solution (SINEX or CSV), ECEF metres")
    h.add_argument("--convention", choices=["position_vector", "coordinate_frame"], required=True,
                   help="the rotation convention of the printed parameters and the PROJ string (required, as "
                   "in PROJ: the two differ in the sign of the rotations)")
    mode = h.add_mutually_exclusive_group()
    mode.add_argument("--exact", dest="exact", action="store_true", default=True,
                      help="exact rotation angles, PROJ's +exact (the default: the estimate is a rotation)")
    mode.add_argument("--small-angle", dest="exact", action="store_false",
                      help="PROJ's default small-angle matrix I ± [r]× (the note says how far it moves the stations)")
    h.add_argument("--parameters", choices=["similarity", "rigid", "translation"], default="similarity",
                   help="what to estimate: similarity (7: rotation, translation, scale; default), rigid (6: s = 1), "
                   "translation (3: R = I, s = 1)")
    h.add_argument("--centroid", action="store_true",
                   help="also give the Molodensky–Badekas form about the centroid of A's stations")
    h.add_argument("--apriori", action="store_true",
                   help="standard errors from the covariances as given (absolute), not scaled by ε̂")
    h.add_argument("--ellipsoid", choices=["GRS80", "WGS84"], default="GRS80",
                   help="ellipsoid of the east/north/up frames (default GRS80)")
    h.add_argument("--cov-unit", default=None, metavar="UNIT",
                   help="CSV only: the unit of the covariance columns, m2, cm2, mm2 or a factor to m² (required "
                   "when a CSV file has covariance columns; SINEX is in m²)")
    h.add_argument("--format", choices=_FORMATS, default="auto", help="the files' kind (default auto)")
    h.add_argument("--allow-unmatched", action="store_true",
                   help="fit the stations found in both files and list the others (default: an error)")
    h.add_argument("--allow-no-matrix", action="store_true",
                   help="SINEX only: a file without SOLUTION/MATRIX_ESTIMATE is read with the standard deviations of "
                   "SOLUTION/ESTIMATE alone, without correlations (default: an error)")
    h.add_argument("--station-blocks", action="store_true",
                   help="SINEX only: fit with each station's own 3×3 covariance block, dropping the correlations "
                   "between stations; this gives the per-station outlier test (p(tau)), which the full (3N, 3N) "
                   "covariance does not have")
    h.add_argument("--rates", action="store_true",
                   help="the 14-parameter transformation with rates, from the positions and velocities of two SINEX "
                   "files with their full covariances (docs/geodesy.md, 'Time-dependent datums')")
    h.add_argument("--epoch", default=None, metavar="YEAR",
                   help="with --rates: the reference epoch t_epoch, a decimal year such as 2010.0 (default: the epoch "
                   "at which the parameters are least correlated with their rates)")
    h.add_argument("--json", action="store_true", help="print the result as JSON")
    add_reader_options(h)
    return h


# --- input -------------------------------------------------------------------------------------------

def _looks_like_ssc(path):
    """True for a text (or gzip) whose first lines name the positions' epoch as ITRF's SSC files do."""
    import gzip

    try:
        with open(path, "rb") as f:
            head = f.read(4096)
        if head[:2] == b"\x1f\x8b":
            with gzip.open(path, "rb") as f:
                head = f.read(4096)
    except (OSError, EOFError):
        return False
    return b"STATION POSITIONS AT EPOCH" in head.upper()


def _looks_like_sinex(path):
    """True for a gzip file or a text whose first non-blank line starts with %=SNX."""
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return False  # the CSV reader says what is wrong with the path
    if head[:2] == b"\x1f\x8b":
        return True
    return head.lstrip(b"\xef\xbb\xbf \t\r\n").startswith(b"%=SNX")


class _Input:
    """The paired stations of A and B: points, covariances (per station or (3N, 3N)), ids, notes."""

    def __init__(self, args):
        for path in (args.a, args.b):
            if _looks_like_ssc(path):
                raise ValueError(f"{path} is an IERS/ITRF SSC file (positions and velocities): give --rates for the "
                                 "14-parameter transformation between two of them")
        if args.format == "auto":
            kinds = ["sinex" if _looks_like_sinex(p) else "csv" for p in (args.a, args.b)]
            if kinds[0] != kinds[1]:
                raise ValueError(f"{args.a} is a {kinds[0].upper()} file and {args.b} a {kinds[1].upper()} file: "
                                 "give two of the same kind (--format to say which)")
            self.kind = kinds[0]
        else:
            self.kind = args.format
        self.notes = []
        self.warnings = []
        if self.kind == "sinex":
            self._sinex(args)
        else:
            self._csv(args)
        n = len(self.src)
        if n < 3:
            raise ValueError(f"{args.a} and {args.b} have {n} station(s) in common; at least 3 are needed")
        for path, points in ((args.a, self.src), (args.b, self.dst)):
            radius = np.linalg.norm(points, axis=1)
            if radius.min() < 6.0e6:
                k = int(np.argmin(radius))
                name = self.ids[k] if self.ids is not None else f"on row {k + 1}"
                raise ValueError(f"{path}: station {name} is {radius[k]:.6g} m from the geocentre: sim3fit helmert "
                                 "takes geocentric (ECEF) coordinates in metres (for other data use sim3fit fit)")

    def _sinex(self, args):
        from ..geodesy.sinex import SinexWarning, diagonal_blocks, match_sinex, read_sinex

        if args.cov_unit is not None:
            raise ValueError("--cov-unit is for CSV files: SINEX covariances are in m² by the format")
        if args.delimiter != "auto" or args.id_column is not None:
            raise ValueError("--delimiter and --id-column are for CSV files; SINEX stations are paired by site")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SinexWarning)  # reported from ..warnings, once
            a = read_sinex(args.a, allow_no_matrix=args.allow_no_matrix)
            b = read_sinex(args.b, allow_no_matrix=args.allow_no_matrix)
        self.warnings += list(a.warnings) + list(b.warnings)
        self.src, self.src_cov, self.dst, self.dst_cov, ids, self.unmatched = match_sinex(
            a, b, allow_unmatched=args.allow_unmatched)
        self.ids = list(ids)
        self.covariances = "SINEX (3N, 3N), m², correlated across stations"
        if args.station_blocks:
            self.src_cov, self.dst_cov = diagonal_blocks(self.src_cov), diagonal_blocks(self.dst_cov)
            self.covariances = "SINEX, each station's 3×3 block (m²; the correlations between stations dropped)"
        self.pairing = "by site"
        self.real_covariances = True

    def _csv(self, args):
        from ..io import cov_unit_factor, id_column_argument, pair_rows, read_points_csv, with_cov_unit

        id_column_argument(args.id_column, "--id-column")
        for flag, given in (("--allow-no-matrix", args.allow_no_matrix), ("--station-blocks", args.station_blocks)):
            if given:
                raise ValueError(f"{flag} is for SINEX files; CSV covariances are per station already")
        factor = None if args.cov_unit is None else cov_unit_factor(args.cov_unit, "--cov-unit")
        a, b = (read_points_csv(p, delimiter=args.delimiter, id_column=args.id_column) for p in (args.a, args.b))
        with_cov = [ps.source for ps in (a, b) if ps.cov is not None]
        if len(with_cov) == 1:
            lacks = b.source if a.cov is not None else a.source
            raise ValueError(f"{with_cov[0]} has covariance columns but {lacks} has none: give both files covariances "
                             "(or neither: equal isotropic noise)")
        if with_cov and args.cov_unit is None:
            raise ValueError(f"{with_cov[0]} has covariance columns: give their unit with --cov-unit m2, cm2, mm2 or a "
                             "factor to m² (the coordinates are metres); a wrong unit changes the χ² test and the "
                             "a-priori standard errors by its factor")
        if with_cov:
            a, b = with_cov_unit(a, factor), with_cov_unit(b, factor)
        elif args.cov_unit is not None:
            raise ValueError(f"--cov-unit {args.cov_unit}: neither {a.source} nor {b.source} has covariance columns")
        rows_a, rows_b, ids, self.unmatched = pair_rows(a, b, args.allow_unmatched)
        self.src, self.dst = a.points[rows_a], b.points[rows_b]
        self.ids = list(ids) if ids is not None else None
        self.pairing = "by id" if ids is not None else "by row order"
        self.real_covariances = bool(with_cov)
        if with_cov:
            self.src_cov, self.dst_cov = a.cov[rows_a], b.cov[rows_b]
            self.covariances = f"CSV per station, given in {args.cov_unit}" + ("" if factor == 1.0 else ", converted to m²")
        else:
            self.src_cov = self.dst_cov = None
            self.covariances = "none in either file: the identity for every station (equal isotropic noise)"
            self.notes.append(no_p_value_note("no covariances in either file: every station was given the "
                                              "identity (equal isotropic noise)"))
        for ps in (a, b):
            if ps.ignored_columns:
                self.notes.append(f"{ps.source}: ignored column(s) {', '.join(map(repr, ps.ignored_columns))}")


# --- the command -------------------------------------------------------------------------------------

def _small_angle_note(estimate, fit, points):
    """How far PROJ's small-angle matrix moves the stations against the estimate (a note), or None."""
    p = estimate.parameters
    if p.exact or not p.rotation_arcsec.any():
        return None
    shift = float(np.linalg.norm(p.apply(points) - fit.transform.apply(points), axis=1).max())
    where = "the geocentre" if p.reference_point is None else "the centroid"
    return (f"small-angle mode about {where}: PROJ's matrix I ± [r]× moves the stations by up to {1e3 * shift:.3g} mm "
            "against the estimated rotation (docs/helmert.md)")


def _chi2_sentence(fit):
    if fit.p_value < 0.05:
        return (f"the χ² test rejects the transformation at 5%: either the covariances are too optimistic by "
                f"ε̂ = {fit.noise_level:.3g}, or the stations moved against each other (deformation; see the "
                "residuals)")
    return "the χ² test accepts the transformation at 5%: no deformation beyond the noise of the covariances"


def run_helmert(args, out):
    """Run ``sim3fit helmert``; returns the exit code (errors raise ValueError / GeometryError)."""
    from ..fit import fit_similarity
    from ..geodesy.enu import enu_residuals

    if args.rates:
        return run_helmert_rates(args, out)
    if args.epoch is not None:
        raise ValueError("--epoch is the reference epoch of --rates; give --rates with it")
    inp = _Input(args)
    for w in inp.warnings:
        print(f"sim3fit: warning: {w}", file=sys.stderr)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # reported from fit.warnings below
        fit = fit_similarity(inp.src, inp.dst, inp.src_cov, inp.dst_cov, parameters=args.parameters)
    for w in fit.warnings:
        print(f"sim3fit: warning: {w}", file=sys.stderr)
    if not np.all(np.isfinite(fit.covariance)):
        print(f"sim3fit: the fit did not converge: {fit.message}", file=sys.stderr)
        return 1
    est = fit.helmert(convention=args.convention, exact=args.exact, apriori=args.apriori)
    mb = None
    if args.centroid:
        centroid = np.round(inp.src.mean(axis=0), 3)  # 1 mm: a readable P; T_P is exact for any P
        mb = fit.helmert(convention=args.convention, exact=args.exact, apriori=args.apriori, reference_point=centroid)
    notes = list(inp.notes)
    notes += [n for n in (_small_angle_note(e, fit, inp.src) for e in (est, mb) if e is not None) if n]
    res = enu_residuals(fit, inp.src, inp.dst, inp.src_cov, inp.dst_cov, ids=inp.ids, ellipsoid=args.ellipsoid)
    res, note = _with_outlier_test(fit, inp, res)
    if note:
        notes.append(note)
    if args.json:
        out.write(json.dumps(_to_dict(args, inp, fit, est, mb, res, notes), indent=2) + "\n")
    else:
        out.write(_report(args, inp, fit, est, mb, res, notes))
    if not fit.converged:
        print(f"sim3fit: the fit did not converge: {fit.message}", file=sys.stderr)
        return 1
    return 0


def _with_outlier_test(fit, inp, res):
    """The station table with Pope's τ-test of each station (ε estimated by the fit's ε̂; the
    residual's covariance accounts for the estimated parameters: docs/outliers.md) as its p-value
    column, and a note; where the test does not apply (a translation-only fit, (3N, 3N)
    covariances, dof ≤ 3) the table as it is and a note saying why."""
    import dataclasses

    if inp.src_cov is not None and np.ndim(inp.src_cov) == 2 and np.shape(inp.src_cov)[0] > 3:
        return res, ("no per-station outlier test (p(tau)): it takes each station's own covariance, and the SINEX "
                     "covariance correlates the stations; --station-blocks fits with each station's 3×3 block "
                     "(dropping the correlations between stations) and gives the test")
    if fit.parameters == "translation":
        return res, ("no per-station outlier test (p(tau)): it is for the similarity and the rigid fit; "
                     "--parameters similarity or rigid gives it")
    if fit.dof <= 3:
        return res, (f"no per-station outlier test (p(tau)): it needs more than 3 degrees of freedom, and "
                     f"{fit.n_points} stations give dof = {fit.dof}; more common stations give it")
    try:
        test = fit.diagnostics(inp.src, inp.dst, inp.src_cov, inp.dst_cov).tau_test(alpha=0.05)
    except ValueError as exc:
        return res, f"no per-station outlier test: {exc}"
    worst = int(np.argmin(test.p_value))
    name = res.ids[worst] if res.ids is not None else f"row {worst + 1}"
    verdict = (f"station {name} is rejected (p = {test.p_value[worst]:.3g} < 0.05)" if test.rejected.any()
               else "no station is rejected at 0.05")
    return (dataclasses.replace(res, outlier_test=test.p_value, outlier_test_name="p(tau)"),
            f"p(tau): Pope's tau-test of each station, the fit's own noise level; {verdict}")


_KINDS = {"similarity": "similarity (7 parameters)", "rigid": "rigid (6 parameters, s = 1)",
          "translation": "translation only (3 parameters, R = I, s = 1)"}


def _report(args, inp, fit, est, mb, res, notes):
    names = [Path(p).name for p in (args.a, args.b)]
    lines = [f"{names[0]} -> {names[1]}: {inp.kind.upper()}, {fit.n_points} stations matched {inp.pairing}"
             + (f" ({len(inp.unmatched)} unmatched)" if inp.unmatched else ""),
             f"covariances: {inp.covariances}",
             f"estimated:   {_KINDS[fit.parameters]}, B ≈ s·R·A + t by maximum likelihood; {fit.message}",
             f"J = {fit.cost:.6g}   2J = {2 * fit.cost:.6g}   dof = {fit.dof}   ε̂ = {fit.noise_level:.4g}"
             + (f"   χ² p-value = {fit.p_value:.3g}" if inp.real_covariances else ""), ""]
    if inp.real_covariances:
        lines[-1:] = [_chi2_sentence(fit), ""]
    lines += [str(est), ""]
    if mb is not None:
        lines += [str(mb), ""]
    lines.append(f"residuals e = B − (s·R·A + t) in east/north/up ({args.ellipsoid}), mm"
                 + ("; σ, χ²_h (2 dof) and z_up given the transformation:" if inp.real_covariances else ":"))
    lines.append(res.table())
    lines += [f"note: {n}" for n in notes]
    return "\n".join(lines) + "\n"


def _to_dict(args, inp, fit, est, mb, res, notes):
    d = fit.to_dict()
    fit_keys = ("cost", "dof", "noise_level", "p_value", "iterations", "converged", "message", "warnings",
                "parameters", "R", "t", "s", "covariance", "parameter_names")
    fit_part = {k: d[k] for k in fit_keys}
    if not inp.real_covariances:
        fit_part["p_value"] = None
    return {"a": args.a, "b": args.b, "format": inp.kind, "n_stations": fit.n_points, "ids": inp.ids,
            "unmatched": inp.unmatched, "pairing": inp.pairing, "covariances": inp.covariances,
            "cov_unit": args.cov_unit, "convention": args.convention, "exact": args.exact,
            "apriori": args.apriori, "fit": fit_part, "helmert": est.to_dict(),
            "molodensky_badekas": mb.to_dict() if mb is not None else None, "residuals": res.to_dict(),
            "notes": notes}


# --- the 14-parameter transformation: --rates ---------------------------------------------------------

def _epoch_argument(text):
    from .._numbers import parse_number

    if text is None:
        return None
    value = parse_number(text.strip(), nonfinite=False)
    if value is None or not 1000.0 <= value <= 3000.0:
        raise ValueError(f"--epoch must be a decimal year such as 2010.0, got {text!r}")
    return value


def run_helmert_rates(args, out):
    """``sim3fit helmert A B --rates``: fit_helmert_rates on two SINEX files with velocities or SSC files."""
    from ..geodesy.epochs import pair_stations
    from ..geodesy.rates import HELMERT14_NAMES, fit_helmert_rates
    from ..geodesy.sinex import SinexWarning, read_sinex
    from ..geodesy.ssc import SscWarning, read_ssc

    for flag, given in (("--centroid", args.centroid), ("--station-blocks", args.station_blocks),
                        ("--cov-unit", args.cov_unit is not None), ("--id-column", args.id_column is not None),
                        ("--delimiter", args.delimiter != "auto")):
        if given:
            raise ValueError(f"{flag} is not for --rates, which takes two SINEX files with velocities or SSC files")
    kinds = []
    for path in (args.a, args.b):
        kind = "ssc" if _looks_like_ssc(path) else "sinex" if _looks_like_sinex(path) else None
        if args.format == "csv" or kind is None or (args.format == "sinex" and kind != "sinex"):
            raise ValueError(f"{path}: --rates takes SINEX files (with VELX, VELY, VELZ) or IERS/ITRF SSC files; this "
                             "is neither")
        kinds.append(kind)
    fmt = kinds[0] if kinds[0] == kinds[1] else "+".join(kinds)
    epoch = _epoch_argument(args.epoch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SinexWarning)  # reported below, once
        warnings.simplefilter("ignore", SscWarning)
        if args.allow_no_matrix and "ssc" in kinds:
            raise ValueError("--allow-no-matrix is for SINEX files; SSC files give sigmas, no matrix")
        a, b = ((read_sinex(path, allow_no_matrix=args.allow_no_matrix) if kind == "sinex" else read_ssc(path))
                for path, kind in zip((args.a, args.b), kinds))
    for w in list(a.warnings) + list(b.warnings):
        print(f"sim3fit: warning: {w}", file=sys.stderr)
    sa, sb, ids, unmatched = pair_stations(a, b, allow_unmatched=args.allow_unmatched)
    est = fit_helmert_rates(sa, sb, convention=args.convention, t_epoch=epoch, parameters=args.parameters,
                            exact=args.exact)
    factor = 1.0 if args.apriori else float(np.sqrt(est.variance_factor))
    if args.json:
        d = est.to_dict()
        for name in HELMERT14_NAMES:
            d["helmert"][f"sigma_{name}"] *= factor
        d = {"a": args.a, "b": args.b, "format": fmt,
             "n_stations": len(ids), "ids": list(ids),
             "unmatched": unmatched,
             "pairing": ("by site and point code" if kinds == ["sinex", "sinex"] else "by site id and DOMES number"
                         if kinds == ["ssc", "ssc"] else "by site code") + "; solutions by validity interval or number",
             "convention": args.convention, "exact": args.exact, "apriori": args.apriori, "rates": True, **d}
        out.write(json.dumps(d, indent=2) + "\n")
    else:
        out.write(_rates_report(args, est, ids, unmatched, factor, fmt))
    if not est.converged:
        print(f"sim3fit: the fit did not converge: {est.message}", file=sys.stderr)
        return 1
    return 0


def _rates_report(args, est, ids, unmatched, factor, kind):
    from ..geodesy.rates import HELMERT14_ERROR_UNITS, HELMERT14_NAMES, HELMERT14_UNITS

    names = [Path(p).name for p in (args.a, args.b)]
    p = est.parameters
    chi2 = 2 * est.cost
    from scipy import stats

    pval = float(stats.chi2.sf(chi2, est.dof))
    lines = [f"{names[0]} -> {names[1]}: {kind.upper()}, {len(ids)} stations with velocities"
             + (f" ({len(unmatched)} unmatched)" if unmatched else ""),
             f"estimated: {len(est.estimated)} of the 14 parameters at t_epoch = {p.t_epoch:.4f}"
             + (" (given)" if args.epoch is not None else " (the epoch least correlating them with their rates)")
             + f", {args.convention}{', exact' if p.exact else ', small-angle'}; {est.message}",
             f"2J = {chi2:.6g}   dof = {est.dof}   variance factor = {est.variance_factor:.4g}   "
             f"χ² p-value = {pval:.3g}",
             f"standard errors {'a priori (the covariances as given)' if args.apriori else 'a posteriori (scaled by the square root of the variance factor)'}",
             "",
             f"{'':4s}{'value':>16s} {'unit':10s}{'σ':>12s} {'unit':8s}"]
    sd = est.std_errors * factor
    for k, name in enumerate(HELMERT14_NAMES):
        fixed = name not in est.estimated
        lines.append(f"{name:4s}{p.values[k]:16.8g} {HELMERT14_UNITS[k]:10s}"
                     + (f"{'fixed':>12s}" if fixed else f"{sd[k]:12.4g} {HELMERT14_ERROR_UNITS[k]:8s}"))
    lines += ["", f"PROJ: {p.to_proj()}", "",
              "residuals at t_epoch in east/north/up: position mm, velocity mm/yr, Pope's τ of each component "
              f"(critical |τ| {est.residuals.tau_critical:.3g} at 0.05 over all components)"]
    r = est.residuals
    lines.append(f"{'station':14s}" + "".join(f"{h:>8s}" for h in ("pE", "pN", "pU", "vE", "vN", "vU"))
                 + "   max|τ|")
    for i, sid in enumerate(ids):
        tau = max(np.abs(r.position_tau[i]).max(), np.abs(r.velocity_tau[i]).max())
        vals = list(r.position_enu[i] * 1e3) + list(r.velocity_enu[i] * 1e3)
        lines.append(f"{sid:14s}" + "".join(f"{v:8.2f}" for v in vals) + f"{tau:9.2f}"
                     + ("  *" if tau > r.tau_critical else ""))
    flagged = r.flagged
    lines.append("note: " + ("no station fails the τ-test" if not flagged else
                             "fails the τ-test: " + ", ".join(f"{s} {c}" for s, c in flagged)))
    return "\n".join(lines) + "\n"
