"""The robust fit (sim3fit.fit_similarity_robust, cpp/include/sim3fit/robust.hpp): its building
blocks against numpy twins (the RNG, the 3-point solver, the inlier test's sizes, the robust
scale), its contract (deterministic for a seed, the final model is the ML fit on the inliers,
the inliers are the points within the threshold of that fit) and small seeded runs on
contaminated data. The full claims (hundreds of problems per case, the peers) are in
benchmarks/robust.py."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

import sim3fit
from sim3fit import _core_testing
from sim3fit.problems import add_blunders, random_problem

MASK64 = (1 << 64) - 1


class XoshiroTwin:
    """xoshiro256** (Blackman & Vigna, the reference algorithm) seeded by splitmix64, in Python ints."""

    def __init__(self, seed):
        self.s, x = [], seed
        for _ in range(4):
            x = (x + 0x9E3779B97F4A7C15) & MASK64
            z = x
            z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
            z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
            self.s.append(z ^ (z >> 31))

    @staticmethod
    def rotl(x, k):
        return ((x << k) | (x >> (64 - k))) & MASK64

    def next(self):
        s = self.s
        result = (self.rotl((s[1] * 5) & MASK64, 7) * 9) & MASK64
        t = (s[1] << 17) & MASK64
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = self.rotl(s[3], 45)
        return result

    def below(self, n):
        reject = (1 << 64) % n  # 2⁶⁴ mod n: the draws below it would favour small values
        x = self.next()
        while x < reject:
            x = self.next()
        return x % n


def test_the_rng_is_xoshiro256starstar_seeded_by_splitmix64():
    assert XoshiroTwin(0).s[0] == 0xE220A8397B1DCDAF  # splitmix64(0), the reference's first output
    for seed, bound in ((0, 10), (1, 121), (2**63 + 5, 3), (12345, 2**62 + 1), (7, 1)):
        twin = XoshiroTwin(seed)
        expected = [twin.below(bound) for _ in range(200)]
        got = _core_testing.xoshiro_below(seed, bound, 200)
        assert [int(v) for v in got] == expected or bound > 2**53  # float64 holds the draw exactly below 2⁵³
    twin = XoshiroTwin(99)
    assert [int(v) for v in _core_testing.xoshiro_below(99, 1000, 50)] == [twin.below(1000) for _ in range(50)]


def method1_numpy(x, y, rigid=False):
    cx, cy = x.mean(0), y.mean(0)
    X, Y = x - cx, y - cy
    s = 1.0 if rigid else np.sqrt((Y**2).sum() / (X**2).sum())
    U, _, Vt = np.linalg.svd(Y.T @ X)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return R, cy - s * R @ cx, s


@pytest.mark.parametrize("npar", [7, 6])
def test_minimal_solver_is_method1_on_three_points(npar):
    p = random_problem(8, n=20, noise=0.05)
    for idx in ((0, 1, 2), (5, 11, 17), (19, 3, 8)):
        ok, R, t, s = _core_testing.robust_minimal(p.src, p.dst, *idx, npar)
        Rn, tn, sn = method1_numpy(p.src[list(idx)], p.dst[list(idx)], rigid=npar == 6)
        assert ok
        np.testing.assert_allclose(R, Rn, atol=1e-12)
        np.testing.assert_allclose(t, tn, atol=1e-11)
        assert s == pytest.approx(sn, rel=1e-13)
    exact = random_problem(9, n=5, noise=0.0)
    ok, R, t, s = _core_testing.robust_minimal(exact.src, exact.dst, 0, 1, 2, 7)
    np.testing.assert_allclose(R, exact.truth.R, atol=1e-12)
    assert s == pytest.approx(exact.truth.s, rel=1e-12)
    line = np.outer(np.arange(4.0), [1.0, 2.0, 3.0])
    assert not _core_testing.robust_minimal(line, line + 1, 0, 1, 2, 7)[0]


def test_inlier_sizes_equal_their_numpy_twin():
    p = random_problem(10, n=30, noise=0.02, condition=1e4)
    R, t, s = p.truth.R, p.truth.t, p.truth.s
    Vs, Vd = p.src_cov.copy(), p.dst_cov.copy()
    Vs[4] = 0.0
    Vd[4] = 0.0  # both exact: W singular, never an inlier
    m = _core_testing.robust_sizes(p.src, p.dst, Vs, Vd, np.ascontiguousarray(R), t, s)
    for a in range(30):
        if a == 4:
            assert m[a] == np.inf
            continue
        e = p.dst[a] - s * R @ p.src[a] - t
        assert m[a] == pytest.approx(e @ np.linalg.solve(s**2 * R @ Vs[a] @ R.T + Vd[a], e), rel=1e-9)
    shared = _core_testing.robust_sizes(p.src, p.dst, p.src_cov[:1], p.dst_cov[:1], np.ascontiguousarray(R), t, s)
    e = p.dst - s * p.src @ R.T - t
    W = np.linalg.inv(s**2 * R @ p.src_cov[0] @ R.T + p.dst_cov[0])
    np.testing.assert_allclose(shared, np.einsum("ni,ij,nj->n", e, W, e), rtol=1e-9)


def truncated_mean(y):
    """E[χ²₃ | χ²₃ ≤ y] by scipy: 3·F₅(y)/F₃(y)."""
    return 3 * stats.chi2.cdf(y, 5) / stats.chi2.cdf(y, 3)


def robust_scale_numpy(m, k, c):
    """The growing set of the smallest sizes, each set's ε² solved with scipy's root finder."""
    from scipy.optimize import brentq

    v = np.sort(m[np.isfinite(m)])
    for j in range(max(k, 3), len(v) + 1):
        mean, top = v[:j].mean(), v[j - 1]
        f = lambda x: x * truncated_mean(top / x) - mean
        # no root when the set is flatter than any truncated χ²₃ (mean > 0.6·max): the scale is unbounded
        x = brentq(f, top * 1e-6, top * 1e6, xtol=1e-300, rtol=1e-14) if f(top * 1e6) > 0 else top * 1e6
        if j == len(v) or v[j] > c * x:
            break
    previous = -1
    while True:  # the polish at the threshold
        inside = v <= c * x
        if inside.sum() in (previous, 0):
            return x
        previous = inside.sum()
        x = v[inside].mean() / truncated_mean(c)


def test_truncated_chi2_mean_equals_scipy():
    for y in (1e-6, 1e-3 * 0.999, 1e-3, 0.01, 0.5, 2.0, 7.8, 16.27, 60.0):
        assert _core_testing.chi2_3_truncated_mean(y) == pytest.approx(truncated_mean(y), rel=1e-9)


def fixed_point_from_below(m, k, c):
    """ε² = mean{m ≤ ε²c}/E[χ²₃ | χ²₃ ≤ c] iterated from (k-th smallest)/c: what a local
    optimisation uses (core_scale), and what stalls at a gap between good points."""
    eps2, previous = np.sort(m)[k - 1] / c, -1
    while True:
        inside = m <= c * eps2
        if inside.sum() == previous:
            return eps2
        previous = inside.sum()
        eps2 = m[inside].mean() / truncated_mean(c)


def test_robust_scale_grows_through_the_inliers_and_stops_at_the_blunders():
    c = stats.chi2.ppf(0.999, 3)
    rng = np.random.default_rng(3)
    for outliers, n in ((0.0, 1500), (0.5, 400), (0.8, 1500)):
        m = 0.04**2 * stats.chi2(3).rvs(size=n, random_state=rng)
        bad = rng.random(n) < outliers
        m[bad] = 0.04**2 * np.exp(rng.uniform(np.log(100), np.log(10_000), bad.sum()))  # 10σ to 100σ
        k = int(np.ceil(0.1 * n))
        eps2 = _core_testing.robust_scale(m, k, c)
        if outliers == 0.5:  # the twin is slow (a root per set size)
            assert eps2 == pytest.approx(robust_scale_numpy(m, k, c), rel=1e-9)
        # what the good points alone say (their plain mean), and none of the blunders inside
        assert eps2 == pytest.approx(m[~bad].mean() / 3, rel=0.04)
        assert not (m[bad] <= c * eps2).any() and (m[~bad] <= c * eps2).mean() > 0.99
    # a gap between the good points (the 10 smallest of 25 shrunk, far below the others) does not
    # stop the growing set; the fixed point from below stalls at the 10
    good = np.sort(stats.chi2(3).rvs(size=25, random_state=5))
    good[:10] *= 0.2
    m = np.concatenate([good, [150.0, 400.0, 900.0]])
    eps2 = _core_testing.robust_scale(m, 3, c)
    assert eps2 == pytest.approx(robust_scale_numpy(m, 3, c), rel=1e-9)
    assert (m <= c * eps2).sum() >= 24 and (m[25:] > c * eps2).all()
    assert (m <= c * fixed_point_from_below(m, 3, c)).sum() <= 12


def test_needed_trials_is_the_hypergeometric_count():
    for n_in, n in ((50, 100), (20, 121), (10, 50)):
        p = n_in * (n_in - 1) * (n_in - 2) / (n * (n - 1) * (n - 2))
        assert _core_testing.robust_needed_trials(n_in, n, 0.999, 10**9) == int(np.ceil(np.log(0.001) / np.log1p(-p)))
    assert _core_testing.robust_needed_trials(100, 100, 0.999, 10**9) == 0
    assert _core_testing.robust_needed_trials(2, 100, 0.999, 777) == 777


def contaminated(seed, n=50, fraction=0.5, placement="mixed", eps=0.01, sizes=(10.0, 100.0)):
    p = random_problem(seed, n=n, noise=eps, condition=100.0)
    dst, outliers = add_blunders(seed + 1, p.dst, p.src_cov, p.dst_cov, p.truth, fraction, noise=eps,
                                 placement=placement, sizes=sizes)
    return p, dst, outliers


def rotation_error(R, truth):
    return np.linalg.norm(Rotation.from_matrix(R @ truth.T).as_rotvec())


def test_same_seed_same_result_and_the_final_model_is_the_ml_fit_on_the_inliers():
    p, dst, out = contaminated(21, fraction=0.6)
    a = sim3fit.fit_similarity_robust(p.src, dst, p.src_cov, p.dst_cov, seed=5)
    b = sim3fit.fit_similarity_robust(p.src, dst, p.src_cov, p.dst_cov, seed=5)
    assert a.trials == b.trials and (a.inliers == b.inliers).all()
    np.testing.assert_array_equal(a.R, b.R)
    assert a.noise_level == b.noise_level and a.fit.cost == b.fit.cost
    c = sim3fit.fit_similarity_robust(p.src, dst, p.src_cov, p.dst_cov, seed=6)
    assert (c.inliers == a.inliers).all()  # another sample sequence, the same consensus
    ml = sim3fit.fit_similarity(p.src[a.inliers], dst[a.inliers], p.src_cov[a.inliers], p.dst_cov[a.inliers])
    for name in ("R", "t", "covariance", "covariance_apriori"):
        np.testing.assert_array_equal(getattr(a.fit, name), getattr(ml, name))
    assert (a.fit.s, a.fit.cost, a.fit.dof, a.fit.iterations) == (ml.s, ml.cost, ml.dof, ml.iterations)
    # the inliers are exactly the points whose blunder statistic under the final fit (the others
    # as points left out of it) is within the threshold
    d = a.diagnostics(p.src, dst, p.src_cov, p.dst_cov)
    np.testing.assert_array_equal(a.inliers, d.statistic <= a.threshold)
    assert a.refinement_converged and a.converged and a.stop_reason == "confidence"
    assert a.threshold == pytest.approx(a.noise_level**2 * stats.chi2.ppf(0.999, 3), rel=1e-12)
    assert a.inliers.flags.writeable is False


@pytest.mark.parametrize("known", [True, False])
def test_half_contaminated_problems_inliers_and_accuracy(known):
    """30 random anisotropic problems (condition 100), 50 % blunders of 10–100σ along and across
    the ellipsoids: precision and recall ≥ 0.99 over all points, and the rotation's RMS error
    within 1.1× of the ML fit on the true inliers."""
    tp = fp = fn = 0
    err_robust, err_oracle = [], []
    for seed in range(100, 130):
        p, dst, out = contaminated(seed)
        r = sim3fit.fit_similarity_robust(p.src, dst, p.src_cov, p.dst_cov, noise_level=0.01 if known else None,
                                          seed=seed)
        tp += (r.inliers & ~out).sum()
        fp += (r.inliers & out).sum()
        fn += (~r.inliers & ~out).sum()
        oracle = sim3fit.fit_similarity(p.src[~out], dst[~out], p.src_cov[~out], p.dst_cov[~out])
        err_robust.append(rotation_error(r.R, p.truth.R))
        err_oracle.append(rotation_error(oracle.R, p.truth.R))
        if not known:
            assert r.noise_level == pytest.approx(0.01, rel=0.25)
    assert tp / (tp + fp) >= 0.99 and tp / (tp + fn) >= 0.99, (tp, fp, fn)
    rms = lambda x: np.sqrt(np.mean(np.square(x)))
    assert rms(err_robust) <= 1.1 * rms(err_oracle)


@pytest.mark.parametrize("placement,known,kappa", [("along", True, 0.3), ("mixed", True, 0.3), ("along", False, 0.1)])
def test_eighty_percent_contamination_succeeds(placement, known, kappa):
    """80 % blunders, 20 inliers of 100: no blunder among the inliers and every rotation within 5×
    the RMS error of the ML fit on the true inliers. With ε unknown the quantile score needs
    min_inlier_ratio below the inlier ratio (the default 0.3 is for up to 70 % outliers). (Blunders
    across the ellipsoids at 80 % are harder: benchmarks/robust.py measures them.)"""
    errs, oracle = [], []
    for seed in range(200, 212):
        p, dst, out = contaminated(seed, n=100, fraction=0.8, placement=placement)
        r = sim3fit.fit_similarity_robust(p.src, dst, p.src_cov, p.dst_cov, noise_level=0.01 if known else None,
                                          min_inlier_ratio=kappa, seed=seed)
        errs.append(rotation_error(r.R, p.truth.R))
        o = sim3fit.fit_similarity(p.src[~out], dst[~out], p.src_cov[~out], p.dst_cov[~out])
        oracle.append(rotation_error(o.R, p.truth.R))
        assert not (r.inliers & out).any()
    rms_oracle = np.sqrt(np.mean(np.square(oracle)))
    assert (np.array(errs) < 5 * rms_oracle).all()


def test_the_stereo_scene_of_section_6_with_blunders():
    from sim3fit.experiments.simulation import default_scene, simulate_trial

    scene = default_scene()
    rng = np.random.default_rng(7)
    truth = scene.similarity_true
    for trial in range(4):
        src, dst, Vs, Vd = simulate_trial(scene, 1.0, rng)
        dst_bad, out = add_blunders(rng, dst, Vs, Vd, truth, 0.5, noise=1.0, placement="mixed")
        r = sim3fit.fit_similarity_robust(src, dst_bad, Vs, Vd, seed=trial)
        assert (r.inliers == ~out).mean() >= 0.99 and not (r.inliers & out).any()
        oracle = sim3fit.fit_similarity(src[~out], dst_bad[~out], Vs[~out], Vd[~out])
        assert rotation_error(r.R, truth.R) <= 1.5 * rotation_error(oracle.R, truth.R) + 1e-12


def test_clean_data_keep_nearly_every_point():
    p = random_problem(31, n=200, noise=0.01, condition=100.0)
    r = sim3fit.fit_similarity_robust(p.src, p.dst, p.src_cov, p.dst_cov, noise_level=0.01)
    assert r.n_inliers >= 196  # p = 0.999 loses 0.2 of 200 on average
    assert r.trials < 20  # the first sample's consensus is all points: the confidence is reached at once


def test_rigid_and_shared_covariances():
    p, dst, out = contaminated(41, fraction=0.3)
    p1 = random_problem(41, n=50, noise=0.01, condition=100.0, scale=1.0)
    dst1, out1 = add_blunders(42, p1.dst, p1.src_cov, p1.dst_cov, p1.truth, 0.3, noise=0.01)
    r = sim3fit.fit_similarity_robust(p1.src, dst1, p1.src_cov, p1.dst_cov, parameters="rigid")
    assert r.s == 1.0 and r.fit.dof == 3 * r.n_inliers - 6 and (r.inliers == ~out1).all()
    iso = random_problem(43, n=40, noise=0.01, condition=1.0)
    dsti, outi = add_blunders(44, iso.dst, np.eye(3), np.eye(3), iso.truth, 0.4, noise=0.01)
    r = sim3fit.fit_similarity_robust(iso.src, dsti, 1.0, np.eye(3), noise_level=0.01)
    assert (r.inliers == ~outi).all()


def test_stop_reasons_and_diagnostics_of_all_points():
    p, dst, out = contaminated(51, fraction=0.8)
    r = sim3fit.fit_similarity_robust(p.src, dst, p.src_cov, p.dst_cov, max_trials=3, seed=1)
    assert r.trials == 3 and r.stop_reason == "max_trials" and "max_trials reached (3)" in r.message
    good = sim3fit.fit_similarity_robust(p.src, dst, p.src_cov, p.dst_cov, noise_level=0.01, min_trials=500)
    assert good.trials >= 500
    d = good.diagnostics(p.src, dst, p.src_cov, p.dst_cov)
    np.testing.assert_array_equal(d.in_fit, good.inliers)
    test = d.w_test(0.001, noise_level=0.01)
    np.testing.assert_array_equal(test.rejected[out], True)  # the blunders, tested as points left out
    assert d.redundancy_numbers.sum() == pytest.approx(good.fit.dof, abs=1e-9)
    assert good.to_dict()["robust"]["n_inliers"] == good.n_inliers


def test_batch_equals_single_fits_with_seed_plus_b():
    from sim3fit.robust import fit_similarity_robust_batch

    ps = [contaminated(60 + b, n=40, fraction=0.5) for b in range(6)]
    src = np.stack([p.src for p, _, _ in ps])
    dst = np.stack([d for _, d, _ in ps])
    Vs, Vd = np.stack([p.src_cov for p, _, _ in ps]), np.stack([p.dst_cov for p, _, _ in ps])
    batch = fit_similarity_robust_batch(src, dst, Vs, Vd, seed=10)
    for b in range(6):
        one = sim3fit.fit_similarity_robust(src[b], dst[b], Vs[b], Vd[b], seed=10 + b)
        np.testing.assert_array_equal(batch.R[b], one.R)
        np.testing.assert_array_equal(batch.inliers[b], one.inliers)
        assert batch.trials[b] == one.trials and batch.noise_level[b] == one.noise_level
        # the final fit's statistics and messages, as the single fit has them
        np.testing.assert_array_equal(batch.covariance[b], one.fit.covariance)
        np.testing.assert_array_equal(batch.covariance_apriori[b], one.fit.covariance_apriori)
        np.testing.assert_array_equal(batch.std_errors[b], one.std_errors)
        assert (batch.dof[b], batch.iterations[b], batch.message[b]) == (one.fit.dof, one.fit.iterations, one.message)
        assert batch.status[b] == 0 and batch.warnings[b] == one.fit.warnings
    assert batch.converged.all()
    d = batch.to_dict()
    assert d["message"] == list(batch.message) and np.array(d["covariance"]).shape == (6, 7, 7)


def test_batch_rows_without_a_model_say_why():
    from sim3fit.robust import fit_similarity_robust_batch

    p, dst, _ = contaminated(61, n=12, fraction=0.3)
    src = np.stack([p.src, np.zeros((12, 3)) + np.arange(12)[:, None] * [1.0, 2.0, 3.0]])  # row 1 on a line
    batch = fit_similarity_robust_batch(src, np.stack([dst, 2 * src[1]]), seed=3)
    assert not batch.converged[1] and batch.status[1] == sim3fit.batch.DEGENERATE
    assert "every 3-point sample drawn was degenerate" in batch.message[1]
    with pytest.raises(sim3fit.GeometryError, match="every 3-point sample drawn was degenerate"):
        sim3fit.fit_similarity_robust(src[1], 2 * src[1], seed=4)
    assert np.isinf(batch.covariance[1]).all() and batch.converged[0]


def test_bad_input_names_the_argument():
    p, dst, _ = contaminated(70)
    fit = lambda **kw: sim3fit.fit_similarity_robust(p.src, dst, p.src_cov, p.dst_cov, **kw)
    for value in (0, -1, float("nan"), float("inf"), "1"):
        with pytest.raises(ValueError, match="noise_level must be a finite number > 0 or None"):
            fit(noise_level=value)
    for name in ("confidence", "inlier_probability"):
        for value in (0, 1, 1.5, float("nan")):
            with pytest.raises(ValueError, match=name):
                fit(**{name: value})
    with pytest.raises(ValueError, match="max_trials must be an integer >= 1"):
        fit(max_trials=0)
    with pytest.raises(ValueError, match=r"seed must be an integer in \[0, 2\*\*64\)"):
        fit(seed=-1)
    with pytest.raises(ValueError, match=r"seed must be an integer"):
        fit(seed=1.5)
    with pytest.raises(ValueError, match=r"min_inlier_ratio must be in \(0, 1\]"):
        fit(min_inlier_ratio=0)
    with pytest.raises(ValueError, match="src has 3 points; at least 4 are needed"):
        sim3fit.fit_similarity_robust(p.src[:3], dst[:3])
    bad = dst.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"dst contains NaN or Inf \(first at point 2\)"):
        sim3fit.fit_similarity_robust(p.src, bad, p.src_cov, p.dst_cov)
    line = np.outer(np.arange(10.0), [1.0, 2.0, 3.0])
    with pytest.raises(sim3fit.GeometryError, match="every 3-point sample drawn was degenerate"):
        sim3fit.fit_similarity_robust(line, line + 1.0)


def test_any_input_gives_a_result_or_a_clear_error():
    """Hypothesis: arbitrary small point sets (duplicates, lines, planes, huge and tiny scales,
    zero and shared covariances): a RobustFit, or ValueError (GeometryError) with a message."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st
    from hypothesis.extra.numpy import arrays

    coords = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False, width=64)

    @settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(st.integers(4, 9).flatmap(lambda n: st.tuples(arrays(np.float64, (n, 3), elements=coords),
                                                         arrays(np.float64, (n, 3), elements=coords))),
           st.sampled_from([None, 0.0, 1.0, "mixed"]), st.sampled_from([None, 0.5]), st.booleans())
    def check(pts, cov, eps, rigid):
        src, dst = pts
        if cov == "mixed":
            Vs, Vd = 1.0, np.zeros((len(src), 3))
        else:
            Vs = Vd = cov
        try:
            r = sim3fit.fit_similarity_robust(src, dst, Vs, Vd, noise_level=eps, parameters="rigid" if rigid else "similarity", max_trials=200)
        except ValueError as exc:
            assert str(exc)
            return
        assert r.inliers.shape == (len(src),) and np.isfinite(r.R).all() and np.isfinite(r.t).all()
        assert r.stop_reason in ("confidence", "max_trials") and r.n_inliers >= 3

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sim3fit.GeometryWarning)
        check()


@pytest.mark.parametrize("parameters", ["similarity", "rigid"])
def test_robust_fit_about_an_axis(parameters):
    """rotation_axis: the free robust fit's inliers, then the ML fit about the axis on them,
    re-tested until the set stands: the blunders are left out, R turns about the axis, and the
    result is the ML fit about the axis on the points kept."""
    from sim3fit.problems import random_problem as problem

    axis = np.array([0.0, 0.0, 1.0])
    for seed in range(300, 305):
        p = problem(seed, n=60, noise=0.01, condition=100.0)
        truth = sim3fit.Similarity.from_rotvec(0.7 * axis, [1.0, -2.0, 0.5], 1.0 if parameters == "rigid" else 1.4)
        rng = np.random.default_rng(seed)
        dst = truth.apply(p.src) + 0.01 * sim3fit.problems.sample_noise(rng, np.array(p.dst_cov))
        dst, out = add_blunders(seed + 1, dst, np.zeros((3, 3)), p.dst_cov, truth, 0.4, noise=0.01)
        r = sim3fit.fit_similarity_robust(p.src, dst, 0.0, p.dst_cov, seed=seed, parameters=parameters,
                                          rotation_axis=axis)
        assert np.array_equal(~r.inliers, out), seed
        np.testing.assert_allclose(r.R[:, 2], axis, atol=1e-12)  # about z only
        ml = sim3fit.fit_similarity(p.src[r.inliers], dst[r.inliers], 0.0, p.dst_cov[r.inliers],
                                    parameters=parameters, rotation_axis=axis)
        np.testing.assert_allclose(r.R, ml.R, atol=1e-12)
        assert r.fit.rotation_axis.tolist() == axis.tolist() and r.refinement_converged
        assert np.degrees(rotation_error(r.R, truth.R)) < 0.1


def test_a_bad_rotation_axis_is_named_before_any_work():
    p, dst, _ = contaminated(7)
    with pytest.raises(ValueError, match=r"^rotation_axis must be a non-zero vector"):
        sim3fit.fit_similarity_robust(p.src, dst, p.src_cov, p.dst_cov, rotation_axis=[0, 0, 0])
