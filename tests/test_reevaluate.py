"""fit_similarity(covariance_model=...): covariances re-evaluated at the estimated true points."""

import numpy as np
import pytest
from scipy.optimize import minimize

import sim3fit
from sim3fit._reevaluate import estimated_true_points
from sim3fit.experiments.montecarlo import run_fig2, trial_rng
from sim3fit.experiments.simulation import covariance_model, default_scene, simulate_trial, true_points
from sim3fit.problems import random_problem
from sim3fit.stereo import point_covariance, triangulate


def test_estimated_true_points_are_the_ml_points_and_satisfy_the_model():
    p = random_problem(3, n=9, noise=0.05, condition=100.0)
    f = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    a, b = estimated_true_points(f.R, f.t, f.s, p.src, p.dst, p.src_cov, p.dst_cov)
    np.testing.assert_allclose(b, f.s * a @ f.R.T + f.t, atol=1e-12 * np.abs(b).max())
    # each r̂_α minimises the α-th term of the unreduced cost with (R, t, s) fixed; its minimum is
    # the α-th term of J (9)
    for i in range(3):
        Vi, Vpi = np.linalg.inv(p.src_cov[i]), np.linalg.inv(p.dst_cov[i])

        def term(x):
            d, dp = p.src[i] - x, p.dst[i] - (f.s * f.R @ x + f.t)
            return d @ Vi @ d + dp @ Vpi @ dp

        best = minimize(term, p.src[i], method="BFGS", options={"gtol": 1e-12}).x
        np.testing.assert_allclose(a[i], best, atol=1e-7)
    e = p.dst - (f.s * p.src @ f.R.T + f.t)
    W = np.linalg.inv(f.s ** 2 * f.R @ p.src_cov @ f.R.T + p.dst_cov)
    J = 0.5 * np.einsum("ni,nij,nj->", e, W, e)
    unreduced = 0.5 * sum((p.src[i] - a[i]) @ np.linalg.solve(p.src_cov[i], p.src[i] - a[i])
                          + (p.dst[i] - b[i]) @ np.linalg.solve(p.dst_cov[i], p.dst[i] - b[i]) for i in range(9))
    assert unreduced == pytest.approx(J, rel=1e-10) and J == pytest.approx(f.cost, rel=1e-10)


def test_point_covariance_is_the_triangulation_covariance_at_the_point():
    scene = default_scene()
    c1, c2 = scene.cameras
    X, _ = true_points(scene)
    V = point_covariance(c1, c2, X)
    _, V_tri = triangulate(c1.P, c2.P, c1.project(X), c2.project(X), corrected=True)
    np.testing.assert_allclose(V, V_tri, rtol=1e-10, atol=1e-14 * np.abs(V).max())
    with pytest.raises(ValueError, match=r"X: point 0 cannot be triangulated"):
        point_covariance(c1, c2, [c1.center])


def test_the_result_is_a_fixed_point_of_the_model():
    scene = default_scene()
    model = covariance_model(scene)
    src, dst, Vs, Vd = simulate_trial(scene, 2.0, trial_rng(0, 9, 1))
    plain = sim3fit.fit_similarity(src, dst, Vs, Vd)
    f = sim3fit.fit_similarity(src, dst, Vs, Vd, covariance_model=model)
    assert f.converged and f.message == "converged" and 2 <= f.reevaluations <= 10
    assert plain.reevaluations == 0 and f.to_dict()["reevaluations"] == f.reevaluations
    # the covariances that are the model at their own true points for f's (R, t, s) (the map's
    # fixed point, by iterating it), given to a refit, move nothing measurable
    Va, Vb = Vs, Vd
    for _ in range(8):
        Va, Vb = model(*estimated_true_points(f.R, f.t, f.s, src, dst, Va, Vb))
    again = sim3fit.fit_similarity(src, dst, Va, Vb, init=f.transform)
    d = np.concatenate([sim3fit.Similarity(again.R @ f.R.T, np.zeros(3)).rotvec, again.t - f.t, [again.s - f.s]])
    assert np.max(np.abs(d) / f.std_errors) < 1e-5
    # and it did move from the plain fit by a visible fraction of a standard error
    d0 = np.concatenate([sim3fit.Similarity(plain.R @ f.R.T, np.zeros(3)).rotvec, plain.t - f.t, [plain.s - f.s]])
    assert np.max(np.abs(d0) / f.std_errors) > 1e-3
    # without covariances the model at the measured points starts it: the same fixed point
    g = sim3fit.fit_similarity(src, dst, covariance_model=model)
    assert np.abs(g.R - f.R).max() < 1e-9 and g.s == pytest.approx(f.s, rel=1e-9)


def test_a_constant_model_changes_nothing():
    p = random_problem(4, n=10, noise=0.02, condition=50.0)
    plain = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    f = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov,
                               covariance_model=lambda a, b: (p.src_cov, p.dst_cov))
    assert f.reevaluations == 1 and f.converged
    assert np.abs(f.R - plain.R).max() < 1e-13 and f.cost == pytest.approx(plain.cost, rel=1e-12)


def test_a_model_that_does_not_settle_is_reported_and_keeps_the_plain_fit():
    scene = default_scene()
    src, dst, Vs, Vd = simulate_trial(scene, 2.0, trial_rng(0, 9, 2))
    plain = sim3fit.fit_similarity(src, dst, Vs, Vd)
    f = sim3fit.fit_similarity(src, dst, Vs, Vd, covariance_model=covariance_model(scene), max_reevaluations=1)
    assert not f.converged and f.reevaluations == 1
    assert f.message.startswith("covariances re-evaluated at the estimated true points: they did not settle in 1 "
                                "rounds") and f.message.endswith("this is the fit with the covariances as given")
    assert np.array_equal(f.R, plain.R) and f.cost == plain.cost


def test_beyond_the_first_order_it_falls_back_to_the_plain_fit():
    """Random range-sensor problems at 50 % along-ray noise (anisotropic.py): the re-evaluation has no
    stable fixed point near the estimate; every trial keeps the plain fit, flagged."""
    from sim3fit.experiments import anisotropic as A

    r = A.run_study(sigmas=(0.05,), trials=12, seed=1, methods=("ml", "ml-reevaluated"), progress=False)
    assert r.not_converged[0, 1] >= 10
    kept = np.all(r.normalised[0, 1] == r.normalised[0, 0], axis=1)
    reevaluated_ok = ~kept
    assert kept.sum() >= r.not_converged[0, 1] - r.not_converged[0, 0]  # every failure is the plain fit
    assert reevaluated_ok.sum() <= 2


def test_random_range_sensor_problems_reach_the_oracle_at_moderate_noise():
    from sim3fit.experiments import anisotropic as A

    r = A.run_study(sigmas=(0.01,), trials=120, seed=2, progress=False)
    ratio, z = r.paired("ml-reevaluated", "ml-oracle")
    assert np.all(np.abs(z) < 3.0) and r.not_converged[0, r.methods.index("ml-reevaluated")] <= 2
    ratio_plain, z_plain = r.paired("ml-reevaluated", "ml")
    assert ratio_plain[0, 0] < 0.95 and z_plain[0, 0] < -2  # E_R: the plain fit is visibly worse here
    assert "M3r" in r.table() and np.all(r.ratio_se > 0)


@pytest.mark.parametrize("kw, message", [
    (dict(covariance_model=3), "covariance_model must be callable, got int"),
    (dict(covariance_model=lambda a, b: (1.0, 1.0), method="isotropic"),
     "covariance_model re-evaluates the ML fit"),
    (dict(covariance_model=lambda a, b: (1.0, 1.0), max_reevaluations=0), "max_reevaluations must be an integer >= 1"),
    (dict(covariance_model=lambda a, b: np.eye(3)), r"covariance_model must return a pair \(src_cov, dst_cov\)"),
    (dict(covariance_model=lambda a, b: (np.ones((2, 3, 3)), 1.0)), "covariance_model returned a bad src_cov: "),
    (dict(covariance_model=lambda a, b: (1.0, None)), "covariance_model returned a bad dst_cov: "),
])
def test_bad_models_are_refused_clearly(kw, message):
    p = random_problem(5, n=6)
    with pytest.raises(ValueError, match=message):
        sim3fit.fit_similarity(p.src, p.dst, **kw)


def test_in_the_stereo_scene_it_reaches_the_oracle_and_never_loses_to_the_plain_fit():
    """The claim of issue 16 on a CI budget (the 1000-trial figures: docs/fig2.md): at σ = 2 px,
    Method 3 with re-evaluated covariances equals the oracle within Monte-Carlo error, paired
    over the same trials, and is not significantly worse than Method 3 as the paper does it."""
    r = run_fig2(sigmas=(2.0,), trials=200, seed=11, methods=("ml", "ml-reevaluated", "ml-oracle"), workers=1)
    ratio_oracle, z_oracle = r.paired("ml-reevaluated", "ml-oracle")
    assert np.all(np.abs(z_oracle) < 3.0) and np.all(np.abs(ratio_oracle - 1) < 0.03)
    ratio_plain, z_plain = r.paired("ml-reevaluated", "ml")
    assert np.all(z_plain < 2.0)
    assert ratio_plain[:, 1].max() < 0.99  # E_t, where evaluating at the noisy points costs most
    assert r.not_converged.sum() == 0 and r.reevaluations.max() <= 10
    assert "rounds: mean" in r.table()


def test_the_model_gets_read_only_copies_and_its_defects_are_its_own():
    p = random_problem(1, n=8, noise=0.01)
    seen = []

    def model(a, b):
        seen.append((a, b))
        return p.src_cov, p.dst_cov

    src = p.src.copy()
    sim3fit.fit_similarity(src, p.dst, p.src_cov, p.dst_cov, covariance_model=model)
    a, b = seen[0]
    assert not a.flags.writeable and not b.flags.writeable and not np.shares_memory(a, src)
    bad = p.src_cov.copy()
    bad[3] = -bad[3]
    with pytest.raises(ValueError, match=r"^covariance_model returned a bad src_cov: src_cov\[3\] is not positive"):
        sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, covariance_model=lambda a, b: (bad, p.dst_cov))
    nan = p.dst_cov.copy()
    nan[2, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"^covariance_model returned a bad dst_cov: dst_cov contains NaN"):
        sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, covariance_model=lambda a, b: (p.src_cov, nan))


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 1e-3, 0.3, 1.4, 1.7, 3.0])
def test_the_rounds_rotation_vector_is_scipys(angle):
    """parameter_move's log map (atan2 of the skew part and the trace) against scipy's, from
    turns of rounding size to past 90° (where it hands over to scipy)."""
    from scipy.spatial.transform import Rotation

    from sim3fit._reevaluate import _rotation_vector

    rng = np.random.default_rng(int(angle * 1e3) + 7)
    w = rng.normal(size=3)
    w *= angle / np.linalg.norm(w)
    D = Rotation.from_rotvec(w).as_matrix()
    np.testing.assert_allclose(_rotation_vector(D), Rotation.from_matrix(D).as_rotvec(), rtol=1e-12,
                               atol=1e-15 * max(angle, 1e-300))


@pytest.mark.parametrize("shared", [False, True])
def test_the_cores_true_points_are_the_numpy_twins(shared):
    import twins

    p = random_problem(8, n=25, noise=0.05, condition=100.0)
    Vs, Vd = (p.src_cov[:1], p.dst_cov[:1]) if shared else (p.src_cov, p.dst_cov)
    f = sim3fit.fit_similarity(p.src, p.dst, Vs, Vd)
    a, b = estimated_true_points(f.R, f.t, f.s, p.src, p.dst, Vs, Vd)
    a0, b0 = twins.estimated_true_points(f.R, f.t, f.s, p.src, p.dst, Vs, Vd)
    np.testing.assert_allclose(a, a0, rtol=0, atol=1e-13 * np.abs(a0).max())
    np.testing.assert_allclose(b, b0, rtol=0, atol=1e-13 * np.abs(b0).max())
