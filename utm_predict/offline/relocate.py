"""A recording moved to another site: the same traffic, the same runway-relative paths, elsewhere.

Every position is taken into the old site's runway frame and out of the new
one's, so each aircraft flies the same path relative to the runway; courses and
velocities turn with the runway heading, altitudes shift with the threshold
elevation, and WIND turns too. Message times, ids and every other field stay
as they are. It is how the frame code is checked (`benchmarks/site_frames.py`):
a recording and its config moved together must give the same alerts.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from utm_predict import geo
from utm_predict.mavlink.remote_id import UNKNOWN_ALTITUDE_M, UNKNOWN_DIRECTION_CDEG
from utm_predict.mavlink.source import open_source
from utm_predict.mavlink.tlog import TlogWriter, repack
from utm_predict.rejects import Rejects


class _Mover:
    def __init__(self, old: geo.Site, new: geo.Site) -> None:
        self.old, self.new = old.runway_frame(), new.runway_frame()
        self.turn_deg = new.runway_heading_deg - old.runway_heading_deg
        self.lift_m = new.elevation_m - old.elevation_m
        turn = math.radians(self.turn_deg)
        # ENU (east, north) vectors turn clockwise by the heading change, as bearings do.
        self.rotation = np.array([[math.cos(turn), math.sin(turn)], [-math.sin(turn), math.cos(turn)]])

    def position(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        lat, lon, _ = self.new.to_wgs84(self.old.from_wgs84(lat_deg, lon_deg, 0.0))
        return float(lat), float(lon)

    def bearing(self, degrees: float) -> float:
        return (degrees + self.turn_deg) % 360.0

    def east_north(self, east: float, north: float) -> tuple[float, float]:
        e, n = self.rotation @ np.array([east, north])
        return float(e), float(n)

    def move(self, msg) -> None:
        kind = msg.get_type()
        if kind == "ADSB_VEHICLE":
            msg.lat, msg.lon = self._degE7(msg.lat, msg.lon)
            msg.altitude += round(self.lift_m * 1000)
            msg.heading = round(self.bearing(msg.heading / 100.0) * 100) % 36000
        elif kind == "GLOBAL_POSITION_INT":
            msg.lat, msg.lon = self._degE7(msg.lat, msg.lon)
            msg.alt += round(self.lift_m * 1000)
            east, north = self.east_north(msg.vy / 100.0, msg.vx / 100.0)
            msg.vx, msg.vy = round(north * 100), round(east * 100)
            if msg.hdg != 65535:
                msg.hdg = round(self.bearing(msg.hdg / 100.0) * 100) % 36000
        elif kind == "OPEN_DRONE_ID_LOCATION":
            msg.latitude, msg.longitude = self._degE7(msg.latitude, msg.longitude)
            for field in ("altitude_barometric", "altitude_geodetic"):
                if getattr(msg, field) != UNKNOWN_ALTITUDE_M:
                    setattr(msg, field, getattr(msg, field) + self.lift_m)
            if msg.direction != UNKNOWN_DIRECTION_CDEG:
                msg.direction = round(self.bearing(msg.direction / 100.0) * 100) % 36000
        elif kind == "WIND":
            msg.direction = self.bearing(msg.direction)
        elif kind == "WIND_COV":
            east, north = self.east_north(msg.wind_y, msg.wind_x)
            msg.wind_x, msg.wind_y = north, east

    def _degE7(self, lat_e7: int, lon_e7: int) -> tuple[int, int]:
        lat, lon = self.position(lat_e7 / 1e7, lon_e7 / 1e7)
        return round(lat * 1e7), round(lon * 1e7)


def relocate_tlog(source: str | Path, target: str | Path, old: geo.Site, new: geo.Site) -> int:
    """Write `source`'s records, moved from site `old` to `new`, to `target`; returns the records written."""
    mover = _Mover(old, new)
    written = 0
    with TlogWriter(target) as out, open_source(str(source), Rejects()) as records:
        for time, msg in records:
            mover.move(msg)
            out.write(repack(msg), time)
            written += 1
    return written
