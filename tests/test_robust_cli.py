"""`sim3fit fit --robust`: the robust fit and its per-point table (id, residual, test value,
inlier flag) in text and JSON, against the library; the options' errors in one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import sim3fit
from sim3fit.io import read_points_csv, write_points_csv
from sim3fit.problems import add_blunders, random_problem

GPS = Path(sim3fit.__file__).parent / "experiments" / "data"


@pytest.fixture
def blundered_files(tmp_path):
    p = random_problem(3, n=30, noise=0.01, condition=100.0)
    dst, out = add_blunders(4, p.dst, p.src_cov, p.dst_cov, p.truth, 0.2, noise=0.01)
    ids = [f"p{k}" for k in range(30)]
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    write_points_csv(a, p.src, p.src_cov, ids)
    write_points_csv(b, dst, p.dst_cov, ids)
    return a, b, p, dst, out


def test_robust_json_agrees_with_the_library(cli, blundered_files):
    a, b, p, dst, out = blundered_files
    code, text, err = cli(["fit", a, b, "--robust", "--json", "--noise-level", "0.01", "--seed", "3"])
    assert code == 0 and err == ""
    d = json.loads(text)
    pa, pb = read_points_csv(a), read_points_csv(b)
    r = sim3fit.fit_similarity_robust(pa.points, pb.points, pa.cov, pb.cov, noise_level=0.01, seed=3)
    np.testing.assert_allclose(d["R"], r.R, rtol=0, atol=1e-15)
    assert d["robust"]["n_inliers"] == r.n_inliers == 24 and d["robust"]["test"] == "w"
    assert d["robust"]["trials"] == r.trials and d["robust"]["seed"] == 3 and d["robust"]["noise_level_given"]
    assert [x["inlier"] for x in d["points"]] == list(~out)
    assert [x["id"] for x in d["points"]] == [f"p{k}" for k in range(30)]
    test = r.diagnostics(pa.points, pb.points, pa.cov, pb.cov).w_test(noise_level=0.01)
    np.testing.assert_allclose([x["statistic"] for x in d["points"]], test.statistic, rtol=1e-12)
    np.testing.assert_allclose([x["p_value"] for x in d["points"]], test.p_value, rtol=1e-12, atol=1e-300)
    assert d["n_points"] == 24 and d["dof"] == 3 * 24 - 7


def test_robust_text_table(cli, blundered_files):
    a, b, p, dst, out = blundered_files
    code, text, err = cli(["fit", a, b, "--robust"])
    assert code == 0, err
    lines = text.splitlines()
    summary = next(line for line in lines if line.startswith("robust "))
    assert "24 of 30 points are inliers" in summary and "(estimated)" in summary
    start = next(i for i, line in enumerate(lines) if line.startswith("points against the fit"))
    assert "τ-test" in lines[start]
    head = lines[start + 1].split()
    assert head == ["id", "src", "line", "dst", "line", "|e|", "eᵀWe", "test", "p-value", "inlier"]
    rows = [line.split() for line in lines[start + 2:start + 32]]
    assert [r[0] for r in rows] == [f"p{k}" for k in range(30)]
    assert [r[-1] == "yes" for r in rows] == list(~out)


def test_gps_the_robust_fit_keeps_the_five_stations(cli):
    code, text, err = cli(["fit", GPS / "istanbul_1997.csv", GPS / "istanbul_1998.csv", "--robust", "--json"])
    assert code == 0
    d = json.loads(text)
    assert d["robust"]["n_inliers"] == 5 and [x["id"] for x in d["points"]] == ["P1", "P2", "P3", "P4", "P5"]
    # P1 is the worst station by the τ-test (docs/outliers.md)
    assert max(d["points"], key=lambda x: x["statistic"])["id"] == "P1"


@pytest.mark.parametrize("args,message", [
    (["--noise-level", "0.1"], "--noise-level is an option of --robust"),
    (["--seed", "4"], "--seed is an option of --robust"),
    (["--robust", "--method", "isotropic"], "--robust fits by the ML method; --method isotropic cannot"),
    (["--robust", "--noise-level", "-1"], "--noise-level must be a finite number > 0, got -1.0"),
    (["--robust", "--noise-level", "nan"], "--noise-level must be a finite number > 0, got nan"),
    (["--robust", "--seed", "-2"], "--seed must be non-negative, got -2"),
])
def test_option_errors_are_one_line(cli, blundered_files, args, message):
    a, b, *_ = blundered_files
    code, text, err = cli(["fit", a, b, *args])
    assert code == 2 and text == ""
    assert err.count("\n") == 1 and message in err


def test_robust_needs_four_points(cli, tmp_path):
    p = random_problem(1, n=3, noise=0.01)
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    write_points_csv(a, p.src)
    write_points_csv(b, p.dst)
    code, text, err = cli(["fit", a, b, "--robust"])
    assert code == 2 and f"{a} and {b} have 3 paired point(s); --robust needs at least 4" in err
