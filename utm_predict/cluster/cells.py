"""Airspace cells: H3 hexagons, each with a halo, and the rule that gives each pair one owner.

A cell is an H3 hexagon (resolution 4: edges of about 26 km, some 50 km across). H3 is a fixed,
published partition of the whole Earth with a cell id any machine computes alike, so a gateway
and a worker agree on where a report belongs without asking each other.

A cell's halo is the distance two aircraft can close within the lookahead, plus the largest
separation minimum: `2 · max_speed · lookahead + minimum`. A report belongs to every cell whose
halo holds it, so both aircraft of any pair that can lose separation within the lookahead are in
the cell holding their midpoint, with half a halo to spare for their tracks to settle first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import h3
import numpy as np

from utm_predict.config import Config

RESOLUTION = 4
# Membership is looked up once per fine cell (about 0.5 km across) and cached: a report's cells are
# those within the halo of any point of its fine cell, a superset by at most that much.
FINE_RESOLUTION = 8
MEMBERSHIP_CACHE = 65536
EARTH_RADIUS_M = 6_371_008.8  # mean radius (IUGG), the one H3's own distances use


def halo_m(max_speed_ms: float, lookahead_s: float, largest_minimum_m: float) -> float:
    """The distance two aircraft at `max_speed_ms` can close within `lookahead_s`, plus the minimum."""
    return 2.0 * max_speed_ms * lookahead_s + largest_minimum_m


@dataclass(frozen=True)
class Cells:
    """The partition and its halo; `of` gives a report's cells, `owner` a pair's cell."""

    halo_m: float
    resolution: int = RESOLUTION

    @classmethod
    def from_config(cls, cfg: Config) -> "Cells":
        largest = max(cfg.separation.horizontal_m, cfg.separation_uas.horizontal_m)
        return cls(halo_m(cfg.cluster.max_speed_ms, cfg.lookahead_s, largest), cfg.cluster.resolution)

    def home(self, lat: float, lon: float) -> str:
        """The cell holding a point."""
        return h3.latlng_to_cell(lat, lon, self.resolution)

    def of(self, lat: float, lon: float) -> tuple[str, ...]:
        """Every cell whose halo holds the point, sorted."""
        fine = h3.latlng_to_cell(lat, lon, FINE_RESOLUTION)
        return _cells_near(fine, self.halo_m, self.resolution)

    def owner(self, lat_a: float, lon_a: float, lat_b: float, lon_b: float) -> str:
        """The cell holding the midpoint of two aircraft: the owner of the pair's next alert."""
        return self.home(*midpoint(lat_a, lon_a, lat_b, lon_b))

    def holds(self, cell: str, lat: float, lon: float) -> bool:
        """Whether `cell`'s halo holds the point (exactly, not by the fine-cell cache)."""
        return distance_to_cell_m(cell, lat, lon) <= self.halo_m


def midpoint(lat_a: float, lon_a: float, lat_b: float, lon_b: float) -> tuple[float, float]:
    """The great-circle midpoint (right across the antimeridian)."""
    a, b = _unit(lat_a, lon_a), _unit(lat_b, lon_b)
    m = a + b
    return math.degrees(math.atan2(m[2], math.hypot(m[0], m[1]))), math.degrees(math.atan2(m[1], m[0]))


def distance_to_cell_m(cell: str, lat: float, lon: float) -> float:
    """Metres from a point to a cell's hexagon (0 inside), on a plane tangent at the point.

    A halo is tens of km against an Earth radius of 6,371 km: the tangent plane errs by well under
    0.1%. Plain floats: a hexagon has six corners, too few for arrays to pay their way."""
    if h3.latlng_to_cell(lat, lon, h3.get_resolution(cell)) == cell:
        return 0.0
    lat0, lon0 = math.radians(lat), math.radians(lon)
    scale_east = math.cos(lat0) * EARTH_RADIUS_M
    boundary = h3.cell_to_boundary(cell)
    xs = [((math.radians(c_lon) - lon0 + math.pi) % (2 * math.pi) - math.pi) * scale_east for _, c_lon in boundary]
    ys = [(math.radians(c_lat) - lat0) * EARTH_RADIUS_M for c_lat, _ in boundary]
    nearest = math.inf
    for k in range(len(xs)):
        x0, y0, x1, y1 = xs[k - 1], ys[k - 1], xs[k], ys[k]
        ex, ey = x1 - x0, y1 - y0
        t = min(1.0, max(0.0, -(x0 * ex + y0 * ey) / (ex * ex + ey * ey)))
        nearest = min(nearest, math.hypot(x0 + t * ex, y0 + t * ey))
    return nearest


@lru_cache(maxsize=MEMBERSHIP_CACHE)
def _cells_near(fine: str, halo: float, resolution: int) -> tuple[str, ...]:
    lat, lon = h3.cell_to_latlng(fine)
    # Every point of the fine cell lies within its circumradius of the centre.
    reach = halo + _circumradius_m(fine)
    home = h3.latlng_to_cell(lat, lon, resolution)
    rings = math.ceil(reach / (math.sqrt(3) * h3.average_hexagon_edge_length(resolution, "m") * 0.8)) + 1
    # A cell whose centre is farther than the reach and its own circumradius cannot be within it.
    return tuple(sorted(
        cell for cell in h3.grid_disk(home, rings)
        if h3.great_circle_distance((lat, lon), h3.cell_to_latlng(cell), "m") <= reach + _circumradius_m(cell)
        and distance_to_cell_m(cell, lat, lon) <= reach))


def _circumradius_m(cell: str) -> float:
    lat, lon = h3.cell_to_latlng(cell)
    return max(h3.great_circle_distance((lat, lon), corner, "m") for corner in h3.cell_to_boundary(cell))


def _unit(lat: float, lon: float) -> np.ndarray:
    phi, lam = math.radians(lat), math.radians(lon)
    return np.array([math.cos(phi) * math.cos(lam), math.cos(phi) * math.sin(lam), math.sin(phi)])
