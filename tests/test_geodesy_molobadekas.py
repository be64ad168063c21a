"""Molodensky–Badekas: the similarity referred to a point P, X_B = T_P + P + scale·M·(X_A − P).

Against PROJ itself (pyproj): our +proj=molobadekas strings apply as Similarity.apply to 1 µm in
+exact mode in both conventions (forward, +inv, through a cart pipeline), the small-angle mode as
HelmertParameters.apply predicts, PROJ's own test vector (test/gie/more_builtins.gie, La Canoa →
REGVEN) and its error case; the decorrelation of T_P from the rotation on Table 1's GPS data; the
parser's corpus (tests/corpus/proj/mb_*) and fuzzing. (The Jacobian of T_P against central
differences is tests/test_helmert.py::test_jacobian_against_central_differences.)"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import sim3fit
from sim3fit.geodesy import geodetic_to_ecef
from sim3fit.geodesy.helmert import ARCSEC, CONVENTIONS, HelmertParameters, parse_proj_helmert

CORPUS = Path(__file__).parent / "corpus" / "proj"
UM = 1e-6
ISTANBUL_P = (4233367.564, 2308135.011, 4161278.32)  # the centroid of Table 1's stations, to 1 mm

# file -> (tx, ty, tz, rx, ry, rz, s, convention, exact, (px, py, pz))
VALID = {
    "mb_ok_gie_subset.txt": (-270.933, 0, 0, -5.266, 0, 0, 0, "coordinate_frame", False, (2464351.59, 0, 0)),
    # PROJ's own example (docs molobadekas.rst, test/gie/more_builtins.gie; EPSG 1771), on three lines
    "mb_ok_la_canoa_regven.txt": (-270.933, 115.599, -360.226, -5.266, -1.238, 2.381, -5.109, "coordinate_frame",
                                  False, (2464351.59, -5783466.61, 974809.81)),
    "mb_ok_translation_only.txt": (0.01, 0, 0, 0, 0, 0, 0, "position_vector", False, ISTANBUL_P),
    "mb_ok_pipeline_cart.txt": (0.01, 0.008, 0.006, -0.09, 8.5, -5.9, 8.5, "position_vector", True, ISTANBUL_P),
}
INVALID = {
    "mb_convention_bare_flag.txt": r"^molobadekas: convention needs a value \(\+convention=position_vector or "
                                   r"\+convention=coordinate_frame\), got a bare \+convention$",
    "mb_missing_convention_bare.txt": r"^molobadekas: convention= is missing; PROJ's molobadekas requires "
                                      r"\+convention=position_vector or \+convention=coordinate_frame, even without rotations$",
    "mb_missing_convention_no_rotation.txt": r"^molobadekas: convention= is missing",
    "mb_invalid_convention.txt": r"^molobadekas: convention must be position_vector or coordinate_frame, got "
                                 r"'position-vector'$",
    "mb_rate.txt": r"^molobadekas: dx is a rate of the time-dependent helmert; PROJ's molobadekas has no "
                   r"time-dependent form \(it reads no rates and would ignore this one\)$",
    "mb_t_epoch.txt": r"^molobadekas: t_epoch is the reference epoch of the time-dependent helmert",
    "mb_px_in_helmert.txt": r"^helmert: px is a coordinate of the reference point of proj=molobadekas; proj=helmert "
                            r"has none \(PROJ ignores it there\): for the Molodensky–Badekas form use \+proj=molobadekas$",
    "mb_px_decimal_comma.txt": r"^molobadekas: px='6378137,5' is not a number$",
    "mb_px_twice.txt": r"^molobadekas: px is given twice \(PROJ would silently use the first\)$",
    "mb_py_huge.txt": r"^molobadekas: py=1e999 is beyond float64's range$",
    "mb_pz_empty.txt": r"^molobadekas: pz needs a numeric value \(pz=\.\.\.\), got none$",
    "mb_theta.txt": r"^molobadekas: unknown key 'theta'; known keys: proj, x, y, z, rx, ry, rz, s, px, py, pz, "
                    r"convention, exact, inv$",
    "mb_towgs84.txt": r"^molobadekas: towgs84 is not read by PROJ's molobadekas",
    "mb_scale_collapses.txt": r"^molobadekas: s = -1000000.0 ppm makes the scale factor 1 \+ s·1e-6 <= 0 \(PROJ's "
                              r"molobadekas does not check it",
    "mb_pipeline_helmert_and_molobadekas.txt": r"^pipeline: expected exactly one helmert \(or molobadekas\) step, "
                                               r"found 2$",
    "mb_pipeline_cart_after_forward.txt": r"^pipeline step 2 \(proj=cart\): the cart step before the helmert step "
                                          r"must be forward and the one after it inverse",
}


def _read(name):
    return (CORPUS / name).read_text(encoding="utf-8")


def test_corpus_is_fully_described():
    files = {p.name for p in CORPUS.iterdir() if p.name.startswith("mb_")}
    assert files == set(VALID) | set(INVALID) | {"mb_ok_inverted_exact.txt"}


@pytest.mark.parametrize("name", sorted(VALID))
def test_valid_corpus_files(name):
    p = parse_proj_helmert(_read(name))
    want = VALID[name]
    assert p.values == tuple(float(v) for v in want[:7])
    assert (p.convention, p.exact) == want[7:9]
    assert p.reference_point == tuple(float(v) for v in want[9])
    assert parse_proj_helmert(p.to_proj()) == p
    assert p.to_proj().startswith("+proj=molobadekas ")


def test_inverted_corpus_file_inverts_about_the_same_point():
    p = parse_proj_helmert(_read("mb_ok_inverted_exact.txt"))
    forward = HelmertParameters(1.5, -2, 0.25, 3, -4, 5, 6, "position_vector", True, ISTANBUL_P)
    assert p.reference_point == ISTANBUL_P
    X = _stations(10)
    np.testing.assert_allclose(forward.apply(p.apply(X)), X, rtol=0, atol=1e-8)


@pytest.mark.parametrize("name", sorted(INVALID))
def test_invalid_corpus_files(name):
    with pytest.raises(ValueError, match=INVALID[name]) as info:
        parse_proj_helmert(_read(name))
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("value", ["(1, 2)", "abc", [1, 2, math.nan], [1, 2, 3, 4], [[1, 2, 3]]])
def test_reference_point_must_be_three_finite_numbers(value):
    with pytest.raises(ValueError, match=r"^reference_point must be None or 3 finite numbers \(px, py, pz\) \[m\], got"):
        HelmertParameters(0, 0, 0, 0, 0, 0, 0, "position_vector", True, value)
    with pytest.raises(ValueError, match="^reference_point must be"):
        sim3fit.Similarity(np.eye(3), np.zeros(3)).to_helmert(convention="position_vector", exact=True,
                                                              reference_point=value)


# --- the transformation and its parameters -----------------------------------------------------

def _stations(n=40, seed=11, near=None):
    """ECEF points: all over the Earth, or (near=(lat, lon)) within ~100 km of a place."""
    rng = np.random.default_rng(seed)
    if near is None:
        lat, lon = np.degrees(np.arcsin(rng.uniform(-1, 1, n))), rng.uniform(-180, 180, n)
    else:
        lat, lon = near[0] + rng.uniform(-1, 1, n), near[1] + rng.uniform(-1, 1, n)
    return geodetic_to_ecef(lat, lon, rng.uniform(0, 2000, n))


def _similarity(arcsec=(20.0, -14.0, 9.0), t=(120.5, -80.25, 95.125), ppm=8.0):
    return sim3fit.Similarity.from_rotvec(np.array(arcsec) * ARCSEC, t, 1 + ppm * 1e-6)


def test_translation_about_a_point_is_t_plus_sRP_minus_P():
    T = _similarity()
    P = np.array(ISTANBUL_P)
    p = T.to_helmert(convention="position_vector", exact=True, reference_point=P)
    np.testing.assert_allclose(p.translation, T.t + T.s * T.R @ P - P, rtol=0, atol=1e-9)
    geocentric = T.to_helmert(convention="position_vector", exact=True)
    assert p.rotation_arcsec.tolist() == geocentric.rotation_arcsec.tolist() and p.s == geocentric.s
    X = _stations()
    np.testing.assert_allclose(p.apply(X), T.apply(X), rtol=0, atol=1e-8)
    back = p.to_similarity()
    np.testing.assert_allclose(back.t, T.t, rtol=0, atol=1e-8)
    np.testing.assert_allclose(back.R, T.R, rtol=0, atol=1e-15)


pyproj = pytest.importorskip("pyproj")


def _proj(text, X, inverse=False):
    tr = pyproj.Transformer.from_pipeline(re.sub(r"^\s*\+?proj\s*=\s*", "proj=", text))
    return np.array(tr.transform(*X.T, direction="INVERSE" if inverse else "FORWARD")).T


@pytest.mark.parametrize("convention", CONVENTIONS)
@pytest.mark.parametrize("arcsec", [(20.0, -14.0, 9.0), (3600.0, -2100.0, 1300.0)])
def test_exact_mode_equals_similarity_through_pyproj(convention, arcsec):
    T = _similarity(arcsec)
    X = _stations()
    for P in (ISTANBUL_P, (-4052051.7643, 4212836.2017, -2545106.0245)):
        p = T.to_helmert(convention=convention, exact=True, reference_point=P)
        text = p.to_proj()
        assert text.startswith("+proj=molobadekas ") and "+px=" in text and text.endswith(" +exact")
        assert np.abs(_proj(text, X) - T.apply(X)).max() <= UM
        assert np.abs(_proj(text, X, inverse=True) - T.inverse().apply(X)).max() <= UM
        inverted = text.replace("+proj=molobadekas", "+proj=molobadekas +inv")
        assert np.abs(_proj(inverted, X) - parse_proj_helmert(inverted).apply(X)).max() <= UM
        assert parse_proj_helmert(text) == p
        # the same transformation as the geocentric helmert string
        geocentric = T.to_helmert(convention=convention, exact=True).to_proj()
        assert np.abs(_proj(text, X) - _proj(geocentric, X)).max() <= UM


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_small_angle_mode_applies_as_proj_and_differs_from_the_similarity_by_theta_squared(convention):
    """PROJ's small-angle matrix about P: off the paired rotation by scale·R·(P_stretch − I)·(X − P),
    θ²·|(X − P)⊥|/2 — micrometres for a network around P, where the geocentric form is off by cm."""
    theta = 20.0 * ARCSEC
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    T = sim3fit.Similarity.from_rotvec(theta * axis, [120.5, -80.25, 95.125], 1 + 4e-6)
    X = _stations(near=(41.0, 28.6))
    P = X.mean(axis=0)
    small = T.to_helmert(convention=convention, exact=False, reference_point=P)
    assert "+exact" not in small.to_proj()
    proj = _proj(small.to_proj(), X)
    assert np.abs(proj - small.apply(X)).max() <= UM
    d = X - P
    d_perp = d - np.outer(d @ axis, axis)
    predicted = T.s * (math.sqrt(1 + math.tan(theta) ** 2) - 1) * (d_perp @ T.R.T)
    assert np.abs(proj - T.apply(X) - predicted).max() <= UM
    assert np.abs(proj - T.apply(X)).max() < 0.5e-3  # ≤ 0.5 mm within ~100 km of P
    geocentric = _proj(T.to_helmert(convention=convention, exact=False).to_proj(), X)
    assert np.abs(geocentric - T.apply(X)).max() > 0.01  # ≥ 1 cm about the geocentre
    # the round trip through the small-angle set is exact (the polar pairing keeps T and scale)
    back = small.to_similarity(orthonormalize=True)
    np.testing.assert_allclose(back.t, T.t, rtol=0, atol=1e-8)
    np.testing.assert_allclose(back.R, T.R, rtol=0, atol=1e-15)


def test_cart_pipeline_from_geographic_coordinates():
    T = _similarity()
    p = T.to_helmert(convention="coordinate_frame", exact=True, reference_point=ISTANBUL_P)
    text = p.to_proj(ellps="GRS80")
    assert text.startswith("+proj=pipeline +step +proj=cart +ellps=GRS80 +step +proj=molobadekas ")
    rng = np.random.default_rng(5)
    lat, lon, h = rng.uniform(-85, 85, 30), rng.uniform(-180, 180, 30), rng.uniform(0, 2000, 30)
    lon2, lat2, h2 = pyproj.Transformer.from_pipeline(text).transform(lon, lat, h)
    assert np.abs(geodetic_to_ecef(lat2, lon2, h2) - T.apply(geodetic_to_ecef(lat, lon, h))).max() <= UM
    assert parse_proj_helmert(text) == p


def test_proj_test_suite_vector_la_canoa_to_regven():
    """test/gie/more_builtins.gie, "Molodensky-Badekas from IOGP Guidance 7.2, Transformation from
    La Canoa to REGVEN": accept 2550408.96 -5749912.26 1054891.11, expect 2550138.45 -5749799.87
    1054530.82, tolerance 1 cm, and the round trip."""
    p = parse_proj_helmert(_read("mb_ok_la_canoa_regven.txt"))
    accept = np.array([[2550408.96, -5749912.26, 1054891.11]])
    expect = np.array([[2550138.45, -5749799.87, 1054530.82]])
    assert np.abs(p.apply(accept) - expect).max() <= 0.01
    text = _read("mb_ok_la_canoa_regven.txt")
    assert np.abs(_proj(text, accept) - p.apply(accept)).max() <= UM
    # +inv as PROJ computes it, Mᵀ·(X − P − T)/scale + P: in small-angle mode Mᵀ is not M⁻¹, so the
    # round trip is off at second order (0.08 mm here), within gie's 1 cm
    back = p.inverse().apply(p.apply(accept))
    assert np.abs(back - _proj(text, _proj(text, accept), inverse=True)).max() <= UM
    assert 1e-5 < np.abs(back - accept).max() <= 0.01


def test_proj_test_suite_failure_fails_here_too():
    """more_builtins.gie: 'operation proj=molobadekas / expect failure errno invalid_op_missing_arg'."""
    with pytest.raises(pyproj.exceptions.ProjError):
        pyproj.Transformer.from_pipeline("proj=molobadekas")
    with pytest.raises(pyproj.exceptions.ProjError):  # no rotation, still no convention
        pyproj.Transformer.from_pipeline("proj=molobadekas x=1 px=6378137")
    with pytest.raises(ValueError, match="convention= is missing"):
        parse_proj_helmert("proj=molobadekas")


# --- uncertainties -------------------------------------------------------------------------------

# (the Jacobian with a reference point against central differences: tests/test_helmert.py)


def _table1_fit():
    from sim3fit.experiments.reproduce import gps_data
    from sim3fit.io import match_points

    src, src_cov, dst, dst_cov, ids, _ = match_points(*gps_data())
    return src, sim3fit.fit_similarity(src, dst, src_cov, dst_cov)


def test_translation_about_the_centroid_is_nearly_uncorrelated_with_the_rotation_on_table1():
    """Table 1: about the geocentre t is 97–185 m uncertain and 0.57–0.97 correlated with the
    rotation; about the stations' centroid T_P is 4–6 mm uncertain and at most 0.28 correlated
    (docs/geodesy.md). The rotation and scale and their errors are the same in both forms."""
    src, fit = _table1_fit()
    geo = fit.helmert(convention="position_vector", exact=True)
    mb = fit.helmert(convention="position_vector", exact=True, reference_point=np.round(src.mean(axis=0), 3))
    assert mb.parameters.reference_point == ISTANBUL_P
    rot = slice(3, 6)
    assert np.abs(geo.correlation[0:3, rot]).max() > 0.96
    assert np.abs(geo.correlation[0:3, rot]).min() > 0.02
    assert np.abs(mb.correlation[0:3, rot]).max() < 0.3
    np.testing.assert_allclose(geo.std_errors[0:3], [135815.4, 185076.5, 97299.2], rtol=1e-6)  # mm
    np.testing.assert_allclose(mb.std_errors[0:3], [6.199, 3.772, 5.470], atol=1e-3)  # mm
    np.testing.assert_allclose(mb.std_errors[3:], geo.std_errors[3:], rtol=1e-12)
    np.testing.assert_allclose(mb.covariance[3:, 3:], geo.covariance[3:, 3:], rtol=1e-12)
    # the same similarity
    np.testing.assert_allclose(mb.parameters.to_similarity().t, fit.t, rtol=0, atol=1e-7)
    text = str(mb)
    assert text.startswith("Molodensky–Badekas parameters (position_vector, exact) about P = (4233367.5640, "
                           "2308135.0110, 4161278.3200) m, a-posteriori standard errors:")
    assert text.splitlines()[-1].startswith("+proj=molobadekas ")


def test_with_equal_isotropic_weights_the_centroid_decorrelates_exactly():
    rng = np.random.default_rng(8)
    src = _stations(10, near=(41.0, 28.6))
    dst = _similarity((2.0, -1.0, 3.0), (0.5, 0.2, -0.1), 2.0).apply(src) + 0.005 * rng.normal(size=src.shape)
    fit = sim3fit.fit_similarity(src, dst, 1e-5, 1e-5)
    mb = fit.helmert(convention="coordinate_frame", exact=True, reference_point=src.mean(axis=0))
    assert np.abs(mb.correlation[0:3, 3:]).max() < 1e-9  # T_P against rotations and scale
    geo = fit.helmert(convention="coordinate_frame", exact=True)
    assert np.abs(geo.correlation[0:3, 3:6]).max() > 0.9


# --- fuzzing ---------------------------------------------------------------------------------------

HEADS = ["+proj=molobadekas", "+proj=molobadekas +convention=position_vector",
         "proj=molobadekas convention=coordinate_frame exact",
         "+proj=pipeline +step +proj=cart +ellps=GRS80 +step +proj=molobadekas +convention=coordinate_frame",
         "+proj=pipeline +step +inv +proj=molobadekas +convention=position_vector"]
KEYS = ["x", "y", "z", "rx", "ry", "rz", "s", "px", "py", "pz", "dx", "t_epoch", "exact", "inv", "convention",
        "step", "theta", ""]
VALUES = st.one_of(st.none(), st.floats(allow_nan=False, allow_infinity=False).map(repr),
                   st.floats(-1e7, 1e7).map(lambda v: f"{v:.9g}"),
                   st.sampled_from(["", "nan", "1e999", "-1e6", "1,5", "t", "position_vector", "molobadekas"]),
                   st.text(max_size=4))


@st.composite
def molobadekas_texts(draw):
    tokens = [draw(st.sampled_from(HEADS))]
    for _ in range(draw(st.integers(0, 10))):
        key, value = draw(st.sampled_from(KEYS)), draw(VALUES)
        tokens.append(f"+{key}" if value is None else f"+{key}={value}")
    if tokens[0].startswith("+proj=pipeline") and draw(st.booleans()):
        tokens.append("+step +inv +proj=cart +ellps=GRS80")
    return " ".join(tokens)


@settings(max_examples=200, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(molobadekas_texts())
def test_any_molobadekas_text_gives_parameters_or_a_value_error(text):
    try:
        p = parse_proj_helmert(text)
    except ValueError as exc:
        assert str(exc) and "\n" not in str(exc)
        return
    assert p.reference_point is not None and all(math.isfinite(v) for v in p.reference_point)
    assert parse_proj_helmert(p.to_proj()) == p


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.floats(-1e3, 1e3), min_size=7, max_size=7),
       st.lists(st.floats(-7e6, 7e6), min_size=3, max_size=3),
       st.sampled_from(CONVENTIONS), st.booleans(), st.booleans())
def test_fuzzed_parameters_apply_as_pyproj(values, point, convention, exact, inverse):
    """Random sets (translations to 1 km, rotations to 1000″, scales to 1000 ppm, P anywhere within
    7000 km of the geocentre): parse(to_proj()) applies as PROJ applies the same string."""
    p = HelmertParameters(*values, convention, exact, point)
    text = p.to_proj()
    if inverse:
        text = text.replace("+proj=molobadekas", "+proj=molobadekas +inv")
    X = np.array([[3565285.0, 855949.0, 5201383.0], [-4052051.7643, 4212836.2017, -2545106.0245]])
    assert np.abs(parse_proj_helmert(text).apply(X) - _proj(text, X)).max() <= 1e-6
