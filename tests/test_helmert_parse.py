"""parse_proj_helmert: the malformed-input corpus tests/corpus/proj/ (each file one PROJ string,
with its documented outcome) and hypothesis fuzzing: any text gives HelmertParameters or a
ValueError with a message, never another exception; what it gives applies as PROJ applies it
(pyproj) and writes back (to_proj) to the same parameters."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim3fit.geodesy.helmert import HelmertParameters, parse_proj_helmert

CORPUS = Path(__file__).parent / "corpus" / "proj"

# file -> (tx, ty, tz, rx, ry, rz, s, convention, exact) for the valid ones
VALID = {
    "ok_helmert_exact.txt": (-81.0703, -89.3603, -115.7526, -0.48488, -0.02436, -0.41321, -0.540645,
                             "coordinate_frame", True),
    "ok_no_plus_signs.txt": (0.67678, 0.65495, -0.52827, -0.022742, 0.012667, 0.022704, -0.0107,
                             "coordinate_frame", False),
    "ok_blanks_around_equals.txt": (0.0127, 0.0065, -0.0209, -0.00039, 0.0008, -0.00114, 0.00195,
                                    "position_vector", False),
    "ok_multiline_crlf_tabs.txt": (1.5, -2.0, 0.3, 0, 0, 0, 0, "position_vector", False),
    # no rotation: the convention is optional (PROJ) and recorded as position_vector
    "ok_translation_only_no_convention.txt": (10, 20, 30, 0, 0, 0, 0, "position_vector", False),
    "ok_zero_rotation_no_convention.txt": (10, 0, 0, 0, 0, 0, 1.5, "position_vector", False),
    "ok_exact_true.txt": (1, 0, 0, 2, 0, 0, 0, "position_vector", True),
    "ok_exact_false.txt": (1, 0, 0, 2, 0, 0, 0, "position_vector", False),
    "ok_pipeline_cart.txt": (1, 2, 3, 0.1, 0.2, 0.3, 0.4, "coordinate_frame", True),
    "ok_pipeline_helmert_only.txt": (1, 2, 3, 0, 0, 0, 0, "position_vector", False),
    "ok_pipeline_global_ellps_semicolons.txt": (0.06155, 0, 0, -0.0394924, 0, 0, 0, "coordinate_frame", False),
    "ok_leading_zeros_and_exponents.txt": (-81.0703, 0.5, 5.0, 2.5, 0, 0, 0.001, "position_vector", False),
}

# file -> regular expression of the ValueError's message
INVALID = {
    "empty.txt": r"^text is empty: expected a PROJ string",
    "blank.txt": r"^text is empty",
    "no_proj.txt": r"^text has no proj=\.\.\.: expected \+proj=helmert, \+proj=molobadekas or \+proj=pipeline$",
    "other_operation.txt": r"^proj=utm is not a Helmert transformation",
    "missing_convention.txt": r"^helmert: convention= is missing; PROJ requires \+convention=position_vector "
                              r"or \+convention=coordinate_frame when there are rotations",
    "missing_convention_rate_only.txt": r"^helmert: a time-dependent Helmert \(rates drx\): pass epoch=",
    "convention_bare_flag.txt": r"^helmert: convention needs a value \(\+convention=position_vector or "
                                r"\+convention=coordinate_frame\), got a bare \+convention$",
    "invalid_convention.txt": r"^helmert: convention must be position_vector or coordinate_frame, got "
                              r"'position-vector'$",
    "unknown_key.txt": r"^helmert: unknown key 'w'; known keys: proj, x, y, z, rx,",
    "uppercase_key.txt": r"^helmert: unknown key 'X' \(did you mean 'x'\?\)",
    "duplicated_key.txt": r"^helmert: x is given twice \(PROJ would silently use the first\)$",
    "duplicated_flag.txt": r"^helmert: exact is given twice",
    "non_numeric.txt": r"^helmert: x='1abc' is not a number$",
    "decimal_comma.txt": r"^helmert: x='1,5' is not a number$",
    "nan_value.txt": r"^helmert: x='nan' is not a number$",
    "huge_value.txt": r"^helmert: x=1e999 is beyond float64's range$",
    "empty_value.txt": r"^helmert: x needs a numeric value \(x=\.\.\.\), got none$",
    "bare_number_key.txt": r"^helmert: x needs a numeric value",
    "flag_with_value.txt": r"^helmert: exact is a flag \(\+exact, or exact=true/false\), got exact='yes'$",
    "no_key.txt": r"^proj=helmert=5 is not a Helmert transformation",
    "scale_collapses.txt": r"^helmert: s = -1000000.0 ppm makes the scale factor 1 \+ s·1e-6 <= 0$",
    "theta_2d.txt": r"^helmert: theta is the rotation of PROJ's 2-D \(4-parameter\) Helmert",
    "towgs84.txt": r"^helmert: towgs84 is not supported in a helmert step: give x=",
    "transpose.txt": r"^helmert: transpose was removed in PROJ 5.2 \(PROJ#1096\)",
    "rates_without_epoch.txt": r"^helmert: a time-dependent Helmert \(rates dx\): pass epoch= \(the "
                               r"coordinates' epoch, decimal year\)",
    "step_outside_pipeline.txt": r"^\+step outside a pipeline",
    "pipeline_no_steps.txt": r"^pipeline: no \+step$",
    "pipeline_two_helmerts.txt": r"^pipeline: expected exactly one helmert \(or molobadekas\) step, found 2$",
    "pipeline_no_helmert.txt": r"^pipeline: expected exactly one helmert \(or molobadekas\) step, found 0$",
    "pipeline_other_step.txt": r"^pipeline step 1 \(proj=unitconvert\): only cart steps may surround",
    "pipeline_cart_wrong_direction.txt": r"^pipeline step 1 \(proj=cart\): the cart step before the "
                                         r"helmert step must be forward",
    "pipeline_inverted.txt": r"^pipeline: an inverted pipeline \(\+inv before the first \+step\) is not supported",
    "pipeline_global_helmert_key.txt": r"^pipeline: convention before the first \+step .* put it in the helmert step$",
    "pipeline_step_without_proj.txt": r"^pipeline step 1: no proj=\.\.\.",
    "pipeline_step_with_value.txt": r"^step takes no value, got step='1'$",
    "pipeline_cart_unknown_key.txt": r"^pipeline step 1 \(proj=cart\): unknown key 'towgs84'; known keys: proj, inv, ellps",
    "nul_byte.txt": r"^helmert: x='1\\x00' is not a number$",
    "fullwidth_digit.txt": r"^helmert: x='１' is not a number$",
}


def _read(name):
    return (CORPUS / name).read_bytes().decode("utf-8")


def test_corpus_is_fully_described():
    # mb_*: the Molodensky–Badekas files, described in tests/test_geodesy_molobadekas.py
    files = {p.name for p in CORPUS.iterdir() if not p.name.startswith("mb_")}
    assert files == set(VALID) | set(INVALID) | {"ok_inverted.txt"}


@pytest.mark.parametrize("name", sorted(VALID))
def test_valid_corpus_files(name):
    p = parse_proj_helmert(_read(name))
    assert p.values == tuple(float(v) for v in VALID[name][:7])
    assert (p.convention, p.exact) == VALID[name][7:]
    # written back and read again: the same parameters
    assert parse_proj_helmert(p.to_proj()) == p


def test_inverted_corpus_file_is_the_inverse():
    p = parse_proj_helmert(_read("ok_inverted.txt"))
    forward = HelmertParameters(10, 20, 30, 1, 2, 3, 4, "position_vector", False)
    assert p == forward.inverse()
    np.testing.assert_array_equal(p.rotation_arcsec, [-1, -2, -3])
    assert p.s == pytest.approx(-4 / (1 + 4e-6), rel=1e-15)


@pytest.mark.parametrize("name", sorted(INVALID))
def test_invalid_corpus_files(name):
    with pytest.raises(ValueError, match=INVALID[name]) as info:
        parse_proj_helmert(_read(name))
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("text,match", [
    (b"+proj=helmert", "text must be a str, got bytes"),
    (None, "text must be a str, got NoneType"),
])
def test_text_must_be_a_string(text, match):
    with pytest.raises(ValueError, match=match):
        parse_proj_helmert(text)


def test_epoch_must_be_a_number():
    with pytest.raises(ValueError, match="epoch must be a real number, got str"):
        parse_proj_helmert("+proj=helmert +x=1", epoch="2017")
    with pytest.raises(ValueError, match="epoch must be finite"):
        parse_proj_helmert("+proj=helmert +x=1", epoch=math.inf)


# --- fuzzing ------------------------------------------------------------------------------------

FUZZ = settings(max_examples=300, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])

NUMERIC_KEYS = ["x", "y", "z", "rx", "ry", "rz", "s", "dx", "drx", "ds", "t_epoch"]
OTHER_KEYS = ["proj", "convention", "exact", "inv", "step", "ellps", "theta", "towgs84", "transpose", "X",
              "", "+", "a", "rf", "px"]
NUMBERS = st.one_of(st.floats(allow_nan=False, allow_infinity=False).map(repr),
                    st.floats(-1e4, 1e4).map(lambda v: f"{v:.6g}"))
ODD_VALUES = st.one_of(
    st.none(),
    st.sampled_from(["helmert", "pipeline", "cart", "molobadekas", "position_vector", "coordinate_frame",
                     "GRS80", "t", "false", "nan", "inf", "1e999", "-1e6", "-999999.9999", "1,5", "", "=",
                     "1e-400", "0x10", "１", "½", "+1", "-.5", "5.", "1e308"]),
    st.text(max_size=5),
)
HEADS = ["+proj=helmert", "+proj=helmert +convention=position_vector", "proj=helmert convention=coordinate_frame exact",
         "+proj=pipeline +step +proj=cart +ellps=GRS80 +step +proj=helmert +convention=coordinate_frame",
         "proj=pipeline +step +inv +proj=helmert +convention=position_vector", ""]


@st.composite
def proj_texts(draw):
    """Text that looks more or less like a PROJ Helmert string (a quarter of it any text)."""
    if draw(st.integers(0, 3)) == 0:
        return draw(st.text(max_size=200))
    tokens = [draw(st.sampled_from(HEADS))]
    for _ in range(draw(st.integers(0, 10))):
        if draw(st.integers(0, 2)):  # mostly a numeric key with a number
            key, value = draw(st.sampled_from(NUMERIC_KEYS)), draw(NUMBERS)
        else:
            key, value = draw(st.sampled_from(NUMERIC_KEYS + OTHER_KEYS)), draw(ODD_VALUES)
        plus = draw(st.sampled_from(["+", "", "+"]))
        sep = draw(st.sampled_from(["=", "=", "=", " = ", "=\t"]))
        tokens.append(f"{plus}{key}" if value is None else f"{plus}{key}{sep}{value}")
    if tokens[0].startswith("+proj=pipeline") and draw(st.booleans()):
        tokens.append("+step +inv +proj=cart +ellps=GRS80")
    return draw(st.sampled_from([" ", "  ", "\n", " ; "])).join(tokens)


@FUZZ
@given(proj_texts(), st.one_of(st.none(), st.floats(1900, 2100)))
def test_any_text_gives_parameters_or_a_value_error(text, epoch):
    try:
        p = parse_proj_helmert(text, epoch=epoch)
    except ValueError as exc:
        message = str(exc)
        assert message and "\n" not in message
        return
    assert isinstance(p, HelmertParameters)
    assert all(math.isfinite(v) for v in p.values) and p.scale > 0
    # to_proj writes what parse reads back, bit for bit
    assert parse_proj_helmert(p.to_proj()) == p


pyproj = pytest.importorskip("pyproj")


@settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.floats(-1e3, 1e3), min_size=7, max_size=7), st.sampled_from(["position_vector", "coordinate_frame"]),
       st.booleans(), st.booleans())
def test_fuzzed_parameters_apply_as_pyproj(values, convention, exact, inverse):
    """Random parameters (translations up to 1 km, rotations up to 1000″, scales up to 1000 ppm):
    parse(to_proj()) applied equals PROJ's output of the same string, forward and +inv."""
    p = HelmertParameters(*values, convention, exact)
    text = p.to_proj()
    if inverse:
        text = text.replace("+proj=helmert", "+proj=helmert +inv")
    X = np.array([[3565285.0, 855949.0, 5201383.0], [-4052051.7643, 4212836.2017, -2545106.0245]])
    out = np.array(pyproj.Transformer.from_pipeline(text).transform(*X.T)).T
    assert np.abs(parse_proj_helmert(text).apply(X) - out).max() <= 1e-6
    assert re.search(r"\+convention=(position_vector|coordinate_frame)", text)
