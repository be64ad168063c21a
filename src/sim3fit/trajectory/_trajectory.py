"""The immutable Trajectory: timestamps, positions, optional orientations and position covariances."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._validate import DEFECT_MESSAGES, RANGE_MAX, _as_float_array, covariance_defects, points_shape_message
from .._arrays import read_only


def _checked_covariances(value, name, field, n):
    """The (n, 3, 3) covariances of `field`, read-only, checked as a fit checks them."""
    c = _as_float_array(value, f"{name}: {field}")
    if c.shape != (n, 3, 3):
        raise ValueError(f"{name}: {field} must have shape ({n}, 3, 3), got {c.shape}")
    codes = covariance_defects(c) if n else np.zeros(0)
    if np.any(codes):
        i = int(np.argmax(codes > 0))
        raise ValueError(f"{name}: {field}[{i}] {DEFECT_MESSAGES[int(codes[i])]}")
    return read_only(c)


class TrajectoryWarning(UserWarning):
    """A trajectory file was read with a repair (repeated timestamps: the first line of each kept)."""


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A sequence of poses (immutable; arrays read-only).

    Attributes
    ----------
    positions : (N, 3) float array, in the file's length unit (metres for TUM, KITTI and EuRoC).
    timestamps : (N,) float array of seconds, strictly increasing, or None (KITTI: poses matched
        by index).
    orientations : a scipy ``Rotation`` of N rotations (body to world: x_world = R·x_body + p), or
        None.
    covariances : (N, 3, 3) covariances of the positions (length unit squared), or None. They
        are the V0 of :func:`sim3fit.fit_similarity`: absolute, or known up to one common factor.
    orientation_covariances : (N, 3, 3) covariances of the orientations [rad²], or None: of δ in
        R = exp([δ]×)·R̄, a left perturbation in the world frame (the frame of the positions), in
        the same scale as ``covariances``. Used by the alignment with orientations.
    name : where it came from (a file name), for messages.
    warnings : what the reader repaired (repeated timestamps), one message each; also issued as a
        :class:`TrajectoryWarning` when the file was read.
    """

    positions: np.ndarray
    timestamps: np.ndarray | None = None
    orientations: object = None
    covariances: np.ndarray | None = None
    name: str = "trajectory"
    warnings: tuple = ()
    orientation_covariances: np.ndarray | None = None

    def __post_init__(self):
        name = self.name
        if isinstance(self.warnings, str) or not all(isinstance(w, str) for w in self.warnings):
            raise ValueError(f"{name}: warnings must be a tuple of str, got {self.warnings!r}")
        object.__setattr__(self, "warnings", tuple(self.warnings))
        p = _as_float_array(self.positions, f"{name}: positions")
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"{name}: " + points_shape_message("positions", p.shape))
        if not np.all(np.isfinite(p)):
            raise ValueError(f"{name}: positions contain NaN or Inf (first at pose "
                             f"{int(np.argmin(np.isfinite(p).all(1)))})")
        if p.size and np.abs(p).max() > RANGE_MAX:
            raise ValueError(f"{name}: positions of magnitude {np.abs(p).max():.3g} > {RANGE_MAX:g}")
        n = p.shape[0]
        object.__setattr__(self, "positions", read_only(p))
        if self.timestamps is not None:
            t = _as_float_array(self.timestamps, f"{name}: timestamps")
            if t.shape != (n,):
                raise ValueError(f"{name}: timestamps must have shape ({n},), got {t.shape}")
            if not np.all(np.isfinite(t)):
                raise ValueError(f"{name}: timestamps contain NaN or Inf")
            bad = np.flatnonzero(np.diff(t) <= 0)
            if bad.size:
                i = int(bad[0]) + 1
                raise ValueError(f"{name}: timestamps must increase strictly; pose {i} ({float(t[i])!r} s) is "
                                 f"not after pose {i - 1} ({float(t[i - 1])!r} s)")
            object.__setattr__(self, "timestamps", read_only(t))
        if self.orientations is not None:
            from scipy.spatial.transform import Rotation

            q = self.orientations
            if not isinstance(q, Rotation) or q.single or len(q) != n:
                raise ValueError(f"{name}: orientations must be a scipy Rotation of {n} rotations")
        if self.orientation_covariances is not None and self.orientations is None:
            raise ValueError(f"{name}: orientation_covariances need orientations")
        for field in ("covariances", "orientation_covariances"):
            if getattr(self, field) is not None:
                object.__setattr__(self, field, _checked_covariances(getattr(self, field), name, field, n))

    def __len__(self):
        return self.positions.shape[0]


    def subset(self, indices) -> Trajectory:
        """The poses at `indices` (an integer array), in that order."""
        idx = np.asarray(indices, dtype=np.intp)
        return Trajectory(
            positions=self.positions[idx],
            timestamps=None if self.timestamps is None else self.timestamps[idx],
            orientations=None if self.orientations is None else self.orientations[idx],
            covariances=None if self.covariances is None else self.covariances[idx],
            name=self.name, warnings=self.warnings,
            orientation_covariances=None if self.orientation_covariances is None else self.orientation_covariances[idx])

    def transformed(self, transform) -> Trajectory:
        """The trajectory moved by a :class:`sim3fit.Similarity` T: positions s·R·p + t,
        orientations R·R_i, covariances s²·R·V·Rᵀ, orientation covariances R·Σ·Rᵀ (timestamps
        unchanged)."""
        from scipy.spatial.transform import Rotation

        R, s = transform.R, transform.s
        cov = None
        if self.covariances is not None:
            cov = s * s * np.einsum("ij,njk,lk->nil", R, self.covariances, R)
        rot = None
        if self.orientations is not None:
            rot = Rotation.from_matrix(R) * self.orientations
        ocov = None
        if self.orientation_covariances is not None:
            ocov = np.einsum("ij,njk,lk->nil", R, self.orientation_covariances, R)
        return Trajectory(positions=transform.apply(self.positions) if len(self) else self.positions,
                          timestamps=self.timestamps, orientations=rot, covariances=cov, name=self.name,
                          warnings=self.warnings, orientation_covariances=ocov)

    def __repr__(self):
        span = ""
        if self.timestamps is not None and len(self):
            span = f", {self.timestamps[0]:.9g}..{self.timestamps[-1]:.9g} s"
        extras = [w for w, v in (("orientations", self.orientations), ("covariances", self.covariances))
                  if v is not None]
        return (f"Trajectory({self.name!r}, {len(self)} poses{span}"
                + (", with " + " and ".join(extras) if extras else "") + ")")


def _check_trajectory(value, name):
    """Refuse an argument `name` that is not a Trajectory (None, arrays, file names)."""
    if not isinstance(value, Trajectory):
        raise ValueError(f"{name} must be a sim3fit.trajectory.Trajectory (e.g. from read_trajectory), got "
                         f"{type(value).__name__}")


def _check_pose_pairs(ref, est, metric):
    """ref and est for a metric of relative poses (`metric`: its name in the message): both
    Trajectories, associated pose by pose, with orientations."""
    _check_trajectory(ref, "ref")
    _check_trajectory(est, "est")
    if len(ref) != len(est):
        raise ValueError(f"ref and est must be associated pose by pose (same length), got {len(ref)} and {len(est)}")
    if ref.orientations is None or est.orientations is None:
        which = "ref" if ref.orientations is None else "est"
        raise ValueError(f"{which} has no orientations: {metric} compares relative poses (a file format with "
                         "orientations, or Trajectory(orientations=...))")


def _path_steps(positions):
    """The distance from each pose to the next, (N − 1,)."""
    return np.sqrt(np.sum(np.diff(positions, axis=0) ** 2, axis=1))


def _path_length(positions):
    """The path length from the first pose to each pose, (N,) (the KITTI devkit's
    trajectoryDistances; the RPE's path in metres)."""
    return np.concatenate([[0.0], np.cumsum(_path_steps(positions))])
