"""Airspace cells: every cell whose halo holds a report gets it, and the owner of a pair that can
lose separation within the lookahead holds both aircraft."""

from __future__ import annotations

import math

import numpy as np
import pytest

h3 = pytest.importorskip("h3")

from utm_predict import config  # noqa: E402
from utm_predict.cluster.cells import Cells, distance_to_cell_m, midpoint  # noqa: E402


def _offset(lat: float, lon: float, east_m: float, north_m: float) -> tuple[float, float]:
    return (lat + math.degrees(north_m / 6_371_008.8),
            lon + math.degrees(east_m / (6_371_008.8 * math.cos(math.radians(lat)))))


def test_the_default_halo_is_what_two_manned_aircraft_close_within_the_lookahead_plus_the_minimum():
    cfg = config.load()
    cells = Cells.from_config(cfg)
    assert cells.halo_m == pytest.approx(2 * 70 * 120 + cfg.separation.horizontal_m)
    uas_only = Cells.from_config(config.load(overrides=["cluster.max_speed_ms=10"]))
    assert uas_only.halo_m == pytest.approx(3010, abs=5)


def test_a_report_goes_to_every_cell_whose_halo_holds_it():
    cells = Cells.from_config(config.load())
    rng = np.random.default_rng(3)
    for lat, lon in zip(rng.uniform(-60, 60, 40), rng.uniform(-180, 180, 40)):
        listed = set(cells.of(lat, lon))
        assert cells.home(lat, lon) in listed
        nearby = h3.grid_disk(cells.home(lat, lon), 2)
        exact = {c for c in nearby if distance_to_cell_m(c, lat, lon) <= cells.halo_m}
        assert exact <= listed
        # A superset only by the fine cell's size (under a kilometre).
        assert all(distance_to_cell_m(c, lat, lon) <= cells.halo_m + 1000 for c in listed)


def test_the_owner_of_a_pair_that_can_conflict_holds_both_aircraft_with_half_a_halo_to_spare():
    cells = Cells.from_config(config.load())
    rng = np.random.default_rng(5)
    for _ in range(200):
        lat_a, lon_a = rng.uniform(-60, 60), rng.uniform(-180, 180)
        bearing, apart = rng.uniform(0, 2 * math.pi), rng.uniform(0, cells.halo_m)
        lat_b, lon_b = _offset(lat_a, lon_a, apart * math.sin(bearing), apart * math.cos(bearing))
        owner = cells.owner(lat_a, lon_a, lat_b, lon_b)
        for lat, lon in ((lat_a, lon_a), (lat_b, lon_b)):
            assert distance_to_cell_m(owner, lat, lon) <= cells.halo_m / 2 + 1
            assert owner in cells.of(lat, lon)


def test_the_midpoint_is_right_across_the_antimeridian():
    lat, lon = midpoint(10.0, 179.9, 10.0, -179.9)
    assert lat == pytest.approx(10.0, abs=1e-3) and abs(lon) == pytest.approx(180.0)
