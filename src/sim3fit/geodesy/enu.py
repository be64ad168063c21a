"""Geodetic coordinates and station residuals in local east/north/up frames.

Conventions (stated in docs/helmert.md, "Station residuals in east/north/up"):

* Ellipsoids: ``"GRS80"`` (a = 6 378 137 m, 1/f = 298.257222101; ITRF, ETRS89, the default) and
  ``"WGS84"`` (1/f = 298.257223563), or a pair (a [m], 1/f) with 1/f = inf for a sphere.
* Latitudes are *geodetic* (the angle of the ellipsoid's normal with the equator), longitudes
  east of Greenwich, both in degrees unless ``degrees=False``; heights in metres above the
  ellipsoid. ECEF X, Y, Z in metres.
* The local frame at (φ, λ) has the rows e = (−sin λ, cos λ, 0), n = (−sin φ cos λ,
  −sin φ sin λ, cos φ), u = (cos φ cos λ, cos φ sin λ, sin φ): a vector d in ECEF has the
  components Q·d = (east, north, up), and a covariance C becomes Q·C·Qᵀ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._arrays import read_only
from .._covariances import classify_pair, is_given
from .._validate import RANGE_MAX, _as_float_array, as_points, range_message
from ..results import SimilarityFit
from ..transform import Similarity

__all__ = ["ELLIPSOIDS", "geodetic_to_ecef", "ecef_to_geodetic", "enu_rotation", "enu_residuals",
           "StationResiduals"]

#: (semi-major axis a [m], inverse flattening 1/f) of the named ellipsoids.
ELLIPSOIDS = {"GRS80": (6378137.0, 298.257222101), "WGS84": (6378137.0, 298.257223563)}


def _ellipsoid(ellipsoid):
    """(a, f) from a name of ELLIPSOIDS or a pair (a, 1/f)."""
    if isinstance(ellipsoid, str):
        if ellipsoid not in ELLIPSOIDS:
            raise ValueError(f"ellipsoid must be one of {tuple(ELLIPSOIDS)} or a pair (a [m], 1/f), "
                             f"got {ellipsoid!r}")
        a, rf = ELLIPSOIDS[ellipsoid]
    else:
        try:
            a, rf = (float(v) for v in ellipsoid)
        except (TypeError, ValueError):
            raise ValueError(f"ellipsoid must be one of {tuple(ELLIPSOIDS)} or a pair (a [m], 1/f), "
                             f"got {ellipsoid!r}") from None
        if not (math.isfinite(a) and a > 0 and rf > 1):
            raise ValueError(f"ellipsoid (a, 1/f) needs a finite a > 0 and 1/f > 1 (inf for a sphere), "
                             f"got ({a!r}, {rf!r})")
    return a, 1.0 / rf


# Bowring's iteration (and the geodetic coordinates themselves) need points well away from the
# geocentre: inside ~e²·a = 43 km the normal to the ellipsoid through a point is not unique.
_MIN_RADIUS = 50e3


def _real(v, name) -> np.ndarray:
    """v as a finite float64 array of v's own shape (a scalar stays 0-d), of a size float64 can
    square (RANGE_MAX, as every coordinate of the package)."""
    a = _as_float_array(v, name).reshape(np.shape(v))
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or Inf")
    big = float(np.abs(a).max()) if a.size else 0.0
    if big > RANGE_MAX:
        raise ValueError(range_message(name, big))
    return a


def _broadcast(arrays, names):
    """The arrays broadcast to one shape, or a ValueError naming them and their shapes."""
    try:
        return np.broadcast_arrays(*arrays)
    except ValueError:
        shapes = [str(np.shape(a)) for a in arrays]
        raise ValueError(f"{', '.join(names[:-1])} and {names[-1]} must broadcast to one shape, got shapes "
                         f"{', '.join(shapes[:-1])} and {shapes[-1]}") from None


def _check_degrees(degrees):
    if not isinstance(degrees, (bool, np.bool_)):
        raise ValueError(f"degrees must be True or False, got {degrees!r}")
    return bool(degrees)


def _latitude(lat, degrees):
    limit = 90.0 if degrees else 0.5 * math.pi
    if np.any(np.abs(lat) > limit):
        unit = "degrees" if degrees else "radians"
        raise ValueError(f"lat must be within [-{limit:g}, {limit:g}] {unit}, got {float(np.max(np.abs(lat))):g}")
    return lat


def geodetic_to_ecef(lat, lon, h=0.0, *, ellipsoid="GRS80", degrees=True) -> np.ndarray:
    """ECEF (..., 3) [m] of geodetic latitude, longitude and ellipsoidal height h [m] (the
    conventions of this module and docs/helmert.md, "Station residuals in east/north/up").

    X = (N + h) cos φ cos λ, Y = (N + h) cos φ sin λ, Z = (N(1 − e²) + h) sin φ,
    N = a / sqrt(1 − e² sin² φ), e² = f(2 − f)."""
    a, f = _ellipsoid(ellipsoid)
    degrees = _check_degrees(degrees)
    lat, lon, h = _broadcast([_real(lat, "lat"), _real(lon, "lon"), _real(h, "h")], ["lat", "lon", "h"])
    _latitude(lat, degrees)
    if degrees:
        lat, lon = np.radians(lat), np.radians(lon)
    e2 = f * (2.0 - f)
    sl, cl = np.sin(lat), np.cos(lat)
    N = a / np.sqrt(1.0 - e2 * sl * sl)
    return np.stack([(N + h) * cl * np.cos(lon), (N + h) * cl * np.sin(lon), (N * (1.0 - e2) + h) * sl], axis=-1)


def ecef_to_geodetic(xyz, *, ellipsoid="GRS80", degrees=True):
    """(lat, lon, h) of ECEF points (..., 3) [m]: geodetic latitude, longitude (degrees unless
    degrees=False), ellipsoidal height [m] (docs/helmert.md, "Station residuals in east/north/up").

    Bowring's iteration on the parametric latitude, three rounds (each cubes the error; from
    Bowring's start the latitude is at rounding after two for points within 10⁴ km of the
    surface); the height from the formula that is stable at every latitude. Points nearer than
    50 km to the geocentre (not ECEF metres, or where the ellipsoid's normal is not unique) are
    refused."""
    a, f = _ellipsoid(ellipsoid)
    degrees = _check_degrees(degrees)
    p = _real(xyz, "xyz")
    if p.ndim == 0 or p.shape[-1] != 3:
        raise ValueError(f"xyz must have a last dimension of 3, got shape {p.shape}")
    radius = np.linalg.norm(p, axis=-1)
    if np.any(radius < _MIN_RADIUS):
        i = int(np.argmin(radius.reshape(-1)))
        raise ValueError(f"xyz: point {i} is {radius.reshape(-1)[i]:.6g} m from the geocentre; geodetic "
                         f"coordinates need ECEF points (metres) at least {_MIN_RADIUS:g} m from it")
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    b = a * (1.0 - f)
    e2 = f * (2.0 - f)
    ep2 = e2 / (1.0 - e2)
    rho = np.hypot(x, y)
    beta = np.arctan2(z, (1.0 - f) * rho)  # parametric latitude, first guess
    for _ in range(3):
        lat = np.arctan2(z + ep2 * b * np.sin(beta) ** 3, rho - e2 * a * np.cos(beta) ** 3)
        beta = np.arctan2((1.0 - f) * np.sin(lat), np.cos(lat))
    sl, cl = np.sin(lat), np.cos(lat)
    N = a / np.sqrt(1.0 - e2 * sl * sl)
    h = rho * cl + z * sl - a * a / N  # = rho/cos φ − N away from the poles, exact at them
    lon = np.arctan2(y, x)
    if degrees:
        lat, lon = np.degrees(lat), np.degrees(lon)
    return lat, lon, h


def enu_rotation(lat, lon, *, degrees=True) -> np.ndarray:
    """(..., 3, 3) Q with rows east, north, up at geodetic (lat, lon): Q·d = (e, n, u)
    (the frame of docs/helmert.md, "Station residuals in east/north/up")."""
    degrees = _check_degrees(degrees)
    lat, lon = _broadcast([_real(lat, "lat"), _real(lon, "lon")], ["lat", "lon"])
    _latitude(lat, degrees)
    if degrees:
        lat, lon = np.radians(lat), np.radians(lon)
    sp, cp, sl, cl = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    zero = np.zeros_like(sp)
    return np.stack([np.stack([-sl, cl, zero], -1),
                     np.stack([-sp * cl, -sp * sl, cp], -1),
                     np.stack([cp * cl, cp * sl, sp], -1)], -2)


@dataclass(frozen=True, eq=False)
class StationResiduals:
    """Residuals e_α = r'_α − (s·R·r_α + t) per station, in ECEF and in the station's local
    east/north/up frame (see :mod:`sim3fit.geodesy` for the frame and ellipsoid).

    Attributes
    ----------
    ecef : (N, 3) e_α in ECEF [m].
    enu : (N, 3) (east, north, up) components of e_α [m].
    latitude, longitude : (N,) geodetic latitude and longitude [degrees] of each station (of dst).
    height : (N,) ellipsoidal height [m] of each station.
    cov_ecef, cov_enu : (N, 3, 3) the covariance of e_α given the transformation,
        s²·R·V0[r_α]·Rᵀ + V0[r'_α] (= W_α⁻¹ of eq. (8)), in ECEF and rotated, Q·C·Qᵀ [m²];
        None when no covariances were given. As normalised as the covariances given (ε²·V0).
    ids : station names, or None.
    ellipsoid : the ellipsoid's (a [m], 1/f).
    outlier_test, outlier_test_name : (N,) a test statistic per station and its name (e.g.
        Baarda's w), printed as a column of :meth:`table` and in :meth:`to_dict` when given;
        None otherwise. Nothing here computes it: the outlier tests fill it in
        (``dataclasses.replace(res, outlier_test=w, outlier_test_name="w")``).
    """

    ecef: np.ndarray
    enu: np.ndarray
    latitude: np.ndarray
    longitude: np.ndarray
    height: np.ndarray
    cov_ecef: np.ndarray = None
    cov_enu: np.ndarray = None
    ids: tuple = None
    ellipsoid: tuple = ELLIPSOIDS["GRS80"]
    outlier_test: np.ndarray = None
    outlier_test_name: str = None

    def __post_init__(self):
        for name in ("ecef", "enu", "latitude", "longitude", "height", "cov_ecef", "cov_enu", "outlier_test"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, read_only(getattr(self, name)))
        if self.outlier_test is not None and self.outlier_test.shape != (len(self.enu),):
            raise ValueError(f"outlier_test must have one value per station ({len(self.enu)}), got shape "
                             f"{self.outlier_test.shape}")

    @property
    def horizontal(self) -> np.ndarray:
        """(N,) horizontal length sqrt(east² + north²) [m]."""
        return read_only(np.hypot(self.enu[:, 0], self.enu[:, 1]))

    @property
    def vertical(self) -> np.ndarray:
        """(N,) up component [m]."""
        return read_only(self.enu[:, 2])

    @property
    def sigma_enu(self) -> np.ndarray:
        """(N, 3) standard deviations of east, north, up [m] (None without covariances)."""
        if self.cov_enu is None:
            return None
        return read_only(np.sqrt(np.clip(np.diagonal(self.cov_enu, axis1=1, axis2=2), 0.0, None)))

    @property
    def horizontal_chi2(self) -> np.ndarray:
        """(N,) e_hᵀ·C_hh⁻¹·e_h of the horizontal part (χ² with 2 dof when the transformation is
        the true one); inf where C_hh is singular, None without covariances."""
        if self.cov_enu is None:
            return None
        return read_only(_mahalanobis(self.enu[:, :2], self.cov_enu[:, :2, :2]))

    @property
    def vertical_z(self) -> np.ndarray:
        """(N,) up / σ_up (standard normal when the transformation is the true one); inf where
        σ_up = 0, None without covariances."""
        if self.cov_enu is None:
            return None
        sd = self.sigma_enu[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(sd > 0, self.enu[:, 2] / np.where(sd > 0, sd, 1.0), np.inf)
        return read_only(z)

    def table(self) -> str:
        """A text table: station, latitude, longitude, east, north, up [mm] (with σ), horizontal
        and vertical test statistics, and the outlier test's column when there is one."""
        ids = self.ids or tuple(str(i) for i in range(len(self.enu)))
        width = max([10] + [len(i) + 2 for i in ids])
        tests = []  # (title, minimum width, values): columns as wide as their longest number
        if self.cov_enu is not None:
            tests += [("χ²_h", 9, self.horizontal_chi2), ("z_up", 8, self.vertical_z)]
        if self.outlier_test is not None:
            tests.append((self.outlier_test_name or "test", 9, self.outlier_test))
        tests = [(title, max([w] + [len(t) + 1 for t in texts]), texts)
                 for title, w, texts in ((title, w, [_number_text(v) for v in values]) for title, w, values in tests)]
        head = (f"{'station':<{width}}{'lat [°]':>13}{'lon [°]':>13}{'east [mm]':>12}{'north [mm]':>12}"
                f"{'up [mm]':>12}{'horiz [mm]':>12}")
        if self.cov_enu is not None:
            head += f"{'σE':>8}{'σN':>8}{'σU':>8}"
        head += "".join(f"{title:>{w}}" for title, w, _ in tests)
        rows = [head]
        for i, name in enumerate(ids):
            e, n, u = 1e3 * self.enu[i]
            row = (f"{name:<{width}}{self.latitude[i]:13.8f}{self.longitude[i]:13.8f}{e:12.1f}{n:12.1f}"
                   f"{u:12.1f}{1e3 * self.horizontal[i]:12.1f}")
            if self.cov_enu is not None:
                se, sn, su = 1e3 * self.sigma_enu[i]
                row += f"{se:8.1f}{sn:8.1f}{su:8.1f}"
            row += "".join(f"{texts[i]:>{w}}" for _, w, texts in tests)
            rows.append(row)
        return "\n".join(rows)

    def to_dict(self) -> dict:
        """JSON-ready: one entry per station (id, latitude, longitude, height, east, north, up,
        horizontal [m], and with covariances cov_enu [m²], horizontal_chi2, vertical_z)."""
        out = []
        ids = self.ids or (None,) * len(self.enu)
        for i, name in enumerate(ids):
            d = {"id": name, "latitude": float(self.latitude[i]), "longitude": float(self.longitude[i]),
                 "height": float(self.height[i]), "east": float(self.enu[i, 0]),
                 "north": float(self.enu[i, 1]), "up": float(self.enu[i, 2]),
                 "horizontal": float(self.horizontal[i])}
            if self.cov_enu is not None:
                chi2, z = float(self.horizontal_chi2[i]), float(self.vertical_z[i])
                d.update(cov_enu=self.cov_enu[i].tolist(), horizontal_chi2=chi2 if np.isfinite(chi2) else None,
                         vertical_z=z if np.isfinite(z) else None)
            if self.outlier_test is not None:
                v = float(self.outlier_test[i])
                d["outlier_test"] = v if np.isfinite(v) else None
            out.append(d)
        result = {"ellipsoid": list(self.ellipsoid), "stations": out}
        if self.outlier_test is not None:
            result["outlier_test_name"] = self.outlier_test_name
        return result


def _number_text(v):
    """A test statistic with 2 decimals, or 3 significant digits from 10⁶ on."""
    return f"{v:.2f}" if abs(v) < 1e6 else f"{v:.3g}"


def _mahalanobis(e, C):
    """eᵀC⁻¹e per row (inf where C is singular)."""
    out = np.full(len(e), np.inf)
    for i, (v, M) in enumerate(zip(e, C)):
        try:
            out[i] = float(v @ np.linalg.solve(M, v))
        except np.linalg.LinAlgError:
            pass
    return out


def enu_residuals(fit_or_transform, src, dst, src_cov=None, dst_cov=None, *, ids=None,
                  ellipsoid="GRS80") -> StationResiduals:
    """Per-station residuals e_α = r'_α − (s·R·r_α + t) in ECEF and in the local east/north/up
    frame at each dst station's geodetic latitude and longitude on ``ellipsoid``.

    Parameters
    ----------
    fit_or_transform : a :class:`~sim3fit.SimilarityFit` (of these N points) or
        :class:`~sim3fit.Similarity` (of any points).
    src, dst : (N, 3) ECEF coordinates [m] (the fit's inputs).
    src_cov, dst_cov : their covariances in any form fit_similarity accepts [m²], or both None
        (no covariances reported). The residual's covariance given the transformation is
        s²·R·V0[r]·Rᵀ + V0[r'], rotated to ENU as Q·C·Qᵀ; of a (3N, 3N) covariance its 3×3
        diagonal blocks are used (each station's marginal covariance).
    ids : optional station names (N).
    ellipsoid : "GRS80" (default), "WGS84" or (a [m], 1/f).

    Returns
    -------
    StationResiduals
        In metres, m² and degrees (docs/helmert.md, "Station residuals in east/north/up").
    """
    transform = getattr(fit_or_transform, "transform", fit_or_transform)
    if not isinstance(transform, Similarity):
        raise ValueError("fit_or_transform must be a sim3fit.SimilarityFit or Similarity, got "
                         f"{type(fit_or_transform).__name__}")
    src, dst = as_points(src, "src", 1), as_points(dst, "dst", 1)
    if src.shape != dst.shape:
        raise ValueError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    n = len(src)
    if isinstance(fit_or_transform, SimilarityFit) and fit_or_transform.n_points != n:
        raise ValueError(f"src and dst have {n} points, but fit_or_transform is a fit of "
                         f"{fit_or_transform.n_points}; give the points it was fitted to")
    if ids is not None:
        ids = tuple(str(i) for i in ids)
        if len(ids) != n:
            raise ValueError(f"ids must name the {n} stations, got {len(ids)}")
    e = dst - transform.apply(src)
    lat, lon, h = ecef_to_geodetic(dst, ellipsoid=ellipsoid)
    Q = enu_rotation(lat, lon)
    enu = np.einsum("nij,nj->ni", Q, e)
    cov = cov_enu = None
    if is_given(src_cov) or is_given(dst_cov):
        # raw or classified; of a (3N, 3N) one its diagonal blocks, each station's marginal
        # covariance, checked as per-point ones too (each relative to its own size)
        Vs, Vd = (np.broadcast_to(c.marginal().check().array, (n, 3, 3))
                  for c in classify_pair(src_cov, dst_cov, n, check=True))
        sR = transform.s * transform.R
        cov = sR @ Vs @ sR.T + Vd  # W_α⁻¹, eq. (8)
        cov_enu = Q @ cov @ np.swapaxes(Q, 1, 2)
    a, f = _ellipsoid(ellipsoid)
    return StationResiduals(e, enu, lat, lon, h, cov, cov_enu, ids, (a, 1.0 / f if f else math.inf))
