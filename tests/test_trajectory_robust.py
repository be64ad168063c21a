"""The robust alignment of trajectories: poses where tracking failed do not bend it (issue 14,
"optionally robust", through the robust fit of issue 12)."""

import contextlib
import io
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import sim3fit
from sim3fit.cli import main
from sim3fit.trajectory import Trajectory, align, align_robust, evaluate
from test_trajectory import drift_loop

TRUTH = sim3fit.Similarity.from_rotvec([0.02, -0.01, 0.4], [1.0, 2.0, 0.5], 1.3)


def tracked(seed, n=80, failures=0.2, truth=TRUTH):
    """ref = truth(est) up to the drift noise of est, except `failures` of the poses of est, which
    jumped by metres (a tracking failure) — placed in runs, as failures are."""
    rng = np.random.default_rng(seed)
    pos, cov = drift_loop(n)
    est = pos + np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(n, 3)))
    bad = np.zeros(n, dtype=bool)
    start = rng.integers(0, n - int(failures * n))
    bad[start:start + int(failures * n)] = True
    est[bad] += rng.normal(size=(bad.sum(), 3)) * 3.0 + np.array([5.0, -4.0, 1.0])
    t = np.arange(n) * 0.1
    return Trajectory(truth.apply(pos), timestamps=t), Trajectory(est, timestamps=t, covariances=cov), bad


def rotation_error_deg(T):
    return np.degrees(Rotation.from_matrix(T.R @ TRUTH.R.T).magnitude())


@pytest.mark.parametrize("kind", ["similarity", "rigid"])
def test_failed_poses_are_left_out_and_do_not_bend_the_alignment(kind):
    worst_robust, worst_plain = 0.0, 0.0
    for seed in range(5):
        ref, est, bad = tracked(seed)
        if kind == "rigid":  # a rigid truth for the rigid alignment
            ref = Trajectory(ref.positions / TRUTH.s, timestamps=ref.timestamps)
        r = align_robust(ref, est, parameters=kind, seed=seed)
        assert np.array_equal(~r.inliers, bad), seed  # exactly the failed poses are left out
        plain = align(ref, est, parameters=kind)  # Umeyama over all poses: bent by the failures
        worst_robust = max(worst_robust, rotation_error_deg(r.transform))
        worst_plain = max(worst_plain, rotation_error_deg(plain.transform))
        assert r.fit.n_points == (~bad).sum() and r.fit.converged
        # the robust fit is the ML fit on the poses it kept
        f = sim3fit.fit_similarity(est.positions[~bad], ref.positions[~bad], est.covariances[~bad], 0.0,
                                   parameters=kind)
        assert np.abs(f.R - r.R).max() < 1e-12
    assert worst_robust < 0.05 and worst_plain > 10 * worst_robust, (worst_robust, worst_plain)


def test_evaluate_and_the_command_line_report_the_kept_pairs(tmp_path):
    ref, est, bad = tracked(7)
    ev = evaluate(ref, est, parameters="similarity", method="robust", seed=3)
    assert ev.robust is not None and np.array_equal(~ev.robust.inliers, bad)
    assert ev.n_align == len(ref) and ev.alignment.n_points == (~bad).sum()
    d = ev.to_dict()
    assert d["robust"]["inliers"] == (~bad).sum() and d["robust"]["outlier_pairs"] == np.flatnonzero(bad).tolist()
    upper = est.covariances[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
    q = np.tile([0, 0, 0, 1.0], (len(ref), 1))
    np.savetxt(tmp_path / "ref.txt", np.c_[ref.timestamps, ref.positions, q], fmt="%.17g")
    np.savetxt(tmp_path / "est.txt", np.c_[est.timestamps, est.positions, q, upper], fmt="%.17g")
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["traj", str(tmp_path / "ref.txt"), str(tmp_path / "est.txt"), "--estimator", "robust",
                     "--seed", "3", "--json"])
    assert code == 0 and err.getvalue() == ""
    doc = json.loads(out.getvalue())
    assert doc["robust"]["outlier_pairs"] == np.flatnonzero(bad).tolist()
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        main(["traj", str(tmp_path / "ref.txt"), str(tmp_path / "est.txt"), "--estimator", "robust"])
    assert f"robust: {(~bad).sum()} of {len(ref)} pairs kept" in out.getvalue()


def test_the_robust_alignment_refuses_what_it_cannot_do():
    ref, est, _ = tracked(1)
    with pytest.raises(ValueError, match="the robust alignment aligns: kind 'none' aligns nothing"), \
            pytest.warns(DeprecationWarning):
        align_robust(ref, est, kind="none")
    with pytest.raises(ValueError, match="needs at least 4"):
        align_robust(ref, est, n_align=3)


YAW = sim3fit.Similarity.from_rotvec([0.0, 0.0, 0.7], [1.0, 2.0, 0.5], 1.3)


def tracked_yaw(seed, scale=1.3):
    """tracked() with a truth that turns about z only (rpg's posyaw; scale 1 for the rigid one)."""
    truth = sim3fit.Similarity(YAW.R, YAW.t, scale)
    return (*tracked(seed, truth=truth), truth)


@pytest.mark.parametrize("parameters,scale", [("rigid", 1.0), ("similarity", 1.3)])
def test_robust_posyaw_leaves_out_the_failures_and_turns_about_z_only(parameters, scale):
    for seed in range(4):
        ref, est, bad, truth = tracked_yaw(seed, scale=scale)
        r = align_robust(ref, est, parameters=parameters, rotation_axis=(0, 0, 1), seed=seed)
        assert np.array_equal(~r.inliers, bad), seed
        assert r.fit.rotation_axis.tolist() == [0.0, 0.0, 1.0]
        assert r.fit.dof == 3 * (~bad).sum() - (5 if parameters == "similarity" else 4)  # θ, t (, s)
        # R turns about z: its z column is e_z
        np.testing.assert_allclose(r.R[:, 2], [0, 0, 1], atol=1e-12)
        assert np.degrees(Rotation.from_matrix(r.R @ truth.R.T).magnitude()) < 0.1
        # the fit is the ML fit about the axis on the poses it kept
        f = sim3fit.fit_similarity(est.positions[~bad], ref.positions[~bad], est.covariances[~bad], 0.0,
                                   parameters=parameters, rotation_axis=(0, 0, 1))
        assert np.abs(f.R - r.R).max() < 1e-12 and r.refinement_converged
        plain = align(ref, est, parameters=parameters, rotation_axis=(0, 0, 1))
        assert np.degrees(Rotation.from_matrix(plain.R @ truth.R.T).magnitude()) > 1.0  # bent by the failures


def test_robust_posyaw_through_evaluate_and_the_command_line(tmp_path):
    ref, est, bad, _ = tracked_yaw(5, scale=1.0)
    ev = evaluate(ref, est, parameters="rigid", rotation_axis=(0, 0, 1), method="robust", seed=1)
    assert np.array_equal(~ev.robust.inliers, bad) and ev.kind == "posyaw"
    upper = est.covariances[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
    q = np.tile([0, 0, 0, 1.0], (len(ref), 1))
    np.savetxt(tmp_path / "ref.txt", np.c_[ref.timestamps, ref.positions, q], fmt="%.17g")
    np.savetxt(tmp_path / "est.txt", np.c_[est.timestamps, est.positions, q, upper], fmt="%.17g")
    for metric in ("ate", "rpe"):
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main(["traj", str(tmp_path / "ref.txt"), str(tmp_path / "est.txt"), "--method", "robust",
                         "--align", "posyaw", "--scale", "--metric", metric, "--json"])
        assert code == 0, err.getvalue()
        doc = json.loads(out.getvalue())
        assert doc["robust"]["outlier_pairs"] == np.flatnonzero(bad).tolist() and doc["align"] == "posyaw"
