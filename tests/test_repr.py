"""The reprs keep the digits that matter: geodetic scales (1 + ppb), milli-arc-second rotations and
translations at ECEF scale (6e6 m with mm) read back as the same numbers."""

import re

import numpy as np
import pytest

import sim3fit
from sim3fit import Similarity
from sim3fit.problems import random_problem

# the units' sizes written independently of the library's
UNITS = {"deg": np.pi / 180, "arcsec": np.pi / 180 / 3600, "mas": np.pi / 180 / 3600 / 1000}
NUMBER = r"-?(?:[0-9.]+(?:e[-+][0-9]+)?|inf|nan)"
SCALE = rf"(?:1 [-+] {NUMBER}|{NUMBER})"
VECTOR = rf"\[{NUMBER}, {NUMBER}, {NUMBER}\]"


def read_scale(text):
    """'1 + 1.2e-09' or '1 - 3e-07' or a plain number, evaluated as Python would."""
    m = re.fullmatch(rf"1 ([-+]) ({NUMBER})", text)
    if m:
        return 1.0 + float(m[2]) if m[1] == "+" else 1.0 - float(m[2])
    return float(text)


def read_vector(text):
    return np.array([float(x) for x in text.strip("[]").split(", ")])


def field(pattern, text):
    m = re.search(pattern, text)
    assert m, f"{pattern!r} not in {text!r}"
    return m


def parse_similarity(text):
    m = re.fullmatch(rf"Similarity\(s=({SCALE}), t=({VECTOR}), rotvec=({VECTOR}) (deg|arcsec|mas)\)", text)
    assert m, text
    return read_scale(m[1]), read_vector(m[2]), read_vector(m[3]) * UNITS[m[4]], m[4]


def geodetic_similarity(rng):
    """A datum transformation: s = 1 ± a few ppb, rotations of ~1e-8 rad, t ≈ 6e6 m with sub-mm."""
    s = 1.0 + rng.normal() * 1e-9
    rotvec = rng.normal(size=3) * 1e-8
    t = rng.uniform(-6.4e6, 6.4e6, size=3) + rng.normal(size=3) * 1e-4
    return Similarity.from_rotvec(rotvec, t, s)


def test_similarity_repr_of_a_datum_transformation():
    T = Similarity.from_rotvec([1e-8, -2e-8, 5e-9], [6378137.0012, -1234567.125, 0.002], 1 + 1e-9)
    text = repr(T)
    assert text.startswith("Similarity(s=1 + 1e-09, t=[6378137.0012, -1234567.125, 0.002], rotvec=[")
    assert text.endswith(" mas)")
    s, t, w, unit = parse_similarity(text)
    assert s == T.s and s - 1.0 == T.s - 1.0  # the ppb, bit for bit
    np.testing.assert_array_equal(t, T.t)  # the mm (and the rest) at 6e6 m
    np.testing.assert_allclose(w, T.rotvec, rtol=1e-15, atol=0)
    np.testing.assert_allclose(Similarity.from_rotvec(w, t, s).R, T.R, rtol=0, atol=2e-16)


def test_similarity_repr_round_trips_random_geodetic_transformations():
    rng = np.random.default_rng(3)
    for _ in range(200):
        T = geodetic_similarity(rng)
        s, t, w, unit = parse_similarity(repr(T))
        assert s == T.s
        np.testing.assert_array_equal(t, T.t)
        np.testing.assert_allclose(w, T.rotvec, rtol=1e-15, atol=0)
        assert unit == "mas"


@pytest.mark.parametrize("s, text", [(1.0, "1"), (1 + 1e-9, "1 + 1e-09"), (1 - 1e-9, "1 - 1e-09"),
                                     (1 + 1.234e-9, "1 + 1.234e-09"), (1 + 3e-6, "1 + 3e-06"),
                                     (1 - 2.5e-7, "1 - 2.5e-07"), (1.0005, "1 + 0.0005"),
                                     (1.5, "1.5"), (0.3048, "0.3048"), (1e-3, "0.001"), (2e6, "2e+06"),
                                     (1 / 3, "0.3333333333333333")])
def test_scale_is_printed_so_that_s_minus_1_keeps_its_digits(s, text):
    printed = re.search(rf"s=({SCALE}), ", repr(Similarity(np.eye(3), np.zeros(3), s)))[1]
    assert printed == text
    assert read_scale(printed) == s


@pytest.mark.parametrize("angle, unit", [(0.0, "deg"), (1e-14, "mas"), (1e-8, "mas"), (4.9e-6, "arcsec"),
                                         (1e-4, "arcsec"), (0.0175, "deg"), (0.5, "deg"), (np.pi - 1e-9, "deg")])
def test_angle_unit_keeps_the_digits_of_small_rotations(angle, unit):
    T = Similarity.from_rotvec([0.0, 0.0, angle], np.zeros(3))
    s, t, w, printed_unit = parse_similarity(repr(T))
    assert printed_unit == unit
    np.testing.assert_allclose(w, T.rotvec, rtol=1e-15, atol=0)


def test_extreme_values_and_placeholders():
    T = Similarity(np.eye(3), [-0.0, 1e300, -1e-300])
    assert "t=[-0, 1e+300, -1e-300]" in repr(T)
    # a problem the batch could not fit: placeholders, cost inf
    b = sim3fit.fit_similarity_batch(np.zeros((1, 5, 3)), np.zeros((1, 5, 3)))
    assert repr(b[0]).startswith("SimilarityFit(method='ml', s=1, t=[0, 0, 0], angle=0 deg, cost=inf, ")


def ecef_problem(seed):
    """A 10 km network in a local frame mapped to ECEF, 1 mm noise."""
    truth = Similarity.from_rotvec([1e-8, -2e-8, 3e-8], [4027894.006, 307045.600, 4919474.910], 1 + 2e-9)
    return random_problem(seed, n=12, noise=1e-7, extent=1e4, truth=truth)


def test_similarity_fit_repr_round_trips_s_t_and_the_angle():
    P = ecef_problem(0)
    f = sim3fit.fit_similarity(P.src, P.dst, P.src_cov, P.dst_cov)
    text = repr(f)
    m = re.fullmatch(rf"SimilarityFit\(method='ml', s=({SCALE}), t=({VECTOR}), angle=({NUMBER}) (mas), "
                     rf"cost=({NUMBER}), dof=29, converged=True, message='converged'\)", text)
    assert m, text
    assert read_scale(m[1]) == f.s
    np.testing.assert_array_equal(read_vector(m[2]), f.t)
    assert float(m[3]) * UNITS[m[4]] == pytest.approx(f.axis_angle[1], rel=1e-15, abs=0)
    assert float(m[5]) == pytest.approx(f.cost, rel=1e-5)
    # and what they read back to is the truth, to the 1 mm noise over 10 km
    assert read_scale(m[1]) == pytest.approx(P.truth.s, abs=1e-6)
    np.testing.assert_allclose(read_vector(m[2]), P.truth.t, atol=0.05)
    # the transform's repr carries the same s and t
    s, t, w, _ = parse_similarity(repr(f.transform))
    assert s == f.s and np.array_equal(t, f.t)


def test_rotation_fit_repr():
    P = ecef_problem(1)
    src = P.src - P.src.mean(axis=0)
    dst = P.dst - P.dst.mean(axis=0)
    r = sim3fit.fit_rotation(src, dst)
    m = field(rf"^RotationFit\(solver='lm', angle=({NUMBER}) (mas), cost=({NUMBER}), dof=33, "
              rf"converged=True, message='converged'\)$", repr(r))
    assert float(m[1]) * UNITS[m[2]] == pytest.approx(r.axis_angle[1], rel=1e-15, abs=0)


def test_batch_repr_is_a_summary_with_the_same_digits():
    problems = [ecef_problem(k) for k in range(4)]
    src = np.stack([p.src for p in problems])
    dst = np.stack([p.dst for p in problems])
    dst[2, 0, 0] = np.nan  # a bad problem: status 10, not in the ranges
    b = sim3fit.fit_similarity_batch(src, dst)
    text = repr(b)
    m = field(rf"^SimilarityFitBatch\(B=4, method='ml', n_points=12, parameters='similarity', converged=3/4, "
              rf"status=\{{0: 3, 10: 1\}}, s=({SCALE}) \.\. ({SCALE}), angle=({NUMBER}) \.\. ({NUMBER}) (mas)\)$",
              text)
    ok = np.flatnonzero(b.converged)
    assert (read_scale(m[1]), read_scale(m[2])) == (b.s[ok].min(), b.s[ok].max())
    angles = [b[i].axis_angle[1] for i in ok]
    assert float(m[3]) * UNITS[m[5]] == pytest.approx(min(angles), rel=1e-15, abs=0)
    assert float(m[4]) * UNITS[m[5]] == pytest.approx(max(angles), rel=1e-15, abs=0)
    assert len(text) < 300  # a summary, not the arrays

    one = sim3fit.fit_similarity_batch(src[:1], dst[:1], parameters="rigid")
    m = field(rf"^SimilarityFitBatch\(B=1, method='ml', n_points=12, parameters='rigid', converged=1/1, "
              rf"status=\{{0: 1\}}, s=1, angle=({NUMBER}) mas\)$", repr(one))
    assert float(m[1]) * UNITS["mas"] == pytest.approx(one[0].axis_angle[1], rel=1e-15, abs=0)

    none = sim3fit.fit_similarity_batch(np.zeros((2, 5, 3)), np.zeros((2, 5, 3)))
    assert repr(none) == ("SimilarityFitBatch(B=2, method='ml', n_points=5, parameters='similarity', "
                          "converged=0/2, status={11: 2})")


def test_fixed_precision_would_have_hidden_the_ppb():
    # what the reprs printed before: s to 10 digits, the angle in degrees to 6 — both lose the ppb
    a = Similarity(np.eye(3), np.zeros(3), 1 + 1e-9)
    b = Similarity(np.eye(3), np.zeros(3), 1 + 1.4e-9)
    assert f"{a.s:.10g}" == f"{b.s:.10g}"
    assert repr(a) != repr(b)
    c = Similarity.from_rotvec([0, 0, 30 * np.pi / 180], np.zeros(3))
    d = Similarity.from_rotvec([0, 0, 30 * np.pi / 180 + 1e-8], np.zeros(3))
    assert f"{np.degrees(c.axis_angle[1]):.6g}" == f"{np.degrees(d.axis_angle[1]):.6g}"
    assert repr(c) != repr(d)
