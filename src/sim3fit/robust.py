"""The robust similarity: LO-RANSAC whose inlier test is each point's own covariance.

Model and conventions as in :mod:`sim3fit.fit`: dst ≈ s·R·src + t, covariances ε²·V0 with V0
given, ω a left perturbation, covariance order (ω, t, s). A point is an inlier of (R, t, s) when

    e_αᵀ W_α(s, R) e_α ≤ ε²·χ²₃(p),   e_α = r'_α − s·R·r_α − t,   W_α = (s²·R·V0[r_α]·Rᵀ + V0[r'_α])⁻¹,

i.e. when its residual lies inside the p-probability ellipsoid of its own covariance: a point
measured badly along a viewing ray may be far off along that ray, a well measured one may not.
The compiled core (cpp/include/sim3fit/robust.hpp) draws 3-point samples, fits each by Method 1
(closed form), scores it (MSAC with ε known, the κ-quantile of the sizes with ε unknown), locally
optimises every new best by the ML fit (Method 3) on its inliers, and stops when an all-inlier
sample has been drawn with the requested confidence. The result is the ML fit on the inliers,
with its covariance. docs/outliers.md has the details and the measurements.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import _core
from ._arrays import core_array, read_only
from ._validate import (GeometryError, _as_float_array, check_max_iter, covariance_defects, parameter_set,
                        thread_count)
from .results import SimilarityFit

__all__ = ["RobustFit", "RobustFitBatch", "fit_similarity_robust", "fit_similarity_robust_batch"]

_STOP_NAMES = {_core.RobustStop.CONFIDENCE: "confidence", _core.RobustStop.MAX_TRIALS: "max_trials",
               _core.RobustStop.NO_MODEL: "no_model", _core.RobustStop.FEW_INLIERS: "few_inliers"}
_MAX_TRIALS_CAP = 2**62




def _number(x, name, lo, hi, lo_open=True, hi_open=True):
    if not (isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and math.isfinite(x)):
        raise ValueError(f"{name} must be a number, got {x!r}")
    ok = (x > lo if lo_open else x >= lo) and (x < hi if hi_open else x <= hi)
    if not ok:
        interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        raise ValueError(f"{name} must be in {interval}, got {x!r}")
    return float(x)


def _count(x, name, minimum):
    if not (isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x >= minimum):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {x!r}")
    return int(min(x, _MAX_TRIALS_CAP))


def _options(noise_level, inlier_probability, confidence, max_trials, min_trials, seed, min_inlier_ratio, max_iter):
    """The checked options as the core takes them (after the parameter set's npar)."""
    from scipy.special import chdtri  # the χ² quantile without importing scipy.stats (~1 s)

    if noise_level is not None:
        if not (isinstance(noise_level, (int, float, np.integer, np.floating)) and not isinstance(noise_level, bool)
                and math.isfinite(noise_level) and noise_level > 0):
            raise ValueError(f"noise_level must be a finite number > 0 or None (estimated), got {noise_level!r}")
    p = _number(inlier_probability, "inlier_probability", 0.0, 1.0)
    confidence = _number(confidence, "confidence", 0.0, 1.0)
    max_trials = _count(max_trials, "max_trials", 1)
    min_trials = _count(min_trials, "min_trials", 0)
    if not (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and 0 <= seed < 2**64):
        raise ValueError(f"seed must be an integer in [0, 2**64), got {seed!r}")
    kappa = 0.0 if min_inlier_ratio is None else _number(min_inlier_ratio, "min_inlier_ratio", 0.0, 1.0, hi_open=False)
    max_iter = check_max_iter(max_iter)
    c = float(chdtri(3, 1.0 - p))  # χ²₃(p)
    return dict(noise_level=0.0 if noise_level is None else float(noise_level), chi2=c,
                confidence=confidence, max_trials=max_trials, min_trials=min_trials, min_inlier_ratio=kappa,
                seed=int(seed), max_iter=max_iter), p


@dataclass(frozen=True, eq=False)
class RobustFit:
    """The result of :func:`fit_similarity_robust`.

    Attributes
    ----------
    fit : SimilarityFit — the ML fit (Method 3) on the inliers, with its covariance over (ω, t, s),
        its cost, dof (3·n_inliers − 7) and its own ε̂ = sqrt(2J/dof) over the inliers.
    inliers : (N,) bool, read-only — the points of ``fit``: those with e_αᵀW_αe_α ≤ threshold
        under it.
    n_points : N. n_inliers : inliers.sum().
    noise_level : ε of the inlier test — the one given, or the robust estimate from the final
        model's blunder statistics (the growing set of the smallest, docs/outliers.md);
        noise_level_given says which.
    threshold : ε²·χ²₃(inlier_probability), the bound on e_αᵀW_αe_α.
    trials : samples drawn; local_optimisations : new bests refined by ML fits.
    stop_reason : "confidence" (an all-inlier sample was drawn with the requested confidence at
        the best inlier count) or "max_trials" (the limit came first).
    refinements : ML fits of the final stage; refinement_converged : the inliers of the final fit
        are the points it was fitted to (False: the inlier set still changed at the limit).
    seed, confidence, inlier_probability : as given.
    log_nfa : ε unknown (noise_level and min_inlier_ratio None): the scale phase's best
        a-contrario log NFA (< 0: a meaningful structure); None otherwise. rival_log_nfa : the best
        one of a local optimum with another inlier set (inf: none).
    scale_splits : ML fits on an inner population before ε was taken (docs/outliers.md).
    split_statistic : 2·log LR of two scaled χ²₃ populations against one in the final inliers'
        sizes (0 when not computed).
    tighter_statistic, tighter_adopted : ε unknown, when the inliers were at least 80 % of the
        points: the second opinion's tightness test (how much better the tightest structure's own
        model fits its points than the result's model does, in its ε²; 0: not run), and whether
        the fit was redone from that structure (docs/outliers.md).
    structure_problem : None, or why the data do not single out one inlier structure (no
        meaningful structure, the inliers two populations, the separation not settled); then
        converged is False and message says it.
    R, t, s, transform, covariance, std_errors, converged, message : those of ``fit``
    (converged also requires refinement_converged and no structure_problem).
    """

    fit: SimilarityFit
    inliers: np.ndarray
    n_points: int
    noise_level: float
    noise_level_given: bool
    threshold: float
    trials: int
    local_optimisations: int
    stop_reason: str
    refinements: int
    refinement_converged: bool
    seed: int
    confidence: float
    inlier_probability: float
    log_nfa: float = None
    rival_log_nfa: float = math.inf
    scale_splits: int = 0
    split_statistic: float = 0.0
    tighter_statistic: float = 0.0
    tighter_adopted: bool = False

    @property
    def structure_problem(self):
        return _structure_problem(self.log_nfa, self.scale_splits, self.split_statistic)

    @property
    def R(self):
        return self.fit.R

    @property
    def t(self):
        return self.fit.t

    @property
    def s(self):
        return self.fit.s

    @property
    def transform(self):
        return self.fit.transform

    @property
    def covariance(self):
        return self.fit.covariance

    @property
    def std_errors(self):
        return self.fit.std_errors

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def outliers(self) -> np.ndarray:
        """Indices of the points that are not inliers."""
        return np.flatnonzero(~self.inliers)

    @property
    def converged(self) -> bool:
        return bool(self.fit.converged and self.refinement_converged and self.structure_problem is None)

    @property
    def message(self) -> str:
        text = _robust_message(self.stop_reason, self.trials, self.confidence, self.n_inliers, self.n_points,
                               self.refinement_converged, self.refinements, self.fit.message)
        problem = self.structure_problem
        return text if problem is None else f"{problem}; {text}"

    def diagnostics(self, src, dst, src_cov=None, dst_cov=None):
        """Per-point diagnostics of all N points against the final fit, the outliers as points
        left out of it (:func:`sim3fit.diagnostics.point_diagnostics` with in_fit = inliers)."""
        from .diagnostics import point_diagnostics

        return point_diagnostics(self.fit, src, dst, src_cov, dst_cov, in_fit=np.array(self.inliers))

    def to_dict(self) -> dict:
        """JSON-ready: the fit's fields (sim3fit.SimilarityFit.to_dict) and the robust ones."""
        d = self.fit.to_dict()
        d["robust"] = {"n_points": self.n_points, "n_inliers": self.n_inliers, "inliers": self.inliers.tolist(),
                       "noise_level": self.noise_level, "noise_level_given": self.noise_level_given,
                       "threshold": self.threshold, "inlier_probability": self.inlier_probability,
                       "trials": self.trials, "local_optimisations": self.local_optimisations,
                       "stop_reason": self.stop_reason, "refinements": self.refinements,
                       "refinement_converged": self.refinement_converged, "seed": self.seed,
                       "confidence": self.confidence, "message": self.message,
                       "log_nfa": self.log_nfa, "rival_log_nfa": _finite_or_none(self.rival_log_nfa),
                       "scale_splits": self.scale_splits, "split_statistic": self.split_statistic,
                       "tighter_statistic": self.tighter_statistic, "tighter_adopted": self.tighter_adopted,
                       "structure_problem": self.structure_problem}
        return d

    def __repr__(self):
        return (f"RobustFit(n_inliers={self.n_inliers}/{self.n_points}, noise_level={self.noise_level:.4g}"
                f"{'' if self.noise_level_given else ' (estimated)'}, trials={self.trials}, "
                f"stop_reason={self.stop_reason!r}, fit={self.fit!r})")


def _computed(x):
    """The core's log NFA, None where it was not computed (NaN: ε known or κ given)."""
    return None if math.isnan(x) else float(x)


def _finite_or_none(x):
    return float(x) if x is not None and math.isfinite(x) else None


def _structure_problem(log_nfa, scale_splits, split_statistic):
    """Why the data do not single out one inlier structure (ε unknown), or None."""
    if log_nfa is not None and not log_nfa < 0.0:
        return (f"no meaningful inlier structure (best log NFA {log_nfa:.3g} >= 0: as concentrated sets arise by "
                "chance among points of no structure); give noise_level")
    if scale_splits >= _core.SPLIT_ROUNDS:
        return (f"the inliers were still two populations after {scale_splits} fits on the inner one: blunders "
                "of a size close to the noise may be among them; give noise_level")
    if split_statistic > _core.SPLIT_WARN:
        return (f"the inliers' sizes look like two populations (2·log LR {split_statistic:.3g} > "
                f"{_core.SPLIT_WARN:g}): blunders of a size close to the noise may be among them; give noise_level")
    return None


def _robust_message(stop_reason, trials, confidence, n_inliers, n_points, refinement_converged, refinements,
                    fit_message):
    """The message of a robust fit: how the sampling stopped, then the final ML fit's message."""
    if stop_reason == "confidence":
        text = (f"{trials} trials: an all-inlier sample drawn with confidence {confidence:g} "
                f"at {n_inliers}/{n_points} inliers")
    else:
        text = (f"max_trials reached ({trials}) before an all-inlier sample was drawn with confidence "
                f"{confidence:g} at {n_inliers}/{n_points} inliers")
    if not refinement_converged:
        text += f"; the inlier set still changed after {refinements} refits of the final model"
    return f"{text}; ML fit on the inliers: {fit_message}"


def _no_model_error(stop, n):
    """The error of a robust fit that found no model (stop NO_MODEL or FEW_INLIERS)."""
    if stop == _core.RobustStop.NO_MODEL:
        return GeometryError("src/dst: every 3-point sample drawn was degenerate (nearly collinear points): no "
                             "hypothesis to test; the points may lie on a line")
    return ValueError(f"no model with 3 or more inliers among the {n} points: give noise_level, or check the "
                      "covariances (a point whose s²·R·V0[r]·Rᵀ + V0[r'] is singular is never an inlier)")


def _raise_no_model(stop, n):
    raise _no_model_error(stop, n)


def fit_similarity_robust(src, dst, src_cov=None, dst_cov=None, *, noise_level=None, inlier_probability=0.999,
                          confidence=0.999, max_trials=100_000, min_trials=0, seed=0, fix_scale=None,
                          min_inlier_ratio=None, max_iter=100, parameters=None, rotation_axis=None) -> RobustFit:
    """Robust ML similarity dst ≈ s·R·src + t from correspondences with outliers, every point
    tested in the metric of its own covariance.

    Parameters
    ----------
    src, dst : (N, 3) array_like, N >= 4.
    src_cov, dst_cov : the normalised covariances V0, in any form of :func:`sim3fit.fit_similarity`.
    noise_level : float > 0, optional
        ε, when the covariances of the points are ε²·V0 with ε known (1: V0 is absolute). None:
        ε is estimated robustly from the data (see Notes).
    inlier_probability : float in (0, 1)
        p of the inlier test e_αᵀW_αe_α ≤ ε²·χ²₃(p): the probability that a point without a
        blunder passes it (0.999: 1 in 1000 good points is lost; a blunder passes only if it is
        inside the 3.9-sigma ellipsoid of its point).
    confidence : float in (0, 1)
        Sampling stops once a sample of 3 inliers has been drawn with this probability, at the
        inlier count of the best model so far.
    max_trials, min_trials : bounds on the number of samples.
    seed : int in [0, 2**64)
        Seed of the sampler (xoshiro256** seeded by splitmix64): the same seed gives the same
        result on every platform.
    parameters : {"similarity", "rigid"}, optional
        As in :func:`sim3fit.fit_similarity` (default "similarity"; "rigid": s = 1).
    fix_scale : bool, deprecated
        True is ``parameters="rigid"`` (a DeprecationWarning; both given must agree).
    min_inlier_ratio : float in (0, 1], optional
        κ, with noise_level None: the hypotheses are scored by the κ-quantile of the sizes
        e_αᵀW_αe_α (at least this fraction of the points must be inliers). None (default): by
        their a-contrario log NFA, which needs no κ (see Notes).
    max_iter : LM iteration limit of each ML fit.
    rotation_axis : (3,) array_like, optional
        R turns about this axis only (as in :func:`sim3fit.fit_similarity`; (0, 0, 1): rpg's
        posyaw). The sampling runs with a free rotation, whose model contains the axis's (a point
        that fits the axis model fits it too), so its inliers are the start; then the ML fit about
        the axis on them, and every point re-tested in its own metric against the same threshold,
        refitted until the set stands (at most 10 rounds; ``refinement_converged`` says whether it
        did).

    Returns
    -------
    RobustFit
        The ML fit on the inliers (``.fit``, a SimilarityFit), the inlier mask, the trial count,
        the reason sampling stopped, the noise level of the test.

    Raises
    ------
    ValueError
        Bad input (as :func:`sim3fit.fit_similarity`), bad options, no model with 3 inliers.
    GeometryError
        Every sample degenerate (the points lie on a line), or degenerate inliers.

    Notes
    -----
    With noise_level and min_inlier_ratio None, a first phase on a random subset of at most 256
    points scores the samples by their a-contrario log NFA in each point's own metric (the
    background: dst anywhere in the data's principal box); from its best model, while the set of
    its smallest sizes is two scaled χ²₃ populations, the ML fit on the inner one; ε from the
    model left by growing the set of its smallest sizes while the next one is within ε_j²·c (after
    MSSE); then the known-ε phase with that ε, and the final stage re-estimates ε from the final
    fit's blunder statistics. ``converged`` is False with a ``structure_problem`` when no structure
    is meaningful or the inliers are two populations (docs/outliers.md, with what is not solved
    yet: 80–90 % blunders of 10–100σ across the ellipsoids). With κ given, the first phase scores
    by the κ-quantile for the trials an inlier ratio κ needs. ``noise_level`` of the result reports
    ε; ``fit.noise_level`` is the fit's own sqrt(2J/dof) over the inliers.
    """
    from .diagnostics import checked_inputs
    from .fit import _compiled_result, _unit_axis

    opts, p = _options(noise_level, inlier_probability, confidence, max_trials, min_trials, seed, min_inlier_ratio,
                       max_iter)
    if rotation_axis is not None:
        rotation_axis = _unit_axis(rotation_axis)  # refused before any work
    src, dst, Vs, Vd = checked_inputs(src, dst, src_cov, dst_cov, min_points=4)
    n = src.shape[0]
    rigid = parameter_set(parameters, fix_scale, ("similarity", "rigid"), "fit_similarity_robust") == "rigid"
    npar = 6 if rigid else 7
    run = _core.fit_robust(src, dst, Vs, Vd, npar, **opts)
    stop, n_in, eps = run["stop"], run["n_inliers"], run["noise_level"]
    if stop in (_core.RobustStop.NO_MODEL, _core.RobustStop.FEW_INLIERS):
        _raise_no_model(stop, n)
    inliers = read_only(run["inliers"].view(bool), None)
    sub = lambda V: V if V.shape[0] == 1 else V[inliers]
    try:
        fit = _compiled_result(run["fit"], sub(Vs), sub(Vd), "ml", opts["max_iter"], rigid, npar, int(n_in),
                               names=("src[inliers]", "dst[inliers]"))
    except ValueError as exc:  # degenerate inliers (GeometryError is a ValueError)
        raise type(exc)(f"the {int(n_in)} inliers of the robust fit: {exc}") from None
    free = RobustFit(fit=fit, inliers=inliers, n_points=n, noise_level=float(eps),
                     noise_level_given=noise_level is not None, threshold=float(eps) ** 2 * opts["chi2"],
                     trials=int(run["trials"]), local_optimisations=int(run["local_optimisations"]),
                     stop_reason=_STOP_NAMES[stop], refinements=int(run["refinements"]),
                     refinement_converged=bool(run["refinement_converged"]), seed=int(seed),
                     confidence=opts["confidence"], inlier_probability=p,
                     log_nfa=_computed(run["log_nfa"]), rival_log_nfa=float(run["rival_log_nfa"]),
                     scale_splits=int(run["scale_splits"]), split_statistic=float(run["split_statistic"]),
                     tighter_statistic=float(run["tighter_statistic"]), tighter_adopted=bool(run["tighter_adopted"]))
    if rotation_axis is None:
        return free
    return _about_axis(free, src, dst, Vs, Vd, "rigid" if rigid else "similarity", rotation_axis, opts["max_iter"])


_AXIS_ROUNDS = 10


def _about_axis(free, src, dst, Vs, Vd, parameters, axis, max_iter):
    """fit_similarity_robust(rotation_axis=...) from the free robust fit `free` (see its docs):
    the ML fit about the axis on free's inliers, every point re-tested against free's threshold,
    until the set stands."""
    import dataclasses

    from .fit import fit_similarity

    sub = lambda V, keep: V if V.shape[0] == 1 else V[keep]  # noqa: E731
    inliers = np.array(free.inliers)
    stood = False
    for rounds in range(1, _AXIS_ROUNDS + 1):
        try:
            fit = fit_similarity(src[inliers], dst[inliers], sub(Vs, inliers), sub(Vd, inliers), parameters=parameters,
                                 rotation_axis=axis, max_iter=max_iter)
        except ValueError as exc:  # degenerate inliers (GeometryError is a ValueError)
            raise type(exc)(f"the {int(inliers.sum())} inliers of the robust fit about the axis: {exc}") from None
        e = dst - fit.transform.apply(src)
        M = fit.s ** 2 * np.einsum("ij,njk,lk->nil", fit.R, np.broadcast_to(Vs, (src.shape[0], 3, 3)), fit.R) + Vd
        sizes = np.einsum("ni,ni->n", e, np.linalg.solve(M, e[:, :, None])[:, :, 0])
        kept = sizes <= free.threshold
        if np.array_equal(kept, inliers):
            stood = True
            break
        if kept.sum() < 4 or rounds == _AXIS_ROUNDS:
            break  # the fit stays the one of `inliers` (refinement_converged says the set moved)
        inliers = kept
    return dataclasses.replace(free, fit=fit, inliers=read_only(inliers, bool), refinements=free.refinements + rounds,
                               refinement_converged=free.refinement_converged and stood)


@dataclass(frozen=True, eq=False)
class RobustFitBatch:
    """The results of :func:`fit_similarity_robust_batch` as arrays over B problems: R (B, 3, 3),
    t (B, 3), s (B,), cost (B,) (J of the final ML fit over the inliers), inliers (B, N) bool,
    n_inliers (B,), trials (B,), noise_level (B,) (ε of the inlier test, as RobustFit's),
    stop_reason (B strings), converged (B,) (the final ML fit converged, on a consistent inlier
    set); and, as for SimilarityFitBatch, the final fits' dof (B,) (3·n_inliers − 7, − 6 rigid),
    covariance and covariance_apriori (B, 7, 7) (6×6 rigid; inf where there is no fit),
    iterations (B,), status (B,) (the LM's, or 10 bad input, 11 degenerate: no model), message
    (B strings, as RobustFit.message) and warnings (B tuples: the final fits' GeometryWarning
    texts, collected, not issued); with ε unknown log_nfa, rival_log_nfa, scale_splits,
    split_statistic, tighter_statistic and tighter_adopted (B,) as RobustFit's (log_nfa NaN where not computed), and converged False with
    the reason first in message where RobustFit.structure_problem would say so."""

    R: np.ndarray
    t: np.ndarray
    s: np.ndarray
    cost: np.ndarray
    inliers: np.ndarray
    n_inliers: np.ndarray
    trials: np.ndarray
    noise_level: np.ndarray
    stop_reason: tuple
    converged: np.ndarray
    dof: np.ndarray = None
    covariance: np.ndarray = None
    covariance_apriori: np.ndarray = None
    iterations: np.ndarray = None
    status: np.ndarray = None
    message: tuple = ()
    warnings: tuple = ()
    parameters: str = "similarity"
    log_nfa: np.ndarray = None
    rival_log_nfa: np.ndarray = None
    scale_splits: np.ndarray = None
    split_statistic: np.ndarray = None
    tighter_statistic: np.ndarray = None
    tighter_adopted: np.ndarray = None

    @property
    def std_errors(self) -> np.ndarray:
        """sqrt(diag(covariance)) of each final fit (B, 7)."""
        return read_only(np.sqrt(np.clip(np.diagonal(self.covariance, axis1=-2, axis2=-1), 0.0, None)))

    def to_dict(self) -> dict:
        """JSON-ready: every field as lists (the same keys as SimilarityFitBatch.to_dict where the
        concepts are shared)."""
        d = {}
        for name in ("R", "t", "s", "cost", "dof", "covariance", "covariance_apriori", "std_errors", "iterations",
                     "converged", "status", "inliers", "n_inliers", "trials", "noise_level", "scale_splits",
                     "split_statistic", "tighter_statistic", "tighter_adopted"):
            d[name] = np.asarray(getattr(self, name)).tolist()
        for name in ("log_nfa", "rival_log_nfa"):
            d[name] = [_finite_or_none(x) for x in np.asarray(getattr(self, name)).tolist()]
        d["message"], d["stop_reason"] = list(self.message), list(self.stop_reason)
        d["warnings"] = [list(w) for w in self.warnings]
        d["parameters"] = self.parameters
        return d

    def __len__(self):
        return self.R.shape[0]


def fit_similarity_robust_batch(src, dst, src_cov=None, dst_cov=None, *, noise_level=None,
                                inlier_probability=0.999, confidence=0.999, max_trials=100_000, min_trials=0,
                                seed=0, fix_scale=None, min_inlier_ratio=None, max_iter=100,
                                threads=None, parameters=None) -> RobustFitBatch:
    """:func:`fit_similarity_robust` of B problems (src, dst (B, N, 3); covariances in the forms
    of :func:`sim3fit.fit_similarity_batch`) in parallel over the core's threads; problem b is
    sampled with seed + b. Points must be finite (checked); a problem whose inliers are
    degenerate or whose fit fails has converged False."""
    from .batch import _batch_covariances

    opts, _ = _options(noise_level, inlier_probability, confidence, max_trials, min_trials, seed, min_inlier_ratio,
                       max_iter)
    nthreads = thread_count(threads)
    src = core_array(_as_float_array(src, "src"))
    dst = core_array(_as_float_array(dst, "dst"))
    if src.ndim != 3 or src.shape[2] != 3 or src.shape[1] < 4:
        raise ValueError(f"src must have shape (B, N, 3) with N >= 4, got {src.shape}")
    if dst.shape != src.shape:
        raise ValueError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    for name, a in (("src", src), ("dst", dst)):
        if not np.isfinite(a).all():
            raise ValueError(f"{name} contains NaN or Inf")
    B, N = src.shape[:2]
    Vs = _batch_covariances(src_cov, "src_cov", B, N, "dst_cov", dst_cov is not None)
    Vd = _batch_covariances(dst_cov, "dst_cov", B, N, "src_cov", src_cov is not None)
    for name, V in (("src_cov", Vs), ("dst_cov", Vd)):
        if covariance_defects(V.reshape(-1, 3, 3)).any():
            raise ValueError(f"{name} has matrices that are not finite, symmetric positive semi-definite")
    rigid = parameter_set(parameters, fix_scale, ("similarity", "rigid"), "fit_similarity_robust_batch") == "rigid"
    npar = 6 if rigid else 7
    out = _core.fit_robust_batch(src, dst, Vs, Vd, npar, **opts, threads=nthreads)
    stop = out["stop"]
    fitted = stop <= int(_core.RobustStop.MAX_TRIALS)
    converged = ((out["code"] == _core.ProblemCode.OK) & (out["status"] == _core.LmStatus.CONVERGED)
                 & ~out["singular_h"] & out["refinement_converged"] & fitted)
    status, messages, warns = _batch_outcomes(out, Vs, Vd, fitted, opts, N)
    messages = list(messages)
    for b in range(B):
        problem = _structure_problem(_computed(out["log_nfa"][b]), int(out["scale_splits"][b]),
                                     float(out["split_statistic"][b])) if fitted[b] else None
        if problem is not None:
            converged[b] = False
            messages[b] = f"{problem}; {messages[b]}"
    messages = tuple(messages)
    return RobustFitBatch(R=read_only(out["R"]), t=read_only(out["t"]), s=read_only(out["s"]), cost=read_only(out["cost"]),
                          inliers=read_only(out["inliers"].view(bool), None),
                          n_inliers=read_only(out["n_inliers"], None), trials=read_only(out["trials"], None),
                          noise_level=read_only(out["noise_level"]),
                          stop_reason=tuple(_STOP_NAMES[_core.RobustStop(k)] for k in stop),
                          converged=read_only(converged, None),
                          dof=read_only(np.where(fitted, 3 * out["n_inliers"] - npar, 0), None),
                          covariance=read_only(out["covariance"]), covariance_apriori=read_only(out["covariance_apriori"]),
                          iterations=read_only(out["iterations"], None), status=read_only(status, None),
                          message=messages, warnings=warns, parameters="rigid" if rigid else "similarity",
                          log_nfa=read_only(out["log_nfa"]), rival_log_nfa=read_only(out["rival_log_nfa"]),
                          scale_splits=read_only(out["scale_splits"], None),
                          split_statistic=read_only(out["split_statistic"]),
                          tighter_statistic=read_only(out["tighter_statistic"]),
                          tighter_adopted=read_only(out["tighter_adopted"], None))


def _batch_outcomes(out, Vs, Vd, fitted, opts, N):
    """(status, messages, warnings) of the rows of a robust batch, by the single fit's rules: its
    no-model errors, the final fit's problem codes (on the inliers), LM status and warnings."""
    from .batch import BAD_INPUT, DEGENERATE, _RowInfo
    from .fit import _GEOMETRY_CODES, pipeline_problem, pipeline_status, pipeline_warnings

    B = out["stop"].shape[0]
    status = out["status"].copy()
    messages, warns = [""] * B, [()] * B
    for b in range(B):
        stop = _core.RobustStop(int(out["stop"][b]))
        if not fitted[b]:
            status[b] = DEGENERATE if stop == _core.RobustStop.NO_MODEL else BAD_INPUT
            messages[b] = str(_no_model_error(stop, N))
            continue
        row = _RowInfo(out, b)
        inliers = np.flatnonzero(out["inliers"][b])
        if row.index >= 0 and row.index < inliers.size:  # the final fit's point, among all N
            row.index = int(inliers[row.index])
        vs, vd = (V[b if V.shape[0] > 1 else 0] for V in (Vs, Vd))
        problem = pipeline_problem(row, vs, vd)
        if problem is not None:
            status[b] = DEGENERATE if row.code in _GEOMETRY_CODES else BAD_INPUT
            messages[b] = f"the {int(out['n_inliers'][b])} inliers of the robust fit: {problem}"
            continue
        fit_message = pipeline_status(row, opts["max_iter"])[1]
        if row.singular_h and status[b] == _core.LmStatus.CONVERGED:
            status[b] = _core.LmStatus.SINGULAR_HESSIAN
        messages[b] = _robust_message(_STOP_NAMES[stop], int(out["trials"][b]), opts["confidence"],
                                      int(out["n_inliers"][b]), N, bool(out["refinement_converged"][b]),
                                      int(out["refinements"][b]), fit_message)
        warns[b] = pipeline_warnings(row)
    return status, tuple(messages), tuple(warns)
