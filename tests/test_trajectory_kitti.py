"""The KITTI odometry metric (sim3fit.trajectory.kitti_error) against an independent float64
implementation of the devkit's definition, written here from its description (Geiger et al.
2012; the devkit's evaluate_odometry.cpp): plain loops over 4×4 matrices, the last frame found by
walking the path, the angle from the error matrix by atan2 — nothing shared with the library."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim3fit import trajectory as tj

LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


def matrices(traj):
    """4×4 pose matrices T = [R | p; 0 0 0 1] (body to world)."""
    T = np.zeros((len(traj), 4, 4))
    T[:, :3, :3] = traj.orientations.as_matrix()
    T[:, :3, 3] = traj.positions
    T[:, 3, 3] = 1.0
    return T


def angle_of(R):
    """The rotation angle of a 3×3 rotation matrix, accurate at every angle: atan2 of the skew
    part's size and the symmetric part (cos θ = (tr R − 1)/2, sin θ = |vee(R − Rᵀ)|/2)."""
    s = 0.5 * math.sqrt((R[2, 1] - R[1, 2]) ** 2 + (R[0, 2] - R[2, 0]) ** 2 + (R[1, 0] - R[0, 1]) ** 2)
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    return math.atan2(s, c)


def devkit_definition(gt, est, lengths=LENGTHS, step=10, float32_path=False):
    """[(first, last, length, t_err / length, r_err / length [rad/m])] in the devkit's order: for
    every step-th first frame, for every length, the first frame whose distance along the
    ground truth from the first exceeds the length; E = (est_i⁻¹·est_j)⁻¹·(gt_i⁻¹·gt_j).
    float32_path: the path accumulated in float32, as the devkit does."""
    G, P = matrices(gt), matrices(est)
    dtype = np.float32 if float32_path else np.float64
    dist = [dtype(0.0)]
    for i in range(1, len(G)):
        d = G[i, :3, 3] - G[i - 1, :3, 3]
        dist.append(dtype(dist[-1] + dtype(math.sqrt(float(d @ d)))))
    out = []
    for first in range(0, len(G), step):
        for length in lengths:
            last = -1
            for i in range(first, len(G)):
                if dist[i] > dist[first] + dtype(length):
                    last = i
                    break
            if last == -1:
                continue
            delta_gt = np.linalg.inv(G[first]) @ G[last]
            delta_est = np.linalg.inv(P[first]) @ P[last]
            E = np.linalg.inv(delta_est) @ delta_gt
            out.append((first, last, length, math.sqrt(float(E[:3, 3] @ E[:3, 3])) / length,
                        angle_of(E[:3, :3]) / length))
    return out


def drive(seed, n=1400, step=0.9):
    """A car-like ground truth (≈ n·step metres of smooth turns and a little pitch) and an
    estimate that drifts: a slowly growing heading error and a scale error, plus noise."""
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(0.02 * np.sin(np.arange(n) / 60.0) + 0.002 * rng.standard_normal(n))
    pitch = 0.01 * np.sin(np.arange(n) / 200.0)
    R = Rotation.from_euler("zy", np.stack([yaw, pitch], axis=1))
    forward = R.apply([1.0, 0.0, 0.0]) * step * (1 + 0.1 * np.sin(np.arange(n) / 30.0))[:, None]
    p = np.concatenate([[np.zeros(3)], np.cumsum(forward[:-1], axis=0)])
    gt = tj.Trajectory(p, None, R)
    drift = Rotation.from_rotvec(np.outer(np.linspace(0, 0.05, n), [0.1, 0.2, 1.0]))
    Re = drift * R * Rotation.from_rotvec(0.002 * rng.standard_normal((n, 3)))
    pe = 1.01 * drift.apply(p) + 0.05 * rng.standard_normal((n, 3))
    return gt, tj.Trajectory(pe, None, Re)


@pytest.fixture(scope="module")
def pair():
    return drive(0)


def test_kitti_equals_the_devkits_definition(pair):
    gt, est = pair
    ours = tj.kitti_error(gt, est)
    theirs = devkit_definition(gt, est)
    assert len(theirs) == ours.first.size > 500
    f, l, L, t, r = (np.array(c) for c in zip(*theirs))
    np.testing.assert_array_equal(ours.first, f)
    np.testing.assert_array_equal(ours.last, l)
    np.testing.assert_array_equal(ours.length, L)
    np.testing.assert_allclose(ours.translation, t, rtol=1e-9)
    np.testing.assert_allclose(ours.rotation, np.degrees(r), rtol=1e-9)
    assert ours.translation_percent == pytest.approx(100 * t.mean(), rel=1e-9)
    assert ours.rotation_deg_per_m == pytest.approx(np.degrees(r).mean(), rel=1e-9)
    for length in LENGTHS:
        at = L == length
        got = ours.per_length[length]
        assert got["segments"] == at.sum()
        assert got["translation_percent"] == pytest.approx(100 * t[at].mean(), rel=1e-9)
        assert got["rotation_deg_per_m"] == pytest.approx(np.degrees(r[at]).mean(), rel=1e-9)


def test_other_lengths_and_step(pair):
    gt, est = pair
    ours = tj.kitti_error(gt, est, lengths=(50.0, 120.0), step=7)
    theirs = devkit_definition(gt, est, lengths=(50.0, 120.0), step=7)
    np.testing.assert_array_equal(ours.last, [x[1] for x in theirs])
    np.testing.assert_allclose(ours.translation, [x[3] for x in theirs], rtol=1e-9)
    assert set(ours.per_length) == {50.0, 120.0}


def test_a_perfect_estimate_and_a_rigid_motion_give_zero(pair):
    gt, _ = pair
    moved = Rotation.from_rotvec([0.3, -0.2, 1.0])
    est = tj.Trajectory(moved.apply(np.array(gt.positions)) + [5.0, -3.0, 2.0], None, moved * gt.orientations)
    k = tj.kitti_error(gt, est)
    assert k.translation_percent < 1e-10 and k.rotation_deg_per_m < 1e-10


def test_a_scale_error_is_its_percentage(pair):
    """Positions scaled by 1.02, orientations exact: every segment's relative translation is off
    by 2 % of its length (|trans(E)| = 0.02·|Q_t| and |Q_t| ≤ the path length L+)."""
    gt, _ = pair
    est = tj.Trajectory(1.02 * gt.positions, None, gt.orientations)
    k = tj.kitti_error(gt, est)
    assert k.rotation_deg_per_m < 1e-10
    assert 1.0 < k.translation_percent <= 2.0 * 1.01  # the chord is shorter than the path


def test_the_float32_path_of_the_devkit_moves_few_last_frames(pair):
    """The devkit sums the path in float32: a segment's last frame may differ from the float64
    definition where the path crosses the length within float32's rounding (docs/trajectory.md
    gives the count on KITTI 00)."""
    gt, est = pair
    exact = devkit_definition(gt, est)
    single = devkit_definition(gt, est, float32_path=True)
    lasts64 = {(f, L): l for f, l, L, _, _ in exact}
    differ = sum(lasts64.get((f, L)) != l for f, l, L, _, _ in single)
    assert differ <= 0.01 * len(exact)


def test_errors_are_named():
    gt, est = drive(1, n=50)
    with pytest.raises(ValueError, match=r"no KITTI segment: the reference's path is .* m long, shorter than the "
                                         r"shortest segment length 100 m"):
        tj.kitti_error(gt, est)
    with pytest.raises(ValueError, match="same length"):
        tj.kitti_error(gt, tj.Trajectory(est.positions[:-1], None, est.orientations[:-1]))
    with pytest.raises(ValueError, match="est has no orientations"):
        tj.kitti_error(gt, tj.Trajectory(est.positions, None, None))
    with pytest.raises(ValueError, match="lengths must be finite numbers > 0"):
        tj.kitti_error(gt, est, lengths=(10.0, -1.0))
    with pytest.raises(ValueError, match="step must be a whole number >= 1"):
        tj.kitti_error(gt, est, lengths=(10.0,), step=0)
    k = tj.kitti_error(gt, est, lengths=(10.0,), step=True + 1)
    assert json.loads(json.dumps(k.to_dict()))["segments"] == k.first.size > 0


def write_kitti(path, traj):
    T = matrices(traj)[:, :3, :].reshape(len(traj), 12)
    path.write_text("\n".join(" ".join(f"{x:.9e}" for x in row) for row in T) + "\n")
    return path


def test_cli_kitti_metric(cli, tmp_path, pair):
    gt, est = pair
    ref, other = write_kitti(tmp_path / "gt.txt", gt), write_kitti(tmp_path / "est.txt", est)
    code, out, err = cli(["traj", str(ref), str(other), "--metric", "kitti", "--align", "none", "--json"])
    assert code == 0, err
    d = json.loads(out)["kitti"]
    expected = tj.kitti_error(tj.read_kitti(ref), tj.read_kitti(other))
    assert d["translation_percent"] == pytest.approx(expected.translation_percent, rel=1e-12)
    assert set(d["per_length"]) == {f"{L:g}" for L in LENGTHS} and d["segments"] == expected.first.size
    code, out, err = cli(["traj", str(ref), str(other), "--metric", "kitti", "--plot", str(tmp_path / "k.png")])
    assert code == 0, err
    assert "KITTI: translation" in out and (tmp_path / "k.png").stat().st_size > 10_000
    # too short for a segment: one line, exit 2
    short = write_kitti(tmp_path / "short.txt", tj.Trajectory(gt.positions[:40], None, gt.orientations[:40]))
    code, _, err = cli(["traj", str(short), str(short), "--metric", "kitti"])
    assert code == 2 and err.startswith("sim3fit: ") and "no KITTI segment" in err and err.count("\n") == 1


def test_lengths_repeated_are_refused_and_their_order_is_kept(pair):
    gt, est = pair
    with pytest.raises(ValueError, match="lengths must be distinct"):
        tj.kitti_error(gt, est, lengths=(100.0, 100.0))
    k = tj.kitti_error(gt, est, lengths=(200.0, 100.0))
    theirs = devkit_definition(gt, est, lengths=(200.0, 100.0))
    assert list(zip(k.first.tolist(), k.length.tolist())) == [(f, L) for f, _, L, _, _ in theirs]
