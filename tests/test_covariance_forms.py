"""A covariance argument is classified once (sim3fit._covariances): each form as documented, the
(3N, 3N) test asked by the classifier only, and one fit classifies each argument once, whatever
its path."""

from __future__ import annotations

import ast
import pathlib

import numpy as np
import pytest

import sim3fit
from sim3fit import _correlated, _covariances, _translation, fit as fit_module, results
from sim3fit._covariances import FORMS, Covariance, classify, classify_pair
from sim3fit.geodesy import enu as enu_module
from sim3fit.problems import random_problem

SRC = pathlib.Path(sim3fit.__file__).parent
N = 5
V = np.tile(np.diag([1.0, 2.0, 3.0]) * 1e-4, (N, 1, 1))
DENSE = np.kron(np.eye(N), np.diag([1.0, 2.0, 3.0]) * 1e-4) + 1e-6


@pytest.mark.parametrize("c,form,shape", [
    (None, "identity", (1, 3, 3)),
    (0.01, "scalar", (1, 3, 3)),
    (np.float32(0.0), "scalar", (1, 3, 3)),
    ([0.01], "scalar", (1, 3, 3)),
    (np.full(N, 0.01), "variances", (N, 3, 3)),
    (np.full((N, 3), 0.01), "axes", (N, 3, 3)),
    (np.eye(3), "shared", (1, 3, 3)),
    (np.eye(3)[None], "shared", (1, 3, 3)),
    (V, "per_point", (N, 3, 3)),
    (V.tolist(), "per_point", (N, 3, 3)),
    (DENSE, "dense", (3 * N, 3 * N)),
])
def test_each_form_is_classified_as_documented(c, form, shape):
    cov = classify(c, "src_cov", N)
    assert isinstance(cov, Covariance) and cov.form == form and form in FORMS
    assert (cov.name, cov.n, np.shape(cov.array), cov.is_dense, cov.given) == \
        ("src_cov", N, shape, form == "dense", form != "identity")
    assert cov.blocks().shape == (N, 3, 3)
    checked = cov.check()
    assert checked.checked and checked.check() is checked and classify(checked, "src_cov", N) is checked
    if form == "dense":  # the diagonal blocks, and the checked matrix exactly symmetric
        np.testing.assert_array_equal(cov.blocks()[2], DENSE[6:9, 6:9])
        np.testing.assert_array_equal(checked.array, checked.array.T)
    elif form != "identity":
        assert cov.is_zero == (not np.any(c))
    with pytest.raises(AttributeError):
        cov.form = "scalar"  # immutable


def test_the_classifier_keeps_the_messages():
    with pytest.raises(ValueError, match=r"src_cov is None but dst_cov is given"):
        classify_pair(None, 0.01, N)
    with pytest.raises(ValueError, match=r"did you mean src_cov\.T\?"):
        classify(np.ones((3, N)), "src_cov", N)
    with pytest.raises(ValueError, match=r"src_cov must be .* or \(5, 3, 3\) for 5 points, got shape \(15, 15\)$"):
        classify(DENSE, "src_cov", N, dense=False)  # where a (3N, 3N) matrix is no form
    with pytest.raises(ValueError, match=r"or, correlated, \(15, 15\) for 5 points, got shape \(18, 18\)"):
        classify(np.eye(18), "src_cov", N).check()
    # a classified None is no given covariance, like None itself
    assert [c.form for c in classify_pair(classify(None, "src_cov", N), None, N)] == ["identity", "identity"]


def _calls_of(name):
    """{(module, enclosing function)} of every call of `name` in the package's source."""
    found = set()
    for path in SRC.rglob("*.py"):
        module = ".".join(path.relative_to(SRC.parent).with_suffix("").parts)

        def visit(node, where):
            for child in ast.iter_child_nodes(node):
                inner = child.name if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)) else where
                if isinstance(child, ast.Call):
                    f = child.func
                    if (f.id if isinstance(f, ast.Name) else getattr(f, "attr", None)) == name:
                        found.add((module, where))
                visit(child, inner)

        visit(ast.parse(path.read_text()), None)
    return found


def test_only_the_classifier_asks_whether_a_covariance_is_dense():
    assert _calls_of("is_dense_covariance") == {("sim3fit._covariances", "classify")}


@pytest.fixture
def counted(monkeypatch):
    """{id of a raw argument: times classified}, over every module that classifies."""
    counts, alive = {}, []  # alive: no id is reused while the test runs

    def count(*args):
        for a in args:
            if a is not None and type(a) is not Covariance:
                counts[id(a)] = counts.get(id(a), 0) + 1
                alive.append(a)

    def pair(src_cov, dst_cov, *args, **kw):
        count(src_cov, dst_cov)
        return _covariances.classify_pair(src_cov, dst_cov, *args, **kw)

    def single(c, *args, **kw):
        count(c)
        return _covariances.classify(c, *args, **kw)

    for module in (fit_module, _correlated, _translation, results, enu_module):
        for name, wrapper in (("classify_pair", pair), ("classify", single)):
            if hasattr(module, name):
                monkeypatch.setattr(module, name, wrapper)
    return counts


def _model(src, dst):
    return 1e-4 * np.ones(len(src)), 1e-4 * np.ones(len(dst))


@pytest.mark.parametrize("dense,options", [
    (False, {}), (False, dict(method="isotropic")), (False, dict(parameters="rigid")),
    (False, dict(parameters="translation")), (False, dict(rotation_axis=(0, 0, 1))),
    (False, dict(rotation_axis=(1, 1, 0))), (False, dict(covariance_model=_model)),
    (True, {}), (True, dict(parameters="translation")),
])
def test_one_fit_classifies_each_argument_once(counted, dense, options):
    p = random_problem(4, n=12, noise=0.01, condition=10.0)
    Vs, Vd = np.array(p.src_cov), np.array(p.dst_cov)
    if dense:
        Vd = np.zeros((36, 36))
        Vd.reshape(12, 3, 12, 3)[np.arange(12), :, np.arange(12), :] = p.dst_cov
    if "rotation_axis" in options:  # a truth that turns about the axis
        a = np.asarray(options["rotation_axis"], float)
        T = sim3fit.Similarity.from_rotvec(0.3 * a / np.linalg.norm(a), [1.0, 2.0, 3.0], 1.5)
        dst = T.apply(p.src)
    else:
        dst = p.dst
    fit = sim3fit.fit_similarity(p.src, dst, Vs, Vd, **options)
    assert fit.converged, fit.message
    # once each; none on the common call's short path (float64 (N, 3, 3) arrays, the core's own
    # form, and no option: sim3fit._core.fit_common; tests/test_fit_paths.py)
    times = 0 if (not dense and set(options) <= {"method"}) else 1
    assert counted.pop(id(Vs), 0) == times and counted.pop(id(Vd), 0) == times
    # the rest: what a covariance_model returned, each classified when made
    assert set(counted.values()) <= {1} and (len(counted) > 0) == ("covariance_model" in options)


def test_the_other_entries_classify_each_argument_once(counted):
    p = random_problem(5, n=8, noise=0.01, condition=10.0)
    fit = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    counted.clear()
    sim3fit.fit_rotation(p.src, p.dst, p.src_cov, p.dst_cov)
    sim3fit.kcr_bound(p.src, p.src_cov, p.dst_cov, fit.transform)
    fit.apply_with_covariance(p.src, p.src_cov)
    assert counted == {id(p.src_cov): 3, id(p.dst_cov): 2}  # once per call
