"""Many independent similarity problems at once: fit_similarity_batch.

The "ml" method runs every problem's Levenberg–Marquardt in one compiled call, the problems spread
over numba's threads. A problem that is bad (NaN, degenerate geometry, a covariance that is not
PSD, ...) or whose numerics fail is reported on that problem — status, converged=False and a
message — and never stops the others. Shape errors of the whole batch raise ValueError.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _kernels as K
from ._validate import DEFECT_MESSAGES, _COLLINEAR_TOL, _as_float_array, covariance_defects
from .fit import (_STATUS_MESSAGES, METHODS, fit_similarity, frame_jacobians, inverse_hessians,
                  orthonormalise)
from .results import PARAMETER_NAMES, SimilarityFit, _frozen

__all__ = ["fit_similarity_batch", "SimilarityFitBatch", "BAD_INPUT", "DEGENERATE"]

# Status codes beyond the kernel's (sim3fit._kernels): problems rejected before fitting.
BAD_INPUT = 10
DEGENERATE = 11


@dataclass(frozen=True, eq=False)
class SimilarityFitBatch:
    """Results of B problems as arrays (the fields of :class:`SimilarityFit`, stacked).

    R (B, 3, 3), t (B, 3), s (B,), cost (B,), dof (int, the same for all), covariance and
    covariance_apriori (B, 7, 7) (6×6 rigid), iterations (B,), converged (B,), status (B,) —
    0 converged, 1 iteration limit, 2 stalled, 3 singular weight, 4 non-finite, 5 singular Hessian,
    10 bad input, 11 degenerate geometry — and message (B strings). Problems that could not be
    fitted have converged False and NaN-free placeholders: identity R, zero t, s = 1, cost inf,
    covariances inf. ``batch[i]`` gives problem i as a SimilarityFit."""

    R: np.ndarray
    t: np.ndarray
    s: np.ndarray
    cost: np.ndarray
    dof: int
    covariance: np.ndarray
    covariance_apriori: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    status: np.ndarray
    message: tuple
    method: str
    n_points: int
    fix_scale: bool = False

    def __post_init__(self):
        for name in ("R", "t", "s", "cost", "covariance", "covariance_apriori"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))
        for name in ("iterations", "converged", "status"):
            a = np.array(getattr(self, name))
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    def __len__(self):
        return self.R.shape[0]

    @property
    def noise_level(self) -> np.ndarray:
        return np.sqrt(2.0 * self.cost / self.dof)

    @property
    def std_errors(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diagonal(self.covariance, axis1=1, axis2=2), 0.0, None))

    @property
    def p_value(self) -> np.ndarray:
        from scipy.stats import chi2

        return chi2.sf(2.0 * self.cost, self.dof)

    @property
    def parameter_names(self):
        return PARAMETER_NAMES[:6] if self.fix_scale else PARAMETER_NAMES

    def __getitem__(self, i) -> SimilarityFit:
        i = range(len(self))[i]
        return SimilarityFit(R=self.R[i], t=self.t[i], s=float(self.s[i]), cost=float(self.cost[i]),
                             dof=self.dof, covariance=self.covariance[i],
                             covariance_apriori=self.covariance_apriori[i],
                             iterations=int(self.iterations[i]), converged=bool(self.converged[i]),
                             message=self.message[i], method=self.method, n_points=self.n_points,
                             fix_scale=self.fix_scale)


def _batch_covariances(c, name, B, N):
    """(Bv, Nv, 3, 3) with Bv in {1, B}, Nv in {1, N}, and a per-problem defect message (or None)."""
    if c is None:
        return np.eye(3).reshape(1, 1, 3, 3).copy(), [None] * B
    a = _as_float_array(c, name)
    if a.shape == (3, 3):
        a = a.reshape(1, 1, 3, 3)
    elif a.ndim == 3 and a.shape == (N, 3, 3):
        a = a.reshape(1, N, 3, 3)
    elif not (a.ndim == 4 and a.shape[2:] == (3, 3) and a.shape[0] in (1, B) and a.shape[1] in (1, N)):
        raise ValueError(f"{name} must have shape (3, 3), ({N}, 3, 3), ({B}, {N}, 3, 3) or "
                         f"({B}, 1, 3, 3), got {a.shape}")
    a = np.ascontiguousarray(a)
    codes = covariance_defects(a.reshape(-1, 3, 3)).reshape(a.shape[:2])
    per_problem = [None] * B
    for bv in np.flatnonzero(codes.any(axis=1)):
        k = int(np.argmax(codes[bv] > 0))
        msg = f"{name}[{k}] {DEFECT_MESSAGES[int(codes[bv, k])]}"
        for b in (range(B) if a.shape[0] == 1 else [bv]):
            per_problem[b] = msg
    return a, per_problem


def fit_similarity_batch(src, dst, src_cov=None, dst_cov=None, *, method="ml", fix_scale=False,
                         max_iter=100, gtol=0.0) -> SimilarityFitBatch:
    """Fit B independent problems dst[b] ≈ s_b·R_b·src[b] + t_b.

    Parameters
    ----------
    src, dst : (B, N, 3) array_like, N >= 3.
    src_cov, dst_cov : None (identity), (3, 3) for all, (N, 3, 3) shared by the problems,
        (B, 1, 3, 3) one per problem, or (B, N, 3, 3).
    method, fix_scale, max_iter, gtol : as in :func:`sim3fit.fit_similarity`. "ml" is fitted in
        parallel in one compiled call; the other methods loop over fit_similarity.

    Returns
    -------
    SimilarityFitBatch
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if not (isinstance(max_iter, (int, np.integer)) and max_iter >= 1):
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    src = _as_float_array(src, "src")
    dst = _as_float_array(dst, "dst")
    if src.ndim != 3 or src.shape[2] != 3:
        raise ValueError(f"src must have shape (B, N, 3), got {src.shape}")
    if dst.shape != src.shape:
        raise ValueError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    B, N = src.shape[:2]
    if N < 3:
        raise ValueError(f"src has {N} points per problem; at least 3 are needed")
    Vs, bad_s = _batch_covariances(src_cov, "src_cov", B, N)
    Vd, bad_d = _batch_covariances(dst_cov, "dst_cov", B, N)
    npar = 6 if fix_scale else 7
    dof = 3 * N - npar
    status = np.full(B, -1, dtype=np.int64)
    messages = [None] * B

    finite_src = np.isfinite(src).all(axis=(1, 2))
    finite_dst = np.isfinite(dst).all(axis=(1, 2))
    for b in range(B):
        why = ("src contains NaN or Inf" if not finite_src[b] else
               "dst contains NaN or Inf" if not finite_dst[b] else bad_s[b] or bad_d[b])
        if why:
            status[b], messages[b] = BAD_INPUT, why

    if method != "ml":
        return _loop(src, dst, Vs, Vd, status, messages, method, fix_scale, max_iter, gtol, dof, npar)

    ok = status < 0
    srcz = np.where(ok[:, None, None], src, 0.0)
    dstz = np.where(ok[:, None, None], dst, 0.0)
    c = srcz.mean(axis=1)
    cp = dstz.mean(axis=1)
    u = srcz - c[:, None]
    up = dstz - cp[:, None]
    # Degenerate geometry per problem, from the principal spreads (cf. _validate.check_geometry)
    for name, d, centre in (("src", u, c), ("dst", up, cp)):
        sv = np.linalg.svd(d, compute_uv=False) / np.sqrt(N)
        rms = np.sqrt((sv**2).sum(axis=1))
        coincident = (rms == 0) | (rms <= 1e-12 * np.abs(centre).max(axis=1))
        collinear = sv[:, 1] <= _COLLINEAR_TOL * sv[:, 0]
        for b in np.flatnonzero(ok & (coincident | collinear)):
            status[b] = DEGENERATE
            messages[b] = (f"{name}: all points coincide" if coincident[b] else
                           f"{name}: the points lie on a line; the rotation about it is undetermined")
        ok = status < 0
    a = np.where(ok, np.sqrt((u**2).sum(axis=(1, 2)) / N), 1.0)
    bb = np.where(ok, np.sqrt((up**2).sum(axis=(1, 2)) / N), 1.0)
    # Method 1 start (§6): SVD rotation with det +1; in the normalised frame τ = 0, σ = 1 (or a/b rigid)
    U, _, Vt = np.linalg.svd(np.einsum("bni,bnj->bij", up, u))
    d = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    U[:, :, 2] *= np.where(d == 0, 1.0, d)[:, None]
    R1 = np.ascontiguousarray(U @ Vt)
    sigma1 = a / bb if fix_scale else np.ones(B)
    R, tau, sigma, acc, iters, kstatus = K.lm_fit_batch(
        src, dst, Vs, Vd, np.ascontiguousarray(c), 1.0 / a, np.ascontiguousarray(cp), 1.0 / bb,
        R1, np.zeros((B, 3)), sigma1, ok, npar, int(max_iter), float(gtol))
    status = np.where(ok, kstatus, status)
    singular_start = ok & (kstatus == K.SINGULAR_WEIGHT) & (iters == 0)

    R = orthonormalise(R)
    s = np.where(fix_scale, 1.0, sigma * bb / a)
    t = bb[:, None] * tau - s[:, None] * np.einsum("bij,bj->bi", R, c) + cp
    H = acc[:, K._H:K._H + 49].reshape(B, 7, 7)[:, :npar, :npar]
    Hinv, singular_h = inverse_hessians(np.where(ok[:, None, None], H, np.eye(npar)))
    Jm = frame_jacobians(R, s, c, a, bb, npar)
    Hinv[singular_h] = 0.0  # placeholders: inf·0 would be NaN in the product
    cov_ap = Jm @ Hinv @ np.swapaxes(Jm, 1, 2)
    cov_ap[singular_h] = np.inf
    cost = np.where(ok, acc[:, K._J], np.inf)
    converged = ok & (status == K.CONVERGED) & ~singular_h
    for b in range(B):
        if messages[b] is None:
            if singular_start[b]:
                messages[b] = ("s²·R·V0[r]·Rᵀ + V0[r'] is singular at the initial estimate for "
                               f"{int(acc[b, K._NBAD])} point(s)")
            elif singular_h[b] and status[b] == K.CONVERGED:
                status[b] = K.SINGULAR_HESSIAN
                messages[b] = _STATUS_MESSAGES[K.SINGULAR_HESSIAN]
            else:
                messages[b] = _STATUS_MESSAGES[int(status[b])].format(max_iter=max_iter,
                                                                      nbad=int(acc[b, K._NBAD]))
    R[~ok] = np.eye(3)
    t[~ok] = 0.0
    s = np.where(ok, s, 1.0)
    cov_ap[~ok] = np.inf
    eps2 = 2.0 * np.where(ok, cost, 0.0) / dof
    finite = np.isfinite(cov_ap)
    cov = np.full_like(cov_ap, np.inf)
    cov[finite] = (np.broadcast_to(eps2[:, None, None], cov_ap.shape) * np.where(finite, cov_ap, 0.0))[finite]
    return SimilarityFitBatch(R=R, t=t, s=s, cost=cost, dof=dof, covariance=cov,
                              covariance_apriori=cov_ap, iterations=iters, converged=converged,
                              status=status, message=tuple(messages), method=method, n_points=N,
                              fix_scale=fix_scale)


def _loop(src, dst, Vs, Vd, status, messages, method, fix_scale, max_iter, gtol, dof, npar):
    """The methods without a batched kernel: one fit_similarity per problem, failures recorded."""
    import warnings

    B, N = src.shape[:2]
    R = np.tile(np.eye(3), (B, 1, 1))
    t = np.zeros((B, 3))
    s = np.ones(B)
    cost = np.full(B, np.inf)
    cov = np.full((B, npar, npar), np.inf)
    cov_ap = np.full((B, npar, npar), np.inf)
    iters = np.zeros(B, dtype=np.int64)
    converged = np.zeros(B, dtype=bool)
    for b in range(B):
        if status[b] >= 0:
            continue
        vs = Vs[b if Vs.shape[0] > 1 else 0]
        vd = Vd[b if Vd.shape[0] > 1 else 0]
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                f = fit_similarity(src[b], dst[b], vs, vd, method=method, fix_scale=fix_scale,
                                   max_iter=max_iter, gtol=gtol)
        except ValueError as exc:
            status[b] = DEGENERATE if type(exc).__name__ == "GeometryError" else BAD_INPUT
            messages[b] = str(exc)
            continue
        R[b], t[b], s[b], cost[b] = f.R, f.t, f.s, f.cost
        cov[b], cov_ap[b], iters[b], converged[b] = f.covariance, f.covariance_apriori, f.iterations, f.converged
        status[b] = K.CONVERGED if f.converged else K.MAX_ITER
        messages[b] = f.message
    return SimilarityFitBatch(R=R, t=t, s=s, cost=cost, dof=dof, covariance=cov,
                              covariance_apriori=cov_ap, iterations=iters, converged=converged,
                              status=status, message=tuple(messages), method=method, n_points=N,
                              fix_scale=fix_scale)
