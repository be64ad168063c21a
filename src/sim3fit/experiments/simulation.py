"""The simulated stereo scene of the paper's §6 (geometry and data generation; no fitting).

A curved grid surface is measured by stereo vision before and after a similarity
``r' = s·R·r + t`` (eq. (2)); its image points get N(0, σ²) pixel noise, are optimally
corrected and triangulated (appendix), and each 3-D point comes with its predicted normalised
covariance V0 (per unit σ). The paper fixes only: the centre grid point at the world origin, two
cameras seeing it under 10°, images 800 × 500 px, focal length 600 px, noise on x and y,
1000 trials per σ. Every other choice is a field of :class:`StereoScene`, documented there.

Conventions
-----------
* World units are arbitrary (think millimetres); pixels for images, origin at the top-left
  image corner, u to the right, v downwards; the principal point is the image centre.
* World frame: the cameras look roughly along +z, world +y appears downwards in the images,
  the grid lies across the x–y plane and bulges towards the cameras (−z).
* *Epoch 1* is the grid, *epoch 2* is ``s_true·R_true·grid + t_true``; the fitting problem is
  ``dst ≈ s·R·src + t`` with src = epoch 1, dst = epoch 2.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from sim3fit.stereo import Camera, _point_covariance, fundamental_matrix, point_covariance, triangulate
from sim3fit.transform import Similarity, rotation_from_rotvec

__all__ = [
    "StereoScene",
    "default_scene",
    "true_points",
    "true_image_points",
    "true_covariances",
    "simulate_trial",
]


@dataclass(frozen=True)
class StereoScene:
    """All choices of the §6 simulation in one place (the paper leaves most unstated).

    Attributes (defaults are :func:`default_scene`)
    ----------
    grid_size : int
        Grid points per side, odd so that a grid point sits at the centre (11 → 121 points).
    grid_spacing : float
        Grid step in x and y (world units); 10 → the grid spans 100 × 100.
    surface_sag : float
        The surface is the paraboloid ``z = −sag·(x² + y²) / (2·h²)`` with h the half-width of
        the grid, so the centre is at the origin, the mid-edges are ``sag/2`` and the corners
        ``sag`` nearer the cameras. 20 gives a clearly non-planar surface (depth relief 20 % of
        its width) without self-occlusion issues (only points are imaged).
    camera_distance : float
        Distance of each camera centre from the origin (world units). 200 makes the epoch-1
        grid about 330 × 340 px, i.e. two thirds of the image height, while keeping both
        epochs ≥ 70 px inside both images.
    vergence_deg : float
        Angle at the origin between the two viewing rays (the paper's 10°). The cameras sit
        symmetrically in the x–z plane at ``d·(∓sin(θ/2), 0, −cos(θ/2))`` and look at the
        origin (baseline ≈ 34.9 world units).
    image_width, image_height : int
        Image size in pixels (800 × 500, as in the paper).
    focal_length : float
        Focal length in pixels (600, as in the paper); zero skew, square pixels.
    rotation_axis : tuple of 3 floats
        Axis of the true rotation through the origin (normalised on use). (1, 2, 3): a generic
        direction, so that no parameter of the similarity is special.
    rotation_angle_deg : float
        Angle of the true rotation (20°).
    translation : tuple of 3 floats
        True translation t (world units), (10, −5, 20): sideways and away from the cameras.
    scale : float
        True scale s; 0.9, so that the errata on the s-dependence of the paper's derivatives
        (docs/errata.md 1, 2) cannot hide behind s = 1.
    f0 : float
        Scale constant of the optimal correction (the appendix's f0), 600 px.
    sigmas : tuple of floats
        Noise levels σ (pixels) for the Fig. 2 sweep: 0.2, 0.4, …, 2.0 (ten values up to 2 px;
        the paper does not state its range).
    n_trials : int
        Trials per σ (1000, as in the paper).
    """

    grid_size: int = 11
    grid_spacing: float = 10.0
    surface_sag: float = 20.0
    camera_distance: float = 200.0
    vergence_deg: float = 10.0
    image_width: int = 800
    image_height: int = 500
    focal_length: float = 600.0
    rotation_axis: tuple = (1.0, 2.0, 3.0)
    rotation_angle_deg: float = 20.0
    translation: tuple = (10.0, -5.0, 20.0)
    scale: float = 0.9
    f0: float = 600.0
    sigmas: tuple = field(default=tuple(round(0.2 * k, 10) for k in range(1, 11)))
    n_trials: int = 1000

    def __post_init__(self):
        def pos(name, integer=False):
            v = getattr(self, name)
            ok = (isinstance(v, (int, np.integer)) and not isinstance(v, bool)) if integer \
                else isinstance(v, (int, float, np.integer, np.floating)) and np.isfinite(v)
            if not ok or v <= 0:
                kind = "positive integer" if integer else "finite positive number"
                raise ValueError(f"{name} must be a {kind}, got {v!r}")

        pos("grid_size", integer=True)
        if self.grid_size % 2 != 1 or self.grid_size < 3:
            raise ValueError(f"grid_size must be odd and >= 3 (a grid point at the centre), "
                             f"got {self.grid_size}")
        for name in ("grid_spacing", "camera_distance", "focal_length", "scale", "f0"):
            pos(name)
        for name in ("image_width", "image_height", "n_trials"):
            pos(name, integer=True)
        if not (isinstance(self.surface_sag, (int, float, np.integer, np.floating))
                and not isinstance(self.surface_sag, bool) and np.isfinite(self.surface_sag)):
            raise ValueError(f"surface_sag must be a finite number, got {self.surface_sag!r}")
        if not (0 < self.vergence_deg < 180):
            raise ValueError(f"vergence_deg must be in (0, 180), got {self.vergence_deg!r}")
        for name in ("rotation_axis", "translation"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be 3 finite numbers, got {getattr(self, name)!r}")
        if np.linalg.norm(self.rotation_axis) == 0:
            raise ValueError("rotation_axis must not be the zero vector")
        if not np.isfinite(self.rotation_angle_deg):
            raise ValueError(f"rotation_angle_deg must be finite, got {self.rotation_angle_deg!r}")
        s = np.asarray(self.sigmas, dtype=float)
        if s.ndim != 1 or s.size == 0 or not np.all(np.isfinite(s)) or np.any(s < 0):
            raise ValueError(f"sigmas must be a non-empty sequence of numbers >= 0, got "
                             f"{self.sigmas!r}")

    # --- the true similarity ------------------------------------------------------------
    @cached_property
    def R_true(self) -> np.ndarray:
        """True rotation matrix (3, 3): ``rotation_angle_deg`` about ``rotation_axis``."""
        axis = np.asarray(self.rotation_axis, dtype=float)
        axis = axis / np.linalg.norm(axis)
        R = rotation_from_rotvec(np.radians(self.rotation_angle_deg) * axis)
        R.setflags(write=False)
        return R

    @cached_property
    def t_true(self) -> np.ndarray:
        """True translation (3,), world units."""
        t = np.asarray(self.translation, dtype=float).copy()
        t.setflags(write=False)
        return t

    @property
    def s_true(self) -> float:
        """True scale."""
        return float(self.scale)

    @property
    def similarity_true(self):
        """The true similarity as a :class:`sim3fit.transform.Similarity`."""
        return Similarity(self.R_true, self.t_true, self.s_true)

    # --- geometry -----------------------------------------------------------------------
    @property
    def n_points(self) -> int:
        return self.grid_size ** 2

    @cached_property
    def grid(self) -> np.ndarray:
        """Epoch-1 grid points (N, 3), row-major in (y, x); the centre point is at the origin."""
        half = (self.grid_size - 1) // 2
        g = np.arange(-half, half + 1) * float(self.grid_spacing)
        X, Y = np.meshgrid(g, g)
        X, Y = X.ravel(), Y.ravel()
        h = half * float(self.grid_spacing)
        Z = -self.surface_sag * (X ** 2 + Y ** 2) / (2.0 * h ** 2)
        pts = np.column_stack([X, Y, Z])
        pts.setflags(write=False)
        return pts

    @property
    def center_index(self) -> int:
        """Index of the centre grid point (the world origin) in :attr:`grid`."""
        return self.n_points // 2

    @property
    def corner_indices(self) -> tuple:
        n = self.grid_size
        return (0, n - 1, n * (n - 1), n * n - 1)

    @cached_property
    def fundamental(self) -> np.ndarray:
        """F of the two cameras (Hartley–Zisserman convention x2ᵀ F x1 = 0), computed once."""
        c1, c2 = self.cameras
        return fundamental_matrix(c1.P, c2.P)

    @cached_property
    def cameras(self) -> tuple:
        """The two cameras (Camera, Camera), symmetric about the z axis, looking at the origin."""
        half = np.radians(self.vergence_deg) / 2.0
        d = float(self.camera_distance)
        pp = (self.image_width / 2.0, self.image_height / 2.0)
        return tuple(
            Camera.look_at(d * np.array([sgn * np.sin(half), 0.0, -np.cos(half)]),
                           np.zeros(3), np.array([0.0, -1.0, 0.0]), self.focal_length, pp)
            for sgn in (-1.0, 1.0))

    def image_margin(self) -> float:
        """Smallest distance (px) of any noise-free image point of either epoch, in either
        camera, to the image border; negative if a point falls outside, −inf if behind a camera.
        """
        pts = true_points(self)
        margin = np.inf
        for cam in self.cameras:
            for P in pts:
                if np.any(cam.depth(P) <= 0):
                    return -np.inf
                x = cam.project(P)
                margin = min(margin, x[:, 0].min(), self.image_width - x[:, 0].max(),
                             x[:, 1].min(), self.image_height - x[:, 1].max())
        return float(margin)

    def viewing_angle_deg(self) -> float:
        """Angle (degrees) at the origin between the rays to the two camera centres."""
        c1, c2 = (c.center for c in self.cameras)
        cosang = c1 @ c2 / (np.linalg.norm(c1) * np.linalg.norm(c2))
        return float(np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0))))


def default_scene() -> StereoScene:
    """The scene used for the paper's §6 experiment (all defaults of :class:`StereoScene`)."""
    return StereoScene()


def true_points(scene: StereoScene):
    """Noise-free 3-D points ``(src, dst)``, each (N, 3): the grid and s·R·grid + t."""
    src = np.array(scene.grid)
    dst = scene.s_true * src @ scene.R_true.T + scene.t_true
    return src, dst


def true_image_points(scene: StereoScene) -> np.ndarray:
    """Noise-free pixel coordinates, shape (2 epochs, 2 cameras, N, 2)."""
    return np.stack([np.stack([cam.project(P) for cam in scene.cameras])
                     for P in true_points(scene)])


def true_covariances(scene: StereoScene):
    """Normalised covariances ``(src_cov0, dst_cov0)``, each (N, 3, 3), at the true points
    (what the KCR bound needs; :func:`simulate_trial` returns those at the estimates)."""
    c1, c2 = scene.cameras
    x = true_image_points(scene)
    return tuple(triangulate(c1, c2, x[e, 0], x[e, 1], corrected=True)[1] for e in (0, 1))


def simulate_trial(scene: StereoScene, sigma: float, rng: np.random.Generator):
    """One trial of §6: noisy stereo measurement of the grid before and after the similarity.

    Every image coordinate of every point, in both cameras and both epochs, receives independent
    N(0, σ²) noise, drawn in one call ``rng.normal(0, σ, (2, 2, N, 2))`` indexed
    [epoch, camera, point, (u, v)] so that a seed fixes the trial. Each epoch is then optimally
    corrected and triangulated by :func:`sim3fit.stereo.triangulate` (with ``f0 = scene.f0``).

    Parameters
    ----------
    scene : StereoScene
    sigma : float
        Noise standard deviation in pixels (≥ 0; 0 gives the true points).
    rng : numpy.random.Generator

    Returns
    -------
    src, dst : (N, 3) ndarray
        Triangulated points of epoch 1 and epoch 2 (world units).
    src_cov0, dst_cov0 : (N, 3, 3) ndarray
        Their normalised covariances V0 per unit σ, evaluated at the triangulated points:
        ``Cov ≈ σ²·cov0`` in world units².
    """
    if not isinstance(scene, StereoScene):
        raise ValueError(f"scene must be a StereoScene, got {type(scene).__name__}")
    try:
        sigma = float(sigma)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"sigma must be a number, got {sigma!r}") from exc
    if not (np.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"sigma must be a finite number >= 0, got {sigma}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    x = true_image_points(scene)
    x = x + rng.normal(0.0, sigma, size=x.shape)
    c1, c2 = scene.cameras
    F = scene.fundamental
    # the Camera objects, checked when the scene was made, not their matrices (checked every call)
    src, src_cov0 = triangulate(c1, c2, x[0, 0], x[0, 1], f0=scene.f0, F=F)
    dst, dst_cov0 = triangulate(c1, c2, x[1, 0], x[1, 1], f0=scene.f0, F=F)
    return src, dst, src_cov0, dst_cov0


def covariance_model(scene: StereoScene):
    """The scene's covariances as a function of the points, for
    ``fit_similarity(..., covariance_model=covariance_model(scene))``: each epoch's points get
    the triangulation covariance V0 (per unit σ) of :func:`sim3fit.stereo.point_covariance`."""
    P1, P2 = (np.array(c.P) for c in scene.cameras)
    point_covariance(P1, P2, np.zeros((0, 3)))  # the cameras are checked once, here

    def model(src_points, dst_points):  # fit_similarity passes checked (N, 3) float64 points
        return _point_covariance(P1, P2, src_points), _point_covariance(P1, P2, dst_points)

    return model
