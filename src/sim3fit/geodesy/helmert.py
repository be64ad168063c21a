"""Seven-parameter Helmert transformations in PROJ's conventions, and their uncertainties.

A Helmert transformation maps ECEF coordinates X_A (metres) to X_B by

    X_B = T + (1 + s·10⁻⁶) · M · X_A

with T = (tx, ty, tz) in metres, s in ppm and the 3×3 matrix M built from rx, ry, rz
(arc-seconds) in one of two conventions and one of two modes, exactly as PROJ's
``src/transformations/helmert.cpp`` builds it (not as PROJ's documentation writes it, PROJ#4178).
With Rx, Ry, Rz the active rotations about the axes and r = (rx, ry, rz) in radians:

* ``position_vector``, exact:        M = Rx(rx)·Ry(ry)·Rz(rz)
* ``coordinate_frame``, exact:       M = Rz(−rz)·Ry(−ry)·Rx(−rx)  (the transpose of the above)
* ``position_vector``, small-angle:  M = I + [r]×  (PROJ's default, not a rotation)
* ``coordinate_frame``, small-angle: M = I − [r]×

Everything here (formulas, the choice made for small-angle sets, units of the uncertainties,
the PROJ-string grammar) is written down once in docs/helmert.md; the docstrings refer to it.

For a :class:`~sim3fit.Similarity` dst ≈ s·R·src + t, A is src and B is dst: T = t,
1 + s_ppm·10⁻⁶ = s and M = R (exact mode).
"""

from __future__ import annotations

import difflib
import math
import re
from dataclasses import dataclass

import numpy as np

from .._arrays import read_only
from .._numbers import parse_number
from .._provided import provide
from .._validate import RANGE_MAX, OptionError, _as_float_array, deprecated, range_message
from ..results import SimilarityFit
from ..transform import Similarity

__all__ = ["HelmertParameters", "HelmertEstimate", "parse_proj_helmert", "helmert_from_similarity",
           "similarity_from_helmert", "helmert_jacobian", "helmert_estimate", "CONVENTIONS",
           "HELMERT_NAMES", "HELMERT_UNITS", "HELMERT_ERROR_UNITS", "ARCSEC"]

#: The two rotation conventions, as PROJ spells them (``+convention=...``).
CONVENTIONS = ("position_vector", "coordinate_frame")
#: Order of the Helmert parameters everywhere (values, Jacobian rows, covariances).
HELMERT_NAMES = ("tx", "ty", "tz", "rx", "ry", "rz", "s")
#: Units of the parameters, and of their standard errors and covariances.
HELMERT_UNITS = ("m", "m", "m", "arcsec", "arcsec", "arcsec", "ppm")
HELMERT_ERROR_UNITS = ("mm", "mm", "mm", "mas", "mas", "mas", "ppb")

#: Radians per arc-second, as PROJ computes it (DEG_TO_RAD / 3600).
ARCSEC = math.radians(1.0) / 3600.0
_PPM = 1e-6
# m -> mm, arcsec -> mas, ppm -> ppb: every error unit is 1000 of the parameter's unit.
_ERROR_FACTOR = 1e3

_HELP = "see docs/helmert.md"


# --- the matrices ---------------------------------------------------------------------------

def _skew(v) -> np.ndarray:
    """[v]×, the matrix of v × (·)."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _xyz_rotation(a, b, c) -> np.ndarray:
    """Rx(a)·Ry(b)·Rz(c), active rotations, angles in radians (scipy: from_euler('XYZ'))."""
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    return np.array([
        [cb * cc, -cb * sc, sb],
        [ca * sc + sa * sb * cc, ca * cc - sa * sb * sc, -sa * cb],
        [sa * sc - ca * sb * cc, sa * cc + ca * sb * sc, ca * cb],
    ])


def helmert_matrix(r_rad, convention, exact) -> np.ndarray:
    """M of docs/helmert.md for rotations r (radians): the matrix PROJ applies."""
    M = _xyz_rotation(*r_rad) if exact else np.eye(3) + _skew(r_rad)
    # coordinate_frame is the transpose of position_vector in both modes (helmert.cpp transposes)
    return M if convention == "position_vector" else M.T


def _xyz_angles(R) -> np.ndarray:
    """(a, b, c) with R = Rx(a)·Ry(b)·Rz(c), b in [−π/2, π/2]; each from atan2, accurate to
    rounding at every size (R[0, 2] = sin b, R[1, 2] = −sin a cos b, R[0, 1] = −cos b sin c)."""
    a = math.atan2(-R[1, 2], R[2, 2])
    c = math.atan2(-R[0, 1], R[0, 0])
    b = math.atan2(R[0, 2], math.hypot(R[0, 0], R[0, 1]))
    return np.array([a, b, c])


def _xyz_angles_jacobian(angles) -> np.ndarray:
    """∂(a, b, c)/∂ω for the left perturbation R <- exp([ω]×)R of R = Rx(a)Ry(b)Rz(c).

    dR·Rᵀ = [ex·da + Rx(a)ey·db + Rx(a)Ry(b)ez·dc]×, so ω = A·d(a, b, c) with these columns;
    det A = cos b (gimbal lock at b = ±90°)."""
    a, b, _ = angles
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    if abs(cb) < 1e-12:
        raise ValueError("the rotation has ry = ±90° (gimbal lock of the exact angles): their "
                         "derivatives, and so their covariance, are undefined")
    A = np.array([[1.0, 0.0, sb], [0.0, ca, -sa * cb], [0.0, sa, ca * cb]])
    return np.linalg.inv(A)


# Small-angle sets and rotations are paired by the polar factor (docs/helmert.md, "Small-angle
# sets"): the nearest rotation to I + [r]× is the rotation by atan|r| about r, and a rotation
# of angle θ about n is the nearest rotation to I + [tan θ · n]×.

def _tan_factor(theta):
    """k(θ) = tan θ / θ and q(θ) = k'(θ)/θ, by their series where the ratios lose digits."""
    if theta < 1e-4:
        t2 = theta * theta
        return 1.0 + t2 / 3.0 + 2.0 * t2 * t2 / 15.0, 2.0 / 3.0 + 8.0 * t2 / 15.0
    k = math.tan(theta) / theta
    return k, (theta / math.cos(theta) ** 2 - math.tan(theta)) / theta ** 3


def _left_jacobian(v) -> np.ndarray:
    """J_l(v) of SO(3): exp([v + J_l⁻¹δ]×) = exp([δ]×)·exp([v]×) to first order in δ."""
    theta = float(np.linalg.norm(v))
    K = _skew(v)
    if theta < 1e-4:
        t2 = theta * theta
        a, b = 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
    else:
        a, b = (1.0 - math.cos(theta)) / theta ** 2, (theta - math.sin(theta)) / theta ** 3
    return np.eye(3) + a * K + b * (K @ K)


def _rotvec(R) -> np.ndarray:
    return Similarity(R, np.zeros(3)).rotvec


def _position_vector_angles(R, exact) -> np.ndarray:
    """Position-vector rotations (radians) of a rotation R in either mode."""
    if exact:
        return _xyz_angles(R)
    v = _rotvec(R)
    theta = float(np.linalg.norm(v))
    if theta >= 0.5 * math.pi * (1.0 - 1e-12):
        raise ValueError(f"the rotation angle is {math.degrees(theta):.6g}° >= 90°: no small-angle "
                         "(exact=False) Helmert has it as its nearest rotation; use exact=True")
    return _tan_factor(theta)[0] * v


def _position_vector_jacobian(R, exact) -> np.ndarray:
    """∂r/∂ω (radians per radian) of _position_vector_angles under R <- exp([ω]×)R."""
    if exact:
        return _xyz_angles_jacobian(_xyz_angles(R))
    v = _rotvec(R)
    k, q = _tan_factor(float(np.linalg.norm(v)))
    # r = k(θ)·v: ∂r/∂v = k·I + q·v·vᵀ, and ∂v/∂ω = J_l(v)⁻¹
    return (k * np.eye(3) + q * np.outer(v, v)) @ np.linalg.inv(_left_jacobian(v))


def _angles(R, convention, exact) -> np.ndarray:
    # M_cf(r) = M_pv(r)ᵀ in both modes: the coordinate-frame angles of R are the
    # position-vector angles of Rᵀ
    return _position_vector_angles(R if convention == "position_vector" else R.T, exact)


def _angles_jacobian(R, convention, exact) -> np.ndarray:
    if convention == "position_vector":
        return _position_vector_jacobian(R, exact)
    # R <- exp([ω]×)R moves Rᵀ to exp([−Rᵀω]×)Rᵀ: a left perturbation −Rᵀω of Rᵀ
    return _position_vector_jacobian(R.T, exact) @ (-R.T)


# --- the parameters -------------------------------------------------------------------------

def _check_convention(convention, name="convention"):
    if convention is None:
        raise ValueError(f"{name} must be given: 'position_vector' or 'coordinate_frame' (PROJ "
                         f"requires it as soon as there is a rotation; {_HELP})")
    if not isinstance(convention, str) or convention not in CONVENTIONS:
        raise ValueError(f"{name} must be 'position_vector' or 'coordinate_frame', got {convention!r}")
    return convention


def _check_exact(exact, name="exact"):
    if exact is None:
        raise ValueError(f"{name} must be given: True (PROJ's +exact: M a rotation) or False (PROJ's "
                         f"default small-angle form M = I ± [r]×, not a rotation; {_HELP})")
    if not isinstance(exact, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {exact!r}")
    return bool(exact)


def _number(value, name) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a real number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v!r}")
    return v


def _reference_point(p):
    """None, or the point P as a tuple of 3 finite floats [m]."""
    if p is None:
        return None
    what = "reference_point must be None or 3 finite numbers (px, py, pz) [m]"
    if isinstance(p, (str, bytes)):
        raise ValueError(f"{what}, got {p!r}")
    try:
        a = np.asarray(p, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{what}, got {p!r}") from None
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what}, got {p!r}")
    return tuple(float(v) for v in a)


def _shortest(x: float) -> str:
    """x in the fewest digits that read back as the same float64 (Python's repr), '.0' dropped."""
    text = repr(float(x))
    return text[:-2] if text.endswith(".0") else text


@dataclass(frozen=True)
class HelmertParameters:
    """Seven Helmert parameters as PROJ reads them (docs/helmert.md).

    X_B = T + (1 + s·10⁻⁶)·M·X_A, M from (rx, ry, rz) in ``convention`` and mode (``exact``).

    Attributes
    ----------
    tx, ty, tz : translation T [m].
    rx, ry, rz : rotations [arc-seconds], in ``convention``.
    s : scale difference [ppm]; the scale factor is 1 + s·10⁻⁶ (> 0: s > −10⁶).
    convention : ``"position_vector"`` or ``"coordinate_frame"`` (``+convention=``).
    exact : True for PROJ's ``+exact`` (M a rotation), False for its default small-angle form
        M = I ± [r]× (not a rotation).
    reference_point : None (the rotation and scale are about the geocentre: PROJ's
        ``+proj=helmert``) or (px, py, pz) [m], the point P of the Molodensky–Badekas form
        X_B = T + P + (1 + s·10⁻⁶)·M·(X_A − P) (PROJ's ``+proj=molobadekas``; docs/geodesy.md).
    """

    tx: float
    ty: float
    tz: float
    rx: float
    ry: float
    rz: float
    s: float
    convention: str
    exact: bool
    reference_point: tuple | None = None

    def __post_init__(self):
        for name in HELMERT_NAMES:
            object.__setattr__(self, name, _number(getattr(self, name), name))
        object.__setattr__(self, "convention", _check_convention(self.convention))
        object.__setattr__(self, "exact", _check_exact(self.exact))
        object.__setattr__(self, "reference_point", _reference_point(self.reference_point))
        if not self.s > -1e6:
            raise ValueError(f"s must be > -1e6 ppm (the scale factor 1 + s·1e-6 must be positive), "
                             f"got {self.s!r}")

    # --- views -------------------------------------------------------------------------------
    @property
    def values(self) -> tuple:
        """(tx, ty, tz, rx, ry, rz, s) in m, arc-seconds, ppm."""
        return tuple(getattr(self, name) for name in HELMERT_NAMES)

    @property
    def translation(self) -> np.ndarray:
        """T = (tx, ty, tz) [m]."""
        return np.array([self.tx, self.ty, self.tz])

    @property
    def rotation_arcsec(self) -> np.ndarray:
        """(rx, ry, rz) [arc-seconds]."""
        return np.array([self.rx, self.ry, self.rz])

    @property
    def scale(self) -> float:
        """The scale factor 1 + s·10⁻⁶."""
        return 1.0 + self.s * _PPM

    @property
    def origin(self) -> np.ndarray:
        """The point the rotation and scale are about [m]: the reference point P of a
        Molodensky–Badekas set, the geocentre (0, 0, 0) otherwise."""
        return np.zeros(3) if self.reference_point is None else np.array(self.reference_point)

    def matrix(self) -> np.ndarray:
        """M, the 3×3 matrix PROJ applies (a rotation when ``exact``; I ± [r]× otherwise; the
        table of docs/helmert.md)."""
        return helmert_matrix(self.rotation_arcsec * ARCSEC, self.convention, self.exact)

    # --- operations --------------------------------------------------------------------------
    def apply(self, points) -> np.ndarray:
        """X_B = T + (1 + s·10⁻⁶)·M·X_A for points (..., 3) in metres, as PROJ's helmert step
        computes it (forward direction; docs/helmert.md, "The transformation"); with a
        reference point P, X_B = T + P + (1 + s·10⁻⁶)·M·(X_A − P) as PROJ's molobadekas step.
        Points with NaN or Inf (the index counts points in row-major order) or coordinates beyond
        1e150 m are refused with a ValueError, not mapped to NaN."""
        p = _as_float_array(points, "points")
        if p.ndim == 0 or p.shape[-1] != 3 or np.ndim(points) == 0:
            raise ValueError(f"points must have a last dimension of 3, got shape {np.shape(points)}")
        flat = p.reshape(-1, 3)
        bad = ~np.isfinite(flat).all(axis=1)
        if bad.any():
            raise ValueError(f"points contains NaN or Inf (first at point {int(np.argmax(bad))})")
        big = float(np.abs(flat).max()) if flat.size else 0.0
        if big > RANGE_MAX:
            raise ValueError(range_message("points", big))
        if self.reference_point is None:
            return self.scale * (p @ self.matrix().T) + self.translation
        P = self.origin
        return self.scale * ((p - P) @ self.matrix().T) + (self.translation + P)

    def inverse(self) -> "HelmertParameters":
        """The forward-equivalent of PROJ's ``+inv`` of this step, in the same convention and mode.

        PROJ inverts by X_A = Mᵀ·(X_B − T)/(1 + s·10⁻⁶) in both modes. In small-angle mode Mᵀ is
        the small-angle matrix of −r, so the result is exact: (−r, −Mᵀ·T/scale, 1/scale). In
        exact mode it is the Helmert of the inverse similarity (angles decomposed again);
        docs/helmert.md, "PROJ strings". A Molodensky–Badekas set inverts about the same point:
        X_A = P + Mᵀ·(X_B − P − T)/scale is the same form with these (T, M, scale)."""
        M = self.matrix()
        with np.errstate(all="ignore"):
            T = -(M.T @ self.translation) / self.scale
        if not np.all(np.isfinite(T)):
            raise ValueError("the inverse of this Helmert transformation has a translation beyond "
                             "float64's range")
        s = -self.s / self.scale  # (1/scale − 1)·1e6 without cancellation
        if self.exact:
            r = _angles(M.T, self.convention, True) / ARCSEC
        else:
            r = -self.rotation_arcsec
        return HelmertParameters(*T, *r, s, self.convention, self.exact, self.reference_point)

    def to_similarity(self, *, orthonormalize=False) -> Similarity:
        """The :class:`~sim3fit.Similarity` x -> s·R·x + t of these parameters.

        Exact sets give R = M, t = T, s = 1 + s_ppm·10⁻⁶. A small-angle set with a rotation has a
        matrix M = I ± [r]× that is not a rotation: it is refused unless ``orthonormalize=True``,
        which takes R = the nearest rotation to M (its polar factor: the rotation by atan|r|
        about ±r) and keeps T and the scale; the result then differs from PROJ's small-angle
        transformation by ≈ |r|²·|X|/2 (docs/helmert.md, "Small-angle sets")."""
        return _similarity_from_helmert(self, orthonormalize=orthonormalize)

    def to_proj(self, *, ellps=None) -> str:
        """The PROJ string of these parameters (docs/helmert.md, "PROJ strings").

        ``+proj=helmert +x= +y= +z= +rx= +ry= +rz= +s= +convention=... [+exact]``, every number
        with the digits that read back as the same float64; with a reference point
        ``+proj=molobadekas ... +px= +py= +pz= ...``. ``ellps="GRS80"`` (or another PROJ
        ellipsoid name) wraps it in ``+proj=pipeline +step +proj=cart +ellps=.. +step ...
        +step +inv +proj=cart +ellps=..``: geographic (longitude, latitude, height) in and out."""
        keys = ("x", "y", "z", "rx", "ry", "rz", "s")
        pairs = list(zip(keys, self.values))
        if self.reference_point is not None:
            pairs += list(zip(("px", "py", "pz"), self.reference_point))
        name = "helmert" if self.reference_point is None else "molobadekas"
        text = f"+proj={name} " + " ".join(f"+{k}={_shortest(v)}" for k, v in pairs)
        text += f" +convention={self.convention}" + (" +exact" if self.exact else "")
        if ellps is None:
            return text
        if not isinstance(ellps, str) or not re.fullmatch(r"[A-Za-z0-9_.\-]+", ellps):
            raise ValueError(f"ellps must be a PROJ ellipsoid name such as 'GRS80' or 'WGS84', got {ellps!r}")
        return (f"+proj=pipeline +step +proj=cart +ellps={ellps} +step {text} "
                f"+step +inv +proj=cart +ellps={ellps}")

    def to_dict(self) -> dict:
        """Plain-Python dictionary (JSON-ready): the seven values, their units, convention, exact
        and the PROJ string."""
        d = dict(zip(HELMERT_NAMES, self.values))
        d.update(units=dict(zip(HELMERT_NAMES, HELMERT_UNITS)), convention=self.convention,
                 exact=self.exact, proj=self.to_proj(),
                 reference_point=None if self.reference_point is None else list(self.reference_point))
        return d


def _translation_about(transform, P):
    """T_P = t + s·R·P − P: the translation of x -> s·R·x + t written as s·R·(x − P) + P + T_P."""
    return transform.t if P is None else transform.t + (transform.s * (transform.R @ P) - P)


def helmert_from_similarity(transform, convention=None, exact=None, reference_point=None) -> HelmertParameters:
    """Deprecated: ``transform.to_helmert(convention=, exact=, reference_point=)``."""
    deprecated("sim3fit.helmert.helmert_from_similarity(T, ...)", "T.to_helmert(convention=, exact=)")
    return _helmert_from_similarity(transform, convention, exact, reference_point)


def _helmert_from_similarity(transform, convention=None, exact=None, reference_point=None) -> HelmertParameters:
    """Similarity.to_helmert: the Helmert parameters (m, arc-seconds, ppm) of a similarity x -> s·R·x + t.

    ``exact=True``: the exact angles, M = R (docs/helmert.md). ``exact=False``: the small-angle
    set whose nearest rotation is R, r = tan θ · n for R the rotation by θ about n (|r| ≈ θ to
    θ³/3); PROJ's small-angle transformation then differs from the similarity by ≈ θ²·|X − P|/2.
    ``reference_point`` P [m]: the Molodensky–Badekas set about P, with the same rotation and
    scale and T = t + s·R·P − P (docs/geodesy.md)."""
    if not isinstance(transform, Similarity):
        raise ValueError(f"transform must be a sim3fit.Similarity, got {type(transform).__name__}")
    convention, exact = _check_convention(convention), _check_exact(exact)
    P = _reference_point(reference_point)
    r = _angles(transform.R, convention, exact) / ARCSEC
    T = _translation_about(transform, None if P is None else np.array(P))
    return HelmertParameters(*T, *r, (transform.s - 1.0) / _PPM, convention, exact, P)


def similarity_from_helmert(params, *, orthonormalize=False) -> Similarity:
    """Deprecated: ``params.to_similarity(orthonormalize=)``."""
    deprecated("sim3fit.helmert.similarity_from_helmert(p)", "p.to_similarity() (HelmertParameters.to_similarity; "
               "a PROJ string: parse_proj_helmert(text).to_similarity())")
    return _similarity_from_helmert(params, orthonormalize=orthonormalize)


def _similarity_from_helmert(params, *, orthonormalize=False) -> Similarity:
    """HelmertParameters.to_similarity (and the deprecated Similarity.from_helmert): the Similarity
    of Helmert parameters (a :class:`HelmertParameters` or a PROJ string);
    see :meth:`HelmertParameters.to_similarity` for small-angle sets."""
    if isinstance(params, str):
        params = parse_proj_helmert(params)
    if not isinstance(params, HelmertParameters):
        raise ValueError("helmert must be a HelmertParameters or a PROJ string, got "
                         f"{type(params).__name__}")
    r = params.rotation_arcsec * ARCSEC
    if params.exact or not r.any():
        R = params.matrix()
    elif orthonormalize:
        norm = float(np.linalg.norm(r))
        sign = 1.0 if params.convention == "position_vector" else -1.0  # M_cf = I + [−r]×
        R = Similarity.from_rotvec(sign * math.atan(norm) / norm * r, np.zeros(3)).R
    else:
        err = float(np.abs(params.matrix().T @ params.matrix() - np.eye(3)).max())
        raise OptionError(
            f"these are small-angle (exact=False) Helmert parameters: their matrix I ± [r]× is not a "
            f"rotation (max |MᵀM − I| = {err:.2e}); {{how}} for the nearest "
            f"rotation (it differs from PROJ's small-angle transformation by ≈ |r|²·|X|/2 = "
            f"{0.5 * float(r @ r) * 6.371e6:.2g} m at the Earth's surface), or apply them as PROJ "
            f"does with HelmertParameters.apply ({_HELP})", "orthonormalize")
    P = params.origin
    # x -> scale·R·(x − P) + P + T = scale·R·x + (T + P − scale·R·P)
    t = params.translation if params.reference_point is None else params.translation + (P - params.scale * (R @ P))
    return Similarity(R, t, params.scale)


# --- uncertainties ---------------------------------------------------------------------------

def helmert_jacobian(transform, convention=None, exact=None, reference_point=None) -> np.ndarray:
    """(7, 7) ∂(tx, ty, tz [m], rx, ry, rz [arcsec], s [ppm]) / ∂(ω [rad], t [m], s [1]).

    Columns in sim3fit's tangent order (ω, t, s), ω the left perturbation R <- exp([ω]×)R
    (docs/conventions.md); rows in :data:`HELMERT_NAMES` order, for the parameterisation of
    :meth:`Similarity.to_helmert` (docs/helmert.md, "Uncertainties"); with a reference point
    P, T = t + s·R·P − P has ∂T/∂ω = −s·[R·P]×, ∂T/∂t = I, ∂T/∂s = R·P (docs/geodesy.md)."""
    if not isinstance(transform, Similarity):
        raise ValueError(f"transform must be a sim3fit.Similarity, got {type(transform).__name__}")
    convention, exact = _check_convention(convention), _check_exact(exact)
    P = _reference_point(reference_point)
    J = np.zeros((7, 7))
    J[0:3, 3:6] = np.eye(3)                                             # T = t (+ s·R·P − P)
    if P is not None:
        RP = transform.R @ np.array(P)
        J[0:3, 0:3] = -transform.s * _skew(RP)                          # δ(s·R·P) = −s·[R·P]×·δω
        J[0:3, 6] = RP
    J[3:6, 0:3] = _angles_jacobian(transform.R, convention, exact) / ARCSEC
    J[6, 6] = 1.0 / _PPM                                                # s_ppm = (s − 1)·1e6
    return J


@dataclass(frozen=True, eq=False)
class HelmertEstimate:
    """Estimated Helmert parameters and their uncertainty in geodesists' units
    (docs/helmert.md, "Uncertainties").

    Attributes
    ----------
    parameters : the :class:`HelmertParameters` (m, arc-seconds, ppm).
    covariance : (7, 7) over (tx, ty, tz, rx, ry, rz, s) in mm², mas², ppb² and their products:
        J·C·Jᵀ with C the fit's covariance over (ω, t, s) and J :func:`helmert_jacobian`
        (scaled to mm, mas, ppb).
    std_errors : (7,) sqrt(diag(covariance)) [mm, mas, ppb].
    correlation : (7, 7) correlation matrix (1 on the diagonal; a parameter with zero variance,
        such as s of a rigid fit, has correlation 0 with the others).
    apriori : True if computed from the fit's ``covariance_apriori`` (H⁻¹), False from its
        a-posteriori ``covariance`` (ε̂²·H⁻¹, the default).
    fixed_scale : True for a rigid or translation-only fit (s = 0 ppm exactly, zero variance).
    fixed_rotation : True for a translation-only fit (rx = ry = rz = 0 exactly, zero variance).
    """

    parameters: HelmertParameters
    covariance: np.ndarray
    apriori: bool = False
    fixed_scale: bool = False
    fixed_rotation: bool = False

    def __post_init__(self):
        object.__setattr__(self, "covariance", read_only(self.covariance))

    @property
    def std_errors(self) -> np.ndarray:
        return read_only(np.sqrt(np.clip(np.diag(self.covariance), 0.0, None)))

    @property
    def correlation(self) -> np.ndarray:
        sd = self.std_errors
        inv = np.divide(1.0, sd, out=np.zeros_like(sd), where=sd > 0)
        corr = self.covariance * np.outer(inv, inv)
        np.fill_diagonal(corr, 1.0)
        return read_only(np.clip(corr, -1.0, 1.0))

    def to_dict(self) -> dict:
        """JSON-ready: the parameters (as :meth:`HelmertParameters.to_dict`), ``std_errors`` by
        name, their ``error_units``, ``correlation`` and ``covariance`` as lists."""
        d = self.parameters.to_dict()
        d.update(std_errors=dict(zip(HELMERT_NAMES, self.std_errors.tolist())),
                 error_units=dict(zip(HELMERT_NAMES, HELMERT_ERROR_UNITS)),
                 correlation=self.correlation.tolist(), covariance=self.covariance.tolist(),
                 apriori=self.apriori, fixed_scale=self.fixed_scale, fixed_rotation=self.fixed_rotation)
        return d

    def __str__(self):
        p = self.parameters
        kind = "a-priori" if self.apriori else "a-posteriori"
        mode = f"({p.convention}, {'exact' if p.exact else 'small-angle'})"
        if p.reference_point is None:
            lines = [f"Helmert parameters {mode}, {kind} standard errors:"]
        else:
            point = ", ".join(f"{v:.4f}" for v in p.reference_point)
            lines = [f"Molodensky–Badekas parameters {mode} about P = ({point}) m, {kind} standard errors:"]
        fit_kind = "translation-only fit" if self.fixed_rotation else "rigid fit"
        # values to 0.1 mm, 1 µas and 1e-6 ppm; errors to 1 µm, 1 µas, 1e-3 ppb
        for name, value, unit, se, eunit in zip(HELMERT_NAMES, p.values, HELMERT_UNITS,
                                                self.std_errors, HELMERT_ERROR_UNITS):
            fixed = ((name == "s" and self.fixed_scale) or (name in ("rx", "ry", "rz") and self.fixed_rotation))
            fixed = f"  (fixed: {fit_kind})" if fixed else ""
            digits = 4 if unit == "m" else 6
            lines.append(f"  {name:<2} = {value:>+16.{digits}f} {unit:<6} ± {se:12.3f} {eunit}{fixed}")
        lines.append("correlations:")
        lines.append("      " + "".join(f"{n:>7}" for n in HELMERT_NAMES))
        for name, row in zip(HELMERT_NAMES, self.correlation):
            lines.append(f"  {name:<4}" + "".join(f"{c:7.3f}" for c in row))
        lines.append(p.to_proj())
        return "\n".join(lines)


def helmert_estimate(fit, convention=None, exact=None, *, apriori=False, reference_point=None) -> HelmertEstimate:
    """The Helmert parameters of a :class:`~sim3fit.SimilarityFit` with standard errors and
    correlations in mm, mas, ppb (docs/helmert.md, "Uncertainties").

    The fit's (7, 7) covariance over (ω, t, s) (6×6 for a rigid fit, whose s is then fixed at
    0 ppm; a translation-only fit has zero variance in ω as well) is propagated through the exact
    Jacobian :func:`helmert_jacobian`; ``apriori=True`` uses ``covariance_apriori`` (H⁻¹, for
    absolute covariances) instead of the a-posteriori ``covariance`` (ε̂²·H⁻¹).
    ``reference_point`` P [m]: the Molodensky–Badekas parameters about P (docs/geodesy.md)."""
    if not isinstance(fit, SimilarityFit):
        raise ValueError(f"fit must be a sim3fit.SimilarityFit, got {type(fit).__name__}")
    if not isinstance(apriori, (bool, np.bool_)):
        raise ValueError(f"apriori must be True or False, got {apriori!r}")
    transform = fit.transform
    params = _helmert_from_similarity(transform, convention, exact, reference_point)
    C = np.asarray(fit.covariance_apriori if apriori else fit.covariance, dtype=float)
    if not np.all(np.isfinite(C)):
        raise ValueError(f"the fit's covariance is not finite ({fit.message}): the parameters are "
                         "not determined well enough to propagate their uncertainty")
    n = C.shape[0]
    J = _ERROR_FACTOR * helmert_jacobian(transform, params.convention, params.exact, params.reference_point)[:, :n]
    return HelmertEstimate(params, J @ C @ J.T, apriori=bool(apriori), fixed_scale=n == 6,
                           fixed_rotation=fit.parameters == "translation")


# --- PROJ strings ----------------------------------------------------------------------------

_HELMERT_NUMERIC = ("x", "y", "z", "rx", "ry", "rz", "s")
_HELMERT_RATES = ("dx", "dy", "dz", "drx", "dry", "drz", "ds")
_HELMERT_KEYS = ("proj", *_HELMERT_NUMERIC, *_HELMERT_RATES, "t_epoch", "convention", "exact", "inv")
_FLAGS = ("exact", "inv")
# PROJ's ellipsoid parameters, allowed (and not used) in the cart steps and the pipeline's globals
_ELLIPSOID_KEYS = ("ellps", "a", "b", "rf", "f", "R")
_CART_KEYS = ("proj", "inv", *_ELLIPSOID_KEYS)
_REFUSED = {
    "theta": "theta is the rotation of PROJ's 2-D (4-parameter) Helmert on projected coordinates; "
             "only the 3-D 7-parameter form is supported",
    "dtheta": "dtheta is the rate of PROJ's 2-D (4-parameter) Helmert; only the 3-D 7-parameter form "
              "is supported",
    "towgs84": "towgs84 is not supported in a helmert step: give x=, y=, z=, rx=, ry=, rz=, s= and "
               "convention=position_vector instead",
    "transpose": "transpose was removed in PROJ 5.2 (PROJ#1096): use convention=position_vector or "
                 "convention=coordinate_frame",
    **{k: f"{k} is a coordinate of the reference point of proj=molobadekas; proj=helmert has none (PROJ "
          "ignores it there): for the Molodensky–Badekas form use +proj=molobadekas" for k in ("px", "py", "pz")},
}
_MOLOBADEKAS_KEYS = ("proj", *_HELMERT_NUMERIC, "px", "py", "pz", "convention", "exact", "inv")
# PROJ's molobadekas reads no rates (it has no time-dependent form) and would silently ignore them
_MOLOBADEKAS_REFUSED = {
    **{k: f"{k} is a rate of the time-dependent helmert; PROJ's molobadekas has no time-dependent form (it "
          "reads no rates and would ignore this one)" for k in _HELMERT_RATES},
    "t_epoch": "t_epoch is the reference epoch of the time-dependent helmert; PROJ's molobadekas has no "
               "time-dependent form (it reads no rates and would ignore it)",
    "towgs84": "towgs84 is not read by PROJ's molobadekas: give x=, y=, z=, rx=, ry=, rz=, s=, px=, py=, pz=",
}


def _tokens(text):
    """PROJ's tokens: whitespace (or ';') separated, an optional leading '+', whitespace around
    '=' allowed (as PROJ's pj_shrink). Yields (key, value or None)."""
    text = re.sub(r"[ \t\r\n\f\v]*=[ \t\r\n\f\v]*", "=", text)
    for token in re.split(r"[ \t\r\n\f\v;]+", text):
        if not token:
            continue
        if token.startswith("+"):
            token = token[1:]
        key, eq, value = token.partition("=")
        if not key:
            raise ValueError(f"{token!r} has no key before '='")
        yield key, (value if eq else None)


def _flag(key, value, where):
    if value is None:
        return True
    v = value.lower()
    if v in ("t", "true"):
        return True
    if v in ("f", "false"):
        return False
    raise ValueError(f"{where}: {key} is a flag (+{key}, or {key}=true/false), got {key}={value!r}")


def _given_convention(d, where):
    """A step's convention= (None when absent); a bare +convention, without a value, is refused
    rather than read as absent."""
    if "convention" in d and d["convention"] is None:
        raise ValueError(f"{where}: convention needs a value (+convention=position_vector or "
                         "+convention=coordinate_frame), got a bare +convention")
    return d.get("convention")


def _float(key, value, where):
    if value is None or value == "":
        raise ValueError(f"{where}: {key} needs a numeric value ({key}=...), got none")
    v = parse_number(value, nonfinite=False)  # the readers' grammar: strtod's decimal forms, ASCII
    if v is None:
        raise ValueError(f"{where}: {key}={value!r} is not a number")
    if not math.isfinite(v):
        raise ValueError(f"{where}: {key}={value} is beyond float64's range")
    return v


def _unknown(key, allowed, where, refused):
    if key in refused:
        return ValueError(f"{where}: {refused[key]}")
    close = difflib.get_close_matches(key.lower(), allowed, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ValueError(f"{where}: unknown key {key!r}{hint}; known keys: {', '.join(allowed)}")


def _step_dict(pairs, allowed, where, refused=None):
    out = {}
    for key, value in pairs:
        if key not in allowed:
            raise _unknown(key, allowed, where, refused or {})
        if key in out:
            raise ValueError(f"{where}: {key} is given twice (PROJ would silently use the first)")
        out[key] = value
    return out


def _helmert_step(pairs, where, epoch):
    d = _step_dict(pairs, _HELMERT_KEYS, where, _REFUSED)
    inverse = _flag("inv", d["inv"], where) if "inv" in d else False
    exact = _flag("exact", d["exact"], where) if "exact" in d else False
    values = {k: _float(k, d[k], where) if k in d else 0.0
              for k in (*_HELMERT_NUMERIC, *_HELMERT_RATES, "t_epoch")}
    rates = [k for k in _HELMERT_RATES if values[k] != 0.0]
    if rates:
        if epoch is None:
            raise ValueError(f"{where}: a time-dependent Helmert (rates {', '.join(rates)}): pass "
                             "epoch= (the coordinates' epoch, decimal year) to evaluate the "
                             "parameters P + Ṗ·(epoch − t_epoch) at it")
        dt = epoch - values["t_epoch"]  # t_epoch defaults to 0, as in PROJ
        for k, rate in zip(_HELMERT_NUMERIC, _HELMERT_RATES):
            values[k] += values[rate] * dt
    rotated = any(values[k] != 0.0 for k in ("rx", "ry", "rz", "drx", "dry", "drz"))
    convention = _given_convention(d, where)
    if convention is None:
        if rotated:
            raise ValueError(f"{where}: convention= is missing; PROJ requires +convention=position_vector "
                             "or +convention=coordinate_frame when there are rotations (PROJ#1096)")
        convention = "position_vector"  # irrelevant without rotations
    elif convention not in CONVENTIONS:
        raise ValueError(f"{where}: convention must be position_vector or coordinate_frame, got "
                         f"{convention!r}")
    if not values["s"] > -1e6:
        raise ValueError(f"{where}: s = {values['s']!r} ppm makes the scale factor 1 + s·1e-6 <= 0")
    params = HelmertParameters(*(values[k] for k in _HELMERT_NUMERIC), convention, exact)
    return params.inverse() if inverse else params


def _molobadekas_step(pairs, where):
    """PROJ's molobadekas (src/transformations/helmert.cpp): the helmert's x..s, exact and inv,
    and the reference point px, py, pz; convention= is required even without rotations (unlike
    helmert, molobadekas never marks itself rotation-free), and there are no rates."""
    d = _step_dict(pairs, _MOLOBADEKAS_KEYS, where, _MOLOBADEKAS_REFUSED)
    inverse = _flag("inv", d["inv"], where) if "inv" in d else False
    exact = _flag("exact", d["exact"], where) if "exact" in d else False
    values = {k: _float(k, d[k], where) if k in d else 0.0 for k in (*_HELMERT_NUMERIC, "px", "py", "pz")}
    convention = _given_convention(d, where)
    if convention is None:
        raise ValueError(f"{where}: convention= is missing; PROJ's molobadekas requires "
                         "+convention=position_vector or +convention=coordinate_frame, even without rotations")
    if convention not in CONVENTIONS:
        raise ValueError(f"{where}: convention must be position_vector or coordinate_frame, got {convention!r}")
    if not values["s"] > -1e6:
        raise ValueError(f"{where}: s = {values['s']!r} ppm makes the scale factor 1 + s·1e-6 <= 0 (PROJ's "
                         "molobadekas does not check it and collapses every point)")
    params = HelmertParameters(*(values[k] for k in _HELMERT_NUMERIC), convention, exact,
                               (values["px"], values["py"], values["pz"]))
    return params.inverse() if inverse else params


_TRANSFORMATION_STEPS = {"helmert": lambda step, where, epoch: _helmert_step(step, where, epoch),
                         "molobadekas": lambda step, where, epoch: _molobadekas_step(step, where)}


def _split_steps(pairs):
    steps, current = [], []
    for key, value in pairs:
        if key == "step":
            if value is not None:
                raise ValueError(f"step takes no value, got step={value!r}")
            steps.append(current)
            current = []
        else:
            current.append((key, value))
    steps.append(current)
    return steps[0], steps[1:]


def _pipeline(pairs, epoch):
    globals_, steps = _split_steps(pairs)
    for key, _ in globals_:
        if key in _HELMERT_KEYS and key not in ("proj", "inv"):
            raise ValueError(f"pipeline: {key} before the first +step (a global parameter) is not "
                             "supported; put it in the helmert step")
    g = _step_dict(globals_, ("proj", *_ELLIPSOID_KEYS, "inv"), "pipeline")
    if "inv" in g:
        raise ValueError("pipeline: an inverted pipeline (+inv before the first +step) is not "
                         "supported; invert the helmert step instead (+step +inv +proj=helmert ...)")
    if not steps:
        raise ValueError("pipeline: no +step")
    kinds = []
    for i, step in enumerate(steps, 1):
        names = [v for k, v in step if k == "proj"]
        if not names or names[0] is None:
            raise ValueError(f"pipeline step {i}: no proj=... (expected proj=cart or proj=helmert)")
        kinds.append(names[0])
    helmert_steps = [i for i, kind in enumerate(kinds) if kind in _TRANSFORMATION_STEPS]
    if len(helmert_steps) != 1:
        raise ValueError(f"pipeline: expected exactly one helmert (or molobadekas) step, found {len(helmert_steps)}")
    h = helmert_steps[0]
    params = None
    for i, (kind, step) in enumerate(zip(kinds, steps)):
        where = f"pipeline step {i + 1} (proj={kind})"
        if i == h:
            params = _TRANSFORMATION_STEPS[kind](step, where, epoch)
            continue
        if kind != "cart":
            raise ValueError(f"{where}: only cart steps may surround the helmert step "
                             "(+step +proj=cart ... +step +proj=helmert ... +step +inv +proj=cart ...)")
        d = _step_dict(step, _CART_KEYS, where)
        inverse = _flag("inv", d["inv"], where) if "inv" in d else False
        if i < h - 1 or i > h + 1:
            raise ValueError(f"{where}: at most one cart step before and one after the helmert step")
        if inverse != (i > h):
            raise ValueError(f"{where}: the cart step before the helmert step must be forward and the "
                             "one after it inverse (+step +inv +proj=cart)")
    return params


def parse_proj_helmert(text, *, epoch=None) -> HelmertParameters:
    """Read a PROJ Helmert string into :class:`HelmertParameters` (docs/helmert.md, "PROJ strings").

    Accepts ``+proj=helmert ...`` (keys x, y, z, rx, ry, rz, s, convention, exact, inv, and the
    rates dx, dy, dz, drx, dry, drz, ds with t_epoch), ``+proj=molobadekas ...`` (x, y, z, rx,
    ry, rz, s, px, py, pz, convention — required, as PROJ requires it there even without
    rotations —, exact, inv; no rates: a :class:`HelmertParameters` with ``reference_point``)
    and ``+proj=pipeline`` with exactly one helmert or molobadekas step, optionally between
    ``+step +proj=cart`` and ``+step +inv +proj=cart``
    (the cart steps convert geographic coordinates and do not change the parameters). '+' is
    optional and whitespace around '=' is allowed, as in PROJ. An inverted step (``+inv``) is
    returned as its forward-equivalent parameters (:meth:`HelmertParameters.inverse`).
    Time-dependent parameters are evaluated at ``epoch`` (decimal year): P + Ṗ·(epoch − t_epoch).

    Raises ValueError, naming the key and the problem, for: unknown or duplicated keys, a
    missing or invalid convention when there are rotations, a non-numeric or non-finite value,
    a flag with a value other than true/false, rates without ``epoch``, the 2-D Helmert
    (theta), towgs84, transpose, px/py/pz in a helmert step, rates in a molobadekas step, and
    pipelines of any other shape.
    """
    if not isinstance(text, str):
        raise ValueError(f"text must be a str, got {type(text).__name__}")
    if epoch is not None:
        epoch = _number(epoch, "epoch")
    pairs = list(_tokens(text))
    if not pairs:
        raise ValueError("text is empty: expected a PROJ string such as '+proj=helmert +x=... "
                         "+convention=position_vector'")
    projs = [v for k, v in pairs if k == "proj"]
    if not projs or projs[0] is None:
        raise ValueError("text has no proj=...: expected +proj=helmert, +proj=molobadekas or +proj=pipeline")
    if projs[0] == "pipeline":
        return _pipeline(pairs, epoch)
    if any(k == "step" for k, _ in pairs):
        raise ValueError("+step outside a pipeline: a pipeline starts with +proj=pipeline")
    if projs[0] == "molobadekas":
        return _molobadekas_step(pairs, "molobadekas")
    if projs[0] != "helmert":
        raise ValueError(f"proj={projs[0]} is not a Helmert transformation: expected +proj=helmert, "
                         "+proj=molobadekas or +proj=pipeline")
    return _helmert_step(pairs, "helmert", epoch)


# the methods Similarity.to_helmert / from_helmert and SimilarityFit.helmert (_provided.py)
provide("Similarity.to_helmert", _helmert_from_similarity)
provide("Similarity.from_helmert", _similarity_from_helmert)
provide("SimilarityFit.helmert", helmert_estimate)
