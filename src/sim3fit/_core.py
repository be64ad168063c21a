"""The compiled core, in the variant this CPU runs best (private: use the sim3fit package).

A build has one or two variants of the same C++ sources (CMakeLists.txt):

* ``_core_base``: the compiler's default target (x86-64 with SSE2, aarch64 with NEON): any CPU of
  the architecture;
* ``_core_x86_64_v3``: x86-64-v3 (AVX2, FMA, BMI2: Intel Haswell 2013, AMD Zen 2017 and later),
  loaded on the CPUs that have it;
* ``_core_native``: instead of both, with ``SIM3FIT_NATIVE=ON``, for the building machine's CPU.

The environment variable ``SIM3FIT_CORE`` (``base``, ``x86-64-v3`` or ``native``) chooses one, for
tests and benchmarks; a variant this CPU cannot run, or that the build lacks, is an ImportError
that says so. ``VARIANT`` names the one loaded. The variants agree to rounding, not to the bit
(README, "Reproducibility").
"""

from __future__ import annotations

import importlib
import importlib.util
import os

_MODULES = {"native": "_core_native", "x86-64-v3": "_core_x86_64_v3", "base": "_core_base"}


def _built(variant):
    """Whether this build has the variant's module (found, not imported: importing a variant the
    CPU cannot run could stop the process on an illegal instruction)."""
    return importlib.util.find_spec(f"{__package__}.{_MODULES[variant]}") is not None


def _load(variant):
    return importlib.import_module(f"{__package__}.{_MODULES[variant]}") if _built(variant) else None


def _choose():
    from . import _cpu

    runs = {"native": True, "x86-64-v3": _cpu.supports_x86_64_v3(), "base": True}
    forced = os.environ.get("SIM3FIT_CORE", "").strip()
    if forced:
        if forced not in _MODULES:
            raise ImportError(f"SIM3FIT_CORE must be one of {', '.join(_MODULES)}, got {forced!r}")
        if not runs[forced]:
            raise ImportError(f"SIM3FIT_CORE={forced}: this CPU cannot run the {forced} core")
        module = _load(forced)
        if module is None:
            raise ImportError(f"SIM3FIT_CORE={forced}: this build of sim3fit has no {forced} core "
                              f"(it has: {', '.join(v for v in _MODULES if _built(v)) or 'none'})")
        return module
    for variant in _MODULES:  # the most specific first
        if runs[variant]:
            module = _load(variant)
            if module is not None:
                return module
    raise ImportError("sim3fit was built without a compiled core (no _core_base): reinstall it")


_module = _choose()
globals().update({k: v for k, v in vars(_module).items() if not (k.startswith("__") and k.endswith("__"))})
__doc__ = f"{__doc__}\nLoaded: {_module.__name__} ({_module.VARIANT}).\n"
