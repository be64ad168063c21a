"""The compiled core's variants (sim3fit/_core.py): the one loaded is the best this CPU runs (or the
one SIM3FIT_CORE names), and every variant of the build gives the same fit to rounding — side by
side in one process (each variant has its own nanobind domain)."""

from __future__ import annotations

import importlib
import importlib.util
import os
import subprocess
import sys

import numpy as np
import pytest

import sim3fit
from sim3fit import _core, _cpu
from sim3fit.problems import random_problem

MODULES = {"native": "_core_native", "x86-64-v3": "_core_x86_64_v3", "base": "_core_base"}


def built():
    """The variants this build has and this CPU runs, imported (one the CPU cannot run is never
    imported: it could stop the process on an illegal instruction)."""
    runs = {"native": True, "x86-64-v3": _cpu.supports_x86_64_v3(), "base": True}
    return {variant: importlib.import_module(f"sim3fit.{name}") for variant, name in MODULES.items()
            if runs[variant] and importlib.util.find_spec(f"sim3fit.{name}") is not None}


def test_the_loaded_core_is_the_best_this_cpu_runs_unless_one_is_chosen():
    variants = built()
    assert "native" in variants or "base" in variants  # a default build always has the base core
    forced = os.environ.get("SIM3FIT_CORE")
    if forced:
        assert _core.VARIANT == forced
    elif "native" in variants:
        assert _core.VARIANT == "native"
    elif "x86-64-v3" in variants and _cpu.supports_x86_64_v3():
        assert _core.VARIANT == "x86-64-v3"
    else:
        assert _core.VARIANT == "base"
    assert _core.fit_ml is variants[_core.VARIANT].fit_ml


@pytest.mark.parametrize("value,message", [
    ("avx512", r"SIM3FIT_CORE must be one of native, x86-64-v3, base, got 'avx512'"),
    ("native" if "native" not in built() else "base", r"this build of sim3fit has no (native|base) core \(it has: "),
])
def test_an_unknown_or_missing_variant_is_an_import_error_that_says_so(value, message):
    proc = subprocess.run([sys.executable, "-c", "import sim3fit"], env=dict(os.environ, SIM3FIT_CORE=value),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "ImportError" in proc.stderr and __import__("re").search(message, proc.stderr), proc.stderr


def test_every_variant_of_the_build_gives_the_same_fit_to_rounding():
    variants = built()
    p = random_problem(5, n=200, noise=0.01, condition=100.0)
    src, dst = np.ascontiguousarray(p.src), np.ascontiguousarray(p.dst)
    Vs, Vd = np.ascontiguousarray(p.src_cov), np.ascontiguousarray(p.dst_cov)
    results = {v: m.fit_ml(src, dst, Vs, Vd, 7, 100, 0.0, 1) for v, m in variants.items()}
    ref = results.pop(_core.VARIANT)
    fit = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    np.testing.assert_array_equal(fit.R, ref.R)  # the Python layer runs on the loaded core
    assert fit.cost == ref.cost
    for variant, other in results.items():
        assert (other.info.status, other.info.iterations) == (ref.info.status, ref.info.iterations), variant
        # measured between base and x86-64-v3: 1e-16 in R, 1e-17 in t, 4e-19 in the covariance
        np.testing.assert_allclose(other.R, ref.R, rtol=0, atol=1e-14, err_msg=variant)
        np.testing.assert_allclose(other.t, ref.t, rtol=1e-12, atol=1e-14, err_msg=variant)
        assert other.s == pytest.approx(ref.s, rel=1e-13) and other.cost == pytest.approx(ref.cost, rel=1e-12), variant
        for name in ("covariance_apriori", "covariance"):
            C, C0 = getattr(other, name), getattr(ref, name)
            np.testing.assert_allclose(C, C0, rtol=1e-10, atol=1e-12 * np.abs(C0).max(), err_msg=variant)
        assert np.abs(other.gradient).max() < 1e-9 and np.abs(ref.gradient).max() < 1e-9  # both at the minimum
