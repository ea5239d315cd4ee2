"""Sites and frames: WGS84 ⇄ local ENU (metres, daemon frame) ⇄ model runway frame (km).

A `Site` is a runway threshold (lat, lon, elevation) and the runway's true
heading: the config's `reference`, and the place a model was trained, which
its checkpoint records.

The daemon frame is East-North-Up at the site's threshold. Its "up" is
altitude above the site elevation (flat-earth vertical): altitude never
depends on horizontal offset, which is how ADS-B and pilots treat it.

The model frame is a runway frame at the site: km, origin at the threshold, x
along the runway heading, y 90° counter-clockwise from x, z the pressure
altitude above mean sea level in km. At KBTP runway 08 (true heading 71.90°)
it is the TrajAir frame of the shipped models.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pymap3d

from utm_predict.units import FOOT

# WGS84 ellipsoid (as pymap3d uses it).
WGS84_A_M = 6378137.0
WGS84_E2 = (2.0 - 1.0 / 298.257223563) / 298.257223563

# TrajAir runway frame (shared/data/trajair README): KBTP runway 08 and 26 thresholds.
KBTP_RWY08 = (40.774548, -79.959237)
KBTP_RWY26 = (40.778630, -79.942803)
KBTP_FIELD_ELEVATION_M = 1248 * FOOT


@dataclass(frozen=True)
class LocalFrame:
    """ENU frame at a reference point; `elevation_m` is the reference altitude MSL."""

    lat: float
    lon: float
    elevation_m: float

    def to_enu(self, lat, lon, alt_msl_m) -> np.ndarray:
        """WGS84 (deg, deg, m MSL) → (..., 3) ENU metres."""
        lat = np.asarray(lat, dtype=float)
        lon = np.asarray(lon, dtype=float)
        east, north, _ = pymap3d.geodetic2enu(lat, lon, self.elevation_m, self.lat, self.lon, self.elevation_m)
        up = np.asarray(alt_msl_m, dtype=float) - self.elevation_m
        return np.stack(np.broadcast_arrays(east, north, up), axis=-1)

    @cached_property
    def _reference_ecef(self) -> tuple[float, float, float, float, float, float, float]:
        """(x0, y0, z0, sin lat0, cos lat0, sin lon0, cos lon0) at the reference elevation."""
        x, y, z = _ecef(self.lat, self.lon, self.elevation_m)
        lat, lon = math.radians(self.lat), math.radians(self.lon)
        return x, y, z, math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)

    def point_to_enu(self, lat: float, lon: float, alt_msl_m: float) -> tuple[float, float, float]:
        """`to_enu` of one point as (east, north, up) floats, with scalar arithmetic: a report is
        decoded in microseconds."""
        x0, y0, z0, sin_lat0, cos_lat0, sin_lon0, cos_lon0 = self._reference_ecef
        x, y, z = _ecef(lat, lon, self.elevation_m)
        dx, dy, dz = x - x0, y - y0, z - z0
        east = -sin_lon0 * dx + cos_lon0 * dy
        north = -sin_lat0 * cos_lon0 * dx - sin_lat0 * sin_lon0 * dy + cos_lat0 * dz
        return east, north, alt_msl_m - self.elevation_m

    def to_wgs84(self, enu) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(..., 3) ENU metres → (lat deg, lon deg, alt m MSL)."""
        enu = np.asarray(enu, dtype=float)
        lat, lon, _ = pymap3d.enu2geodetic(enu[..., 0], enu[..., 1], 0.0, self.lat, self.lon, self.elevation_m)
        return np.asarray(lat), np.asarray(lon), enu[..., 2] + self.elevation_m


def _ecef(lat_deg: float, lon_deg: float, height_m: float) -> tuple[float, float, float]:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sin_lat, cos_lat = math.sin(lat), math.cos(lat)
    n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * sin_lat * sin_lat)
    return ((n + height_m) * cos_lat * math.cos(lon), (n + height_m) * cos_lat * math.sin(lon),
            (n * (1.0 - WGS84_E2) + height_m) * sin_lat)


@dataclass(frozen=True)
class RunwayFrame:
    """A runway-aligned horizontal frame in km with z = altitude MSL in km."""

    lat: float
    lon: float
    bearing_deg: float

    @classmethod
    def from_thresholds(cls, start: tuple[float, float], end: tuple[float, float]) -> "RunwayFrame":
        east, north, _ = pymap3d.geodetic2enu(end[0], end[1], 0.0, start[0], start[1], 0.0)
        return cls(start[0], start[1], float(np.degrees(np.arctan2(east, north))))

    def _axes(self) -> np.ndarray:
        b = np.radians(self.bearing_deg)
        # Rows: x and y unit vectors in (east, north) at the origin.
        return np.array([[np.sin(b), np.cos(b)], [-np.cos(b), np.sin(b)]])

    def from_wgs84(self, lat, lon, alt_msl_m) -> np.ndarray:
        east, north, _ = pymap3d.geodetic2enu(np.asarray(lat, float), np.asarray(lon, float), 0.0, self.lat, self.lon, 0.0)
        en = np.stack(np.broadcast_arrays(east, north), axis=-1)
        xy = en @ self._axes().T / 1000.0
        z = np.asarray(alt_msl_m, dtype=float) / 1000.0
        return np.concatenate([xy, np.broadcast_to(z, xy.shape[:-1])[..., None]], axis=-1)

    def to_wgs84(self, xyz_km) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        xyz_km = np.asarray(xyz_km, dtype=float)
        en = (xyz_km[..., :2] * 1000.0) @ self._axes()
        lat, lon, _ = pymap3d.enu2geodetic(en[..., 0], en[..., 1], 0.0, self.lat, self.lon, 0.0)
        return np.asarray(lat), np.asarray(lon), xyz_km[..., 2] * 1000.0


KBTP_RUNWAY_FRAME = RunwayFrame.from_thresholds(KBTP_RWY08, KBTP_RWY26)


@dataclass(frozen=True)
class Site:
    """A runway threshold and the runway's true heading: where a frame, or a model, sits."""

    lat: float
    lon: float
    elevation_m: float  # threshold altitude above mean sea level
    runway_heading_deg: float  # true bearing from this threshold along the runway

    @classmethod
    def from_reference(cls, reference) -> "Site":
        """The site of a config's `reference` section."""
        return cls(reference.lat, reference.lon, reference.elevation_m, reference.runway_heading_deg)

    @classmethod
    def from_dict(cls, values: dict) -> "Site":
        return cls(*(float(values[k]) for k in ("lat", "lon", "elevation_m", "runway_heading_deg")))

    def to_dict(self) -> dict:
        return {"lat": self.lat, "lon": self.lon, "elevation_m": self.elevation_m,
                "runway_heading_deg": self.runway_heading_deg}

    def local_frame(self) -> LocalFrame:
        return LocalFrame(self.lat, self.lon, self.elevation_m)

    def runway_frame(self) -> RunwayFrame:
        return RunwayFrame(self.lat, self.lon, self.runway_heading_deg)

    def distance_m(self, other: "Site") -> float:
        """Horizontal distance between the two thresholds."""
        east, north, _ = pymap3d.geodetic2enu(other.lat, other.lon, 0.0, self.lat, self.lon, 0.0)
        return float(np.hypot(east, north))

    def describe(self) -> str:
        return (f"{self.lat:.6f}, {self.lon:.6f}, elevation {self.elevation_m:.1f} m, "
                f"runway heading {self.runway_heading_deg:.2f}° true")


# The shipped models' site: the TrajAir frame (KBTP runway 08, field elevation 1,248 ft).
KBTP_SITE = Site(KBTP_RWY08[0], KBTP_RWY08[1], KBTP_FIELD_ELEVATION_M, KBTP_RUNWAY_FRAME.bearing_deg)


@dataclass(frozen=True)
class FrameMap:
    """Affine map between a daemon ENU frame and a model runway frame.

    Both are local tangent planes a few km apart, so the exact geodetic mapping
    is affine to well under a metre over the terminal area. It is fitted once
    from the exact conversion, so the per-cycle transform of every aircraft and
    sample is one matrix product instead of thousands of geodetic calls.
    """

    horizontal: np.ndarray  # (2, 2): model km xy = enu_m en @ horizontal.T + offset
    offset_km: np.ndarray  # (2,)
    elevation_m: float  # ENU up = altitude MSL − elevation
    fit_error_m: float  # worst residual of the fit over the fitted area

    @classmethod
    def between(cls, local: LocalFrame, runway: RunwayFrame, radius_m: float = 20_000.0) -> "FrameMap":
        grid = np.linspace(-radius_m, radius_m, 21)
        en = np.stack(np.meshgrid(grid, grid), axis=-1).reshape(-1, 2)
        lat, lon, _ = local.to_wgs84(np.column_stack([en, np.zeros(len(en))]))
        xy = runway.from_wgs84(lat, lon, 0.0)[:, :2]
        design = np.column_stack([en, np.ones(len(en))])
        coef, *_ = np.linalg.lstsq(design, xy, rcond=None)
        error_m = float(np.abs(design @ coef - xy).max() * 1000.0)
        return cls(coef[:2].T.copy(), coef[2].copy(), local.elevation_m, error_m)

    def to_model(self, enu_m: np.ndarray) -> np.ndarray:
        enu_m = np.asarray(enu_m, dtype=float)
        xy = enu_m[..., :2] @ self.horizontal.T + self.offset_km
        z = (enu_m[..., 2:3] + self.elevation_m) / 1000.0
        return np.concatenate([xy, z], axis=-1)

    def to_enu(self, model_km: np.ndarray) -> np.ndarray:
        model_km = np.asarray(model_km, dtype=float)
        # Every sample of every aircraft passes here each cycle: one matrix product over the whole
        # (x, y, z) rows, then the offset added along rows of whole points (a broadcast over rows of
        # three runs several times slower).
        enu = model_km.reshape(-1, 3) @ self._to_enu_matrix
        points = model_km.shape[-2] if model_km.ndim > 1 else 1
        enu.reshape(-1, 3 * points)[:] += np.tile(self._to_enu_offset, points)
        return enu.reshape(model_km.shape)

    @cached_property
    def _to_enu_matrix(self) -> np.ndarray:
        """(3, 3): model km rows times it are ENU metres, up to `_to_enu_offset`."""
        matrix = np.zeros((3, 3))
        matrix[:2, :2] = self._inverse.T
        matrix[2, 2] = 1000.0
        return matrix

    @cached_property
    def _to_enu_offset(self) -> np.ndarray:
        return np.array([*(-self.offset_km @ self._inverse.T), -self.elevation_m])

    @cached_property
    def _inverse(self) -> np.ndarray:
        return np.linalg.inv(self.horizontal)

    def velocity_to_model(self, vel_enu_ms: np.ndarray) -> np.ndarray:
        """Horizontal velocity (…, 2) m/s in ENU → (…, 2) m/s along the model axes."""
        return np.asarray(vel_enu_ms, float)[..., :2] @ self.horizontal.T * 1000.0
