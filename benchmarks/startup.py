"""Fresh processes: `import sim3fit` alone, and import plus the first ML fit (N = 10), each in a
new interpreter, several times (there is no JIT: the first fit costs what every fit costs)."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys

IMPORT = "import time; t = time.perf_counter(); import sim3fit; print(time.perf_counter() - t)"
FIRST_FIT = ("import time; t = time.perf_counter(); import sim3fit, numpy as np; "
             "r = np.random.default_rng(0); x = r.normal(size=(10, 3)); "
             "f = sim3fit.fit_similarity(x, 2 * x + 1 + 0.01 * r.normal(size=(10, 3)), 1e-4, 1e-4); "
             "assert f.converged; print(time.perf_counter() - t)")
NUMPY_SCIPY = ("import time; t = time.perf_counter(); import numpy, scipy.spatial.transform, scipy.stats; "
               "print(time.perf_counter() - t)")


def timed(code, runs):
    out = []
    for _ in range(runs):
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
        out.append(float(done.stdout.strip().splitlines()[-1]))
    return {"median": statistics.median(out), "min": min(out), "max": max(out), "runs": out}


def run(runs=7):
    return {"import sim3fit": timed(IMPORT, runs), "import + first ml fit": timed(FIRST_FIT, runs),
            "import numpy + scipy alone": timed(NUMPY_SCIPY, runs)}


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
