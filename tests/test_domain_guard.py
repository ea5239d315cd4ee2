"""The daemon's model adapter: frames, the trusted domain of the shipped model, and its fallback."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict import config, geo
from utm_predict.daemon import Daemon
from utm_predict.predict.base import PastBatch
from utm_predict.predict.cv import ConstantVelocityPredictor
from utm_predict.core import AircraftClass
from utm_predict.predict.domain import TRAJAIR_KBTP, GuardedPredictor
from utm_predict.predict.registry import load_predictor

CFG = config.load()


@pytest.fixture(scope="module")
def gmrnet():
    return load_predictor("gmrnet")


def _straight_past(start_km, velocity_km_s) -> np.ndarray:
    t = np.arange(11)[:, None]
    return np.asarray(start_km, float) + t * np.asarray(velocity_km_s, float)


def test_wgs84_to_model_frame_and_back_within_a_metre() -> None:
    local = geo.LocalFrame(CFG.reference.lat, CFG.reference.lon, CFG.reference.elevation_m)
    frame_map = geo.FrameMap.between(local, geo.KBTP_RUNWAY_FRAME)
    rng = np.random.default_rng(1)
    lat = CFG.reference.lat + rng.uniform(-0.06, 0.06, 200)
    lon = CFG.reference.lon + rng.uniform(-0.08, 0.08, 200)
    alt = rng.uniform(300, 1800, 200)
    model_km = frame_map.to_model(local.to_enu(lat, lon, alt))
    # The model frame is the TrajAir runway frame itself, computed from WGS84 directly.
    assert np.abs(model_km - geo.KBTP_RUNWAY_FRAME.from_wgs84(lat, lon, alt)).max() * 1000 < 1.0
    back_lat, back_lon, back_alt = local.to_wgs84(frame_map.to_enu(model_km))
    east_err, north_err, _ = np.asarray(local.to_enu(back_lat, back_lon, back_alt) - local.to_enu(lat, lon, alt)).T
    assert np.hypot(east_err, north_err).max() < 1.0 and np.abs(back_alt - alt).max() < 1e-6


def test_domain_is_kbtp_within_its_radius_and_below_6000_ft() -> None:
    inside = _straight_past([1.0, 0.5, 0.65], [0.04, 0, 0])
    far = _straight_past([7.0, 0.0, 0.65], [0.04, 0, 0])
    high = _straight_past([1.0, 0.5, 1.95], [0.04, 0, 0])
    no_altitude = _straight_past([1.0, 0.5, 0.0], [0.04, 0, 0])
    leaving = _straight_past([5.5, 0.0, 0.65], [0.05, 0, 0])  # crosses the edge during its past
    light = [AircraftClass.LIGHT] * 5
    assert TRAJAIR_KBTP.contains(np.stack([inside, far, high, no_altitude, leaving]), light).tolist() == \
        [True, False, False, False, False]


def test_the_model_predicts_only_the_manned_fixed_wing_traffic_it_learnt() -> None:
    inside = _straight_past([1.0, 0.5, 0.65], [0.04, 0, 0])
    classes = list(AircraftClass)
    known = TRAJAIR_KBTP.contains(np.stack([inside] * len(classes)), classes)
    assert {c for c, k in zip(classes, known) if k} == {
        AircraftClass.LIGHT, AircraftClass.SMALL, AircraftClass.LARGE, AircraftClass.UNKNOWN}


def test_guard_predicts_with_the_model_only_inside_its_domain_with_full_history(gmrnet) -> None:
    pasts = np.stack([
        _straight_past([1.0, 0.5, 0.65], [0.04, 0, 0]),   # inside, complete
        _straight_past([-1.0, -0.8, 0.62], [0, 0.04, 0]),  # inside, history has a gap
        _straight_past([9.0, 3.0, 0.9], [-0.05, 0, 0]),    # outside the trained area
        _straight_past([1.0, -0.5, 0.45], [0.01, 0, 0]),   # inside, but a UAV
        _straight_past([0.5, 0.5, 0.5], [0.02, 0, 0]),     # inside, but a helicopter
    ])
    batch = PastBatch.single_scene(pasts)
    complete = np.array([True, False, True, True, True])
    classes = [AircraftClass.LIGHT, AircraftClass.UNKNOWN, AircraftClass.LIGHT, AircraftClass.UAV,
               AircraftClass.ROTORCRAFT]
    samples, used = GuardedPredictor(gmrnet, TRAJAIR_KBTP).predict(batch, complete, classes, 5,
                                                                   np.random.default_rng(0))
    assert used == ["gmrnet", "cv", "cv", "cv", "cv"]
    assert samples.shape == (5, 5, 120, 3)
    straight = ConstantVelocityPredictor().predict(PastBatch.single_scene(pasts[1:]), 5)
    np.testing.assert_array_equal(samples[1:], straight)
    # The model's samples differ from each other (it is a distribution) and stay near the aircraft.
    assert np.ptp(samples[0, :, -1], axis=0).max() > 0
    assert np.linalg.norm(samples[0, :, 0] - pasts[0, -1], axis=1).max() < 0.3


def test_a_reference_at_another_airfield_runs_on_constant_velocity(gmrnet, caplog) -> None:
    heathrow = config.load(overrides=["reference.lat=51.4700", "reference.lon=-0.4543", "reference.elevation_m=25"])
    with caplog.at_level(logging.WARNING, logger="utm_predict.cycle"):
        daemon = Daemon(heathrow, gmrnet, sinks=[])
    assert daemon.cycle.predictor.name == "cv" and daemon.cycle.n_samples == 1
    assert any("trained at another site" in r.getMessage() and "51.470000" in r.getMessage() for r in caplog.records)
    at_kbtp = Daemon(CFG, gmrnet, sinks=[])
    assert at_kbtp.cycle.predictor.name == "gmrnet" and at_kbtp.cycle.n_samples == CFG.samples


def test_wind_messages_set_the_wind_along_the_model_axes() -> None:
    daemon = Daemon(CFG, ConstantVelocityPredictor(), sinks=[])
    assert np.allclose(daemon.cycle.frame_map.velocity_to_model(daemon.ingest.wind_ms), 0.0)
    # ArduPilot WIND: from the runway 26 end's direction (251.9° true), so it blows along +x.
    wind = mavlink.MAVLink_wind_message(direction=251.9, speed=8.0, speed_z=0.0)
    daemon.handle(1_767_225_600.0, wind)
    np.testing.assert_allclose(daemon.cycle.frame_map.velocity_to_model(daemon.ingest.wind_ms), [8.0, 0.0], atol=0.05)
    # WIND_COV: the air's NED velocity, 5 m/s towards the north.
    cov = mavlink.MAVLink_wind_cov_message(0, 5.0, 0.0, 0.0, 0, 0, 0, 0, 0)
    daemon.handle(1_767_225_601.0, cov)
    b = np.radians(geo.KBTP_RUNWAY_FRAME.bearing_deg)
    np.testing.assert_allclose(daemon.cycle.frame_map.velocity_to_model(daemon.ingest.wind_ms), [5.0 * np.cos(b), 5.0 * np.sin(b)], atol=0.05)
    daemon.handle(1_767_225_602.0, mavlink.MAVLink_wind_message(direction=0.0, speed=float("nan"), speed_z=0.0))
    assert daemon.rejects.counts["wind_out_of_range"] == 1


def test_aircraft_far_apart_are_separate_scenes_and_a_terminal_area_is_one() -> None:
    from utm_predict.cycle import scenes

    kbtp = np.array([[0.0, 0.0, 0.6], [5.0, 3.0, 0.7], [-4.0, -2.0, 0.5], [9.0, 6.0, 0.9]])  # a chain, 5-6 km links
    elsewhere = kbtp + [40.0, 0.0, 0.0]
    ids = scenes(np.vstack([kbtp, elsewhere]))
    assert len(set(ids[:4])) == 1 and len(set(ids[4:])) == 1 and ids[0] != ids[4]
