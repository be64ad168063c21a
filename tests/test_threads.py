"""Threads: a fit is bit for bit the same on any number of threads (fixed chunks of the core's
thread layer), the chunked input checks name the same point as the exact sequential rules, the
branch-free covariance test agrees with the exact one, and concurrent fits from Python threads."""

import numpy as np
import pytest

import sim3fit
from sim3fit import _core, _core_testing
from sim3fit import fit as fit_module
from sim3fit.problems import random_problem

C = _core.CHUNK
# sizes around the chunk boundaries, and one beyond the threshold for threads
SIZES = (10, C - 1, C, C + 1, 3 * C + 5, fit_module.THREADS_MIN_POINTS + 7)


def _arrays(p, shared_src=False, shared_dst=False):
    Vs = p.src_cov[:1].copy() if shared_src else p.src_cov
    Vd = p.dst_cov[:1].copy() if shared_dst else p.dst_cov
    return p.src, p.dst, np.ascontiguousarray(Vs), np.ascontiguousarray(Vd)


def _assert_identical(a, b):
    """Two results of the core (sim3fit._core.Fit): their FitInfo, arrays and numbers."""
    for name in ("code", "index", "iterations", "status", "nbad", "reflection", "collinearity", "singular_h"):
        assert getattr(a.info, name) == getattr(b.info, name), name
    for name in ("R", "t", "s", "cost", "covariance_apriori", "covariance", "gradient"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("shared", [(False, False), (True, True), (False, True)])
def test_fits_are_bit_identical_on_one_two_and_three_threads(n, shared):
    p = random_problem(n, n=n, noise=0.05, condition=100.0)
    args = _arrays(p, *shared)
    for nfree in (7, 6):
        serial = _core.fit_ml(*args, nfree, 100, 0.0, 1)
        assert serial.info.code == _core.ProblemCode.OK and serial.info.status == _core.LmStatus.CONVERGED
        for threads in (2, 3):
            _assert_identical(serial, _core.fit_ml(*args, nfree, 100, 0.0, threads))
            _assert_identical(_core.fit_isotropic(*args, nfree, 1), _core.fit_isotropic(*args, nfree, threads))


def test_public_fit_same_on_one_and_two_threads():
    n = fit_module.THREADS_MIN_POINTS + 123
    p = random_problem(3, n=n, noise=0.02, condition=30.0)
    before = sim3fit.get_num_threads()
    try:
        fits = {}
        for threads in (1, 2):
            sim3fit.set_num_threads(threads)
            fits[threads] = [sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method=m)
                             for m in ("ml", "isotropic")]
        fits[3] = [sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, method=m, threads=3)
                   for m in ("ml", "isotropic")]
    finally:
        sim3fit.set_num_threads(before)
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


@pytest.mark.parametrize("threads", [1, 2])
def test_first_problem_is_reported_whatever_the_chunk(threads):
    """The checks run chunk by chunk (and in parallel); the problem reported must be the one the
    exact, sequential rules name: points before src_cov before dst_cov, lowest index first."""
    n = fit_module.THREADS_MIN_POINTS + 7  # beyond the threshold: the checks run on threads

    def fit(src, dst, Vs, Vd, *options):
        info = _core.fit_ml(src, dst, Vs, Vd, *options, threads).info
        return (info.code, info.index, info.defect, info.ratio)

    src, dst, Vs, Vd = _bad_problem(n)
    P, D = _core.ProblemCode, _core.DefectKind
    vs_saved = Vs[2 * C + 1].copy()
    Vd[C + 3] = -Vd[C + 3]            # dst_cov not PSD, in chunk 1
    Vs[2 * C + 1, 0, 1] += 1.0        # src_cov asymmetric, in chunk 2
    dst[3 * C + 2, 1] = np.inf        # a point, in the last chunk
    src[3 * C + 2, 2] = 1e200         # same point: dst's inf comes first (coordinate 1 < 2)
    assert fit(src, dst, Vs, Vd, 7, 100, 0.0)[:2] == (P.DST_NONFINITE, 3 * C + 2)
    dst[3 * C + 2, 1] = 0.0
    code, index, _, ratio = fit(src, dst, Vs, Vd, 7, 100, 0.0)
    assert (code, index, ratio) == (P.SRC_RANGE, 3 * C + 2, 1e200)
    src[3 * C + 2, 2] = 0.0
    assert fit(src, dst, Vs, Vd, 7, 100, 0.0)[:3] == (P.SRC_COV_DEFECT, 2 * C + 1, D.ASYMMETRIC)
    Vs[2 * C + 1] = vs_saved
    assert fit(src, dst, Vs, Vd, 7, 100, 0.0)[:3] == (P.DST_COV_DEFECT, C + 3, D.NOT_PSD)
    Vd[C + 3] = -Vd[C + 3]
    assert fit(src, dst, Vs, Vd, 7, 100, 0.0)[0] == P.OK


def test_public_error_names_the_point_in_a_late_chunk():
    n = fit_module.THREADS_MIN_POINTS + 10
    src, dst, Vs, Vd = _bad_problem(n, seed=1)
    Vs[n - 2, 2, 2] = np.nan
    with pytest.raises(ValueError, match=rf"src_cov contains NaN or Inf \(first at point {n - 2}\)") as err:
        sim3fit.fit_similarity(src, dst, Vs, Vd)
    assert err.value.index == n - 2


def _matrices(rng):
    """Covariances on both sides of every acceptance rule of the core's covariance_defect."""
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
    V = np.ascontiguousarray(V)
    kinds = [_core_testing.covariance_defect(V[i]) for i in range(len(V))]
    expected = np.array([k == _core.DefectKind.NONE for k in kinds])
    got = np.array([_core_testing.covariance_ok(V[i]) for i in range(len(V))])
    np.testing.assert_array_equal(got, expected)
    # both outcomes are exercised, and each defect kind is among the rejected
    assert set(kinds) == set(_core.DefectKind)
    # the same verdicts from the check the public layer calls (sim3fit._validate, all matrices at
    # once) and from its slow numpy twin
    import twins
    from sim3fit._validate import covariance_defects
    np.testing.assert_array_equal(covariance_defects(V), [int(k) for k in kinds])
    np.testing.assert_array_equal(twins.covariance_defects(V), [int(k) for k in kinds])


def test_concurrent_large_fits_from_python_threads():
    """Two Python threads fitting at once, each on the core's threads (the GIL is released):
    both give the serial result, bit for bit."""
    from concurrent.futures import ThreadPoolExecutor

    n = fit_module.THREADS_MIN_POINTS + 50
    problems = [random_problem(20 + i, n=n, noise=0.02) for i in range(4)]
    with ThreadPoolExecutor(max_workers=2) as ex:
        fits = list(ex.map(lambda p: sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov), problems))
    for p, f in zip(problems, fits):
        ref = _core.fit_ml(p.src, p.dst, p.src_cov, p.dst_cov, 7, 100, 0.0, 1)
        np.testing.assert_array_equal(f.R, ref.R)
        assert f.cost == ref.cost and f.converged


def test_readonly_and_strided_inputs_give_the_same_fit():
    """Read-only, Fortran-ordered or strided arrays are taken as they are (copied to C order
    where needed) and give the same numbers."""
    p = random_problem(30, n=40, noise=0.01)
    src = np.asfortranarray(p.src)
    dst = p.dst.copy()
    dst.flags.writeable = False
    Vs = np.repeat(p.src_cov, 2, axis=0)[::2]   # strided
    fit = sim3fit.fit_similarity(src, dst, Vs, p.dst_cov)
    ref = sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov)
    assert fit.cost == ref.cost
    wide = np.zeros((2, 40, 6))
    wide[..., ::2] = p.src
    batch = sim3fit.fit_similarity_batch(wide[..., ::2], np.stack([dst, dst]), Vs, p.dst_cov)
    assert batch.cost[0] == ref.cost


def test_batch_is_bit_identical_on_any_thread_count():
    problems = [random_problem(40 + b, n=12, noise=0.02, condition=30.0) for b in range(37)]
    src = np.stack([q.src for q in problems])
    dst = np.stack([q.dst for q in problems])
    Vs = np.stack([q.src_cov for q in problems])
    Vd = np.stack([q.dst_cov for q in problems])
    runs = [sim3fit.fit_similarity_batch(src, dst, Vs, Vd, threads=k) for k in (1, 2, 3)]
    for other in runs[1:]:
        for name in ("R", "t", "s", "cost", "covariance", "iterations", "status"):
            np.testing.assert_array_equal(getattr(runs[0], name), getattr(other, name))


def test_thread_settings_are_checked():
    with pytest.raises(ValueError, match="n must be a positive integer, got 0"):
        sim3fit.set_num_threads(0)
    p = random_problem(1, n=10)
    with pytest.raises(ValueError, match="threads must be a positive integer or None, got -1"):
        sim3fit.fit_similarity(p.src, p.dst, threads=-1)


_FORK_SCRIPT = """
import multiprocessing as mp, numpy as np, sim3fit
from sim3fit.problems import random_problem

def child(q):
    p = random_problem(8, n=sim3fit.THREADS_MIN_POINTS + 5, noise=0.01)
    q.put(sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, threads=4).cost)

if __name__ == "__main__":
    p = random_problem(7, n=sim3fit.THREADS_MIN_POINTS + 5, noise=0.01)
    sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov, threads=4)   # the parent's OpenMP pool
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    proc = ctx.Process(target=child, args=(q,))
    proc.start()
    cost = q.get(timeout=120)
    proc.join(60)
    p = random_problem(8, n=sim3fit.THREADS_MIN_POINTS + 5, noise=0.01)
    print(cost == sim3fit.fit_similarity(p.src, p.dst, p.src_cov, p.dst_cov).cost)
"""


def test_a_forked_child_fits_after_the_parent_used_threads(tmp_path):
    """OpenMP's pool does not survive fork(): a forked child runs on one thread instead of hanging
    (found hanging by review), and gives the same result."""
    import subprocess
    import sys

    script = tmp_path / "fork_fit.py"
    script.write_text(_FORK_SCRIPT)
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "True"
