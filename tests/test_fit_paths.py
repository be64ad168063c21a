"""fit_similarity's common call (float64 ndarrays (N, 3) and (N, 3, 3), default options) takes a
short path to the core (sim3fit._core.fit_common); every other call takes the general one. Both
must give the same fit, the same warnings (at the caller's line) and the same errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import sim3fit
from sim3fit import _core
from sim3fit.problems import random_problem

FIELDS = ("R", "t", "s", "cost", "dof", "covariance", "covariance_apriori", "gradient", "iterations", "converged",
          "message", "method", "n_points", "warnings", "reevaluations", "rotation_axis", "parameters", "noise_level",
          "p_value", "std_errors")


def general(src, dst, Vs, Vd, **kw):
    """The same call through the general path: covariances given as nested lists are classified
    in Python first (the values are the same float64 numbers)."""
    return sim3fit.fit_similarity(src, dst, Vs.tolist(), Vd.tolist(), **kw)


def assert_same_fit(a, b):
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=name)
        else:
            assert x == y, name
    assert a.to_dict() == b.to_dict()


def test_the_common_call_takes_the_short_path(monkeypatch):
    p = random_problem(0, n=10)
    calls = []
    real = _core.fit_common

    def counting(*args):
        core = real(*args)
        if core is not None:
            calls.append(core)
        return core

    monkeypatch.setattr(_core, "fit_common", counting)
    sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method="isotropic", max_iter=7, gtol=1e-9)
    assert len(calls) == 2
    # any option that changes the path, or another form of covariance, goes the general way
    for kw in ({"threads": 1}, {"parameters": "similarity"}, {"rotation_axis": [0, 0, 1]},
               {"init": sim3fit.Similarity.identity()}):
        sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, **kw)
    sim3fit.fit_similarity(p.src, p.dst)
    sim3fit.fit_similarity(p.src, p.dst, p.src_cov[0], p.dst_cov[0])
    assert len(calls) == 2


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("method", ["ml", "isotropic"])
def test_both_paths_give_the_same_fit(seed, method):
    p = random_problem(seed, n=[3, 4, 10, 50, 200, 1000][seed], noise=0.01, condition=100.0)
    fast = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method=method)
    assert fast.__dict__.get("_core_fit") is not None  # made by the short path, numbers read lazily
    assert_same_fit(fast, general(p.src, p.dst, p.src_cov, p.dst_cov, method=method))


def test_both_paths_report_an_unconverged_fit_alike():
    p = random_problem(1, n=30, noise=0.05)
    fast = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, max_iter=1)
    assert not fast.converged and "maximum number of iterations (1)" in fast.message
    assert_same_fit(fast, general(p.src, p.dst, p.src_cov, p.dst_cov, max_iter=1))


def test_both_paths_warn_alike_at_the_callers_line():
    p = random_problem(4, n=15, noise=0.0)
    mirrored = p.src * np.array([1.0, 1.0, -1.0])
    for method in ("ml", "isotropic"):
        with pytest.warns(sim3fit.GeometryWarning, match="mirror image") as record:
            fast = sim3fit.fit_similarity(p.src, mirrored, p.src_cov, p.dst_cov, method=method)
        assert record[0].filename == __file__
        with pytest.warns(sim3fit.GeometryWarning, match="mirror image") as record:
            slow = general(p.src, mirrored, p.src_cov, p.dst_cov, method=method)
        assert_same_fit(fast, slow)
        assert fast.warnings and fast.warnings == slow.warnings


def test_a_quiet_fit_issues_no_warning():
    p = random_problem(2, n=12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        f = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    assert f.warnings == () and f.converged and f.message == "converged"


@pytest.mark.parametrize("where", ["src", "dst", "src_cov", "dst_cov"])
def test_both_paths_refuse_bad_numbers_alike(where):
    p = random_problem(3, n=8)
    arrays = {"src": p.src.copy(), "dst": p.dst.copy(), "src_cov": p.src_cov.copy(), "dst_cov": p.dst_cov.copy()}
    arrays[where][5] = np.nan
    with pytest.raises(ValueError) as fast:
        sim3fit.fit_similarity(arrays["src"], arrays["dst"], arrays["src_cov"], arrays["dst_cov"])
    with pytest.raises(ValueError) as slow:
        general(arrays["src"], arrays["dst"], arrays["src_cov"], arrays["dst_cov"])
    assert str(fast.value) == str(slow.value) and type(fast.value) is type(slow.value)
    assert f"{where}[5]" in str(fast.value) or "point 5" in str(fast.value)


def test_other_layouts_and_types_give_the_same_fit():
    p = random_problem(5, n=20)
    ref = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    # Fortran order and a strided view are copied by the binding; float32 is converted first
    assert_same_fit(ref, sim3fit.fit_similarity(np.asfortranarray(p.src), p.dst, p.src_cov, p.dst_cov))
    doubled = np.repeat(p.src_cov, 2, axis=0)[::2]
    assert_same_fit(ref, sim3fit.fit_similarity(p.src, p.dst, doubled, p.dst_cov))
    f32 = sim3fit.fit_similarity(p.src.astype(np.float32), p.dst, p.src_cov, p.dst_cov)
    assert f32.converged


def test_a_lazy_fit_pickles_and_copies_with_its_numbers():
    import copy
    import pickle

    p = random_problem(6, n=10)
    f = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    for g in (pickle.loads(pickle.dumps(f)), copy.deepcopy(f), copy.copy(f)):
        assert "_core_fit" not in g.__dict__
        assert_same_fit(f, g)
