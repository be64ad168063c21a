"""The one grammar of numbers in text that every reader of the package takes: CSV, trajectory
files, SINEX and PROJ strings (base layer).

A number is an optional sign, ASCII digits with an optional decimal point (``12``, ``12.``,
``.5``, ``-1.25``) and an optional exponent ``e``/``E`` with its own optional sign — what C's
``strtod`` reads in the "C" locale without its hexadecimal forms, and what numpy's text parser
(``np.loadtxt``) reads. Fortran's ``D`` exponent (``1.5D-03``) only where a format has it
(SINEX). ``inf``, ``infinity`` and ``nan`` (any case, signed) are words the readers recognise in
order to say "not finite" where a coordinate must be finite. Not numbers: Python's ``1_000``,
other scripts' digits (``١٢``, full-width ``１２``), decimal commas, hexadecimal.
"""

from __future__ import annotations

import re

__all__ = ["NUMBER", "NONFINITE", "parse_number"]

NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_FORTRAN_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eEdD][+-]?[0-9]+)?")
NONFINITE = re.compile(r"[+-]?(?:inf|infinity|nan)", re.IGNORECASE)


def parse_number(text, *, fortran_exponent=False, nonfinite=True):
    """The float of `text` by the grammar above, or None when it is not a number. `nonfinite`:
    also read inf / infinity / nan (the caller then refuses them with its own message)."""
    grammar = _FORTRAN_NUMBER if fortran_exponent else NUMBER
    if grammar.fullmatch(text):
        return float(text.replace("D", "E").replace("d", "e") if fortran_exponent else text)
    if nonfinite and NONFINITE.fullmatch(text):
        return float(text)
    return None
