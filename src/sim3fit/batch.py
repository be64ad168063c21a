"""Many independent similarity problems at once: fit_similarity_batch.

Every method runs all the problems in one call of the compiled core, spread over its threads
(see :func:`sim3fit.set_num_threads`). A problem that is bad (NaN, degenerate geometry, a covariance that is not
PSD, ...) or whose numerics fail is reported on that problem — status, converged=False and a
message — and never stops the others. Shape errors of the whole batch raise ValueError.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _core
from ._arrays import core_array, read_only
from ._core import DefectKind, LmStatus, ProblemCode
from ._fns import fns_outcome
from ._provided import provided
from ._validate import (COVARIANCE_FORMS, NEAR_COLLINEAR_RATIO, _as_float_array, check_gtol, check_max_iter,
                        covariance_array, parameter_set, points_shape_message, thread_count)
from .fit import _GEOMETRY_CODES, METHODS, pipeline_problem, pipeline_status, pipeline_warnings
from .results import PARAMETER_NAMES, SimilarityFit, _FitStatistics, _jsonable

__all__ = ["fit_similarity_batch", "SimilarityFitBatch", "BAD_INPUT", "DEGENERATE"]

# Status codes beyond the LM's (sim3fit._core.LmStatus): problems rejected before fitting.
BAD_INPUT = 10
DEGENERATE = 11

_METHOD_NUMBERS = {"ml": 0, "isotropic": 1, "ml-rotation": 2}  # sim3fit._core.fit_batch's method
_PLAIN_MESSAGES = {"ml": "converged", "isotropic": "closed form (Method 1)", "ml-rotation": None}
# An FNS run's status as a batch status: ok, iteration limit, singular weight, non-finite, and a
# rotation the data do not determine (as a singular Hessian).
_FNS_STATUS = np.array([LmStatus.CONVERGED, LmStatus.MAX_ITER, LmStatus.SINGULAR_WEIGHT, LmStatus.NONFINITE,
                        LmStatus.SINGULAR_HESSIAN], dtype=np.int64)


class _RowInfo:
    """Problem b of the batch's named FitInfo arrays, with the attributes of sim3fit._core.FitInfo."""

    __slots__ = ("code", "index", "defect", "ratio", "iterations", "status", "nbad", "reflection",
                 "collinearity", "singular_h")

    def __init__(self, out, b):
        self.code = ProblemCode(int(out["code"][b]))
        self.index = int(out["index"][b])
        self.defect = DefectKind(int(out["defect"][b]))
        self.ratio = float(out["ratio"][b])
        self.iterations = int(out["iterations"][b])
        self.status = LmStatus(int(out["status"][b]))
        self.nbad = float(out["nbad"][b])
        self.reflection = bool(out["reflection"][b])
        self.collinearity = float(out["collinearity"][b])
        self.singular_h = bool(out["singular_h"][b])


class _RowFns:
    """Problem b's FNS run (Method 2) of the batch's named arrays, with the attributes of
    sim3fit._core.FnsRun that fns_outcome reads."""

    __slots__ = ("iterations", "reweighting", "status", "dq", "cost", "best_cost", "floor", "mu")

    def __init__(self, out, b):
        for name in self.__slots__:
            setattr(self, name, out["fns_" + name][b].item())


@dataclass(frozen=True, eq=False)
class SimilarityFitBatch(_FitStatistics):
    """Results of B problems as arrays (the fields of :class:`SimilarityFit`, stacked).

    R (B, 3, 3), t (B, 3), s (B,), cost (B,), dof (int; (B,) for a ragged batch), covariance and
    covariance_apriori (B, 7, 7) (6×6 rigid), iterations (B,), converged (B,), status (B,) —
    0 converged, 1 iteration limit, 2 stalled, 3 singular weight, 4 non-finite, 5 singular Hessian,
    10 bad input, 11 degenerate geometry — and message (B strings). Problems that could not be
    fitted have converged False and NaN-free placeholders: identity R, zero t, s = 1, cost inf,
    covariances inf. warnings (B tuples of strings) are the GeometryWarning texts of each problem
    (collected, not issued, so that a batch does not flood the warning machinery). n_points is
    the problems' N (an int), or their (B,) sizes for a ragged batch (``n_points=`` given), where
    dof is (B,) too. ``batch[i]`` gives problem i as a SimilarityFit."""

    R: np.ndarray
    t: np.ndarray
    s: np.ndarray
    cost: np.ndarray
    dof: int | np.ndarray
    covariance: np.ndarray
    covariance_apriori: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    status: np.ndarray
    message: tuple
    method: str
    n_points: int | np.ndarray
    parameters: str = "similarity"
    warnings: tuple = ()

    def __post_init__(self):
        for name in ("R", "t", "s", "cost", "covariance", "covariance_apriori"):
            object.__setattr__(self, name, read_only(getattr(self, name)))
        for name in ("iterations", "converged", "status", "dof", "n_points"):
            v = getattr(self, name)
            if name in ("dof", "n_points") and np.ndim(v) == 0:
                continue
            a = np.array(v)
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @classmethod
    def _trusted(cls, **fields):
        """Build from fresh arrays nobody else holds (the core's outputs): made read-only, not copied."""
        obj = cls.__new__(cls)
        for name in ("R", "t", "s", "cost", "covariance", "covariance_apriori", "iterations", "converged",
                     "status", "dof", "n_points"):
            if isinstance(fields[name], np.ndarray):
                fields[name].flags.writeable = False
        obj.__dict__.update(fields)
        return obj

    def __len__(self):
        return self.R.shape[0]

    @property
    def fix_scale(self) -> bool:
        """True for parameters "rigid": the older name, derived from ``parameters``."""
        return self.parameters != "similarity"

    @property
    def parameter_names(self):
        return PARAMETER_NAMES[:6] if self.fix_scale else PARAMETER_NAMES

    def to_dict(self) -> dict:
        """Plain-Python dictionary (JSON-ready): the keys of SimilarityFit.to_dict, each a list over
        the problems (dof and n_points a number unless the batch is ragged), and the status."""
        keys = ("R", "t", "s", "cost", "dof", "noise_level", "covariance", "covariance_apriori", "std_errors",
                "p_value", "iterations", "converged", "status", "message", "method", "n_points", "parameters",
                "fix_scale")
        d = {k: _jsonable(getattr(self, k)) for k in keys}
        d["message"] = list(self.message)
        d["warnings"] = [list(w) for w in self.warnings] if self.warnings else [[] for _ in range(len(self))]
        d["parameter_names"] = list(self.parameter_names)
        return d

    def __repr__(self):
        """A summary: B, the converged count, the status codes' counts and, over the converged
        problems, the range of s and of the rotation angle, printed as SimilarityFit prints them."""
        from .transform import _angle_unit, _fmt_angle, _fmt_scale, _rotation_angles, rotation_angle

        def span(fmt, lo, hi):
            return fmt(lo) if lo == hi else f"{fmt(lo)} .. {fmt(hi)}"

        B = len(self)
        ok = np.asarray(self.converged, dtype=bool)
        codes, counts = np.unique(np.asarray(self.status), return_counts=True)
        status = ", ".join(f"{int(c)}: {int(n)}" for c, n in zip(codes, counts))
        n = self.n_points
        sizes = n if np.ndim(n) == 0 else span(str, int(np.min(n)), int(np.max(n))) if B else "[]"
        text = (f"SimilarityFitBatch(B={B}, method={self.method!r}, n_points={sizes}, "
                f"parameters={self.parameters!r}, converged={int(ok.sum())}/{B}, status={{{status}}}")
        if ok.any():
            idx = np.flatnonzero(ok)
            s = self.s[idx]
            text += f", s={span(_fmt_scale, s.min(), s.max())}"
            # the vectorised angles pick the extremes; scipy's (as in batch[i]) prints them
            a = _rotation_angles(self.R[idx])
            lo, hi = (rotation_angle(self.R[idx[j]]) for j in (np.argmin(a), np.argmax(a)))
            unit, size = _angle_unit(hi)
            text += f", angle={span(lambda x: _fmt_angle(x, size), lo, hi)} {unit}"
        return text + ")"

    def diagnostics(self, src, dst, src_cov=None, dst_cov=None):
        """Per-point diagnostics of every problem (method "ml"), arrays with a leading B:
        :func:`sim3fit.diagnostics.batch_diagnostics`."""
        return provided("SimilarityFitBatch.diagnostics")(self, src, dst, src_cov, dst_cov)

    def __getitem__(self, i) -> SimilarityFit:
        i = range(len(self))[i]
        ragged = np.ndim(self.n_points) == 1
        return SimilarityFit(R=self.R[i], t=self.t[i], s=float(self.s[i]), cost=float(self.cost[i]),
                             dof=int(self.dof[i]) if ragged else self.dof, covariance=self.covariance[i],
                             covariance_apriori=self.covariance_apriori[i],
                             iterations=int(self.iterations[i]), converged=bool(self.converged[i]),
                             message=self.message[i], method=self.method,
                             n_points=int(self.n_points[i]) if ragged else self.n_points,
                             parameters=self.parameters,
                             warnings=self.warnings[i] if self.warnings else ())


def _refuse_ambiguous(a, name, B, N):
    """At B = N = 3, (3, 3) and (3, 3, 3) are a single problem's form and a per-problem one alike
    ((3, 3): one matrix, or (B, N) variances; (3, 3, 3): (N, 3, 3), or (B, N, 3) per-axis variances):
    refused rather than guessed."""
    if a is not None and B == 3 and N == 3 and a.shape in ((3, 3), (3, 3, 3)):
        raise ValueError(f"{name} of shape {a.shape} is ambiguous for a batch of 3 problems of 3 points (a form "
                         "shared by the problems, or one per problem): give it with all four axes, (1, 1, 3, 3) "
                         "or (1, 3, 3, 3) shared, (3, 1, 3, 3) or (3, 3, 3, 3) per problem")


def _batch_covariances(c, name, B, N, other, other_given):
    """(Bv, Nv, 3, 3) C-contiguous float64 with Bv in {1, B} and Nv in {1, N} (shared covariances
    are not copied); their defects are found per problem by the core. The forms of a single fit
    (None, scalar, (N,), (N, 3), (3, 3), (N, 3, 3)) apply to every problem; per problem:
    (B, N) variances, (B, N, 3) per-axis variances, (B, 1, 3, 3) or (B, N, 3, 3)."""
    a = None if c is None else _as_float_array(c, name)
    _refuse_ambiguous(a, name, B, N)
    if a is None or a.ndim == 0 or a.shape in ((1,), (3, 3), (N,), (N, 3), (N, 3, 3), (1, 3, 3)):
        return covariance_array(a, name, N, other, other_given)[None]  # one form for all problems
    if a.ndim == 4 and a.shape[2:] == (3, 3) and a.shape[0] in (1, B) and a.shape[1] in (1, N):
        return core_array(a)
    if a.shape in ((B, N), (B, N, 3)):
        out = np.zeros((B, N, 3, 3))
        for k in range(3):
            out[..., k, k] = a if a.ndim == 2 else a[..., k]
        return out
    raise ValueError(f"{name} must be a form of a single problem's covariances ({', '.join(COVARIANCE_FORMS)}) "
                     f"or per problem ({B}, {N}), ({B}, {N}, 3), ({B}, 1, 3, 3) or ({B}, {N}, 3, 3), "
                     f"got shape {a.shape}")


def _problem_sizes(n_points, B, N):
    """n_points as the core's (B,) int64 counts, or None for a batch of equal sizes."""
    if n_points is None:
        return None
    a = np.asarray(n_points)
    if a.shape != (B,):
        raise ValueError(f"n_points must have shape ({B},), one size per problem, got {a.shape}")
    if a.dtype.kind not in "iu":
        if a.dtype.kind != "f" or not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
            raise ValueError(f"n_points must hold integers, got dtype {a.dtype}")
    bad = np.flatnonzero((a < 0) | (a > N))  # before the cast, which could wrap a huge value
    if bad.size:
        b = int(bad[0])
        raise ValueError(f"n_points[{b}] = {a[b].item()!r} is outside [0, {N}] (N, the padded size of src)")
    return np.ascontiguousarray(a, dtype=np.int64)


class DaskArrayWarning(UserWarning):
    """A Dask array was given to an in-memory function, which computed it into this process."""


def _warn_if_dask(**arrays):
    """Warn, naming sim3fit.dask, when an argument is a Dask array (numpy would gather it here)."""
    for name, a in arrays.items():
        if type(a).__module__.split(".")[0] == "dask" and hasattr(a, "chunks"):
            import warnings

            warnings.warn(f"{name} is a Dask array: sim3fit.fit_similarity_batch computes it into this process's "
                          f"memory ({a.nbytes / 1e6:.3g} MB) and fits it here; sim3fit.dask.fit_similarity_batch "
                          "fits it block by block where its chunks are, lazily (docs/dask.md)",
                          DaskArrayWarning, stacklevel=3)
            return


def fit_similarity_batch(src, dst, src_cov=None, dst_cov=None, *, method="ml", fix_scale=None,
                         max_iter=100, gtol=0.0, threads=None, n_points=None, parameters=None) -> SimilarityFitBatch:
    """Fit B independent problems dst[b] ≈ s_b·R_b·src[b] + t_b.

    Parameters
    ----------
    src, dst : (B, N, 3) array_like, N >= 3.
    src_cov, dst_cov : any form of :func:`sim3fit.fit_similarity`'s covariances (None, a scalar,
        (N,), (N, 3), (3, 3), (N, 3, 3)), shared by the problems; or per problem (B, N) variances,
        (B, N, 3) per-axis variances, (B, 1, 3, 3) one matrix per problem, (B, N, 3, 3).
    method, max_iter, gtol : as in :func:`sim3fit.fit_similarity`; every method runs
        the problems' compiled pipelines in parallel in one call.
    parameters : {"similarity", "rigid"}, optional
        As in :func:`sim3fit.fit_similarity` (default "similarity").
    fix_scale : bool, deprecated
        True is ``parameters="rigid"`` (a DeprecationWarning; both given must agree).
    threads : int, optional
        Threads over the problems (default: see :func:`sim3fit.set_num_threads`); the results do
        not depend on it.
    n_points : (B,) int array_like, optional
        A ragged batch padded to N: problem b is its first n_points[b] points (of src, dst and
        per-point covariances); the padding is never read (NaN is fine). A problem of fewer
        than 3 points is reported on its row (status 10).

    Returns
    -------
    SimilarityFitBatch
        A problem's bad input (NaN, a covariance that is not PSD), degenerate geometry or
        numerical failure is reported on that problem only.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    max_iter = check_max_iter(max_iter)
    check_gtol(gtol)
    nthreads = thread_count(threads)
    parameters = parameter_set(parameters, fix_scale, ("similarity", "rigid"), "fit_similarity_batch")
    _warn_if_dask(src=src, dst=dst, src_cov=src_cov, dst_cov=dst_cov)
    src = core_array(_as_float_array(src, "src"))
    dst = core_array(_as_float_array(dst, "dst"))
    if src.ndim != 3 or src.shape[2] != 3:
        raise ValueError(points_shape_message("src", src.shape, batch=True))
    if dst.shape != src.shape:
        raise ValueError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    B, N = src.shape[:2]
    counts = _problem_sizes(n_points, B, N)
    if N < 3 and counts is None:
        raise ValueError(f"src has {N} points per problem; at least 3 are needed")
    Vs = _batch_covariances(src_cov, "src_cov", B, N, "dst_cov", dst_cov is not None)
    Vd = _batch_covariances(dst_cov, "dst_cov", B, N, "src_cov", src_cov is not None)
    npar = 6 if parameters == "rigid" else 7
    # (a ragged problem of fewer than 3 points, reported on its row, has no degrees of freedom)
    dof = 3 * N - npar if counts is None else np.maximum(3 * counts - npar, 0)
    out = _core.fit_batch(src, dst, Vs, Vd, _METHOD_NUMBERS[method], npar, max_iter, float(gtol), nthreads,
                          counts)
    R, t, s, cost = out["R"], out["t"], out["s"], out["cost"]
    cov_ap, cov, code = out["covariance_apriori"], out["covariance"], out["code"]
    status = out["status"].copy()
    if method == "ml-rotation":  # the FNS run says how the rotation went
        status = _FNS_STATUS[out["fns_status"]]
    plain = (code == ProblemCode.OK) & (status == LmStatus.CONVERGED) & ~out["singular_h"]
    converged = plain.copy()
    messages = [_PLAIN_MESSAGES[method]] * B
    if method == "ml-rotation":  # FNS's own message on every fitted row, as for one fit
        for b in np.flatnonzero(code == ProblemCode.OK):
            converged[b], text = fns_outcome(_RowFns(out, b), max_iter=max_iter)
            messages[b] = f"FNS rotation (Method 2): {text}"
    for b in np.flatnonzero(~plain):  # the other messages only where something happened
        vs = Vs[b if Vs.shape[0] > 1 else 0]
        vd = Vd[b if Vd.shape[0] > 1 else 0]
        row = _RowInfo(out, b)
        problem = pipeline_problem(row, vs, vd)
        if problem is not None:
            status[b] = (LmStatus.SINGULAR_WEIGHT if row.code == ProblemCode.SINGULAR_START else
                         DEGENERATE if row.code in _GEOMETRY_CODES else BAD_INPUT)
            converged[b] = False
            messages[b] = problem
            continue
        if method == "ml-rotation":
            continue  # its message is FNS's, above
        converged[b], messages[b] = pipeline_status(row, max_iter)
        if row.singular_h and status[b] == LmStatus.CONVERGED:
            status[b] = LmStatus.SINGULAR_HESSIAN
    flagged = out["reflection"] | (out["collinearity"] < NEAR_COLLINEAR_RATIO)
    warns = [()] * B
    for b in np.flatnonzero(flagged & (code == ProblemCode.OK)):
        warns[b] = pipeline_warnings(_RowInfo(out, b))
    return SimilarityFitBatch._trusted(
        R=R, t=t, s=s, cost=cost, dof=dof, covariance=cov, covariance_apriori=cov_ap,
        iterations=out["iterations"], converged=converged, status=status, message=tuple(messages),
        method=method, n_points=N if counts is None else counts, parameters=parameters, warnings=tuple(warns))
