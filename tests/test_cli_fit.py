"""`sim3fit fit`: which covariances reach the fit (--exact), when a p-value is reported, the notes
on ignored columns, fit errors mapped to file lines, and --version."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import sim3fit
from sim3fit._validate import nonfinite_error, point_error, range_error
from sim3fit.cli import main
from sim3fit.io import read_points_csv

CORPUS = Path(__file__).parent / "corpus"


def run(args, capsys, monkeypatch):
    monkeypatch.chdir(CORPUS)
    code = main(args)
    out, err = capsys.readouterr()
    return code, out, err


def test_without_covariances_there_is_no_p_value(capsys, monkeypatch):
    code, out, err = run(["fit", "good_src.csv", "good_dst.csv"], capsys, monkeypatch)
    assert code == 0 and err == ""
    assert "p-value =" not in out
    assert "(no χ² p-value: neither file has covariances, so the identity was used for every point)" in out
    assert "covariances src: identity, dst: identity" in out
    code, out, err = run(["fit", "good_src.csv", "good_dst.csv", "--json"], capsys, monkeypatch)
    d = json.loads(out)
    assert d["p_value"] is None and d["point_covariances"] == {"src": "identity", "dst": "identity"}
    assert d["notes"] == ["no covariances in either file: every point was given the identity (equal isotropic "
                          "noise), so there is no χ² p-value (p_value is null); the standard errors are scaled "
                          "by the estimated noise level ε̂"]


def test_with_covariances_the_p_value_is_reported(capsys, monkeypatch):
    gps = Path(sim3fit.__file__).parent / "experiments" / "data"
    args = ["fit", str(gps / "istanbul_1997.csv"), str(gps / "istanbul_1998.csv")]
    code, out, err = run(args, capsys, monkeypatch)
    assert code == 0 and "χ² p-value = 1.97e-271 (if the covariances are absolute)" in out
    code, out, err = run(args + ["--json"], capsys, monkeypatch)
    d = json.loads(out)
    assert d["p_value"] == pytest.approx(1.97e-271, rel=1e-2) and d["notes"] == []
    assert d["point_covariances"] == {"src": "file", "dst": "file"}


@pytest.mark.parametrize("exact", ["src", "dst"])
def test_exact_points_get_zero_covariances(exact, capsys, monkeypatch):
    noisy, plain = "good_dst_cov.csv", "good_src.csv"
    files = [plain, noisy] if exact == "src" else [noisy, plain]
    code, out, err = run(["fit", *files, "--exact", exact, "--json"], capsys, monkeypatch)
    assert code == 0 and err == "", err
    d = json.loads(out)
    a, b = (read_points_csv(CORPUS / f) for f in files)
    zeros = np.zeros((6, 3, 3))
    f = sim3fit.fit_similarity(a.points, b.points, zeros if a.cov is None else a.cov, zeros if b.cov is None else b.cov)
    np.testing.assert_allclose(d["R"], f.R, rtol=0, atol=1e-14)
    assert d["s"] == pytest.approx(f.s, rel=1e-14) and d["cost"] == pytest.approx(f.cost, rel=1e-12)
    assert d["p_value"] == pytest.approx(f.p_value) and d["p_value"] is not None
    other = "dst" if exact == "src" else "src"
    assert d["point_covariances"] == {exact: "exact", other: "file"}
    code, out, err = run(["fit", *files, "--exact", exact], capsys, monkeypatch)
    assert f"covariances src: {'exact (--exact)' if exact == 'src' else 'from the file'}, " in out


def test_exact_without_any_covariances_keeps_the_identity_for_the_other_file(capsys, monkeypatch):
    code, out, err = run(["fit", "good_src.csv", "good_dst.csv", "--exact", "dst", "--json"], capsys, monkeypatch)
    d = json.loads(out)
    a, b = read_points_csv(CORPUS / "good_src.csv"), read_points_csv(CORPUS / "good_dst.csv")
    f = sim3fit.fit_similarity(a.points, b.points, np.eye(3), np.zeros((6, 3, 3)))
    assert d["cost"] == pytest.approx(f.cost, rel=1e-12) and d["p_value"] is None
    assert d["point_covariances"] == {"src": "identity", "dst": "exact"}


def test_ignored_columns_are_listed(capsys, monkeypatch):
    args = ["fit", "ok_station_src.csv", "ok_station_dst.csv", "--id-column", "station"]
    code, out, err = run(args, capsys, monkeypatch)
    assert code == 0 and err == ""
    notes = [line for line in out.splitlines() if line.startswith("note")]
    assert notes == ["note        ignored column(s): ok_station_src.csv: 'id', 'epoch'; ok_station_dst.csv: 'sigma'"]
    assert "points      6  matched by id" in out
    code, out, err = run(args + ["--json"], capsys, monkeypatch)
    d = json.loads(out)
    assert d["ignored_columns"] == {"src": ["id", "epoch"], "dst": ["sigma"]}
    assert d["notes"][0] == "ignored column(s): ok_station_src.csv: 'id', 'epoch'; ok_station_dst.csv: 'sigma'"
    assert d["ids"] == ["A1", "B2", "C3", "D4", "E5", "F6"]
    code, out, err = run(["fit", "good_src.csv", "good_dst.csv"], capsys, monkeypatch)
    assert not [line for line in out.splitlines() if line.startswith("note")]
    code, out, err = run(["fit", "ok_unnamed_index_column.csv", "good_dst.csv", "--json"], capsys, monkeypatch)
    assert json.loads(out)["ignored_columns"] == {"src": [""], "dst": []}


# --- fit errors that name a point: mapped to the file line -----------------------------------


@pytest.mark.parametrize("error,expected", [
    # dst row 3 (0-based, id d) is line 4 of good_dst_ids.csv (rows reversed); src's d is on line 5
    (point_error("dst_cov", 3, "is not positive semi-definite (eigenvalues [-1. 1. 1.])"),
     "good_dst_ids.csv: line 4: dst_cov is not positive semi-definite (eigenvalues [-1. 1. 1.])"),
    (point_error("src_cov", 3, "has entries outside [1e-150, 1e+150] in size, where ..."),
     "good_src_ids.csv: line 5: src_cov has entries outside [1e-150, 1e+150] in size, where ..."),
    (nonfinite_error("src", 0), "good_src_ids.csv: line 2: src contains NaN or Inf"),
    (nonfinite_error("dst_cov", 5), "good_dst_ids.csv: line 2: dst_cov contains NaN or Inf"),
    (range_error("dst", 1e200, 3), "good_dst_ids.csv: line 4: dst has coordinates of magnitude 1e+200 > 1e+150, "
                                   "beyond what float64 can square safely; rescale the data (the estimate is "
                                   "equivariant under scaling)"),
    # errors that name no point, or a point beyond the paired ones, pass unchanged
    (ValueError("src_cov/dst_cov: s²·R·V0[r]·Rᵀ + V0[r'] is singular for 2 point(s) at the initial estimate"),
     "src_cov/dst_cov: s²·R·V0[r]·Rᵀ + V0[r'] is singular for 2 point(s) at the initial estimate"),
    (ValueError("src[3] reads like a point, but this error carries no place"),
     "src[3] reads like a point, but this error carries no place"),
    (point_error("src", 9, "is beyond the paired points"), "src[9] is beyond the paired points"),
])
def test_fit_errors_naming_a_point_give_its_file_line(error, expected, capsys, monkeypatch):
    # the place comes from the PointError's fields (argument, index), not from its text
    def refuse(*args, **kwargs):
        raise error

    monkeypatch.setattr(sim3fit.fit, "fit_similarity", refuse)
    code, out, err = run(["fit", "good_src_ids.csv", "good_dst_ids.csv"], capsys, monkeypatch)
    assert code == 2 and out == ""
    assert err == f"sim3fit: error: {expected}\n"


def test_geometry_errors_are_not_remapped(capsys, monkeypatch):
    def refuse(*args, **kwargs):
        raise sim3fit.GeometryError("src: all points coincide; the transformation is undetermined")

    monkeypatch.setattr(sim3fit.fit, "fit_similarity", refuse)
    code, out, err = run(["fit", "good_src_ids.csv", "good_dst_ids.csv"], capsys, monkeypatch)
    assert code == 1 and err == "sim3fit: degenerate geometry: src: all points coincide; the transformation is undetermined\n"


def test_large_coordinates_are_located_in_src_too(tmp_path, capsys, monkeypatch):
    src = tmp_path / "s.csv"
    src.write_text("x,y,z\n0,0,0\n# a comment\n1,0,0\n0,-3e151,0\n0,0,1\n")
    dst = tmp_path / "d.csv"
    dst.write_text("x,y,z\n0,0,0\n1,0,0\n0,1,0\n0,0,1\n")
    code, out, err = run(["fit", str(src), str(dst)], capsys, monkeypatch)
    assert code == 2
    assert err.startswith(f"sim3fit: error: {src}: line 5: src has coordinates of magnitude 3e+151 > 1e+150, ")


# --- --version ---------------------------------------------------------------------------------


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out == f"sim3fit {sim3fit.__version__}\n"
    proc = subprocess.run([sys.executable, "-m", "sim3fit.cli", "--version"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout == f"sim3fit {sim3fit.__version__}\n" and proc.stderr == ""


def test_help_documents_the_new_options():
    proc = subprocess.run([sys.executable, "-m", "sim3fit.cli", "fit", "--help"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0
    for word in ("--exact {src,dst}", "--delimiter {auto,comma,semicolon,tab,whitespace}", "--id-column NAME",
                 "are ignored", "no p-value is reported"):
        assert word in proc.stdout, word
