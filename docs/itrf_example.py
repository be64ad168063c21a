"""The worked example of docs/geodesy.md, "Between two ITRF realisations": the 14 parameters from
ITRF2014 to ITRF2008 estimated from their GNSS SSC files, beside the transformation the IERS
published (as PROJ's ITRF2014 init file holds it), with and without rejecting the stations that
fail Pope's τ-test one at a time.

    python docs/itrf_example.py ITRF2014_GNSS.SSC.txt ITRF2008_GNSS.SSC.txt [--json OUT.json]

The SSC files are the IERS's (https://itrf.ign.fr, "ITRF2014" and "ITRF2008" solutions, GNSS
files); they are not part of this repository. The published parameters are read from pyproj's
copy of PROJ's ``ITRF2014`` init file (its ``<ITRF2008>`` entry).
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings

import numpy as np

from sim3fit.geodesy.epochs import pair_stations
from sim3fit.geodesy.rates import HELMERT14_ERROR_UNITS, HELMERT14_NAMES, HelmertRates, fit_helmert_rates
from sim3fit.geodesy.ssc import SscWarning, read_ssc


def published():
    """ITRF2014 → ITRF2008 as PROJ's ITRF2014 init file gives it (the IERS's values)."""
    import pyproj

    path = os.path.join(pyproj.datadir.get_data_dir(), "ITRF2014")
    with open(path) as f:
        line = next(text for text in f if text.startswith("<ITRF2008>"))
    return HelmertRates.from_proj(line.split(">", 1)[1].strip()), path


def snooped(a, b, t_epoch):
    """Fit, drop the station with the largest |τ| above the critical value, refit, until none is."""
    keep = np.arange(len(a))
    dropped = []
    while True:
        est = fit_helmert_rates(a.subset(keep), b.subset(keep), convention="position_vector", t_epoch=t_epoch)
        r = est.residuals
        worst = np.maximum(np.abs(r.position_tau).max(axis=1), np.abs(r.velocity_tau).max(axis=1))
        if worst.max() <= r.tau_critical:
            return est, dropped
        k = int(np.argmax(worst))
        dropped.append(a.ids[keep[k]])
        keep = np.delete(keep, k)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("itrf2014")
    ap.add_argument("itrf2008")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SscWarning)
        a, b = read_ssc(args.itrf2014), read_ssc(args.itrf2008)
    sa, sb, ids, unmatched = pair_stations(a, b, allow_unmatched=True)
    ref, ref_path = published()
    fits = {"all paired": (fit_helmert_rates(sa, sb, convention="position_vector", t_epoch=ref.t_epoch), [])}
    fits["τ-test rejections"] = snooped(sa, sb, ref.t_epoch)
    elapsed = time.perf_counter() - t0
    print(f"{a.source}: {len(a)} solutions at {a.epoch}; {b.source}: {len(b)} at {b.epoch}; paired {len(ids)} "
          f"(one solution in each, or solutions whose validity intervals overlap only each other)")
    print(f"published: {ref.to_proj()}  ({ref_path})")
    header = f"{'':5s}{'published':>10s}" + "".join(f"{k:>26s}" for k in fits)
    print(header)
    scale = np.r_[np.full(7, 1e3), np.full(7, 1e3)]  # m → mm, arcsec → mas, ppm → ppb (and per year)
    for k, name in enumerate(HELMERT14_NAMES):
        row = f"{name:5s}{ref.values[k] * scale[k]:10.3f}"
        for est, _ in fits.values():
            sd = est.std_errors[k] * np.sqrt(est.variance_factor)
            row += f"{est.parameters.values[k] * scale[k]:14.3f} ± {sd:7.3f}  "
        print(row + f" {HELMERT14_ERROR_UNITS[k]}")
    for label, (est, dropped) in fits.items():
        print(f"{label}: {len(est.ids)} stations, 2J/dof = {est.variance_factor:.3g} (dof {est.dof}), "
              f"{len(dropped)} rejected" + (f" (first: {', '.join(dropped[:5])})" if dropped else ""))
    print(f"{elapsed:.1f} s")
    if args.json:
        out = {"paired": len(ids), "unmatched": len(unmatched), "published": ref.to_dict(), "seconds": elapsed,
               "fits": {label: {"n": len(est.ids), "variance_factor": est.variance_factor, "dof": est.dof,
                                "rejected": dropped, "values": est.parameters.values.tolist(),
                                "std_errors_aposteriori": (est.std_errors * np.sqrt(est.variance_factor)).tolist()}
                        for label, (est, dropped) in fits.items()}}
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
