"""What the package ships beside its code: one version, the typing marker, the core's stubs."""

from __future__ import annotations

import importlib.metadata
import pathlib
import re
import site

import pytest

import sim3fit

tomllib = pytest.importorskip("tomllib")  # Python 3.11+

ROOT = pathlib.Path(__file__).parent.parent


def test_the_version_is_written_once():
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" not in pyproject["project"] and "version" in pyproject["project"]["dynamic"]
    assert importlib.metadata.version("sim3fit") == sim3fit.__version__
    written = [p for p in (ROOT / "src").rglob("*.py") if re.search(r"^__version__ = ", p.read_text(), re.M)]
    assert written == [ROOT / "src" / "sim3fit" / "__init__.py"]


def test_the_package_is_typed_and_the_core_has_stubs():
    installed = pathlib.Path(sim3fit.__file__).parent
    assert (installed / "py.typed").exists()
    stub = next(p for p in [installed / "_core.pyi",
                            *(pathlib.Path(d) / "sim3fit" / "_core.pyi" for d in site.getsitepackages())]
                if p.exists())
    text = stub.read_text()
    for name in ("def fit_ml(", "def fit_isotropic(", "class FitInfo", "VARIANT: str"):
        assert name in text, name
    # the functions the tests alone call are in sim3fit._core_testing, not in the cores
    for name in ("svd3", "eigh3", "covariance_ok", "robust_minimal", "xoshiro_below"):
        assert f"def {name}(" not in text, name


def test_no_undefined_or_unused_names():
    """pyflakes over the package, the tests and the benchmarks: no undefined name, unused import
    or variable (the checks every commit runs; pyflakes is a dev extra)."""
    api = pytest.importorskip("pyflakes.api")
    from pyflakes import reporter

    import io

    out = io.StringIO()
    found = api.checkRecursive([str(ROOT / d) for d in ("src", "tests", "benchmarks")],
                               reporter.Reporter(out, out))
    assert found == 0, out.getvalue()
