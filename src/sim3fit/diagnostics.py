"""Per-point diagnostics of a maximum-likelihood fit, outlier tests and data snooping.

Model and conventions as everywhere in sim3fit: dst ≈ s·R·src + t, covariances ε²·V0 with V0
given, ω a left perturbation. For point α (derivations in docs/outliers.md):

* residual e_α = r'_α − s·R·r_α − t (destination units) and its Mahalanobis size e_αᵀW_αe_α with
  W_α = (s²·R·V0[r_α]·Rᵀ + V0[r'_α])⁻¹ (eq. 8); Σ over the fit = 2J;
* adjusted coordinates, the ML estimates of the true points for the estimated (R, t, s) (eqs. 5,
  7): r̂_α = r_α + s·V0[r_α]·Rᵀ·W_α·e_α, r̂'_α = r'_α − V0[r'_α]·W_α·e_α, with r̂'_α = s·R·r̂_α + t;
* Q_α, the covariance of e_α per unit ε² given that (R, t, s) were estimated from the same data:
  W_α⁻¹ − A_α·H⁻¹·A_αᵀ for a point in the fit, W_α⁻¹ + A_α·H⁻¹·A_αᵀ for a point left out, with
  A_α = ∂e_α/∂(ω, t, s) = [s·[R·r_α]×, −I, −R·r_α] and H the Gauss–Newton Hessian (30);
* the redundancy matrix Q_α·W_α; its trace, the redundancy number, is the share of the dof the
  point carries (they sum to dof = 3N − 7, or 3N − 6 rigid);
* T_α = e_αᵀ·Q_α⁺·e_α, per unit ε², the statistic of a 3-D blunder in point α, χ²_q under the
  null hypothesis to first order, q = rank Q_α (3, unless the parameters absorb a direction);
  ``standardized`` is a 3-vector with |w_α|² = T_α and covariance I.

Tests: Baarda's w-test (ε known: the covariances are absolute, or ε is given) rejects when
T_α/ε² > χ²_q(1 − α); Pope's τ-test (ε estimated by ε̂² = 2J/dof from the same fit) uses
τ_α² = T_α/ε̂², of which τ_α²/dof ~ Beta(q/2, (dof − q)/2) for a point in the fit and
τ_α²/q ~ F(q, dof) for a point left out. α is per point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import _core
from ._arrays import core_array, read_only
from ._provided import provide
from ._validate import _as_float_array, as_covariances, as_points, parameter_set, thread_count
from .batch import SimilarityFitBatch, _batch_covariances
from .fit import fit_similarity
from .results import SimilarityFit

__all__ = ["PointDiagnostics", "OutlierTest", "SnoopingStep", "DataSnooping", "point_diagnostics",
           "data_snooping"]

_TESTS = ("w", "tau")


def _readonly(a, dtype=None):
    a = np.asarray(a, dtype=dtype)
    a.setflags(write=False)
    return a


def _check_alpha(alpha):
    if not (isinstance(alpha, (int, float, np.integer, np.floating)) and not isinstance(alpha, bool)
            and 0.0 < alpha < 1.0):
        raise ValueError(f"alpha must be a number in (0, 1), got {alpha!r}")
    return float(alpha)


def _check_noise_level(noise_level, name="noise_level"):
    if noise_level is None:  # ε unknown: the w-test's statistic is then Pope's τ (another distribution)
        raise ValueError(f"{name}=None: the w-test needs the noise level ε known (1: the covariances are "
                         "absolute); with ε estimated from the fit, use the τ-test (tau_test, test='tau')")
    if not (isinstance(noise_level, (int, float, np.integer, np.floating)) and not isinstance(noise_level, bool)
            and math.isfinite(noise_level) and noise_level > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {noise_level!r}")
    return float(noise_level)


def _per_rank(q, critical):
    """critical(k) for each entry's rank k = q (inf where q = 0: nothing to test), computed once per rank."""
    out = np.full(q.shape, np.inf)
    for k in np.unique(q):
        if k > 0:
            out[q == k] = critical(int(k))
    return out


@dataclass(frozen=True, eq=False)
class OutlierTest:
    """One outlier test of every point (arrays (N,), or (B, N) for a batch).

    Attributes
    ----------
    kind : "w" (Baarda, ε known) or "tau" (Pope, ε estimated by ε̂ of the fit).
    alpha : the per-point significance level.
    statistic : T_α/ε² (w) or τ_α² = T_α/ε̂² (tau); in the units of χ²_q.
    p_value : the probability of a statistic at least this large for a point without a blunder.
    critical_value : the statistic's rejection bound at alpha.
    rejected : statistic > critical_value (p_value < alpha).
    test_dof : q_α, the dimension of the blunder the point's residual can show (3 as a rule).
    dof : dof of the fit; in_fit : which points were in it.
    noise_level : ε (w) or ε̂ (tau) the statistic is scaled by.
    """

    kind: str
    alpha: float
    statistic: np.ndarray
    p_value: np.ndarray
    critical_value: np.ndarray
    rejected: np.ndarray
    test_dof: np.ndarray
    dof: int
    in_fit: np.ndarray
    noise_level: object

    def worst(self, among=None) -> int:
        """Index of the point with the smallest p-value (among a boolean mask of the points;
        ties: the larger statistic, then the lower index). Single problems only."""
        if self.p_value.ndim != 1:
            raise ValueError("worst() is for the test of one problem; index a batch's arrays instead")
        mask = np.ones(self.p_value.shape, bool) if among is None else np.asarray(among, bool)
        if not mask.any():
            raise ValueError("among selects no point")
        idx = np.flatnonzero(mask)
        order = np.lexsort((idx, -self.statistic[idx], self.p_value[idx]))
        return int(idx[order[0]])


@dataclass(frozen=True, eq=False)
class PointDiagnostics:
    """Per-point diagnostics of an ML fit (see the module's documentation for the formulas).

    Arrays have a leading point axis (N, ...), or (B, N, ...) for a batch. Units: residuals and
    adjusted coordinates in the destination's / source's units; residual_covariance per unit ε²
    (the destination's units²); redundancy matrices dimensionless; statistic per unit ε².

    Attributes
    ----------
    residuals (N, 3), mahalanobis_sq (N,), src_adjusted (N, 3), dst_adjusted (N, 3),
    residual_covariance (N, 3, 3), redundancy_matrices (N, 3, 3) (zero for points left out of the
    fit), statistic (N,), test_dof (N,) int, standardized (N, 3), in_fit (N,) bool;
    dof : int, 3·(points in the fit) − npar; cost : J over the fit (float, or (B,)).
    redundancy_numbers : the traces of the redundancy matrices (sum over the fit = dof).
    noise_level : ε̂ = sqrt(2J/dof) of the fit.
    """

    residuals: np.ndarray
    mahalanobis_sq: np.ndarray
    src_adjusted: np.ndarray
    dst_adjusted: np.ndarray
    residual_covariance: np.ndarray
    redundancy_matrices: np.ndarray
    statistic: np.ndarray
    test_dof: np.ndarray
    standardized: np.ndarray
    in_fit: np.ndarray
    dof: int
    cost: object
    n_params: int

    @property
    def redundancy_numbers(self) -> np.ndarray:
        return _readonly(np.trace(self.redundancy_matrices, axis1=-2, axis2=-1))

    @property
    def noise_level(self):
        eps = np.sqrt(2.0 * np.asarray(self.cost) / self.dof) if self.dof > 0 else np.full(np.shape(self.cost), np.inf)
        return float(eps) if np.ndim(eps) == 0 else _readonly(eps)

    def w_test(self, alpha=0.001, noise_level=1.0) -> OutlierTest:
        """Baarda's w-test of every point: T_α/ε² against χ²_q(1 − alpha), ε = noise_level known
        (1: the covariances given are absolute). Exact to first order in the noise. None (ε
        unknown) is refused: with ε estimated, the test is Pope's :meth:`tau_test`."""
        from scipy.special import chdtrc, chdtri  # χ² tails without importing scipy.stats (~1 s)

        alpha = _check_alpha(alpha)
        eps = _check_noise_level(noise_level)
        stat = self.statistic / eps**2
        q = self.test_dof
        p = np.where(q > 0, chdtrc(np.maximum(q, 1), stat), 1.0)
        crit = _per_rank(q, lambda k: chdtri(k, alpha))
        return self._test("w", alpha, stat, p, crit, eps)

    def tau_test(self, alpha=0.001) -> OutlierTest:
        """Pope's τ-test of every point, ε estimated by ε̂² = 2J/dof of the same fit:
        τ_α²/dof ~ Beta(q/2, (dof − q)/2) for a point in the fit, τ_α²/q ~ F(q, dof) for a point
        left out of it. Needs dof > q for the points in the fit."""
        from scipy.special import betainc, betaincinv, fdtrc, fdtri  # without scipy.stats (~1 s)

        alpha = _check_alpha(alpha)
        q = self.test_dof
        f_dof = self.dof
        short = self.in_fit & (q > 0) & (q >= f_dof)
        if short.any():
            raise ValueError(f"the τ-test needs more degrees of freedom than the {int(q[short].max())} of a "
                             f"point's blunder; the fit has dof = {f_dof} (use the w-test with a known noise "
                             "level, or more points)")
        eps2 = 2.0 * np.asarray(self.cost, float) / f_dof
        eps2 = eps2[..., None] if eps2.ndim else eps2
        with np.errstate(divide="ignore", invalid="ignore"):
            stat = np.where(eps2 > 0, self.statistic / eps2, np.where(self.statistic > 0, np.inf, 0.0))
        inside = np.broadcast_to(self.in_fit, q.shape)
        p = np.ones(q.shape)
        sel = inside & (q > 0)
        # Beta(a, b) survival at x is I_{1−x}(b, a); its upper α point is 1 − I⁻¹_α(b, a)
        x = np.clip(stat[sel] / f_dof, 0.0, 1.0)
        p[sel] = betainc((f_dof - q[sel]) / 2.0, q[sel] / 2.0, 1.0 - x)
        sel = ~inside & (q > 0)
        p[sel] = fdtrc(q[sel], f_dof, stat[sel] / q[sel])
        crit = np.where(inside, _per_rank(q, lambda k: f_dof * (1.0 - betaincinv((f_dof - k) / 2, k / 2, alpha))),
                        _per_rank(q, lambda k: k * fdtri(k, f_dof, 1.0 - alpha)))
        return self._test("tau", alpha, stat, p, crit, np.sqrt(eps2) if np.ndim(eps2) == 0 else np.sqrt(eps2[..., 0]))

    def _test(self, kind, alpha, stat, p, crit, eps):
        eps = float(eps) if np.ndim(eps) == 0 else _readonly(eps)
        return OutlierTest(kind=kind, alpha=alpha, statistic=_readonly(stat), p_value=_readonly(p),
                           critical_value=_readonly(crit), rejected=_readonly(stat > crit),
                           test_dof=self.test_dof, dof=self.dof, in_fit=self.in_fit, noise_level=eps)


_FIELDS = {"residual": "residuals", "mahalanobis": "mahalanobis_sq", "src_adjusted": "src_adjusted",
           "dst_adjusted": "dst_adjusted", "residual_cov": "residual_covariance",
           "redundancy": "redundancy_matrices", "statistic": "statistic", "standardized": "standardized"}


def _from_core(out, in_fit, dof, cost, npar):
    fields = {name: read_only(out[key]) for key, name in _FIELDS.items()}
    fields["test_dof"] = _readonly(out["rank"], np.int64)
    return PointDiagnostics(**fields, in_fit=_readonly(in_fit, bool), dof=int(dof), cost=cost, n_params=npar)


def _check_fit(fit):

    if not isinstance(fit, SimilarityFit):
        raise ValueError(f"fit must be a sim3fit.SimilarityFit, got {type(fit).__name__}")
    if fit.method != "ml":
        raise ValueError(f"diagnostics need the ML estimate (method='ml'): the residuals' covariance "
                         f"W⁻¹ − A·H⁻¹·Aᵀ is that of the ML estimator, and this fit is {fit.method!r}")
    # A's columns are (ω, t, s) or (ω, t): other parameter sets (a fixed rotation axis, a
    # translation only) would need their own (refused rather than diagnosed wrongly)
    if getattr(fit, "rotation_axis", None) is not None or getattr(fit, "parameters", "similarity") not in (
            "similarity", "rigid"):
        raise ValueError("diagnostics are for the similarity and the rigid fit (parameters 'similarity' or "
                         "'rigid', no rotation_axis)")


def checked_inputs(src, dst, src_cov, dst_cov, min_points=3):
    """src, dst (N, 3) and their covariances (N or 1, 3, 3), fully checked (finite, in range, PSD)."""
    src = as_points(src, "src", min_points)
    dst = as_points(dst, "dst", min_points)
    if src.shape != dst.shape:
        raise ValueError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    n = src.shape[0]
    Vs = as_covariances(src_cov, "src_cov", n, "dst_cov", dst_cov is not None)
    Vd = as_covariances(dst_cov, "dst_cov", n, "src_cov", src_cov is not None)
    return src, dst, Vs, Vd


def _mask(in_fit, n):
    if in_fit is None:
        return None
    a = np.asarray(in_fit)
    if a.dtype != bool or a.shape != (n,):
        raise ValueError(f"in_fit must be a boolean array of shape ({n},), got {a.dtype} of shape {a.shape}")
    return np.ascontiguousarray(a, dtype=np.uint8)


def point_diagnostics(fit, src, dst, src_cov=None, dst_cov=None, *, in_fit=None, threads=None) -> PointDiagnostics:
    """Per-point diagnostics of an ML fit (method "ml") of these data.

    src, dst, src_cov, dst_cov: the data of the fit, in any form :func:`sim3fit.fit_similarity`
    takes; with ``in_fit`` (a boolean mask of N points) the fit was of the points it selects, and
    the others are diagnosed as points left out (their Q_α is W_α⁻¹ + A_α·H⁻¹·A_αᵀ). Raises
    ValueError when the data are not those of the fit (J over the fitted points differs from
    fit.cost), or when H is singular at the estimate (the parameters are not determined).
    """

    _check_fit(fit)
    src, dst, Vs, Vd = checked_inputs(src, dst, src_cov, dst_cov)
    n = src.shape[0]
    mask = _mask(in_fit, n)
    n_fit = n if mask is None else int(mask.sum())
    if n_fit != fit.n_points:
        raise ValueError(f"the fit is of {fit.n_points} points, but {n_fit} are given"
                         + (" (in_fit selects them)" if mask is not None else ""))
    npar = 6 if fit.fix_scale else 7
    out = _core.point_diagnostics(src, dst, Vs, Vd, np.ascontiguousarray(fit.R), np.ascontiguousarray(fit.t),
                                  float(fit.s), npar, mask, thread_count(threads))
    status = out["status"]
    if status == _core.DiagnosticsStatus.SINGULAR_HESSIAN:
        raise ValueError("the Gauss-Newton Hessian is singular at the estimate: the parameters are not "
                         "determined by the data, and neither is the residuals' covariance")
    if status == _core.DiagnosticsStatus.TOO_FEW_POINTS:
        raise ValueError("in_fit selects fewer than 3 points")
    J = float(out["cost"])
    if not abs(J - fit.cost) <= 1e-6 * max(J, fit.cost) + 1e-9 * n_fit:
        raise ValueError(f"these are not the data of the fit: J over the fitted points is {J:.6g}, the fit's "
                         f"cost is {fit.cost:.6g} (same points, covariances and in_fit as the fit?)")
    in_mask = np.ones(n, bool) if mask is None else mask.astype(bool)
    return _from_core(out, in_mask, 3 * n_fit - npar, fit.cost, npar)


def batch_diagnostics(fits, src, dst, src_cov=None, dst_cov=None, *, threads=None) -> PointDiagnostics:
    """Per-point diagnostics of the B problems of a :class:`sim3fit.SimilarityFitBatch` (method
    "ml"), all points in each fit: arrays with a leading B (cost (B,)); rows of problems that did
    not converge are not meaningful."""

    if not isinstance(fits, SimilarityFitBatch):
        raise ValueError(f"fits must be a sim3fit.SimilarityFitBatch, got {type(fits).__name__}")
    if fits.method != "ml":
        raise ValueError(f"diagnostics need the ML estimate (method='ml'), got {fits.method!r}")
    src = core_array(_as_float_array(src, "src"))
    dst = core_array(_as_float_array(dst, "dst"))
    B, N = len(fits), fits.n_points
    if src.shape != (B, N, 3) or dst.shape != (B, N, 3):
        raise ValueError(f"src and dst must have the batch's shape ({B}, {N}, 3), got {src.shape} and {dst.shape}")
    Vs = _batch_covariances(src_cov, "src_cov", B, N, "dst_cov", dst_cov is not None)
    Vd = _batch_covariances(dst_cov, "dst_cov", B, N, "src_cov", src_cov is not None)
    npar = 6 if fits.fix_scale else 7
    out = _core.point_diagnostics_batch(src, dst, Vs, Vd, np.ascontiguousarray(fits.R), np.ascontiguousarray(fits.t),
                                        np.ascontiguousarray(fits.s), npar, thread_count(threads))
    return _from_core(out, np.ones((B, N), bool), fits.dof, _readonly(np.array(fits.cost)), npar)


@dataclass(frozen=True)
class SnoopingStep:
    """One round of data snooping: the worst point of the fit of n_points points and its test."""

    index: int
    statistic: float
    p_value: float
    critical_value: float
    rejected: bool
    n_points: int


@dataclass(frozen=True, eq=False)
class DataSnooping:
    """The result of :func:`data_snooping`.

    fit : the ML fit of the points kept (a SimilarityFit); inliers : (N,) bool, the points kept;
    removed : indices in the order of removal; steps : one SnoopingStep per round (the last one
    is the worst point that was not rejected, unless the rounds ran out); test : the final test
    of every point (the removed ones as points left out of the fit); diagnostics : the final
    PointDiagnostics; kind, alpha : the test used.
    """

    fit: object
    inliers: np.ndarray
    removed: tuple
    steps: tuple
    test: OutlierTest
    diagnostics: PointDiagnostics
    kind: str
    alpha: float


def data_snooping(src, dst, src_cov=None, dst_cov=None, *, alpha=0.001, test="tau", noise_level=1.0,
                  fix_scale=None, max_removals=None, max_iter=100, parameters=None) -> DataSnooping:
    """Iterative data snooping (Baarda): fit, test every point, remove the one with the smallest
    p-value if it is rejected, refit, until none is rejected.

    test : "tau" (Pope: ε estimated from each fit; needs dof > 3) or "w" (Baarda: ε =
        noise_level known, 1 when the covariances are absolute).
    noise_level : ε, the scale of the covariances, for the w-test (default 1: absolute); the
        τ-test estimates ε and does not read it (None is refused for the w-test: use "tau").
    alpha : per-point significance level of each round.
    parameters : "similarity" (default) or "rigid", as in :func:`sim3fit.fit_similarity`
        (``fix_scale=True``: the deprecated spelling of "rigid").
    max_removals : stop after this many removals (default: while the fit keeps dof > 3 for the
        τ-test, or 4 points for the w-test).
    Returns a :class:`DataSnooping`.
    """

    if test not in _TESTS:
        raise ValueError(f"test must be one of {_TESTS}, got {test!r}")
    alpha = _check_alpha(alpha)
    if test == "w":
        noise_level = _check_noise_level(noise_level)
    if max_removals is not None and not (isinstance(max_removals, (int, np.integer)) and not isinstance(max_removals, bool)
                                         and max_removals >= 0):
        raise ValueError(f"max_removals must be an integer >= 0 or None, got {max_removals!r}")
    src, dst, Vs, Vd = checked_inputs(src, dst, src_cov, dst_cov)
    n = src.shape[0]
    parameters = parameter_set(parameters, fix_scale, ("similarity", "rigid"), "data_snooping")
    npar = 6 if parameters == "rigid" else 7
    keep = np.ones(n, bool)
    removed, steps = [], []

    def subset(V, mask):
        return V if V.shape[0] == 1 else V[mask]

    while True:
        fit = fit_similarity(src[keep], dst[keep], subset(Vs, keep), subset(Vd, keep), parameters=parameters,
                             max_iter=max_iter)
        diag = point_diagnostics(fit, src, dst, Vs, Vd, in_fit=keep.copy())
        result = diag.w_test(alpha, noise_level) if test == "w" else diag.tau_test(alpha)
        worst = result.worst(among=keep)
        steps.append(SnoopingStep(index=worst, statistic=float(result.statistic[worst]),
                                  p_value=float(result.p_value[worst]),
                                  critical_value=float(result.critical_value[worst]),
                                  rejected=bool(result.rejected[worst]), n_points=int(keep.sum())))
        # another removal must leave a fit that can be tested: dof > 3 (τ) or 4 points
        room = 3 * (keep.sum() - 1) - npar > 3 if test == "tau" else keep.sum() - 1 >= 4
        if not result.rejected[worst] or not room or (max_removals is not None and len(removed) >= max_removals):
            break
        keep[worst] = False
        removed.append(worst)
    return DataSnooping(fit=fit, inliers=_readonly(keep), removed=tuple(removed), steps=tuple(steps),
                        test=result, diagnostics=diag, kind=test, alpha=alpha)


# the methods SimilarityFit.diagnostics and SimilarityFitBatch.diagnostics (_provided.py)
provide("SimilarityFit.diagnostics", point_diagnostics)
provide("SimilarityFitBatch.diagnostics", batch_diagnostics)
