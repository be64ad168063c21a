"""`sim3fit fit --residuals`: e_α = r'_α - (s·R·r_α + t), |e_α| and e_αᵀ W_α e_α with
W_α = (s²·R·V0[r_α]·Rᵀ + V0[r'_α])⁻¹, against an independent computation."""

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
GPS = Path(sim3fit.__file__).parent / "experiments" / "data"


def expected_residuals(src, dst, src_cov, dst_cov, fit):
    e = np.array([dst[k] - (fit.s * fit.R @ src[k] + fit.t) for k in range(len(src))])
    m = np.array([e[k] @ np.linalg.inv(fit.s**2 * fit.R @ src_cov[k] @ fit.R.T + dst_cov[k]) @ e[k]
                  for k in range(len(src))])
    return e, m


def test_gps_residuals_and_their_mahalanobis_size(cli):
    a, b = read_points_csv(GPS / "istanbul_1997.csv"), read_points_csv(GPS / "istanbul_1998.csv")
    code, out, err = cli(["fit", str(GPS / "istanbul_1997.csv"), str(GPS / "istanbul_1998.csv"), "--residuals", "--json"])
    assert code == 0 and err == ""
    d = json.loads(out)
    fit = sim3fit.fit_similarity(a.points, b.points, a.cov, b.cov)
    e, m = expected_residuals(a.points, b.points, a.cov, b.cov, fit)
    res = d["residuals"]
    assert [r["id"] for r in res] == ["P1", "P2", "P3", "P4", "P5"]
    assert [r["src_line"] for r in res] == [8, 9, 10, 11, 12] and [r["dst_line"] for r in res] == [8, 9, 10, 11, 12]
    np.testing.assert_allclose([r["e"] for r in res], e, rtol=0, atol=1e-7)  # ECEF metres: |t| ~ 300 m
    np.testing.assert_allclose([r["norm"] for r in res], np.linalg.norm(e, axis=1), rtol=0, atol=1e-7)
    np.testing.assert_allclose([r["mahalanobis_sq"] for r in res], m, rtol=1e-4)
    # the cost is half their sum (eq. 9)
    assert sum(r["mahalanobis_sq"] for r in res) == pytest.approx(2 * d["cost"], rel=1e-6)


def test_residual_table_in_text(cli):
    code, out, err = cli(["fit", str(GPS / "istanbul_1997.csv"), str(GPS / "istanbul_1998.csv"), "--residuals"])
    assert code == 0
    lines = out.splitlines()
    start = lines.index("residuals e = r' − (s·R·r + t), and eᵀWe with W = (s²·R·V0[r]·Rᵀ + V0[r'])⁻¹:")
    head = lines[start + 1].split()
    assert head == ["id", "src", "line", "dst", "line", "e_x", "e_y", "e_z", "|e|", "eᵀWe"]
    rows = [line.split() for line in lines[start + 2:start + 7]]
    assert [r[0] for r in rows] == ["P1", "P2", "P3", "P4", "P5"] and [r[1] for r in rows] == ["8", "9", "10", "11", "12"]
    assert lines[start + 7].startswith("    Σ eᵀWe = 1281.8") and lines[start + 7].endswith("(= 2J)")


def test_residuals_follow_the_id_matching(cli, monkeypatch):
    monkeypatch.chdir(CORPUS)
    code, out, err = cli(["fit", "good_src_ids.csv", "good_dst_ids.csv", "--residuals", "--json"])
    d = json.loads(out)
    a, b = read_points_csv("good_src_ids.csv"), read_points_csv("good_dst_ids.csv")
    res = {r["id"]: r for r in d["residuals"]}
    fit = sim3fit.Similarity(d["R"], d["t"], d["s"])
    for k, ident in enumerate(a.ids):
        j = b.ids.index(ident)
        assert res[ident]["src_line"] == a.lines[k] and res[ident]["dst_line"] == b.lines[j]
        np.testing.assert_allclose(res[ident]["e"], b.points[j] - fit.apply(a.points[k]), rtol=0, atol=1e-12)
        # no covariances in the files: no weighted size
        assert res[ident]["mahalanobis_sq"] is None
    code, out, err = cli(["fit", "good_src_ids.csv", "good_dst_ids.csv", "--residuals"])
    assert "eᵀWe" not in out and "Σ" not in out
    assert "residuals e = r' − (s·R·r + t):" in out


def test_residuals_with_exact_points(cli, monkeypatch):
    monkeypatch.chdir(CORPUS)
    code, out, err = cli(["fit", "good_src.csv", "good_dst_cov.csv", "--exact", "src", "--residuals", "--json"])
    assert code == 0, err
    d = json.loads(out)
    a, b = read_points_csv("good_src.csv"), read_points_csv("good_dst_cov.csv")
    fit = sim3fit.fit_similarity(a.points, b.points, np.zeros((6, 3, 3)), b.cov)
    e, m = expected_residuals(a.points, b.points, np.zeros((6, 3, 3)), b.cov, fit)
    np.testing.assert_allclose([r["mahalanobis_sq"] for r in d["residuals"]], m, rtol=1e-8)
    assert [r["id"] for r in d["residuals"]] == [None] * 6
    assert [r["src_line"] for r in d["residuals"]] == [3, 4, 5, 6, 7, 8]  # after good_src.csv's comment line


def test_residuals_of_the_other_methods(cli, monkeypatch):
    monkeypatch.chdir(CORPUS)
    for method in ("isotropic", "ml-rotation"):
        code, out, err = cli(["fit", "good_src.csv", "good_dst.csv", "--method", method, "--rigid", "--residuals", "--json"])
        d = json.loads(out)
        a, b = read_points_csv("good_src.csv"), read_points_csv("good_dst.csv")
        T = sim3fit.Similarity(d["R"], d["t"], d["s"])
        np.testing.assert_allclose([r["e"] for r in d["residuals"]], b.points - T.apply(a.points), rtol=0, atol=1e-12)


def test_help_documents_residuals():
    proc = subprocess.run([sys.executable, "-m", "sim3fit.cli", "fit", "--help"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "--residuals" in proc.stdout and "eᵀWe" in proc.stdout
