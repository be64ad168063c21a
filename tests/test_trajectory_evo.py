"""Side by side with evo on the same files: the readers, the association pairs (jitter, gaps,
offsets), Umeyama's sim3 / se3 alignment with and without n_to_align, and the ATE (evo_ape's
translation and rotation statistics) to 1e-9 relative."""

import copy

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytest.importorskip("evo")
from evo.core import metrics, sync  # noqa: E402
from evo.tools import file_interface  # noqa: E402
import evo.main_ape as main_ape  # noqa: E402

import sim3fit  # noqa: E402
from sim3fit import trajectory as tj  # noqa: E402

REL = 1e-9


def loop(n, rng, period=0.05, t0=1.4e9):
    """A loop with height changes and turning orientations, timestamps every `period` s."""
    th = np.linspace(0, 2 * np.pi, n)
    pos = np.c_[10 * np.cos(th), 6 * np.sin(th), 0.5 * np.sin(3 * th)]
    rot = Rotation.from_rotvec(np.c_[0.1 * np.sin(th), 0.05 * np.cos(th), th])
    return t0 + period * np.arange(n), pos, rot


def write_tum(path, t, p, q, cov=None):
    with open(path, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for k in range(len(t)):
            vals = [t[k], *p[k], *q[k].as_quat()]
            if cov is not None:
                vals += [cov[k][i, j] for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))]
            f.write(" ".join(repr(float(v)) for v in vals) + "\n")


def estimate(rng, t, pos, rot, jitter=0.004, gap=(100, 130), noise=0.05):
    G = sim3fit.Similarity.from_rotvec([0.2, -0.1, 0.7], [3.0, -2.0, 1.0], 0.6)
    pe = G.apply(pos) + rng.normal(scale=noise, size=pos.shape)
    re = Rotation.from_matrix(G.R) * rot * Rotation.from_rotvec(rng.normal(scale=0.01, size=(len(t), 3)))
    te = t + rng.uniform(-jitter, jitter, len(t))
    keep = np.ones(len(t), bool)
    keep[gap[0]:gap[1]] = False
    return te[keep], pe[keep], re[keep]


def write_pair(d, seed, n, gap=(100, 130)):
    """A loop of n poses and its estimate (estimate()) as TUM files in d: (ref path, est path)."""
    rng = np.random.default_rng(seed)
    t, pos, rot = loop(n, rng)
    write_tum(d / "ref.txt", t, pos, rot)
    write_tum(d / "est.txt", *estimate(rng, t, pos, rot, gap=gap))
    return d / "ref.txt", d / "est.txt"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return write_pair(tmp_path_factory.mktemp("evo"), 14, 600)


def _evo_pair(ref_path, est_path, max_diff=0.01, offset=0.0):
    r = file_interface.read_tum_trajectory_file(str(ref_path))
    e = file_interface.read_tum_trajectory_file(str(est_path))
    return sync.associate_trajectories(r, e, max_diff=max_diff, offset_2=offset)


@pytest.mark.parametrize("parameters,correct_scale", [("similarity", True), ("rigid", False)])
@pytest.mark.parametrize("n_align", [None, 40])
def test_alignment_and_ate_equal_evo_ape(files, parameters, correct_scale, n_align):
    ref_path, est_path = files
    ev = tj.evaluate(tj.read_tum(ref_path), tj.read_tum(est_path), parameters=parameters, n_align=n_align)
    r, e = _evo_pair(ref_path, est_path)
    n = -1 if n_align is None else n_align
    # the alignment itself (PoseTrajectory3D.align: Umeyama on the positions)
    R, t, s = copy.deepcopy(e).align(r, correct_scale=correct_scale, n=n)
    np.testing.assert_allclose(ev.alignment.R, R, rtol=0, atol=REL)
    np.testing.assert_allclose(ev.alignment.t, t, rtol=REL, atol=REL * np.abs(t).max())
    assert ev.alignment.s == pytest.approx(s, rel=REL)
    for relation, ours in ((metrics.PoseRelation.translation_part, ev.ate.translation_stats),
                           (metrics.PoseRelation.rotation_angle_deg, ev.ate.rotation_stats)):
        res = main_ape.ape(copy.deepcopy(r), copy.deepcopy(e), relation, align=True, correct_scale=correct_scale,
                           n_to_align=n)
        for key in ("rmse", "mean", "median", "std", "min", "max", "sse"):
            assert getattr(ours, key) == pytest.approx(res.stats[key], rel=REL), (relation, key)
    # per pose, too
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    e2 = copy.deepcopy(e)
    e2.align(r, correct_scale=correct_scale, n=n)
    ape.process_data((r, e2))
    np.testing.assert_allclose(ev.ate.translation, ape.error, rtol=REL)


def test_unaligned_and_origin_free_ate_equal_evo(files):
    ref_path, est_path = files
    ev = tj.evaluate(tj.read_tum(ref_path), tj.read_tum(est_path), align=False)
    r, e = _evo_pair(ref_path, est_path)
    res = main_ape.ape(r, e, metrics.PoseRelation.translation_part)
    assert ev.ate.translation_stats.rmse == pytest.approx(res.stats["rmse"], rel=REL)
    assert ev.alignment is None


def _jittered_files(d, seed, offset, jitter, period=0.02, drop=0.2):
    """Two trajectories at different rates with jitter, random gaps and a time offset."""
    rng = np.random.default_rng(seed)
    n = 400
    t, pos, rot = loop(n, rng, period=period)
    # the estimate: another rate (every 1.5 periods), jitter, gaps, shifted by -offset
    te = t[0] + 1.5 * period * np.arange(int(n / 1.5)) + rng.uniform(-jitter, jitter, int(n / 1.5)) - offset
    keep = rng.random(te.size) > drop
    te = np.sort(te[keep])
    th = np.interp(te + offset, t, np.linspace(0, 2 * np.pi, n))
    pe = np.c_[10 * np.cos(th), 6 * np.sin(th), 0.5 * np.sin(3 * th)]
    ref_keep = rng.random(n) > drop / 2
    write_tum(d / f"r{seed}.txt", t[ref_keep], pos[ref_keep], rot[ref_keep])
    write_tum(d / f"e{seed}.txt", te, pe, Rotation.from_rotvec(np.c_[0 * th, 0 * th, th]))
    return d / f"r{seed}.txt", d / f"e{seed}.txt"


@pytest.mark.parametrize("seed,offset,jitter,max_diff", [(1, 0.0, 0.003, 0.01), (2, 0.37, 0.004, 0.01),
                                                         (3, -1.2, 0.002, 0.005), (4, 0.05, 0.006, 0.012)])
def test_association_pairs_equal_evo_on_jitter_gaps_and_offsets(tmp_path, seed, offset, jitter, max_diff):
    ref_path, est_path = _jittered_files(tmp_path, seed, offset, jitter)
    ref, est = tj.read_tum(ref_path), tj.read_tum(est_path)
    a = tj.associate(ref, est, max_diff=max_diff, offset=offset)
    r, e = _evo_pair(ref_path, est_path, max_diff, offset)
    assert len(a) > 50
    np.testing.assert_array_equal(ref.timestamps[a.ref_indices], r.timestamps)
    np.testing.assert_array_equal(est.timestamps[a.est_indices], e.timestamps)


def test_association_differs_from_evo_where_evo_reuses_a_pose(tmp_path):
    """evo pairs every pose of the shorter trajectory with its nearest within max_diff, so two
    poses may take the same partner; sim3fit's pairs are one-to-one (docs/trajectory.md)."""
    t = 100.0 + np.array([0.0, 1.0, 2.0, 3.0])
    pos = np.c_[t, t**2 / 10, np.sin(t)]
    rot = Rotation.identity(4)
    write_tum(tmp_path / "r.txt", t, pos, rot)
    te = np.array([0.0, 1.0, 1.004, 2.0]) + 100.0  # est poses 1 and 2 are both nearest to ref 1
    write_tum(tmp_path / "e.txt", te, pos, rot)
    r, e = _evo_pair(tmp_path / "r.txt", tmp_path / "e.txt", max_diff=0.01)
    # evo starts from EST (not the longer one) and gives ref pose 1 to est poses 1 and 2
    np.testing.assert_array_equal(r.timestamps, t[[0, 1, 1, 2]])
    np.testing.assert_array_equal(e.timestamps, te)
    a = tj.associate(tj.read_tum(tmp_path / "r.txt"), tj.read_tum(tmp_path / "e.txt"), max_diff=0.01)
    np.testing.assert_array_equal(a.ref_indices, [0, 1, 2])  # one-to-one, nearest first
    np.testing.assert_array_equal(a.est_indices, [0, 1, 3])


def test_readers_equal_evo_readers(tmp_path):
    rng = np.random.default_rng(7)
    t, pos, rot = loop(50, rng)
    write_tum(tmp_path / "a.txt", t, pos, rot)
    ours, theirs = tj.read_tum(tmp_path / "a.txt"), file_interface.read_tum_trajectory_file(str(tmp_path / "a.txt"))
    np.testing.assert_array_equal(ours.positions, theirs.positions_xyz)
    np.testing.assert_array_equal(ours.timestamps, theirs.timestamps)
    np.testing.assert_allclose(ours.orientations.as_matrix(), np.array(theirs.poses_se3)[:, :3, :3], atol=1e-15)
    # KITTI
    M = np.concatenate([rot.as_matrix(), pos[:, :, None]], axis=2).reshape(-1, 12)
    np.savetxt(tmp_path / "k.txt", M, fmt="%.17g")
    ours, theirs = tj.read_kitti(tmp_path / "k.txt"), file_interface.read_kitti_poses_file(str(tmp_path / "k.txt"))
    np.testing.assert_array_equal(ours.positions, theirs.positions_xyz)
    np.testing.assert_allclose(ours.orientations.as_matrix(), np.array(theirs.poses_se3)[:, :3, :3], atol=1e-15)
    assert ours.timestamps is None
    # EuRoC ground truth: 17 columns, nanoseconds, scalar-first quaternion
    ns = (t * 1e9).astype(np.int64)
    q = rot.as_quat()[:, [3, 0, 1, 2]]
    with open(tmp_path / "data.csv", "w") as f:
        f.write("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
                "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], "
                "b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], "
                "b_a_RS_S_z [m s^-2]\n")
        for k in range(len(t)):
            f.write(",".join([str(ns[k])] + [repr(float(v)) for v in (*pos[k], *q[k])] + ["0.1"] * 9) + "\n")
    ours, theirs = tj.read_euroc(tmp_path / "data.csv"), file_interface.read_euroc_csv_trajectory(
        str(tmp_path / "data.csv"))
    np.testing.assert_array_equal(ours.positions, theirs.positions_xyz)
    # evo divides float(ns) by 1e9 (two roundings); ours is ns / 10⁹ rounded once: within an ulp
    np.testing.assert_allclose(ours.timestamps, theirs.timestamps, rtol=2.3e-16, atol=0)
    np.testing.assert_allclose(ours.orientations.as_matrix(), np.array(theirs.poses_se3)[:, :3, :3], atol=1e-15)


def _desk_like_files(d, rate_est, seed):
    """A ground truth at 100 Hz printed to 4 decimals with one repeated timestamp (as TUM fr2_desk's,
    line 10863) and an estimate at `rate_est` Hz printed to 6 decimals, jittered, with gaps."""
    rng = np.random.default_rng(seed)
    t, pos, rot = loop(1500, rng, period=0.01, t0=1311868164.0)
    t = np.round(t + rng.uniform(-0.002, 0.002, t.size), 4)
    t[700] = t[699]  # another pose at the same time
    with open(d / f"gt{seed}.txt", "w") as f:
        for k in range(len(t)):
            f.write(f"{t[k]:.4f} " + " ".join(f"{v:.4f}" for v in (*pos[k], *rot[k].as_quat())) + "\n")
    te = np.arange(t[0] + 0.7, t[-1] - 0.7, 1.0 / rate_est)  # inside the ground truth after the offsets
    te = np.sort(te + rng.uniform(-0.3, 0.3, te.size) / rate_est)
    te = te[(te < t[300]) | (te > t[400])]  # tracking lost for a second
    th = np.interp(te, t, np.linspace(0, 2 * np.pi, len(t)))
    pe = np.c_[10 * np.cos(th), 6 * np.sin(th), 0.5 * np.sin(3 * th)] * 0.8 + rng.normal(scale=0.01, size=(te.size, 3))
    write_tum(d / f"est{seed}.txt", te, pe, Rotation.from_rotvec(np.c_[0 * th, 0 * th, th]))
    return d / f"gt{seed}.txt", d / f"est{seed}.txt"


@pytest.mark.parametrize("rate_est,seed", [(30.0, 5), (95.0, 6)])
@pytest.mark.parametrize("max_diff,offset", [(0.05, 0.0), (0.05, 0.3), (0.1, -0.5), (0.1, 0.0)])
def test_association_at_wide_max_diff_is_ordered_and_equals_evo_where_evo_is_one_to_one(
        tmp_path, rate_est, seed, max_diff, offset):
    # the runs of the field report: max_diff 0.05-0.1 with offsets on fr2_desk / fr1_xyz estimates
    ref_path, est_path = _desk_like_files(tmp_path, rate_est, seed)
    with pytest.warns(tj.TrajectoryWarning, match="give another pose at the timestamp of an earlier line"):
        ref = tj.read_tum(ref_path)
    est = tj.read_tum(est_path)
    a = tj.associate(ref, est, max_diff=max_diff, offset=offset)
    assert len(a) > 200
    assert np.all(np.diff(a.ref_indices) > 0) and np.all(np.diff(a.est_indices) > 0)  # one-to-one, in time order
    assert np.all(np.abs(a.time_differences) <= max_diff)
    r, e = _evo_pair(ref_path, est_path, max_diff, offset)
    evo_pairs = list(zip(r.timestamps.tolist(), e.timestamps.tolist()))
    ours = list(zip(ref.timestamps[a.ref_indices].tolist(), est.timestamps[a.est_indices].tolist()))
    one_to_one = len(set(p for p, _ in evo_pairs)) == len(evo_pairs) == len(set(q for _, q in evo_pairs))
    assert one_to_one == (rate_est < 50)  # the sparse estimate: evo's nearest poses are distinct
    if one_to_one:
        assert ours == evo_pairs
    ev = tj.evaluate(ref, est, parameters="similarity", max_diff=max_diff, offset=offset)  # stopped here before
    assert ev.alignment.converged and ev.alignment.s == pytest.approx(1 / 0.8, rel=0.01)
