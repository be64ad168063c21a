"""A built wheel, installed in a fresh venv (make wheel): what it holds and that it runs, on the
core the CPU loads and on the base core. Run as a script by the python of that venv."""

import importlib.metadata
import os
import pathlib
import subprocess
import sys

import numpy as np

import sim3fit
from sim3fit import _core

package = pathlib.Path(sim3fit.__file__).parent
names = sorted(p.name for p in package.iterdir())
for wanted in ("py.typed", "_core.pyi", "_core.py"):
    assert wanted in names, (wanted, names)
assert any(n.startswith("_core_base.") for n in names) and any(n.startswith("_cpu.") for n in names), names
assert "site-packages" in str(package), package  # the wheel's, not the source tree
rng = np.random.default_rng(0)
src = rng.normal(size=(20, 3))
T = sim3fit.Similarity.from_rotvec([0.1, -0.2, 0.3], [1.0, 2.0, 3.0], 1.5)
fit = sim3fit.fit_similarity(src, T.apply(src) + 1e-6 * rng.normal(size=(20, 3)))
assert fit.converged and abs(fit.s - 1.5) < 1e-5
# every subpackage is in the wheel, with its newest modules
import sim3fit.cli  # noqa: E402
import sim3fit.geodesy  # noqa: E402
import sim3fit.io  # noqa: E402
import sim3fit.trajectory as tj  # noqa: E402

for name in ("rpe", "kitti_error", "estimate_time_offset", "associate", "align_robust"):
    assert callable(getattr(tj, name)), name
print(f"sim3fit {importlib.metadata.version('sim3fit')}: {len(names)} files, core {_core.VARIANT}, fit ok")
if os.environ.get("SIM3FIT_CORE") is None:
    subprocess.run([sys.executable, __file__], env=dict(os.environ, SIM3FIT_CORE="base"), check=True)
    out = subprocess.run([sys.executable, "-m", "sim3fit.cli", "--version"], capture_output=True, text=True, check=True)
    print(out.stdout.strip())
