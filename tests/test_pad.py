"""A UAV on its pad under a departure, through the daemon on real MAVLink messages (airspace rules 2 and 3).

A Cessna-like departure (ADS-B, emitter "light") rolls from the KBTP runway 08
threshold, lifts off after 300 m and climbs out at 33 m/s and 500 ft/min
over a UAV pad on the extended centreline 200 m past the runway end. It is
inside the manned minima (2000 ft / 250 ft) of anything airborne on the pad
from 51 s to 57 s into the scene. The UAV on the pad reports
GLOBAL_POSITION_INT and, as each case needs, HEARTBEAT and EXTENDED_SYS_STATE.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from uas_scenes import CFG, FRAME, T0, Scene
from utm_predict.airspace import AirspaceRules
from utm_predict.daemon import Daemon
from utm_predict.mavlink import (Decoder, encode_extended_sys_state, encode_global_position_int,
                                 encode_heartbeat)
from utm_predict.offline import alert_quality
from utm_predict.predict.registry import load_predictor
from utm_predict.rejects import Rejects

SECONDS = 90
ALONG = np.array([math.sin(math.radians(CFG.reference.runway_heading_deg)),
                  math.cos(math.radians(CFG.reference.runway_heading_deg)), 0.0])
RUNWAY_M = 1460.0  # KBTP 08 threshold to 26 threshold
PAD = ALONG * (RUNWAY_M + 200.0)
ROLL_START_S, ROLL_M, LIFT_OFF_MS, CLIMB_MS = 10.0, 300.0, 33.0, 2.54
DEPARTURE = 0xA0C172
ON_GROUND, IN_AIR = mavlink.MAV_LANDED_STATE_ON_GROUND, mavlink.MAV_LANDED_STATE_IN_AIR


@pytest.fixture(scope="module")
def gmrnet():
    return load_predictor("gmrnet")


def _departure(t: float) -> tuple[np.ndarray, np.ndarray]:
    """ENU position and velocity of the departure `t` s into the scene."""
    accel = LIFT_OFF_MS ** 2 / (2 * ROLL_M)
    rolling = t - ROLL_START_S
    if rolling < LIFT_OFF_MS / accel:
        return ALONG * accel * rolling ** 2 / 2, ALONG * accel * rolling
    climbing = rolling - LIFT_OFF_MS / accel
    up = np.array([0.0, 0.0, 1.0])
    return (ALONG * (ROLL_M + LIFT_OFF_MS * climbing) + up * CLIMB_MS * climbing,
            ALONG * LIFT_OFF_MS + up * CLIMB_MS)


def _scene(uav_height, *, armed=None, landed=None, link: int = 0) -> Scene:
    """The departure and UAV sys1 on `link` at the pad, `uav_height(t)` m up (0: on it), its autopilot
    sending HEARTBEAT armed or not as `armed(t)` says (None: none) and EXTENDED_SYS_STATE's `landed(t)`
    (None: none), once a second."""
    scene = Scene()
    for t in range(SECONDS):
        if t >= ROLL_START_S:
            position, velocity = _departure(t + 0.5)
            scene.adsb(DEPARTURE, t + 0.5, position, velocity, mavlink.ADSB_EMITTER_TYPE_LIGHT)
        height, climb = uav_height(t), uav_height(t + 1) - uav_height(t)
        lat, lon, alt = FRAME.to_wgs84(PAD + [0.0, 0.0, height])
        scene.records.append((T0 + t, encode_global_position_int(
            1, float(lat), float(lon), float(alt), (0.0, 0.0, climb), relative_alt_m=height, time_boot_s=t), link))
        if armed is not None and armed(t) is not None:
            scene.records.append((T0 + t + 0.01, encode_heartbeat(1, armed=armed(t)), link))
        if landed is not None:
            scene.records.append((T0 + t + 0.02, encode_extended_sys_state(1, landed(t)), link))
    return scene


def _on_pad(t: float) -> float:
    return 0.0


def _finish(daemon: Daemon, events: list, scene: Scene, tmp_path) -> tuple[list, alert_quality.AlertScore]:
    """The raised events, and the run scored against the scene's own recording."""
    daemon.finish()
    raised = [e for e in events if e.event == "raised"]
    return raised, alert_quality.score(CFG, events, scene.write(tmp_path / "scene.tlog"))


def _parked(daemon: Daemon) -> dict[str, bool]:
    snapshot = daemon.tracks.snapshot(daemon.now)
    return dict(zip(map(str, snapshot.ids), snapshot.airspace.parked.tolist()))


@pytest.mark.parametrize("landed", [lambda t: ON_GROUND, None], ids=["landed", "no-landed-state"])
def test_a_departure_over_a_disarmed_uav_on_its_pad_raises_nothing(gmrnet, tmp_path, landed) -> None:
    scene = _scene(_on_pad, armed=lambda t: False, landed=landed)
    daemon, events = scene.replay(gmrnet)
    assert _parked(daemon) == {"A0C172": False, "sys1": True}
    _, result = _finish(daemon, events, scene, tmp_path)
    assert events == [] and result.episodes == ()  # the scorer parks it too


def test_a_uav_on_its_pad_whose_armed_state_is_unknown_is_still_judged(gmrnet, tmp_path) -> None:
    """No HEARTBEAT: low and still, it is on the ground, but nothing says it cannot leave."""
    scene = _scene(_on_pad)
    daemon, events = scene.replay(gmrnet)
    raised, result = _finish(daemon, events, scene, tmp_path)
    assert [tuple(map(str, e.aircraft)) for e in raised] == [("A0C172", "sys1")]
    (episode,) = result.episodes
    assert result.detected == 1 and episode.lead_time_s > 0


def _takes_off(at_s: float):
    """On the pad, then up at 2 m/s to 30 m from `at_s`."""
    return lambda t: min(max(0.0, 2.0 * (t - at_s)), 30.0)


def test_a_uav_arming_and_climbing_as_the_departure_comes_is_alerted_before_the_loss(gmrnet, tmp_path) -> None:
    arm_s, climb_s = 25, 28
    scene = _scene(_takes_off(climb_s), armed=lambda t: t >= arm_s,
                   landed=lambda t: ON_GROUND if t < climb_s else IN_AIR)
    daemon, events = scene.replay(gmrnet)
    raised, result = _finish(daemon, events, scene, tmp_path)
    (alert,) = raised
    assert tuple(map(str, alert.aircraft)) == ("A0C172", "sys1")
    (episode,) = result.episodes
    # Parked until it armed; alerted before the first second of the loss of separation.
    assert T0 + arm_s < alert.time < episode.start and episode.raised_at == alert.time


def test_a_uav_armed_on_its_pad_counts_as_airborne_where_it_stands(gmrnet, tmp_path) -> None:
    """Armed, still on the ground by its landed state and height: it may leave the pad any second."""
    scene = _scene(_on_pad, armed=lambda t: True, landed=lambda t: ON_GROUND)
    daemon, events = scene.replay(gmrnet)
    snapshot = daemon.tracks.snapshot(daemon.now)
    assert dict(zip(map(str, snapshot.ids), snapshot.airspace.on_ground.tolist())) == {"A0C172": False, "sys1": False}
    raised, result = _finish(daemon, events, scene, tmp_path)
    (alert,) = raised
    (episode,) = result.episodes
    assert alert.time < episode.start and result.detected == 1


def test_a_stale_disarmed_heartbeat_does_not_keep_a_uav_that_takes_off_parked(gmrnet, tmp_path) -> None:
    """Its heartbeats stop at 20 s; it takes off at 30 s: nothing its link says holds it on the pad."""
    scene = _scene(_takes_off(30), armed=lambda t: False if t < 20 else None)
    daemon, events = scene.replay(gmrnet)
    raised, result = _finish(daemon, events, scene, tmp_path)
    (alert,) = raised
    (episode,) = result.episodes
    assert alert.time < episode.start and result.detected == 1


def test_a_heartbeat_from_another_link_or_component_parks_nobody(gmrnet, tmp_path) -> None:
    """sys1 on link 0 sends no HEARTBEAT. A forger sends disarmed HEARTBEATs and ON_GROUND landed states
    as system 1 on link 1, and as component 2 of system 1 on link 0, just before each of sys1's reports."""
    scene = _scene(_on_pad)
    for t in range(SECONDS):
        for link, component in ((1, 1), (0, 2)):
            scene.records.append((T0 + t - 0.02, encode_heartbeat(1, armed=False, component_id=component), link))
            scene.records.append((T0 + t - 0.01, encode_extended_sys_state(1, ON_GROUND, component_id=component),
                                  link))
    daemon, events = scene.replay(gmrnet)
    assert _parked(daemon) == {"A0C172": False, "sys1": False}
    raised, _ = _finish(daemon, events, scene, tmp_path)
    assert [tuple(map(str, e.aircraft)) for e in raised] == [("A0C172", "sys1")]


HEARTBEATS = {"no HEARTBEAT": None, "armed": True, "disarmed": False}
LANDED_STATES = {"no EXTENDED_SYS_STATE": None, "undefined": mavlink.MAV_LANDED_STATE_UNDEFINED,
                 "on ground": ON_GROUND, "in air": IN_AIR, "takeoff": mavlink.MAV_LANDED_STATE_TAKEOFF,
                 "landing": mavlink.MAV_LANDED_STATE_LANDING}


@pytest.mark.parametrize("landed", LANDED_STATES)
@pytest.mark.parametrize("heartbeat", HEARTBEATS)
def test_what_a_uavs_link_makes_of_it_on_its_pad(heartbeat: str, landed: str) -> None:
    """Rule 2 for each HEARTBEAT and landed state of a UAV sitting still on its pad."""
    decoder, parser = Decoder(FRAME, Rejects()), mavlink.MAVLink(None)
    packets = []
    if HEARTBEATS[heartbeat] is not None:
        packets.append(encode_heartbeat(1, armed=HEARTBEATS[heartbeat]))
    if LANDED_STATES[landed] is not None:
        packets.append(encode_extended_sys_state(1, LANDED_STATES[landed]))
    lat, lon, alt = FRAME.to_wgs84(PAD)
    packets.append(encode_global_position_int(1, float(lat), float(lon), float(alt)))
    for packet in packets:
        (msg,) = parser.parse_buffer(packet)
        obs = decoder.decode(msg, T0)
    state = AirspaceRules.from_config(CFG).state([obs.aircraft_class], [0.0], [0.0], [obs.reported_on_ground],
                                                 [obs.height_above_takeoff_m], [obs.parked], [obs.armed])
    verdict = {(False, False): "airborne", (True, False): "on the ground", (True, True): "parked"}[
        (bool(state.on_ground[0]), bool(state.parked[0]))]
    if heartbeat == "armed":
        assert verdict == "airborne"
    elif heartbeat == "disarmed" and landed in ("no EXTENDED_SYS_STATE", "undefined", "on ground"):
        assert verdict == "parked"
    else:  # nothing known of its armed state, or disarmed in the air: low and still, judged against all
        assert verdict == "on the ground"
