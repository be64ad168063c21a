"""One grammar of numbers for every reader (sim3fit/_numbers.py): the same text is a number, or
not, in a CSV file, a trajectory file, a SINEX file and a PROJ string."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from sim3fit._numbers import parse_number
from sim3fit.geodesy.helmert import parse_proj_helmert
from sim3fit.io import read_points_csv
from sim3fit.geodesy.sinex import parse_sinex
from sim3fit.trajectory import read_tum

SINEX = (pathlib.Path(__file__).parent / "corpus" / "sinex" / "good_cova_l.snx").read_text()

NUMBERS = ["12", "-12", "+12.", ".5", "-1.25e-3", "1E+05", "0.0", "00012.500"]
NOT_NUMBERS = ["1_000", "١٢", "１２", "0x1p3", "1,5", "1e", "e5", ".", "+", "12a", "1.2.3", "--1"]


def read_in_every_reader(text, tmp_path):
    """The value of `text` as each reader takes it, or the message of its refusal."""
    out = {}
    csv = tmp_path / "p.csv"
    csv.write_text(f"x;y;z\n{text};0;0\n1;0;0\n0;1;0\n")  # semicolons: "1,5" is one field
    tum = tmp_path / "t.txt"
    tum.write_text(f"1.0 {text} 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n")
    snx = SINEX.replace("4.20883072400000E+06", text.rjust(20), 1)  # STAX of the first station, columns 49-68
    for name, read in (("csv", lambda: float(read_points_csv(csv).points[0, 0])),
                       ("tum", lambda: float(read_tum(tum).positions[0, 0])),
                       ("sinex", lambda: float(parse_sinex(snx, "s.snx").points[0, 0])),
                       ("proj", lambda: float(parse_proj_helmert(f"+proj=helmert +x={text} +convention=position_vector")
                                              .translation[0]))):
        try:
            out[name] = read()
        except ValueError as exc:
            out[name] = str(exc)
    return out


@pytest.mark.parametrize("text", NUMBERS)
def test_a_number_is_the_same_number_everywhere(text, tmp_path):
    got = read_in_every_reader(text, tmp_path)
    assert got == dict.fromkeys(got, float(text)) and parse_number(text) == float(text)


@pytest.mark.parametrize("text", NOT_NUMBERS)
def test_what_is_not_a_number_is_refused_everywhere_with_its_place(text, tmp_path):
    got = read_in_every_reader(text, tmp_path)
    assert parse_number(text) is None
    for reader, message in got.items():
        assert isinstance(message, str) and "is not a number" in message, (reader, message)
        assert repr(text) in message or text in message, (reader, message)


@pytest.mark.parametrize("text", ["nan", "inf", "-Infinity"])
def test_words_for_non_finite_values_are_refused_as_such(text, tmp_path):
    got = read_in_every_reader(text, tmp_path)
    assert all(isinstance(m, str) for m in got.values()), got
    assert "not finite" in got["csv"] and "not finite" in got["tum"]
    assert "not a number" in got["sinex"] and "not a number" in got["proj"]  # formats without such words
    assert np.isnan(parse_number("nan")) and parse_number(text, nonfinite=False) is None


def test_fortran_exponents_are_read_where_the_format_has_them(tmp_path):
    assert parse_number("1.5D-03", fortran_exponent=True) == 1.5e-3 and parse_number("1.5D-03") is None
    got = read_in_every_reader("1d5", tmp_path)
    assert got.pop("sinex") == 1e5  # SINEX files are written by Fortran programs
    assert all("is not a number" in m for m in got.values()), got
