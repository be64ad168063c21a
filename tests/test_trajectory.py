"""sim3fit.trajectory: the readers' malformed-input corpus and fuzzing, the association against a
slow sequential twin, the posyaw closed form against scipy, the ML alignment at the KCR bound by
Monte Carlo (a loop whose drift uncertainty grows along the path), and `sim3fit traj`."""

import contextlib
import io
import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

import sim3fit
from sim3fit import trajectory as tj
from sim3fit.cli import main

CORPUS = Path(__file__).parent / "corpus" / "traj"
FUZZ = settings(max_examples=100, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# --- readers ------------------------------------------------------------------------------------

# (file, format, regular expression of the error after "<path>: ")
BAD = [
    ("bad_count.tum", "tum", r"line 2: 7 value\(s\), expected 8 as on line 1$"),
    ("bad_nine.tum", "tum", r"line 1: 9 value\(s\) separated by blanks, expected 8, 14 or 20 for the TUM format$"),
    ("bad_number.tum", "tum", r"line 2, column tz: 'x' is not a number$"),
    ("bad_nan.tum", "tum", r"line 2, column tz: 'nan' is not finite$"),
    ("bad_underscore.tum", "tum", r"line 1, column tz: '1_000' is not a number$"),
    ("bad_range.tum", "tum", r"line 1, column tz: 1e200 is out of range"),
    ("bad_decreasing_time.tum", "tum", r"line 2: timestamp 1.0 s is before the previous pose's 2.0 s \(line 1\); "
                                       r"timestamps must increase$"),
    ("bad_zero_quaternion.tum", "tum", r"line 1: the quaternion \(qx qy qz qw\) has norm 0, not 1"),
    ("bad_quaternion_norm.tum", "tum", r"line 1: the quaternion \(qx qy qz qw\) has norm 0.5, not 1"),
    ("bad_cov_not_psd.tum", "tum", r"line 1: covariance cxx..czz is not positive semi-definite \(eigenvalues"),
    ("bad_commas.tum", "tum", r"line 1: 1 value\(s\) .* \(the values are separated by commas: is this an EuRoC"),
    ("bad_empty.tum", "tum", r"no poses \(the file is empty or has only comments\)$"),
    ("bad_utf8.tum", "tum", r"not a text file \(invalid UTF-8\)$"),
    ("bad_reflection.kitti", "kitti", r"line 1: r11..r33 is not a rotation \(a reflection \(det < 0\)"),
    ("bad_not_rotation.kitti", "kitti", r"line 1: r11..r33 is not a rotation \(max \|RᵀR − I\| = 3;"),
    ("bad_count_euroc.csv", "euroc", r"line 1: 10 value\(s\) separated by commas, expected 8, 14, 17, 20, 23 or 29"),
    ("bad_orientation_cov_not_psd.tum", "tum", r"line 1: orientation covariance oxx..ozz is not positive "
                                               r"semi-definite \(eigenvalues"),
    ("bad_blanks_euroc.csv", "euroc", r"line 1: 1 value.*\(the values are separated by blanks: is this a TUM or KITTI file\?\)$"),
]


@pytest.mark.parametrize("name,fmt,message", BAD)
def test_malformed_files_are_refused_with_file_line_and_column(name, fmt, message):
    path = CORPUS / name
    with pytest.raises(ValueError, match="^" + str(path).replace(".", r"\.") + ": " + message):
        tj.read_trajectory(path, fmt)


def test_good_files_of_every_format():
    a = tj.read_trajectory(CORPUS / "good.tum")
    assert len(a) == 4 and a.covariances is None and a.timestamps.tolist() == [1, 2, 3, 4]
    b = tj.read_trajectory(CORPUS / "good_cov.tum")
    np.testing.assert_array_equal(b.covariances[0], [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    c = tj.read_trajectory(CORPUS / "ok_tabs_crlf.tum")  # tabs, runs of blanks, CRLF, a blank line
    np.testing.assert_array_equal(c.positions, a.positions)
    k = tj.read_trajectory(CORPUS / "good.kitti")  # found by its 12 values
    assert k.timestamps is None and k.positions[3].tolist() == [0, 1, 1]
    e = tj.read_trajectory(CORPUS / "good_euroc.csv")  # found by its commas
    np.testing.assert_array_equal(e.timestamps, a.timestamps)
    np.testing.assert_array_equal(e.positions, a.positions)
    assert not a.positions.flags.writeable and not b.covariances.flags.writeable


def test_a_repeated_timestamp_keeps_its_first_line_and_says_so():
    # as TUM fr2_desk's ground truth (line 10863) and an EuRoC V1_02 estimate (4 lines) have them
    with pytest.warns(tj.TrajectoryWarning) as caught:
        a = tj.read_trajectory(CORPUS / "ok_repeated_pose.tum")
    assert a.timestamps.tolist() == [1.0, 1.5, 2.0, 2.5] and a.positions[:, 0].tolist() == [0, 1, 2, 3]
    message = (f"{CORPUS / 'ok_repeated_pose.tum'}: line(s) 4 (as 3) give another pose at the timestamp of an "
               "earlier line; each timestamp is read once, from its first line (1 line(s) left out)")
    assert [str(w.message) for w in caught] == [message] and a.warnings == (message,)
    with pytest.warns(tj.TrajectoryWarning) as caught:
        b = tj.read_trajectory(CORPUS / "ok_repeated_line.tum")
    assert b.timestamps.tolist() == [1, 2, 3, 4] and b.positions[:, 0].tolist() == [0, 1, 2, 3]
    assert str(caught[0].message).endswith(": line(s) 3 (as 2), 5 (as 4) repeat a line exactly; line(s) 6 (as 4) "
                                           "give another pose at the timestamp of an earlier line; each timestamp "
                                           "is read once, from its first line (3 line(s) left out)")
    # the kept poses go on to subsets and the evaluation with their warning
    assert b.subset([0, 1]).warnings == b.warnings


def test_crossing_candidates_are_not_paired_and_the_pairs_keep_time_order():
    # nearest first alone takes (ref 1, est 0) at 1 ms, then (ref 0, est 1) at 21 ms: crossing in time
    ref, est = tj.read_tum(CORPUS / "assoc_cross_ref.tum"), tj.read_tum(CORPUS / "assoc_cross_est.tum")
    a = tj.associate(ref, est, max_diff=0.05)
    assert list(zip(a.ref_indices.tolist(), a.est_indices.tolist())) == [(1, 0), (2, 2), (3, 3)]
    ev = tj.evaluate(ref, est, parameters="rigid", max_diff=0.05)  # stopped with "timestamps must increase" before
    assert len(ev.association) == 3


def test_orientation_covariance_columns():
    a = tj.read_trajectory(CORPUS / "ok_orientation_cov.tum")  # 20 values: both covariances
    assert a.covariances[0, 0, 0] == 1e-4 and a.orientation_covariances.shape == (3, 3, 3)
    assert a.orientation_covariances[1, 2, 2] == 1e-4 and a.orientation_covariances[2, 0, 1] == 1e-6
    assert a.orientation_covariances[2, 1, 0] == 1e-6  # symmetric from the upper triangle
    k = tj.read_trajectory(CORPUS / "ok_orientation_cov.kitti")  # found by its 24 values
    assert k.timestamps is None and k.orientation_covariances[1, 0, 0] == 1e-5
    # they follow the poses: subset, transformed (R·Σ·Rᵀ)
    R = sim3fit.Similarity.from_rotvec([0.0, 0.0, np.pi / 2], [1, 2, 3], 2.0)
    moved = a.transformed(R).orientation_covariances
    np.testing.assert_allclose(moved[2], R.R @ a.orientation_covariances[2] @ R.R.T)
    assert a.subset([2]).orientation_covariances[0, 0, 1] == 1e-6
    assert tj.read_trajectory(CORPUS / "good_cov.tum").orientation_covariances is None


def test_every_traj_corpus_file_is_tested():
    good = {"good.tum", "good_cov.tum", "ok_tabs_crlf.tum", "good.kitti", "good_euroc.csv", "ok_repeated_pose.tum",
            "ok_repeated_line.tum", "assoc_cross_ref.tum", "assoc_cross_est.tum", "ok_orientation_cov.tum",
            "ok_orientation_cov.kitti"}
    assert {p.name for p in CORPUS.iterdir()} == good | {case[0] for case in BAD}


def test_euroc_nanoseconds_are_divided_exactly():
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "data.csv"
        ns = [1403636579763555584, 1403636579768555585, 1403636579813555456]  # 5 ms apart (float64 s: 0.24 µs)
        p.write_text("".join(f"{v},0,{i},{i * i},1,0,0,0\n" for i, v in enumerate(ns)))
        t = tj.read_euroc(p).timestamps
    from fractions import Fraction
    for v, s in zip(ns, t):
        assert abs(Fraction(s) - Fraction(v, 10**9)) <= Fraction(np.spacing(s)) / 2  # correctly rounded


def _fuzz_text():
    number = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-5, 10**19).map(str),
                       st.sampled_from(["nan", "inf", "1e400", "", "x", "1_0", "0x1", "١", "-0", "1,5", "#"]))
    row = st.lists(number, min_size=0, max_size=25)
    sep = st.sampled_from([" ", "\t", ",", ", ", "  "])
    nl = st.sampled_from(["\n", "\r\n", "\r"])
    structured = st.tuples(st.lists(row, max_size=8), sep, nl).map(lambda x: x[2].join(x[1].join(r) for r in x[0]))
    return st.one_of(structured, st.text(max_size=200), st.binary(max_size=200))


@FUZZ
@given(_fuzz_text(), st.sampled_from(["auto", "tum", "kitti", "euroc"]))
def test_fuzzed_files_give_a_trajectory_or_a_value_error(content, fmt):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "f.txt"
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content, encoding="utf-8", newline="")
        try:
            traj = tj.read_trajectory(p, fmt)
        except ValueError as exc:
            assert str(exc).startswith(str(p)) and "\n" not in str(exc)
            return
    assert len(traj) >= 1 and np.all(np.isfinite(traj.positions))
    if traj.timestamps is not None:
        assert np.all(np.diff(traj.timestamps) > 0)


# --- association --------------------------------------------------------------------------------

def _sequential_twin(t_ref, t_est, max_diff):
    """The rule as written: all candidates by (|dt|, i, j), each taken if both poses are free and no
    taken pair crosses it in time."""
    cands = sorted((abs(a - b), i, j) for i, a in enumerate(t_ref) for j, b in enumerate(t_est)
                   if abs(a - b) <= max_diff)
    pairs = []
    for _, i, j in cands:
        if all(i != p and j != q and (p < i) == (q < j) for p, q in pairs):
            pairs.append((i, j))
    return sorted(pairs)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.lists(st.integers(0, 300), min_size=1, max_size=40, unique=True),
       st.lists(st.integers(0, 300), min_size=1, max_size=40, unique=True), st.integers(0, 12),
       st.integers(-20, 20))
def test_association_equals_the_sequential_rule(ref_ms, est_ms, max_diff_ms, offset_ms):
    t_ref, t_est = np.sort(ref_ms) / 1000.0, np.sort(est_ms) / 1000.0  # ties happen often on this grid
    ref = tj.Trajectory(np.c_[t_ref, t_ref, t_ref], timestamps=t_ref)
    est = tj.Trajectory(np.c_[t_est, t_est, t_est], timestamps=t_est)
    a = tj.associate(ref, est, max_diff=max_diff_ms / 1000.0, offset=offset_ms / 1000.0)
    expected = _sequential_twin(t_ref, t_est + offset_ms / 1000.0, max_diff_ms / 1000.0)
    assert list(zip(a.ref_indices.tolist(), a.est_indices.tolist())) == expected
    np.testing.assert_array_equal(a.time_differences, t_ref[a.ref_indices] - (t_est[a.est_indices] + offset_ms / 1e3))


def test_association_arguments_and_index_matching():
    ref = tj.read_tum(CORPUS / "good.tum")
    kitti = tj.read_kitti(CORPUS / "good.kitti")
    a = tj.associate(ref, kitti)
    assert a.ref_indices.tolist() == [0, 1, 2, 3] and a.max_diff is None
    with pytest.raises(ValueError, match="has no timestamps, so poses are matched by index, but the trajectories "
                                         "have 3 and 4 poses"):
        tj.associate(ref.subset([0, 1, 2]), kitti)
    with pytest.raises(ValueError, match="max_diff must be finite and >= 0"):
        tj.associate(ref, ref, max_diff=-1)
    with pytest.raises(ValueError, match="offset must be a number of seconds"):
        tj.associate(ref, ref, offset="1")


_TRAJ_MSG = r"must be a sim3fit.trajectory.Trajectory \(e.g. from read_trajectory\), got NoneType$"


@pytest.mark.parametrize("call,match", [
    (lambda: tj.associate(None, None), r"^ref " + _TRAJ_MSG),
    (lambda: tj.associate(tj.Trajectory(np.zeros((3, 3))), None), r"^est " + _TRAJ_MSG),
    (lambda: tj.align(None, None), r"^ref " + _TRAJ_MSG),
    (lambda: tj.align_robust(tj.Trajectory(np.zeros((4, 3))), None), r"^est " + _TRAJ_MSG),
    (lambda: tj.ate(None, None), r"^ref " + _TRAJ_MSG),
    (lambda: tj.evaluate(None, None), r"^ref " + _TRAJ_MSG),
    (lambda: tj.read_tum(None), r"^path must be a str or os.PathLike, got NoneType$"),
    (lambda: tj.read_trajectory(3), r"^path must be a str or os.PathLike, got int$"),
    (lambda: tj.Trajectory("abc"), r"^trajectory: positions must be numeric, got dtype <U3$"),
    (lambda: tj.Trajectory(None), r"^trajectory: positions is required, got None$"),
    (lambda: tj.Trajectory(np.zeros((2, 3)), timestamps=["a", "b"]), r"^trajectory: timestamps must be numeric"),
])
def test_arguments_that_are_not_trajectories_are_named(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# --- posyaw -------------------------------------------------------------------------------------

def _yaw_problem(seed, n=30, noise=0.02):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(n, 3)) * [4.0, 3.0, 1.0]
    T = sim3fit.Similarity(Rotation.from_rotvec([0, 0, 2.5]).as_matrix(), [1.0, 2.0, -1.0], 0.7)
    return src, T.apply(src) + rng.normal(scale=noise, size=(n, 3)), T


@pytest.mark.parametrize("with_scale", [False, True])
def test_posyaw_closed_form_is_the_least_squares_optimum(with_scale):
    src, dst, T = _yaw_problem(1)

    def f(x):
        R = Rotation.from_rotvec([0, 0, x[0]]).as_matrix()
        e = dst - (x[4] if with_scale else 1.0) * src @ R.T - x[1:4]
        return 0.5 * np.sum(e * e)

    R, t, s = tj.posyaw_closed_form(src, dst, with_scale)
    best = minimize(f, np.r_[2.0, 0, 0, 0, 1.0], method="BFGS", options={"gtol": 1e-10})
    assert f(np.r_[np.arctan2(R[1, 0], R[0, 0]), t, s]) <= best.fun * (1 + 1e-12)
    np.testing.assert_allclose(np.r_[np.arctan2(R[1, 0], R[0, 0]), t], best.x[:4], atol=1e-6)
    if with_scale:
        assert s == pytest.approx(best.x[4], abs=1e-7)


def test_posyaw_ml_with_isotropic_covariances_equals_the_closed_form():
    """With the same isotropic covariance on the reference and exact estimate positions the ML cost is
    the least-squares one: the LM about z lands on the closed form."""
    src, dst, _ = _yaw_problem(2)
    ref = tj.Trajectory(dst, covariances=np.broadcast_to(0.01 * np.eye(3), (len(dst), 3, 3)))
    est = tj.Trajectory(src)
    for scale in (False, True):
        p = "similarity" if scale else "rigid"
        ml = tj.align(ref, est, parameters=p, rotation_axis=(0, 0, 1), method="ml")
        ls = tj.align(ref, est, parameters=p, rotation_axis=(0, 0, 1), method="isotropic")
        assert ml.converged and ml.dof == ls.dof == 3 * 30 - (5 if scale else 4)
        np.testing.assert_allclose(ml.R, ls.R, atol=1e-12)
        np.testing.assert_allclose(ml.t, ls.t, atol=1e-11)
        assert ml.s == pytest.approx(ls.s, rel=1e-12)
        np.testing.assert_allclose(ml.std_errors, ls.std_errors, rtol=1e-6)  # ε̂ absorbs the covariance's size


# --- Monte Carlo: the ML alignment at the KCR bound --------------------------------------------

def drift_loop(n=60):
    """A loop with height changes; its drift covariance grows along the path, anisotropic: larger
    along the direction of travel and across it than vertically."""
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pos = np.c_[20 * np.cos(th), 12 * np.sin(th), 1.5 * np.sin(2 * th)]
    tangent = np.c_[-np.sin(th), np.cos(th) * 0.6, np.zeros(n)]
    tangent /= np.linalg.norm(tangent, axis=1)[:, None]
    up = np.array([0, 0, 1.0])
    cov = np.empty((n, 3, 3))
    for k in range(n):
        side = np.cross(up, tangent[k])
        B = np.c_[tangent[k], side, up]
        cov[k] = (0.002 + 0.05 * k / n) ** 2 * B @ np.diag([16.0, 4.0, 0.25]) @ B.T
    return pos, cov


MC_TRIALS = 2000


@pytest.fixture(scope="module")
def monte_carlo():
    rng = np.random.default_rng(2024)
    pos, cov = drift_loop()
    n = len(pos)
    T = sim3fit.Similarity.from_rotvec([0.05, -0.1, 1.2], [5.0, -3.0, 0.4], 1.7)
    ref_var = 0.001**2  # motion capture: 1 mm
    L = np.linalg.cholesky(cov)
    est = pos + np.einsum("nij,bnj->bni", L, rng.normal(size=(MC_TRIALS, n, 3)))
    ref = T.apply(pos) + np.sqrt(ref_var) * rng.normal(size=(MC_TRIALS, n, 3))
    ml = sim3fit.fit_similarity_batch(est, ref, cov, ref_var * np.eye(3))
    assert np.all(ml.converged)

    def errors(R, t, s):
        w = Rotation.from_matrix(R @ T.R.T).as_rotvec()
        return np.c_[w, t - T.t, s - T.s]

    err_ml = errors(ml.R, ml.t, ml.s)
    err_um = np.array([errors(*[np.array([v]) for v in tj.umeyama(e, r)])[0] for e, r in zip(est, ref)])
    bound = sim3fit.kcr_bound(pos, cov, ref_var * np.eye(3), T)
    return err_ml, err_um, bound


def test_ml_alignment_reaches_the_kcr_bound_and_beats_umeyama(monte_carlo):
    err_ml, err_um, bound = monte_carlo
    blocks = {"rotation": slice(0, 3), "translation": slice(3, 6), "scale": slice(6, 7)}
    for name, b in blocks.items():
        kcr = np.trace(bound[b, b])
        mse_ml = np.mean(np.sum(err_ml[:, b] ** 2, axis=1))
        mse_um = np.mean(np.sum(err_um[:, b] ** 2, axis=1))
        # 2000 trials: the MSE of a sum of ≤ 3 squared Gaussians is within ±10 % (≥ 3σ)
        assert 0.9 < mse_ml / kcr < 1.1, (name, mse_ml / kcr)
        # measured 5.7 / 4.2 / 3.3 (docs/trajectory.md); the MSE ratio of 2000 trials is within ±15 %
        assert mse_um / mse_ml > {"rotation": 4.5, "translation": 3.4, "scale": 2.7}[name], (name, mse_um / mse_ml)


# --- the command line ---------------------------------------------------------------------------

def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def tum_pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    rng = np.random.default_rng(5)
    pos, cov = drift_loop(80)
    t = 10.0 + 0.1 * np.arange(80)
    q = Rotation.from_rotvec(np.c_[np.zeros(80), np.zeros(80), np.linspace(0, 6, 80)])
    T = sim3fit.Similarity.from_rotvec([0, 0, 0.4], [1.0, 2.0, 0.0], 1.3)
    est = pos + np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(80, 3)))
    upper = cov[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
    rows_ref = np.c_[t, T.apply(pos), (Rotation.from_matrix(T.R) * q).as_quat()]
    rows_est = np.c_[t + 0.002, est, q.as_quat(), upper]
    np.savetxt(d / "ref.txt", rows_ref, fmt="%.17g")
    np.savetxt(d / "est.txt", rows_est, fmt="%.17g")
    return str(d / "ref.txt"), str(d / "est.txt"), d


@pytest.mark.parametrize("extra", [[], ["--align", "se3", "--n-align", "20"], ["--align", "posyaw", "--scale"],
                                   ["--estimator", "ml"], ["--align", "posyaw", "--estimator", "ml"],
                                   ["--align", "none"]])
def test_cli_traj_runs(tum_pair, extra):
    ref, est, _ = tum_pair
    code, out, err = _run(["traj", ref, est, *extra])
    assert code == 0 and err == "", err
    assert "pairs: 80 of 80" in out and "ATE translation [m]: rmse" in out


def test_cli_traj_json_and_plot(tum_pair):
    ref, est, d = tum_pair
    code, out, err = _run(["traj", ref, est, "--estimator", "ml", "--json", "--plot", str(d / "p.png")])
    assert code == 0 and err == ""
    doc = json.loads(out)
    assert doc["pairs"] == 80 and doc["alignment"]["method"] == "ml" and doc["ate"]["translation"]["rmse"] > 0
    assert doc["transform"]["s"] == pytest.approx(1.3, rel=0.02)
    assert (d / "p.png").stat().st_size > 10_000


@pytest.mark.parametrize("extra,message", [
    (["--n-align", "2"], r"^sim3fit: error: --n-align must be an integer >= 3, got 2$"),
    (["--scale"], r"^sim3fit: error: --scale is for --align posyaw"),
    (["--max-diff", "-1"], r"^sim3fit: error: --max-diff must be a finite number of seconds >= 0, got -1$"),
    (["--offset", "nan"], r"^sim3fit: error: --offset must be a finite number of seconds, got nan$"),
    (["--offset", "100"], r"^sim3fit: error: no poses of .* are within 0.01 s of each other"),
    (["--max-gap", "1"], r"^sim3fit: error: --max-gap is an option of --associate interpolate$"),
    (["--associate", "interpolate", "--max-diff", "0.02"], r"^sim3fit: error: --max-diff is the nearest association's"),
    (["--associate", "interpolate", "--max-gap", "-2"], r"^sim3fit: error: --max-gap must be a finite number of "
                                                         r"seconds >= 0, got -2$"),
    (["--associate", "interpolate", "--offset", "1e4"], r"^sim3fit: error: no pose of .* is within the time span of "),
    (["--format", "euroc"], r"^sim3fit: error: .*ref.txt: line 1: 1 value\(s\) separated by commas"),
    (["--align", "bogus"], r"^sim3fit traj: error: argument --align: invalid choice"),
])
def test_cli_traj_errors_are_one_line(tum_pair, extra, message):
    ref, est, _ = tum_pair
    code, out, err = _run(["traj", ref, est, *extra])
    assert code == 2 and out == ""
    assert len(err.splitlines()) == 1 and __import__("re").search(message, err.strip()), err


def test_cli_traj_ml_without_covariances_and_degenerate_geometry(tum_pair, tmp_path):
    ref, _, _ = tum_pair
    code, _, err = _run(["traj", ref, ref, "--estimator", "ml"])
    assert code == 2 and "needs position covariances" in err
    line = np.c_[np.arange(5.0), np.c_[np.arange(5.0), np.zeros(5), np.zeros(5)], np.tile([0, 0, 0, 1.0], (5, 1))]
    np.savetxt(tmp_path / "line.txt", line)
    code, out, err = _run(["traj", str(tmp_path / "line.txt"), str(tmp_path / "line.txt")])
    assert code == 1 and err.startswith("sim3fit: degenerate geometry: cannot align the first 5 poses of est to ref")
    assert len(err.splitlines()) == 1


def test_cli_traj_alignment_that_does_not_converge_says_so(tum_pair, monkeypatch):
    """The report is printed, then one stderr line with the fit's message, exit 1 (as sim3fit fit)."""
    import dataclasses

    import sim3fit.trajectory as traj

    real = traj.evaluate

    def stalled(*a, **kw):
        ev = real(*a, **kw)
        fit = dataclasses.replace(ev.alignment, converged=False, message="maximum number of iterations (1) reached")
        return dataclasses.replace(ev, alignment=fit)

    monkeypatch.setattr(traj, "evaluate", stalled)
    ref, est, _ = tum_pair
    code, out, err = _run(["traj", ref, est, "--estimator", "ml"])
    assert code == 1 and out != ""
    assert err == "sim3fit: the alignment did not converge: maximum number of iterations (1) reached\n"


def test_method_names_the_estimator_as_in_fit_similarity_and_estimator_still_works(tum_pair):
    # one name across the package (docs/conventions.md, "Vocabulary"); estimator= is the older one
    ref, est = tj.read_tum(tum_pair[0]), tj.read_tum(tum_pair[1])
    a = tj.evaluate(ref, est, parameters="rigid", method="isotropic")
    with pytest.warns(DeprecationWarning, match=r"^evaluate\(estimator=...\) is deprecated: use method="):
        b = tj.evaluate(ref, est, parameters="rigid", estimator="isotropic")
    assert np.array_equal(a.alignment.R, b.alignment.R) and a.estimator == a.method == "isotropic"
    with pytest.warns(DeprecationWarning, match=r"^align\(estimator=...\) is deprecated: use method="):
        c = tj.align(*tj.associate(ref, est).apply(ref, est), parameters="rigid", estimator="isotropic")
    assert np.array_equal(a.alignment.R, c.R)
    with pytest.raises(ValueError, match=r"^method='ml' and estimator='isotropic' name the same choice: give one"), \
            pytest.warns(DeprecationWarning):
        tj.evaluate(ref, est, method="ml", estimator="isotropic")
    with pytest.raises(ValueError, match=r"^method must be one of \('isotropic', 'ml', 'robust'\), got 'lsq'$"):
        tj.align(*tj.associate(ref, est).apply(ref, est), method="lsq")
    for flag in ("--method", "--estimator"):
        code, out, err = _run(["traj", str(tum_pair[0]), str(tum_pair[1]), "--align", "se3", flag, "isotropic"])
        assert code == 0 and "alignment: se3 (isotropic)" in out, err
