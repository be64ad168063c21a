"""The modules that moved into sim3fit.geodesy keep their old names for a while: importing
sim3fit.helmert or sim3fit.sinex works, with a DeprecationWarning naming the new place, while
`import sim3fit` and its top-level names (sim3fit.helmert, sim3fit.sinex included) warn of nothing."""

from __future__ import annotations

import subprocess
import sys

import pytest


def run(code):
    """The warnings' messages printed by `code` in a fresh interpreter (nothing imported yet)."""
    script = ("import warnings\nwarnings.simplefilter('always')\n"
              "with warnings.catch_warnings(record=True) as caught:\n"
              + "".join(f"    {line}\n" for line in code.splitlines())
              + "for w in caught:\n    print(w.category.__name__, w.message, sep=': ')\n")
    return subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout


@pytest.mark.parametrize("old,new,name", [("helmert", "geodesy.helmert", "HelmertParameters"),
                                          ("sinex", "geodesy.sinex", "read_sinex")])
def test_an_old_module_name_warns_and_gives_the_new_modules_names(old, new, name):
    out = run(f"import sim3fit.{old} as old\nimport sim3fit.{new} as new\n"
              f"assert old.{name} is new.{name} and set(old.__all__) == set(new.__all__)\n"
              f"from sim3fit.{old} import {name}")
    assert out == f"DeprecationWarning: sim3fit.{old} is now sim3fit.{new}; import it from there\n"


def test_the_top_level_names_do_not_warn():
    out = run("import sim3fit\nfrom sim3fit import helmert, sinex, geodesy, HelmertParameters, enu_residuals\n"
              "assert helmert is sim3fit.geodesy.helmert and sinex is sim3fit.geodesy.sinex\n"
              "assert sim3fit.Similarity.to_helmert")
    assert out == ""
