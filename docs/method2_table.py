"""The iteration-count table of docs/method2.md (§11): FNS from the isotropic start and from the
identity, and the rotation-only LM, on seeded random problems.

    python docs/method2_table.py
"""

import numpy as np

from sim3fit._fns import fns_rotation

# --------------------------------------------------------------------------------------------
# reproducible iteration-count table (docs/method2.md):  python -m sim3fit._fns
# --------------------------------------------------------------------------------------------


def _random_rotation(rng, angle=None):
    from scipy.spatial.transform import Rotation

    if angle is None:
        return Rotation.random(random_state=rng).as_matrix()
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(angle * axis).as_matrix()


def _random_cov(rng, n, cond):
    """n random SPD 3x3 matrices with eigenvalues log-uniform in [1/cond, 1] (max exactly 1)."""
    from scipy.spatial.transform import Rotation

    Q = Rotation.random(n, random_state=rng).as_matrix()
    lam = np.exp(rng.uniform(-np.log(cond), 0.0, size=(n, 3)))
    lam[:, 0] = 1.0
    lam[:, 2] = 1.0 / cond
    return np.einsum("nij,nj,nkj->nik", Q, lam, Q)


def _random_problem(rng, n, angle=None, cond=10.0, sigma=0.01, exact_src=False):
    R = _random_rotation(rng, angle)
    x = rng.normal(size=(n, 3))
    V = np.zeros((n, 3, 3)) if exact_src else _random_cov(rng, n, cond)
    Vp = _random_cov(rng, n, cond)
    def noise(C):
        # sample N(0, sigma^2 C) by the eigen-decomposition (C may be singular)
        w, E = np.linalg.eigh(C)
        z = rng.normal(size=(n, 3)) * np.sqrt(np.clip(w, 0, None))
        return sigma * np.einsum("nij,nj->ni", E, z)
    u = x + noise(V)
    up = x @ R.T + noise(Vp)
    return u, up, V, Vp, R


def _table(n_per_category=125, seed=20110601):
    rng = np.random.default_rng(seed)
    cats = [
        ("random R, cond 10, σ=0.01", dict(angle=None, cond=10.0, sigma=0.01)),
        ("small angle 1e-3 rad", dict(angle=1e-3, cond=10.0, sigma=0.01)),
        ("near 180° (π − 1e-6)", dict(angle=np.pi - 1e-6, cond=10.0, sigma=0.01)),
        ("random R, cond 1e4", dict(angle=None, cond=1e4, sigma=0.01)),
        ("random R, cond 1e4, σ=0.1", dict(angle=None, cond=1e4, sigma=0.1)),
        ("one set exact (V = 0), cond 1e3", dict(angle=None, cond=1e3, sigma=0.01, exact_src=True)),
        ("nearly exact, σ=1e-9, cond 1e3", dict(angle=None, cond=1e3, sigma=1e-9)),
        ("N = 3, cond 100, σ=0.01", dict(angle=None, cond=100.0, sigma=0.01, n=(3, 4))),
        ("stress: N = 3..10, cond 1e4, σ=0.3", dict(angle=None, cond=1e4, sigma=0.3, n=(3, 11))),
    ]
    rows = []
    for name, kw in cats:
        kw = dict(kw)
        nrange = kw.pop("n", (3, 201))
        its = {"isotropic": [], "identity": [], "LM": []}
        fails = {"isotropic": 0, "identity": 0, "LM": 0}
        relaxed = {"isotropic": 0, "identity": 0, "LM": 0}
        worst = 0.0  # largest FNS–LM rotation difference where both converged (radians)
        for _ in range(n_per_category):
            n = int(rng.integers(*nrange))
            u, up, V, Vp, _R = _random_problem(rng, n, **kw)
            R_fns = None
            for start, q0 in (("isotropic", None), ("identity", (1.0, 0.0, 0.0, 0.0))):
                R, it, ok, msg = fns_rotation(u, up, V, Vp, q0=q0)
                its[start].append(it)
                fails[start] += not ok
                relaxed[start] += "step factor reduced" in msg
                if start == "isotropic" and ok:
                    R_fns = R
            # the same problem by the rotation-only LM of Method 3 (sim3fit.fit_rotation)
            from sim3fit import fit_rotation
            from sim3fit.transform import rotation_angle

            lm = fit_rotation(u, up, V, Vp, solver="lm")
            its["LM"].append(lm.iterations)
            fails["LM"] += not lm.converged
            if lm.converged and R_fns is not None:
                worst = max(worst, rotation_angle(R_fns @ lm.R.T))
        rows.append((name, its, fails, relaxed, worst))
    return rows


def _main():  # pragma: no cover - exercised by hand / docs
    import time

    t0 = time.perf_counter()
    rows = _table()
    print("| category | solver (start) | runs | not converged | relaxed (μ < 1) | iterations: min | median | mean | max | max FNS–LM difference [rad] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    total = 0
    for name, its, fails, relaxed, worst in rows:
        for start in ("isotropic", "identity", "LM"):
            a = np.asarray(its[start])
            total += a.size
            label = "LM (SVD start)" if start == "LM" else f"FNS ({start})"
            diff = f"{worst:.1e}" if start == "LM" else ""
            print(f"| {name} | {label} | {a.size} | {fails[start]} | {relaxed[start] if start != 'LM' else ''} | "
                  f"{a.min()} | {np.median(a):g} | {a.mean():.2f} | {a.max()} | {diff} |")
    print(f"\n{total} runs on {total // 3} problems in {time.perf_counter() - t0:.1f} s "
          "(seed 20110601, max_iter 100, FNS tol 1e-12, LM to machine precision)")


if __name__ == "__main__":  # pragma: no cover
    _main()
