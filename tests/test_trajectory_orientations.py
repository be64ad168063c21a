"""The alignment with orientations (align/evaluate(use_orientations=True, orientation_std=σ),
sim3fit traj --use-orientations --orientation-std): a nearly straight trajectory, whose roll the
positions leave undetermined, is aligned; calibrated over a seeded Monte Carlo; the position part
is the core's ML cost (equal to fit_similarity when the orientations weigh nothing)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import sim3fit
from sim3fit import trajectory as tj

T = sim3fit.Similarity.from_rotvec([0.3, -0.2, 0.5], [4.0, -1.0, 2.0], 1.3)


def straight(seed, n=100, noise=0.01, rot_noise=0.005, exact_line=False):
    """The reference along a straight line (50 m) with turning orientations; the estimate T⁻¹ of
    it with position noise `noise` [m] and orientation noise `rot_noise` [rad], its position
    covariances noise²·I."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 50, n)
    p = np.c_[s, 0.3 * s, 0.1 * s]
    R = Rotation.from_rotvec(np.c_[0.3 * np.sin(s / 5), 0.2 * np.cos(s / 7), 0.1 * s / 50])
    ref = tj.Trajectory(T.apply(p), np.arange(n) * 0.1, Rotation.from_matrix(T.R) * R)
    q = p if exact_line else p + noise * rng.standard_normal((n, 3))
    est = tj.Trajectory(q, np.arange(n) * 0.1, Rotation.from_rotvec(rot_noise * rng.standard_normal((n, 3))) * R,
                        covariances=np.broadcast_to(noise ** 2 * np.eye(3), (n, 3, 3)))
    return ref, est


def test_a_straight_line_is_aligned_with_its_orientations_and_refused_without():
    ref, est = straight(0, exact_line=True)
    with pytest.raises(sim3fit.GeometryError, match="the points lie on a line"):
        tj.align(ref, est, parameters="similarity", method="ml")
    f = tj.align(ref, est, parameters="similarity", method="ml", use_orientations=True, orientation_std=0.005)
    assert f.converged and f.dof == 6 * 100 - 7 and np.all(np.isfinite(f.std_errors))
    error = Rotation.from_matrix(f.R @ T.R.T).magnitude()
    assert error < 4 * np.sqrt(np.trace(f.covariance_apriori[:3, :3])) and error < 1e-3  # 0.06°
    assert f.s == pytest.approx(T.s, rel=1e-9)  # exact positions: the scale is exact


def test_calibrated_over_a_monte_carlo():
    z = []
    for seed in range(60):
        ref, est = straight(seed)
        f = tj.align(ref, est, parameters="similarity", method="ml", use_orientations=True, orientation_std=0.005)
        w = Rotation.from_matrix(f.R @ T.R.T).as_rotvec()
        z.append(np.r_[w, f.t - T.t, f.s - T.s] / np.sqrt(np.diag(f.covariance_apriori)))
    z = np.array(z)
    assert np.all(np.abs(z.mean(axis=0)) < 3.5 / np.sqrt(60))
    assert np.all((0.75 < z.std(axis=0)) & (z.std(axis=0) < 1.3)), z.std(axis=0)


def test_weightless_orientations_give_the_position_only_ml_fit():
    """An independent optimiser (scipy's least squares) on the same position cost as the core's
    LM: with orientations that weigh nothing, the same estimate."""
    rng = np.random.default_rng(3)
    n = 60
    p = np.cumsum(rng.normal(size=(n, 3)), axis=0)
    V = np.einsum("nij,nkj->nik", A := 0.01 * rng.normal(size=(n, 3, 3)), A) + 1e-5 * np.eye(3)
    q = T.inverse().apply(p) + np.einsum("nij,nj->ni", np.linalg.cholesky(V), rng.standard_normal((n, 3)))
    R = Rotation.random(n, random_state=4)
    ref = tj.Trajectory(p, np.arange(n) * 0.1, R)
    est = tj.Trajectory(q, np.arange(n) * 0.1, Rotation.from_matrix(T.inverse().R) * R, covariances=V)
    joint = tj.align(ref, est, parameters="similarity", method="ml", use_orientations=True, orientation_std=1e6)
    core = sim3fit.fit_similarity(q, p, V, 0.0)
    np.testing.assert_allclose(joint.R, core.R, atol=1e-9)
    np.testing.assert_allclose(joint.t, core.t, atol=1e-8)
    assert joint.s == pytest.approx(core.s, rel=1e-9)
    assert joint.cost == pytest.approx(core.cost, rel=1e-6)  # plus the weightless orientations' share
    np.testing.assert_allclose(joint.covariance_apriori, core.covariance_apriori, rtol=1e-5,
                               atol=1e-6 * np.abs(core.covariance_apriori).max())


def test_rigid_and_evaluate():
    ref, est = straight(5)
    rigid_ref = tj.Trajectory(ref.positions / T.s, ref.timestamps, ref.orientations)
    f = tj.align(rigid_ref, est, parameters="rigid", method="ml", use_orientations=True, orientation_std=0.005)
    assert f.parameters == "rigid" and f.covariance.shape == (6, 6) and f.converged
    ev = tj.evaluate(ref, est, parameters="similarity", method="ml", use_orientations=True, orientation_std=0.005)
    assert ev.ate.rotation_stats.rmse < 1.0 and ev.alignment.dof == 6 * len(ref) - 7  # 0.5°: the poses' own noise
    assert ev.nees["dof"] == 3 * len(ref) - 7


def test_errors_are_named():
    ref, est = straight(6)
    with pytest.raises(ValueError, match="needs orientation_std"):
        tj.align(ref, est, use_orientations=True)
    with pytest.raises(ValueError, match="give it with use_orientations=True"):
        tj.align(ref, est, orientation_std=0.1)
    with pytest.raises(ValueError, match="orientation_std must be a finite number of radians > 0"):
        tj.align(ref, est, use_orientations=True, orientation_std=-1.0)
    with pytest.raises(ValueError, match="for alignments with a free rotation"):
        tj.align(ref, est, use_orientations=True, orientation_std=0.1, rotation_axis=(0, 0, 1))
    with pytest.raises(ValueError, match="has no orientations"):
        tj.align(ref, tj.Trajectory(est.positions, est.timestamps), use_orientations=True, orientation_std=0.1)
    with pytest.raises(ValueError, match="it needs align=True and method 'isotropic' or 'ml'"):
        tj.evaluate(ref, est, method="robust", use_orientations=True, orientation_std=0.1)


def test_cli_use_orientations(cli, tmp_path):
    ref, est = straight(7, exact_line=True)
    r, e = tmp_path / "ref.txt", tmp_path / "est.txt"
    np.savetxt(r, np.c_[ref.timestamps, ref.positions, ref.orientations.as_quat()], fmt="%.12f")
    np.savetxt(e, np.c_[est.timestamps, est.positions, est.orientations.as_quat()], fmt="%.12f")
    code, _, err = cli(["traj", str(r), str(e)])
    assert code == 1 and "lie on a line" in err  # positions alone: degenerate
    code, out, err = cli(["traj", str(r), str(e), "--use-orientations", "--orientation-std", "0.5", "--json"])
    assert code == 0, err
    d = json.loads(out)
    assert d["alignment"]["dof"] == 6 * len(ref) - 7 and d["transform"]["s"] == pytest.approx(T.s, rel=1e-6)
    for extra, message in ((["--orientation-std", "0.1"], "--orientation-std is an option of --use-orientations"),
                           (["--use-orientations"], "needs --orientation-std"),
                           (["--use-orientations", "--orientation-std", "0.1", "--align", "posyaw"],
                            "--use-orientations is for --align sim3 or se3")):
        code, _, err = cli(["traj", str(r), str(e), *extra])
        assert code == 2 and message in err and err.count("\n") == 1


def with_orientation_covariances(seed, n=100):
    """straight() whose estimate's orientation noise is anisotropic per pose, and says so in its
    orientation covariances (left perturbations in the estimate's world frame)."""
    rng = np.random.default_rng(seed + 1000)
    ref, est = straight(seed, n=n, rot_noise=0.0)
    A = rng.normal(scale=0.004, size=(n, 3, 3))
    S = np.einsum("nij,nkj->nik", A, A) + 1e-6 * np.eye(3)
    delta = np.einsum("nij,nj->ni", np.linalg.cholesky(S), rng.standard_normal((n, 3)))
    noisy = Rotation.from_rotvec(delta) * est.orientations
    return ref, tj.Trajectory(est.positions, est.timestamps, noisy, est.covariances, orientation_covariances=S)


def test_per_pose_orientation_covariances_are_calibrated():
    z = []
    for seed in range(60):
        ref, est = with_orientation_covariances(seed)
        f = tj.align(ref, est, parameters="similarity", method="ml", use_orientations=True)
        w = Rotation.from_matrix(f.R @ T.R.T).as_rotvec()
        z.append(np.r_[w, f.t - T.t, f.s - T.s] / np.sqrt(np.diag(f.covariance_apriori)))
    z = np.array(z)
    assert np.all(np.abs(z.mean(axis=0)) < 3.5 / np.sqrt(60))
    assert np.all((0.75 < z.std(axis=0)) & (z.std(axis=0) < 1.3)), z.std(axis=0)
    with pytest.raises(ValueError, match="the orientations' weight is given twice"):
        tj.align(ref, est, use_orientations=True, orientation_std=0.01)


def test_cli_reads_orientation_covariance_columns(cli, tmp_path):
    ref, est = with_orientation_covariances(8)
    r, e = tmp_path / "ref.txt", tmp_path / "est.txt"
    np.savetxt(r, np.c_[ref.timestamps, ref.positions, ref.orientations.as_quat()], fmt="%.12f")
    iu = ([0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2])
    np.savetxt(e, np.c_[est.timestamps, est.positions, est.orientations.as_quat(), est.covariances[:, iu[0], iu[1]],
                        est.orientation_covariances[:, iu[0], iu[1]]], fmt="%.15g")
    code, out, err = cli(["traj", str(r), str(e), "--method", "ml", "--use-orientations", "--json"])
    assert code == 0, err
    lib = tj.evaluate(tj.read_tum(r), tj.read_tum(e), parameters="similarity", method="ml", use_orientations=True)
    assert json.loads(out)["transform"]["s"] == pytest.approx(lib.transform.s, rel=1e-12)
    code, _, err = cli(["traj", str(r), str(e), "--method", "ml", "--use-orientations", "--orientation-std", "0.1"])
    assert code == 2 and "given twice" in err


def test_isotropic_with_weightless_orientations_is_least_squares():
    """method "isotropic" weighs the reference's positions by 1 and takes the estimate's as exact,
    as align's least squares (Umeyama) does (review finding: it had the identity on both)."""
    rng = np.random.default_rng(11)
    n = 80
    p = np.cumsum(rng.normal(size=(n, 3)), axis=0)  # a random walk: positions alone determine the fit well
    R = Rotation.random(n, random_state=12)
    ref = tj.Trajectory(p, np.arange(n) * 0.1, R)
    est = tj.Trajectory(T.inverse().apply(p) + 0.01 * rng.standard_normal((n, 3)), np.arange(n) * 0.1,
                        Rotation.from_matrix(T.inverse().R) * R)
    plain = tj.align(ref, est, parameters="similarity")
    joint = tj.align(ref, est, parameters="similarity", use_orientations=True, orientation_std=1e6)
    assert joint.s == pytest.approx(plain.s, rel=1e-9)
    np.testing.assert_allclose(joint.R, plain.R, atol=1e-9)


def test_evaluate_refuses_what_align_refuses():
    ref, est = straight(10)
    with pytest.raises(ValueError, match="give it with use_orientations=True"):
        tj.evaluate(ref, est, align=False, orientation_std=0.1)
    with pytest.raises(ValueError, match="do not go together yet"):
        tj.evaluate(ref, est, association="interpolate", estimate_time_offset=True, use_orientations=True,
                    orientation_std=0.1)
