"""`sim3fit apply TRANSFORM POINTS [-o OUT] [--inverse]`: points and covariances transformed, the
file's layout kept. The malformed transforms and point files are in test_corpus.py."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import sim3fit
from sim3fit.io import read_points_csv

CORPUS = Path(__file__).parent / "corpus"
T = sim3fit.Similarity.from_rotvec([0.3, -0.2, 0.5], [100.0, -20.0, 3.0], 2.5)


@pytest.fixture
def transform_json(tmp_path):
    p = tmp_path / "T.json"
    p.write_text(json.dumps({"R": T.R.tolist(), "t": T.t.tolist(), "s": T.s}))
    return str(p)


def read_csv_text(text, tmp_path):
    p = tmp_path / "read_back.csv"
    p.write_text(text)
    return read_points_csv(p)


def test_points_and_covariances_are_transformed(cli, transform_json, tmp_path):
    source = read_points_csv(CORPUS / "good_dst_cov.csv")
    code, out, err = cli(["apply", transform_json, str(CORPUS / "good_dst_cov.csv")])
    assert code == 0 and err == ""
    back = read_csv_text(out, tmp_path)
    np.testing.assert_allclose(back.points, T.apply(source.points), rtol=1e-15, atol=1e-12)
    expected = np.array([T.s**2 * T.R @ V @ T.R.T for V in source.cov])
    np.testing.assert_allclose(back.cov, expected, rtol=1e-12, atol=1e-20)
    assert back.columns == source.columns


def test_inverse_undoes_the_transform(cli, transform_json, tmp_path):
    source = read_points_csv(CORPUS / "good_dst_cov.csv")
    out1 = tmp_path / "there.csv"
    code, out, err = cli(["apply", transform_json, str(CORPUS / "good_dst_cov.csv"), "-o", str(out1)])
    assert code == 0 and err == ""
    assert out == f"wrote {out1}: 6 point(s), covariances propagated\n"
    code, out, err = cli(["apply", transform_json, str(out1), "--inverse"])
    back = read_csv_text(out, tmp_path)
    np.testing.assert_allclose(back.points, source.points, rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(back.cov, source.cov, rtol=1e-12, atol=1e-16)  # entries ~1e-4
    # the inverse's covariance is (1/s)²·Rᵀ·V·R
    code, out, err = cli(["apply", transform_json, str(CORPUS / "good_dst_cov.csv"), "--inverse"])
    inv = read_csv_text(out, tmp_path)
    np.testing.assert_allclose(inv.cov, [T.R.T @ V @ T.R / T.s**2 for V in source.cov], rtol=1e-12, atol=1e-20)


def test_ids_columns_and_delimiter_are_kept(cli, transform_json, tmp_path):
    # semicolons, an id column called Station, a sigma column copied as it is
    code, out, err = cli(["apply", transform_json, str(CORPUS / "ok_station_dst.csv"), "--id-column", "station"])
    assert code == 0 and err == ""
    lines = out.splitlines()
    assert lines[0] == "Station;x;y;z;sigma"
    assert [line.split(";")[0] for line in lines[1:]] == ["F6", "E5", "D4", "C3", "B2", "A1"]
    assert all(line.endswith(";0.01") for line in lines[1:])
    back = read_csv_text(out, tmp_path)
    source = read_points_csv(CORPUS / "ok_station_dst.csv")
    np.testing.assert_allclose(back.points, T.apply(source.points), rtol=1e-15)
    assert back.cov is None


def test_fit_then_apply_maps_src_onto_dst(cli, tmp_path, monkeypatch):
    monkeypatch.chdir(CORPUS)
    code, out, err = cli(["fit", "good_src_ids.csv", "good_dst_ids.csv", "--json"])
    fit_json = tmp_path / "fit.json"
    fit_json.write_text(out)
    code, out, err = cli(["apply", str(fit_json), "good_src_ids.csv"])
    assert code == 0 and err == ""
    mapped = read_csv_text(out, tmp_path)
    dst = read_points_csv("good_dst_ids.csv")
    order = [dst.ids.index(i) for i in mapped.ids]
    assert np.abs(mapped.points - dst.points[order]).max() < 0.02  # the residuals of the fit (~1 cm)


def test_transformed_points_beyond_float64_are_refused(cli, tmp_path):
    big = sim3fit.Similarity(np.eye(3), np.zeros(3), 1e200)
    tj = tmp_path / "big.json"
    tj.write_text(json.dumps({"R": big.R.tolist(), "t": big.t.tolist(), "s": big.s}))
    pts = tmp_path / "p.csv"
    pts.write_text("x,y,z\n1,2,3\n# c\n1e200,0,0\n")
    code, out, err = cli(["apply", str(tj), str(pts)])
    assert code == 2 and out == ""
    assert err == f"sim3fit: error: {pts}: line 4: the transformed point or covariance is beyond float64's range\n"


def test_apply_as_a_real_process(transform_json, tmp_path):
    out = tmp_path / "o.csv"
    proc = subprocess.run([sys.executable, "-m", "sim3fit.cli", "apply", transform_json, str(CORPUS / "ok_whitespace.csv"),
                           "-o", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stderr == ""
    back = read_points_csv(out)
    assert back.delimiter == " "
    np.testing.assert_allclose(back.points, T.apply(read_points_csv(CORPUS / "ok_whitespace.csv").points), rtol=1e-15)
    proc = subprocess.run([sys.executable, "-m", "sim3fit.cli", "apply", str(CORPUS / "transform_missing_R.json"),
                           str(CORPUS / "good_src.csv")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and proc.stdout == "" and proc.stderr.count("\n") == 1
    assert "transform_missing_R.json: the JSON object lacks R" in proc.stderr


def test_help():
    proc = subprocess.run([sys.executable, "-m", "sim3fit.cli", "apply", "--help"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "--inverse" in proc.stdout and "s²·R·V·Rᵀ" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "sim3fit.cli", "--help"], capture_output=True, text=True, timeout=300)
    assert "apply" in proc.stdout
