"""Threads over points: the threaded kernels against the serial ones (bit for bit), the chunked
input checks against the exact ones, and the threaded kernels loaded from numba's cache in a
fresh process (numba issue #8578 made a cached serial-calls-parallel kernel crash there)."""

import json
import os
import subprocess
import sys
import textwrap

import numba
import numpy as np
import pytest

import sim3fit
from sim3fit import _kernels as K
from sim3fit import fit as fit_module
from sim3fit.problems import random_problem

C = K.CHUNK
# sizes around the chunk boundaries, and one beyond the public layer's threshold
SIZES = (10, C - 1, C, C + 1, 3 * C + 5)


def _arrays(p, shared_src=False, shared_dst=False):
    Vs = p.src_cov[:1].copy() if shared_src else p.src_cov
    Vd = p.dst_cov[:1].copy() if shared_dst else p.dst_cov
    return p.src, p.dst, np.ascontiguousarray(Vs), np.ascontiguousarray(Vd)


def _assert_identical(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("shared", [(False, False), (True, True), (False, True)])
def test_threaded_kernels_are_bit_identical_to_serial(n, shared):
    p = random_problem(n, n=n, noise=0.05, condition=100.0)
    args = _arrays(p, *shared)
    for nfree in (7, 6):
        serial = K.fit_ml(*args, nfree, 100, 0.0)
        threaded = K.fit_ml_threads(*args, nfree, 100, 0.0)
        assert serial[0][K.I_CODE] == K.OK and serial[0][K.I_STATUS] == K.CONVERGED
        _assert_identical(serial, threaded)
        _assert_identical(K.fit_isotropic(*args, nfree), K.fit_isotropic_threads(*args, nfree))


def test_public_fit_same_on_one_and_two_threads():
    n = fit_module.THREADS_MIN_POINTS + 123
    p = random_problem(3, n=n, noise=0.02, condition=30.0)
    before = numba.get_num_threads()
    try:
        fits = {}
        for threads in sorted({1, numba.config.NUMBA_NUM_THREADS}):
            numba.set_num_threads(threads)
            fits[threads] = [sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method=m)
                             for m in ("ml", "isotropic")]
    finally:
        numba.set_num_threads(before)
    ref = fits[1]
    for other in fits.values():
        for a, b in zip(ref, other):
            np.testing.assert_array_equal(a.R, b.R)
            np.testing.assert_array_equal(a.t, b.t)
            assert a.s == b.s and a.cost == b.cost and a.iterations == b.iterations
            np.testing.assert_array_equal(a.covariance, b.covariance)
    assert ref[0].converged
    assert np.isclose(ref[0].s, p.truth.s, rtol=1e-3)


def _bad_problem(n, seed=0):
    p = random_problem(seed, n=n, noise=0.01, condition=10.0)
    return p.src.copy(), p.dst.copy(), p.src_cov.copy(), p.dst_cov.copy()


@pytest.mark.parametrize("kernel", ["serial", "threads"])
def test_first_problem_is_reported_whatever_the_chunk(kernel):
    """The checks run chunk by chunk (and in parallel); the problem reported must be the one the
    exact, sequential rules name: points before src_cov before dst_cov, lowest index first."""
    fit = K.fit_ml if kernel == "serial" else K.fit_ml_threads
    n = 3 * C + 7
    src, dst, Vs, Vd = _bad_problem(n)
    vs_saved = Vs[2 * C + 1].copy()
    Vd[C + 3] = -Vd[C + 3]            # dst_cov not PSD, in chunk 1
    Vs[2 * C + 1, 0, 1] += 1.0        # src_cov asymmetric, in chunk 2
    dst[3 * C + 2, 1] = np.inf        # a point, in the last chunk
    src[3 * C + 2, 2] = 1e200         # same point: dst's inf comes first (coordinate 1 < 2)
    info = fit(src, dst, Vs, Vd, 7, 100, 0.0)[0]
    assert (info[K.I_CODE], info[K.I_INDEX]) == (K.DST_NONFINITE, 3 * C + 2)
    dst[3 * C + 2, 1] = 0.0
    info = fit(src, dst, Vs, Vd, 7, 100, 0.0)[0]
    assert (info[K.I_CODE], info[K.I_INDEX], info[K.I_RATIO]) == (K.SRC_RANGE, 3 * C + 2, 1e200)
    src[3 * C + 2, 2] = 0.0
    info = fit(src, dst, Vs, Vd, 7, 100, 0.0)[0]
    assert (info[K.I_CODE], info[K.I_INDEX], info[K.I_DEFECT]) == (K.SRC_COV_DEFECT, 2 * C + 1, K.DEFECT_ASYMMETRIC)
    Vs[2 * C + 1] = vs_saved
    info = fit(src, dst, Vs, Vd, 7, 100, 0.0)[0]
    assert (info[K.I_CODE], info[K.I_INDEX], info[K.I_DEFECT]) == (K.DST_COV_DEFECT, C + 3, K.DEFECT_NOT_PSD)
    Vd[C + 3] = -Vd[C + 3]
    assert fit(src, dst, Vs, Vd, 7, 100, 0.0)[0][K.I_CODE] == K.OK


def test_public_error_names_the_point_in_a_late_chunk():
    n = fit_module.THREADS_MIN_POINTS + 10
    src, dst, Vs, Vd = _bad_problem(n, seed=1)
    Vs[n - 2, 2, 2] = np.nan
    with pytest.raises(ValueError, match=rf"src_cov contains NaN or Inf \(first at point {n - 2}\)") as err:
        sim3fit.fit_similarity(src, dst, Vs, Vd)
    assert err.value.index == n - 2


def _matrices(rng):
    """Covariances on both sides of every acceptance rule of _defect."""
    out = []
    for scale in (0.0, 1e-160, 1e-150, 1e-3, 1.0, 1e150, 1e151):
        A = rng.standard_normal((3, 3))
        out.append(scale * (A @ A.T))
    base = np.diag([1.0, 0.5, 0.25])
    for eps in (0.0, 0.5e-9, 2e-9, 1e-6):
        M = base.copy()
        M[0, 1] += eps
        out.append(M)
    for neg in (-0.5e-10, -2e-10, -1e-3):
        w = np.array([1.0, 0.3, neg])
        Q = np.linalg.qr(rng.standard_normal((3, 3)))[0]
        out.append((Q * w) @ Q.T)
    singular = np.outer([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    out.append(singular)
    out.append(singular * 1e140)
    for bad in (np.nan, np.inf, -np.inf):
        M = base.copy()
        M[2, 1] = bad
        out.append(M)
    out.append(-base)
    return np.array(out)


def test_branch_free_covariance_check_agrees_with_defect():
    rng = np.random.default_rng(5)
    V = np.concatenate([_matrices(rng), _matrices(rng) * 7.3])
    expected = np.array([K._defect(V[i]) == 0 for i in range(len(V))])
    got = np.array([K._cov_ok(V, i) for i in range(len(V))])
    np.testing.assert_array_equal(got, expected)
    # both outcomes are exercised, and each defect kind is among the rejected
    kinds = {K._defect(V[i]) for i in range(len(V))}
    assert kinds == {0, K.DEFECT_NONFINITE, K.DEFECT_ASYMMETRIC, K.DEFECT_NOT_PSD, K.DEFECT_RANGE}
    assert K._first_bad_cov(V, 0, len(V)) == int(np.argmin(expected))


_RELOAD_SCRIPT = textwrap.dedent("""
    import json, numpy as np, sim3fit
    from sim3fit import _kernels as K, fit as F
    from sim3fit.problems import random_problem
    p = random_problem(11, n=F.THREADS_MIN_POINTS + 1, noise=0.02)
    a = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    b = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method="isotropic")
    q = random_problem(12, n=10)
    c = sim3fit.fit_similarity_batch(np.stack([q.src] * 4), np.stack([q.dst] * 4), q.src_cov, q.dst_cov)
    print(json.dumps({"s": [a.s, b.s, float(c.s[0])], "converged": bool(a.converged),
                      "hits": {f.__name__: sum(f.stats.cache_hits.values())
                               for f in (K.fit_ml_threads, K.fit_isotropic_threads, K.fit_ml_batch)}}))
""")


def test_threaded_kernels_load_from_cache_in_a_fresh_process():
    """The crash of numba #8578 only shows when a kernel is loaded from the cache: run the
    threaded and batch kernels in fresh interpreters (the first may compile, the second loads)."""
    env = dict(os.environ)
    env.pop("NUMBA_DISABLE_JIT", None)
    runs = []
    for _ in range(2):
        done = subprocess.run([sys.executable, "-c", _RELOAD_SCRIPT], capture_output=True, text=True,
                              env=env, timeout=900)
        assert done.returncode == 0, done.stderr[-2000:]
        runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    assert runs[0]["s"] == runs[1]["s"] and runs[1]["converged"]
    assert all(h >= 1 for h in runs[1]["hits"].values()), runs[1]["hits"]


def test_concurrent_large_fits_from_python_threads():
    """Two threads fitting at once: one may take numba's threads, the other runs serially (a
    concurrent parallel launch would abort the process under numba's workqueue layer); both
    give the serial kernel's result."""
    from concurrent.futures import ThreadPoolExecutor

    n = fit_module.THREADS_MIN_POINTS + 50
    problems = [random_problem(20 + i, n=n, noise=0.02) for i in range(4)]
    with ThreadPoolExecutor(max_workers=2) as ex:
        fits = list(ex.map(lambda p: sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov), problems))
    for p, f in zip(problems, fits):
        ref = K.fit_ml(p.src, p.dst, p.src_cov, p.dst_cov, 7, 100, 0.0)
        np.testing.assert_array_equal(f.R, ref[1])
        assert f.cost == ref[4] and f.converged


def test_readonly_and_strided_inputs_reuse_the_compiled_kernels():
    """Read-only, Fortran-ordered or strided arrays are copied to the layout the kernels are
    compiled for, instead of making numba compile (and cache) another copy of each kernel."""
    p = random_problem(30, n=40, noise=0.01)
    src = np.asfortranarray(p.src)
    dst = p.dst.copy()
    dst.flags.writeable = False
    Vs = np.repeat(p.src_cov, 2, axis=0)[::2]   # strided
    before = {f: len(f.signatures) for f in (K.fit_ml, K.fit_ml_batch)}
    fit = sim3fit.fit_similarity(src, dst, Vs, p.dst_cov)
    ref = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    assert fit.cost == ref.cost
    wide = np.zeros((2, 40, 6))
    wide[..., ::2] = p.src
    batch = sim3fit.fit_similarity_batch(wide[..., ::2], np.stack([dst, dst]), Vs, p.dst_cov)
    assert batch.cost[0] == ref.cost
    after = {f: len(f.signatures) for f in (K.fit_ml, K.fit_ml_batch)}
    for f in before:
        assert after[f] <= max(before[f], 1), f"{f.__name__} compiled a new signature"
