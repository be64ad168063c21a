"""`sim3fit helmert A B --rates`: two SINEX files with velocities (written here by write_sinex from
a known 14-parameter transformation), the parameters and standard errors of fit_helmert_rates in
the text report and in --json, the PROJ string, and bad invocations: one line on stderr, exit 2."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim3fit.geodesy.epochs import from_decimal_year, pair_stations
from sim3fit.geodesy.rates import HELMERT14_NAMES, fit_helmert_rates
from sim3fit.geodesy.sinex import read_sinex, station_parameters, write_sinex


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    from test_helmert_rates import problem

    a, b = problem(np.random.default_rng(31), n=10)
    root = tmp_path_factory.mktemp("rates")
    paths = []
    for states, name, epoch in ((a, "a.snx", 2005.0), (b, "b.snx", 2015.0)):
        params = station_parameters([f"S{i:03d}" for i in range(len(states))], states.positions,
                                    velocities=states.velocities, epochs=[from_decimal_year(epoch)] * len(states))
        buf = io.StringIO()
        write_sinex(buf, params, states.covariance)
        (root / name).write_text(buf.getvalue())
        paths.append(root / name)
    return paths


def _library(pa, pb, **kw):
    sa, sb, _, _ = pair_stations(read_sinex(pa), read_sinex(pb))
    return fit_helmert_rates(sa, sb, convention="position_vector", **kw)


def test_json_is_the_library_estimate(files, cli):
    pa, pb = files
    code, out, err = cli(["helmert", pa, pb, "--rates", "--convention", "position_vector", "--epoch", "2010.0",
                          "--small-angle", "--json"])
    assert code == 0 and err == "", err
    d = json.loads(out)
    est = _library(pa, pb, t_epoch=2010.0)
    assert d["rates"] is True and d["n_stations"] == 10 and d["helmert"]["t_epoch"] == 2010.0
    factor = np.sqrt(est.variance_factor)  # a posteriori unless --apriori
    for k, name in enumerate(HELMERT14_NAMES):
        assert d["helmert"][name] == pytest.approx(est.parameters.values[k], rel=1e-12, abs=1e-15)
        assert d["helmert"][f"sigma_{name}"] == pytest.approx(est.std_errors[k] * factor, rel=1e-12)
    assert d["proj"] == est.parameters.to_proj() and "+dx=" in d["proj"] and "+t_epoch=2010" in d["proj"]
    code, out, _ = cli(["helmert", pa, pb, "--rates", "--convention", "position_vector", "--epoch", "2010",
                        "--small-angle", "--json", "--apriori"])
    assert json.loads(out)["helmert"]["sigma_tx"] == pytest.approx(est.std_errors[0], rel=1e-12)


def test_text_report_as_a_subprocess(files):
    pa, pb = files
    proc = subprocess.run([sys.executable, "-m", "sim3fit.cli", "helmert", str(pa), str(pb), "--rates",
                           "--convention", "coordinate_frame"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    out = proc.stdout
    assert out.startswith("a.snx -> b.snx: SINEX, 10 stations with velocities\n")
    assert "(the epoch least correlating them with their rates)" in out and "PROJ: +proj=helmert" in out
    assert "+convention=coordinate_frame +exact" in out
    for name in HELMERT14_NAMES:
        assert f"\n{name:4s}" in out
    assert "S009" in out and "note: " in out


@pytest.mark.parametrize("extra,match", [
    (["--epoch", "2010"], r"--epoch is the reference epoch of --rates; give --rates with it"),
    (["--rates", "--epoch", "soon"], r"--epoch must be a decimal year such as 2010\.0, got 'soon'"),
    (["--rates", "--centroid"], r"--centroid is not for --rates"),
    (["--rates", "--station-blocks"], r"--station-blocks is not for --rates"),
])
def test_bad_invocations_are_one_line(files, cli, extra, match):
    import re

    pa, pb = files
    code, out, err = cli(["helmert", pa, pb, "--convention", "position_vector"] + extra)
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert re.search(match, err), err


def test_files_without_velocities_and_csv_files_are_refused(cli, tmp_path):
    corpus = Path(__file__).parent / "corpus" / "sinex" / "good_cova_l.snx"
    code, out, err = cli(["helmert", corpus, corpus, "--rates", "--convention", "position_vector"])
    assert code == 2 and out == "" and "no velocities (VELX, VELY, VELZ of every station)" in err
    csv = tmp_path / "a.csv"
    csv.write_text("x,y,z\n4e6,1e6,4.5e6\n4.1e6,1e6,4.5e6\n4e6,1.1e6,4.5e6\n")
    code, out, err = cli(["helmert", csv, csv, "--rates", "--convention", "position_vector"])
    assert code == 2 and out == "" and "--rates takes SINEX files" in err


def test_two_ssc_files(cli, tmp_path):
    """--rates reads IERS/ITRF SSC files too (found from their header), and the report says so;
    without --rates an SSC file is named as one."""
    from sim3fit.geodesy.epochs import StationStates
    from test_helmert_rates import problem
    from test_ssc import ssc_text

    a, b = problem(np.random.default_rng(32), n=12)

    def diagonal(s):
        n = len(s)
        C = np.zeros((n, 6, 6))
        d = np.diag(s.covariance)
        C[:, np.arange(6), np.arange(6)] = np.c_[d[:3 * n].reshape(n, 3), d[3 * n:].reshape(n, 3)]
        return StationStates(s.positions, s.velocities, s.epochs, C)

    pa, pb = tmp_path / "a.ssc", tmp_path / "b.ssc"
    pa.write_text(ssc_text(diagonal(a), 2005.0))
    pb.write_text(ssc_text(diagonal(b), 2015.0))
    code, out, err = cli(["helmert", pa, pb, "--rates", "--convention", "position_vector", "--epoch", "2010.0"])
    assert code == 0 and err == "", err
    assert out.startswith("a.ssc -> b.ssc: SSC, 12 stations with velocities\n")
    code, out, err = cli(["helmert", pa, pb, "--rates", "--convention", "position_vector", "--json"])
    assert json.loads(out)["format"] == "ssc"
    code, out, err = cli(["helmert", pa, pb, "--convention", "position_vector"])
    assert code == 2 and out == "" and "is an IERS/ITRF SSC file (positions and velocities): give --rates" in err
    # an SSC file against a SINEX file of the same stations pairs by the site code
    from sim3fit.geodesy.sinex import station_parameters, write_sinex

    sites = [f"S{i:03d}" for i in range(12)]
    params = station_parameters(sites, b.positions, velocities=b.velocities,
                                epochs=[from_decimal_year(2015.0)] * 12)
    buf = io.StringIO()
    write_sinex(buf, params, b.covariance)
    sinex = tmp_path / "b.snx"
    sinex.write_text(buf.getvalue())
    code, out, err = cli(["helmert", pa, sinex, "--rates", "--convention", "position_vector", "--json"])
    assert code == 0 and err == "", err
    d = json.loads(out)
    assert d["format"] == "ssc+sinex" and d["n_stations"] == 12 and d["ids"][0] == "S000"
    assert d["pairing"].startswith("by site code")
