"""The time offset estimated jointly with the alignment (estimate_time_offset, evaluate(...,
estimate_time_offset=True), sim3fit traj --estimate-time-offset): recovered within its standard
deviation and calibrated over a seeded Monte Carlo; its failure modes reported, not hidden."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import sim3fit
from sim3fit import trajectory as tj

DT = 0.037
T = sim3fit.Similarity.from_rotvec([0.1, -0.2, 0.3], [4.0, -1.0, 2.0], 1.7)


def path(t):
    return np.stack([3 * np.sin(0.4 * t), 2 * np.cos(0.3 * t), 0.5 * np.sin(0.7 * t)], axis=1)


def scene(seed, noise=0.01, length=20.0, dt=DT):
    """A reference at 100 Hz on a smooth 3-D curve and an estimate at 20 Hz on its own clock,
    dt behind (the reference at t_est + dt is the estimate's pose), moved by T⁻¹, with noise."""
    rng = np.random.default_rng(seed)
    t_ref = np.arange(0.0, length, 0.01)
    ref = tj.Trajectory(path(t_ref), t_ref, Rotation.from_rotvec(np.outer(0.1 * t_ref, [0, 0, 1])))
    t_est = np.arange(0.5, length - 0.5, 0.05) + rng.uniform(0, 0.01)
    p = path(t_est + dt) + noise * rng.standard_normal((t_est.size, 3))
    est = tj.Trajectory(T.inverse().apply(p), t_est, Rotation.from_rotvec(np.outer(0.1 * (t_est + dt), [0, 0, 1])))
    return ref, est


def test_the_offset_is_recovered_and_its_std_calibrated():
    z = []
    for seed in range(60):
        ref, est = scene(seed)
        to = tj.estimate_time_offset(ref, est, parameters="similarity")
        assert to.converged, to.message
        z.append((to.value - DT) / to.std)
    z = np.array(z)
    assert abs(z.mean()) < 3.0 / np.sqrt(z.size)  # unbiased to its standard error
    assert 0.75 < z.std() < 1.3  # the reported std is the spread (χ²-scale ±30 % at 60 runs)


def test_evaluate_aligns_at_the_estimated_offset():
    ref, est = scene(1, noise=1e-4)
    ev = tj.evaluate(ref, est, parameters="similarity", association="interpolate", estimate_time_offset=True)
    assert ev.time_offset.value == pytest.approx(DT, abs=5 * ev.time_offset.std)
    assert ev.association.offset == ev.time_offset.value and ev.association.method == "interpolate"
    assert ev.transform.s == pytest.approx(1.7, rel=1e-4)
    assert ev.ate.translation_stats.rmse < 2e-3
    d = ev.to_dict()["time_offset"]
    assert set(d) >= {"value", "std", "std_apriori", "search", "n_poses", "converged", "message"}


def test_an_offset_outside_the_search_range_is_reported():
    ref, est = scene(2, dt=0.4)
    to = tj.estimate_time_offset(ref, est, parameters="similarity", search=(-0.2, 0.2))
    assert not to.converged and "end of the search range [-0.2, 0.2] s" in to.message
    # about the given offset, it is found
    to = tj.estimate_time_offset(ref, est, parameters="similarity", offset=0.3, search=(-0.2, 0.2))
    assert to.converged and to.value == pytest.approx(0.4, abs=5 * to.std)


def test_an_undetermined_offset_is_reported():
    """Uniform motion along a circle: a shift in time is a rotation about its axis, which the
    alignment absorbs; J does not rise, and the result says the offset is not determined."""
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 20.0, 0.01)
    circle = lambda s: np.stack([np.cos(0.5 * s), np.sin(0.5 * s), 0.2 * np.cos(s) * 0], axis=1)  # noqa: E731
    ref = tj.Trajectory(circle(t), t)
    t_est = np.arange(1.0, 19.0, 0.05)
    est = tj.Trajectory(circle(t_est + DT) + 1e-3 * rng.standard_normal((t_est.size, 3)), t_est)
    to = tj.estimate_time_offset(ref, est, parameters="similarity")
    assert not to.converged and "not determined" in to.message


def test_errors_are_named():
    ref, est = scene(3)
    with pytest.raises(ValueError, match="has no timestamps: a time offset needs both trajectories' times"):
        tj.estimate_time_offset(ref, tj.Trajectory(est.positions, None, est.orientations))
    with pytest.raises(ValueError, match="'robust' is not available"):
        tj.estimate_time_offset(ref, est, method="robust")
    with pytest.raises(ValueError, match="search must be two finite numbers of seconds with low < high"):
        tj.estimate_time_offset(ref, est, search=(0.2, -0.2))
    with pytest.raises(ValueError, match="too few to estimate a time offset"):
        tj.estimate_time_offset(ref, est, search=(-30.0, 30.0))
    with pytest.raises(ValueError, match="give association='interpolate'"):
        tj.evaluate(ref, est, estimate_time_offset=True)
    with pytest.raises(ValueError, match="it needs align=True"):
        tj.evaluate(ref, est, align=False, association="interpolate", estimate_time_offset=True)


def write_tum(path, traj):
    np.savetxt(path, np.c_[traj.timestamps, traj.positions, traj.orientations.as_quat()], fmt="%.9f")
    return str(path)


def test_cli_estimate_time_offset(cli, tmp_path):
    ref, est = scene(4)
    r, e = write_tum(tmp_path / "ref.txt", ref), write_tum(tmp_path / "est.txt", est)
    code, out, err = cli(["traj", r, e, "--estimate-time-offset", "--json"])
    assert code == 0, err
    d = json.loads(out)
    assert d["time_offset"]["value"] == pytest.approx(DT, abs=5 * d["time_offset"]["std"])
    assert d["association"]["method"] == "interpolate"
    code, out, err = cli(["traj", r, e, "--estimate-time-offset", "--time-offset-range", "0.02"])
    assert code == 1 and "time offset:" in out and err.startswith("sim3fit: the time offset was not determined")
    for extra, message in ((["--associate", "nearest"], "it takes --associate interpolate"),
                           (["--align", "none"], "not with --align none"),
                           (["--time-offset-range", "-1"], "--time-offset-range must be a finite number")):
        code, _, err = cli(["traj", r, e, "--estimate-time-offset", *extra])
        assert code == 2 and message in err and err.count("\n") == 1
    code, _, err = cli(["traj", r, e, "--time-offset-range", "0.2"])
    assert code == 2 and "--time-offset-range is an option of --estimate-time-offset" in err


def test_an_offset_near_the_end_of_the_range_but_inside_it_is_found():
    """The grid's best may be its last point while the optimum lies inside: only an optimum within
    3 standard deviations of an end counts as pressed against it (review finding)."""
    ref, est = scene(5, noise=1e-4, dt=0.49)
    to = tj.estimate_time_offset(ref, est, parameters="similarity", search=(-0.5, 0.5))
    assert to.converged, to.message
    assert to.value == pytest.approx(0.49, abs=5 * to.std)


def test_the_curvature_uses_the_same_poses_as_the_search():
    """With a slow reference (2 Hz) the curvature's step (one reference period, capped at a quarter
    of the range) stays within the poses chosen for the search."""
    rng = np.random.default_rng(6)
    t_ref = np.arange(0.0, 40.0, 0.5)
    ref = tj.Trajectory(path(t_ref), t_ref)
    t_est = np.arange(1.0, 39.0, 0.1)
    est = tj.Trajectory(path(t_est + DT) + 1e-3 * rng.standard_normal((t_est.size, 3)), t_est)
    to = tj.estimate_time_offset(ref, est, parameters="rigid", search=(-0.4, 0.4))
    assert to.converged and to.n_poses == np.sum((t_est - 0.4 - 0.2 >= 0.0) & (t_est + 0.4 + 0.2 <= t_ref[-1]))
