"""The LM driver with a fixed rotation axis (posyaw's yaw-only rotation): its gradient against
central differences of the numpy twin, its optimum against scipy.optimize, the covariance of one
rotation parameter, the KCR bound about an axis, and the arguments refused."""

import json

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

import sim3fit
from sim3fit import _core
from sim3fit.problems import random_covariances, sample_noise

import twins

E = np.eye(3)


def _problem(seed, n=12, axis=(0.0, 0.0, 1.0), noise=0.05, s=1.3):
    rng = np.random.default_rng(seed)
    a = np.asarray(axis) / np.linalg.norm(axis)
    src = rng.normal(size=(n, 3)) * [3.0, 2.0, 1.0]
    T = sim3fit.Similarity(Rotation.from_rotvec(0.8 * a).as_matrix(), [1.0, -2.0, 0.5], s)
    Vs = random_covariances(rng, n, noise**2, condition=30)
    Vd = random_covariances(rng, n, noise**2, condition=30)
    dst = T.apply(src + sample_noise(rng, Vs)) + sample_noise(rng, Vd)
    return src, dst, Vs, Vd, T, a


def _twin_cost(x, src, dst, Vs, Vd, a, R0, with_scale):
    """J of (θ, t, s) with R = exp([θ·a]×)·R0 (s = 1 when not with_scale)."""
    R = Rotation.from_rotvec(x[0] * a).as_matrix() @ R0
    return twins.cost(src, dst, Vs, Vd, R, x[1:4], x[4] if with_scale else 1.0)


@pytest.mark.parametrize("k", [0, 1, 2])
def test_axis_gradient_against_central_differences_of_the_twin(k):
    src, dst, Vs, Vd, T, _ = _problem(k)
    R0 = Rotation.from_rotvec([0.3, -0.2, 0.4]).as_matrix()
    t, s = np.array([0.9, -1.8, 0.4]), 1.25
    # the core's row in the unit frame (c = 0, a = b = 1): its gradient is over the user's (ω, t, s)
    row = _core.evaluate(src, dst, Vs, Vd, np.zeros(3), 1.0, np.zeros(3), 1.0, R0, t, s)
    g = twins.unpack(row)[3]
    h = 1e-6
    x0 = np.r_[0.0, t, s]
    fd = np.zeros(5)
    for i in range(5):
        d = np.zeros(5)
        d[i] = h
        fd[i] = (_twin_cost(x0 + d, src, dst, Vs, Vd, E[k], R0, True)
                 - _twin_cost(x0 - d, src, dst, Vs, Vd, E[k], R0, True)) / (2 * h)
    np.testing.assert_allclose(np.r_[g[k], g[3:]], fd, rtol=1e-6, atol=1e-8 * np.abs(fd).max())


@pytest.mark.parametrize("k,nfree", [(2, 7), (2, 6), (0, 7), (1, 6), (2, 3)])
def test_lm_about_an_axis_reaches_the_scipy_optimum(k, nfree):
    src, dst, Vs, Vd, T, _ = _problem(10 + k + nfree, axis=E[k])
    with_scale, with_t = nfree == 7, nfree >= 6
    if not with_t:  # rotation only: dst ≈ R·src about the axis
        dst = dst - T.t
    run = _core.lm_fit(src, dst, Vs, Vd, np.zeros(3), 1.0, np.zeros(3), 1.0, E, np.zeros(3), 1.0, nfree, 100, 0.0, 1,
                       k)
    R, tau, sigma = run.R, run.tau, run.sigma
    assert run.status == _core.LmStatus.CONVERGED
    np.testing.assert_allclose(R @ E[k], E[k], atol=1e-14)  # still a rotation about the axis
    J, _, _, g, _ = twins.unpack(run.evaluation)
    free = [k] + list(range(3, nfree))
    assert np.abs(g[free]).max() < 1e-8 * max(1.0, np.abs(g).max())

    def f(x):
        xx = np.r_[x[0], x[1:4] if with_t else np.zeros(3), x[4] if with_scale else 1.0]
        return _twin_cost(xx, src, dst, Vs, Vd, E[k], E, True)

    x0 = np.r_[0.0, np.zeros(3) if with_t else [], 1.0 if with_scale else []]
    ref = minimize(f, x0, method="BFGS", options={"gtol": 1e-11, "maxiter": 2000})
    assert J <= ref.fun * (1 + 1e-10)
    theta = Rotation.from_matrix(R).as_rotvec() @ E[k]
    np.testing.assert_allclose(theta, ref.x[0], atol=1e-6)
    if with_t:
        np.testing.assert_allclose(tau, ref.x[1:4], atol=1e-6)
    if with_scale:
        np.testing.assert_allclose(sigma, ref.x[4], atol=1e-6)


@pytest.mark.parametrize("axis", [(0, 0, 1), (0, -1, 0), (1.0, 2.0, 2.0)])
@pytest.mark.parametrize("fix_scale", [False, True])
def test_fit_similarity_about_an_axis_against_scipy_and_its_covariance(axis, fix_scale):
    src, dst, Vs, Vd, T, a = _problem(3, n=15, axis=axis)
    fit = sim3fit.fit_similarity(src, dst, Vs, Vd, rotation_axis=axis, parameters="rigid" if fix_scale else "similarity")
    assert fit.converged and fit.dof == 3 * 15 - (4 if fix_scale else 5)
    np.testing.assert_allclose(fit.R @ a, a, atol=1e-12)
    np.testing.assert_allclose(fit.rotation_axis, a)
    R0 = np.eye(3)

    def f(x):
        return _twin_cost(np.r_[x[:4], 1.0 if fix_scale else x[4]], src, dst, Vs, Vd, a, R0, True)

    x0 = np.r_[0.0, np.zeros(3), [] if fix_scale else [1.0]]
    ref = minimize(f, x0, method="BFGS", options={"gtol": 1e-11, "maxiter": 3000})
    assert fit.cost <= ref.fun * (1 + 1e-10)
    np.testing.assert_allclose(fit.t, ref.x[1:4], atol=1e-6)
    # covariance: P·(Pᵀ H P)⁻¹·Pᵀ with H the twin's Gauss–Newton Hessian, P = (a; I; 1)
    npar = 6 if fix_scale else 7
    H = twins.gauss_newton_hessian(src, dst, Vs, Vd, fit.R, fit.t, fit.s)[:npar, :npar]
    P = np.zeros((npar, npar - 2))
    P[:3, 0] = a
    P[3:, 1:] = np.eye(npar - 3)
    expected = P @ np.linalg.inv(P.T @ H @ P) @ P.T
    np.testing.assert_allclose(fit.covariance_apriori, expected, rtol=1e-7, atol=1e-12 * np.abs(expected).max())
    assert fit.to_dict()["rotation_axis"] == pytest.approx(list(a))


@pytest.mark.parametrize("parameters", ["similarity", "rigid", "translation"])
def test_to_dict_has_the_same_keys_with_and_without_an_axis(parameters):
    """A stable JSON schema: rotation_axis is always there, null when the fit has no fixed axis;
    and dof is 3N minus the parameters estimated (one rotation parameter about an axis)."""
    rng = np.random.default_rng(7)
    src = rng.normal(size=(6, 3))
    dst = src + rng.normal(scale=0.01, size=(6, 3))
    free = sim3fit.fit_similarity(src, dst, parameters=parameters)
    d = json.loads(json.dumps(free.to_dict()))
    assert "rotation_axis" in d and d["rotation_axis"] is None
    assert free.dof == 18 - {"similarity": 7, "rigid": 6, "translation": 3}[parameters]
    if parameters != "translation":  # takes no axis
        axis = sim3fit.fit_similarity(src, dst, parameters=parameters, rotation_axis=(0, 0, 1))
        assert axis.to_dict().keys() == free.to_dict().keys()
        assert axis.to_dict()["rotation_axis"] == [0.0, 0.0, 1.0]
        assert axis.dof == free.dof + 2


def test_kcr_bound_about_an_axis_is_the_restricted_fisher_inverse():
    src, dst, Vs, Vd, T, a = _problem(4, axis=(0, 0, 1))
    bound = sim3fit.kcr_bound(src, Vs, Vd, T, rotation_axis=(0, 0, 1))
    H = twins.gauss_newton_hessian(src, T.apply(src), Vs, Vd, T.R, T.t, T.s)
    P = np.zeros((7, 5))
    P[2, 0] = 1.0
    P[3:, 1:] = np.eye(4)
    np.testing.assert_allclose(bound, P @ np.linalg.inv(P.T @ H @ P) @ P.T, rtol=1e-8, atol=1e-15)
    full = sim3fit.kcr_bound(src, Vs, Vd, T)
    assert bound[2, 2] < full[2, 2] and bound[6, 6] <= full[6, 6]  # fewer unknowns, no larger bound


def test_rotation_axis_arguments_refused():
    src, dst, Vs, Vd, T, a = _problem(5)
    with pytest.raises(ValueError, match="rotation_axis is an option of method 'ml'"):
        sim3fit.fit_similarity(src, dst, Vs, Vd, method="isotropic", rotation_axis=(0, 0, 1))
    with pytest.raises(ValueError, match="non-zero"):
        sim3fit.fit_similarity(src, dst, Vs, Vd, rotation_axis=(0, 0, 0))
    with pytest.raises(ValueError, match="3 finite numbers"):
        sim3fit.fit_similarity(src, dst, Vs, Vd, rotation_axis=(0, np.nan, 1))
    with pytest.raises(ValueError, match="init.R is not a rotation about rotation_axis"):
        sim3fit.fit_similarity(src, dst, Vs, Vd, rotation_axis=(0, 0, 1),
                               init=sim3fit.Similarity.from_rotvec([0.1, 0, 0], [0, 0, 0], 1.0))
    with pytest.raises(ValueError, match="transform.R is not a rotation about rotation_axis"):
        sim3fit.kcr_bound(src, Vs, Vd, sim3fit.Similarity.from_rotvec([0.1, 0, 0], [0, 0, 0], 1.0),
                          rotation_axis=(0, 0, 1))
