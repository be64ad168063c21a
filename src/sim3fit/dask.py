"""Batches of problems on Dask: :func:`fit_similarity_batch` over arrays chunked along the problems.

Needs the optional extra ``sim3fit[dask]`` (dask; ``distributed`` for a cluster). Each block of
problems is fitted by the in-memory :func:`sim3fit.fit_similarity_batch` (the compiled core), so a
problem's result is bit for bit the one of the in-memory batch, on any cluster and any chunking.
Nothing runs until the result is computed; a problem that cannot be fitted is reported on its
row (status, converged False, message) and never fails the graph. See docs/dask.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import batch as _batch
from ._validate import _as_float_array, check_gtol, check_max_iter, parameter_set, thread_count

__all__ = ["fit_similarity_batch", "DaskSimilarityFitBatch"]

# The fields of SimilarityFitBatch with one row per problem, as Dask arrays.
_ROW_FIELDS = ("R", "t", "s", "cost", "covariance", "covariance_apriori", "iterations", "converged", "status",
               "message", "warnings")


def _dask():
    try:
        import dask
        import dask.array as da
    except ImportError as e:  # pragma: no cover - the extra is installed in the tests
        raise ImportError("sim3fit.dask needs dask: pip install 'sim3fit[dask]'") from e
    return dask, da


@dataclass(frozen=True, eq=False)
class DaskSimilarityFitBatch:
    """The lazy result of :func:`fit_similarity_batch`: the fields of
    :class:`sim3fit.SimilarityFitBatch` with one row per problem as Dask arrays chunked like the
    input along the problems — R (B, 3, 3), t (B, 3), s (B,), cost (B,), covariance and
    covariance_apriori (B, 7, 7) (6×6 rigid), iterations (B,), converged (B,), status (B,) and,
    as object arrays, message (B,) and warnings (B,) — plus dof and n_points (ints, or (B,)
    Dask arrays for a ragged batch), method and parameters (``fix_scale``: derived, the older name).

    Every field of one block comes from one fit of that block: compute several fields together
    (``dask.compute(res.R, res.t)``, :meth:`compute`, or :meth:`persist` first), or each
    ``.compute()`` of a single field refits the blocks it needs."""

    R: object
    t: object
    s: object
    cost: object
    covariance: object
    covariance_apriori: object
    iterations: object
    converged: object
    status: object
    message: object
    warnings: object
    dof: object
    n_points: object
    method: str
    parameters: str
    _blocks: tuple = field(repr=False)  # the delayed SimilarityFitBatch of each block, in order
    _sizes: tuple = field(repr=False)  # problems per block
    _npar: int = field(repr=False)
    _ragged: bool = field(repr=False)

    def __len__(self):
        return int(self.s.shape[0])

    @property
    def fix_scale(self) -> bool:
        """True for parameters "rigid": the older name, derived from ``parameters``."""
        return self.parameters != "similarity"

    @property
    def noise_level(self):
        """ε̂ = sqrt(2J/dof) per problem (lazy)."""
        _, da = _dask()
        return da.sqrt(2.0 * self.cost / self.dof)

    @property
    def std_errors(self):
        """sqrt(diag(covariance)) per problem (lazy)."""
        _, da = _dask()
        return da.sqrt(da.clip(da.diagonal(self.covariance, axis1=1, axis2=2), 0.0, None))

    def compute(self, **kwargs) -> _batch.SimilarityFitBatch:
        """Fit every block (one task each) and gather the in-memory SimilarityFitBatch on the
        client; keyword arguments go to dask.compute (e.g. scheduler=)."""
        dask, _ = _dask()
        parts = dask.compute(*self._blocks, **kwargs)
        return _concatenate(parts, self.method, self.parameters)

    def persist(self, **kwargs) -> "DaskSimilarityFitBatch":
        """The same result with the block fits computed and kept on the workers (dask.persist)."""
        dask, _ = _dask()
        blocks = dask.persist(*self._blocks, **kwargs)
        return _lazy_result(blocks, self._sizes, self.method, self.parameters, self._npar, self._ragged,
                            n_fixed=None if self._ragged else self.n_points)

    def __repr__(self):
        return (f"DaskSimilarityFitBatch(B={len(self)}, blocks={len(self._blocks)}, method={self.method!r}, "
                f"parameters={self.parameters!r}, lazy)")


def _concatenate(parts, method, parameters):
    """One SimilarityFitBatch of the blocks' results, in order."""
    ragged = any(np.ndim(p.n_points) == 1 for p in parts)

    def rows(name):
        return np.concatenate([getattr(p, name) for p in parts])

    def per_problem(name):  # dof, n_points: an int per block, or (b,) per block of a ragged batch
        if not ragged:
            return getattr(parts[0], name)
        return np.concatenate([np.broadcast_to(getattr(p, name), (len(p),)) for p in parts]).astype(np.int64)

    return _batch.SimilarityFitBatch(
        R=rows("R"), t=rows("t"), s=rows("s"), cost=rows("cost"), dof=per_problem("dof"),
        covariance=rows("covariance"), covariance_apriori=rows("covariance_apriori"),
        iterations=rows("iterations"), converged=rows("converged"), status=rows("status"),
        message=tuple(m for p in parts for m in p.message), method=method, n_points=per_problem("n_points"),
        parameters=parameters, warnings=tuple(w for p in parts for w in (p.warnings or ((),) * len(p))))


def _block_field(fit, name):
    """A field of a block's SimilarityFitBatch as an array with one row per problem."""
    v = getattr(fit, name)
    if name in ("message", "warnings"):
        out = np.empty(len(fit), dtype=object)
        for i, x in enumerate(v if v else ((),) * len(fit)):
            out[i] = x
        return out
    if name in ("dof", "n_points"):
        return np.broadcast_to(np.asarray(v, dtype=np.int64), (len(fit),)).copy()
    return np.asarray(v)


def _lazy_result(blocks, sizes, method, parameters, npar, ragged, n_fixed=None):
    dask, da = _dask()
    shapes = {"R": (3, 3), "t": (3,), "covariance": (npar, npar), "covariance_apriori": (npar, npar)}
    dtypes = {"iterations": np.int64, "status": np.int64, "converged": bool, "message": object,
              "warnings": object}
    get = dask.delayed(_block_field, pure=True)
    fields = {}
    for name in _ROW_FIELDS + (("dof", "n_points") if ragged else ()):
        parts = [da.from_delayed(get(b, name), shape=(n,) + shapes.get(name, ()),
                                 dtype=dtypes.get(name, np.int64 if name in ("dof", "n_points") else np.float64))
                 for b, n in zip(blocks, sizes)]
        fields[name] = da.concatenate(parts, axis=0) if parts else None
    if not ragged:
        fields["n_points"] = n_fixed
        fields["dof"] = 3 * n_fixed - npar
    return DaskSimilarityFitBatch(method=method, parameters=parameters, _blocks=tuple(blocks), _sizes=tuple(sizes),
                                  _npar=npar, _ragged=ragged, **fields)


def _as_dask(a, name, chunks, da):
    """a as a Dask array chunked along its first axis only (the problems)."""
    if not isinstance(a, da.Array):
        a = _as_float_array(a, name)
        if a.ndim == 0:
            raise ValueError(f"{name} must have a leading axis of problems, got a scalar")
        a = da.from_array(a, chunks=(chunks or "auto",) + a.shape[1:])
    elif a.ndim >= 2 and any(len(c) > 1 for c in a.chunks[1:]):
        a = a.rechunk({k: -1 for k in range(1, a.ndim)})
    return a


def _per_problem_covariance(c, B, N):
    """True when the covariance argument has one entry per problem (a leading B axis): (B, N),
    (B, N, 3), (B, 1, 3, 3) or (B, N, 3, 3); the shared forms of a single problem are False."""
    shape = tuple(getattr(c, "shape", np.shape(c)))
    return (len(shape) == 4 or shape in ((B, N), (B, N, 3))) and shape[:1] == (B,) and \
        shape not in ((N, 3, 3), (3, 3), (N, 3), (N,))


def fit_similarity_batch(src, dst, src_cov=None, dst_cov=None, *, method="ml", fix_scale=None, max_iter=100,
                         gtol=0.0, threads=1, n_points=None, chunks=None, parameters=None) -> DaskSimilarityFitBatch:
    """:func:`sim3fit.fit_similarity_batch` over Dask arrays: B problems in blocks along B.

    Parameters
    ----------
    src, dst : (B, N, 3) Dask arrays (or array_like, split into blocks of ``chunks`` problems),
        chunked along B only (other axes are rechunked whole).
    src_cov, dst_cov : the forms of :func:`sim3fit.fit_similarity_batch`: shared by all problems
        (None, a scalar, (N,), (N, 3), (3, 3), (N, 3, 3); sent to every block as they are) or one
        per problem ((B, N), (B, N, 3), (B, 1, 3, 3), (B, N, 3, 3); rechunked to src's blocks).
    n_points : (B,) ints, optional
        A ragged batch padded to N (see :func:`sim3fit.fit_similarity_batch`).
    method, max_iter, gtol, parameters : as for the in-memory batch (fix_scale: deprecated, as there).
    threads : int
        Core threads per block (default 1: Dask runs the blocks in parallel).
    chunks : int, optional
        Problems per block for inputs that are not Dask arrays yet ("auto" if not given).

    Returns
    -------
    DaskSimilarityFitBatch
        Lazy; the shapes and the options are checked now, the values of each problem when its
        block runs (and reported on its row).
    """
    _, da = _dask()
    if method not in _batch.METHODS:
        raise ValueError(f"method must be one of {_batch.METHODS}, got {method!r}")
    max_iter = check_max_iter(max_iter)
    check_gtol(gtol)
    threads = thread_count(threads)
    if chunks is not None and (isinstance(chunks, bool) or not isinstance(chunks, (int, np.integer)) or chunks < 1):
        raise ValueError(f"chunks must be a positive integer (problems per block) or None, got {chunks!r}")
    src = _as_dask(src, "src", chunks, da)
    if src.ndim != 3 or src.shape[2] != 3:
        raise ValueError(f"src must have shape (B, N, 3), got {src.shape}")
    dst = _as_dask(dst, "dst", chunks, da)
    if dst.shape != src.shape:
        raise ValueError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    B, N = src.shape[:2]
    dst = dst.rechunk({0: src.chunks[0]})
    parameters = parameter_set(parameters, fix_scale, ("similarity", "rigid"), "sim3fit.dask.fit_similarity_batch")
    npar = 6 if parameters == "rigid" else 7
    opts = dict(method=method, parameters=parameters, max_iter=max_iter, gtol=gtol, threads=threads)

    def aligned(a, name):  # per-problem input: Dask, in src's blocks
        return _as_dask(a, name, chunks, da).rechunk({0: src.chunks[0]})

    covs, shared = {}, {}
    for name, c in (("src_cov", src_cov), ("dst_cov", dst_cov)):
        shape = tuple(getattr(c, "shape", np.shape(c))) if c is not None else None
        if shape is not None and B == N == 3 and shape in ((3, 3), (3, 3, 3)):
            _batch._refuse_ambiguous(np.empty(shape), name, B, N)
        if c is not None and _per_problem_covariance(c, B, N):
            covs[name] = aligned(c, name)
        elif isinstance(c, da.Array):  # a shared form held by Dask: one task, the same for every block
            shared[name] = c.rechunk(c.shape).to_delayed().ravel()[0]
            covs[name] = np.empty(c.shape)  # its shape checked below; its values by every block
        else:
            covs[name] = c  # shared: checked now, on a problem-sized stand-in, then sent as it is
    for name, other in (("src_cov", "dst_cov"), ("dst_cov", "src_cov")):
        if not isinstance(covs[name], da.Array):
            stand_in = np.zeros(np.shape(covs[name])) if name in shared else covs[name]
            _batch._batch_covariances(stand_in, name, 1, N, other, covs[other] is not None)
    covs.update(shared)
    counts = None
    if n_points is not None:
        if getattr(n_points, "shape", np.shape(n_points)) != (B,):
            raise ValueError(f"n_points must have shape ({B},), one size per problem, "
                             f"got {getattr(n_points, 'shape', np.shape(n_points))}")
        if not isinstance(n_points, da.Array):
            n_points = _batch._problem_sizes(n_points, B, N)  # its values checked now too
        counts = aligned(n_points, "n_points")
    dask, _ = _dask()
    fit = dask.delayed(_fit_block, pure=True)
    pieces = [src.to_delayed().ravel(), dst.to_delayed().ravel()]
    per_block = {k: v.to_delayed().ravel() for k, v in covs.items() if isinstance(v, da.Array)}
    count_blocks = counts.to_delayed().ravel() if counts is not None else None
    blocks = []
    for i, (s_blk, d_blk) in enumerate(zip(*pieces)):
        vs = per_block["src_cov"][i] if "src_cov" in per_block else covs["src_cov"]
        vd = per_block["dst_cov"][i] if "dst_cov" in per_block else covs["dst_cov"]
        n_blk = count_blocks[i] if count_blocks is not None else None
        blocks.append(fit(s_blk, d_blk, vs, vd, n_blk, opts))
    return _lazy_result(blocks, src.chunks[0], method, parameters, npar, counts is not None, n_fixed=N)


def _fit_block(src, dst, src_cov, dst_cov, n_points, opts):
    """One block: the in-memory batch (a task on a worker)."""
    return _batch.fit_similarity_batch(src, dst, src_cov, dst_cov, n_points=n_points, **opts)
