"""Bad input: a ValueError naming the argument and the problem (library), one line and a non-zero
exit (command line)."""

import json
import subprocess
import sys

import numpy as np
import pytest

import sim3fit
import sim3fit.trajectory
from sim3fit.problems import random_problem

P = random_problem(3, n=6, noise=0.01)


@pytest.mark.parametrize("kwargs,match", [
    (dict(src=np.zeros((5, 2)), dst=np.zeros((5, 2))), r"src must have shape \(N, 3\)"),
    (dict(src=P.src, dst=P.dst[:5]), r"src and dst must have the same shape"),
    (dict(src=P.src[:2], dst=P.dst[:2]), r"src has 2 points; at least 3"),
    (dict(src=np.where(np.arange(18).reshape(6, 3) == 4, np.nan, P.src), dst=P.dst), r"src contains NaN or Inf \(first at point 1\)"),
    (dict(src=P.src, dst=np.where(np.arange(18).reshape(6, 3) == 0, np.inf, P.dst)), r"dst contains NaN or Inf"),
    (dict(src=P.src, dst=P.dst, src_cov=np.ones((6, 2)), dst_cov=1.0),
     r"src_cov must be a scalar variance, \(N,\) variances, \(N, 3\) per-axis variances, \(3, 3\) or "
     r"\(6, 3, 3\) for 6 points, got shape \(6, 2\)$"),
    (dict(src=P.src, dst=P.dst, src_cov=np.ones((5, 3, 3)), dst_cov=1.0), r"src_cov must be .* got shape \(5, 3, 3\)"),
    (dict(src=P.src, dst=P.dst, src_cov=np.ones((3, 6)), dst_cov=1.0), r"got shape \(3, 6\); did you mean src_cov\.T\?"),
    (dict(src=P.src, dst=P.dst, src_cov=-1.0, dst_cov=1.0), r"src_cov as a scalar is a variance and must be finite and >= 0, got -1\.0"),
    (dict(src=P.src, dst=P.dst, src_cov=1.0), r"dst_cov is None but src_cov is given: .* pass dst_cov=0 if these points are exact"),
    (dict(src=P.src, dst=P.dst, dst_cov=np.eye(3)), r"src_cov is None but dst_cov is given"),
    (dict(src=P.src, dst=P.dst, src_cov=1.0, dst_cov=np.array([[1, 0.5, 0], [0, 1, 0], [0, 0, 1.0]])), r"dst_cov\[0\] is not symmetric"),
    (dict(src=P.src, dst=P.dst, src_cov=np.diag([1.0, -1e-3, 1.0]), dst_cov=1.0), r"src_cov\[0\] is not positive semi-definite"),
    (dict(src=P.src, dst=P.dst, src_cov=np.ones(6), dst_cov=-np.ones((6, 3))), r"dst_cov\[0\] is not positive semi-definite"),
    (dict(src=P.src, dst=P.dst, src_cov=np.zeros((3, 3)), dst_cov=np.diag([1.0, 0.0, 1.0])), r"singular"),
    (dict(src=np.ones((6, 3)), dst=P.dst), r"src: all points coincide"),
    (dict(src=np.outer(np.arange(6.0), [1, 2, 3]) + 4e6, dst=P.dst), r"src: the points lie on a line"),
    (dict(src=P.src, dst=np.outer(np.arange(6.0), [1, -2, 0.5])), r"dst: the points lie on a line"),
    (dict(src=[["a", "b", "c"]] * 4, dst=P.dst[:4]), r"src must be numeric|src cannot be converted"),
    (dict(src=P.src + 0j, dst=P.dst), r"src must be real"),
])
def test_fit_similarity_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        sim3fit.fit_similarity(**kwargs)


def test_bad_options():
    with pytest.raises(ValueError, match="method must be one of"):
        sim3fit.fit_similarity(P.src, P.dst, method="umeyama")
    with pytest.raises(ValueError, match="max_iter must be a positive integer"):
        sim3fit.fit_similarity(P.src, P.dst, max_iter=0)
    with pytest.raises(ValueError, match="init must be a sim3fit.Similarity"):
        sim3fit.fit_similarity(P.src, P.dst, init=np.eye(4))


@pytest.mark.parametrize("method", ["isotropic", "ml-rotation"])
def test_init_is_refused_where_it_would_be_ignored(method):
    with pytest.raises(ValueError, match=rf"init is a starting value for the iterative method 'ml'; method '{method}'"):
        sim3fit.fit_similarity(P.src, P.dst, method=method, init=sim3fit.Similarity(np.eye(3), np.zeros(3)))


def test_lists_and_integers_are_promoted():
    f = sim3fit.fit_similarity(P.src.tolist(), P.dst.astype(np.float32), np.eye(3, dtype=int), [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    g = sim3fit.fit_similarity(P.src, P.dst.astype(np.float32).astype(float))
    assert f.cost == pytest.approx(g.cost, rel=1e-12)


def test_similarity_rejects_reflections_and_bad_values():
    with pytest.raises(ValueError, match="reflection"):
        sim3fit.Similarity(np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    with pytest.raises(ValueError, match="not orthonormal"):
        sim3fit.Similarity(2 * np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="s must be a finite positive number"):
        sim3fit.Similarity(np.eye(3), np.zeros(3), -1.0)
    with pytest.raises(ValueError, match="t must have 3 elements"):
        sim3fit.Similarity(np.eye(3), np.zeros(2))


# --- command line --------------------------------------------------------------------------


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


GOOD = "id,x,y,z\na,0,0,0\nb,1,0,0\nc,0,1,0\nd,0,0,1\n"
GOOD2 = "id,x,y,z\na,1,2,3\nb,3,2,3\nc,1,4,3\nd,1,2,5\n"


@pytest.mark.parametrize("text,match", [
    ("", "empty file"),
    ("# only a comment\n", "empty file"),
    ("x,y,z\n", "no data rows"),
    ("1,2,3\n4,5,6\n", "no header row"),
    ("x,y,w\n1,2,3\n", "unknown column"),
    ("x,y\n1,2\n", "missing column"),
    ("x,y,z,cxx,cyy\n1,2,3,1,1\n", "covariance columns must be all six"),
    ("x,y,z\n1,2\n", "line 2: 2 fields, but the header has 3"),
    ("x,y,z\n1,2,abc\n", "line 2, column z: 'abc' is not a number"),
    ("x,y,z\n1,2,nan\n", "not finite"),
    ("id,x,y,z\na,1,2,3\na,2,3,4\n", "duplicate id 'a'"),
    ("x,x,y,z\n1,1,2,3\n", "duplicate column"),
    ("x,y,z,cxx,cxy,cxz,cyy,cyz,czz\n1,2,3,1,0,0,-1,0,1\n", "line 2: .*not positive semi-definite"),
])
def test_cli_rejects_malformed_csv(cli, tmp_path, text, match):
    src = write(tmp_path, "src.csv", text)
    dst = write(tmp_path, "dst.csv", GOOD2)
    code, out, err = cli(["fit", src, dst])
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("sim3fit: error:")
    assert "Traceback" not in err
    import re

    assert re.search(match, err), err


def test_cli_mismatched_files(cli, tmp_path):
    src = write(tmp_path, "src.csv", GOOD)
    code, _, err = cli(["fit", src, write(tmp_path, "d.csv", "x,y,z\n1,2,3\n3,2,3\n1,4,3\n1,2,5\n")])
    assert code == 2 and "has an id column but" in err
    code, _, err = cli(["fit", write(tmp_path, "s.csv", "x,y,z\n0,0,0\n1,0,0\n0,1,0\n"),
                            write(tmp_path, "d2.csv", "x,y,z\n1,2,3\n3,2,3\n1,4,3\n1,2,5\n")])
    assert code == 2 and "matched by row order, so the counts must agree" in err
    other = write(tmp_path, "o.csv", GOOD2.replace("d,1,2,5", "e,1,2,5"))
    code, _, err = cli(["fit", src, other])
    assert code == 2 and "2 unmatched id(s): d (only in" in err
    code, out, err = cli(["fit", src, other, "--allow-unmatched", "--json"])
    assert code == 0
    d = json.loads(out)
    assert d["ids"] == ["a", "b", "c"] and len(d["unmatched_ids"]) == 2


def test_cli_fit_json_keys_and_ids_matching(cli, tmp_path):
    src = write(tmp_path, "src.csv", GOOD)
    # the same points, rows shuffled: id matching must undo the shuffle
    lines = GOOD2.strip().split("\n")
    dst = write(tmp_path, "dst.csv", "\n".join([lines[0]] + lines[1:][::-1]) + "\n")
    code, out, err = cli(["fit", src, dst, "--json"])
    assert code == 0, err
    d = json.loads(out)
    for key in ("R", "t", "s", "cost", "dof", "noise_level", "covariance", "covariance_apriori",
                "std_errors", "p_value", "iterations", "converged", "method"):
        assert key in d
    assert d["s"] == pytest.approx(2.0)
    np.testing.assert_allclose(d["t"], [1, 2, 3], atol=1e-12)
    code, out, err = cli(["fit", src, dst, "--rigid"])
    assert code == 0 and "rigid" in out


def test_cli_usage_errors_are_one_line(cli):
    code, _, err = cli(["fit", "a.csv"])
    assert code == 2 and err.count("\n") == 1
    code, _, err = cli(["fit", "missing1.csv", "missing2.csv"])
    assert code == 2 and "missing1.csv: no such file" in err
    code, _, err = cli(["frobnicate"])
    assert code == 2 and err.count("\n") == 1


def test_cli_help_and_reproduce_table2_as_a_real_process():
    r = subprocess.run([sys.executable, "-m", "sim3fit.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "fit" in r.stdout and "reproduce" in r.stdout
    r = subprocess.run([sys.executable, "-m", "sim3fit.cli", "fit", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "cxx,cxy,cxz,cyy,cyz,czz" in r.stdout and "exit status" in r.stdout
    r = subprocess.run([sys.executable, "-m", "sim3fit.cli", "reproduce", "table2", "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["methods"]["ml"]["converged"]


def test_near_collinear_points_warn_and_report_it():
    rng = np.random.default_rng(0)
    line = np.outer(np.linspace(-1, 1, 20), [1.0, 2.0, -1.0])
    src = line + 1e-5 * rng.standard_normal((20, 3))
    T = sim3fit.Similarity.from_rotvec([0.1, 0.2, 0.3], [1, 2, 3], 1.5)
    with pytest.warns(sim3fit.GeometryWarning, match="nearly collinear"):
        f = sim3fit.fit_similarity(src, T.apply(src), np.eye(3) * 1e-8, np.eye(3) * 1e-8)
    assert any("nearly collinear" in w for w in f.warnings)
    # a well-spread cloud does not warn
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        g = sim3fit.fit_similarity(P.src, P.dst, P.src_cov, P.dst_cov)
    assert g.warnings == ()


def test_mirrored_data_warn_and_stay_a_rotation():
    mirror = np.diag([1.0, 1.0, -1.0])
    src = random_problem(4, n=15, noise=0.0).src
    with pytest.warns(sim3fit.GeometryWarning, match="mirror image"):
        f = sim3fit.fit_similarity(src, src @ mirror, method="isotropic")
    assert np.linalg.det(f.R) == pytest.approx(1.0)
    with pytest.warns(sim3fit.GeometryWarning, match="mirror image"):
        g = sim3fit.fit_similarity(src, src @ mirror)
    assert np.linalg.det(g.R) == pytest.approx(1.0)


def test_cli_degenerate_geometry_exits_1(cli, tmp_path):
    src = write(tmp_path, "s.csv", "x,y,z\n0,0,0\n1,1,1\n2,2,2\n3,3,3\n")
    code, _, err = cli(["fit", src, write(tmp_path, "d.csv", GOOD2.replace("id,", "").replace("a,", "").replace("b,", "").replace("c,", "").replace("d,", ""))])
    assert code == 1 and err.startswith("sim3fit: degenerate geometry: src: the points lie on a line")


@pytest.mark.parametrize("gtol", [-1.0, float("nan"), float("inf"), "0", True])
def test_gtol_must_be_finite_and_non_negative(gtol):
    with pytest.raises(ValueError, match=r"gtol must be a finite number >= 0, got"):
        sim3fit.fit_similarity(P.src, P.dst, gtol=gtol)
    with pytest.raises(ValueError, match=r"gtol must be a finite number >= 0, got"):
        sim3fit.fit_rotation(P.src, P.dst, gtol=gtol)
    with pytest.raises(ValueError, match=r"gtol must be a finite number >= 0, got"):
        sim3fit.fit_similarity_batch(P.src[None], P.dst[None], gtol=gtol)


def test_huge_counts_are_limits_not_tracebacks():
    """Counts beyond a C int (the core's) are the same as the largest: no TypeError from the binding."""
    f = sim3fit.fit_similarity(P.src, P.dst, max_iter=2**40, threads=2**40)
    g = sim3fit.fit_similarity(P.src, P.dst)
    assert f.converged and f.cost == g.cost
    assert sim3fit.fit_rotation(P.src, P.dst, max_iter=2**40, threads=2**40).converged
    assert sim3fit.fit_similarity_batch(P.src[None], P.dst[None], max_iter=2**40, threads=2**40).converged.all()
    assert sim3fit.fit_similarity(P.src, P.dst, method="ml-rotation", max_iter=2**40).converged


@pytest.mark.parametrize("init,match", [
    (sim3fit.Similarity(np.eye(3), np.zeros(3), 1e200), r"init\.s = 1e\+200 is not a usable starting scale"),
    (sim3fit.Similarity(np.eye(3), np.zeros(3), 1e-200), r"init\.s = 1e-200 is not a usable starting scale"),
    (sim3fit.Similarity(np.eye(3), [1e300, 0.0, 0.0]), r"init\.t has components of magnitude 1e\+300 > 1e\+150"),
])
def test_unusable_starts_are_named(init, match):
    with pytest.raises(ValueError, match=match):
        sim3fit.fit_similarity(P.src, P.dst, init=init)


def test_rotation_warning_points_at_the_callers_line():
    mirrored = P.src * np.array([1.0, 1.0, -1.0])
    with pytest.warns(sim3fit.GeometryWarning, match="mirror image") as record:
        sim3fit.fit_rotation(P.src, mirrored)
    assert record[0].filename == __file__
    with pytest.warns(sim3fit.GeometryWarning, match="mirror image") as record:
        sim3fit.fit_similarity(P.src, mirrored)
    assert record[0].filename == __file__


@pytest.mark.parametrize("call,match", [
    (lambda: sim3fit.fit_similarity(np.zeros((3, 20)), np.zeros((3, 20))),
     r"^src must have shape \(N, 3\), got \(3, 20\); did you mean src.T\?$"),
    (lambda: sim3fit.fit_similarity(np.ones((20, 3)), np.zeros((3, 20))),
     r"^dst must have shape \(N, 3\), got \(3, 20\); did you mean dst.T\?$"),
    (lambda: sim3fit.fit_similarity(np.zeros((3, 3, 20)), np.zeros((3, 3, 20))), r"^src must have shape \(N, 3\), got \(3, 3, 20\)$"),
    (lambda: sim3fit.fit_similarity_batch(np.zeros((4, 3, 20)), np.zeros((4, 3, 20))),
     r"^src must have shape \(B, N, 3\), got \(4, 3, 20\); did you mean src.transpose\(0, 2, 1\)\?$"),
    (lambda: sim3fit.trajectory.Trajectory(np.zeros((3, 20))),
     r"^trajectory: positions must have shape \(N, 3\), got \(3, 20\); did you mean positions.T\?$"),
])
def test_points_given_as_columns_get_the_transpose_as_a_hint(call, match):
    with pytest.raises(ValueError, match=match):
        call()
