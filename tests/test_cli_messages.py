"""The command line speaks in its own flags: a library error whose remedy is an option
(OptionError) is printed with the flag of the command that was run, never with the Python
keyword, and every such option has a flag where it can occur."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

import sim3fit
from sim3fit._validate import OptionError
from sim3fit.cli import OPTION_FLAGS

SRC = Path(sim3fit.__file__).parent


def test_every_option_error_of_the_library_has_a_command_line_flag():
    raised = set()
    for path in SRC.rglob("*.py"):
        text = path.read_text()
        for m in re.finditer(r"OptionError\(", text):
            call = text[m.end():m.end() + 600]
            option = re.search(r"""(?:"|')\s*,\s*"([a-z_]+)"(?:\s*,[^)]*)?\)""", call)
            if option is not None:
                raised.add(option.group(1))
    assert raised == {"allow_no_matrix", "allow_unmatched", "orthonormalize", "all_pairs"}
    assert raised == {option for _, option in OPTION_FLAGS}
    assert all(flag.startswith("--") for flag in OPTION_FLAGS.values())


def test_the_message_names_python_keyword_or_flag_by_who_asks():
    err = OptionError("R is off a rotation; {how} to project it", "orthonormalize")
    assert str(err) == "R is off a rotation; pass orthonormalize=True to project it" and isinstance(err, ValueError)
    assert err.naming("--orthonormalize") == "R is off a rotation; give --orthonormalize to project it"


def test_apply_with_a_rounded_rotation_names_its_flag(cli, tmp_path):
    T = sim3fit.Similarity.from_rotvec([0.3, -0.2, 0.5], [1.0, 2.0, 3.0], 2.0)
    p = tmp_path / "T.json"
    p.write_text(json.dumps({"R": np.round(T.R, 6).tolist(), "t": T.t.tolist(), "s": T.s}))  # 6 printed digits
    pts = tmp_path / "p.csv"
    pts.write_text("x,y,z\n1,2,3\n4,5,6\n")
    code, out, err = cli(["apply", str(p), str(pts)])
    assert code == 2 and out == ""
    assert re.fullmatch(rf"sim3fit: error: {re.escape(str(p))}: R is not orthonormal \(max \|RᵀR - I\| = \S+, "
                        r"expected <= 1e-09\); give --orthonormalize to project it onto the nearest rotation\n", err)
    code, out, err = cli(["apply", str(p), str(pts), "--orthonormalize"])
    assert code == 0 and err == ""
    got = np.loadtxt(out.splitlines()[1:], delimiter=",")
    np.testing.assert_allclose(got, T.apply(np.array([[1.0, 2, 3], [4, 5, 6]])), atol=1e-5)
    with pytest.raises(OptionError, match=r"pass orthonormalize=True to project it"):
        sim3fit.io.read_similarity_json(p)
