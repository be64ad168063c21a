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

__all__ = ["Similarity", "rotation_from_rotvec", "rotation_angle"]

_ORTHO_TOL = 1e-9


def rotation_from_rotvec(omega) -> np.ndarray:
    """Rodrigues' formula, eq. (33): the rotation by angle ‖ω‖ about ω/‖ω‖."""
    return Rotation.from_rotvec(np.asarray(omega, dtype=float)).as_matrix()


def rotation_angle(R) -> float:
    """Rotation angle of a rotation matrix in radians, in [0, π], accurate near 0 and π."""
    return float(np.linalg.norm(Rotation.from_matrix(np.asarray(R, dtype=float)).as_rotvec()))


def _as_rotation(R, name="R") -> np.ndarray:
    R = np.array(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"{name} must be a 3x3 matrix, got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError(f"{name} contains NaN or Inf")
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > _ORTHO_TOL:
        raise ValueError(f"{name} is not orthonormal (max |RᵀR - I| = {err:.2e})")
    if np.linalg.det(R) < 0:
        raise ValueError(f"{name} is a reflection (det = -1), not a rotation")
    R.setflags(write=False)
    return R


class Similarity:
    """An immutable 3-D similarity ``x -> s·R·x + t`` (R proper rotation, s > 0).

    Parameters
    ----------
    R : (3, 3) array_like
        Rotation matrix (orthonormal to 1e-9, det +1).
    t : (3,) array_like
        Translation, in the destination's units.
    s : float, optional
        Scale factor, > 0 (default 1: a rigid motion).
    """

    __slots__ = ("_R", "_t", "_s")

    def __init__(self, R, t, s=1.0):
        t = np.array(t, dtype=float).reshape(-1)
        if t.shape != (3,):
            raise ValueError(f"t must have 3 elements, got shape {np.shape(t)}")
        if not np.all(np.isfinite(t)):
            raise ValueError("t contains NaN or Inf")
        s = float(s)
        if not (np.isfinite(s) and s > 0):
            raise ValueError(f"s must be a finite positive number, got {s}")
        t.setflags(write=False)
        object.__setattr__(self, "_R", _as_rotation(R))
        object.__setattr__(self, "_t", t)
        object.__setattr__(self, "_s", s)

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
    def from_rotvec(cls, rotvec, t, s=1.0) -> "Similarity":
        return cls(rotation_from_rotvec(rotvec), t, s)

    @classmethod
    def from_matrix(cls, M) -> "Similarity":
        """From a 4×4 homogeneous matrix [[s·R, t], [0, 0, 0, 1]]."""
        M = np.asarray(M, dtype=float)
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
        return cls(A / s, M[:3, 3], s)

    # --- operations ------------------------------------------------------
    def apply(self, points) -> np.ndarray:
        """Map points (..., 3) to s·R·x + t."""
        p = np.asarray(points, dtype=float)
        if p.shape[-1:] != (3,):
            raise ValueError(f"points must have a last dimension of 3, got shape {p.shape}")
        return self._s * p @ self._R.T + self._t

    __call__ = apply

    def inverse(self) -> "Similarity":
        """x -> (1/s)·Rᵀ·(x - t)."""
        Rt = self._R.T
        return Similarity(Rt, -(Rt @ self._t) / self._s, 1.0 / self._s)

    def __matmul__(self, other: "Similarity") -> "Similarity":
        if not isinstance(other, Similarity):
            return NotImplemented
        return Similarity(
            self._R @ other._R, self._s * (self._R @ other._t) + self._t, self._s * other._s
        )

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
        axis, angle = self.axis_angle
        return (
            f"Similarity(s={self._s:.10g}, t={np.array2string(self._t, precision=6)}, "
            f"axis={np.array2string(axis, precision=6)}, angle={np.degrees(angle):.6g} deg)"
        )
