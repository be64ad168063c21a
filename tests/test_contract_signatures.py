"""docs/contract.md states each function's signature in its headings: they must be the code's
(issue 22 found them drifted), so that the page a user reads is the function they call."""

from __future__ import annotations

import importlib
import inspect
import re
from pathlib import Path

import pytest

import sim3fit

CONTRACT = Path(__file__).resolve().parent.parent / "docs" / "contract.md"
# a heading's first call: "## `name(params)`"
HEADING = re.compile(r"^## `(?P<name>[\w.]+)\((?P<params>[^`]*)\)`", re.M)


def _documented():
    return [(m["name"], m["params"]) for m in HEADING.finditer(CONTRACT.read_text(encoding="utf-8"))]


def _resolve(name):
    """The object a heading names: sim3fit.X, a submodule's (sim3fit.stereo.triangulate), or, for
    the readers' section, sim3fit.io's."""
    parts = name.removeprefix("sim3fit.").split(".")
    for base in ("sim3fit", "sim3fit.io"):
        obj = importlib.import_module(base)
        try:
            for k, part in enumerate(parts):
                obj = getattr(obj, part) if hasattr(obj, part) else importlib.import_module(
                    ".".join([base] + parts[:k + 1]))
            return obj
        except (AttributeError, ModuleNotFoundError):
            continue
    raise AssertionError(f"docs/contract.md names {name}, which sim3fit does not have")


def _owner(name):
    parts = name.removeprefix("sim3fit.").split(".")
    return _resolve(".".join(parts[:-1])) if len(parts) > 1 else sim3fit


def _normalised(params):
    return re.sub(r"\s+", " ", params.replace("'", '"')).strip()


@pytest.mark.parametrize("name,params", _documented(), ids=[n for n, _ in _documented()])
def test_each_documented_signature_is_the_code(name, params):
    obj = _resolve(name)
    sig = inspect.signature(obj.__init__ if inspect.isclass(obj) else obj)
    if inspect.isclass(obj) or inspect.isfunction(getattr(_owner(name), name.split(".")[-1], None)) and \
            inspect.isclass(_owner(name)):  # methods and constructors: without self
        sig = sig.replace(parameters=list(sig.parameters.values())[1:])
    # the page gives names, defaults and the * of keyword-only parameters, not type annotations
    sig = sig.replace(parameters=[p.replace(annotation=inspect.Parameter.empty) for p in sig.parameters.values()],
                      return_annotation=inspect.Signature.empty)
    code = str(sig)[1:-1]
    assert _normalised(params) == _normalised(code), f"docs/contract.md says {name}({params}), the code {name}({code})"


def test_the_headings_are_found():
    assert len(_documented()) >= 8
