"""Statistical calibration of the reported uncertainties, over thousands of seeded simulated
problems with known covariances and small noise (first-order theory is then accurate):

  (i)   95% confidence regions of (ω, t, s) — from covariance_apriori with the χ²_p quantile
        (covariances absolute), from covariance with p·F(p, dof) (covariances known up to
        scale) — cover the truth 95% ± 1.5% of the time; the same for the rigid fit (p = 6), and
        the a-priori regions of Methods 1 and 2 (their own first-order covariances);
  (ii)  2J at the estimate is χ²_dof when the covariances are absolute (Kolmogorov–Smirnov);
  (iii) the mean of ε̂² = 2J/dof is ε² within 2% when the data have covariance ε²·V0 and V0 is
        given.

Monte-Carlo standard errors behind the tolerances (n trials):
  * a coverage fraction has SE sqrt(0.95·0.05/n); n = 4000 gives 0.34%, so ±1.5% is ±4.4 SE
    (n = 1000 for Methods 1 and 2: 0.69%, ±2.2 SE);
  * mean(ε̂²)/ε² = mean(χ²_dof/dof) has SE sqrt(2/(dof·n)); dof = 53, n = 4000 give 0.31%, so
    ±2% is ±6.5 SE;
  * KS at p > 0.01 rejects a correct model 1% of the time; the seed is fixed, so the test is
    deterministic, and a miscalibration of ~2.6% in the CDF (what n = 4000 resolves at that
    level, 1.63/sqrt(n)) fails it.
Each estimate is also biased by O(ε²) relative to its O(ε) spread: at ε = 0.01 that is far below
these tolerances.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

import sim3fit
from sim3fit.problems import random_problem

pytestmark = pytest.mark.slow

N_TRIALS = 4000
N_POINTS = 20
EPSILON = 0.01  # noise relative to the extent (random_problem's extent = 1)
CONDITION = 100.0  # anisotropy of every covariance (ratio of its largest to smallest eigenvalue)
COVERAGE_TOL = 0.015
MEAN_TOL = 0.02


def simulate(seed, rigid=False, n_trials=N_TRIALS, offset=0.0, extent=1.0, noise=EPSILON):
    """Stacked problems with random truths; the covariances given are V0, the noise ε²·V0."""
    rng = np.random.default_rng(seed)
    ps = [random_problem(rng, n=N_POINTS, noise=noise, condition=CONDITION, extent=extent,
                         scale=1.0 if rigid else None, offset=offset) for _ in range(n_trials)]
    arrays = {k: np.stack([getattr(p, k) for p in ps]) for k in ("src", "dst", "src_cov", "dst_cov")}
    truth = dict(R=np.stack([p.truth.R for p in ps]), t=np.stack([p.truth.t for p in ps]),
                 s=np.array([p.truth.s for p in ps]))
    return arrays, truth


def errors(r, truth, npar):
    """(ω, t, s) estimate minus truth; ω the rotation vector of R̂·R_trueᵀ (left perturbation,
    the order of the covariances)."""
    omega = Rotation.from_matrix(np.einsum("bij,bkj->bik", r.R, truth["R"])).as_rotvec()
    d = np.concatenate([omega, r.t - truth["t"], (r.s - truth["s"])[:, None]], axis=1)
    return d[:, :npar]


def mahalanobis2(d, cov):
    return np.einsum("bi,bi->b", d, np.linalg.solve(cov, d[..., None])[..., 0])


@pytest.fixture(scope="module")
def similarity_absolute():
    """ml fits of problems given their absolute covariances ε²·V0."""
    a, truth = simulate(20110601)
    r = sim3fit.fit_similarity_batch(a["src"], a["dst"], EPSILON**2 * a["src_cov"], EPSILON**2 * a["dst_cov"])
    assert r.converged.all(), set(r.message)
    return r, truth


@pytest.fixture(scope="module")
def similarity_relative():
    """The same problems given V0 only (the covariances known up to the factor ε²)."""
    a, truth = simulate(20110601)
    r = sim3fit.fit_similarity_batch(a["src"], a["dst"], a["src_cov"], a["dst_cov"])
    assert r.converged.all(), set(r.message)
    return r, truth


def coverage_apriori(r, truth, npar):
    return float(np.mean(mahalanobis2(errors(r, truth, npar), r.covariance_apriori)
                         <= stats.chi2.ppf(0.95, npar)))


def coverage_aposteriori(r, truth, npar):
    # With ε² estimated by ε̂² = 2J/dof (independent of the estimate to first order), dᵀΣ̂⁻¹d/p
    # is F(p, dof)-distributed.
    return float(np.mean(mahalanobis2(errors(r, truth, npar), r.covariance) / npar
                         <= stats.f.ppf(0.95, npar, r.dof)))


def test_apriori_region_coverage(similarity_absolute):
    r, truth = similarity_absolute
    cov = coverage_apriori(r, truth, 7)
    print(f"a-priori 95% region (χ²_7) covers the truth in {cov:.4f} of {len(r)} problems")
    assert abs(cov - 0.95) <= COVERAGE_TOL


def test_aposteriori_region_coverage(similarity_relative):
    r, truth = similarity_relative
    cov = coverage_aposteriori(r, truth, 7)
    print(f"a-posteriori 95% region (7·F(7, {r.dof})) covers the truth in {cov:.4f}")
    assert abs(cov - 0.95) <= COVERAGE_TOL


def test_the_apriori_covariance_does_not_depend_on_knowing_epsilon(similarity_absolute, similarity_relative):
    # Given V0, covariance_apriori is per unit ε² (docs): ε²·that is the absolute one.
    ra, _ = similarity_absolute
    rr, _ = similarity_relative
    np.testing.assert_allclose(EPSILON**2 * rr.covariance_apriori, ra.covariance_apriori, rtol=1e-6,
                               atol=1e-9 * np.abs(ra.covariance_apriori).max())
    np.testing.assert_allclose(rr.covariance, ra.covariance, rtol=1e-6, atol=1e-9 * np.abs(ra.covariance).max())


def test_2J_is_chi_square_when_covariances_are_absolute(similarity_absolute):
    r, _ = similarity_absolute
    stat = 2.0 * r.cost
    ks = stats.kstest(stat, stats.chi2(r.dof).cdf)
    print(f"2J vs χ²_{r.dof}: KS statistic {ks.statistic:.4f}, p = {ks.pvalue:.3f}; "
          f"mean 2J = {stat.mean():.3f} (dof {r.dof})")
    assert ks.pvalue > 0.01
    # and the goodness-of-fit p-values are then uniform: 5% of them below 0.05 (SE 0.34%)
    assert abs(np.mean(r.p_value < 0.05) - 0.05) <= COVERAGE_TOL


def test_mean_noise_estimate_is_epsilon_squared(similarity_relative):
    r, _ = similarity_relative
    ratio = float(np.mean(r.noise_level**2) / EPSILON**2)
    print(f"mean ε̂²/ε² = {ratio:.4f} over {len(r)} problems (SE {np.sqrt(2 / (r.dof * len(r))):.4f})")
    assert abs(ratio - 1.0) <= MEAN_TOL


def test_rigid_fit_coverage():
    a, truth = simulate(19980512, rigid=True)
    r = sim3fit.fit_similarity_batch(a["src"], a["dst"], EPSILON**2 * a["src_cov"], EPSILON**2 * a["dst_cov"],
                                     parameters="rigid")
    assert r.converged.all() and r.dof == 3 * N_POINTS - 6
    cov_ap = coverage_apriori(r, truth, 6)
    cov_post = coverage_aposteriori(r, truth, 6)
    ks = stats.kstest(2.0 * r.cost, stats.chi2(r.dof).cdf)
    print(f"rigid: a-priori (χ²_6) {cov_ap:.4f}, a-posteriori (6·F(6, {r.dof})) {cov_post:.4f}, "
          f"KS p of 2J = {ks.pvalue:.3f}")
    assert abs(cov_ap - 0.95) <= COVERAGE_TOL
    assert abs(cov_post - 0.95) <= COVERAGE_TOL
    assert ks.pvalue > 0.01


def test_coverage_at_ecef_offsets():
    # A GPS-like network: centroids 4e6 m from the origin, 10 km across, 1 cm noise (ε = 1e-6 of
    # the extent). t and ω are then correlated to 1 - 1e-5, and the covariance goes through the
    # library's frame change. First-order theory needs the curvature of t(ω) at the lever arm
    # |c| to be small against the spread of the centroid's image: |c|·σ_ω² ≪ σ_m, i.e.
    # |c|·ε/(extent·sqrt(N)) ≈ 1e-4 here. (With extent 1 m and 1 cm noise it is ≈ 1e4 and the
    # ellipsoids in (ω, t, s) cover almost nothing: the covariance of t at the user's origin is
    # only a first-order statement, see docs/contract.md.)
    eps = 1e-6
    a, truth = simulate(6378137, n_trials=2000, offset=4e6 / np.sqrt(3.0), extent=1e4, noise=eps)
    r = sim3fit.fit_similarity_batch(a["src"], a["dst"], a["src_cov"], a["dst_cov"])
    assert r.converged.all(), set(r.message)
    ra = sim3fit.fit_similarity_batch(a["src"], a["dst"], eps**2 * a["src_cov"], eps**2 * a["dst_cov"])
    cov_ap = coverage_apriori(ra, truth, 7)
    cov_post = coverage_aposteriori(r, truth, 7)
    ratio = float(np.mean(r.noise_level**2) / eps**2)
    # n = 2000: SE 0.49%, ±1.5% is ±3.1 SE; mean ε̂²/ε²: SE 0.43%
    print(f"ECEF offsets: a-priori {cov_ap:.4f}, a-posteriori {cov_post:.4f} of {len(r)}; "
          f"mean ε̂²/ε² = {ratio:.4f}")
    assert abs(cov_ap - 0.95) <= COVERAGE_TOL
    assert abs(cov_post - 0.95) <= COVERAGE_TOL
    assert abs(ratio - 1.0) <= MEAN_TOL


@pytest.mark.parametrize("method", ["isotropic", "ml-rotation"])
def test_closed_form_methods_apriori_coverage(method):
    # Methods 1 and 2 report their own first-order covariance (propagated through the closed
    # form, not H⁻¹): with absolute covariances their regions must cover as well. (Their J is
    # not at a minimum, so 2J/dof over-estimates ε² and only the a-priori region is checked.)
    a, truth = simulate(31415, n_trials=1000)
    r = sim3fit.fit_similarity_batch(a["src"], a["dst"], EPSILON**2 * a["src_cov"], EPSILON**2 * a["dst_cov"],
                                     method=method)
    assert r.converged.all(), set(r.message)
    cov = coverage_apriori(r, truth, 7)
    # n = 1000: SE 0.69%, ±1.5% is ±2.2 SE (fixed seed)
    print(f"{method}: a-priori 95% region covers the truth in {cov:.4f} of {len(r)}")
    assert abs(cov - 0.95) <= COVERAGE_TOL


def test_ml_is_at_least_as_accurate_as_the_closed_forms(similarity_absolute):
    # The ML covariance is the KCR bound to first order: the closed forms' reported covariances
    # (same problems) must not be smaller on average (trace, which weights the rotation part).
    r, truth = similarity_absolute
    a, _ = simulate(20110601, n_trials=300)
    iso = sim3fit.fit_similarity_batch(a["src"], a["dst"], EPSILON**2 * a["src_cov"], EPSILON**2 * a["dst_cov"],
                                       method="isotropic")
    ml = r.covariance_apriori[:300]
    ratios = [float(np.mean(iso.covariance_apriori[:, k, k] / ml[:, k, k])) for k in range(7)]
    print("mean variance ratio Method 1 / ML per parameter:", np.round(ratios, 3))
    assert min(ratios) >= 1.0
