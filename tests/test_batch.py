"""fit_similarity_batch: the same answers as fit_similarity, failures kept to their problem."""

import warnings

import numpy as np
import pytest

import sim3fit
from sim3fit.problems import random_problem


def stack(problems):
    return tuple(np.stack([getattr(p, k) for p in problems]) for k in ("src", "dst", "src_cov", "dst_cov"))


@pytest.mark.parametrize("fix_scale", [False, True])
def test_batch_equals_single_fits(fix_scale):
    ps = [random_problem(i, n=12, noise=0.03, condition=100.0, offset=(i % 3) * 1e6) for i in range(40)]
    src, dst, Vs, Vd = stack(ps)
    r = sim3fit.fit_similarity_batch(src, dst, Vs, Vd, parameters="rigid" if fix_scale else "similarity")
    assert len(r) == 40 and r.converged.all()
    for i in range(0, 40, 7):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            f = sim3fit.fit_similarity(src[i], dst[i], Vs[i], Vd[i], parameters="rigid" if fix_scale else "similarity")
        g = r[i]
        assert np.abs(f.R - g.R).max() < 1e-12
        np.testing.assert_allclose(g.t, f.t, rtol=0, atol=1e-9 * max(1.0, np.abs(f.t).max()))
        assert g.s == pytest.approx(f.s, rel=1e-12)
        assert g.cost == pytest.approx(f.cost, rel=1e-10)
        np.testing.assert_allclose(g.covariance, f.covariance, rtol=1e-7, atol=1e-12 * np.abs(f.covariance).max())
    assert r.std_errors.shape == (40, 6 if fix_scale else 7)
    assert r.p_value.shape == (40,)


def test_one_bad_problem_does_not_stop_the_others():
    ps = [random_problem(i, n=8, noise=0.02) for i in range(6)]
    src, dst, Vs, Vd = stack(ps)
    src[1, 3, 0] = np.nan
    src[2] = np.outer(np.arange(8.0), [1.0, 2.0, 3.0])
    Vd[3, 0] = -np.eye(3)
    Vs[4, :] = 0.0
    Vd[4, :] = np.diag([1.0, 1.0, 0.0])  # s²RVRᵀ + V' singular for every point
    r = sim3fit.fit_similarity_batch(src, dst, Vs, Vd)
    assert list(r.converged) == [True, False, False, False, False, True]
    assert r.status[1] == sim3fit.batch.BAD_INPUT and "NaN" in r.message[1]
    assert r.status[2] == sim3fit.batch.DEGENERATE and "line" in r.message[2]
    assert r.status[3] == sim3fit.batch.BAD_INPUT and "dst_cov[0] is not positive semi-definite" in r.message[3]
    assert "singular" in r.message[4]
    for b in (1, 2, 3, 4):
        assert np.all(np.isfinite(r.R[b])) and not np.isnan(r.cost[b]) and not np.isnan(r.covariance[b]).any()
    with pytest.raises(ValueError, match=r"src must have shape \(B, N, 3\)"):
        sim3fit.fit_similarity_batch(src[0], dst[0])
    with pytest.raises(ValueError, match=r"src_cov must be a form of a single problem's covariances .* "
                       r"or per problem \(6, 8\), \(6, 8, 3\), \(6, 1, 3, 3\) or \(6, 8, 3, 3\), got shape \(5, 8, 3, 3\)"):
        sim3fit.fit_similarity_batch(src, dst, np.ones((5, 8, 3, 3)), 1.0)
    with pytest.raises(ValueError, match="dst_cov is None but src_cov is given"):
        sim3fit.fit_similarity_batch(src, dst, 1.0)


def test_shared_covariances_broadcast():
    ps = [random_problem(i, n=10, noise=0.02) for i in range(5)]
    src, dst, Vs, Vd = stack(ps)
    shared = Vd[0]
    r = sim3fit.fit_similarity_batch(src, dst, np.eye(3), shared)
    f = sim3fit.fit_similarity(src[2], dst[2], np.eye(3), shared)
    assert r[2].cost == pytest.approx(f.cost, rel=1e-10)
    r = sim3fit.fit_similarity_batch(src, dst, np.eye(3), Vd[:, :1])
    f = sim3fit.fit_similarity(src[3], dst[3], np.eye(3), Vd[3, 0])
    assert r[3].cost == pytest.approx(f.cost, rel=1e-10)


def test_other_methods_match_single_fits():
    ps = [random_problem(i, n=10, noise=0.02) for i in range(4)]
    src, dst, Vs, Vd = stack(ps)
    r = sim3fit.fit_similarity_batch(src, dst, Vs, Vd, method="isotropic")
    f = sim3fit.fit_similarity(src[1], dst[1], Vs[1], Vd[1], method="isotropic")
    assert r[1].s == f.s and np.array_equal(r[1].R, f.R)


@pytest.mark.parametrize("method", ["isotropic", "ml-rotation", "ml"])
@pytest.mark.parametrize("fix_scale", [False, True])
def test_batch_of_every_method_is_the_single_fits_bit_for_bit(method, fix_scale):
    ps = [random_problem(60 + i, n=12, noise=0.02, condition=30.0) for i in range(9)]
    src, dst, Vs, Vd = stack(ps)
    src[4] = np.outer(np.arange(12.0), [1.0, 2.0, 3.0])  # degenerate: reported on its row
    r = sim3fit.fit_similarity_batch(src, dst, Vs, Vd, method=method, parameters="rigid" if fix_scale else "similarity")
    for b in range(len(ps)):
        if b == 4:
            assert r.status[b] == sim3fit.batch.DEGENERATE and "line" in r.message[b] and not r.converged[b]
            continue
        f = sim3fit.fit_similarity(src[b], dst[b], Vs[b], Vd[b], method=method, parameters="rigid" if fix_scale else "similarity")
        np.testing.assert_array_equal(r.R[b], f.R)
        np.testing.assert_array_equal(r.t[b], f.t)
        assert r.s[b] == f.s and r.cost[b] == f.cost and r.iterations[b] == f.iterations
        np.testing.assert_array_equal(r.covariance[b], f.covariance)
        assert r.message[b] == f.message and r.converged[b] == f.converged
        assert (r.status[b] == 0) == f.converged  # (one Method-2 rigid problem hits FNS's limit)


def test_batch_method_2_reports_how_fns_stopped():
    """An FNS run that hits its iteration limit is status 1 with FNS's own message."""
    ps = [random_problem(70 + i, n=12, noise=0.02, condition=30.0) for i in range(3)]
    src, dst, Vs, Vd = stack(ps)
    r = sim3fit.fit_similarity_batch(src, dst, Vs, Vd, method="ml-rotation", max_iter=1)
    f = sim3fit.fit_similarity(src[0], dst[0], Vs[0], Vd[0], method="ml-rotation", max_iter=1)
    assert not f.converged and not r.converged[0]
    assert r.status[0] == sim3fit._core.LmStatus.MAX_ITER and r.message[0] == f.message
    assert "maximum number of iterations (1)" in r.message[0]


def ragged_batch(seed=5, B=24, N=14):
    """Problems of 0..N points padded to N with NaN (the padding must never be read)."""
    rng = np.random.default_rng(seed)
    sizes = rng.integers(0, N + 1, size=B)
    sizes[:3] = (N, 3, 2)  # full, the smallest that fits, one too few
    ps = [random_problem(100 + b, n=N, noise=0.02, condition=50.0) for b in range(B)]
    src, dst, Vs, Vd = stack(ps)
    pad = np.arange(N)[None, :] >= sizes[:, None]
    for a in (src, dst, Vs, Vd):
        a[pad] = np.nan
    return src, dst, Vs, Vd, sizes


@pytest.mark.parametrize("method", sim3fit.METHODS)
def test_ragged_batch_is_the_single_fits_of_each_size(method):
    src, dst, Vs, Vd, sizes = ragged_batch()
    r = sim3fit.fit_similarity_batch(src, dst, Vs, Vd, method=method, n_points=sizes)
    assert np.array_equal(r.n_points, sizes) and r.dof.shape == sizes.shape
    for b, n in enumerate(sizes):
        if n < 3:
            assert r.status[b] == sim3fit.batch.BAD_INPUT and not r.converged[b]
            assert r.message[b] == f"the problem has {n} points; at least 3 are needed"
            assert r.dof[b] == 0 and r.noise_level[b] == np.inf  # not a bare NaN
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            f = sim3fit.fit_similarity(src[b, :n], dst[b, :n], Vs[b, :n], Vd[b, :n], method=method)
        g = r[b]
        assert g.n_points == n and g.dof == f.dof == 3 * n - 7
        for name in ("R", "t", "covariance", "covariance_apriori"):
            assert np.array_equal(getattr(g, name), getattr(f, name)), name
        assert (g.s, g.cost, g.iterations, g.message) == (f.s, f.cost, f.iterations, f.message)
    assert f"n_points={sizes.min()} .. {sizes.max()}," in repr(r)


def test_ragged_batch_checks_its_sizes():
    src, dst, Vs, Vd, sizes = ragged_batch(B=4)
    with pytest.raises(ValueError, match=r"n_points must have shape \(4,\)"):
        sim3fit.fit_similarity_batch(src, dst, n_points=sizes[:3])
    with pytest.raises(ValueError, match=r"n_points\[1\] = 15 is outside \[0, 14\]"):
        sim3fit.fit_similarity_batch(src, dst, n_points=[3, 15, 3, 3])
    with pytest.raises(ValueError, match="n_points must hold integers"):
        sim3fit.fit_similarity_batch(src, dst, n_points=[3, 3.5, 3, 3])
    # sizes as floats that are integers are taken; a batch of N < 3 is fine when its sizes say so
    r = sim3fit.fit_similarity_batch(src[:, :2], dst[:, :2], n_points=np.full(4, 2.0))
    assert (r.status == sim3fit.batch.BAD_INPUT).all()


def test_a_huge_problem_size_is_reported_as_given_and_failed_rows_have_no_nan_statistics():
    src = np.zeros((2, 4, 3))
    with pytest.raises(ValueError, match=r"n_points\[0\] = 9223372036854775808 is outside"):
        sim3fit.fit_similarity_batch(src, src, n_points=np.array([2**63, 3], dtype=np.uint64))
    r = sim3fit.fit_similarity_batch(src, src, n_points=[2, 0])
    assert np.all(r.noise_level == np.inf) and np.all(r.p_value == 0.0)
    assert r[0].noise_level == np.inf and r[0].p_value == 0.0
    assert not r.noise_level.flags.writeable and not r.std_errors.flags.writeable


def test_to_dict_is_the_single_fits_to_dict_problem_by_problem_and_json_ready():
    import json

    p = [random_problem(60 + b, n=7, noise=0.01) for b in range(4)]
    src, dst = np.stack([q.src for q in p]), np.stack([q.dst for q in p])
    src[2, 1, 0] = np.nan  # a problem that is not fitted: its row says so
    r = sim3fit.fit_similarity_batch(src, dst, np.stack([q.src_cov for q in p]), np.stack([q.dst_cov for q in p]))
    d = r.to_dict()
    json.dumps(d)
    single_keys = set(r[0].to_dict()) - {"reevaluations", "rotation_axis"}
    assert set(d) == single_keys | {"status"}
    for b in range(4):
        one = r[b].to_dict()
        for k in single_keys - {"dof", "n_points", "method", "parameters", "fix_scale", "parameter_names"}:
            assert d[k][b] == one[k], (b, k)
    assert d["status"][2] == sim3fit.batch.BAD_INPUT and d["converged"] == [True, True, False, True]
    assert d["noise_level"][2] == np.inf and d["p_value"][2] == 0.0
    # the statistics are the single fit's, computed by the same code
    np.testing.assert_array_equal(r.noise_level, [r[b].noise_level for b in range(4)])
    np.testing.assert_array_equal(r.p_value, [r[b].p_value for b in range(4)])
    np.testing.assert_array_equal(r.std_errors, [r[b].std_errors for b in range(4)])


def test_parameters_names_the_scale_switch_here_as_in_fit_similarity():
    # one name for the scale switch (docs/conventions.md, "Vocabulary"): parameters="rigid"; fix_scale=True
    # is its deprecated spelling
    p = [random_problem(70 + b, n=9, noise=0.01) for b in range(3)]
    src, dst = np.stack([q.src for q in p]), np.stack([q.dst for q in p])
    rigid = sim3fit.fit_similarity_batch(src, dst, parameters="rigid")
    with pytest.warns(DeprecationWarning, match=r"^fit_similarity_batch\(fix_scale=\.\.\.\) is deprecated: use "
                                                r"parameters='rigid'"):
        old = sim3fit.fit_similarity_batch(src, dst, fix_scale=True)
    assert np.array_equal(rigid.R, old.R) and rigid.fix_scale and old.parameters == "rigid"
    assert np.array_equal(sim3fit.fit_similarity_batch(src, dst, parameters="similarity").s,
                          sim3fit.fit_similarity_batch(src, dst).s)
    with pytest.raises(ValueError, match=r"^fit_similarity_batch estimates parameters 'similarity' or 'rigid'; "
                                         r"parameters='translation' is fitted by sim3fit.fit_similarity$"):
        sim3fit.fit_similarity_batch(src, dst, parameters="translation")
    with pytest.raises(ValueError, match=r"^fix_scale=True and parameters='similarity' disagree"), \
            pytest.warns(DeprecationWarning):
        sim3fit.fit_similarity_batch(src, dst, fix_scale=True, parameters="similarity")
    with pytest.raises(ValueError, match=r"^parameters must be one of \('similarity', 'rigid', 'translation'\), "
                                         r"got 'affine'$"):
        sim3fit.fit_similarity_batch(src, dst, parameters="affine")
    q = p[0]
    a = sim3fit.fit_similarity_robust(q.src, q.dst, q.src_cov, q.dst_cov, parameters="rigid", seed=1)
    with pytest.warns(DeprecationWarning, match=r"^fit_similarity_robust\(fix_scale=\.\.\.\) is deprecated"):
        b = sim3fit.fit_similarity_robust(q.src, q.dst, q.src_cov, q.dst_cov, fix_scale=True, seed=1)
    assert np.array_equal(a.fit.R, b.fit.R) and a.fit.s == 1.0
    with pytest.raises(ValueError, match=r"^fit_similarity_robust estimates parameters 'similarity' or 'rigid'"):
        sim3fit.fit_similarity_robust(q.src, q.dst, parameters="translation")
