"""Comparing what a command or a docs example prints with what a page shows, on any CPU.

The page was written on one machine. The compiled core is built for the CPU it runs on (SIMD
width, FMA), which changes the order of the sums over points and with it the last bits of every
estimate (README, "Reproducibility"). So a printed page can hold only up to that rounding:
- text is compared character for character;
- a number printed to a fixed number of digits may differ by one unit in its last digit (a value
  that lies on a rounding boundary);
- a PROJ Helmert string, printed with every digit of float64, is compared by what it does: both
  strings applied to points on the Earth's surface must agree to `proj_tol` metres.
"""

from __future__ import annotations

import re

import numpy as np

# a number as the reports print them: sign, digits, optional decimals and exponent
_NUMBER = re.compile(r"[+-]?\d+(?:\.(\d+))?(?:[eE]([+-]?\d+))?")

# 26 points 6371 km from the geocentre in every direction: where a Helmert string is used
_SPHERE = np.array([[x, y, z] for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1) if (x, y, z) != (0, 0, 0)],
                   float)
_SPHERE = 6.371e6 * _SPHERE / np.linalg.norm(_SPHERE, axis=1, keepdims=True)


def last_digit(token):
    """The value of one unit in the last printed digit of a number token."""
    m = _NUMBER.fullmatch(token)
    decimals = len(m.group(1)) if m.group(1) else 0
    exponent = int(m.group(2)) if m.group(2) else 0
    return 10.0 ** (exponent - decimals)


def proj_displacement(a, b):
    """max |T_a(X) − T_b(X)| [m] over points on the Earth's surface, T the Helmert strings a and b."""
    from sim3fit.geodesy.helmert import parse_proj_helmert

    pa, pb = parse_proj_helmert(a), parse_proj_helmert(b)
    assert (pa.convention, pa.exact, pa.reference_point is None) == (pb.convention, pb.exact,
                                                                       pb.reference_point is None), (a, b)
    return float(np.abs(pa.apply(_SPHERE) - pb.apply(_SPHERE)).max())


def assert_line_as_shown(got, shown, *, proj_tol=1e-8):
    """`got` equals `shown` but for the rounding of its last printed digits (see the module)."""
    if shown.lstrip().startswith("+proj="):
        moved = proj_displacement(got.strip(), shown.strip())
        assert moved <= proj_tol, f"the PROJ strings differ by {moved:.3g} m at the Earth's surface:\n{got}\n{shown}"
        return
    got_tokens = [m.group(0) for m in _NUMBER.finditer(got)]
    shown_tokens = [m.group(0) for m in _NUMBER.finditer(shown)]
    assert _NUMBER.sub("#", got) == _NUMBER.sub("#", shown), f"\n{got}\n{shown}"
    assert len(got_tokens) == len(shown_tokens), f"\n{got}\n{shown}"
    for g, s in zip(got_tokens, shown_tokens):
        if g == s:
            continue
        # the same format, one unit apart in the last digit (a rounding boundary)
        same_format = last_digit(g) == last_digit(s)
        assert same_format and abs(float(g) - float(s)) <= 1.000001 * last_digit(s), f"{g} against {s}:\n{got}\n{shown}"


def assert_prints_as_shown(got, shown, *, proj_tol=1e-8):
    """Every line of `got` as :func:`assert_line_as_shown` of the same line of `shown`."""
    got_lines, shown_lines = got.splitlines(), shown.splitlines()
    assert len(got_lines) == len(shown_lines), f"{len(got_lines)} lines against {len(shown_lines)}:\n{got}"
    for g, s in zip(got_lines, shown_lines):
        assert_line_as_shown(g, s, proj_tol=proj_tol)
