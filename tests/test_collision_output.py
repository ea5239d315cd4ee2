"""Alerts as MAVLink COLLISION messages: fields, threat levels, and a replay and a live daemon sending them."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict import config, geo
from utm_predict.alerts import AlertEvent
from utm_predict.core import AircraftId
from utm_predict.mavlink import encode_adsb_vehicle
from utm_predict.mavlink.collision import CollisionSink

ROOT = Path(__file__).resolve().parents[1]
CFG = config.load()  # levels advisory, caution, warning
T0 = 1_767_225_600.0
PAIR = (AircraftId.adsb(0xA1B2C3), AircraftId.own_uav(12))


class BytesLink:
    def __init__(self) -> None:
        self.data = bytearray()
        self.closed = False

    def write(self, packet: bytes) -> None:
        self.data += packet

    def close(self) -> None:
        self.closed = True


def _event(kind: str, level: str, pair=PAIR) -> AlertEvent:
    return AlertEvent(T0, kind, level, pair, 0.8, 37.0, 30.0, 140.2, 12.5, "cv", False, "abcd1234",
                      ("light", "uav"))


def _sent(*events: AlertEvent) -> list:
    link = BytesLink()
    sink = CollisionSink(CFG.alert_levels, link)
    for event in events:
        sink.emit(event)
    return mavlink.MAVLink(None).parse_buffer(bytes(link.data))


def _drain(connection, wait_s: float) -> list:
    """COLLISION messages received until none has come for `wait_s`."""
    messages = []
    while (msg := connection.recv_match(type="COLLISION", blocking=True, timeout=wait_s)) is not None:
        messages.append(msg)
    return messages


def test_each_event_names_each_aircraft_of_the_pair_as_the_threat() -> None:
    link = BytesLink()
    sink = CollisionSink(CFG.alert_levels, link)
    for kind, level in (("raised", "advisory"), ("updated", "warning"), ("cleared", "warning")):
        sink.emit(_event(kind, level))
    sink.close()
    messages = mavlink.MAVLink(None).parse_buffer(bytes(link.data))
    assert link.closed and sink.sent == 6 and len(messages) == 6
    assert [(m.src, m.id) for m in messages[:2]] == [(mavlink.MAV_COLLISION_SRC_ADSB, 0xA1B2C3),
                                                     (mavlink.MAV_COLLISION_SRC_MAVLINK_GPS_GLOBAL_INT, 12)]
    assert [m.threat_level for m in messages] == [mavlink.MAV_COLLISION_THREAT_LEVEL_LOW] * 2 + [
        mavlink.MAV_COLLISION_THREAT_LEVEL_HIGH] * 2 + [mavlink.MAV_COLLISION_THREAT_LEVEL_NONE] * 2
    first = messages[0]
    assert first.action == mavlink.MAV_COLLISION_ACTION_REPORT
    assert (first.time_to_minimum_delta, first.altitude_minimum_delta) == (37.0, 12.5)
    assert first.horizontal_minimum_delta == pytest.approx(140.2, abs=1e-4)
    assert first.get_srcSystem() == 255


def test_a_loss_of_separation_is_the_highest_threat_and_its_clear_carries_no_left_over_figures() -> None:
    loss = AlertEvent(T0, "loss", "warning", PAIR, 1.0, 0.0, 0.0, 20.0, 3.0, "cv", True, "abcd1234",
                      ("light", "uav"))
    cleared = AlertEvent(T0 + 40, "cleared", "warning", PAIR, None, None, None, None, None, "cv",
                         False, "abcd1234", ("light", "uav"), "resolved")
    lost, _, clear, _ = _sent(loss, cleared)
    assert (lost.threat_level, lost.time_to_minimum_delta) == (mavlink.MAV_COLLISION_THREAT_LEVEL_HIGH, 0.0)
    assert clear.threat_level == mavlink.MAV_COLLISION_THREAT_LEVEL_NONE
    assert all(math.isnan(v) for v in (clear.time_to_minimum_delta, clear.altitude_minimum_delta,
                                       clear.horizontal_minimum_delta))
    # A loss is HIGH whatever the level names say: the event itself is the most severe.
    (low_named, _) = _sent(AlertEvent(T0, "loss", "advisory", PAIR, 1.0, 0.0, 0.0, 20.0, 3.0,
                                      "cv", True, "abcd1234", ("light", "uav")))
    assert low_named.threat_level == mavlink.MAV_COLLISION_THREAT_LEVEL_HIGH


def test_a_failing_link_is_counted_not_raised() -> None:
    class Broken(BytesLink):
        def write(self, packet: bytes) -> None:
            raise OSError("device gone")

    sink = CollisionSink(CFG.alert_levels, Broken())
    sink.emit(_event("raised", "caution"))
    assert sink.failed == 2 and sink.sent == 0


@pytest.mark.slow
def test_replay_sends_collision_for_every_alert_event(tmp_path: Path, free_port) -> None:
    port = free_port()
    receiver = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    alerts = tmp_path / "alerts.jsonl"
    try:
        result = subprocess.run(
            [sys.executable, "-m", "utm_predict.cli", "replay", str(ROOT / "replay_logs/encounter_7days4_g146.tlog"),
             "--alerts", str(alerts), "--set", "predictor=cv", "--set", "collision_output.enabled=true",
             "--set", f"collision_output.connect=udpout:127.0.0.1:{port}"],
            capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, result.stderr
        messages = _drain(receiver, wait_s=1.0)
    finally:
        receiver.close()
    events = [json.loads(line) for line in alerts.read_text().splitlines()]
    assert any(e["event"] == "raised" and e["aircraft"] == ["A5D0F6", "AB2B09"] for e in events)
    assert len(messages) == 2 * len(events)
    threat = {"advisory": mavlink.MAV_COLLISION_THREAT_LEVEL_LOW, "caution": mavlink.MAV_COLLISION_THREAT_LEVEL_LOW,
              "warning": mavlink.MAV_COLLISION_THREAT_LEVEL_HIGH}
    for event, sent in zip(events, zip(messages[0::2], messages[1::2])):
        assert [m.id for m in sent] == [int(a, 16) for a in event["aircraft"]]
        assert all(m.src == mavlink.MAV_COLLISION_SRC_ADSB for m in sent)
        expected = {"cleared": mavlink.MAV_COLLISION_THREAT_LEVEL_NONE,
                    "loss": mavlink.MAV_COLLISION_THREAT_LEVEL_HIGH}.get(event["event"], threat[event["level"]])
        assert all(m.threat_level == expected for m in sent)
        for field, figure, tolerance in (("time_to_minimum_delta", "time_to_los_s", 1e-6),
                                         ("horizontal_minimum_delta", "min_horizontal_m", 0.06)):
            value = getattr(sent[0], field)
            assert math.isnan(value) if event[figure] is None else value == pytest.approx(event[figure], abs=tolerance)


@pytest.mark.slow
def test_live_daemon_sends_collision_back_on_its_input_link(tmp_path: Path, free_port, live_daemon) -> None:
    frame = geo.LocalFrame(CFG.reference.lat, CFG.reference.lon, CFG.reference.elevation_m)
    port = free_port()
    daemon = live_daemon("--connect", f"udpin:127.0.0.1:{port}", "--alerts", str(tmp_path / "alerts.jsonl"),
                         "--set", "predictor=cv", "--set", "collision_output.enabled=true")
    link = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    received = []
    try:
        deadline = time.monotonic() + 60.0
        start = None
        while not received and time.monotonic() < deadline:
            start = start or time.monotonic()
            elapsed = time.monotonic() - start
            # Head-on at 1,000 m MSL from 3 km apart, closing at 100 m/s: an alert within seconds.
            for icao, east, heading in ((0xA1B2C3, -1500 + 50 * elapsed, 90.0), (0x4D2F10, 1500 - 50 * elapsed, 270.0)):
                lat, lon, alt = frame.to_wgs84(np.array([east, 0.0, 1000.0 - CFG.reference.elevation_m]))
                link.write(encode_adsb_vehicle(icao, float(lat), float(lon), float(alt), heading_deg=heading,
                                               speed_ms=50.0, climb_ms=0.0))
            received = _drain(link, wait_s=0.5)
            if elapsed > 25:  # they have passed: start the encounter again
                start = None
    finally:
        err = daemon.stop()
        link.close()
    assert daemon.returncode == 0, err
    assert received, f"no COLLISION message came back\n{err}"
    assert sorted(m.id for m in received[:2]) == [0x4D2F10, 0xA1B2C3]


def test_collision_names_twins_and_other_links_by_their_address_and_skips_remote_id() -> None:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from utm_predict.mavlink.collision import threat_of

    assert threat_of(AircraftId.adsb(0xA1B2C3).twin_of()) == (mavlink.MAV_COLLISION_SRC_ADSB, 0xA1B2C3)
    assert threat_of(AircraftId.own_uav(7, link=1)) == (mavlink.MAV_COLLISION_SRC_MAVLINK_GPS_GLOBAL_INT, 7)
    assert threat_of(AircraftId.remote_id("1596F350457AB")) is None


def test_an_alert_between_a_remote_id_uav_and_adsb_traffic_sends_the_one_collision_it_can() -> None:
    import io

    from utm_predict.alerts import AlertEvent
    from utm_predict.mavlink.collision import CollisionSink

    out = io.BytesIO()
    sink = CollisionSink(config.load().alert_levels, out, close_link=False)
    pair = (AircraftId.adsb(0xA1B2C3), AircraftId.remote_id("1596F350457AB"))
    sink.emit(AlertEvent(0.0, "raised", "caution", pair, 0.5, 20.0, 15.0, 60.0, 10.0, "cv", False, "abc",
                         ("light", "uav")))
    assert sink.sent == 1 and sink.unnamed == 1 and len(out.getvalue()) > 0
