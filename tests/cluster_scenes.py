"""Traffic over several airspace cells, for the cluster's tests: `python tests/cluster_scenes.py FILE`.

Four copies of a busy field 60 km apart, each in its own H3 cell with a head-on pair of light
aircraft and a head-on pair of UAVs, started at different times; a pair converging across the
boundary between two cells, whose midpoint crosses it while they are in conflict; and a transit
flight from one cell into the next field, head-on with a departure there.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from uas_scenes import FRAME, Scene
from utm_predict import config
from utm_predict.cluster.cells import Cells

FIELDS_KM = ((0.0, 0.0), (60.0, 0.0), (0.0, 60.0), (-60.0, 30.0))
LIGHT = mavlink.ADSB_EMITTER_TYPE_LIGHT
SECONDS = 240


def boundary_east_m(cells: Cells, north_m: float, from_m: float, to_m: float) -> float:
    """Where, going east along `north_m`, the home cell first changes (to a metre)."""
    def home(east: float) -> str:
        lat, lon, _ = FRAME.to_wgs84(np.array([east, north_m, 0.0]))
        return cells.home(float(lat), float(lon))
    start = home(from_m)
    lo, hi = from_m, to_m
    if home(hi) == start:
        raise ValueError("no cell boundary on that stretch")
    while hi - lo > 1.0:
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if home(mid) == start else (lo, mid)
    return hi


def spread_crossing(seconds: int = SECONDS) -> Scene:
    scene = Scene()
    cells = Cells.from_config(config.load())
    icao, system_id = 0xA00001, 1
    for k, (east_km, north_km) in enumerate(FIELDS_KM):
        centre = np.array([east_km * 1000, north_km * 1000, 0.0])
        start = 20 * k  # the fields' conflicts come at different seconds
        for t in range(seconds):
            if t >= start:
                s = t - start
                # Light aircraft head-on at 600 m and 50 m/s, 4 km apart: separation lost after 34 s.
                scene.adsb(icao, t + 0.1, centre + [-2000 + 50 * s, 300, 600], [50, 0, 0], LIGHT)
                scene.adsb(icao + 1, t + 0.3, centre + [2000 - 50 * s, 300, 600], [-50, 0, 0], LIGHT)
                # UAVs head-on at 40 m and 10 m/s, 1 km apart.
                scene.uav(system_id, t + 0.5, centre + [-500 + 10 * s, -800, 40], [10, 0, 0])
                scene.uav(system_id + 1, t + 0.7, centre + [500 - 10 * s, -800 + 15, 40], [-10, 0, 0])
        icao, system_id = icao + 2, system_id + 2
    # Eastbound at 60 m/s, 2 km apart and closing 20 m/s: separation is lost at about 70 s, where
    # their midpoint crosses the boundary between the first two fields' cells.
    crossing_north_m = 20_000.0
    boundary_m = boundary_east_m(cells, crossing_north_m, 10_000.0, 55_000.0)
    for t in range(seconds):
        east = boundary_m - 60 * 70 + 60 * t
        lateral = 1000 - 10 * t
        scene.adsb(0xB00001, t + 0.2, [east, crossing_north_m + lateral, 900], [60, -10, 0], LIGHT)
        scene.adsb(0xB00002, t + 0.4, [east, crossing_north_m - lateral, 900], [60, 10, 0], LIGHT)
    # A transit from 15 km west of the second field, head-on with a departure from it at about 180 s.
    for t in range(seconds):
        scene.adsb(0xC00001, t + 0.6, [45_000 + 70 * t, 1500, 1200], [70, 0, 0], LIGHT)
        scene.adsb(0xC00002, t + 0.8, [45_000 + 70 * 180 + 50 * 180 - 50 * t, 1500, 1200], [-50, 0, 0], LIGHT)
    return scene


if __name__ == "__main__":
    spread_crossing().write(Path(sys.argv[1]))
