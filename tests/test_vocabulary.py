"""One vocabulary (docs/conventions.md, "Vocabulary"): each deprecated spelling still gives the same
result and warns with the name of its replacement; the package's own calls use none of them."""

from __future__ import annotations

import contextlib
import io
import json
import warnings

import numpy as np
import pytest

import sim3fit
import sim3fit.dask  # noqa: F401 (imported for the representative calls below)
from sim3fit import trajectory as tj
from sim3fit.cli import main
from sim3fit.geodesy.helmert import HelmertParameters, helmert_from_similarity, similarity_from_helmert


def _problem(seed=0, n=12):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(n, 3))
    T = sim3fit.Similarity.from_rotvec(rng.normal(size=3) * 0.3, rng.normal(size=3), 1.3)
    dst = T.apply(src) + 0.01 * rng.normal(size=(n, 3))
    return src, dst, T


def _trajectories(n=30):
    src, dst, _ = _problem(3, n)
    t = np.arange(n, dtype=float)
    return tj.Trajectory(dst, timestamps=t), tj.Trajectory(src, timestamps=t)


def _deprecated(match):
    return pytest.warns(DeprecationWarning, match=match)


# --- the scale switch: parameters= ----------------------------------------------------------------

def test_fix_scale_is_parameters_rigid_wherever_it_is_taken():
    src, dst, T = _problem()
    new = sim3fit.fit_similarity(src, dst, parameters="rigid")
    assert new.parameters == "rigid" and new.fix_scale and new.to_dict()["fix_scale"] is True
    for where, call in (
            ("kcr_bound", lambda **k: sim3fit.kcr_bound(src, 1.0, 1.0, sim3fit.Similarity(T.R, T.t), **k)),
            ("data_snooping", lambda **k: sim3fit.data_snooping(src, dst, **k).fit.R),
            ("fit_similarity_robust_batch", lambda **k: sim3fit.robust.fit_similarity_robust_batch(src[None], dst[None],
                                                                                              **k).R)):
        with _deprecated(rf"^{where}\(fix_scale=\.\.\.\) is deprecated: use parameters='rigid'"):
            old = call(fix_scale=True)
        assert np.array_equal(old, call(parameters="rigid")), where
    with pytest.raises(ValueError, match=r"^fix_scale=False and parameters='rigid' disagree"), _deprecated("fix_scale"):
        sim3fit.fit_similarity(src, dst, fix_scale=False, parameters="rigid")


def test_cli_fit_parameters_and_its_shorthand_rigid(tmp_path):
    src, dst, _ = _problem()
    np.save(tmp_path / "a.npy", src)
    np.save(tmp_path / "b.npy", dst)
    docs = {}
    for flags in (["--rigid"], ["--parameters", "rigid"], ["--parameters", "translation"], []):
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert main(["fit", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "--json", *flags]) == 0
        docs[" ".join(flags)] = json.loads(out.getvalue())
    assert docs["--rigid"] == docs["--parameters rigid"] and docs["--rigid"]["parameters"] == "rigid"
    assert docs["--rigid"]["fix_scale"] is True and docs[""]["parameters"] == "similarity"
    assert docs["--parameters translation"]["parameters"] == "translation"
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert main(["fit", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "--rigid", "--parameters",
                     "similarity"]) == 2
    assert "--rigid is short for --parameters rigid" in err.getvalue()


# --- trajectories: parameters= and rotation_axis=, align=False ------------------------------------

@pytest.mark.parametrize("kind,scale,new", [
    ("sim3", None, dict(parameters="similarity")),
    ("se3", None, dict(parameters="rigid")),
    ("posyaw", None, dict(parameters="rigid", rotation_axis=(0, 0, 1))),
    ("posyaw", True, dict(parameters="similarity", rotation_axis=(0, 0, 1))),
])
@pytest.mark.parametrize("method", ["isotropic", "ml"])
def test_kind_and_scale_are_parameters_and_rotation_axis(kind, scale, new, method):
    ref, est = _trajectories()
    ref = tj.Trajectory(ref.positions, timestamps=ref.timestamps,
                        covariances=np.broadcast_to(1e-4 * np.eye(3), (len(ref), 3, 3)))
    old = {"kind": kind} if scale is None else {"kind": kind, "scale": scale}
    replacement = f"parameters='{new['parameters']}'" + (", rotation_axis=" if "rotation_axis" in new else "")
    with _deprecated(r"^align\(kind=.* is deprecated: use " + replacement.replace("(", r"\(")):
        a = tj.align(ref, est, method=method, **old)
    b = tj.align(ref, est, method=method, **new)
    assert np.array_equal(a.R, b.R) and a.s == b.s and a.parameters == b.parameters
    with _deprecated(r"^evaluate\(kind="):
        ea = tj.evaluate(ref, est, method=method, **old)
    eb = tj.evaluate(ref, est, method=method, **new)
    assert ea.to_dict() == eb.to_dict() and eb.kind == kind and eb.to_dict()["align"] == kind
    assert eb.to_dict()["parameters"] == new["parameters"] and eb.to_dict()["estimator"] == method
    with pytest.raises(ValueError, match=r"disagree|is parameters=|is rotation_axis="), _deprecated("kind"):
        tj.align(ref, est, **old, parameters="rigid" if new["parameters"] == "similarity" else "similarity")


def test_kind_none_is_align_false_and_the_robust_kinds():
    ref, est = _trajectories()
    with _deprecated(r"^evaluate\(kind='none'\) is deprecated: use evaluate\(\.\.\., align=False\)"):
        old = tj.evaluate(ref, est, kind="none")
    new = tj.evaluate(ref, est, align=False)
    assert old.to_dict() == new.to_dict() and new.alignment is None and new.kind == "none"
    with _deprecated(r"^align\(kind='none'\)"):
        assert tj.align(ref, est, kind="none") is None
    with pytest.raises(ValueError, match=r"^align=False aligns nothing"):
        tj.evaluate(ref, est, align=False, parameters="rigid")
    with _deprecated(r"^align_robust\(kind='se3'\) is deprecated: use parameters='rigid'"):
        old = tj.align_robust(ref, est, kind="se3")
    assert np.array_equal(old.R, tj.align_robust(ref, est, parameters="rigid").R)


def test_any_rotation_axis_in_the_closed_form_is_the_ml_fit_of_equal_noise():
    ref, est = _trajectories()
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    truth = sim3fit.Similarity.from_rotvec(0.4 * axis, [1.0, -2.0, 0.5])
    ref = tj.Trajectory(truth.apply(est.positions) + 1e-3 * np.random.default_rng(1).normal(size=(30, 3)))
    est = tj.Trajectory(est.positions)
    # rigid: the identity on both (no covariances) weighs every pose alike, so ML is least squares
    ls = tj.align(ref, est, parameters="rigid", rotation_axis=axis)
    ml = tj.align(ref, est, parameters="rigid", rotation_axis=axis, method="ml")
    np.testing.assert_allclose(ls.R @ axis, axis, atol=1e-12)
    np.testing.assert_allclose(ls.R, ml.R, atol=1e-9)
    np.testing.assert_allclose(ls.t, ml.t, atol=1e-9)
    assert ls.dof == ml.dof == 3 * 30 - 4 and ls.message == "closed form (Procrustes about rotation_axis)"
    assert tj.kind_name("similarity", tuple(axis)) is None


# --- Similarity ⇄ Helmert: to_helmert / to_similarity -------------------------------------------

def test_the_helmert_conversions_say_to_helmert_and_to_similarity():
    _, _, T = _problem()
    p = T.to_helmert(convention="position_vector", exact=True)
    with _deprecated(r"^sim3fit\.helmert\.helmert_from_similarity\(T, \.\.\.\) is deprecated: use T\.to_helmert"):
        assert helmert_from_similarity(T, "position_vector", True) == p
    with _deprecated(r"^sim3fit\.helmert\.similarity_from_helmert\(p\) is deprecated: use p\.to_similarity\(\)"):
        assert similarity_from_helmert(p) == p.to_similarity()
    with _deprecated(r"^Similarity\.from_helmert\(p\) is deprecated: use p\.to_similarity\(\)"):
        assert sim3fit.Similarity.from_helmert(p) == p.to_similarity()
    text = p.to_proj()
    with _deprecated(r"parse_proj_helmert\(text\)\.to_similarity\(\)"):
        assert sim3fit.Similarity.from_helmert(text) == sim3fit.geodesy.helmert.parse_proj_helmert(text).to_similarity()
    assert isinstance(p, HelmertParameters)


# --- the package itself uses none of the deprecated spellings -------------------------------------

def test_representative_calls_issue_no_deprecation_warning():
    src, dst, T = _problem()
    ref, est = _trajectories()
    B = np.stack([src, src + 1.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for p in ("similarity", "rigid"):
            fit = sim3fit.fit_similarity(src, dst, parameters=p)
            fit.to_dict()
            sim3fit.fit_similarity_batch(B, B * 2.0, parameters=p).to_dict()
            sim3fit.fit_similarity_robust(src, dst, parameters=p)
            sim3fit.robust.fit_similarity_robust_batch(B, B * 2.0, parameters=p)
            sim3fit.dask.fit_similarity_batch(B, B * 2.0, parameters=p).compute(scheduler="sync")
            sim3fit.data_snooping(src, dst, parameters=p)
            sim3fit.kcr_bound(src, 1.0, 1.0, sim3fit.Similarity(T.R, T.t), parameters=p)
            for method in ("isotropic", "ml", "robust"):
                tj.evaluate(ref, est, parameters=p, method=method).to_dict()
            tj.evaluate(ref, est, parameters=p, rotation_axis=(0, 0, 1), method="ml")
        tj.evaluate(ref, est, align=False)
        fit = sim3fit.fit_similarity(src, dst, covariance_model=lambda a, b: (np.full(len(a), 1e-4), 1e-4))
        fit.helmert(convention="coordinate_frame", exact=True)
        T.to_helmert(convention="coordinate_frame", exact=False).to_similarity(orthonormalize=True)
        T.to_helmert(convention="position_vector", exact=True, reference_point=src.mean(axis=0)).to_similarity()
