"""The Helmert parameters against PROJ itself (pyproj): our PROJ strings run through
pyproj.Transformer.from_pipeline equal Similarity.apply to 1 µm in +exact mode, in both
conventions, directly on ECEF points and through a cart pipeline from geographic coordinates;
the small-angle mode differs by what theory predicts; and PROJ's own test vectors (test/gie)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

import sim3fit
from sim3fit.geodesy import ecef_to_geodetic, geodetic_to_ecef
from sim3fit.geodesy.helmert import ARCSEC, CONVENTIONS, HelmertParameters, parse_proj_helmert

pyproj = pytest.importorskip("pyproj")

UM = 1e-6  # 1 µm


def _for_proj_create(text):
    """proj_create recognises a PROJ string by its start, 'proj=' without blanks around '='
    (after that it takes them, as gie files write them)."""
    return re.sub(r"^\s*\+?proj\s*=\s*", "proj=", text)


def _proj(text, X, inverse=False, t=None):
    tr = pyproj.Transformer.from_pipeline(_for_proj_create(text))
    args = [X[:, 0], X[:, 1], X[:, 2]] + ([np.full(len(X), t)] if t is not None else [])
    out = tr.transform(*args, direction="INVERSE" if inverse else "FORWARD")
    return np.array(out[:3]).T


def _stations(n=60, seed=7):
    """Points all over the Earth's surface (poles and the equator included), ECEF metres."""
    rng = np.random.default_rng(seed)
    lat = np.degrees(np.arcsin(rng.uniform(-1, 1, n)))
    lat[:3] = [90.0, -90.0, 0.0]
    return geodetic_to_ecef(lat, rng.uniform(-180, 180, n), rng.uniform(-100, 3000, n))


ROTATIONS = {"20 arcsec": (20.0, -14.0, 9.0), "1 degree": (3600.0, -2100.0, 1300.0)}


@pytest.mark.parametrize("convention", CONVENTIONS)
@pytest.mark.parametrize("rotation", list(ROTATIONS))
@pytest.mark.parametrize("ppm", [10.0, -10.0])
def test_exact_mode_equals_similarity_through_pyproj(convention, rotation, ppm):
    T = sim3fit.Similarity.from_rotvec(np.array(ROTATIONS[rotation]) * ARCSEC, [120.5, -80.25, 95.125],
                                       1 + ppm * 1e-6)
    p = T.to_helmert(convention=convention, exact=True)
    text = p.to_proj()
    assert "+exact" in text and f"+convention={convention}" in text
    X = _stations()
    assert np.abs(_proj(text, X) - T.apply(X)).max() <= UM
    assert np.abs(_proj(text, X, inverse=True) - T.inverse().apply(X)).max() <= UM
    # the string reads back as the same parameters, bit for bit
    assert parse_proj_helmert(text) == p


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_cart_pipeline_from_geographic_coordinates(convention):
    T = sim3fit.Similarity.from_rotvec(np.array(ROTATIONS["20 arcsec"]) * ARCSEC, [120.5, -80.25, 95.125],
                                       1 - 10e-6)
    text = T.to_helmert(convention=convention, exact=True).to_proj(ellps="GRS80")
    assert text.startswith("+proj=pipeline +step +proj=cart +ellps=GRS80 +step +proj=helmert")
    rng = np.random.default_rng(3)
    lat, lon, h = rng.uniform(-85, 85, 40), rng.uniform(-180, 180, 40), rng.uniform(0, 2000, 40)
    # our geodetic -> ECEF is PROJ's cart
    X = geodetic_to_ecef(lat, lon, h)
    cart = pyproj.Transformer.from_pipeline("+proj=cart +ellps=GRS80")
    assert np.abs(np.array(cart.transform(lon, lat, h)).T - X).max() <= 1e-9
    # geographic in, geographic out: the same points as the similarity on ECEF
    lon2, lat2, h2 = pyproj.Transformer.from_pipeline(text).transform(lon, lat, h)
    assert np.abs(geodetic_to_ecef(lat2, lon2, h2) - T.apply(X)).max() <= UM
    # and our ECEF -> geodetic agrees with PROJ's inverse cart
    la, lo, hh = ecef_to_geodetic(T.apply(X))
    np.testing.assert_allclose(la, lat2, rtol=0, atol=1e-11)
    np.testing.assert_allclose(lo, lon2, rtol=0, atol=1e-11)
    np.testing.assert_allclose(hh, h2, rtol=0, atol=1e-6)
    assert parse_proj_helmert(text) == T.to_helmert(convention=convention, exact=True)


@pytest.mark.parametrize("convention", CONVENTIONS)
@pytest.mark.parametrize("exact", [True, False])
def test_inverted_step_is_read_as_its_forward_equivalent(convention, exact):
    p = HelmertParameters(-81.07, -89.36, -115.75, 4.8, -2.4, 6.1, -5.4, convention, exact)
    text = p.to_proj().replace("+proj=helmert", "+proj=helmert +inv")
    X = _stations(20)
    assert np.abs(_proj(text, X) - parse_proj_helmert(text).apply(X)).max() <= UM
    piped = f"+proj=pipeline +step +inv {p.to_proj()}"
    assert np.abs(_proj(piped, X) - parse_proj_helmert(piped).apply(X)).max() <= UM


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_small_angle_mode_differs_as_predicted(convention):
    """PROJ's small-angle matrix M = I ± [r]× against the rotation, at 20″ and 1 arc-minute.

    For the small-angle set of a rotation R (r = tan θ · n) M = R·P with P = I + (√(1 + tan²θ) − 1)
    (I − n nᵀ): PROJ's point is off by scale·R·(P − I)·X, of length ≈ θ²·|X⊥|/2: 3.0 cm at 20″
    for a point at the Earth's radius perpendicular to the axis."""
    X = _stations(40)
    for arcsec, expected_cm in ((20.0, 2.99), (60.0, 26.95)):
        axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
        theta = arcsec * ARCSEC
        T = sim3fit.Similarity.from_rotvec(theta * axis, [120.5, -80.25, 95.125], 1 + 4e-6)
        small = T.to_helmert(convention=convention, exact=False)
        assert "+exact" not in small.to_proj()
        diff = _proj(small.to_proj(), X) - T.apply(X)
        X_perp = X - np.outer(X @ axis, axis)
        predicted = T.s * (math.sqrt(1 + math.tan(theta) ** 2) - 1) * (X_perp @ T.R.T)
        assert np.abs(diff - predicted).max() <= UM
        # the size: ½θ²|X⊥| (to the factor s·(1 + 5θ²/12) = 1 + 4e-6), e.g. 3.0 cm at 20″ for
        # |X⊥| = the Earth's mean radius
        np.testing.assert_allclose(np.linalg.norm(diff, axis=1),
                                   0.5 * theta ** 2 * np.linalg.norm(X_perp, axis=1), rtol=1e-5)
        assert round(100 * 0.5 * theta ** 2 * 6.371e6, 2) == expected_cm


def test_same_numbers_with_and_without_exact_differ_at_second_order():
    """The same rx, ry, rz read with and without +exact: M_exact − M_small is, to second order,
    ½K² + ½([A, B] + [A, C] + [B, C]) (K = [r]×, A, B, C the three axis terms; BCH), so the
    points differ by that times scale·X — a few cm at 20″ — to O(θ³·|X|) ≈ 10⁻⁵ m."""
    r_arcsec = (20.0, -15.0, 12.0)
    X = _stations(40)
    for convention in CONVENTIONS:
        p = HelmertParameters(10.0, -5.0, 3.0, *r_arcsec, 2.0, convention, False)
        q = HelmertParameters(10.0, -5.0, 3.0, *r_arcsec, 2.0, convention, True)
        diff = _proj(q.to_proj(), X) - _proj(p.to_proj(), X)
        r = np.array(r_arcsec) * ARCSEC
        A, B, C = (np.array(_skew_axis(k, r[k])) for k in range(3))
        K = A + B + C
        second = 0.5 * K @ K + 0.5 * (A @ B - B @ A + A @ C - C @ A + B @ C - C @ B)
        if convention == "coordinate_frame":
            second = second.T
        predicted = p.scale * X @ second.T
        assert 0.03 < np.linalg.norm(diff, axis=1).max() < 0.1
        assert np.abs(diff - predicted).max() < 5e-5


def _skew_axis(k, angle):
    v = np.zeros(3)
    v[k] = angle
    return [[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]


# --- PROJ's own test vectors ------------------------------------------------------------------
# Numbers reproduced from PROJ's test suite (github.com/OSGeo/PROJ, commit 52da98b):
# test/gie/more_builtins.gie, section "A number of tests from PJ_helmert.c", and test/gie/GDA.gie.
# Each case: PROJ string, input, expected output, PROJ's tolerance [m], epoch.

GIE = [
    # more_builtins.gie: Lotti Jivall, "Simplified transformations from ITRF2008/IGS08 to ETRS89
    # for maritime applications" (small-angle, coordinate frame), tolerance 1 um
    ("proj=helmert convention=coordinate_frame x=0.67678 y=0.65495 z=-0.52827 "
     "rx=-0.022742 ry=0.012667 rz=0.022704 s=-0.01070",
     (3565285.00000000, 855949.00000000, 5201383.00000000),
     (3565285.41342351, 855948.67986759, 5201382.72939791), 1e-6, None),
    # more_builtins.gie: ED50 -> ETRS89 by KMStrans2 (exact, coordinate frame), tolerance 1 um
    ("proj=helmert exact convention=coordinate_frame x=-081.0703 rx=-0.48488 "
     "y=-089.3603 ry=-0.02436 z=-115.7526 rz=-0.41321 s=-0.540645",
     (3494994.30120000, 1056601.97250000, 5212382.16660000),
     (3494909.84026368, 1056506.78938633, 5212265.66699761), 1e-6, None),
    # more_builtins.gie: Onsala, ITRF2000 -> ITRF93 at 2017.0 (15 parameters), tolerance 0.03 mm
    ("proj=helmert convention=position_vector x = 0.0127 dx = -0.0029 rx = -0.00039 drx = -0.00011 "
     "y = 0.0065 dy = -0.0002 ry = 0.00080 dry = -0.00019 z = -0.0209 dz = -0.0006 rz = -0.00114 "
     "drz = 0.00007 s = 0.00195 ds = 0.00001 t_epoch = 1988.0",
     (3370658.37800, 711877.31400, 5349787.08600),
     (3370658.18890, 711877.42370, 5349787.12430), 0.03e-3, 2017.0),
    # more_builtins.gie: the same at 2018.0 (the 4D test), tolerance 0.1 mm
    ("proj=helmert convention=position_vector x = 0.01270 dx =-0.0029 rx =-0.00039 drx =-0.00011 "
     "y = 0.00650 dy =-0.0002 ry = 0.00080 dry =-0.00019 z =-0.0209 dz =-0.0006 rz =-0.00114 "
     "drz = 0.00007 s = 0.00195 ds = 0.00001 t_epoch=1988.0",
     (3370658.378, 711877.314, 5349787.086),
     (3370658.18087, 711877.42750, 5349787.12648), 0.1e-3, 2018.0),
    # more_builtins.gie: PROJ#2333 (rates without rotations), tolerance 0.1 mm
    ("+proj=helmert +x=-0.0019 +y=-0.0017 +z=-0.0105 +s=0.00134 +dx=0.0001 +dy=0.0001 +dz=-0.0018 "
     "+ds=0.00008 +t_epoch=2000.0 +convention=position_vector",
     (3513638.1938, 778956.4525, 5248216.4690),
     (3513638.1999, 778956.4533, 5248216.4535), 0.1e-3, 2008.75),
    # GDA.gie: GDA94 -> GDA2020, "just the Helmert transformation", tolerance 75 um
    ("proj=helmert convention=coordinate_frame x = 0.06155 rx = -0.0394924 y = -0.01087 "
     "ry = -0.0327221 z = -0.04019 rz = -0.0328979 s = -0.009994",
     (-4052051.7643, 4212836.2017, -2545106.0245),
     (-4052052.7379, 4212835.9897, -2545104.5898), 75e-6, None),
    # GDA.gie: ITRF2014@2018 -> GDA2020, rotation rates only (exact), tolerance 40 um
    ("proj = helmert exact convention=coordinate_frame x = 0 rx = 0 dx = 0 drx = 0.00150379 "
     "y = 0 ry = 0 dy = 0 dry = 0.00118346 z = 0 rz = 0 dz = 0 drz = 0.00120716 s = 0 ds = 0 "
     "t_epoch=2020.0",
     (-4052052.6588, 4212835.9938, -2545104.6946),
     (-4052052.7373, 4212835.9835, -2545104.5867), 40e-6, 2018.0),
]


@pytest.mark.parametrize("text,accept,expect,tolerance,epoch", GIE)
def test_proj_test_suite_vectors(text, accept, expect, tolerance, epoch):
    p = parse_proj_helmert(text, epoch=epoch)
    assert np.abs(p.apply(np.array([accept])) - np.array([expect])).max() <= tolerance
    # and the same through pyproj, with the epoch as the 4th coordinate
    proj = _proj(text, np.array([accept]), t=epoch if epoch is not None else None)
    assert np.abs(p.apply(np.array([accept])) - proj).max() <= 1e-8
    # a static set written back by to_proj runs the same in PROJ
    assert np.abs(_proj(p.to_proj(), np.array([accept])) - proj).max() <= 1e-8


def test_proj_test_suite_pipeline_from_geographic():
    """GDA.gie, "All the way from geographic-to-cartesian-and-back-to-geographic": Alice Springs
    GDA94 (133.88551329, −23.67012389, 603.3466) -> GDA2020 (133.8855216, −23.67011014, 603.2489),
    tolerance 2 mm; the gie text as PROJ reads it (spaces around '=', ';', no '+')."""
    text = ("proj = pipeline ellps=GRS80; step proj = cart; step proj = helmert "
            "convention=coordinate_frame x  =  0.06155;   rx = -0.0394924; y  = -0.01087;   "
            "ry = -0.0327221; z  = -0.04019;   rz = -0.0328979;  s = -0.009994; step proj = cart inv;")
    p = parse_proj_helmert(text)
    X = geodetic_to_ecef(-23.67012389, 133.88551329, 603.3466)
    lat, lon, h = ecef_to_geodetic(p.apply(X))
    expected = geodetic_to_ecef(-23.67011014, 133.8855216, 603.2489)
    assert np.linalg.norm(geodetic_to_ecef(lat, lon, h) - expected) <= 2e-3
    lon2, lat2, h2 = pyproj.Transformer.from_pipeline(_for_proj_create(text)).transform(
        133.88551329, -23.67012389, 603.3466)
    assert np.linalg.norm(geodetic_to_ecef(lat2, lon2, h2) - geodetic_to_ecef(lat, lon, h)) <= 1e-8


@pytest.mark.parametrize("text", ["proj=helmert rx=1", "proj=helmert rx=1 convention=foo",
                                  "proj=helmert rx=1 convention=1", "proj=helmert transpose"])
def test_proj_test_suite_failures_fail_here_too(text):
    # more_builtins.gie, "Test error cases of helmert": PROJ refuses these, and so do we
    with pytest.raises(pyproj.exceptions.ProjError):
        pyproj.Transformer.from_pipeline(text)
    with pytest.raises(ValueError):
        parse_proj_helmert(text)
