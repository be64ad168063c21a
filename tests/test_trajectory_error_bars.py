"""Error bars on the trajectory metrics (the standard deviations the alignment's covariance
implies) and the NEES test of an estimate's covariances: the propagation against sampling the
alignment from its covariance, the error bars against the spread over a seeded Monte Carlo where
the alignment uses a part (n_align) and the rest drifts with it, and the NEES against its χ²."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import sim3fit
from sim3fit import trajectory as tj
from sim3fit.trajectory._uncertainty import _perturbed

T = sim3fit.Similarity.from_rotvec([0.1, -0.2, 0.3], [4.0, -1.0, 2.0], 1.3)


def lever_scene(seed, noise=0.01, n_align=60, n=200, drift=0.5):
    """A 2 m wiggle (the first n_align poses, noisy) and then a long path 40 m away that the
    estimate drifts from (up to `drift` metres at the end, the same in every run): the far poses'
    errors are the drift plus the alignment's error times the lever arm."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, n)
    near = np.stack([2 * np.sin(6 * s), 1.5 * np.cos(5 * s), 0.8 * np.sin(9 * s)], axis=1)
    far = np.stack([40 * s ** 2, 10 * s, 5 * s ** 3], axis=1)
    p = np.where((np.arange(n) < n_align)[:, None], near, near + far)
    t = np.arange(n) * 0.1
    R = Rotation.from_rotvec(np.outer(s, [0.1, 0.2, 0.5]))
    ref = tj.Trajectory(p, t, R)
    q = p.copy()
    q[:n_align] += noise * rng.standard_normal((n_align, 3))
    q[n_align:] += drift * np.outer(np.linspace(0, 1, n - n_align) ** 2, [0.6, -0.8, 0.0])
    est = tj.Trajectory(T.inverse().apply(q), t, Rotation.from_matrix(T.inverse().R) * R)
    return ref, est


def test_the_propagation_equals_sampling_the_alignment():
    """For one data set, draw the alignment θ ~ N(θ̂, C) and recompute the ATE on the moved
    poses: the statistics' spread is the reported first-order standard deviation."""
    ref, est = lever_scene(0)
    ev = tj.evaluate(ref, est, parameters="similarity", n_align=60)
    C = ev.alignment.covariance
    rng = np.random.default_rng(1)
    draws = rng.multivariate_normal(np.zeros(7), C, size=4000)
    stats = np.array([[getattr(tj.ate(ev.ref, _perturbed(ev.est_aligned, ev.alignment.t, ev.alignment.s, d))
                                .translation_stats, k) for k in ("rmse", "mean", "max")] for d in draws])
    for j, k in enumerate(("rmse", "mean", "max")):
        reported = ev.ate.translation_stats.stds[k]
        assert reported > 0
        assert np.std(stats[:, j]) == pytest.approx(reported, rel=0.08), k


def test_error_bars_are_the_spread_over_a_monte_carlo():
    """Aligned on the first 60 poses, the ATE over all poses (its rmse and max dominated by the
    far end, 40 m away) varies with the alignment from run to run; the reported standard
    deviations are that spread."""
    values, reported = {"rmse": [], "max": []}, {"rmse": [], "max": []}
    for seed in range(80):
        ref, est = lever_scene(seed)
        ev = tj.evaluate(ref, est, parameters="similarity", n_align=60)
        for k in values:
            values[k].append(getattr(ev.ate.translation_stats, k))
            reported[k].append(ev.ate.translation_stats.stds[k])
    for k in values:
        ratio = np.std(values[k]) / np.sqrt(np.mean(np.square(reported[k])))
        assert 0.75 < ratio < 1.3, (k, ratio)


def test_first_order_error_bars_understate_errors_made_by_the_alignment_alone():
    """Without drift the far poses' errors are the alignment's own: |e| of a zero-mean error is
    not linear in it, and the first-order standard deviation is not its spread (the docs say
    so); it stays of the right size."""
    ref, est = lever_scene(0, drift=0.0)
    ev = tj.evaluate(ref, est, parameters="similarity", n_align=60)
    C = ev.alignment.covariance
    draws = np.random.default_rng(1).multivariate_normal(np.zeros(7), C, size=2000)
    spread = np.std([tj.ate(ev.ref, _perturbed(ev.est_aligned, ev.alignment.t, ev.alignment.s, d))
                     .translation_stats.max for d in draws])
    assert 0.5 < spread / ev.ate.translation_stats.stds["max"] < 2.0


def test_a_full_least_squares_alignment_leaves_the_rmse_first_order_fixed():
    ref, est = lever_scene(2, n_align=200)
    ev = tj.evaluate(ref, est, parameters="similarity")
    s = ev.ate.translation_stats
    assert s.stds["rmse"] < 1e-6 * s.rmse + 1e-12  # stationary at the least-squares optimum
    assert s.stds["max"] > 0
    d = ev.to_dict()["ate"]["translation"]
    assert set(d) >= {"rmse", "rmse_std", "max_std", "sse_std"}


def test_rpe_and_kitti_error_bars_come_through_the_scale():
    ref, est = lever_scene(3)
    ev = tj.evaluate(ref, est, parameters="similarity", n_align=60)
    r = tj.rpe(ev.ref, ev.est_aligned, delta=5, alignment=ev.alignment)
    assert r.translation_stats.stds["rmse"] > 0
    assert r.rotation_stats.stds["rmse"] < 1e-9 * r.rotation_stats.rmse + 1e-12  # no scale in angles
    # through the scale alone: d(rmse)/ds · σ_s, the RPE translation being linear in the scale
    sigma_s = np.sqrt(ev.alignment.covariance[6, 6])
    h = 1e-3 * sigma_s
    moved = [tj.rpe(ev.ref, _perturbed(ev.est_aligned, ev.alignment.t, ev.alignment.s, np.r_[np.zeros(6), d]),
                    delta=5).translation_stats.rmse for d in (h, -h)]
    expected = abs(moved[0] - moved[1]) / (2 * h) * sigma_s
    assert r.translation_stats.stds["rmse"] == pytest.approx(expected, rel=1e-3)
    rigid = tj.evaluate(ref, est, parameters="rigid", n_align=60)
    r6 = tj.rpe(rigid.ref, rigid.est_aligned, delta=5, alignment=rigid.alignment)
    assert r6.translation_stats.stds["rmse"] < 1e-9  # no scale: the RPE does not depend on the alignment


def nees_scene(seed, scale_of_covariance=1.0, n=150):
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, n)
    p = np.stack([5 * np.sin(4 * s), 4 * np.cos(3 * s), np.sin(7 * s)], axis=1)
    A = rng.normal(size=(n, 3, 3)) * 0.01
    V = A @ A.transpose(0, 2, 1) + 1e-5 * np.eye(3)
    q = p + np.einsum("nij,nj->ni", np.linalg.cholesky(V), rng.standard_normal((n, 3)))
    ref = tj.Trajectory(p, np.arange(n) * 0.1)
    est = tj.Trajectory(q, np.arange(n) * 0.1, covariances=scale_of_covariance * V)
    return ref, est


def test_nees_of_consistent_and_pessimistic_covariances():
    means, ps = [], []
    for seed in range(60):
        ev = tj.evaluate(*nees_scene(seed), parameters="rigid", method="ml")
        means.append(ev.nees["mean"])
        ps.append(ev.nees["p_value"])
        assert ev.nees["dof"] == 3 * 150 - 6
    assert np.mean(means) == pytest.approx(3 * (1 - 6 / 450), rel=0.02)  # χ²(3M − 6) / M
    assert 0.35 < np.mean(ps) < 0.65  # p-values spread over (0, 1)
    pessimistic = tj.evaluate(*nees_scene(0, 4.0), parameters="rigid", method="ml")
    assert pessimistic.nees["mean"] == pytest.approx(0.75, rel=0.15) and pessimistic.nees["p_value"] > 0.999
    # with the ML alignment on every pose, Σν is its 2J: the NEES test is the fit's χ² test
    assert pessimistic.nees["sum"] == pytest.approx(2 * pessimistic.alignment.cost, rel=1e-9)


def test_no_error_bars_when_asked_not_to_and_none_without_alignment():
    ref, est = lever_scene(4)
    assert tj.evaluate(ref, est, parameters="similarity", error_bars=False).ate.translation_stats.stds is None
    plain = tj.evaluate(ref, est, align=False)
    assert plain.ate.translation_stats.stds is None and "rmse_std" not in plain.to_dict()["ate"]["translation"]


def test_cli_reports_error_bars_and_nees(cli, tmp_path):
    ref, est = nees_scene(5)
    r = tmp_path / "ref.txt"
    np.savetxt(r, np.c_[ref.timestamps, ref.positions, np.tile([0, 0, 0, 1.0], (len(ref), 1))])
    e = tmp_path / "est.txt"
    V = est.covariances
    np.savetxt(e, np.c_[est.timestamps, est.positions, np.tile([0, 0, 0, 1.0], (len(est), 1)),
                        V[:, 0, 0], V[:, 0, 1], V[:, 0, 2], V[:, 1, 1], V[:, 1, 2], V[:, 2, 2]])
    code, out, err = cli(["traj", str(r), str(e), "--method", "ml", "--align", "se3", "--json"])
    assert code == 0, err
    d = json.loads(out)
    assert d["nees"]["dof"] == 3 * 150 - 6 and "rmse_std" in d["ate"]["translation"]
    code, out, err = cli(["traj", str(r), str(e), "--method", "ml", "--align", "se3"])
    assert "NEES of EST's covariances: mean" in out and "rmse" in out and " ± " in out
