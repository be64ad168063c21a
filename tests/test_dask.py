"""sim3fit.dask: the in-memory batch's results, bit for bit, block by block, on a real cluster."""

import warnings

import numpy as np
import pytest

import sim3fit
from sim3fit.problems import random_problem

da = pytest.importorskip("dask.array")
dask = pytest.importorskip("dask")
import sim3fit.dask as sd  # noqa: E402

FIELDS = ("R", "t", "s", "cost", "covariance", "covariance_apriori", "iterations", "converged", "status", "dof",
          "n_points")


def problems(B=30, N=11, seed=0):
    ps = [random_problem(seed + b, n=N, noise=0.02, condition=100.0, offset=(b % 3) * 1e6) for b in range(B)]
    src, dst, Vs, Vd = (np.stack([getattr(p, k) for p in ps]) for k in ("src", "dst", "src_cov", "dst_cov"))
    bad = {4: "nan", 9: "collinear", 13: "not psd"}
    src[4 % B, 2, 1] = np.nan
    src[9 % B] = np.outer(np.arange(N), [1.0, 2.0, 3.0])
    Vd[13 % B, 5] = -Vd[13 % B, 5]
    assert bad
    return src, dst, Vs, Vd


def assert_same(got, ref):
    for name in FIELDS:
        assert np.array_equal(getattr(got, name), getattr(ref, name)), name
    assert got.message == ref.message and got.warnings == ref.warnings
    assert (got.method, got.parameters, got.fix_scale) == (ref.method, ref.parameters, ref.fix_scale)


@pytest.mark.parametrize("form", ["per-point", "shared", "none", "variances"])
@pytest.mark.parametrize("ragged", [False, True])
def test_blocks_equal_the_in_memory_batch(form, ragged):
    src, dst, Vs, Vd = problems()
    B, N = src.shape[:2]
    covs = {"per-point": (Vs, Vd), "shared": (np.diag([1.0, 2.0, 3.0]), Vd[0]), "none": (None, None),
            "variances": (Vs[..., 0, 0], 0.25)}[form]
    kw = {"n_points": np.random.default_rng(1).integers(2, N + 1, size=B)} if ragged else {}
    ref = sim3fit.fit_similarity_batch(src, dst, *covs, **kw)
    lazy = sd.fit_similarity_batch(da.from_array(src, chunks=(7, N, 3)), dst, *covs, chunks=7, **kw)
    assert len(lazy) == B and len(lazy._blocks) == 5
    assert_same(lazy.compute(scheduler="threads"), ref)
    R, status, message = dask.compute(lazy.R, lazy.status, lazy.message, scheduler="sync")
    assert np.array_equal(R, ref.R) and np.array_equal(status, ref.status) and tuple(message) == ref.message
    assert np.array_equal(lazy.noise_level.compute(), ref.noise_level)
    assert np.array_equal(lazy.std_errors.compute(), ref.std_errors)
    if not ragged:  # the failures stay on their rows
        expected = {4: sim3fit.batch.BAD_INPUT, 9: sim3fit.batch.DEGENERATE}
        if form == "per-point":
            expected[13] = sim3fit.batch.BAD_INPUT
        assert {b: ref.status[b] for b in expected} == expected
        assert ref.converged.sum() == B - len(expected)


def test_nothing_runs_until_computed():
    src, dst, Vs, Vd = problems(B=12)
    calls = []

    def source(block):
        calls.append(len(block))
        return block

    lazy_src = da.from_array(src, chunks=(4, 11, 3)).map_blocks(source, dtype=float, meta=np.empty((0, 0, 0)))
    lazy = sd.fit_similarity_batch(lazy_src, dst, da.from_array(Vs, chunks=(4, 11, 3, 3)), Vd)
    assert calls == [] and "lazy" in repr(lazy)
    kept = lazy.persist(scheduler="sync")
    assert sorted(calls) == [4, 4, 4]
    assert_same(kept.compute(scheduler="sync"), sim3fit.fit_similarity_batch(src, dst, Vs, Vd))
    assert sorted(calls) == [4, 4, 4]  # persisted: not read again


def test_method_and_shape_errors_are_raised_at_once():
    src, dst, Vs, Vd = problems(B=6)
    with pytest.raises(ValueError, match="method must be one of"):
        sd.fit_similarity_batch(src, dst, method="umeyama")
    with pytest.raises(ValueError, match=r"src must have shape \(B, N, 3\)"):
        sd.fit_similarity_batch(src[..., :2], dst[..., :2])
    with pytest.raises(ValueError, match="src and dst must have the same shape"):
        sd.fit_similarity_batch(src, dst[:5])
    with pytest.raises(ValueError, match=r"n_points must have shape \(6,\)"):
        sd.fit_similarity_batch(src, dst, n_points=[3, 3])
    with pytest.raises(ValueError, match="src_cov"):
        sd.fit_similarity_batch(src, dst, np.ones((5, 3)), None)
    with pytest.raises(ValueError, match="ambiguous|None"):
        sd.fit_similarity_batch(src, dst, Vs[0], None)


def test_a_local_cluster_gives_the_same_bits():
    distributed = pytest.importorskip("distributed")
    src, dst, Vs, Vd = problems(B=40)
    ref = sim3fit.fit_similarity_batch(src, dst, Vs, Vd, method="ml")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, silence_logs=40) as cluster, \
            distributed.Client(cluster) as client:
        lazy = sd.fit_similarity_batch(da.from_array(src, chunks=(10, 11, 3)), da.from_array(dst, chunks=(10, 11, 3)),
                                       da.from_array(Vs, chunks=(10, 11, 3, 3)), Vd)
        got = lazy.compute()
        workers = client.run(lambda: __import__("os").getpid())
    assert len(set(workers.values())) == 2
    assert_same(got, ref)


def test_the_in_memory_batch_given_dask_arrays_says_so_and_names_sim3fit_dask():
    import dask.array as da

    p = [random_problem(40 + b, n=6, noise=0.01) for b in range(4)]
    src, dst = np.stack([q.src for q in p]), np.stack([q.dst for q in p])
    with pytest.warns(sim3fit.DaskArrayWarning, match=r"^src is a Dask array: sim3fit.fit_similarity_batch computes "
                      r"it into this process's memory \(0.000576 MB\) and fits it here; "
                      r"sim3fit.dask.fit_similarity_batch fits it block by block"):
        r = sim3fit.fit_similarity_batch(da.from_array(src, chunks=2), dst)
    np.testing.assert_array_equal(r.R, sim3fit.fit_similarity_batch(src, dst).R)  # the same numbers
    with pytest.warns(sim3fit.DaskArrayWarning, match=r"^dst_cov is a Dask array"):
        sim3fit.fit_similarity_batch(src, dst, 1.0, da.ones((4, 6)))
    with warnings.catch_warnings():
        warnings.simplefilter("error", sim3fit.DaskArrayWarning)
        sd.fit_similarity_batch(da.from_array(src, chunks=2), da.from_array(dst, chunks=2)).compute()


def test_batch_shapes_that_are_ambiguous_at_three_problems_of_three_points_are_refused():
    p = [random_problem(10 + b, n=3, noise=0.01) for b in range(3)]
    src, dst = np.stack([q.src for q in p]), np.stack([q.dst for q in p])
    for shape in ((3, 3), (3, 3, 3)):
        with pytest.raises(ValueError, match=r"is ambiguous for a batch of 3 problems of 3 points"):
            sim3fit.fit_similarity_batch(src, dst, np.ones(shape), 1.0)
        with pytest.raises(ValueError, match=r"is ambiguous for a batch of 3 problems of 3 points"):
            sd.fit_similarity_batch(src, dst, np.ones(shape), 1.0)
    r = sim3fit.fit_similarity_batch(src, dst, np.broadcast_to(np.eye(3), (1, 1, 3, 3)), 1.0)  # unambiguous
    assert r.converged.all()


def test_dask_takes_a_shared_covariance_held_by_dask_as_one_matrix_for_every_block():
    ps = [random_problem(20 + b, n=8, noise=0.01) for b in range(12)]
    src, dst = np.stack([q.src for q in ps]), np.stack([q.dst for q in ps])
    shared = ps[0].src_cov  # (N, 3, 3) shared by the problems
    ref = sim3fit.fit_similarity_batch(src, dst, shared, ps[0].dst_cov)
    for chunks in ((8, 3, 3), (2, 3, 3), (1, 3, 3)):
        got = sd.fit_similarity_batch(src, dst, da.from_array(shared, chunks=chunks), ps[0].dst_cov,
                                      chunks=4).compute(scheduler="sync")
        assert np.array_equal(got.R, ref.R) and np.array_equal(got.covariance, ref.covariance)


@pytest.mark.parametrize("kw, message", [
    (dict(threads=0), "threads must be a positive integer"),
    (dict(n_points=[3, 99, 3]), r"n_points\[1\] = 99 is outside \[0, 5\]"),
    (dict(chunks=0), "chunks must be a positive integer"),
])
def test_dask_checks_options_when_called(kw, message):
    src = np.zeros((3, 5, 3))
    with pytest.raises(ValueError, match=message):
        sd.fit_similarity_batch(src, src, **kw)


@pytest.mark.parametrize("src, message", [(None, "src is required, got None"), ("abc", "src must be numeric")])
def test_dask_names_a_bad_src(src, message):
    with pytest.raises(ValueError, match=message):
        sd.fit_similarity_batch(src, np.zeros((3, 5, 3)))


def test_parameters_rigid_is_fix_scale_on_dask_too():
    ps = [random_problem(80 + b, n=8, noise=0.01) for b in range(4)]
    src, dst = np.stack([q.src for q in ps]), np.stack([q.dst for q in ps])
    got = sd.fit_similarity_batch(da.from_array(src, chunks=2), da.from_array(dst, chunks=2),
                                  parameters="rigid").compute(scheduler="sync")
    assert np.array_equal(got.R, sim3fit.fit_similarity_batch(src, dst, parameters="rigid").R) and got.fix_scale
    with pytest.warns(DeprecationWarning, match=r"^sim3fit.dask.fit_similarity_batch\(fix_scale=\.\.\.\) is "
                                                r"deprecated: use parameters='rigid'"):
        old = sd.fit_similarity_batch(da.from_array(src, chunks=2), da.from_array(dst, chunks=2), fix_scale=True)
    assert np.array_equal(old.compute(scheduler="sync").R, got.R) and old.parameters == "rigid"
