"""JSON: the similarity that `sim3fit fit --json` writes, read back; any object written."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .._validate import OptionError
from ..transform import Similarity
from ._text import read_text

def read_similarity_json(path, *, orthonormalize=False) -> Similarity:
    """The similarity (R, t, s) of a JSON object such as `sim3fit fit --json` writes
    (``orthonormalize``: as :class:`Similarity`'s, for an R printed with few digits)."""
    text = read_text(path, kind="JSON")
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: line {exc.lineno}, column {exc.colno}: not valid JSON ({exc.msg})") from None
    except RecursionError:
        raise ValueError(f"{path}: not valid JSON (nested too deeply)") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: expected a JSON object with R, t and s (as written by "
                         f"'sim3fit fit --json'), got {_json_kind(obj)}")
    missing = [k for k in ("R", "t", "s") if k not in obj]
    if missing:
        lacks = missing[0] if len(missing) == 1 else ", ".join(missing[:-1]) + " and " + missing[-1]
        raise ValueError(f"{path}: the JSON object lacks {lacks}: not a similarity (expected the "
                         "output of 'sim3fit fit --json')")
    R = _json_numbers(path, obj["R"], "R", (3, 3))
    t = _json_numbers(path, obj["t"], "t", (3,))
    s = obj["s"]
    if isinstance(s, bool) or not isinstance(s, (int, float)):
        raise ValueError(f"{path}: s must be a number, got {_json_kind(s)}")
    try:
        return Similarity(R, t, s, orthonormalize=orthonormalize)
    except OptionError as exc:
        raise OptionError(f"{path}: {exc.template}", exc.option, exc.value) from None
    except (ValueError, OverflowError) as exc:
        raise ValueError(f"{path}: {exc}") from None


def _json_kind(value):
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean",
            type(None): "null"}.get(type(value), f"the number {value!r}")


def _json_numbers(path, value, name, shape):
    """value (parsed JSON) as a float array of the given shape, or a ValueError saying what it is."""
    what = "a 3x3 array of numbers" if len(shape) == 2 else "a list of 3 numbers"
    if not isinstance(value, list):
        raise ValueError(f"{path}: {name} must be {what}, got {_json_kind(value)}")
    pending = [value]  # a loop, not a recursion: the nesting depth is the file's choice
    while pending:
        v = pending.pop()
        if isinstance(v, list):
            pending.extend(v)
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{path}: {name} must be {what}, got a list holding {_json_kind(v)}")
    try:
        a = np.array(value, dtype=float)
    except ValueError:
        raise ValueError(f"{path}: {name} must be {what}, got a ragged list") from None
    except OverflowError:
        raise ValueError(f"{path}: {name} holds a number too large for float64") from None
    if a.shape != shape:
        raise ValueError(f"{path}: {name} must be {what}, got a list of shape {a.shape}")
    return a


def write_json(path, obj):
    """Write obj as indented JSON (a trailing newline) to a path."""
    Path(path).write_text(json.dumps(obj, indent=2) + "\n")
