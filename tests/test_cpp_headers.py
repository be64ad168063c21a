"""The C++ core is usable on its own: the headers compile without Python or nanobind (strict
warnings) and the example gives the fit the Python layer gives for the same data."""

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import sim3fit

ROOT = Path(__file__).resolve().parent.parent
CXX = shutil.which("c++") or shutil.which("g++") or shutil.which("clang++")


@pytest.mark.skipif(CXX is None, reason="no C++ compiler")
def test_example_builds_from_the_headers_alone_and_agrees_with_python(tmp_path):
    exe = tmp_path / "fit_example"
    # -fopenmp-simd: the vectorisation pragmas without OpenMP's run time (no threads); the header
    # builds without it too (the pragmas are then ignored)
    built = subprocess.run([CXX, "-std=c++17", "-O2", "-fopenmp-simd", "-Wall", "-Wextra", "-Werror", "-I",
                            str(ROOT / "cpp" / "include"), str(ROOT / "cpp" / "examples" / "fit_example.cpp"),
                            "-o", str(exe)], capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr[-3000:]
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True, timeout=60).stdout
    values = {k: [float(x) for x in v.split()] for k, v in re.findall(r"^(s|t|R\[0\]) = (.*)$", out, re.M)}
    src = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1]], float)
    dst = 2 * src @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]).T + [1, 2, 3]
    dst[0, 0] += 1e-3
    f = sim3fit.fit_similarity(src, dst, np.tile([1e-4, 2e-4, 3e-4], (6, 1)), np.full((6, 3), 4e-4))
    assert values["s"][0] == pytest.approx(f.s, abs=1e-9)
    np.testing.assert_allclose(values["t"], f.t, atol=1e-9)
    np.testing.assert_allclose(values["R[0]"], f.R[0], atol=1e-9)
