"""The robust fit with ε unknown and no min_inlier_ratio (issue 25): the a-contrario score and the
two-scales test of cpp/include/sim3fit/robust.hpp against numpy twins, the stereo-like scene of
the issue (80 % blunders of 0.2–1 m across elongated ellipsoids, where the κ-quantile score
returned a model 40–49° off as converged), and the report of an inlier set that is two
populations. The measurements over many problems are in benchmarks/robust.py."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.special import gammaln

import sim3fit
from sim3fit import _core, _core_testing
from sim3fit.problems import random_problem, ray_problem


def rotation_error(R, truth):
    return np.linalg.norm(Rotation.from_matrix(R @ truth.T).as_rotvec())


def contrario_twin(src, dst, Vs, Vd, R, t, s, k_min=4):
    """log NFA = min_k log[(n − 3)·C(n, k)·C(k, 3)·Π_{j=4..k} (4π/3)·δ_k^{3/2}·sqrt(det M_j)/V] over
    the sizes sorted, δ_k the k-th, V the principal box of dst (sides at least 1e-2 of the longest)."""
    n = src.shape[0]
    e = dst - s * src @ R.T - t
    M = s**2 * np.einsum("ij,njk,lk->nil", R, np.broadcast_to(Vs, (n, 3, 3)), R) + Vd
    m = np.einsum("ni,ni->n", e, np.linalg.solve(M, e[..., None])[..., 0])
    logdet = np.linalg.slogdet(M)[1]
    centred = dst - dst.mean(0)
    _, axes = np.linalg.eigh(centred.T @ centred)
    proj = centred @ axes
    side = proj.max(0) - proj.min(0)
    log_volume = np.log(np.maximum(side, 1e-2 * side.max())).sum()
    order = np.argsort(m, kind="stable")
    m, logdet = m[order], logdet[order]
    lgc = lambda a, b: gammaln(a + 1) - gammaln(b + 1) - gammaln(a - b + 1)  # noqa: E731
    best = (np.inf, 0)
    for k in range(max(k_min, 4), n + 1):
        log_alpha = np.log(4 * np.pi / 3) + 1.5 * np.log(m[k - 1]) - log_volume
        value = np.log(n - 3) + lgc(n, k) + lgc(k, 3) + (k - 3) * log_alpha + 0.5 * logdet[3:k].sum()
        if value < best[0]:
            best = (value, k)
    return best[0], best[1], m[best[1] - 1], log_volume


def test_contrario_score_equals_its_numpy_twin():
    for seed in range(6):
        p = random_problem(seed, n=40, noise=0.01, condition=30.0)
        # at the truth and at a perturbed model: a tight and a loose structure
        for angle in (0.0, 0.05):
            R = Rotation.from_rotvec([angle, 0.0, 0.0]).as_matrix() @ p.truth.R
            args = (p.src, p.dst, p.src_cov, p.dst_cov, R, p.truth.t, p.truth.s)
            log_nfa, k, delta, log_volume = _core_testing.contrario_score(*args, 4)
            want = contrario_twin(*args)
            assert log_nfa == pytest.approx(want[0], rel=1e-9, abs=1e-9)
            assert (k, delta) == (want[1], pytest.approx(want[2], rel=1e-12))
            assert log_volume == pytest.approx(want[3], rel=1e-12)
        # the score is scale free: ε multiplies every size and det M alike
        scaled = _core_testing.contrario_score(p.src, p.dst, 9.0 * p.src_cov, 9.0 * p.dst_cov, p.truth.R, p.truth.t,
                                               p.truth.s, 4)
        at_truth = _core_testing.contrario_score(p.src, p.dst, p.src_cov, p.dst_cov, p.truth.R, p.truth.t, p.truth.s, 4)
        assert scaled[0] == pytest.approx(at_truth[0], rel=1e-9)


def test_two_scales_splits_mixtures_and_not_one_population():
    rng = np.random.default_rng(3)
    statistics = []
    for n in (20, 60, 200):
        for _ in range(40):
            split, statistic = _core_testing.two_scales_statistic(rng.chisquare(3, n))
            assert not split
            statistics.append(statistic)
    # the false-alarm level of the report (measured 99.9 % quantile 10–12.5 over 300 draws per n)
    assert np.mean(np.array(statistics) > _core.SPLIT_WARN) <= 0.02
    for _ in range(10):
        y = np.r_[rng.chisquare(3, 40), 100.0 * rng.chisquare(3, 160)]
        split, statistic = _core_testing.two_scales_statistic(y)
        assert split and statistic > 100


@pytest.mark.parametrize("seed", range(6))
def test_the_issues_scene_is_solved_without_a_threshold(seed):
    """80 % blunders of 0.2–1 m across 10:1 ellipsoids, ε unknown: the κ = 0.3 quantile score gave
    40–49° and ~all 200 points as converged; the a-contrario score finds exactly the inliers."""
    p, out = ray_problem(seed)
    src, dst, Vs, Vd, R = p.src, p.dst, p.src_cov, p.dst_cov, p.truth.R
    known = sim3fit.fit_similarity_robust(src, dst, Vs, Vd, noise_level=1.0, seed=seed)
    r = sim3fit.fit_similarity_robust(src, dst, Vs, Vd, seed=seed)
    assert np.array_equal(r.inliers, ~out)
    assert r.converged and r.structure_problem is None
    assert 0.7 < r.noise_level < 1.4
    assert rotation_error(r.R, R) < 1.5 * rotation_error(known.R, R) + 1e-4
    assert r.log_nfa < -100
    d = r.to_dict()["robust"]
    assert d["log_nfa"] == r.log_nfa and d["structure_problem"] is None


def test_an_inlier_set_of_two_populations_is_reported_not_converged():
    """Every point fits the truth, but 100 of 200 have covariances 100× too small (their sizes
    are 100·χ²₃): no threshold separates them, and the result must say the inliers are two
    populations instead of converging."""
    p = random_problem(11, n=200, noise=1.0, condition=10.0)
    rng = np.random.default_rng(5)
    wide = rng.permutation(200) < 100
    Vd = np.array(p.dst_cov)
    Vs = np.array(p.src_cov)
    # the noise of the wide points is 10× what their covariances say
    M = p.truth.s**2 * p.truth.R @ Vs @ p.truth.R.T + Vd
    dst = np.array(p.dst)
    dst[wide] += (np.linalg.cholesky(M[wide]) @ rng.normal(size=(100, 3, 1)))[..., 0] * np.sqrt(99.0)
    r = sim3fit.fit_similarity_robust(p.src, dst, Vs, Vd, seed=0)
    if r.n_inliers > 110:  # the wide points kept: the set is two populations
        assert not r.converged
        assert "two populations" in r.message
    else:  # the tight ones found alone (a wide point whose 100·χ²₃ is below the threshold passes)
        assert (r.inliers & ~wide).sum() >= 98 and (r.inliers & wide).sum() <= 5
    batch = sim3fit.robust.fit_similarity_robust_batch(p.src[None], dst[None], Vs[None], Vd[None], seed=0)
    assert bool(batch.converged[0]) == r.converged
    assert batch.split_statistic[0] == pytest.approx(r.split_statistic, rel=1e-12)


def stereo_near_blunders(seed, fraction=0.9):
    """§6's stereo scene with blunders of 10–100σ across each point's ellipsoid (benchmarks/robust.py)."""
    from sim3fit.experiments.simulation import default_scene, simulate_trial
    from sim3fit.problems import add_blunders

    scene = default_scene()
    rng = np.random.default_rng(seed)
    src, dst, Vs, Vd = simulate_trial(scene, 1.0, rng)
    dst, out = add_blunders(rng, dst, Vs, Vd, scene.similarity_true, fraction, noise=1.0, placement="across")
    return src, dst, Vs, Vd, out


@functools.lru_cache(maxsize=None)
def composite_results(seeds):
    """(flagged, silent): the results that keep most blunders, reported or returned as converged
    (cached: two tests read the same runs)."""
    flagged = silent = 0
    for seed in seeds:
        src, dst, Vs, Vd, out = stereo_near_blunders(seed)
        r = sim3fit.fit_similarity_robust(src, dst, Vs, Vd, seed=seed)
        if (r.inliers & out).sum() > r.n_inliers / 2:
            silent += r.converged
            flagged += not r.converged
    return flagged, silent


def test_near_blunders_at_90_percent_are_reported_when_they_are_kept():
    """Blunders of 10–100σ near their points form a structure with the inliers ("all points at a
    large ε"), which no scale-free score tells apart by concentration: the result keeps them, and
    the two-scales test reports most of those results as not converged (docs/outliers.md)."""
    flagged, _ = composite_results(tuple(range(8)))
    assert flagged >= 4


@pytest.mark.xfail(strict=True, reason="issue 25 open: 6 of 20 such results at 90 % are returned as converged "
                                       "(cliques of 19–22 blunders at ε̂ 1.5–1.7 that the second opinion takes for the "
                                       "tightest structure, or inliers whose 2·log LR is inside the pure-χ²₃ range)")
def test_near_blunders_at_90_percent_are_never_returned_as_converged():
    _, silent = composite_results(tuple(range(8)))
    assert silent == 0


def test_the_second_opinion_recovers_the_inliers_at_80_percent_across():
    """80 % blunders of 10–100σ across the ellipsoids on the stereo scene: the a-contrario phase
    takes "every point at a large ε"; the second opinion (the κ = 0.05 search) finds the tight
    structure, its tightness test is far above 40, and the fit is redone from it: exactly the
    inliers, converged, the rotation as accurate as the fit on the true inliers. The batch
    carries the same."""
    adopted = []
    for seed in range(4):
        src, dst, Vs, Vd, out = stereo_near_blunders(seed, fraction=0.8)
        r = sim3fit.fit_similarity_robust(src, dst, Vs, Vd, seed=seed)
        adopted.append(r.tighter_adopted)
        assert r.tighter_statistic > 100, r.tighter_statistic
        assert r.converged, r.message
        np.testing.assert_array_equal(r.inliers, ~out)
        oracle = sim3fit.fit_similarity(src[~out], dst[~out], Vs[~out], Vd[~out])
        assert Rotation.from_matrix(r.R @ oracle.R.T).magnitude() < 1e-9
        b = sim3fit.robust.fit_similarity_robust_batch(src[None], dst[None], Vs[None], Vd[None], seed=seed)
        assert bool(b.tighter_adopted[0]) == r.tighter_adopted
        assert b.tighter_statistic[0] == pytest.approx(r.tighter_statistic, rel=1e-12)
    assert all(adopted)


def test_the_second_opinion_leaves_a_clean_fit_alone():
    """Without blunders every point is an inlier, so the second opinion runs, and it finds the same
    model: its tightness statistic is far below 40 (or its ε is not 4× smaller) and nothing is
    redone — the result is the ε-known fit's inlier set."""
    for seed in range(4):
        src, dst, Vs, Vd, out = stereo_near_blunders(seed, fraction=0.0)
        r = sim3fit.fit_similarity_robust(src, dst, Vs, Vd, seed=seed)
        assert not out.any() and r.converged
        assert r.tighter_statistic != 0.0 and not r.tighter_adopted
        known = sim3fit.fit_similarity_robust(src, dst, Vs, Vd, noise_level=1.0, seed=seed)
        np.testing.assert_array_equal(r.inliers, known.inliers)
