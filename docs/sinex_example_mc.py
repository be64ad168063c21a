"""The table under the example of docs/sinex.md: its network over 1000 noise draws, fitted with
the full covariance and with the diagonal blocks only.

    python docs/sinex_example_mc.py [--draws 1000]

Runs the example's set-up (everything before the SINEX files are written) from docs/sinex.md
itself, then draws new noise for both campaigns from np.random.default_rng(2).
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import numpy as np
from scipy import stats
from scipy.spatial.transform import Rotation

import sim3fit
from sim3fit.geodesy.sinex import diagonal_blocks


def setup():
    text = (Path(__file__).parent / "sinex.md").read_text()
    code = re.findall(r"```python\n(.*?)```", text, flags=re.S)[-1]
    namespace = {}
    exec(code.split("folder = Path")[0], namespace)
    return namespace


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=1000)
    args = ap.parse_args(argv)
    ns = setup()
    stations, V1, V2, truth, n = ns["stations"], ns["V1"], ns["V2"], ns["truth"], ns["n"]
    rng = np.random.default_rng(2)
    L1, L2 = np.linalg.cholesky(V1), np.linalg.cholesky(V2)
    c = stations.mean(axis=0)
    res = {"full covariance": [], "diagonal blocks": []}
    for _ in range(args.draws):
        x1 = stations + (L1 @ rng.standard_normal(3 * n)).reshape(n, 3)
        x2 = truth.apply(stations) + (L2 @ rng.standard_normal(3 * n)).reshape(n, 3)
        for name, (A, B) in (("full covariance", (V1, V2)), ("diagonal blocks", (diagonal_blocks(V1), diagonal_blocks(V2)))):
            f = sim3fit.fit_similarity(x1, x2, A, B)
            assert f.converged, f.message
            omega = Rotation.from_matrix(f.R @ truth.R.T).as_rotvec()
            err = np.r_[omega, f.t - truth.t, f.s - truth.s]
            Rc = f.R @ c
            J = np.hstack([-f.s * np.array([[0, -Rc[2], Rc[1]], [Rc[2], 0, -Rc[0]], [-Rc[1], Rc[0], 0]]),
                           np.eye(3), Rc[:, None]])
            shift_err = f.transform.apply(c) - truth.apply(c)
            res[name].append((err, f.covariance_apriori, shift_err, np.sqrt(np.diag(J @ f.covariance_apriori @ J.T)),
                              f.p_value))
    print("| fit | RMS error of the centroid shift (x, y, z) | claimed | RMS error of s | claimed | "
          "95% regions of (ω, t, s) | P(p < 0.05) with no deformation |")
    print("|---|---|---|---|---|---|---|")
    for name, r in res.items():
        E, C, S, SE, P = (np.array([x[k] for x in r]) for k in range(5))
        d2 = np.einsum("bi,bij,bj->b", E, np.linalg.inv(C), E)
        mm = lambda v: ", ".join(f"{x * 1000:.2f}" for x in v)
        print(f"| {name} | {mm(np.sqrt((S ** 2).mean(0)))} mm | {mm(SE.mean(0))} mm | "
              f"{np.sqrt((E[:, 6] ** 2).mean()) * 1e9:.1f} ppb | {np.sqrt(C[:, 6, 6].mean()) * 1e9:.1f} ppb | "
              f"{100 * np.mean(d2 <= stats.chi2.ppf(0.95, 7)):.1f}% | {100 * np.mean(P < 0.05):.1f}% |")


if __name__ == "__main__":
    main()
