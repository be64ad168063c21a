"""The `Similarity` value type: x -> s·R·x + t.

Conventions (stated once here, used everywhere in sim3fit):

* A similarity maps *source* points to *destination* points, ``dst ≈ s·R·src + t``
  (the paper's eq. (2), r' = sRr + t).
* ``R`` is a proper rotation (det R = +1, never a reflection), ``s > 0``.
* Perturbations of R are on the left, ``R <- exp([ω]×) R`` (eq. (32)); ω is a rotation
  vector in radians, expressed in the destination frame.
* Tangent / covariance order is (ω, t, s): 3 + 3 + 1 = 7 (the paper's eq. (30)).
* Composition ``a @ b`` applies ``b`` first: ``(a @ b).apply(x) == a.apply(b.apply(x))``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ._provided import provided
from ._validate import OptionError, _as_float_array, deprecated

__all__ = ["Similarity", "rotation_from_rotvec", "rotation_angle"]

# A rotation matrix is accepted as is when RᵀR = I to 1e-9 (products of float64 rotations);
# orthonormalize=True projects matrices up to 1e-2 away (float32 data, digits rounded in a file):
# beyond that the matrix is not a rounded rotation but something else, and is refused.
_ORTHO_TOL = 1e-9
_PROJECT_TOL = 1e-2


def rotation_from_rotvec(omega) -> np.ndarray:
    """Rodrigues' formula, eq. (33): the rotation by angle ‖ω‖ about ω/‖ω‖."""
    return Rotation.from_rotvec(np.asarray(omega, dtype=float)).as_matrix()


def rotation_angle(R) -> float:
    """Rotation angle of a rotation matrix in radians, in [0, π], accurate near 0 and π.

    atan2(‖vee(R − Rᵀ)‖/2, (tr R − 1)/2): sin θ from the skew part and cos θ from the trace, each
    known to ~eps, so θ is known to ~eps everywhere (arccos of the trace alone loses half the
    digits near 0, arcsin of the skew part near π/2 and π)."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"R must be a 3x3 matrix, got shape {R.shape}")
    sin = 0.5 * float(np.sqrt((R[2, 1] - R[1, 2]) ** 2 + (R[0, 2] - R[2, 0]) ** 2 + (R[1, 0] - R[0, 1]) ** 2))
    cos = 0.5 * (float(R[0, 0] + R[1, 1] + R[2, 2]) - 1.0)
    return float(np.arctan2(sin, cos))


def _describe(x) -> str:
    """What x is, for an error message's "got ..."."""
    if isinstance(x, Rotation):
        return "a scipy Rotation"
    if isinstance(x, type):
        return f"the class {x.__name__} (an instance is needed)"
    return type(x).__name__


def _as_rotation(R, name="R", orthonormalize=False) -> np.ndarray:
    if isinstance(R, Rotation):
        if not R.single:
            shape = getattr(R, "shape", (len(R),))  # Rotation.shape is scipy >= 1.15
            raise ValueError(f"{name} must be a single rotation, got a stack of rotations of "
                             f"shape {shape}; pick one, e.g. {name}[0]")
        R = R.as_matrix()
    elif not isinstance(R, (np.ndarray, list, tuple)) and not hasattr(R, "__array__"):
        raise ValueError(f"{name} must be a 3x3 rotation matrix or a scipy Rotation, got {_describe(R)}")
    R = np.array(_as_float_array(R, name))  # a copy: the caller's array stays writable
    if R.shape != (3, 3):
        hint = "; for a 4x4 homogeneous matrix use Similarity.from_matrix(M)" if R.shape == (4, 4) else ""
        raise ValueError(f"{name} must be a 3x3 rotation matrix or a scipy Rotation, got shape "
                         f"{R.shape}{hint}")
    if not np.all(np.isfinite(R)):
        raise ValueError(f"{name} contains NaN or Inf")
    err = _orthonormality_error(R)
    det = np.linalg.det(R)
    if err > _PROJECT_TOL:
        hint = ""
        c = np.cbrt(det)
        if name == "R" and c > 0 and _orthonormality_error(R / c) <= _PROJECT_TOL:
            hint = f"; it looks like s·R with s = {c:.6g}: pass the scale as s"
        raise ValueError(f"{name} is not orthonormal (max |RᵀR - I| = {err:.2e}, expected <= "
                         f"{_ORTHO_TOL:g}), and too far from any rotation for rounding "
                         f"(orthonormalize=True projects only up to {_PROJECT_TOL:g}){hint}")
    if det < 0:
        raise ValueError(f"{name} is a reflection (det = {det:.6g}), not a rotation: expected det = +1")
    if orthonormalize:
        R = _nearest_rotation(R)
    elif err > _ORTHO_TOL:
        raise OptionError(f"{name} is not orthonormal (max |RᵀR - I| = {err:.2e}, expected <= "
                          f"{_ORTHO_TOL:g}); {{how}} to project it onto the nearest rotation", "orthonormalize")
    R.setflags(write=False)
    return R


def _orthonormality_error(R) -> float:
    return float(np.abs(R.T @ R - np.eye(3)).max())


def _nearest_rotation(R) -> np.ndarray:
    """The orthogonal polar factor U·Vᵀ of R = U·Σ·Vᵀ: the rotation nearest to R in the Frobenius
    norm. Only called within _PROJECT_TOL of a rotation with det R > 0, where det U·Vᵀ = +1."""
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


# Operands of @ that are a mistake rather than another type's business: numbers, arrays, rotations.
_NOT_COMPOSABLE = (int, float, complex, np.number, np.ndarray, list, tuple, Rotation)


def _matmul_message(expr, other) -> str:
    if isinstance(other, Rotation):
        hint = "wrap the rotation as Similarity(rotation, np.zeros(3))"
    elif isinstance(other, (np.ndarray, list, tuple)):
        hint = "to map points x use T.apply(x)"
    else:
        hint = "to scale, compose with Similarity(np.eye(3), np.zeros(3), s); to map points x use T.apply(x)"
    return (f"{expr} is not defined: @ composes two Similarity objects (expected a Similarity, "
            f"got {_describe(other)}); {hint}")


class Similarity:
    """An immutable 3-D similarity ``x -> s·R·x + t`` (R proper rotation, s > 0).

    Parameters
    ----------
    R : (3, 3) array_like or scipy.spatial.transform.Rotation
        Rotation matrix (orthonormal to 1e-9, det +1), or a single scipy ``Rotation``.
    t : (3,) array_like
        Translation, in the destination's units.
    s : float, optional
        Scale factor, > 0 (default 1: a rigid motion).
    orthonormalize : bool, optional
        Project R onto the nearest rotation (polar decomposition, det +1) instead of requiring it
        orthonormal to 1e-9: for matrices rounded in a file or computed in float32. Matrices
        farther than 1e-2 (max |RᵀR - I|) from a rotation, and reflections, are still refused.
    """

    __slots__ = ("_R", "_t", "_s")

    def __init__(self, R, t, s=1.0, *, orthonormalize=False):
        # a Rotation in the wrong place: say where it goes rather than numpy's "sequence" error
        if isinstance(t, Rotation):
            raise ValueError("t must have 3 elements, got a scipy Rotation; the rotation is the "
                             "first argument: Similarity(R, t, s)")
        if isinstance(s, Rotation):
            raise ValueError("s must be a finite positive number, got a scipy Rotation; the "
                             "rotation is the first argument: Similarity(R, t, s)")
        t = np.array(_as_float_array(t, "t")).reshape(-1)
        if t.shape != (3,):
            raise ValueError(f"t must have 3 elements, got shape {np.shape(t)}")
        if not np.all(np.isfinite(t)):
            raise ValueError("t contains NaN or Inf")
        a = _as_float_array(s, "s")  # (ascontiguousarray makes a scalar 1-d: ask s for its ndim)
        if np.ndim(s) != 0:
            raise ValueError(f"s must be a finite positive number, got an array of shape {np.shape(s)}")
        s = float(a[0])
        if not (np.isfinite(s) and s > 0):
            raise ValueError(f"s must be a finite positive number, got {s}")
        t.setflags(write=False)
        object.__setattr__(self, "_R", _as_rotation(R, orthonormalize=orthonormalize))
        object.__setattr__(self, "_t", t)
        object.__setattr__(self, "_s", s)

    @classmethod
    def _trusted(cls, R, t, s):
        """From a fit's own estimate — R a read-only rotation to rounding, t read-only (3,), s a
        positive float — without the checks (a fit's `transform`, asked once per round by the
        re-evaluated fit and by every trajectory alignment)."""
        obj = cls.__new__(cls)
        object.__setattr__(obj, "_R", R)
        object.__setattr__(obj, "_t", t)
        object.__setattr__(obj, "_s", float(s))
        return obj

    def __setattr__(self, name, value):
        raise AttributeError("Similarity is immutable")

    def __reduce__(self):
        # pickle and copy rebuild through the validating constructor (__setattr__ is blocked)
        return (Similarity, (np.array(self._R), np.array(self._t), self._s))

    # --- accessors -------------------------------------------------------
    @property
    def R(self) -> np.ndarray:
        return self._R

    @property
    def t(self) -> np.ndarray:
        return self._t

    @property
    def s(self) -> float:
        return self._s

    @property
    def rotation(self) -> Rotation:
        """R as a scipy ``Rotation``."""
        return Rotation.from_matrix(self._R)

    @property
    def rotvec(self) -> np.ndarray:
        """Rotation vector (axis × angle, radians) of R."""
        return Rotation.from_matrix(self._R).as_rotvec()

    @property
    def axis_angle(self) -> tuple[np.ndarray, float]:
        """(unit axis l, angle Ω in radians), Ω in [0, π]; axis (0, 0, 1) for the identity."""
        w = self.rotvec
        angle = float(np.linalg.norm(w))
        axis = w / angle if angle > 0 else np.array([0.0, 0.0, 1.0])
        return axis, angle

    # --- constructors ----------------------------------------------------
    @classmethod
    def identity(cls) -> "Similarity":
        return cls(np.eye(3), np.zeros(3), 1.0)

    @classmethod
    def from_rotation(cls, rotation, t, s=1.0) -> "Similarity":
        """From a single scipy ``Rotation``: x -> s·rotation.apply(x) + t."""
        if not isinstance(rotation, Rotation):
            raise ValueError(f"rotation must be a scipy Rotation, got {_describe(rotation)}; "
                             "for a 3x3 matrix use Similarity(R, t, s)")
        return cls(rotation, t, s)

    @classmethod
    def from_rotvec(cls, rotvec, t, s=1.0) -> "Similarity":
        """From a rotation vector (axis × angle, radians): R = exp([rotvec]×), eq. (33)."""
        if isinstance(rotvec, Rotation):
            raise ValueError("rotvec must have 3 elements, got a scipy Rotation; use "
                             "Similarity(rotation, t, s)")
        w = _as_float_array(rotvec, "rotvec")
        if np.shape(rotvec) != (3,):
            raise ValueError(f"rotvec must have 3 elements, got shape {np.shape(rotvec)}")
        if not np.all(np.isfinite(w)):
            raise ValueError("rotvec contains NaN or Inf")
        return cls(rotation_from_rotvec(w), t, s)

    @classmethod
    def from_matrix(cls, M, *, orthonormalize=False) -> "Similarity":
        """From a 4×4 homogeneous matrix [[s·R, t], [0, 0, 0, 1]]; s = det(s·R)^(1/3).

        orthonormalize=True projects the block divided by s onto the nearest rotation (see the
        class); otherwise it must be orthonormal to 1e-9."""
        if isinstance(M, Rotation):
            raise ValueError("M must be 4x4, got a scipy Rotation; use Similarity(rotation, t, s)")
        M = _as_float_array(M, "M")
        if M.shape != (4, 4):
            raise ValueError(f"M must be 4x4, got shape {M.shape}")
        if not np.all(np.isfinite(M)):
            raise ValueError("M contains NaN or Inf")
        if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-12):
            raise ValueError("M's last row must be (0, 0, 0, 1)")
        A = M[:3, :3]
        det = np.linalg.det(A)
        if det <= 0:
            raise ValueError("M's 3x3 block has det <= 0: not a scaled rotation (reflection or singular)")
        s = det ** (1.0 / 3.0)
        R = _as_rotation(A / s, "M[:3, :3] / s", orthonormalize)
        return cls(R, M[:3, 3], s)

    @classmethod
    def from_helmert(cls, helmert, *, orthonormalize=False) -> "Similarity":
        """Deprecated: ``helmert.to_similarity(orthonormalize=)`` (a PROJ string:
        ``sim3fit.geodesy.helmert.parse_proj_helmert(text).to_similarity()``), the one way from Helmert
        parameters to a Similarity (docs/conventions.md, "Vocabulary").

        From Helmert parameters (a :class:`sim3fit.geodesy.helmert.HelmertParameters` or a PROJ
        string): R = M, t = (tx, ty, tz) [m], s = 1 + s_ppm·1e-6 (docs/helmert.md); a
        Molodensky–Badekas set about P gives t = T + P − s·R·P (docs/geodesy.md). A small-angle
        set (no +exact) is refused unless orthonormalize=True, which takes the nearest rotation."""
        deprecated("Similarity.from_helmert(p)", "p.to_similarity() (a PROJ string: "
                   "sim3fit.geodesy.helmert.parse_proj_helmert(text).to_similarity())")
        return provided("Similarity.from_helmert")(helmert, orthonormalize=orthonormalize)

    def to_helmert(self, *, convention=None, exact=None, reference_point=None):
        """The Helmert parameters tx, ty, tz [m], rx, ry, rz [arcsec], s [ppm] of this similarity
        in PROJ's ``convention`` ("position_vector" or "coordinate_frame") and mode (``exact``
        True: +exact; False: PROJ's small-angle default); both must be given (docs/helmert.md).
        ``reference_point`` (px, py, pz) [m]: the Molodensky–Badekas form about that point,
        T = t + s·R·P − P (PROJ's +proj=molobadekas; docs/geodesy.md)."""
        return provided("Similarity.to_helmert")(self, convention, exact, reference_point)

    # --- operations ------------------------------------------------------
    def apply(self, points) -> np.ndarray:
        """Map points (..., 3) to s·R·x + t."""
        if isinstance(points, (Similarity, Rotation)):
            raise ValueError(f"points must be an array of shape (..., 3), got {_describe(points)}; "
                             "compose transformations with a @ b")
        p = _as_float_array(points, "points")
        if p.shape[-1:] != (3,) or np.ndim(points) == 0:
            raise ValueError(f"points must have a last dimension of 3, got shape {np.shape(points)}")
        return self._s * p @ self._R.T + self._t

    __call__ = apply

    def inverse(self) -> "Similarity":
        """x -> (1/s)·Rᵀ·(x - t)."""
        Rt = self._R.T
        return Similarity(Rt, -(Rt @ self._t) / self._s, 1.0 / self._s)

    # numpy defers its operators to ours (ndarray @ T would otherwise fail inside matmul)
    __array_ufunc__ = None

    def __matmul__(self, other: "Similarity") -> "Similarity":
        if not isinstance(other, Similarity):
            if isinstance(other, _NOT_COMPOSABLE):
                raise TypeError(_matmul_message(f"Similarity @ {type(other).__name__}", other))
            return NotImplemented  # leave the door open to other types' __rmatmul__
        return Similarity(
            self._R @ other._R, self._s * (self._R @ other._t) + self._t, self._s * other._s
        )

    def __rmatmul__(self, other):
        if isinstance(other, _NOT_COMPOSABLE):
            raise TypeError(_matmul_message(f"{type(other).__name__} @ Similarity", other))
        return NotImplemented

    def as_matrix(self) -> np.ndarray:
        """4×4 homogeneous matrix [[s·R, t], [0, 0, 0, 1]]."""
        M = np.eye(4)
        M[:3, :3] = self._s * self._R
        M[:3, 3] = self._t
        return M

    def __eq__(self, other):
        if not isinstance(other, Similarity):
            return NotImplemented
        return (
            np.array_equal(self._R, other._R)
            and np.array_equal(self._t, other._t)
            and self._s == other._s
        )

    def __hash__(self):
        return hash((self._R.tobytes(), self._t.tobytes(), self._s))

    def __repr__(self):
        # every number reads back as the same float64 (see _fmt); the rotation as its vector
        w = self.rotvec
        unit, size = _angle_unit(float(np.linalg.norm(w)))
        return (f"Similarity(s={_fmt_scale(self._s)}, t={_fmt_vector(self._t)}, "
                f"rotvec={_fmt_vector(w, size)} {unit})")


# --- numbers in reprs ------------------------------------------------------------------------
# Geodetic similarities have s = 1 + a few ppb, rotations of milli-arcseconds and t at 6e6 m with
# mm: fixed precisions (s to 10 digits, degrees to 6) print them as 1, 0 and a rounded t. The
# reprs print each number with the fewest digits that read back as the same float64 instead.


def _shortest(x, value, back) -> str:
    """The shortest %g text of `value` whose reading v gives back(v) == x exactly."""
    if not np.isfinite(value):
        return repr(float(value))
    for p in range(1, 18):
        text = f"{value:.{p}g}"
        if back(float(text)) == x:
            return text
    return f"{value:.17g}"  # back() rounds: the nearest there is


def _fmt(x) -> str:
    """x with repr's round-trip digits, without its '.0' (t = [6378137, 0.5, -2])."""
    x = float(x)
    return _shortest(x, x, lambda v: v)


def _fmt_scale(s) -> str:
    """s, written 1 + d or 1 - d when |s - 1| < 1e-3, so that the ppm and ppb show."""
    s = float(s)
    d = s - 1.0  # exact for s in [0.5, 2] (Sterbenz)
    if d == 0.0 or not abs(d) < 1e-3:
        return _fmt(s)
    sign = 1.0 if d > 0 else -1.0
    return f"1 {'+' if d > 0 else '-'} {_shortest(s, abs(d), lambda v: 1.0 + sign * v)}"


# Angles are printed in degrees from 1°, in arc-seconds from 1″, below in milli-arc-seconds
# (the unit of the rotations of geodetic datum transformations).
_ANGLE_UNITS = (("deg", np.pi / 180.0), ("arcsec", np.pi / 648000.0), ("mas", np.pi / 648000000.0))


def _angle_unit(angle) -> tuple[str, float]:
    """(name, size in radians) of the unit to print an angle (radians) in."""
    if angle == 0.0 or not np.isfinite(angle):
        return _ANGLE_UNITS[0]
    for unit in _ANGLE_UNITS:
        if abs(angle) >= unit[1]:
            return unit
    return _ANGLE_UNITS[-1]


def _fmt_angle(x, size) -> str:
    """x radians in the unit of `size` radians: v such that v * size == x."""
    x = float(x)
    return _shortest(x, x / size, lambda v: v * size)


def _fmt_vector(v, size=None) -> str:
    fmt = _fmt if size is None else (lambda x: _fmt_angle(x, size))
    return "[" + ", ".join(fmt(x) for x in v) + "]"


def _rotation_angles(R) -> np.ndarray:
    """Angles (radians) of rotation matrices (..., 3, 3): atan2(2 sin θ, 2 cos θ), accurate to
    rounding at every angle (unlike acos of the trace near 0), vectorised for batches."""
    R = np.asarray(R, dtype=float)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    return np.arctan2(np.linalg.norm(v, axis=-1), np.trace(R, axis1=-2, axis2=-1) - 1.0)
