"""fit_similarity with a full (3N, 3N) covariance correlating all points (sim3fit._correlated).

The model: J = ½ eᵀ (s²(I⊗R)V(I⊗R)ᵀ + V')⁻¹ e, e = x' − (I⊗sR)x − 1⊗t, point-major stacking. Shown:
  * a block-diagonal (3N, 3N) input gives the per-point (core) result to rounding;
  * the minimum is the one an independent optimiser (scipy) finds on the eliminated cost written
    here with np.kron, and on the unreduced cost over the true points too (J equal to 1e-9);
  * the gradient against central differences, Gauss–Newton against the Hessian at zero residual,
    the core's evaluation against its numpy twin, and the reused factor of Σ (the split
    iteration of dense.hpp) against BFGS;
  * seeded Monte Carlo with correlated noise: 95% regions cover 95%, 2J is χ²_dof (p uniform),
    the covariance matches the spread; ignoring the correlations is both less accurate and
    miscalibrated;
  * the bad-input messages of the (3N, 3N) form.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import optimize, stats
from scipy.spatial.transform import Rotation

import sim3fit
from sim3fit._correlated import correlated_cost
from sim3fit.problems import random_covariances

TRUTH = sim3fit.Similarity.from_rotvec([0.3, -0.2, 0.5], [1.0, 2.0, 3.0], 1.3)


def block_diagonal(blocks):
    n = blocks.shape[0]
    D = np.zeros((3 * n, 3 * n))
    for i in range(n):
        D[3 * i:3 * i + 3, 3 * i:3 * i + 3] = blocks[i]
    return D


def correlated_covariance(rng, n, scale, strength=1.0, rank=4, condition=30.0):
    """Per-point anisotropic blocks plus a low-rank part correlating all points (common-mode
    errors, as in a network solution): scale² · (blockdiag + strength · G Gᵀ / rank)."""
    G = rng.standard_normal((3 * n, rank))
    V = block_diagonal(random_covariances(rng, n, 1.0, condition)) + strength * (G @ G.T) / rank
    return scale ** 2 * 0.5 * (V + V.T)


def correlated_problem(rng, n=8, noise=0.02, offset=0.0, exact_src=False, strength=1.0):
    src_true = offset + rng.standard_normal((n, 3))
    Vs = np.zeros((3 * n, 3 * n)) if exact_src else correlated_covariance(rng, n, noise, strength)
    Vd = correlated_covariance(rng, n, noise * TRUTH.s, strength)
    src = src_true + (0.0 if exact_src else (np.linalg.cholesky(Vs) @ rng.standard_normal(3 * n)).reshape(n, 3))
    dst = TRUTH.apply(src_true) + (np.linalg.cholesky(Vd) @ rng.standard_normal(3 * n)).reshape(n, 3)
    return src, dst, Vs, Vd


# --- an independent implementation of the cost, for scipy ------------------------------------------

def kron_cost(src, dst, Vs, Vd, R, t, s):
    """½ eᵀ Σ⁻¹ e written directly: A = I⊗sR, Σ = A Vs Aᵀ + Vd (dense, np.linalg.solve)."""
    n = src.shape[0]
    A = np.kron(np.eye(n), s * R)
    e = dst.reshape(-1) - A @ src.reshape(-1) - np.tile(t, n)
    return 0.5 * e @ np.linalg.solve(A @ Vs @ A.T + Vd, e)


def unreduced_cost(z, src, dst, Vs_inv, Vd_inv):
    """Eq. (1) with dense weights over (rotvec, t, s, true points): no elimination at all."""
    n = src.shape[0]
    R = Rotation.from_rotvec(z[0:3]).as_matrix()
    xb = z[7:].reshape(n, 3)
    d1 = (src - xb).reshape(-1)
    d2 = (dst - z[6] * xb @ R.T - z[3:6]).reshape(-1)
    return 0.5 * d1 @ Vs_inv @ d1 + 0.5 * d2 @ Vd_inv @ d2


def params(T):
    return np.concatenate([T.rotvec, T.t, [T.s]])


def relative_parameter_errors(f, g):
    """|Δ(ω, t, s)| between two fits in units of f's standard errors."""
    omega = Rotation.from_matrix(f.R @ g.R.T).as_rotvec()
    d = np.concatenate([omega, f.t - g.t, [f.s - g.s]])[:len(f.std_errors)]
    return np.abs(d) / f.std_errors


# --- block diagonal is the per-point fit -----------------------------------------------------------

@pytest.mark.parametrize("seed,offset,fix_scale", [(0, 0.0, False), (1, 0.0, True), (2, 4e6, False), (3, 6.4e6, True)])
def test_block_diagonal_input_gives_the_per_point_fit(seed, offset, fix_scale):
    """Both minimise the same J, each to the precision float64 allows (both LMs polish the
    gradient until the Newton decrement stops shrinking), by different arithmetic (the core
    sums 3×3 blocks, this module factors Σ by LAPACK). So they agree to rounding:
      * the parameters to 1e-8 of their standard errors (measured ≤ 5e-11 on these seeds);
      * J to 2e-11 relative: J itself is only known to ~eps·(spread/residual)² relative, each
        residual being a difference of centred coordinates rounded at eps·100 m against 1 cm
        (measured 2e-13 at the origin, 1.6e-12 at 6.4e6 m, at the same parameters too);
      * the covariances to 1e-9 of the standard errors' products (Gauss–Newton matrices at
        estimates 1e-10 σ apart, each rounded like J)."""
    rng = np.random.default_rng(seed)
    n = 10
    src = offset + 100.0 * rng.standard_normal((n, 3))
    Vs = random_covariances(rng, n, 0.01, 100.0)
    Vd = random_covariances(rng, n, 0.01, 100.0)
    T = sim3fit.Similarity.from_rotvec(rng.normal(size=3) * 1e-5, rng.normal(size=3), 1.0 if fix_scale else 1 + 3e-6)
    dst = T.apply(src) + 0.01 * rng.standard_normal((n, 3))
    per_point = sim3fit.fit_similarity(src, dst, Vs, Vd, parameters="rigid" if fix_scale else "similarity")
    for a, b in ((block_diagonal(Vs), block_diagonal(Vd)), (Vs, block_diagonal(Vd)), (block_diagonal(Vs), Vd)):
        dense = sim3fit.fit_similarity(src, dst, a, b, parameters="rigid" if fix_scale else "similarity")
        assert dense.converged and per_point.converged, dense.message
        assert dense.message == per_point.message == "converged"
        assert dense.cost == pytest.approx(per_point.cost, rel=2e-11)
        assert relative_parameter_errors(per_point, dense).max() < 1e-8
        scale = np.sqrt(np.outer(np.diag(per_point.covariance), np.diag(per_point.covariance)))
        assert np.abs(dense.covariance - per_point.covariance).max() / scale.max() < 1e-9
        assert np.abs((dense.covariance_apriori - per_point.covariance_apriori) / scale).max() < 1e-9
        assert dense.dof == per_point.dof and dense.fix_scale == fix_scale
        np.testing.assert_allclose(dense.R @ dense.R.T, np.eye(3), atol=1e-12)


def test_block_diagonal_cost_is_eq_9_with_its_half():
    """At any similarity, the dense J of block-diagonal matrices is eq. (9), ½Σ eᵀW e, as the
    tests' per-point numpy twin computes it (and as kron_cost, the dense formula, does)."""
    import twins

    rng = np.random.default_rng(9)
    n = 7
    src, dst = rng.standard_normal((n, 3)), rng.standard_normal((n, 3))
    Vs, Vd = random_covariances(rng, n, 0.3, 50.0), random_covariances(rng, n, 0.2, 50.0)
    T = sim3fit.Similarity.from_rotvec([0.4, 0.1, -0.7], [0.3, -0.2, 0.1], 0.8)
    J9 = twins.cost(src, dst, Vs, Vd, T.R, T.t, T.s)
    assert correlated_cost(src, dst, block_diagonal(Vs), block_diagonal(Vd), T) == pytest.approx(J9, rel=1e-13)
    assert kron_cost(src, dst, block_diagonal(Vs), block_diagonal(Vd), T.R, T.t, T.s) == pytest.approx(J9, rel=1e-13)


# --- the minimum, against scipy --------------------------------------------------------------------

@pytest.mark.parametrize("seed,exact_src", [(10, False), (11, True), (12, False)])
def test_correlated_ml_is_the_minimum_an_independent_optimiser_finds(seed, exact_src):
    rng = np.random.default_rng(seed)
    src, dst, Vs, Vd = correlated_problem(rng, n=8, exact_src=exact_src)
    fit = sim3fit.fit_similarity(src, dst, Vs, Vd)
    assert fit.converged, fit.message
    assert fit.cost == pytest.approx(kron_cost(src, dst, Vs, Vd, fit.R, fit.t, fit.s), rel=1e-12)
    # BFGS on the eliminated cost from a start several standard errors away
    start = params(fit.transform) + 5 * fit.std_errors * rng.choice([-1, 1], 7)

    def eliminated(p):
        return kron_cost(src, dst, Vs, Vd, Rotation.from_rotvec(p[:3]).as_matrix(), p[3:6], p[6])

    res = optimize.minimize(eliminated, start, method="BFGS", options=dict(gtol=1e-11, maxiter=2000))
    assert res.fun == pytest.approx(fit.cost, rel=1e-9)
    assert fit.cost <= res.fun * (1 + 1e-12)
    # the per-point fit ignoring the correlations is a different point, at a higher J
    naive = sim3fit.fit_similarity(src, dst, 0.0 if exact_src else blocks(Vs), blocks(Vd))
    assert kron_cost(src, dst, Vs, Vd, naive.R, naive.t, naive.s) > fit.cost * (1 + 1e-6)


def test_large_residuals_converge_to_the_minimum():
    """Residuals 30× the covariances (a deformed network): Gauss–Newton converges slowly there,
    and the exact Hessian takes over after 12 iterations, as in the core."""
    rng = np.random.default_rng(13)
    src, dst, Vs, Vd = correlated_problem(rng, n=8)
    dst = dst + 0.6 * rng.standard_normal(dst.shape)
    fit = sim3fit.fit_similarity(src, dst, Vs, Vd)
    assert fit.converged and fit.iterations > 12, (fit.message, fit.iterations)

    def eliminated(p):
        return kron_cost(src, dst, Vs, Vd, Rotation.from_rotvec(p[:3]).as_matrix(), p[3:6], p[6])

    res = optimize.minimize(eliminated, params(fit.transform) + 0.05, method="BFGS", options=dict(gtol=1e-9))
    assert res.fun == pytest.approx(fit.cost, rel=1e-9) and fit.cost <= res.fun * (1 + 1e-12)


def blocks(V):
    n = V.shape[0] // 3
    return np.stack([V[3 * i:3 * i + 3, 3 * i:3 * i + 3] for i in range(n)])


def test_correlated_ml_is_the_minimum_of_the_unreduced_cost():
    """Eq. (1) with dense weights, minimised over (R, t, s) and all the true points (7 + 3N
    unknowns): its minimum is the eliminated J at the fit."""
    rng = np.random.default_rng(20)
    n = 6
    src, dst, Vs, Vd = correlated_problem(rng, n=n)
    fit = sim3fit.fit_similarity(src, dst, Vs, Vd)
    Vs_inv, Vd_inv = np.linalg.inv(Vs), np.linalg.inv(Vd)
    start = np.concatenate([params(fit.transform) + 3 * fit.std_errors, src.reshape(-1)])
    res = optimize.minimize(unreduced_cost, start, args=(src, dst, Vs_inv, Vd_inv), method="BFGS",
                            options=dict(gtol=1e-10, maxiter=20000))
    assert res.fun == pytest.approx(fit.cost, rel=1e-9)
    assert fit.cost <= res.fun * (1 + 1e-12)
    # each parameter against its own standard error (the largest, t's, would hide ω)
    assert np.all(np.abs(res.x[:7] - params(fit.transform)) <= 1e-4 * fit.std_errors), \
        np.abs(res.x[:7] - params(fit.transform)) / fit.std_errors


# --- derivatives -------------------------------------------------------------------------------------

def perturbed(T, x):
    """The similarity moved by x = (δω, δt, δs) with the left perturbation R ← exp([δω]×)R."""
    return sim3fit.Similarity(Rotation.from_rotvec(x[:3]).as_matrix() @ T.R, T.t + x[3:6], T.s + x[6])


@pytest.mark.parametrize("offset", [0.0, 5e3])
def test_gradient_against_central_differences(offset):
    rng = np.random.default_rng(30)
    src, dst, Vs, Vd = correlated_problem(rng, n=7, noise=0.05, offset=offset)
    T = sim3fit.Similarity.from_rotvec(TRUTH.rotvec + [0.02, -0.01, 0.03], TRUTH.t + 0.1, TRUTH.s * 1.02)
    J, g, _ = correlated_cost(src, dst, Vs, Vd, T, derivatives=True)
    assert J == pytest.approx(kron_cost(src, dst, Vs, Vd, T.R, T.t, T.s), rel=1e-12)
    fd = np.empty(7)
    for i in range(7):
        h = np.zeros(7)
        h[i] = 1e-6 if i != 6 else 1e-7
        fd[i] = (correlated_cost(src, dst, Vs, Vd, perturbed(T, h)) -
                 correlated_cost(src, dst, Vs, Vd, perturbed(T, -h))) / (2 * h[i])
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-7 * np.abs(g).max())


def test_gauss_newton_is_the_exact_hessian_at_zero_residual():
    """With exact data the terms that Gauss–Newton drops vanish: H equals central differences of
    the exact gradient (the same check as the per-point core's, for the dense Σ)."""
    rng = np.random.default_rng(31)
    n = 6
    src = rng.standard_normal((n, 3))
    Vs = correlated_covariance(rng, n, 0.1)
    Vd = correlated_covariance(rng, n, 0.1)
    dst = TRUTH.apply(src)
    _, g, H = correlated_cost(src, dst, Vs, Vd, TRUTH, derivatives=True)
    assert np.abs(g).max() < 1e-9
    fd = np.empty((7, 7))
    for i in range(7):
        h = np.zeros(7)
        h[i] = 1e-6
        fd[:, i] = (correlated_cost(src, dst, Vs, Vd, perturbed(TRUTH, h), derivatives=True)[1] -
                    correlated_cost(src, dst, Vs, Vd, perturbed(TRUTH, -h), derivatives=True)[1]) / 2e-6
    np.testing.assert_allclose(H, fd, rtol=1e-6, atol=1e-6 * np.abs(H).max())


def numpy_derivatives(src, dst, Vs, Vd, T):
    """The slow twin of the core's dense evaluation (dense.hpp), in the user's frame with dense
    numpy: y = Σ⁻¹e, ν = (I⊗R)V(I⊗R)ᵀy, the gradient (19), (20) with erratum 1, H = AᵀΣ⁻¹A."""
    n = src.shape[0]
    IR = np.kron(np.eye(n), T.R)
    Sigma = T.s ** 2 * IR @ Vs @ IR.T + Vd
    q = src @ T.R.T
    e = (dst - T.s * q - T.t).reshape(-1)
    y = np.linalg.solve(Sigma, e)
    nu = (IR @ Vs @ IR.T @ y).reshape(n, 3)
    Y = y.reshape(n, 3)
    g = np.concatenate([T.s * np.cross(Y, q + T.s * nu).sum(axis=0), -Y.sum(axis=0),
                        [-(q * Y).sum() - T.s * (Y * nu).sum()]])
    A = np.zeros((n, 3, 7))
    for a in range(n):
        A[a, :, :3] = T.s * np.array([[0, -q[a, 2], q[a, 1]], [q[a, 2], 0, -q[a, 0]], [-q[a, 1], q[a, 0], 0]])
        A[a, :, 3:6] = -np.eye(3)
        A[a, :, 6] = -q[a]
    A = A.reshape(3 * n, 7)
    return 0.5 * e @ y, g, A.T @ np.linalg.solve(Sigma, A)


@pytest.mark.parametrize("sides", ["both dense", "src dense, dst exact", "dst dense, src exact",
                                   "src dense, dst blocks"])
def test_core_evaluation_against_its_numpy_twin(sides):
    rng = np.random.default_rng(32)
    n = 9
    src, dst, Vs, Vd = correlated_problem(rng, n=n, noise=0.05, offset=2e3)
    if sides == "src dense, dst exact":
        Vd = np.zeros_like(Vd)
    elif sides == "dst dense, src exact":
        Vs = np.zeros_like(Vs)
    elif sides == "src dense, dst blocks":
        Vd = block_diagonal(blocks(Vd))
    T = sim3fit.Similarity.from_rotvec(TRUTH.rotvec + [0.02, -0.01, 0.03], TRUTH.t + 0.1, TRUTH.s * 1.02)
    J, g, H = correlated_cost(src, dst, Vs, Vd, T, derivatives=True)
    J0, g0, H0 = numpy_derivatives(src, dst, Vs, Vd, T)
    assert J == pytest.approx(J0, rel=1e-11)
    np.testing.assert_allclose(g, g0, rtol=1e-9, atol=1e-11 * np.abs(g0).max())
    np.testing.assert_allclose(H, H0, rtol=1e-9, atol=1e-11 * np.abs(H0).max())


@pytest.mark.parametrize("seed,src_kind", [(33, "dense"), (34, "blocks"), (35, "dense, far start")])
def test_the_reused_factor_gives_the_minimum(seed, src_kind):
    """Σ is factored once or twice per fit and reused through the split iteration (dense.hpp):
    the fit that did so is the minimum BFGS finds on the twin cost, the iteration did run, and
    a start far away (where Σ changes much) makes it factor again instead of iterating slowly."""
    from sim3fit import _core
    from sim3fit._correlated import _sides
    from sim3fit._validate import BLAS_LAPACK

    rng = np.random.default_rng(seed)
    n = 12
    src, dst, Vs, Vd = correlated_problem(rng, n=n, noise=0.05)
    if src_kind == "blocks":
        Vs = block_diagonal(blocks(Vs))
    fit = sim3fit.fit_similarity(src, dst, Vs, Vd)
    assert fit.converged, fit.message
    start = fit.transform if src_kind != "dense, far start" else \
        sim3fit.Similarity.from_rotvec(fit.transform.rotvec + [0.4, -0.3, 0.2], fit.t + 1.0, fit.s * 1.3)
    if src_kind != "dense, far start":  # from the per-point start, as fit_similarity does
        per_point = sim3fit.fit_similarity(src, dst, blocks(Vs), blocks(Vd))
        start = per_point.transform
    s_src, s_dst, side_s, side_d = _sides(src, dst, Vs, Vd)
    run = _core.fit_dense(s_src, s_dst, side_s.core, side_d.core, side_s.factor, side_d.factor, start.R, start.t, start.s, 7, 100, 0.0,
                          *BLAS_LAPACK)
    assert run.sweeps > 0
    assert run.factorizations >= (2 if src_kind == "dense, far start" else 1)
    assert run.cost == pytest.approx(fit.cost, rel=1e-12)

    def eliminated(p):
        return kron_cost(src, dst, Vs, Vd, Rotation.from_rotvec(p[:3]).as_matrix(), p[3:6], p[6])

    res = optimize.minimize(eliminated, params(fit.transform) + 3 * fit.std_errors, method="BFGS",
                            options=dict(gtol=1e-11, maxiter=2000))
    assert res.fun == pytest.approx(fit.cost, rel=1e-9) and fit.cost <= res.fun * (1 + 1e-12)
    assert fit.cost == pytest.approx(kron_cost(src, dst, Vs, Vd, fit.R, fit.t, fit.s), rel=1e-12)


@pytest.mark.parametrize("dense_side", ["src", "dst"])
def test_one_exact_set_takes_the_checks_factor(dense_side):
    """With one set exact, Σ is the other set's (3N, 3N) matrix at every (R, s) (in its frame), and
    the check's factor of it is Σ's: the fit factors nothing more, and finds what a fit that
    factors for itself finds."""
    from sim3fit import _core
    from sim3fit._correlated import _sides
    from sim3fit._validate import BLAS_LAPACK

    rng = np.random.default_rng(11)
    src, dst, Vs, Vd = correlated_problem(rng, n=15, noise=0.03, exact_src=dense_side == "dst")
    if dense_side == "src":
        Vd = 0.0
    s_src, s_dst, side_s, side_d = _sides(src, dst, Vs, Vd)
    dense = side_s if dense_side == "src" else side_d
    assert dense.factor.shape == (45, 45)
    start = sim3fit.fit_similarity(src, dst, method="isotropic").transform
    runs = {}
    for label, factors in (("adopted", (side_s.factor, side_d.factor)), ("own", (np.zeros(0), np.zeros(0)))):
        runs[label] = _core.fit_dense(s_src, s_dst, side_s.core, side_d.core, *factors, start.R, start.t, start.s,
                                      7, 100, 0.0, *BLAS_LAPACK)
    assert runs["adopted"].factor_adopted and runs["adopted"].factorizations == 0
    assert not runs["own"].factor_adopted and runs["own"].factorizations == 1
    assert runs["adopted"].cost == pytest.approx(runs["own"].cost, rel=1e-12)
    np.testing.assert_allclose(runs["adopted"].R, runs["own"].R, atol=1e-12)
    np.testing.assert_allclose(runs["adopted"].t, runs["own"].t, atol=1e-12 * np.abs(dst).max())
    fit = sim3fit.fit_similarity(src, dst, Vs, Vd)
    assert fit.converged and fit.cost == pytest.approx(runs["own"].cost, rel=1e-12)


def _dense_defect_twin(C):
    """The check of dense_defect written plainly: the first worst asymmetric pair in row-major
    order, and whether ½(C + Cᵀ) is positive definite by numpy's Cholesky of its equilibration."""
    big = np.abs(C).max()
    asym = np.abs(C / big - C.T / big)
    flat = int(np.argmax(asym))  # numpy's argmax: the first maximum in row-major order
    S = 0.5 * (C + C.T)
    d = 1.0 / np.sqrt(np.diag(S))
    try:
        L = np.linalg.cholesky(S * np.outer(d, d))
    except np.linalg.LinAlgError:
        L = None
    return asym.max(), divmod(flat, C.shape[0]), S, L


def test_dense_check_against_its_numpy_twin():
    """The core's tiled pass finds the asymmetry and the pair numpy finds (ties included, across
    tiles), and its factor of a positive definite matrix is numpy's Cholesky factor."""
    from sim3fit import _core
    from sim3fit._validate import BLAS_LAPACK

    rng = np.random.default_rng(5)
    m = 3 * 70  # beyond one 64-wide tile
    A = rng.standard_normal((m, m))
    S = A @ A.T / m + 0.1 * np.eye(m)
    for pairs in ([(150, 3), (5, 200)], [(100, 130), (7, 7 + 64 * 2), (66, 2)]):  # equal asymmetries
        C = S.copy()
        for i, j in pairs:
            C[i, j] += 1e-6
        worst, (i0, j0), _, _ = _dense_defect_twin(C)
        found = _core.dense_defect(C, *BLAS_LAPACK)
        assert found["defect"] == _core.DefectKind.ASYMMETRIC
        assert (found["row"], found["col"]) == (i0, j0) and found["asymmetry"] == pytest.approx(worst, rel=1e-12)
    C = S + 1e-12 * rng.standard_normal((m, m))  # asymmetric within rounding: passes, made symmetric
    _, _, sym, L = _dense_defect_twin(C)
    found = _core.dense_defect(C, *BLAS_LAPACK)
    assert found["defect"] == _core.DefectKind.NONE
    np.testing.assert_array_equal(found["symmetric"], sym)
    np.testing.assert_allclose(np.triu(found["factor"]), L.T, atol=1e-12)  # LAPACK 'L', column-major
    # singular and positive semi-definite: no defect, and no factor to reuse
    B = rng.standard_normal((m, m - 5))
    found = _core.dense_defect(B @ B.T, *BLAS_LAPACK)
    assert found["defect"] == _core.DefectKind.NONE and found["factor"] is None


# --- calibration: seeded Monte Carlo with correlated noise -----------------------------------------

N_TRIALS = 1000
N_POINTS = 6


@pytest.fixture(scope="module")
def monte_carlo():
    return simulate()


def simulate(n_trials=N_TRIALS, strength=2.0):
    """One fixed correlated network (V, V' with common-mode parts as strong as the per-point
    ones), new noise every trial; absolute covariances (ε = 1), noise 1% of the extent."""
    rng = np.random.default_rng(40)
    src_true = rng.standard_normal((N_POINTS, 3))
    Vs = correlated_covariance(rng, N_POINTS, 0.01, strength=strength)
    Vd = correlated_covariance(rng, N_POINTS, 0.01 * TRUTH.s, strength=strength)
    Ls, Ld = np.linalg.cholesky(Vs), np.linalg.cholesky(Vd)
    dst_true = TRUTH.apply(src_true)
    out = {"err": [], "cov": [], "post": [], "p": [], "err_naive": [], "cov_naive": []}
    for _ in range(n_trials):
        src = src_true + (Ls @ rng.standard_normal(3 * N_POINTS)).reshape(N_POINTS, 3)
        dst = dst_true + (Ld @ rng.standard_normal(3 * N_POINTS)).reshape(N_POINTS, 3)
        for key, (a, b) in (("", (Vs, Vd)), ("_naive", (blocks(Vs), blocks(Vd)))):
            f = sim3fit.fit_similarity(src, dst, a, b)
            assert f.converged, f.message
            omega = Rotation.from_matrix(f.R @ TRUTH.R.T).as_rotvec()
            out["err" + key].append(np.concatenate([omega, f.t - TRUTH.t, [f.s - TRUTH.s]]))
            out["cov" + key].append(f.covariance_apriori)
            if not key:
                out["p"].append(f.p_value)
                out["post"].append(f.covariance)
    return {k: np.array(v) for k, v in out.items()}


def coverage(err, cov):
    d2 = np.einsum("bi,bij,bj->b", err, np.linalg.inv(cov), err)
    return float(np.mean(d2 <= stats.chi2.ppf(0.95, 7)))


def test_95_percent_regions_cover_95_percent(monte_carlo):
    """SE of a coverage fraction over 1000 trials: sqrt(0.95·0.05/1000) = 0.69%; ±2.2% is ±3.2 SE.
    (benchmarks/correlated.py runs 4000 trials for the 95 ± 1.5% of the issue: docs/sinex.md.)"""
    assert abs(coverage(monte_carlo["err"], monte_carlo["cov"]) - 0.95) < 0.022


def test_aposteriori_95_percent_regions_cover_95_percent(monte_carlo):
    """With the covariance known only up to scale: ε̂²H⁻¹ and the quantile 7·F(7, dof)."""
    err, post = monte_carlo["err"], monte_carlo["post"]
    d2 = np.einsum("bi,bij,bj->b", err, np.linalg.inv(post), err)
    dof = 3 * N_POINTS - 7
    assert abs(np.mean(d2 <= 7 * stats.f.ppf(0.95, 7, dof)) - 0.95) < 0.022


def test_2J_is_chi_square_with_the_dense_weight(monte_carlo):
    """p = P(χ²_dof ≥ 2J) is uniform when the covariances are absolute (KS at 1%)."""
    assert stats.kstest(monte_carlo["p"], "uniform").pvalue > 0.01


def test_covariance_matches_the_spread(monte_carlo):
    """Each parameter's variance over the trials against the mean a-priori covariance: the
    ratio of a sample variance over 1000 trials has SE sqrt(2/1000) = 4.5%; within ±16% (3.6
    SE); and the mean Mahalanobis d² is 7 (SE sqrt(14/1000) = 0.12) within ±0.4."""
    err, cov = monte_carlo["err"], monte_carlo["cov"]
    ratio = err.var(axis=0) / cov.mean(axis=0).diagonal()
    assert np.all(np.abs(ratio - 1) < 0.16), ratio
    d2 = np.einsum("bi,bij,bj->b", err, np.linalg.inv(cov), err)
    assert abs(d2.mean() - 7) < 0.4


def test_ignoring_the_correlations_loses_accuracy_and_calibration(monte_carlo):
    """The per-point fit with the diagonal blocks (what a fit that treats stations as independent
    does): every parameter's variance is larger than the ML's (measured 1.7–3.6 times on this
    network), and its own covariance misstates its spread (measured 0.67–1.45 times)."""
    err, naive = monte_carlo["err"], monte_carlo["err_naive"]
    assert np.all(naive.var(axis=0) > 1.4 * err.var(axis=0))
    claimed = naive.var(axis=0) / monte_carlo["cov_naive"].mean(axis=0).diagonal()
    assert np.abs(claimed - 1).max() > 0.25, claimed


# --- options and bad input ---------------------------------------------------------------------------

def test_options_and_result():
    rng = np.random.default_rng(50)
    src, dst, Vs, Vd = correlated_problem(rng, n=5)
    f = sim3fit.fit_similarity(src, dst, Vs, Vd, max_iter=1)
    assert not f.converged and f.message == "maximum number of iterations (1) reached before convergence"
    rigid = sim3fit.fit_similarity(src, dst, Vs, Vd, parameters="rigid")
    assert rigid.s == 1.0 and rigid.covariance.shape == (6, 6) and rigid.dof == 3 * 5 - 6
    full = sim3fit.fit_similarity(src, dst, Vs, Vd, init=TRUTH)
    assert full.converged and full.cost == pytest.approx(sim3fit.fit_similarity(src, dst, Vs, Vd).cost, rel=1e-12)
    with pytest.raises(ValueError, match="read-only"):
        full.covariance[0, 0] = 1.0
    assert full.noise_level == pytest.approx(np.sqrt(2 * full.cost / full.dof))
    # the other set in a per-point form: a scalar variance, exact points
    g = sim3fit.fit_similarity(src, dst, 0.0, Vd)
    assert g.converged and g.cost == pytest.approx(kron_cost(src, dst, 0 * Vs, Vd, g.R, g.t, g.s), rel=1e-12)


def test_covariance_scaling_changes_only_the_cost():
    rng = np.random.default_rng(51)
    src, dst, Vs, Vd = correlated_problem(rng, n=6)
    f1 = sim3fit.fit_similarity(src, dst, Vs, Vd)
    f4 = sim3fit.fit_similarity(src, dst, 4 * Vs, 4 * Vd)
    assert f4.cost == pytest.approx(f1.cost / 4, rel=1e-12)
    np.testing.assert_allclose(f4.covariance, f1.covariance, rtol=1e-8, atol=1e-14)
    assert relative_parameter_errors(f1, f4).max() < 1e-7


N = 5
SRC = np.random.default_rng(60).standard_normal((N, 3))
DST = TRUTH.apply(SRC)
GOOD = correlated_covariance(np.random.default_rng(61), N, 0.01)


def _with(**changes):
    V = GOOD.copy()
    for (i, j), v in changes.get("entries", {}).items():
        V[i, j] = v
    return V


@pytest.mark.parametrize("src_cov,dst_cov,match", [
    (np.eye(18), GOOD, r"src_cov must be .* or, correlated, \(15, 15\) for 5 points, got shape \(18, 18\)"),
    (_with(entries={(4, 2): 1.0}), GOOD, r"src_cov is not symmetric .* row [24], column [24]: point [01], [xyz]"),
    (GOOD, _with(entries={(7, 7): np.nan}), r"dst_cov contains NaN or Inf \(first at row 7, column 7: point 2, y\)"),
    (GOOD, GOOD - 2 * 0.01 ** 2 * np.eye(15) * 50, r"dst_cov is not positive semi-definite: its leading"),
    (GOOD * 1e-160, GOOD, r"src_cov has entries outside \[1e-150, 1e\+150\]"),
    (None, GOOD, r"src_cov is None but dst_cov is given"),
    (np.zeros((15, 15)), np.zeros((15, 15)), r"singular at the initial estimate"),
])
def test_bad_dense_covariances_are_named(src_cov, dst_cov, match):
    with pytest.raises(ValueError, match=match):
        sim3fit.fit_similarity(SRC, DST, src_cov, dst_cov)


def test_closed_form_methods_refuse_a_dense_covariance():
    for method in ("isotropic", "ml-rotation"):
        with pytest.raises(ValueError, match=rf"method '{method}' takes per-point covariances; dst_cov of shape "
                                             r"\(3N, 3N\)"):
            sim3fit.fit_similarity(SRC, DST, 0.01, GOOD, method=method)


def test_degenerate_geometry_is_the_geometry_error():
    with pytest.raises(sim3fit.GeometryError, match="src: the points lie on a line"):
        line = np.outer(np.arange(5.0), [1, 2, 3])
        sim3fit.fit_similarity(line, TRUTH.apply(line), GOOD, GOOD)
