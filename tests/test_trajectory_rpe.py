"""The relative pose error (sim3fit.trajectory.rpe) side by side with evo's RPE on the same
associated poses: every delta unit (frames, metres, degrees, radians), consecutive and all pairs,
pairs chosen on the estimate (evo's default) and on the reference, to 1e-9 relative; the pairs
themselves are evo's, index for index. And the definition on a case worked by hand."""

import copy

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytest.importorskip("evo")
from evo.core import metrics, sync  # noqa: E402
from evo.tools import file_interface  # noqa: E402

import sim3fit  # noqa: E402
from sim3fit import trajectory as tj  # noqa: E402

from test_trajectory_evo import write_pair  # noqa: E402  (the same synthetic files)

REL = 1e-9
UNITS = {"f": metrics.Unit.frames, "m": metrics.Unit.meters, "d": metrics.Unit.degrees, "r": metrics.Unit.radians}
DELTAS = {"f": 7, "m": 2.5, "d": 20.0, "r": 0.35}


@pytest.fixture(scope="module")
def associated(tmp_path_factory):
    """evo's associated pair of a loop and its noisy, jittered, gappy estimate, and the same poses
    as sim3fit Trajectories."""
    ref_path, est_path = write_pair(tmp_path_factory.mktemp("rpe"), 23, 400, gap=(60, 90))
    r = file_interface.read_tum_trajectory_file(str(ref_path))
    e = file_interface.read_tum_trajectory_file(str(est_path))
    r, e = sync.associate_trajectories(r, e, max_diff=0.01)

    def ours(traj):
        q = traj.orientations_quat_wxyz  # evo: w first
        return tj.Trajectory(traj.positions_xyz, traj.timestamps, Rotation.from_quat(q[:, [1, 2, 3, 0]]))

    return r, e, ours(r), ours(e)


@pytest.mark.parametrize("pairs_from", ["est", "ref"])
@pytest.mark.parametrize("all_pairs", [False, True])
@pytest.mark.parametrize("unit", ["f", "m", "d", "r"])
def test_rpe_equals_evo(associated, unit, all_pairs, pairs_from):
    r, e, ref, est = associated
    ours = tj.rpe(ref, est, delta=DELTAS[unit], delta_unit=unit, all_pairs=all_pairs, pairs_from=pairs_from)
    for relation, stats, per_pair in ((metrics.PoseRelation.translation_part, ours.translation_stats, ours.translation),
                                      (metrics.PoseRelation.rotation_angle_deg, ours.rotation_stats, ours.rotation)):
        theirs = metrics.RPE(relation, delta=DELTAS[unit], delta_unit=UNITS[unit], all_pairs=all_pairs,
                             pairs_from_reference=pairs_from == "ref")
        theirs.process_data((copy.deepcopy(r), copy.deepcopy(e)))
        assert [j for _, j in ours.pairs.tolist()] == theirs.delta_ids  # the same pairs (evo keeps the ends)
        np.testing.assert_allclose(per_pair, theirs.error, rtol=REL, atol=REL * np.abs(theirs.error).max())
        got = theirs.get_all_statistics()
        for key in ("rmse", "mean", "median", "std", "min", "max", "sse"):
            assert getattr(stats, key) == pytest.approx(got[key], rel=REL, abs=1e-12), (relation, key)
    assert ours.to_dict()["pairs"] == ours.pairs.shape[0] > 0


def test_the_error_of_a_pair_by_hand():
    """ref moves 1 m along x without turning; est moves 1 m along y turning 90° about z: the
    relative motions differ by a 90° turn and a translation of √2 m."""
    ref = tj.Trajectory(np.array([[0.0, 0, 0], [1.0, 0, 0]]), None, Rotation.identity(2))
    est = tj.Trajectory(np.array([[0.0, 0, 0], [0.0, 1, 0]]), None,
                        Rotation.concatenate([Rotation.identity(), Rotation.from_euler("z", 90, degrees=True)]))
    e = tj.rpe(ref, est)
    assert e.pairs.tolist() == [[0, 1]]
    assert e.translation[0] == pytest.approx(np.sqrt(2.0), rel=1e-15)
    assert e.rotation[0] == pytest.approx(90.0, rel=1e-14)


def test_a_similarity_changes_the_rpe_only_through_its_scale(associated):
    _, _, ref, est = associated
    G = sim3fit.Similarity.from_rotvec([0.3, -0.2, 1.1], [5.0, 1.0, -2.0], 1.0)
    moved = est.transformed(G)
    a, b = tj.rpe(ref, est, delta=5), tj.rpe(ref, moved, delta=5)
    np.testing.assert_allclose(b.translation, a.translation, rtol=1e-9)
    np.testing.assert_allclose(b.rotation, a.rotation, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("kwargs,message", [
    (dict(delta=0), r"delta in frames must be a whole number >= 1, got 0"),
    (dict(delta=2.5), r"delta in frames must be a whole number >= 1, got 2.5"),
    (dict(delta_unit="s"), r"delta_unit must be one of \('f', 'm', 'd', 'r'\)"),
    (dict(delta=200.0, delta_unit="d"), r"delta must be an angle within \[0, 180\], got 200.0"),
    (dict(delta=-1.0, delta_unit="m"), r"delta and rel_delta_tol must be finite numbers >= 0"),
    (dict(delta=10_000, delta_unit="f"), r"delta = 10000 \(f\) gives no pose pair among \d+ poses: try a smaller "
                                         r"delta$"),
    (dict(delta=10_000.0, delta_unit="m"), r"delta = 10000 \(m\) gives no pose pair among \d+ poses: try a smaller "
                                           r"delta, or pass all_pairs=True$"),
    (dict(pairs_from="both"), r"pairs_from must be 'est' or 'ref', got 'both'"),
    (dict(all_pairs="yes"), r"all_pairs must be True or False, got 'yes'"),
])
def test_bad_options_are_named(associated, kwargs, message):
    _, _, ref, est = associated
    with pytest.raises(ValueError, match=message):
        tj.rpe(ref, est, **kwargs)


def test_positions_alone_are_refused(associated):
    _, _, ref, est = associated
    bare = tj.Trajectory(est.positions, est.timestamps)
    with pytest.raises(ValueError, match=r"^est has no orientations: the relative pose error compares relative poses"):
        tj.rpe(ref, bare)


@pytest.fixture(scope="module")
def tum_files(tmp_path_factory):
    return tuple(str(p) for p in write_pair(tmp_path_factory.mktemp("rpe_cli"), 24, 300, gap=(50, 70)))


@pytest.mark.parametrize("extra", [[], ["--delta", "3", "--delta-unit", "m"], ["--delta", "15", "--delta-unit", "d",
                                                                              "--all-pairs"]])
def test_cli_rpe_is_the_librarys_on_the_aligned_pairs(cli, tum_files, extra):
    import json

    ref, est = tum_files
    code, out, err = cli(["traj", ref, est, "--metric", "rpe", *extra, "--json"])
    assert code == 0 and err == "", err
    doc = json.loads(out)
    ev = tj.evaluate(tj.read_tum(ref), tj.read_tum(est), parameters="similarity")
    opts = dict(zip(("delta", "delta_unit"), (float(extra[1]), extra[3]))) if extra else {}
    lib = tj.rpe(ev.ref, ev.est_aligned, all_pairs="--all-pairs" in extra, alignment=ev.alignment, **opts)
    assert doc["rpe"] == json.loads(json.dumps(lib.to_dict()))
    assert doc["ate"]["translation"]["rmse"] == pytest.approx(ev.ate.translation_stats.rmse, rel=1e-15)
    code, out, err = cli(["traj", ref, est, "--metric", "rpe", *extra])
    assert code == 0 and "RPE translation [m]: rmse" in out and "RPE rotation [deg]: rmse" in out


@pytest.mark.parametrize("extra,message", [
    (["--metric", "rpe", "--delta", "2.5"],
     r"^sim3fit: error: --delta in frames \(--delta-unit f\) must be a whole number >= 1, got 2.5$"),
    (["--metric", "rpe", "--delta", "200", "--delta-unit", "d"],
     r"^sim3fit: error: --delta must be an angle within \[0, 180\] \(--delta-unit d\), got 200$"),
    (["--metric", "rpe", "--delta", "100000"],
     r"^sim3fit: error: delta = 100000 \(f\) gives no pose pair among \d+ poses: try a smaller delta$"),
    (["--metric", "rpe", "--delta", "100000", "--delta-unit", "m"],
     r"^sim3fit: error: delta = 100000 \(m\) gives no pose pair among \d+ poses: try a smaller delta, or give "
     r"--all-pairs$"),
    (["--all-pairs"], r"^sim3fit: error: --delta, --delta-unit and --all-pairs are options of --metric rpe$"),
])
def test_cli_rpe_errors_are_one_line_and_name_flags(cli, tum_files, extra, message):
    import re

    ref, est = tum_files
    code, out, err = cli(["traj", ref, est, *extra])
    assert code == 2 and out == "" and re.match(message, err.strip()) and err.count("\n") == 1, err


@pytest.mark.parametrize("align,evo_align", [("sim3", dict(correct_scale=True)), ("se3", dict(correct_scale=False)),
                                             ("none", None)])
@pytest.mark.parametrize("unit,delta", [("f", 7), ("m", 2.5), ("d", 20.0)])
def test_cli_rpe_equals_evo_for_each_alignment(cli, tum_files, align, evo_align, unit, delta):
    """sim3fit traj --metric rpe --align A against evo_rpe's pipeline on the same files: evo's
    association, its alignment (-as, -a, none), then its RPE; every delta unit."""
    import json

    ref_path, est_path = tum_files
    code, out, err = cli(["traj", ref_path, est_path, "--metric", "rpe", "--align", align, "--delta", str(delta),
                          "--delta-unit", unit, "--json"])
    assert code == 0, err
    ours = json.loads(out)["rpe"]
    r = file_interface.read_tum_trajectory_file(ref_path)
    e = file_interface.read_tum_trajectory_file(est_path)
    r, e = sync.associate_trajectories(r, e, max_diff=0.01)
    if evo_align is not None:
        e.align(r, **evo_align)
    for relation, key in ((metrics.PoseRelation.translation_part, "translation"),
                          (metrics.PoseRelation.rotation_angle_deg, "rotation")):
        theirs = metrics.RPE(relation, delta=delta, delta_unit=UNITS[unit])
        theirs.process_data((copy.deepcopy(r), copy.deepcopy(e)))
        assert ours["pairs"] == len(theirs.delta_ids)
        got = theirs.get_all_statistics()
        for stat in ("rmse", "mean", "median", "max"):
            assert ours[key][stat] == pytest.approx(got[stat], rel=1e-9, abs=1e-12), (key, stat)


def test_no_pair_with_all_pairs_suggests_only_a_smaller_delta(associated):
    _, _, ref, est = associated
    with pytest.raises(ValueError, match=r"try a smaller delta$"):
        tj.rpe(ref, est, delta=10_000, all_pairs=True)
