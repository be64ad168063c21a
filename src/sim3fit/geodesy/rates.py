"""The 14-parameter (time-dependent) Helmert transformation, and its maximum-likelihood estimate
from the positions and velocities of two solutions with their full covariances.

The model is PROJ's (``+proj=helmert`` with rates; docs/geodesy.md): each of the seven
parameters P of sim3fit.geodesy.helmert moves linearly in time,

    P(t) = P + Ṗ·(t − t₀),      X_B(t) = T(t) + (1 + D(t))·M(r(t))·X_A(t),

t and t₀ decimal years (sim3fit.geodesy.epochs), M the matrix of the convention and mode
(small-angle by default, PROJ's). For a solution's stations, positions X and velocities V at t₀,
its time derivative at t₀ maps the velocities:

    V_B = Ṫ + Ḋ·M·X_A + (1 + D)·Ṁ·X_A + (1 + D)·M·V_A,      Ṁ = Σ_k ∂M/∂r_k · ṙ_k.

Estimation. Both solutions are moved to t₀ with their velocities (StationStates.at), so that
a = (X_A, V_A) and b = (X_B, V_B) have covariances C_A and C_B (6N, 6N). The model maps a to b
linearly for fixed parameters q, b = f(q; a) = G(q)·a + h(q), so eliminating A's true states
leaves, as eq. (9) of the paper does for one epoch,

    J(q) = ½ eᵀ Σ⁻¹ e,    e = b − f(q; a),    Σ(q) = C_B + G(q) C_A G(q)ᵀ,

minimised by Gauss–Newton with the exact gradient (the term of Σ's dependence on q included, as
erratum 1 of the paper adds it to (20)): ∂J/∂q_k = −yᵀA_k − (∂G/∂q_kᵀ y)ᵀ C_A (Gᵀ y), y = Σ⁻¹e,
A = ∂f/∂q, and the curvature AᵀΣ⁻¹A, whose inverse is the covariance of q. The derivatives A and
∂G/∂q are taken by complex steps of f and G (exact to rounding: both are analytic in q).

Units: q in SI inside (m, rad, 1 and per year); the user sees PROJ's (m, arc-seconds, ppm and
per year) and standard errors in mm, mas, ppb and per year.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
from scipy import optimize, stats

from .._arrays import read_only
from .._validate import _as_float_array, check_max_iter
from .enu import ecef_to_geodetic, enu_rotation
from .epochs import StationStates, decimal_year
from .helmert import (ARCSEC, HELMERT_ERROR_UNITS, HELMERT_NAMES, HELMERT_UNITS, HelmertParameters,
                      _check_convention, _check_exact, _shortest)

__all__ = ["HelmertRates", "HelmertRatesEstimate", "fit_helmert_rates", "RATE_NAMES", "HELMERT14_NAMES",
           "HELMERT14_UNITS", "HELMERT14_ERROR_UNITS", "PARAMETER_SETS"]

#: The rates, as PROJ names them (``+dx`` … ``+ds``), in the order of HELMERT_NAMES.
RATE_NAMES = ("dx", "dy", "dz", "drx", "dry", "drz", "ds")
#: Order of the 14 parameters everywhere (values, covariances, JSON).
HELMERT14_NAMES = HELMERT_NAMES + RATE_NAMES
HELMERT14_UNITS = HELMERT_UNITS + tuple(f"{u}/yr" for u in HELMERT_UNITS)
HELMERT14_ERROR_UNITS = HELMERT_ERROR_UNITS + tuple(f"{u}/yr" for u in HELMERT_ERROR_UNITS)
#: The named subsets of ``parameters=`` (each parameter with its rate).
PARAMETER_SETS = {
    "similarity": HELMERT14_NAMES,
    "rigid": tuple(n for n in HELMERT14_NAMES if n not in ("s", "ds")),
    "translation": ("tx", "ty", "tz", "dx", "dy", "dz"),
}

# SI value = user value × factor (m, arc-second → rad, ppm → 1; the same per year)
_TO_SI = np.array([1.0, 1.0, 1.0, ARCSEC, ARCSEC, ARCSEC, 1e-6] * 2)
# standard error units: mm, mas, ppb = 1000 × the parameter's unit
_ERROR_FACTOR = 1e3
_COMPLEX_STEP = 1e-30


def _axis_rotation(axis, angle):
    """The active rotation by `angle` about coordinate axis 0, 1, 2 (complex angles allowed)."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros((3, 3), dtype=np.result_type(angle, float))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[axis, axis] = 1.0
    R[i, i] = R[j, j] = c
    R[i, j], R[j, i] = -s, s
    return R


_GENERATORS = np.array([[[0, 0, 0], [0, 0, -1], [0, 1, 0]],
                        [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
                        [[0, -1, 0], [1, 0, 0], [0, 0, 0]]], dtype=float)  # [e_k]×


def _matrix_and_derivatives(r, convention, exact):
    """M(r) of sim3fit.geodesy.helmert and ∂M/∂r_k (3, 3, 3), for complex r too."""
    if exact:
        Rs = [_axis_rotation(k, r[k]) for k in range(3)]
        M = Rs[0] @ Rs[1] @ Rs[2]
        # ∂/∂r_k of Rx·Ry·Rz puts [e_k]× right after R_k (R_k = exp(r_k [e_k]×))
        dM = np.stack([Rs[0] @ _GENERATORS[0] @ Rs[1] @ Rs[2],
                       Rs[0] @ Rs[1] @ _GENERATORS[1] @ Rs[2],
                       Rs[0] @ Rs[1] @ Rs[2] @ _GENERATORS[2]])
    else:
        M = np.eye(3) + np.tensordot(r, _GENERATORS, axes=1)
        dM = _GENERATORS.astype(np.result_type(r, float))
    if convention == "coordinate_frame":  # the transpose, in both modes
        return M.T, dM.transpose(0, 2, 1)
    return M, dM


def _blocks(q, convention, exact):
    """The per-station 3×3 blocks of G(q) = [[Gpp, 0], [Gvp, Gvv]] and h(q) = (T, Ṫ): b = G·a + h."""
    M, dM = _matrix_and_derivatives(q[3:6], convention, exact)
    Mdot = np.tensordot(q[10:13], dM, axes=1)
    alpha = 1.0 + q[6]
    return alpha * M, q[13] * M + alpha * Mdot, alpha * M, q[0:3], q[7:10]


def _model(q, X, V, convention, exact):
    """f(q; a): (X_B, V_B) (N, 3) each, of A's states at t₀."""
    Gpp, Gvp, Gvv, T, Tdot = _blocks(q, convention, exact)
    return X @ Gpp.T + T, X @ Gvp.T + V @ Gvv.T + Tdot


def _G6(blocks):
    """The 6×6 map of one station's (position, velocity), the same for every station."""
    Gpp, Gvp, Gvv = blocks[:3]
    G = np.zeros((6, 6), dtype=np.result_type(Gpp, Gvp, Gvv))
    G[:3, :3], G[3:, :3], G[3:, 3:] = Gpp, Gvp, Gvv
    return G


class _StationCovariance:
    """A (6N, 6N) covariance in station-major order (x, y, z, vx, vy, vz of each station in turn):
    dense, or per station (N, 6, 6) when the stations are uncorrelated — every operation of the
    fit in O(N) then."""

    def __init__(self, matrix=None, blocks=None):
        self.matrix, self.blocks = matrix, blocks
        self.n = blocks.shape[0] if blocks is not None else matrix.shape[0] // 6

    @classmethod
    def of(cls, states):
        if states.covariance.ndim == 3:
            return cls(blocks=states.covariance)
        perm = _station_major(len(states))
        return cls(matrix=states.covariance[np.ix_(perm, perm)])

    def matvec(self, v):
        """C·v for v (N, 6)."""
        if self.blocks is not None:
            return np.einsum("nij,nj->ni", self.blocks, v)
        return (self.matrix @ v.reshape(-1)).reshape(self.n, 6)

    def plus_mapped(self, other, G):
        """self + (I⊗G)·other·(I⊗G)ᵀ."""
        if self.blocks is not None and other.blocks is not None:
            S = self.blocks + np.einsum("ij,njk,lk->nil", G, other.blocks, G)
            return _StationCovariance(blocks=0.5 * (S + S.transpose(0, 2, 1)))
        A, B = self.dense(), other.dense().reshape(self.n, 6, self.n, 6)
        GB = np.einsum("ij,ajbk->aibk", G, B)  # (I⊗G)·B, then ·(I⊗G)ᵀ: two O(N²) passes
        S = A + np.einsum("aibk,lk->aibl", GB, G).reshape(6 * self.n, 6 * self.n)
        return _StationCovariance(matrix=0.5 * (S + S.T))

    def dense(self):
        if self.matrix is not None:
            return self.matrix
        M = np.zeros((6 * self.n, 6 * self.n))
        for i in range(self.n):
            M[6 * i:6 * i + 6, 6 * i:6 * i + 6] = self.blocks[i]
        return M

    def block(self, i):
        """The 6×6 covariance of station i."""
        if self.blocks is not None:
            return self.blocks[i]
        return self.matrix[6 * i:6 * i + 6, 6 * i:6 * i + 6]

    def factor(self, ids=None):
        """Its Cholesky factor: (solve, whiten) — C⁻¹·v for v (N, 6), and L⁻¹·M for M (N, 6, k).
        ValueError naming the first station (of ``ids``) where it is not positive definite."""
        def singular(i):
            name = ids[i] if ids is not None else str(i)
            return ValueError(f"the combined covariance of station {name} (both solutions' covariances, moved to "
                              "t_epoch) is singular: its positions or velocities have zero (or no) variance in both "
                              "solutions; give them their variances, or leave the station out")

        if self.blocks is not None:
            try:
                L = np.linalg.cholesky(self.blocks)
            except np.linalg.LinAlgError:
                bad = next(i for i in range(self.n) if not np.all(np.linalg.eigvalsh(self.blocks[i]) > 0))
                raise singular(bad) from None

            def solve(v):
                z = np.linalg.solve(L, v[..., None])
                return np.linalg.solve(L.transpose(0, 2, 1), z)[..., 0]

            return solve, lambda M: np.linalg.solve(L, M)
        c, info = sla.lapack.dpotrf(self.matrix, lower=1, clean=0)
        if info != 0:
            raise singular(max(int(info) - 1, 0) // 6)
        f = (c, True)
        n = self.n

        def solve_dense(v):
            return sla.cho_solve(f, v.reshape(-1), check_finite=False).reshape(n, 6)

        def whiten_dense(M):
            k = M.shape[-1]
            return sla.solve_triangular(f[0], M.reshape(6 * n, k), lower=True, check_finite=False).reshape(n, 6, k)

        return solve_dense, whiten_dense


def _station_major(n):
    """The permutation from positions-then-velocities to station-major order."""
    i = np.arange(n)[:, None]
    return np.concatenate([3 * i + np.arange(3), 3 * n + 3 * i + np.arange(3)], axis=1).reshape(-1)


class _Problem:
    """J, its exact gradient and the Gauss–Newton curvature over the free parameters; vectors are
    (N, 6) station-major inside."""

    def __init__(self, a: StationStates, b: StationStates, free, convention, exact):
        self.X, self.V = a.positions, a.velocities
        self.b = np.concatenate([b.positions, b.velocities], axis=1)  # (N, 6)
        self.CA, self.CB = _StationCovariance.of(a), _StationCovariance.of(b)
        self.free = np.asarray(free)
        self.convention, self.exact = convention, exact
        self.ids = a.ids

    def residual(self, q):
        XB, VB = _model(q, self.X, self.V, self.convention, self.exact)
        return self.b - np.concatenate([XB, VB], axis=1)

    def sigma(self, q):
        G = _G6(_blocks(q, self.convention, self.exact))
        return self.CB.plus_mapped(self.CA, G), G

    def cost(self, q):
        S, _ = self.sigma(q)
        e = self.residual(q)
        solve, _ = S.factor(self.ids)
        return 0.5 * float(np.sum(e * solve(e)))

    def evaluate(self, q):
        """(J, gradient, curvature, A (N, 6, k), e (N, 6), Σ) at q, over the free parameters."""
        S, G = self.sigma(q)
        solve, whiten = S.factor(self.ids)
        e = self.residual(q)
        y = solve(e)
        n_free = self.free.size
        A = np.empty(e.shape + (n_free,))
        u = self.CA.matvec(y @ G)  # C_A·Gᵀy
        extra = np.empty(n_free)
        for j, k in enumerate(self.free):
            qc = q.astype(complex)
            qc[k] += 1j * _COMPLEX_STEP
            XB, VB = _model(qc, self.X, self.V, self.convention, self.exact)
            A[:, :, j] = np.concatenate([XB, VB], axis=1).imag / _COMPLEX_STEP
            dG = _G6(_blocks(qc, self.convention, self.exact)).imag / _COMPLEX_STEP
            extra[j] = float(np.sum((y @ dG) * u))  # (∂Gᵀy)ᵀ C_A (Gᵀy)
        gradient = -np.einsum("nck,nc->k", A, y) - extra
        W = whiten(A).reshape(-1, n_free)
        return 0.5 * float(np.sum(e * y)), gradient, W.T @ W, A, e, S


def _free_parameters(parameters):
    if isinstance(parameters, str):
        if parameters not in PARAMETER_SETS:
            raise ValueError(f"parameters must be one of {sorted(PARAMETER_SETS)} or a sequence of names from "
                             f"{HELMERT14_NAMES}, got {parameters!r}")
        names = PARAMETER_SETS[parameters]
    else:
        names = tuple(parameters)
        unknown = [n for n in names if n not in HELMERT14_NAMES]
        if unknown or not names or len(set(names)) != len(names):
            raise ValueError(f"parameters must be one of {sorted(PARAMETER_SETS)} or distinct names from "
                             f"{HELMERT14_NAMES}, got {parameters!r}")
    return np.array(sorted(HELMERT14_NAMES.index(n) for n in names))


@dataclass(frozen=True, eq=False)
class HelmertRates:
    """Fourteen Helmert parameters: the seven of :class:`~sim3fit.geodesy.helmert.HelmertParameters`
    at ``t_epoch`` and their rates, as PROJ reads them (``+proj=helmert`` with ``+dx`` … ``+ds``
    and ``+t_epoch``).

    Attributes
    ----------
    values : (14,) tx, ty, tz [m], rx, ry, rz [arc-seconds], s [ppm], then the rates dx, dy, dz
        [m/yr], drx, dry, drz [arc-seconds/yr], ds [ppm/yr] (HELMERT14_NAMES), read-only.
    t_epoch : the reference epoch t₀ [decimal year].
    convention, exact : as for HelmertParameters.
    """

    values: np.ndarray
    t_epoch: float
    convention: str
    exact: bool = False

    def __post_init__(self):
        v = _as_float_array(self.values, "values")
        if v.shape != (14,) or not np.all(np.isfinite(v)):
            raise ValueError(f"values must be 14 finite numbers ({', '.join(HELMERT14_NAMES)}), got shape {v.shape}")
        object.__setattr__(self, "values", read_only(v))
        object.__setattr__(self, "t_epoch", decimal_year(self.t_epoch))
        object.__setattr__(self, "convention", _check_convention(self.convention))
        object.__setattr__(self, "exact", _check_exact(self.exact))

    def __getattr__(self, name):
        if name in HELMERT14_NAMES:
            return float(self.values[HELMERT14_NAMES.index(name)])
        raise AttributeError(name)

    @classmethod
    def from_proj(cls, text) -> "HelmertRates":
        """The 14 parameters of a PROJ string ``+proj=helmert … [+dx= … +ds=] +t_epoch= …`` (the
        form PROJ's ITRF init files write; rates and t_epoch default to 0, as in PROJ). Inverted
        steps (``+inv``) are refused: the inverse of a time-dependent Helmert is not one."""
        from .helmert import _HELMERT_KEYS, _HELMERT_NUMERIC, _HELMERT_RATES, _REFUSED, _flag, _float, \
            _given_convention, _step_dict, _tokens

        if not isinstance(text, str):
            raise ValueError(f"text must be a str, got {type(text).__name__}")
        pairs = list(_tokens(text))
        projs = [v for k, v in pairs if k == "proj"]
        if projs != ["helmert"] or any(k == "step" for k, _ in pairs):
            raise ValueError(f"text must be one +proj=helmert step (with rates and t_epoch), got {text!r}")
        d = _step_dict(pairs, _HELMERT_KEYS, "helmert", _REFUSED)
        if "inv" in d and _flag("inv", d["inv"], "helmert"):
            raise ValueError("helmert: +inv of a time-dependent Helmert is not a Helmert with rates; give the "
                             "forward string")
        exact = _flag("exact", d["exact"], "helmert") if "exact" in d else False
        values = [_float(k, d[k], "helmert") if k in d else 0.0 for k in (*_HELMERT_NUMERIC, *_HELMERT_RATES)]
        convention = _given_convention(d, "helmert")
        if convention is None:
            if any(values[k] != 0.0 for k in (3, 4, 5, 10, 11, 12)):
                raise ValueError("helmert: convention= is missing; PROJ requires +convention=position_vector or "
                                 "+convention=coordinate_frame when there are rotations (PROJ#1096)")
            convention = "position_vector"  # irrelevant without rotations
        t_epoch = _float("t_epoch", d["t_epoch"], "helmert") if "t_epoch" in d else 0.0
        return cls(values, t_epoch, convention, exact)

    def at(self, epoch) -> HelmertParameters:
        """The seven parameters at ``epoch`` (decimal year or datetime): P + Ṗ·(t − t₀)."""
        dt = decimal_year(epoch) - self.t_epoch
        p = self.values[:7] + self.values[7:] * dt
        return HelmertParameters(*p, self.convention, self.exact)

    def apply(self, points, epochs) -> np.ndarray:
        """X_B of points (N, 3) [m] at their epochs ((N,) or one decimal year): each with the
        parameters at its epoch, as PROJ's time-dependent helmert applies them."""
        p = _as_float_array(points, "points").reshape(-1, 3)
        t = np.broadcast_to(np.asarray([decimal_year(e) for e in np.atleast_1d(epochs)]), (p.shape[0],))
        out = np.empty_like(p)
        for k in range(p.shape[0]):
            out[k] = self.at(t[k]).apply(p[k])
        return out

    def to_proj(self) -> str:
        """``+proj=helmert +x= … +s= +dx= … +ds= +t_epoch= +convention=… [+exact]`` with the
        digits that read back as the same float64."""
        keys = ("x", "y", "z", "rx", "ry", "rz", "s") + RATE_NAMES
        text = "+proj=helmert " + " ".join(f"+{k}={_shortest(v)}" for k, v in zip(keys, self.values))
        return text + f" +t_epoch={_shortest(self.t_epoch)} +convention={self.convention}" + \
            (" +exact" if self.exact else "")

    def to_dict(self) -> dict:
        """JSON-ready: the 14 values by name, t_epoch, units, convention, exact and the PROJ string."""
        d = {n: float(v) for n, v in zip(HELMERT14_NAMES, self.values)}
        d.update(t_epoch=self.t_epoch, units=dict(zip(HELMERT14_NAMES, HELMERT14_UNITS)),
                 convention=self.convention, exact=self.exact, proj=self.to_proj())
        return d


@dataclass(frozen=True, eq=False)
class HelmertRatesEstimate:
    """The ML estimate of :func:`fit_helmert_rates`.

    Attributes
    ----------
    parameters : HelmertRates (parameters left out of the fit are 0).
    estimated : the names of the estimated parameters (HELMERT14_NAMES order).
    covariance : (14, 14) [HELMERT14_UNITS²], the inverse curvature of J — the solutions'
        covariances taken as absolute; rows and columns of fixed parameters are 0.
    cost : J at the estimate; 2J is χ² with ``dof`` degrees of freedom when the covariances are
        right.
    dof : 6N − (the number of estimated parameters).
    residuals : sim3fit.geodesy.rates.RatesResiduals: per station, in east/north/up.
    iterations, converged, message : how the fit ended.
    ids : the stations.
    """

    parameters: HelmertRates
    estimated: tuple
    covariance: np.ndarray
    cost: float
    dof: int
    residuals: "RatesResiduals"
    iterations: int
    converged: bool
    message: str
    ids: tuple

    def __post_init__(self):
        object.__setattr__(self, "covariance", read_only(np.array(self.covariance, dtype=float)))

    @property
    def std_errors(self) -> np.ndarray:
        """(14,) standard errors in mm, mas, ppb and per year (HELMERT14_ERROR_UNITS)."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None)) * _ERROR_FACTOR

    @property
    def correlation(self) -> np.ndarray:
        """(14, 14) correlations (0 for fixed parameters)."""
        sd = np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))
        with np.errstate(divide="ignore", invalid="ignore"):
            c = np.where(np.outer(sd, sd) > 0, self.covariance / np.outer(sd, sd), 0.0)
        return c

    @property
    def variance_factor(self) -> float:
        """2J/dof: 1 in expectation when the covariances are right (NaN-free: 0 dof gives inf)."""
        return 2.0 * self.cost / self.dof if self.dof > 0 else math.inf

    def to_dict(self) -> dict:
        """JSON-ready: the parameters (values, t_epoch, PROJ string), their standard errors by name
        (``sigma_tx`` … in mm, mas, ppb and per year), the correlation matrix, χ² and dof,
        convergence and the residuals."""
        d = {"helmert": self.parameters.to_dict()}
        d["helmert"].update({f"sigma_{n}": float(v) for n, v in zip(HELMERT14_NAMES, self.std_errors)})
        d["helmert"]["sigma_units"] = dict(zip(HELMERT14_NAMES, HELMERT14_ERROR_UNITS))
        d.update(estimated=list(self.estimated), proj=self.parameters.to_proj(),
                 correlation=self.correlation.tolist(), chi2=2.0 * self.cost, dof=self.dof,
                 variance_factor=self.variance_factor, iterations=self.iterations, converged=self.converged,
                 message=self.message, residuals=self.residuals.to_dict())
        return d


@dataclass(frozen=True, eq=False)
class RatesResiduals:
    """Residuals b − f(q̂; a) of the fit at t₀, per station, in the station's east/north/up.

    Attributes
    ----------
    ids : the stations.
    position_enu : (N, 3) [m]; velocity_enu : (N, 3) [m/yr].
    position_tau, velocity_tau : (N, 3) Pope's τ of each component: the residual over its
        standard deviation, the variance factor estimated from the fit (σ̂² = 2J/dof);
        τ² / dof follows Beta(1/2, (dof − 1)/2) when the model and covariances hold.
    tau_critical : the two-sided critical |τ| at ``alpha`` shared out over all 6N components
        (Bonferroni), dof degrees of freedom.
    position_p, velocity_p : (N,) p-values of each station's position and velocity (the 3-D
        form of the test: eᵀQ⁻¹e / 2J follows Beta(3/2, (dof − 3)/2)).
    alpha : the family-wise significance level.
    """

    ids: tuple
    position_enu: np.ndarray
    velocity_enu: np.ndarray
    position_tau: np.ndarray
    velocity_tau: np.ndarray
    tau_critical: float
    position_p: np.ndarray
    velocity_p: np.ndarray
    alpha: float

    def __post_init__(self):
        for name in ("position_enu", "velocity_enu", "position_tau", "velocity_tau", "position_p", "velocity_p"):
            object.__setattr__(self, name, read_only(np.array(getattr(self, name), dtype=float)))

    @property
    def flagged(self) -> tuple:
        """(id, component) of every component whose |τ| exceeds tau_critical, e.g. ('ABCD A',
        'position up'), and ('ABCD A', 'position') / ('…', 'velocity') for stations whose 3-D
        p-value is below alpha shared over the 2N station tests."""
        out = []
        names = ("east", "north", "up")
        n = len(self.ids)
        for i, sid in enumerate(self.ids):
            for kind, tau, p in (("position", self.position_tau, self.position_p),
                                 ("velocity", self.velocity_tau, self.velocity_p)):
                out += [(sid, f"{kind} {names[c]}") for c in range(3) if abs(tau[i, c]) > self.tau_critical]
                if p[i] < self.alpha / (2 * n):
                    out.append((sid, kind))
        return tuple(out)

    def to_dict(self) -> dict:
        return {"ids": list(self.ids), "position_enu_m": self.position_enu.tolist(),
                "velocity_enu_m_per_yr": self.velocity_enu.tolist(), "position_tau": self.position_tau.tolist(),
                "velocity_tau": self.velocity_tau.tolist(),
                "tau_critical": self.tau_critical if math.isfinite(self.tau_critical) else None,
                "position_p": self.position_p.tolist(), "velocity_p": self.velocity_p.tolist(),
                "alpha": self.alpha, "flagged": [list(f) for f in self.flagged]}


def _tau_critical(alpha, dof):
    """|τ| exceeded with probability alpha when τ²/dof ~ Beta(1/2, (dof − 1)/2) (Pope 1976)."""
    if dof < 2:
        return math.inf
    return math.sqrt(dof * stats.beta.isf(alpha, 0.5, (dof - 1) / 2.0))


def _residuals(positions, ids, e, S, A, Hinv, cost, dof, alpha):
    """RatesResiduals of the residuals e (N, 6), Σ (_StationCovariance), A (N, 6, k) and the
    parameters' H⁻¹, in the east/north/up of each station (positions (N, 3) [m])."""
    n = len(ids)
    lat, lon, _ = ecef_to_geodetic(positions)
    R = enu_rotation(lat, lon)  # (N, 3, 3), rows east, north, up
    s2 = 2.0 * cost / dof if dof > 0 else math.nan
    omega = 2.0 * cost
    out = {}
    for kind, part in (("position", slice(0, 3)), ("velocity", slice(3, 6))):
        # the residual's covariance Σ − A H⁻¹ Aᵀ, each station's 3×3 block
        Ak = A[:, part, :]
        Q = np.stack([S.block(i)[part, part] for i in range(n)]) - np.einsum("nik,kl,njl->nij", Ak, Hinv, Ak)
        ei = e[:, part]
        enu = np.einsum("nij,nj->ni", R, ei)
        Qenu = np.einsum("nij,njk,nlk->nil", R, Q, R)
        sd = np.sqrt(np.clip(np.einsum("nii->ni", Qenu), 0.0, None))
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = np.where(sd > 0, enu / (sd * math.sqrt(s2)), 0.0) if s2 > 0 else np.zeros_like(enu)
        quad = np.array([float(ei[i] @ np.linalg.lstsq(Q[i], ei[i], rcond=1e-12)[0]) for i in range(n)])
        if dof > 3 and omega > 0:
            p = stats.beta.sf(np.clip(quad / omega, 0.0, 1.0), 1.5, (dof - 3) / 2.0)
        else:
            p = np.ones(n)
        out[kind] = (enu, tau, p)
    return RatesResiduals(ids, out["position"][0], out["velocity"][0], out["position"][1], out["velocity"][1],
                          _tau_critical(alpha / (6 * n), dof), out["position"][2], out["velocity"][2], alpha)


def _solve(problem, q0, max_iter):
    """Gauss–Newton with the exact gradient and step halving: (q, evaluation, iterations, converged).

    Converged when a step is below 1e-8 of the parameters' standard errors, or when J no longer
    decreases at a step below 1e-4 of them: the estimate is then at the rounding of the data
    (ECEF coordinates of 6e6 m hold 1e-9 m, ≈ 1e-6 of a millimetre standard error)."""
    q = q0.copy()
    free = problem.free
    ev = problem.evaluate(q)
    for it in range(1, max_iter + 1):
        J, g, H, *_ = ev
        d = np.sqrt(np.diag(H))
        d[d == 0] = 1.0
        try:
            step = -sla.solve((H / d[:, None]) / d[None, :], g / d, assume_a="pos") / d
        except np.linalg.LinAlgError:
            raise _undetermined() from None
        size = float(np.max(np.abs(step) * d))  # in standard errors
        scale = 1.0
        while True:
            trial = q.copy()
            trial[free] += scale * step
            if problem.cost(trial) <= J * (1 + 1e-14):
                break
            if scale * size <= 1e-4:
                return q, ev, it, True
            scale *= 0.5
        q = trial
        ev = problem.evaluate(q)
        if scale * size <= 1e-8:
            return q, ev, it, True
    return q, ev, max_iter, False


def _undetermined():
    from .._validate import GeometryError

    return GeometryError("the stations do not determine the parameters (the curvature of the fit is singular): too "
                         "few stations, or all at one place or on a line; fit fewer parameters")


def _decorrelating_epoch(C, free, t0, lo, hi):
    """The epoch at which the estimated parameters are least correlated with their rates: the
    minimum over t of Σ_k corr(P_k(t), Ṗ_k)², P_k(t) = P_k + Ṗ_k·(t − t₀)."""
    pairs = [(k, k + 7) for k in range(7) if k in free and k + 7 in free]
    if not pairs:
        return t0

    def total(t):
        dt = t - t0
        s = 0.0
        for k, kr in pairs:
            cov = C[k, kr] + dt * C[kr, kr]
            var = C[k, k] + 2 * dt * C[k, kr] + dt * dt * C[kr, kr]
            s += cov * cov / (var * C[kr, kr])
        return s

    return float(optimize.minimize_scalar(total, bounds=(lo, hi), method="bounded",
                                          options={"xatol": 1e-6}).x)


def fit_helmert_rates(a: StationStates, b: StationStates, *, convention, t_epoch=None, parameters="similarity",
                      exact=False, alpha=0.05, max_iter=20) -> HelmertRatesEstimate:
    """The maximum-likelihood 14-parameter Helmert transformation from solution ``a`` to ``b``.

    ``a`` and ``b``: StationStates of the same stations in the same order (pair_stations gives
    them from two SINEX files), positions and velocities at their own epochs with full (6N, 6N)
    covariances, taken as absolute. ``convention``: ``"position_vector"`` or
    ``"coordinate_frame"``; ``exact``: PROJ's ``+exact`` (default: its small-angle form).
    ``t_epoch``: the reference epoch t₀ of the parameters (decimal year or datetime); None takes
    the epoch at which the estimated parameters are least correlated with their rates.
    ``parameters``: "similarity" (all 14), "rigid" (no scale nor its rate: 12), "translation"
    (T and Ṫ: 6) or a sequence of names from HELMERT14_NAMES; the others are held at 0.
    ``alpha``: the family-wise level of the residuals' τ-tests.

    Returns a :class:`HelmertRatesEstimate`; its ``parameters.to_proj()`` is the PROJ string
    (with rates and ``+t_epoch``) that applies it. The model, the cost and the units are in the
    module's docstring and docs/geodesy.md.
    """
    if not isinstance(a, StationStates) or not isinstance(b, StationStates):
        raise ValueError("a and b must be StationStates (sim3fit.geodesy.epochs; pair_stations gives them from two "
                         f"solutions), got {type(a).__name__} and {type(b).__name__}")
    if len(a) != len(b):
        raise ValueError(f"a and b must have the same stations, got {len(a)} and {len(b)}")
    if a.ids != b.ids:
        k = next(i for i, (x, y) in enumerate(zip(a.ids, b.ids)) if x != y)
        raise ValueError(f"a and b must list the same stations in the same order (pair_stations gives them so); "
                         f"station {k} is {a.ids[k]!r} in a and {b.ids[k]!r} in b")
    convention = _check_convention(convention)
    exact = _check_exact(exact)
    free = _free_parameters(parameters)
    n = len(a)
    dof = 6 * n - free.size
    if dof < 1:
        raise ValueError(f"{n} station(s) give {6 * n} equations for {free.size} parameters: at least "
                         f"{free.size // 6 + 1} stations are needed")
    if isinstance(alpha, bool) or not (isinstance(alpha, numbers.Real) and 0.0 < alpha < 1.0):
        raise ValueError(f"alpha must be in (0, 1), got {alpha!r}")
    max_iter = check_max_iter(max_iter)
    epochs = np.concatenate([a.epochs, b.epochs])
    decorrelate = t_epoch is None
    t0 = float(np.mean(epochs)) if decorrelate else decimal_year(t_epoch)
    for attempt in range(2 if decorrelate else 1):
        problem = _Problem(a.at(t0), b.at(t0), free, convention, exact)
        q, ev, iterations, converged = _solve(problem, np.zeros(14), max_iter)
        J, g, H, A, e, S = ev
        try:
            Hinv_free = np.linalg.inv(H)
        except np.linalg.LinAlgError:
            raise _undetermined() from None
        C = np.zeros((14, 14))
        C[np.ix_(free, free)] = Hinv_free
        if attempt == 0 and decorrelate:
            span = float(epochs.max() - epochs.min())
            t0 = _decorrelating_epoch(C, set(free.tolist()), t0, float(epochs.min()) - 10 - span,
                                      float(epochs.max()) + 10 + span)
    to_user = 1.0 / _TO_SI
    values = q * to_user
    cov = C * np.outer(to_user, to_user)
    d = np.sqrt(np.diag(H))
    cond = np.linalg.cond(H / np.outer(d, d))  # of the correlations: units do not count
    message = "converged" if converged else f"not converged in {max_iter} iterations"
    if cond > 1e12:
        message += (f"; the parameters are nearly undetermined (condition {cond:.2g} of their correlation "
                    "matrix): fit fewer")
    residuals = _residuals(problem.X, a.ids, e, S, A, Hinv_free, J, dof, alpha)
    return HelmertRatesEstimate(HelmertRates(values, t0, convention, exact), tuple(HELMERT14_NAMES[k] for k in free),
                                cov, J, dof, residuals, iterations, converged, message, a.ids)

