"""Immutable result objects of sim3fit's estimators."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._arrays import read_only
from ._provided import provided
from ._covariances import classify, is_given
from ._validate import PARAMETER_SETS, as_points
from .transform import Similarity

__all__ = ["SimilarityFit", "RotationFit", "PARAMETER_NAMES", "PARAMETER_SETS"]

#: Order of the parameters in every covariance matrix (the paper's eq. (30)).
PARAMETER_NAMES = ("omega_x", "omega_y", "omega_z", "t_x", "t_y", "t_z", "s")


def no_p_value_note(why):
    """The note of a JSON result whose covariances were not given: its p_value is null (one rule
    for `sim3fit fit`, `sim3fit traj` and `sim3fit helmert`)."""
    return (f"{why}, so there is no χ² p-value (p_value is null); the standard errors are scaled by the "
            "estimated noise level ε̂")




def _jsonable(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    return v


class _FitStatistics:
    """ε̂, standard errors and the χ² test from cost, dof and covariance: one implementation for
    a fit (numbers) and a batch (arrays with a leading B), shared by the results."""

    @property
    def noise_level(self):
        """ε̂ = sqrt(2J/dof); inf where there is no fit (dof 0 or cost inf: a problem of a batch
        that could not be fitted)."""
        cost, dof = np.asarray(self.cost, dtype=float), np.asarray(self.dof)
        with np.errstate(divide="ignore", invalid="ignore"):
            eps = np.where(dof > 0, np.sqrt(2.0 * cost / np.maximum(dof, 1)), np.inf)
        return _number_or_read_only(eps)

    @property
    def std_errors(self) -> np.ndarray:
        return read_only(np.sqrt(np.clip(np.diagonal(self.covariance, axis1=-2, axis2=-1), 0.0, None)))

    @property
    def p_value(self):
        """P(χ²_dof ≥ 2J); 0 where there is no fit."""
        # scipy.stats.chi2.sf is this function; scipy.special imports in a fraction of the time
        # scipy.stats takes (~1 s on a busy machine), which every CLI run would pay
        from scipy.special import chdtrc

        cost, dof = np.asarray(self.cost, dtype=float), np.asarray(self.dof)
        fitted = np.isfinite(cost) & (dof > 0)
        with np.errstate(invalid="ignore"):
            p = np.where(fitted, chdtrc(np.maximum(dof, 1), np.where(fitted, 2.0 * cost, 0.0)), 0.0)
        return _number_or_read_only(p)


def _number_or_read_only(a):
    return float(a) if a.ndim == 0 else read_only(a)


_ARRAY_FIELDS = ("R", "t", "covariance", "covariance_apriori", "gradient", "rotation_axis")


@dataclass(frozen=True, eq=False)
class SimilarityFit(_FitStatistics):
    """The estimate of dst ≈ s·R·src + t and what is known about its uncertainty.

    Attributes
    ----------
    R, t, s : the estimate (R proper rotation, t in the destination's units, s > 0; s == 1 for a rigid fit).
    transform : the same as a :class:`Similarity`.
    cost : J of eq. (9) at the estimate (with the covariances as given).
    dof : degrees of freedom of 2J, 3N minus the parameters estimated: 3N - 7 (similarity),
        3N - 6 (rigid), 3N - 5 and 3N - 4 (similarity and rigid with R about a fixed
        ``rotation_axis``: one rotation parameter), 3N - 3 (translation).
    noise_level : ε̂ = sqrt(2J / dof), the estimated factor by which the given covariances must be
        scaled (ε̂ ≈ 1 when the covariances are absolute and correct).
    covariance : (7, 7) over (ω, t, s) [rad, user units, 1] (6×6 over (ω, t) for a rigid or a
        translation-only fit; the latter's ω rows and columns are zero): ε̂²·H⁻¹, the a-posteriori
        covariance, valid when the covariances are known up to scale.
    covariance_apriori : H⁻¹, valid when the given covariances are absolute.
    std_errors : sqrt(diag(covariance)).
    p_value : P(χ²_dof ≥ 2J), the goodness-of-fit test; meaningful when the covariances are absolute.
    iterations, converged, message : how the numerics went (converged is False with a reason in
        message when the iteration stopped for anything but convergence).
    method : "ml", "isotropic" or "ml-rotation".
    warnings : messages about a poorly conditioned configuration (nearly collinear points, a
        handedness mismatch); each is also issued as a :class:`sim3fit.GeometryWarning`.
    reevaluations : rounds of covariances re-evaluated at the estimated true points (0 unless
        fit_similarity was given a covariance_model).
    rotation_axis : the unit axis a of a fit whose R turns about a fixed axis
        (``fit_similarity(rotation_axis=...)``; dof counts one rotation parameter), else None
        (``to_dict()`` always has the key: a list of 3, or None).
    parameters : which parameters were estimated: "similarity" (ω, t, s), "rigid" (ω, t; s = 1)
        or "translation" (t; R = I, s = 1).
    fix_scale : read-only, derived: True unless parameters is "similarity" (the older name;
        ``to_dict()`` keeps its key).
    """

    R: np.ndarray
    t: np.ndarray
    s: float
    cost: float
    dof: int
    covariance: np.ndarray
    covariance_apriori: np.ndarray
    iterations: int
    converged: bool
    message: str
    method: str
    n_points: int
    gradient: np.ndarray = field(default=None, repr=False)
    warnings: tuple = ()
    reevaluations: int = 0
    rotation_axis: np.ndarray = None
    parameters: str = "similarity"

    def __post_init__(self):
        for name in _ARRAY_FIELDS:
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, read_only(v))
        if self.parameters not in PARAMETER_SETS:
            raise ValueError(f"parameters must be one of {PARAMETER_SETS}, got {self.parameters!r}")

    @classmethod
    def _from_core(cls, core, converged, message, method, parameters="similarity", warnings=(), arrays=None,
                   dof=None, n_points=None):
        """Build from a core result (sim3fit._core.Fit) without the work that can wait: its
        numbers (R, t, s, cost, iterations, the covariances, the gradient, and dof and n_points
        unless given) are read from it when first asked for, and then kept; the fields at their
        class defaults are not stored. `arrays`: (R, t, covariance_apriori, covariance, gradient)
        given instead (fresh, read-only: computed by the caller)."""
        obj = _new(cls)
        d = {"converged": converged, "message": message, "method": method, "_core_fit": core}
        if warnings:
            d["warnings"] = warnings
        if parameters != "similarity":
            d["parameters"] = parameters
        if dof is not None:
            d["dof"] = dof
        if n_points is not None:
            d["n_points"] = n_points
        if arrays is not None:
            d.update(zip(("R", "t", "covariance_apriori", "covariance", "gradient"), arrays))
        _set(obj, "__dict__", d)  # (frozen: the dataclass's __setattr__ refuses)
        return obj

    def __getattr__(self, name):
        # only for attributes not yet in __dict__: the numbers of a result made by _from_core
        core = self.__dict__.get("_core_fit")
        if core is None or name not in _CORE_FIELDS:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        value = getattr(core, name)  # a fresh read-only array (or None: no gradient)
        self.__dict__[name] = value
        return value

    def __getstate__(self):
        # pickles and copies carry the arrays themselves, not the core's object
        state = dict(self.__dict__)
        if state.pop("_core_fit", None) is not None:
            for name in _CORE_FIELDS:
                state[name] = getattr(self, name)
        return state

    @property
    def transform(self) -> Similarity:
        if "_core_fit" in self.__dict__:  # the core's estimate: a rotation, checked there
            return Similarity._trusted(self.R, self.t, self.s)
        return Similarity(self.R, self.t, self.s)

    @property
    def fix_scale(self) -> bool:
        """True unless parameters is "similarity": the older name, derived from ``parameters``."""
        return self.parameters != "similarity"

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return PARAMETER_NAMES[:6] if self.fix_scale else PARAMETER_NAMES

    @property
    def axis_angle(self):
        """(unit axis, angle in radians) of R."""
        return self.transform.axis_angle

    def diagnostics(self, src, dst, src_cov=None, dst_cov=None, *, in_fit=None):
        """Per-point diagnostics of this ML fit of these data — residuals, Mahalanobis sizes,
        adjusted coordinates, the residuals' covariance given the estimate, redundancy numbers,
        and the w- and τ-tests: :func:`sim3fit.diagnostics.point_diagnostics` (computed on
        request; the fit does not keep its data)."""
        return provided("SimilarityFit.diagnostics")(self, src, dst, src_cov, dst_cov, in_fit=in_fit)
    def helmert(self, *, convention=None, exact=None, apriori=False, reference_point=None):
        """Helmert parameters (m, arcsec, ppm) with standard errors and correlations in mm, mas,
        ppb, propagated from ``covariance`` (``apriori=True``: ``covariance_apriori``) through the
        exact Jacobian: a :class:`sim3fit.geodesy.helmert.HelmertEstimate` (docs/helmert.md).
        ``reference_point`` (3,) [m], e.g. the centroid ``src.mean(axis=0)``: the
        Molodensky–Badekas form about that point, X_B = T_P + P + scale·M·(X_A − P)
        (docs/geodesy.md)."""
        return provided("SimilarityFit.helmert")(self, convention, exact, apriori=apriori,
                                                 reference_point=reference_point)

    def apply_with_covariance(self, points, cov=None, *, apriori=False, full=False):
        """Transform further points by the estimate, y = s·R·x + t, with their covariance.

        Parameters
        ----------
        points : (N, 3) points x in the source frame, not among the fitted ones (their errors
            independent of the estimate's).
        cov : their own covariance, in the source unit squared: any per-point form of
            fit_similarity ((N, 3, 3), (3, 3), (N, 3), (N,), a scalar) or one (3N, 3N) matrix
            (point-major); None: the points are exact (only the estimate's uncertainty counts).
        apriori : propagate ``covariance_apriori`` (H⁻¹, for absolute covariances) instead of
            the a-posteriori ``covariance`` (ε̂²·H⁻¹, the default).
        full : return the (3N, 3N) covariance of all transformed points (point-major), whose
            off-diagonal blocks are the correlations the shared estimate induces, instead of the
            (N, 3, 3) blocks.

        Returns
        -------
        (y, C) : y (N, 3) in the destination frame; C (N, 3, 3) (or (3N, 3N) with ``full``) in the
            destination unit squared, to first order:
            C_αβ = A_α·Cθ·A_βᵀ + δ_αβ·s²·R·V[x_α]·Rᵀ (+ the off-diagonal s²·R·V_αβ·Rᵀ of a (3N, 3N)
            cov), with Cθ the fit's covariance over (ω, t, s) and A_α = ∂y_α/∂(ω, t, s) =
            [−s·[R·x_α]×, I, R·x_α] for the left perturbation R ← exp([ω]×)R (docs/geodesy.md).
        """
        return _transformed_with_covariance(self, points, cov, apriori, full)

    def to_dict(self) -> dict:
        """Plain-Python dictionary (JSON-ready) of the estimate and its statistics; the same keys
        for every fit (``rotation_axis`` is None without a fixed axis)."""
        keys = ("R", "t", "s", "cost", "dof", "noise_level", "covariance", "covariance_apriori",
                "std_errors", "p_value", "iterations", "converged", "message", "method", "n_points",
                "fix_scale", "warnings", "reevaluations", "parameters")
        d = {k: _jsonable(getattr(self, k)) for k in keys}
        d["warnings"] = list(self.warnings)
        d["parameter_names"] = list(self.parameter_names)
        # always present (a stable schema): null unless R turns about a fixed axis
        d["rotation_axis"] = None if self.rotation_axis is None else self.rotation_axis.tolist()
        return d

    def __repr__(self):
        # s, t and the angle read back as the same float64 (ppb, mas, mm at 6e6 m); see transform
        from .transform import _angle_unit, _fmt_angle, _fmt_scale, _fmt_vector, rotation_angle

        angle = rotation_angle(self.R)
        unit, size = _angle_unit(angle)
        return (
            f"SimilarityFit(method={self.method!r}, s={_fmt_scale(self.s)}, "
            f"t={_fmt_vector(self.t)}, angle={_fmt_angle(angle, size)} {unit}, "
            f"cost={self.cost:.6g}, dof={self.dof}, converged={self.converged}, "
            f"message={self.message!r})"
        )


# The fields a result made from the core reads from it on first use. The dataclass's default for
# gradient (None) would otherwise stand as a class attribute in front of __getattr__; __init__
# keeps its default.
_CORE_FIELDS = ("R", "t", "s", "cost", "iterations", "dof", "n_points", "covariance", "covariance_apriori",
                "gradient")
del SimilarityFit.gradient
_new = object.__new__
_set = object.__setattr__


def _skew_rows(v):
    """[v_α]× for each row of v (N, 3): (N, 3, 3)."""
    out = np.zeros(v.shape[:1] + (3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return out


def _transformed_with_covariance(fit, points, cov, apriori, full):
    """SimilarityFit.apply_with_covariance (see there)."""
    if not isinstance(apriori, (bool, np.bool_)) or not isinstance(full, (bool, np.bool_)):
        raise ValueError(f"apriori and full must be True or False, got {apriori!r}, {full!r}")
    x = as_points(points, "points", 1)
    n = x.shape[0]
    C = np.asarray(fit.covariance_apriori if apriori else fit.covariance, dtype=float)
    if not np.all(np.isfinite(C)):
        raise ValueError(f"the fit's covariance is not finite ({fit.message}): the estimate's uncertainty "
                         "cannot be propagated")
    R, s = fit.R, fit.s
    Rx = x @ R.T
    # A_α = ∂(s·R·x_α + t)/∂(ω, t, s) under R <- exp([ω]×)R: δy = s·[δω]×·R·x = −s·[R·x]×·δω
    A = np.zeros((n, 3, 7))
    A[:, :, 0:3] = -s * _skew_rows(Rx)
    A[:, :, 3:6] = np.eye(3)
    A[:, :, 6] = Rx
    A = A[:, :, : C.shape[0]]
    y = s * Rx + fit.t
    sR = s * R
    # None (or its classified value): exact points, no covariance of their own
    V = classify(cov, "cov", n, check=True) if is_given(cov) else None
    if V is not None and V.is_dense:
        left = np.matmul(sR, V.array.reshape(n, 3, 3 * n)).reshape(3 * n, 3 * n)  # (I⊗sR)·V
        own = np.matmul(left.reshape(3 * n, n, 3), sR.T).reshape(3 * n, 3 * n)  # ·(I⊗sR)ᵀ
    elif V is not None:
        own = sR @ np.broadcast_to(V.array, (n, 3, 3)) @ sR.T
    else:
        own = np.zeros((n, 3, 3))
    if full:
        Af = A.reshape(3 * n, -1)
        out = Af @ C @ Af.T
        if own.ndim == 2:
            out += own
        else:
            idx = np.arange(n)
            out.reshape(n, 3, n, 3)[idx, :, idx, :] += own
    else:
        out = A @ C @ np.swapaxes(A, 1, 2)
        if own.ndim == 2:
            idx = np.arange(n)
            out += own.reshape(n, 3, n, 3)[idx, :, idx, :]
        else:
            out += own
    out = 0.5 * (out + np.swapaxes(out, -1, -2))
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(out))):
        raise ValueError("points: the transformed points or their covariances are beyond float64's range")
    return read_only(y), read_only(out)


@dataclass(frozen=True, eq=False)
class RotationFit(_FitStatistics):
    """The estimate of dst ≈ R·src (rotation only) and its uncertainty.

    covariance / covariance_apriori are 3×3 over ω (radians), a left perturbation of R;
    dof = 3N - 3; the other fields are as in :class:`SimilarityFit`.
    """

    R: np.ndarray
    cost: float
    dof: int
    covariance: np.ndarray
    covariance_apriori: np.ndarray
    iterations: int
    converged: bool
    message: str
    solver: str
    n_points: int
    warnings: tuple = ()

    def __post_init__(self):
        for name in ("R", "covariance", "covariance_apriori"):
            object.__setattr__(self, name, read_only(getattr(self, name)))

    @property
    def axis_angle(self):
        return Similarity(self.R, np.zeros(3)).axis_angle

    def to_dict(self) -> dict:
        keys = ("R", "cost", "dof", "noise_level", "covariance", "covariance_apriori", "std_errors",
                "p_value", "iterations", "converged", "message", "solver", "n_points", "warnings")
        return {k: _jsonable(getattr(self, k)) for k in keys}

    def __repr__(self):
        # the dataclass's would print every array; the angle as in SimilarityFit's
        from .transform import _angle_unit, _fmt_angle, rotation_angle

        angle = rotation_angle(self.R)
        unit, size = _angle_unit(angle)
        return (
            f"RotationFit(solver={self.solver!r}, angle={_fmt_angle(angle, size)} {unit}, "
            f"cost={self.cost:.6g}, dof={self.dof}, converged={self.converged}, "
            f"message={self.message!r})"
        )
