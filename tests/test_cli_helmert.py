"""`sim3fit helmert A B`: two SINEX files (written here by write_sinex) or two CSV files, the
parameters in mm/mas/ppb with the library's numbers, the PROJ string, the Molodensky–Badekas form,
the ENU residual table, --json; and a corpus of bad invocations, each one line on stderr with
exit status 2 (1 for degenerate geometry), never a traceback. Real subprocess runs and in-process
calls of sim3fit.cli.main."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import sim3fit
from sim3fit.cli import main
from sim3fit.geodesy import geodetic_to_ecef
from sim3fit.geodesy.helmert import ARCSEC, parse_proj_helmert
from sim3fit.io import match_points, read_points_csv, write_points_csv
from sim3fit.problems import random_covariances
from sim3fit.geodesy.sinex import match_sinex, read_sinex, station_parameters, write_sinex

DATA = Path(sim3fit.__file__).parent / "experiments" / "data"
CSV_A, CSV_B = str(DATA / "istanbul_1997.csv"), str(DATA / "istanbul_1998.csv")
SINEX_CORPUS = Path(__file__).parent / "corpus" / "sinex"


@pytest.fixture(scope="module")
def sinex_pair(tmp_path_factory):
    """Two SINEX solutions of a 7-station, ~60-km network, the second moved by a known similarity
    with correlated noise; COVA L in one, CORR U in the other (and one extra station in B)."""
    rng = np.random.default_rng(13)
    d = tmp_path_factory.mktemp("snx")
    n = 7
    lat, lon = 40.8 + rng.uniform(0, 0.5, n + 1), 28.8 + rng.uniform(0, 0.6, n + 1)
    pts = geodetic_to_ecef(lat, lon, rng.uniform(0, 200, n + 1))
    truth = sim3fit.Similarity.from_rotvec(np.array([0.4, -0.2, 0.3]) * ARCSEC, [0.05, -0.02, 0.03], 1 + 2e-8)

    def covariance(m):
        G = rng.normal(size=(3 * m, 3)) * 0.002
        return sla.block_diag(*random_covariances(rng, m, 0.003, condition=5)) + G @ G.T

    Ca, Cb = covariance(n), covariance(n + 1)
    a = pts[:n] + rng.multivariate_normal(np.zeros(3 * n), Ca).reshape(n, 3)
    b = truth.apply(pts) + rng.multivariate_normal(np.zeros(3 * n + 3), Cb).reshape(n + 1, 3)
    sites = [f"S{i:03d}" for i in range(n + 1)]
    pa, pb = d / "a.snx", d / "b.snx"
    write_sinex(pa, station_parameters(sites[:n], a), Ca, kind="COVA", triangle="L")
    write_sinex(pb, station_parameters(sites, b), Cb, kind="CORR", triangle="U")
    return str(pa), str(pb)


def _library_fit(pa, pb, **kw):
    src, src_cov, dst, dst_cov, ids, _ = match_sinex(read_sinex(pa), read_sinex(pb), allow_unmatched=True)
    return src, sim3fit.fit_similarity(src, dst, src_cov, dst_cov, **kw)


def test_sinex_pair_through_a_real_subprocess(cli, sinex_pair):
    pa, pb = sinex_pair
    base = [sys.executable, "-m", "sim3fit.cli", "helmert", pa, pb, "--convention", "coordinate_frame",
            "--allow-unmatched"]
    proc = subprocess.run(base + ["--centroid"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    out = proc.stdout
    assert out.startswith("a.snx -> b.snx: SINEX, 7 stations matched by site (1 unmatched)\n")
    assert "covariances: SINEX (3N, 3N), m², correlated across stations" in out
    src, fit = _library_fit(pa, pb)
    est = fit.helmert(convention="coordinate_frame", exact=True)
    mb = fit.helmert(convention="coordinate_frame", exact=True, reference_point=np.round(src.mean(axis=0), 3))
    assert str(est) in out and str(mb) in out
    proj = [line for line in out.splitlines() if line.startswith("+proj=")]
    assert [parse_proj_helmert(p) for p in proj] == [est.parameters, mb.parameters]
    assert "S000 A" in out and "χ²_h" in out
    # --json (in process): the same numbers
    code, out, err = cli(base[3:] + ["--json"])
    assert code == 0, err
    d = json.loads(out)
    assert d["format"] == "sinex" and d["n_stations"] == 7 and d["molodensky_badekas"] is None
    assert d["unmatched"] == [f"S007 A 1 (only in {pb}, line 26)"]
    assert d["helmert"]["proj"] == est.parameters.to_proj()
    np.testing.assert_allclose(list(d["helmert"]["std_errors"].values()), est.std_errors, rtol=1e-12)
    assert d["fit"]["p_value"] == pytest.approx(fit.p_value, rel=1e-9)
    assert [s["id"] for s in d["residuals"]["stations"]] == [f"S{i:03d} A" for i in range(7)]


def test_csv_pair_in_process_with_the_centroid_and_json(cli):
    code, out, err = cli(["helmert", CSV_A, CSV_B, "--convention", "position_vector", "--centroid", "--cov-unit",
                          "m2", "--json"])
    assert code == 0 and err == ""
    d = json.loads(out)
    src, src_cov, dst, dst_cov, ids, _ = match_points(read_points_csv(CSV_A), read_points_csv(CSV_B))
    fit = sim3fit.fit_similarity(src, dst, src_cov, dst_cov)
    mb = fit.helmert(convention="position_vector", exact=True, reference_point=np.round(src.mean(axis=0), 3))
    assert d["molodensky_badekas"]["proj"] == mb.parameters.to_proj()
    assert d["molodensky_badekas"]["reference_point"] == [4233367.564, 2308135.011, 4161278.32]
    np.testing.assert_allclose(d["molodensky_badekas"]["covariance"], mb.covariance, rtol=1e-12)
    assert d["fit"]["dof"] == 8 and d["fit"]["parameters"] == "similarity"
    assert d["ids"] == ["P1", "P2", "P3", "P4", "P5"] and d["pairing"] == "by id"
    east = [s["east"] for s in d["residuals"]["stations"]]
    res = sim3fit.enu_residuals(fit, src, dst, src_cov, dst_cov, ids=ids)
    np.testing.assert_allclose(east, res.enu[:, 0], rtol=0, atol=1e-12)


def test_the_covariance_unit_is_the_chi2_test(cli, tmp_path):
    """The same covariances written in mm²: read as mm² they give the m² file's fit; read as m²
    (the trap) the χ² test says p ≈ 1 instead of 2e-271."""
    a, b = read_points_csv(CSV_A), read_points_csv(CSV_B)
    for ps, name in ((a, "a_mm2.csv"), (b, "b_mm2.csv")):
        write_points_csv(tmp_path / name, ps.points, ps.cov * 1e6, ps.ids)
    args = ["helmert", str(tmp_path / "a_mm2.csv"), str(tmp_path / "b_mm2.csv"), "--convention", "position_vector",
            "--json", "--cov-unit"]
    right = json.loads(cli(args + ["mm2"])[1])
    m2 = json.loads(cli(["helmert", CSV_A, CSV_B, "--convention", "position_vector", "--json", "--cov-unit", "m2"])[1])
    assert right["fit"]["p_value"] == pytest.approx(m2["fit"]["p_value"], rel=1e-6)
    np.testing.assert_allclose(right["fit"]["t"], m2["fit"]["t"], rtol=0, atol=1e-7)
    wrong = json.loads(cli(args + ["m2"])[1])
    assert m2["fit"]["p_value"] < 1e-270 and wrong["fit"]["p_value"] > 0.99999
    np.testing.assert_allclose(wrong["fit"]["t"], m2["fit"]["t"], rtol=0, atol=1e-6)  # the estimate does not see it
    factor = json.loads(cli(args + ["1e-6"])[1])
    assert factor["fit"]["p_value"] == pytest.approx(m2["fit"]["p_value"], rel=1e-6)


def test_parameter_sets_and_small_angle_mode(cli):
    common = ["helmert", CSV_A, CSV_B, "--convention", "coordinate_frame", "--cov-unit", "m2"]
    code, out, _ = cli(common + ["--parameters", "translation"])
    assert code == 0 and "translation only (3 parameters, R = I, s = 1)" in out and "dof = 12" in out
    assert out.count("(fixed: translation-only fit)") == 4
    code, out, _ = cli(common + ["--parameters", "rigid", "--small-angle"])
    assert code == 0 and "dof = 9" in out and "(coordinate_frame, small-angle)" in out
    src, src_cov, dst, dst_cov, _, _ = match_points(read_points_csv(CSV_A), read_points_csv(CSV_B))
    fit = sim3fit.fit_similarity(src, dst, src_cov, dst_cov, parameters="rigid")
    p = fit.helmert(convention="coordinate_frame", exact=False).parameters
    shift = np.linalg.norm(p.apply(src) - fit.transform.apply(src), axis=1).max()
    assert f"moves the stations by up to {1e3 * shift:.3g} mm against the estimated rotation" in out
    assert "+exact" not in [line for line in out.splitlines() if line.startswith("+proj=")][0]


def test_without_covariances_there_is_no_chi2_test(cli, tmp_path):
    a, b = read_points_csv(CSV_A), read_points_csv(CSV_B)
    write_points_csv(tmp_path / "a.csv", a.points, ids=a.ids)
    write_points_csv(tmp_path / "b.csv", b.points, ids=b.ids)
    code, out, err = cli(["helmert", str(tmp_path / "a.csv"), str(tmp_path / "b.csv"), "--convention",
                          "position_vector", "--json"])
    d = json.loads(out)
    assert code == 0 and d["fit"]["p_value"] is None and "so there is no χ² p-value (p_value is null)" in d["notes"][0]
    assert "cov_enu" not in d["residuals"]["stations"][0]


def _write(path, text):
    Path(path).write_text(text)
    return str(path)


BAD = {
    # argv after "helmert" (files: A = the 1997 CSV, B = the 1998 CSV, S = a SINEX file) -> stderr regex
    "no convention": (["A", "B", "--cov-unit", "m2"],
                      r"^sim3fit helmert: error: the following arguments are required: --convention$"),
    "bad convention": (["A", "B", "--convention", "position-vector"], r"^sim3fit helmert: error: argument --convention: "
                                                                       r"invalid choice: 'position-vector'"),
    "both modes": (["A", "B", "--convention", "position_vector", "--exact", "--small-angle"],
                   r"^sim3fit helmert: error: argument --small-angle: not allowed with argument --exact$"),
    "bad parameters": (["A", "B", "--convention", "position_vector", "--parameters", "affine"],
                       r"^sim3fit helmert: error: argument --parameters: invalid choice: 'affine'"),
    "no unit": (["A", "B", "--convention", "position_vector"],
                r"^sim3fit: error: .*istanbul_1997.csv has covariance columns: give their unit with --cov-unit m2, "
                r"cm2, mm2 or a factor to m² \(the coordinates are metres\)"),
    "bad unit": (["A", "B", "--convention", "position_vector", "--cov-unit", "furlong2"],
                 r"^sim3fit: error: --cov-unit must be one of m2, dm2, cm2, mm2 \(coordinates in metres\) or a positive "
                 r"factor to the coordinates' unit squared, got 'furlong2'$"),
    "negative unit": (["A", "B", "--convention", "position_vector", "--cov-unit=-1e-6"],
                      r"^sim3fit: error: --cov-unit must be one of .* got '-1e-6'$"),
    "unit for sinex": (["S", "S", "--convention", "position_vector", "--cov-unit", "m2"],
                       r"^sim3fit: error: --cov-unit is for CSV files: SINEX covariances are in m² by the format$"),
    "delimiter for sinex": (["S", "S", "--convention", "position_vector", "--delimiter", "comma"],
                            r"^sim3fit: error: --delimiter and --id-column are for CSV files"),
    "mixed kinds": (["A", "S", "--convention", "position_vector"],
                    r"^sim3fit: error: .*istanbul_1997.csv is a CSV file and .*cova.snx a SINEX file: give two of the "
                    r"same kind \(--format to say which\)$"),
    "no such file": (["A", "missing.csv", "--convention", "position_vector", "--cov-unit", "m2"],
                     r"^sim3fit: error: missing.csv: no such file$"),
    "csv read as sinex": (["A", "B", "--convention", "position_vector", "--format", "sinex"],
                          r"^sim3fit: error: .*istanbul_1997.csv: line 1: not a SINEX file"),
    "malformed sinex": (["S", "BADSNX", "--convention", "position_vector"],
                        r"^sim3fit: error: .*missing_component.snx: line \d+: "),
    "one side without covariances": (["A", "NOCOV", "--convention", "position_vector", "--cov-unit", "m2"],
                                     r"^sim3fit: error: .*istanbul_1997.csv has covariance columns but .*nocov.csv has "
                                     r"none: give both files covariances \(or neither: equal isotropic noise\)$"),
    "unit without covariances": (["NOCOV", "NOCOV", "--convention", "position_vector", "--cov-unit", "mm2"],
                                 r"^sim3fit: error: --cov-unit mm2: neither .*nocov.csv nor .*nocov.csv has covariance "
                                 r"columns$"),
    "unmatched ids": (["A", "FEW", "--convention", "position_vector", "--cov-unit", "m2"],
                      r"^sim3fit: error: 4 unmatched id\(s\): P3 \(only in .*istanbul_1997.csv, line 10\), P4 .*, Q "
                      r"\(only in .*few.csv, line 4\); give --allow-unmatched to fit the common ones$"),
    "too few common": (["A", "FEW", "--convention", "position_vector", "--cov-unit", "m2", "--allow-unmatched"],
                       r"^sim3fit: error: .* and .*few.csv have 2 station\(s\) in common; at least 3 are needed$"),
    "not ecef": (["LOCAL", "LOCAL", "--convention", "position_vector"],
                 r"^sim3fit: error: .*local.csv: station p0 is 1.73\d* m from the geocentre: sim3fit helmert takes "
                 r"geocentric \(ECEF\) coordinates in metres"),
    "unmatched sinex station": (["S", "S3", "--convention", "position_vector"],
                                r"^sim3fit: error: \d+ unmatched station\(s\): .*; give --allow-unmatched to fit the "
                                r"common ones$"),
    "bad ellipsoid": (["A", "B", "--convention", "position_vector", "--ellipsoid", "Bessel"],
                      r"^sim3fit helmert: error: argument --ellipsoid: invalid choice: 'Bessel'"),
}


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    a = read_points_csv(CSV_A)
    write_points_csv(d / "nocov.csv", a.points, ids=a.ids)
    write_points_csv(d / "few.csv", read_points_csv(CSV_B).points[:3], read_points_csv(CSV_B).cov[:3], a.ids[:2] + ("Q",))
    write_points_csv(d / "local.csv", np.arange(12.0).reshape(4, 3) ** 0.5, ids=[f"p{i}" for i in range(4)])
    n = 3
    pts = geodetic_to_ecef([40.0, 40.1, 40.2, 40.3], [29.0, 29.2, 29.1, 29.3], 0.0)
    write_sinex(d / "cova.snx", station_parameters(["AAAA", "BBBB", "CCCC", "DDDD"], pts), 1e-6 * np.eye(12))
    write_sinex(d / "three.snx", station_parameters(["AAAA", "BBBB", "EEEE"], pts[:n]), 1e-6 * np.eye(3 * n))
    return {"A": CSV_A, "B": CSV_B, "S": str(d / "cova.snx"), "S3": str(d / "three.snx"),
            "BADSNX": str(SINEX_CORPUS / "missing_component.snx"), "NOCOV": str(d / "nocov.csv"),
            "FEW": str(d / "few.csv"), "LOCAL": str(d / "local.csv")}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_invocations(cli, case, bad_files):
    argv, pattern = BAD[case]
    code, out, err = cli(["helmert"] + [bad_files.get(a, a) for a in argv])
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and "Traceback" not in err
    assert re.match(pattern, err.strip()), err


def test_degenerate_geometry_exits_1_through_a_real_subprocess(cli, tmp_path):
    pts = geodetic_to_ecef([40.0, 40.1, 40.2, 40.3], [29.0, 29.1, 29.2, 29.3], 0.0)
    line = pts[0] + np.outer(np.arange(4.0), pts[1] - pts[0])  # collinear stations
    write_points_csv(tmp_path / "a.csv", line, ids=list("abcd"))
    write_points_csv(tmp_path / "b.csv", line + 0.01, ids=list("abcd"))
    cmd = [sys.executable, "-m", "sim3fit.cli", "helmert", str(tmp_path / "a.csv"), str(tmp_path / "b.csv"),
           "--convention", "position_vector"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1 and proc.stdout == ""
    assert proc.stderr.startswith("sim3fit: degenerate geometry: src: the points lie on a line")
    assert proc.stderr.count("\n") == 1
    # the translation needs no geometry
    code, out, err = cli(cmd[3:] + ["--parameters", "translation", "--json"])
    assert code == 0 and json.loads(out)["fit"]["t"] == pytest.approx([0.01] * 3, abs=1e-9)


def test_help_documents_the_command(capsys):
    with pytest.raises(SystemExit) as info:
        main(["helmert", "--help"])
    out = capsys.readouterr().out
    assert info.value.code == 0
    for text in ("--convention {position_vector,coordinate_frame}", "--small-angle", "--centroid",
                 "--parameters {similarity,rigid,translation}", "--cov-unit UNIT", "Molodensky–Badekas",
                 "exit status: 0 success, 1 no convergence or degenerate geometry, 2 bad input"):
        assert text in out


OPTION_WORDS = ["--convention", "position_vector", "coordinate_frame", "--exact", "--small-angle", "--centroid",
                "--apriori", "--json", "--parameters", "translation", "rigid", "similarity", "--cov-unit", "mm2", "m2",
                "1e-8", "-3", "--format", "csv", "sinex", "auto", "--ellipsoid", "WGS84", "--allow-unmatched",
                "--delimiter", "comma", "--id-column", "id", "station", "", "A", "B", "S", "NOCOV", "--"]


@settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(st.lists(st.sampled_from(OPTION_WORDS), max_size=9))
def test_any_invocation_exits_0_1_or_2_with_one_line_errors(bad_files, capsys, words):
    argv = ["helmert"] + [bad_files.get(w, w) for w in words]
    try:
        code = main(argv)
    except SystemExit as exc:  # --help is not among the words; argparse exits only for it
        raise AssertionError(f"SystemExit({exc.code}) for {argv}") from None
    out, err = capsys.readouterr()
    assert code in (0, 1, 2), (argv, err)
    assert "internal error" not in err and "Traceback" not in err
    if code == 2:
        assert out == "" and err.count("\n") == 1, (argv, err)


# --- messages name the command line's flags, not the library's keywords ----------------------------

def test_a_sinex_file_without_a_matrix_names_the_flag_that_reads_it(cli, sinex_pair, tmp_path):
    pa, pb = sinex_pair
    text = Path(pb).read_text()
    start, end = text.index("+SOLUTION/MATRIX_ESTIMATE"), text.index("%ENDSNX")
    no_matrix = tmp_path / "no_matrix.snx"
    no_matrix.write_text(text[:start] + text[end:])
    argv = ["helmert", pa, str(no_matrix), "--convention", "position_vector", "--allow-unmatched"]
    code, out, err = cli(argv)
    assert code == 2 and out == ""
    assert err == (f"sim3fit: error: {no_matrix}: no +SOLUTION/MATRIX_ESTIMATE block, so no covariance of the "
                   "stations (give --allow-no-matrix to use the standard deviations of SOLUTION/ESTIMATE alone, "
                   "without correlations)\n")
    code, out, err = cli(argv + ["--allow-no-matrix"])
    assert code == 0 and "no SOLUTION/MATRIX_ESTIMATE block: the covariance is diagonal" in err
    with pytest.raises(ValueError, match=r"\(pass allow_no_matrix=True to use the standard deviations"):
        read_sinex(no_matrix)  # the library names its keyword


def test_a_sinex_fit_says_how_to_get_the_station_test_and_station_blocks_give_it(cli, sinex_pair):
    pa, pb = sinex_pair
    argv = ["helmert", pa, pb, "--convention", "position_vector", "--allow-unmatched"]
    code, out, err = cli(argv)
    assert code == 0
    note = ("note: no per-station outlier test (p(tau)): it takes each station's own covariance, and the SINEX "
            "covariance correlates the stations; --station-blocks fits with each station's 3×3 block (dropping "
            "the correlations between stations) and gives the test")
    assert note in out and "src_cov" not in out + err and "p(tau)" not in out.split("note:")[0]
    code, out, err = cli(argv + ["--station-blocks"])
    assert code == 0 and err == ""
    assert "covariances: SINEX, each station's 3×3 block (m²; the correlations between stations dropped)" in out
    assert "p(tau): Pope's tau-test of each station" in out
    src, src_cov, dst, dst_cov, _, _ = match_sinex(read_sinex(pa), read_sinex(pb), allow_unmatched=True)
    from sim3fit.geodesy.sinex import diagonal_blocks
    fit = sim3fit.fit_similarity(src, dst, diagonal_blocks(src_cov), diagonal_blocks(dst_cov))
    test = fit.diagnostics(src, dst, diagonal_blocks(src_cov), diagonal_blocks(dst_cov)).tau_test(alpha=0.05)
    assert float(out.split("S000 A", 1)[1].splitlines()[0].split()[-1]) == pytest.approx(test.p_value[0], abs=0.005)
    code, out, err = cli(["helmert", CSV_A, CSV_B, "--convention", "position_vector", "--cov-unit", "m2",
                          "--station-blocks"])
    assert code == 2 and err == "sim3fit: error: --station-blocks is for SINEX files; CSV covariances are per " \
                                "station already\n"
