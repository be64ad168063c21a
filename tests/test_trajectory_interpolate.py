"""The interpolated association (associate(method="interpolate"), sim3fit traj --associate
interpolate): the reference at the estimate's timestamps, positions linearly and orientations by
slerp, never extrapolated; checked against scipy's Slerp and numpy's interp, on motions that
linear interpolation and slerp reproduce exactly, and through the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from sim3fit import trajectory as tj


def uniform_motion(times, v=(0.5, -0.2, 0.1), w=(0.05, 0.1, 0.3), p0=(1.0, 2.0, 3.0)):
    """Constant velocity and constant angular velocity about a fixed axis: what linear
    interpolation of positions and slerp of orientations reproduce exactly."""
    times = np.asarray(times, float)
    p = np.asarray(p0) + np.outer(times, v)
    R = Rotation.from_rotvec(np.outer(times, w))
    return p, R


def trajectory(times, covariances=None, **kw):
    p, R = uniform_motion(times, **kw)
    return tj.Trajectory(p, times, R, covariances)


def test_uniform_motion_is_reproduced_at_other_times():
    ref = trajectory(np.arange(0.0, 10.01, 0.1))
    est_times = np.arange(0.013, 9.99, 0.033)
    est = trajectory(est_times)
    a = tj.associate(ref, est, method="interpolate")
    assert a.method == "interpolate" and len(a) == len(est) and a.n_outside == 0
    r, e = a.apply(ref, est)
    np.testing.assert_array_equal(r.timestamps, e.timestamps)
    np.testing.assert_allclose(r.positions, e.positions, atol=1e-12)
    assert np.max((r.orientations.inv() * e.orientations).magnitude()) < 1e-12
    ev = tj.evaluate(ref, est, association="interpolate", align=False)
    assert ev.ate.translation_stats.max < 1e-12 and ev.ate.rotation_stats.max < 1e-9


def test_equal_to_scipys_slerp_and_numpys_interp():
    rng = np.random.default_rng(3)
    t_ref = np.cumsum(rng.uniform(0.02, 0.2, 80))
    p = np.cumsum(rng.normal(size=(80, 3)), axis=0)
    R = Rotation.from_rotvec(np.cumsum(rng.normal(scale=0.2, size=(80, 3)), axis=0))
    ref = tj.Trajectory(p, t_ref, R)
    t_est = np.sort(rng.uniform(t_ref[0] - 1.0, t_ref[-1] + 1.0, 300))
    est = tj.Trajectory(np.zeros((300, 3)), t_est, Rotation.identity(300))
    a = tj.associate(ref, est, method="interpolate", offset=0.05)
    r, e = a.apply(ref, est)
    tau = t_est + 0.05
    inside = (tau >= t_ref[0]) & (tau <= t_ref[-1])
    assert len(a) == inside.sum() and a.n_outside == (~inside).sum() > 0
    np.testing.assert_array_equal(e.timestamps, t_est[inside])
    for k in range(3):
        np.testing.assert_allclose(r.positions[:, k], np.interp(tau[inside], t_ref, p[:, k]), rtol=1e-12, atol=1e-12)
    theirs = Slerp(t_ref, R)(tau[inside])
    assert np.max((r.orientations.inv() * theirs).magnitude()) < 1e-12


def test_no_extrapolation_and_exact_reference_times():
    ref = trajectory([1.0, 2.0, 3.0])
    est = trajectory([0.5, 1.0, 1.5, 3.0, 3.5])
    a = tj.associate(ref, est, method="interpolate")
    assert a.est_indices.tolist() == [1, 2, 3] and a.n_outside == 2
    r, _ = a.apply(ref, est)
    np.testing.assert_array_equal(r.positions[0], ref.positions[0])  # at a reference time: that pose
    np.testing.assert_array_equal(r.positions[2], ref.positions[2])
    assert a.ref_fractions.tolist() == [0.0, 0.5, 1.0]


def test_max_gap_leaves_out_poses_in_gaps():
    t_ref = np.r_[np.arange(0.0, 1.0, 0.1), np.arange(3.0, 4.0, 0.1)]  # a gap of 2.1 s
    ref = trajectory(t_ref)
    est = trajectory(np.arange(0.05, 3.95, 0.1))
    every = tj.associate(ref, est, method="interpolate")
    limited = tj.associate(ref, est, method="interpolate", max_gap=0.5)
    in_gap = (est.timestamps > t_ref[9]) & (est.timestamps < t_ref[10])
    assert len(every) == len(est) and every.n_in_gaps == 0
    assert limited.n_in_gaps == in_gap.sum() > 0 and len(limited) == len(est) - in_gap.sum()
    assert not np.any(in_gap[limited.est_indices])


def test_covariances_are_interpolated_as_independent_errors():
    V = np.array([np.eye(3) * (1 + k) for k in range(4)]) * 1e-4
    ref = trajectory([0.0, 1.0, 2.0, 3.0], covariances=V)
    est = trajectory([0.25, 2.5])
    r, _ = tj.associate(ref, est, method="interpolate").apply(ref, est)
    np.testing.assert_allclose(r.covariances[0], 0.75**2 * V[0] + 0.25**2 * V[1])
    np.testing.assert_allclose(r.covariances[1], 0.25 * V[2] + 0.25 * V[3])


def test_alignment_on_interpolated_poses_recovers_the_similarity():
    """The truth a polyline through the reference's poses (slerp between their orientations):
    the estimate samples it at other times, moved by T⁻¹; aligning it onto the interpolated
    reference gives T back."""
    import sim3fit

    rng = np.random.default_rng(5)
    t_ref = np.arange(0.0, 30.0, 0.5)
    p_ref = np.cumsum(rng.normal(size=(t_ref.size, 3)), axis=0)
    R_ref = Rotation.from_rotvec(np.cumsum(rng.normal(scale=0.1, size=(t_ref.size, 3)), axis=0))
    ref = tj.Trajectory(p_ref, t_ref, R_ref)
    times = np.arange(0.11, 29.4, 0.13)
    truth_p = np.stack([np.interp(times, t_ref, p_ref[:, k]) for k in range(3)], axis=1)
    truth_R = Slerp(t_ref, R_ref)(times)
    T = sim3fit.Similarity.from_rotvec([0.1, -0.2, 0.3], [4.0, -1.0, 2.0], 1.7)
    est = tj.Trajectory(T.inverse().apply(truth_p), times, Rotation.from_matrix(T.inverse().R) * truth_R)
    ev = tj.evaluate(ref, est, association="interpolate", parameters="similarity")
    assert ev.transform.s == pytest.approx(1.7, rel=1e-9)
    np.testing.assert_allclose(ev.transform.t, T.t, atol=1e-8)
    assert ev.ate.translation_stats.rmse < 1e-8 and ev.ate.rotation_stats.max < 1e-6


def test_errors_are_named():
    ref, est = trajectory([0.0, 1.0, 2.0]), trajectory([0.5, 1.5])
    with pytest.raises(ValueError, match=r"method must be one of \('nearest', 'interpolate'\)"):
        tj.associate(ref, est, method="linear")
    with pytest.raises(ValueError, match="max_gap limits the interpolation"):
        tj.associate(ref, est, max_gap=1.0)
    with pytest.raises(ValueError, match="max_gap must be finite and >= 0"):
        tj.associate(ref, est, method="interpolate", max_gap=-1.0)
    no_time = tj.Trajectory(ref.positions, None, ref.orientations)
    with pytest.raises(ValueError, match="has no timestamps: interpolation pairs poses by time"):
        tj.associate(no_time, est, method="interpolate")
    with pytest.raises(ValueError, match="no pose of .* is within the time span of"):
        tj.evaluate(ref, trajectory([5.0, 6.0, 7.0]), association="interpolate", align=False)


def write_tum(path, traj):
    q = traj.orientations.as_quat()
    np.savetxt(path, np.c_[traj.timestamps, traj.positions, q], fmt="%.9f")
    return str(path)


def test_cli_interpolate(cli, tmp_path):
    ref = write_tum(tmp_path / "ref.txt", trajectory(np.arange(0.0, 10.0, 0.1)))
    est = write_tum(tmp_path / "est.txt", trajectory(np.arange(-0.5, 10.5, 0.033)))
    code, out, err = cli(["traj", ref, est, "--associate", "interpolate", "--align", "none", "--json"])
    assert code == 0, err
    d = json.loads(out)
    assert d["association"]["method"] == "interpolate" and d["association"]["n_outside"] > 0
    assert d["pairs"] + d["association"]["n_outside"] == d["est_poses"]
    assert d["ate"]["translation"]["rmse"] < 1e-6
    code, out, err = cli(["traj", ref, est, "--associate", "interpolate", "--max-gap", "0.5", "--align", "none"])
    assert code == 0 and "reference interpolated at the estimate's times" in out and "outside its time span" in out


def test_an_empty_reference_is_named():
    empty = tj.Trajectory(np.zeros((0, 3)), np.zeros(0), name="gt.txt")
    with pytest.raises(ValueError, match="gt.txt has no poses to interpolate"):
        tj.associate(empty, trajectory([0.5, 1.5]), method="interpolate")


def test_cli_flags_given_at_their_default_are_still_refused_where_they_do_not_apply(cli, tmp_path):
    ref = write_tum(tmp_path / "ref.txt", trajectory(np.arange(0.0, 10.0, 0.1)))
    est = write_tum(tmp_path / "est.txt", trajectory(np.arange(0.05, 9.9, 0.033)))
    for extra, message in ((["--associate", "interpolate", "--max-diff", "0.01"], "--max-diff is the nearest"),
                           (["--time-offset-range", "0.5"], "--time-offset-range is an option of")):
        code, _, err = cli(["traj", ref, est, "--align", "none", *extra])
        assert code == 2 and message in err
