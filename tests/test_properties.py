"""Property-based tests (hypothesis) of the estimators: exact recovery, equivariance under
similarities of either point set, inversion, permutation and covariance-scale invariance, over
extreme but valid data (ECEF-size offsets, scales and extents 1e-3..1e3, rotations near 0 and
180°, covariances of condition number up to 1e8).

How the tolerances are set (never tuned to pass):

* Exact recovery. Noise-free data are exact only up to the rounding of their coordinates,
  eps·|x|. Relative to the configuration's spread that is ``rounding_floor(p)`` =
  eps·max|x| / (second principal spread), the relative error the inputs themselves carry (the
  second spread is the one that fixes the rotation about the major axis). So the bound is the
  1e-9 asked for plus a small multiple (ROUND_K) of that floor: 1e-9 wherever float64 can
  resolve it, the data's own rounding where it cannot (ECEF offsets with extents ~1 m).
* Comparisons of two fits of mathematically equivalent problems (equivariance, inverse,
  permutation, covariance scale) are measured in the fits' own a-posteriori standard errors.
  Two sources separate them:
  - convergence: a converged LM has Newton decrement ≤ _GTOL_LIMIT·J (its documented stopping
    rule), i.e. it is within sqrt(_GTOL_LIMIT·dof/2) standard errors (Mahalanobis) of the exact
    minimum; two fits are within twice that;
  - rounding of the inputs (the transformed copies are rounded when formed, and every fit
    rounds when centring): for a perturbation δ of the data, a (linearised) estimator whose
    covariance is L·V·Lᵀ moves each parameter by at most σ_k·‖δ‖_{V⁻¹} (Cauchy–Schwarz; for the
    ML estimate it is the projection property of weighted least squares). ``rounding_norm``
    bounds ‖δ‖_{V⁻¹} for |δ| ≤ ROUND_K·eps·|x| per coordinate.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import sim3fit
from sim3fit import Similarity, fit_similarity, fit_similarity_batch, rotation_angle
from sim3fit import _core
from sim3fit.problems import random_problem
from reference import skew

EPS = np.finfo(float).eps
ROUND_K = 30.0  # roundings per coordinate on the way through a fit: centring, products, sums
GTOL_LIMIT = _core.GTOL_LIMIT  # the LM's loosest accepted Newton decrement, relative to J
NOISE = 0.01  # point noise relative to the extent, for the comparisons of noisy fits
# The comparisons assert convergence; a few draws (N = 4, condition 1e8) need just over the
# default 100 LM iterations (test_ml_converges_given_enough_iterations).
MAX_ITER = 1000

SETTINGS = settings(max_examples=300, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])


# --- strategies ------------------------------------------------------------------------------


def log_uniform(lo, hi):
    return st.floats(math.log10(lo), math.log10(hi)).map(lambda e: 10.0**e)


# Extremes drawn often (sampled_from) and everything between (log-uniform).
SCALES = st.one_of(st.sampled_from([1e-3, 1.0, 1e3]), log_uniform(1e-3, 1e3))
EXTENTS = st.one_of(st.sampled_from([1e-3, 1.0, 1e3]), log_uniform(1e-3, 1e3))
OFFSETS = st.one_of(st.just(0.0), st.sampled_from([1e6, 1e7]), log_uniform(1e6, 1e7), log_uniform(1e-3, 1e3))
ANGLES = st.one_of(
    st.none(),  # uniformly random rotation
    st.sampled_from([0.0, math.pi]),
    log_uniform(1e-12, 1e-4),  # near 0
    log_uniform(1e-12, 1e-4).map(lambda d: math.pi - d),  # near 180°
    st.floats(0.0, math.pi),
)
CONDITIONS = st.one_of(st.sampled_from([1.0, 1e8]), log_uniform(1.0, 1e8))


@st.composite
def problems(draw, noise=0.0, rigid=False, n=st.integers(4, 12), extreme=True):
    """A random_problem with drawn size, offset (random direction), extent, scale, rotation and
    covariance condition; the seed fixes the points, covariances and noise."""
    seed = draw(st.integers(0, 2**32 - 1))
    n = draw(n)
    if isinstance(noise, st.SearchStrategy):
        noise = draw(noise)
    if extreme:
        offset, extent, scale = draw(OFFSETS), draw(EXTENTS), draw(SCALES)
        angle, condition = draw(ANGLES), draw(CONDITIONS)
    else:
        offset, extent, scale, angle, condition = 0.0, 1.0, None, None, 10.0
    rng = np.random.default_rng(seed)
    direction = rng.standard_normal(3)
    direction /= np.linalg.norm(direction)
    return random_problem(rng, n=n, noise=noise, condition=condition, angle=angle,
                          scale=1.0 if rigid else scale, offset=offset * direction, extent=extent)


@st.composite
def similarities(draw, rigid=False):
    """A transformation T: any rotation (including near 0 and 180°), s_T in [1e-3, 1e3],
    translations up to ECEF size."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    angle = draw(st.one_of(st.floats(0.0, math.pi), st.sampled_from([0.0, math.pi]),
                           log_uniform(1e-12, 1e-4).map(lambda d: math.pi - d)))
    axis = rng.standard_normal(3)
    R = Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix()
    t = draw(st.one_of(st.just(0.0), log_uniform(1e-3, 1e7))) * rng.standard_normal(3)
    return Similarity(R, t, 1.0 if rigid else draw(SCALES))


# --- helpers -------------------------------------------------------------------------------


def fit(src, dst, Vs, Vd, **kw):
    """fit_similarity with the near-collinearity warnings of small random draws silenced."""
    with warnings.catch_warnings():
        # nearly collinear draws (small N) are allowed here: their larger rounding floor is
        # accounted for by rounding_floor; the warnings themselves are tested elsewhere
        warnings.simplefilter("ignore", sim3fit.GeometryWarning)
        return fit_similarity(src, dst, Vs, Vd, **kw)


def second_spread(x):
    return np.linalg.svd(x - x.mean(axis=0), compute_uv=False)[1] / np.sqrt(len(x))


def rounding_floor(*point_sets):
    """Relative rounding error of the centred coordinates: eps·max|x| / second principal spread."""
    return max(EPS * np.abs(x).max() / second_spread(x) for x in point_sets)


def rounding_norm(*problems):
    """Bound on ‖δ‖_{V⁻¹} for a perturbation of every coordinate by ROUND_K·eps·|x|∞ (per
    point), summed over the given (src, dst, src_cov, dst_cov) problems."""
    total = 0.0
    for src, dst, Vs, Vd in problems:
        for x, V in ((src, Vs), (dst, Vd)):
            tr_inv = np.trace(np.linalg.inv(np.broadcast_to(V, (len(x), 3, 3))), axis1=1, axis2=2)
            total += (((ROUND_K * EPS * np.abs(x).max(axis=1)) ** 2) * 3 * tr_inv).sum()
    return math.sqrt(total)


def comparison_tolerance(f, *problems, method="ml"):
    """Allowed difference of two fits of equivalent problems, in a-posteriori standard errors."""
    conv = 2.0 * math.sqrt(GTOL_LIMIT * f.dof / 2.0) if method == "ml" else 0.0
    return conv + rounding_norm(*problems) / f.noise_level


def assert_same_cost(fb, fa, *problems):
    """J of two fits of equivalent problems: each is within GTOL_LIMIT·J/2 of its minimum, and
    a data perturbation δ moves the minimum by at most ‖∇J‖_V·‖δ‖_{V⁻¹} ≤ sqrt(2J)·‖δ‖_{V⁻¹}."""
    J = max(fa.cost, fb.cost)
    tol = GTOL_LIMIT * J + math.sqrt(2.0 * J) * rounding_norm(*problems) + 1e-300
    assert abs(fb.cost - fa.cost) <= tol, (fb.cost, fa.cost, tol)


def differences(f, R, t, s):
    """(Δω, Δt, Δs) of f from (R, t, s); Δω the rotation vector of f.R·Rᵀ (left perturbation,
    the order of f's covariance)."""
    d = np.concatenate([Rotation.from_matrix(f.R @ np.asarray(R).T).as_rotvec(), f.t - t, [f.s - s]])
    return d[:6] if f.fix_scale else d


def assert_same_estimate(f, expected, tol, rot_floor=0.0, lever=0.0):
    """f agrees with the Similarity `expected` to tol of f's standard errors (plus, for methods
    whose rotation carries an absolute rounding floor rot_floor [rad], that floor and its effect
    rot_floor·lever on t)."""
    assert f.converged, f.message
    se = f.std_errors
    d = np.abs(differences(f, expected.R, expected.t, expected.s))
    allowed = tol * se
    allowed[:3] += rot_floor
    allowed[3:6] += rot_floor * lever
    bad = d > allowed
    assert not bad.any(), (f"differences {d} exceed {allowed} (tol {tol:.3g} standard errors "
                           f"{se}) in {np.flatnonzero(bad)}")


def args(p):
    return p.src, p.dst, p.src_cov, p.dst_cov


def transform_cov(T, V):
    """Covariances of T(x) for x with covariances V: s_T²·R_T·V·R_Tᵀ."""
    return T.s**2 * np.einsum("ij,njk,lk->nil", T.R, V, T.R)


# --- exact recovery --------------------------------------------------------------------------


def assert_recovers(f, p, floor_factor=1.0):
    """Noise-free data: the truth to 1e-9 (rotation angle [rad], relative s, t relative to the
    data's magnitude) plus the rounding floor of the inputs."""
    T = p.truth
    rr = rounding_floor(p.src, p.dst) * floor_factor
    tol_angle = 1e-9 + ROUND_K * rr
    tol_s = 1e-9 + ROUND_K * rr
    # t = c' - s·R·c: the rotation and scale errors act on the lever arm s·|c|.
    tol_t = 1e-9 * np.abs(p.dst).max() + T.s * np.linalg.norm(p.src.mean(axis=0)) * (tol_angle + tol_s)
    angle_err = rotation_angle(f.R @ T.R.T)
    assert angle_err <= tol_angle, (angle_err, tol_angle)
    assert abs(f.s / T.s - 1.0) <= tol_s, (f.s, T.s, tol_s)
    assert np.abs(f.t - T.t).max() <= tol_t, (f.t, T.t, tol_t)
    assert np.isfinite(f.cost) and f.cost >= 0.0
    assert np.all(np.isfinite(f.R)) and abs(np.linalg.det(f.R) - 1.0) < 1e-12
    # A proper similarity never looks like a mirror image.
    assert not any("mirror" in w for w in f.warnings), f.warnings


@SETTINGS
@given(problems(noise=0.0))
def test_exact_recovery_ml(p):
    f = fit(*args(p))
    assert_recovers(f, p)


@SETTINGS
@given(problems(noise=0.0), st.sampled_from(["isotropic", "ml-rotation"]))
def test_exact_recovery_closed_forms(p, method):
    assert_recovers(fit(*args(p), method=method), p)


@SETTINGS
@given(problems(noise=0.0, rigid=True))
def test_exact_recovery_rigid(p):
    assert_recovers(fit(*args(p), parameters="rigid"), p)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(st.data())
def test_exact_recovery_batch(data):
    rigid = data.draw(st.booleans(), label="rigid")
    n = data.draw(st.integers(4, 12), label="n")
    ps = data.draw(st.lists(problems(noise=0.0, rigid=rigid, n=st.just(n)), min_size=1, max_size=6))
    src, dst, Vs, Vd = (np.stack([getattr(p, k) for p in ps]) for k in ("src", "dst", "src_cov", "dst_cov"))
    r = fit_similarity_batch(src, dst, Vs, Vd, parameters="rigid" if rigid else "similarity")
    for i, p in enumerate(ps):
        assert_recovers(r[i], p)


# --- equivariance ----------------------------------------------------------------------------


def problem_tuple(src, dst, Vs, Vd):
    return (np.ascontiguousarray(src), np.ascontiguousarray(dst), Vs, Vd)


def src_jacobian(f, T):
    """∂(fit∘T⁻¹)/∂(ω, t, s) of f: R' = R·R_Tᵀ, s' = s/s_T, t' = t - s'·R'·t_T, so with
    v = R'·t_T: δω' = δω, δt' = δt + s'[v]×δω - v·δs/s_T, δs' = δs/s_T."""
    Rn = f.R @ T.R.T
    v = Rn @ T.t
    sn = f.s / T.s
    Jac = np.eye(7)
    Jac[3:6, 0:3] = sn * skew(v)
    Jac[3:6, 6] = -v / T.s
    Jac[6, 6] = 1.0 / T.s
    return Jac


def dst_jacobian(f, T):
    """∂(T∘fit)/∂(ω, t, s): R' = R_T·R, t' = s_T·R_T·t + t_T, s' = s_T·s, so δω' = R_T·δω,
    δt' = s_T·R_T·δt, δs' = s_T·δs."""
    Jac = np.zeros((7, 7))
    Jac[0:3, 0:3] = T.R
    Jac[3:6, 3:6] = T.s * T.R
    Jac[6, 6] = T.s
    return Jac



def relative_residual(f, src, dst):
    """RMS residual of a fit relative to the destination's second principal spread."""
    e = dst - f.transform.apply(src)
    return math.sqrt((e**2).sum(axis=1).mean()) / second_spread(dst)


def assert_covariance_maps(fa, fb, Jac, *point_sets, second_order=0.0):
    """fb's a-priori covariance == Jac·(fa's)·Jacᵀ, and each a-posteriori covariance is
    2J/dof times its a-priori one (J itself is compared by assert_same_cost).

    Elementwise bound: rel × the forward-error scale |Jac|·(σ_a σ_aᵀ)·|Jac|ᵀ + σ_b σ_bᵀ (|Σ_ij| ≤
    σ_iσ_j; a mapped covariance is only as accurate as the largest terms summed into it).
    rel: H = Σ AᵀWA is evaluated from the centred coordinates, which carry the relative rounding
    rounding_floor (ROUND_K of it), and at estimates a tiny fraction of a standard error apart
    (≤ 1e-3 σ, with σ ≤ 1e-2 relative for this noise: 1e-5 at the bound, 1e-6 typical).
    second_order: where the residuals of the two problems are not the same up to a constant
    linear map (the reversed fit: e' = -Rᵀe/s depends on the parameters), their Gauss–Newton
    Hessians agree only to first order in the residuals; pass their relative size."""
    n = fb.covariance.shape[0]
    Jac = Jac[:n, :n]
    for f in (fa, fb):
        assert np.allclose(f.covariance, 2.0 * f.cost / f.dof * f.covariance_apriori, rtol=1e-12, atol=0)
    mapped = Jac @ fa.covariance_apriori @ Jac.T
    sa = np.sqrt(np.diag(fa.covariance_apriori))
    sb = np.sqrt(np.diag(fb.covariance_apriori))
    rel = 1e-5 + ROUND_K * rounding_floor(*point_sets) + second_order
    bound = rel * (np.abs(Jac) @ np.outer(sa, sa) @ np.abs(Jac).T + np.outer(sb, sb))
    err = np.abs(fb.covariance_apriori - mapped)
    assert (err <= bound).all(), (np.max(err / bound), rel)


METHOD = st.sampled_from(["ml"] * 4 + ["isotropic", "ml-rotation"])
# Method 2's FNS does not converge on many noisy problems whose covariances have condition
# numbers ≥ 1e6 (test_fns_converges_on_strongly_anisotropic_noise, xfail: a library bug); the
# noisy comparisons of "ml-rotation" are therefore run up to condition 1e4, where it converges.
FNS_MAX_CONDITION = 1e4
# Transformed copies must still resolve the configuration in float64: the library rejects a
# spread below 1e-12 of the coordinates' magnitude as coincident; the comparisons need the
# centred coordinates to keep at least ~6 digits.
RESOLVABLE = 1e-6


def noisy_case(p, method, *point_sets):
    assume(rounding_floor(*point_sets) <= RESOLVABLE)
    if method == "ml-rotation":
        assume(np.linalg.cond(p.src_cov).max() <= FNS_MAX_CONDITION * 1.01
               and np.linalg.cond(p.dst_cov).max() <= FNS_MAX_CONDITION * 1.01)


def rot_floor(method):
    """Absolute rotation floor [rad]: FNS (Method 2) stops at |Δq| < 1e-12 or at its eigenvector's
    rounding level, which with weights of condition 1e8 reaches ~1e-10 rad in the exact-recovery
    tests; 1e-9 rad (the exact-recovery bound) covers both fits."""
    return 2e-9 if method == "ml-rotation" else 0.0


@SETTINGS
@given(problems(noise=NOISE), similarities(), METHOD)
def test_transforming_src_composes_with_the_inverse(p, T, method):
    src2 = T.apply(p.src)
    Vs2 = transform_cov(T, p.src_cov)
    noisy_case(p, method, p.src, p.dst, src2)
    fa = fit(*args(p), method=method, max_iter=MAX_ITER)
    fb = fit(src2, p.dst, Vs2, p.dst_cov, method=method, max_iter=MAX_ITER)
    expected = fa.transform @ T.inverse()
    tol = comparison_tolerance(fb, args(p), (src2, p.dst, Vs2, p.dst_cov), method=method)
    assert_same_estimate(fb, expected, tol, rot_floor(method), fb.s * np.linalg.norm(src2.mean(0)))
    assert_same_cost(fb, fa, args(p), (src2, p.dst, Vs2, p.dst_cov))
    assert_covariance_maps(fa, fb, src_jacobian(fa, T), p.src, p.dst, src2)


@SETTINGS
@given(problems(noise=NOISE), similarities(), METHOD)
def test_transforming_dst_composes_after(p, T, method):
    dst2 = T.apply(p.dst)
    Vd2 = transform_cov(T, p.dst_cov)
    noisy_case(p, method, p.src, p.dst, dst2)
    fa = fit(*args(p), method=method, max_iter=MAX_ITER)
    fb = fit(p.src, dst2, p.src_cov, Vd2, method=method, max_iter=MAX_ITER)
    expected = T @ fa.transform
    tol = comparison_tolerance(fb, args(p), (p.src, dst2, p.src_cov, Vd2), method=method)
    assert_same_estimate(fb, expected, tol, rot_floor(method), fb.s * np.linalg.norm(p.src.mean(0)))
    assert_same_cost(fb, fa, args(p), (p.src, dst2, p.src_cov, Vd2))
    assert_covariance_maps(fa, fb, dst_jacobian(fa, T), p.src, p.dst, dst2)


def inverse_jacobian(f):
    """∂(fit⁻¹)/∂(ω, t, s): R' = Rᵀ, s' = 1/s, t' = -Rᵀt/s. From exp([δω]×)R inverted,
    δω' = -Rᵀδω; δt' = -(1/s)[Rᵀt]×Rᵀδω - Rᵀδt/s + Rᵀt·δs/s²; δs' = -δs/s²."""
    Rt = f.R.T
    w = Rt @ f.t
    Jac = np.zeros((7, 7))
    Jac[0:3, 0:3] = -Rt
    Jac[3:6, 0:3] = -skew(w) @ Rt / f.s
    Jac[3:6, 3:6] = -Rt / f.s
    Jac[3:6, 6] = w / f.s**2
    Jac[6, 6] = -1.0 / f.s**2
    return Jac


# The covariance part of the inversion is a first-order statement (see below): it is checked
# tightly at a tiny noise level and loosely at NOISE.
NOISES = st.sampled_from([NOISE, 1e-6])
# The Gauss–Newton remainder is linear in the residuals with a constant that grows with the
# covariances' anisotropy (measured ≤ 8 at condition 1e8); 100 bounds it safely.
GN_REMAINDER = 100.0


@SETTINGS
@given(problems(noise=NOISES), METHOD)
def test_reversed_fit_is_the_inverse(p, method):
    # J is symmetric under the swap: e' = -Rᵀe/s and W' = s²RᵀWR give e'ᵀW'e' = eᵀWe; Method 1's
    # centroids, RMS scale and SVD rotation invert exactly too.
    noisy_case(p, method, p.src, p.dst)
    fa = fit(*args(p), method=method, max_iter=MAX_ITER)
    fb = fit(p.dst, p.src, p.dst_cov, p.src_cov, method=method, max_iter=MAX_ITER)
    tol = comparison_tolerance(fb, args(p), method=method) * 2  # both problems carry the rounding
    assert_same_estimate(fb, fa.transform.inverse(), tol, rot_floor(method), fb.s * np.linalg.norm(p.dst.mean(0)))
    assert_same_cost(fb, fa, args(p), args(p))
    # The covariances are H⁻¹ of the Gauss–Newton Hessian (30), which drops the terms linear in
    # the residuals (∂W/∂p·e, ∂²e·We). Those differ between the two directions (e' = -Rᵀe/s
    # depends on the parameters), so the mapped covariances agree only to first order in the
    # residuals. (Verified on a failing draw: covariances from exact, finite-difference Hessians
    # map 10× more closely than the Gauss–Newton ones, which differ from them by the same 2e-3.)
    rho = max(relative_residual(fa, p.src, p.dst), relative_residual(fb, p.dst, p.src))
    assert_covariance_maps(fa, fb, inverse_jacobian(fa), p.src, p.dst, second_order=GN_REMAINDER * rho)


@SETTINGS
@given(problems(noise=NOISE), st.randoms(use_true_random=False), METHOD)
def test_point_order_does_not_matter(p, rnd, method):
    noisy_case(p, method, p.src, p.dst)
    perm = list(range(len(p.src)))
    rnd.shuffle(perm)
    fa = fit(*args(p), method=method, max_iter=MAX_ITER)
    fb = fit(p.src[perm], p.dst[perm], p.src_cov[perm], p.dst_cov[perm], method=method, max_iter=MAX_ITER)
    # Same data, summed in another order: rounding of the sums only (the rounding_norm bound
    # covers it) and the convergence tolerance.
    tol = comparison_tolerance(fb, args(p), method=method)
    assert_same_estimate(fb, fa.transform, tol, rot_floor(method), fb.s * np.linalg.norm(p.src.mean(0)))
    assert_same_cost(fb, fa, args(p))
    assert_covariance_maps(fa, fb, np.eye(7), p.src, p.dst)


@SETTINGS
@given(problems(noise=NOISE), log_uniform(1e-6, 1e6), METHOD)
def test_covariance_scale_changes_only_J_and_the_apriori_covariance(p, c, method):
    noisy_case(p, method, p.src, p.dst)
    fa = fit(*args(p), method=method, max_iter=MAX_ITER)
    fb = fit(p.src, p.dst, c * p.src_cov, c * p.dst_cov, method=method, max_iter=MAX_ITER)
    # c·V is rounded per element: W changes by a relative η ≤ ROUND_K·eps·cond(V) (and by
    # nothing else), J by η·J at most, so the minimum moves by ≤ sqrt(2η·dof) standard errors.
    cond = max(np.linalg.cond(p.src_cov).max(), np.linalg.cond(p.dst_cov).max())
    eta = ROUND_K * EPS * cond
    if method == "isotropic":
        # Method 1 never looks at the covariances: the same numbers exactly.
        assert np.array_equal(fb.R, fa.R) and np.array_equal(fb.t, fa.t) and fb.s == fa.s
    else:
        tol = comparison_tolerance(fb, method=method) + math.sqrt(2.0 * eta * fb.dof)
        assert_same_estimate(fb, fa.transform, tol, rot_floor(method), fb.s * np.linalg.norm(p.src.mean(0)))
    assert abs(fb.cost * c - fa.cost) <= (GTOL_LIMIT + 2 * eta) * fa.cost
    rel = 1e-5 + eta
    scale = np.outer(fa.std_errors, fa.std_errors)
    assert (np.abs(fb.covariance - fa.covariance) <= rel * scale).all()
    assert (np.abs(fb.covariance_apriori - c * fa.covariance_apriori) <= rel * c * np.abs(
        np.outer(np.sqrt(np.diag(fa.covariance_apriori)), np.sqrt(np.diag(fa.covariance_apriori))))).all()
    assert fb.noise_level == pytest.approx(fa.noise_level / math.sqrt(c), rel=rel)


# --- rigid fits ------------------------------------------------------------------------------


@SETTINGS
@given(problems(noise=NOISES, rigid=True), similarities(rigid=True), st.sampled_from(["ml", "ml", "isotropic"]))
def test_rigid_fit_equivariance_and_inverse(p, T, method):
    src2, Vs2 = T.apply(p.src), transform_cov(T, p.src_cov)
    dst2, Vd2 = T.apply(p.dst), transform_cov(T, p.dst_cov)
    noisy_case(p, method, p.src, p.dst, src2, dst2)
    kw = dict(method=method, parameters="rigid", max_iter=MAX_ITER)
    fa = fit(*args(p), **kw)
    assert fa.s == 1.0 and fa.covariance.shape == (6, 6) and fa.dof == 3 * len(p.src) - 6
    for (a, b, Va, Vb), expected, Jac in (
            ((src2, p.dst, Vs2, p.dst_cov), fa.transform @ T.inverse(), src_jacobian(fa, T)),
            ((p.src, dst2, p.src_cov, Vd2), T @ fa.transform, dst_jacobian(fa, T)),
            ((p.dst, p.src, p.dst_cov, p.src_cov), fa.transform.inverse(), inverse_jacobian(fa))):
        inverse = a is p.dst
        fb = fit(a, b, Va, Vb, **kw)
        tol = comparison_tolerance(fb, args(p), (a, b, Va, Vb), method=method)
        assert_same_estimate(fb, expected, tol, 0.0, np.linalg.norm(a.mean(0)))
        assert_same_cost(fb, fa, args(p), (a, b, Va, Vb))
        # see test_reversed_fit_is_the_inverse
        rho = GN_REMAINDER * relative_residual(fb, a, b) if inverse else 0.0
        assert_covariance_maps(fa, fb, Jac, p.src, p.dst, a, b, second_order=rho)


# --- batch -----------------------------------------------------------------------------------


@settings(SETTINGS, max_examples=100)
@given(st.data())
def test_batch_equals_single_fits(data):
    rigid = data.draw(st.booleans(), label="rigid")
    n = data.draw(st.integers(4, 12), label="n")
    ps = data.draw(st.lists(problems(noise=NOISE, rigid=rigid, n=st.just(n)), min_size=1, max_size=6))
    src, dst, Vs, Vd = (np.stack([getattr(p, k) for p in ps]) for k in ("src", "dst", "src_cov", "dst_cov"))
    r = fit_similarity_batch(src, dst, Vs, Vd, parameters="rigid" if rigid else "similarity", max_iter=MAX_ITER)
    order = data.draw(st.permutations(range(len(ps))), label="order")
    r2 = fit_similarity_batch(src[order], dst[order], Vs[order], Vd[order], parameters="rigid" if rigid else "similarity", max_iter=MAX_ITER)
    for i, p in enumerate(ps):
        f = fit(*args(p), parameters="rigid" if rigid else "similarity", max_iter=MAX_ITER)
        # Same data and the same LM: only the convergence tolerance separates them.
        tol = comparison_tolerance(f, method="ml")
        assert r.converged[i] and r.status[i] == 0, r.message[i]
        assert_same_estimate(r[i], f.transform, tol)
        assert_same_cost(r[i], f)
        assert_covariance_maps(f, r[i], np.eye(7), p.src, p.dst)
        # the order of the problems in a batch is irrelevant: bit for bit
        j = order.index(i)
        assert np.array_equal(r2.R[j], r.R[i]) and np.array_equal(r2.t[j], r.t[i]) and r2.s[j] == r.s[i]


# --- convergence -----------------------------------------------------------------------------


@SETTINGS
@given(st.booleans().flatmap(lambda rigid: st.tuples(problems(noise=NOISE, rigid=rigid), st.just(rigid))))
def test_ml_converges_given_enough_iterations(case):
    # Every well-posed noisy draw converges (MAX_ITER; a very few need more than the default
    # 100), and the result has finite fields and a valid covariance.
    p, rigid = case
    assume(rounding_floor(p.src, p.dst) <= RESOLVABLE)
    f = fit(*args(p), parameters="rigid" if rigid else "similarity", max_iter=MAX_ITER)
    assert f.converged, f.message
    for v in (f.R, f.t, f.s, f.cost, f.covariance, f.covariance_apriori, f.gradient):
        assert np.all(np.isfinite(v))
    # (positive definiteness cannot be tested on the user-frame matrix itself: with ECEF offsets
    # t and ω are correlated to 1 - 1e-12 and its eigenvalues drown in rounding)
    sd = np.sqrt(np.diag(f.covariance_apriori))
    assert (sd > 0).all() and (np.abs(f.covariance_apriori) <= np.outer(sd, sd) * (1 + 1e-9)).all()
    # At the returned point the Newton decrement gᵀH⁻¹g is within the stopping rule; with the
    # Gauss–Newton H⁻¹ (covariance_apriori) instead of the exact one that is true to first order
    # in the residuals, and the user-frame product is rounded to eps·|g|ᵀ|Σ||g|.
    g = f.gradient
    rho = relative_residual(f, p.src, p.dst)
    slack = ROUND_K * EPS * (np.abs(g) @ np.abs(f.covariance_apriori) @ np.abs(g))
    assert g @ f.covariance_apriori @ g <= GTOL_LIMIT * f.cost * (1 + GN_REMAINDER * rho) + slack


@SETTINGS
@given(problems(noise=NOISE), st.floats(1.0, 1e4))
def test_misspecified_rigid_fits_converge(p, max_condition):
    # A rigid fit of data with s ≠ 1: large residuals, the case the LM's exact-Hessian phase is
    # for. Up to covariance condition 1e4 every draw converges. (At condition 1e8, with N = 4 and
    # ECEF offsets, some stall after ~1000 iterations: reported as doubtful, not asserted.)
    assume(rounding_floor(p.src, p.dst) <= RESOLVABLE)
    assume(max(np.linalg.cond(p.src_cov).max(), np.linalg.cond(p.dst_cov).max()) <= max_condition)
    f = fit(*args(p), parameters="rigid", max_iter=MAX_ITER)
    assert f.converged, f.message
    for v in (f.R, f.t, f.cost, f.covariance):
        assert np.all(np.isfinite(v))


# Strongly anisotropic small problems that used to end "stalled" (at the minimum): the
# finite-difference exact Hessian (then h = 1e-5 in the normalised frame) was inaccurate where W
# varies on angular scales ~sqrt(1/condition), and the final decrement test met an indefinite
# Hessian. Found by test_ml_converges_given_enough_iterations; fixed in the library (h = 1e-7,
# Gauss–Newton decrement where the exact Hessian is indefinite).
ANISOTROPIC_SMALL = [(28, True), (1883, True), (2997, True), (2907, False)]


@pytest.mark.parametrize("seed,rigid", ANISOTROPIC_SMALL)
def test_anisotropic_small_problems_are_at_the_minimum(seed, rigid):
    # Restarting the LM from the estimate moves it by less than 1e-3 standard errors, and
    # J(estimate) - J(min) = d²·ε̂²/2 for a Mahalanobis distance d: d ≤ 1e-3 means a drop of at
    # most 5e-7·ε̂².
    p = random_problem(seed, n=4 + seed % 9, noise=NOISE, condition=1e8, scale=1.0 if rigid else None)
    f = fit(*args(p), parameters="rigid" if rigid else "similarity", max_iter=MAX_ITER)
    g = fit(*args(p), parameters="rigid" if rigid else "similarity", max_iter=MAX_ITER, init=f.transform)
    assert f.cost - g.cost <= 0.5 * 1e-6 * f.noise_level**2
    assert (np.abs(differences(g, f.R, f.t, f.s)) <= 1e-3 * f.std_errors).all()


@pytest.mark.parametrize("seed,rigid", ANISOTROPIC_SMALL)
def test_ml_reports_convergence_on_strongly_anisotropic_small_problems(seed, rigid):
    p = random_problem(seed, n=4 + seed % 9, noise=NOISE, condition=1e8, scale=1.0 if rigid else None)
    f = fit(*args(p), parameters="rigid" if rigid else "similarity", max_iter=MAX_ITER)
    assert f.converged, f.message


def test_exact_data_at_ecef_offsets_converge():
    # Used to end "stalled": the polish step accepted J only within _JROUND·J + floor, but J's
    # evaluation noise for tiny residuals at ECEF offsets is ~eps·sqrt(J·jscale) ≫ _JROUND·J
    # (fixed: the tolerance includes that cross term).
    stalled = []
    for seed in range(8):
        for scale in (1e-3, 1.0, 1e3):
            for angle in (None, 1e-7, math.pi - 1e-7):
                p = random_problem(seed, n=4 + seed % 9, noise=0.0, condition=1.0, angle=angle,
                                   scale=scale, offset=1e7, extent=1.0)
                f = fit(*args(p))
                assert_recovers(f, p)  # the estimate is right ...
                if not f.converged:  # ... but flagged
                    stalled.append((seed, scale, angle, f.message))
    assert not stalled, stalled


@pytest.mark.xfail(strict=True, reason="Method 2 (FNS) does not converge on ~1/3 of noisy problems whose "
                   "covariances have condition 1e8 (|Δq| oscillates at 1.4 for 100 iterations) and returns "
                   "an iterate with a higher J than the LM's rotation-only optimum: a limitation of the "
                   "FNS iteration (docs/method2.md), documented in fit_rotation; use the LM there")
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_fns_converges_on_strongly_anisotropic_noise(seed):
    p = random_problem(seed, n=4 + seed % 9, noise=NOISE, condition=1e8)
    f = fit(*args(p), method="ml-rotation")
    # Method 2's rotation sub-problem (centred data, dst divided by Method 1's scale), by both solvers
    u = p.src - p.src.mean(0)
    up = (p.dst - p.dst.mean(0)) / f.s
    lm = sim3fit.fit_rotation(u, up, p.src_cov, p.dst_cov / f.s**2, solver="lm")
    fns = sim3fit.fit_rotation(u, up, p.src_cov, p.dst_cov / f.s**2, solver="fns")
    assert lm.converged
    assert fns.cost <= lm.cost * (1 + 1e-9), (fns.cost, lm.cost, fns.message)
    assert f.converged, f.message


def test_batch_reports_mirrored_problems():
    # fit_similarity_batch used to drop the geometry warnings (batch[i].warnings == ()).
    p = random_problem(0, n=10, noise=0.0)
    mirrored = p.dst * np.array([1.0, 1.0, -1.0])
    with pytest.warns(sim3fit.GeometryWarning, match="mirror"):
        single = fit_similarity(p.src, mirrored, p.src_cov, p.dst_cov)
    assert any("mirror" in w for w in single.warnings)
    r = fit_similarity_batch(p.src[None], mirrored[None], p.src_cov[None], p.dst_cov[None])
    assert any("mirror" in w for w in r[0].warnings)


def test_similarity_survives_pickle_and_copy():
    # Used to fail: __setattr__ raised 'Similarity is immutable' when pickle/copy restored the slots.
    import copy
    import pickle

    T = Similarity.from_rotvec([0.1, -0.2, 0.3], [1.0, 2.0, 3.0], 2.0)
    for clone in (lambda x: pickle.loads(pickle.dumps(x)), copy.copy, copy.deepcopy):
        assert clone(T) == T


# --- geometry contract -----------------------------------------------------------------------


@SETTINGS
@given(problems(noise=0.0, extreme=False), st.sampled_from(["ml", "isotropic", "ml-rotation"]))
def test_mirrored_data_warn_and_still_give_a_rotation(p, method):
    # dst = reflection of a proper similarity's image: no rotation fits, a reflection fits exactly
    assume(np.linalg.svd(p.src - p.src.mean(0), compute_uv=False)[2] > 1e-2 * second_spread(p.src))
    mirrored = p.dst * np.array([1.0, 1.0, -1.0])
    with pytest.warns(sim3fit.GeometryWarning, match="mirror image"):
        f = fit_similarity(p.src, mirrored, p.src_cov, p.dst_cov, method=method, max_iter=MAX_ITER)
    assert any("mirror image" in w for w in f.warnings)
    assert abs(np.linalg.det(f.R) - 1.0) < 1e-12


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.integers(4, 12), log_uniform(1e-8, 1e-4), OFFSETS, EXTENTS)
def test_nearly_collinear_points_warn_collinear_ones_raise(seed, n, ratio, offset, extent):
    # The spread across the line (ratio·extent) must survive the rounding of coordinates of size
    # |offset|: that needs ratio² ≳ eps·|offset|/extent. Rather than filter most draws (hypothesis
    # refused the test for filtering too much), the offset is capped where that would fail.
    offset = min(offset, 1e-4 * ratio**2 * extent / EPS)
    rng = np.random.default_rng(seed)
    direction = rng.standard_normal(3)
    direction /= np.linalg.norm(direction)
    along = rng.standard_normal(n)
    across = rng.standard_normal((n, 3))
    across -= np.outer(across @ direction, direction)
    across /= np.sqrt((across**2).sum(axis=1).mean())
    line = offset * direction + extent * np.outer(along, direction)
    src = line + ratio * extent * np.std(along) * across
    T = Similarity.from_rotvec(rng.standard_normal(3), rng.standard_normal(3))
    assume(rounding_floor(src) < 1e-2 * ratio)  # the tiny spread must survive the rounding
    # identity covariances: whitening changes nothing, the ratio is the geometric one (≈ ratio)
    with pytest.warns(sim3fit.GeometryWarning, match="nearly collinear"):
        f = fit_similarity(src, T.apply(src))
    assert any("nearly collinear" in w for w in f.warnings)
    assert np.all(np.isfinite(f.std_errors))
    # exactly on the line (to rounding) it is an error, not a fit
    with pytest.raises(sim3fit.GeometryError, match="lie on a line"):
        fit_similarity(line, T.apply(src))
    with pytest.raises(sim3fit.GeometryError, match="coincide"):
        fit_similarity(np.repeat(src[:1], n, axis=0), T.apply(src))
