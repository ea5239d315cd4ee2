"""No field value stops the daemon: every message type the decoder reads, with its numeric fields set
to NaN, ±inf, the wire type's extremes and random bits, as real MAVLink 2 packets with valid CRCs.

Sent live over loopback UDP into one `utm-predict run`, and written into tlogs for `utm-predict replay`,
alongside a real head-on pair of ADS-B aircraft at 1 Hz. The daemon keeps running (live: until SIGTERM,
then exits 0), counts the hostile input by reason (none as an internal error: every field is checked
before any arithmetic), and still alerts the pair before its loss of separation (in a replay: at the
same second as without the hostile packets).
"""

from __future__ import annotations

import itertools
import json
import math
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict import config, geo
from utm_predict.mavlink import TlogWriter

CFG = config.load()
FRAME = geo.LocalFrame(CFG.reference.lat, CFG.reference.lon, CFG.reference.elevation_m)
T0 = 1_767_225_600.0
DEADLINE_S = 60.0

# The real pair: head-on on one east-west line at 1,000 m MSL, closing at 2 × 50 m/s, from system 1.
PAIR = ((0xA1B2C3, -1500.0, 90.0), (0x4D2F10, 1500.0, 270.0))  # ICAO, start east (m), heading
PAIR_IDS = ["4D2F10", "A1B2C3"]
PAIR_SYSTEM = 1
SPEED_MS = 50.0
LOS_S = (3000.0 - CFG.separation.horizontal_m) / (2 * SPEED_MS)
ADSB_VALID = (mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE
              | mavlink.ADSB_FLAGS_VALID_HEADING | mavlink.ADSB_FLAGS_VALID_VELOCITY)

FLOAT32_MAX = 3.4028234663852886e38
FLOAT32_TINY = 1.401298464324817e-45  # the smallest subnormal
FLOAT32_MIN_NORMAL = 1.1754943508222875e-38
SPECIAL_FLOATS = (math.nan, math.inf, -math.inf, FLOAT32_MAX, -FLOAT32_MAX, FLOAT32_TINY, -FLOAT32_TINY,
                  FLOAT32_MIN_NORMAL)


def _position(east: float, north: float, alt_msl_m: float) -> tuple[int, int, int]:
    """(lat degE7, lon degE7, altitude mm MSL) of a point of the local frame."""
    lat, lon, _ = FRAME.to_wgs84(np.array([east, north, 0.0]))
    return int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)), int(round(alt_msl_m * 1000))


def _pair_packets(elapsed_s: float) -> list[bytes]:
    packer = mavlink.MAVLink(None, srcSystem=PAIR_SYSTEM, srcComponent=1)
    packets = []
    for icao, start_east, heading in PAIR:
        east = start_east + (SPEED_MS if heading == 90.0 else -SPEED_MS) * elapsed_s
        lat, lon, alt = _position(east, 0.0, 1000.0)
        msg = mavlink.MAVLink_adsb_vehicle_message(icao, lat, lon, mavlink.ADSB_ALTITUDE_TYPE_PRESSURE_QNH, alt,
                                                   int(heading * 100), int(SPEED_MS * 100), 0, b"PAIR",
                                                   mavlink.ADSB_EMITTER_TYPE_LIGHT, 1, ADSB_VALID, 1200)
        packets.append(bytes(msg.pack(packer)))
    return packets


# A valid message of each type the decoder reads, well away from the pair: the start of every hostile one.
_LAT_N, _LON_N, _ = _position(0.0, 6000.0, 0.0)
_LAT_S, _LON_S, _ = _position(0.0, -6000.0, 0.0)
_LAT_W, _LON_W, _ = _position(-6000.0, 0.0, 0.0)
_MAC = [0x0A, 0x0B, 0x0C, 0x0D, 0x0E, 0x0F] + [0] * 14
_ELEVATION = CFG.reference.elevation_m
BASELINES = {
    mavlink.MAVLink_adsb_vehicle_message: dict(
        ICAO_address=0x0BAD01, lat=_LAT_N, lon=_LON_N, altitude_type=mavlink.ADSB_ALTITUDE_TYPE_PRESSURE_QNH,
        altitude=2_000_000, heading=9000, hor_velocity=3000, ver_velocity=0, callsign=b"HOSTILE",
        emitter_type=mavlink.ADSB_EMITTER_TYPE_LIGHT, tslc=1, flags=ADSB_VALID, squawk=1200),
    mavlink.MAVLink_global_position_int_message: dict(
        time_boot_ms=10_000, lat=_LAT_S, lon=_LON_S, alt=int((_ELEVATION + 100.0) * 1000), relative_alt=100_000,
        vx=500, vy=0, vz=0, hdg=0),
    mavlink.MAVLink_heartbeat_message: dict(
        type=mavlink.MAV_TYPE_QUADROTOR, autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode=mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode=0,
        system_status=mavlink.MAV_STATE_ACTIVE, mavlink_version=3),
    mavlink.MAVLink_extended_sys_state_message: dict(vtol_state=0, landed_state=mavlink.MAV_LANDED_STATE_IN_AIR),
    mavlink.MAVLink_wind_message: dict(direction=90.0, speed=5.0, speed_z=0.0),
    mavlink.MAVLink_wind_cov_message: dict(
        time_usec=10_000_000, wind_x=3.0, wind_y=4.0, wind_z=0.0, var_horiz=1.0, var_vert=1.0, wind_alt=400.0,
        horiz_accuracy=1.0, vert_accuracy=1.0),
    mavlink.MAVLink_open_drone_id_basic_id_message: dict(
        target_system=0, target_component=0, id_or_mac=_MAC, id_type=mavlink.MAV_ODID_ID_TYPE_SERIAL_NUMBER,
        ua_type=mavlink.MAV_ODID_UA_TYPE_HELICOPTER_OR_MULTIROTOR, uas_id=list(b"1581F5FKD229400HX".ljust(20, b"\0"))),
    mavlink.MAVLink_open_drone_id_location_message: dict(
        target_system=0, target_component=0, id_or_mac=_MAC, status=mavlink.MAV_ODID_STATUS_AIRBORNE,
        direction=9000, speed_horizontal=1000, speed_vertical=0, latitude=_LAT_W, longitude=_LON_W,
        altitude_barometric=_ELEVATION + 60.0, altitude_geodetic=_ELEVATION + 60.0 + CFG.reference.geoid_height_m,
        height_reference=mavlink.MAV_ODID_HEIGHT_REF_OVER_TAKEOFF, height=60.0, horizontal_accuracy=10,
        vertical_accuracy=4, barometer_accuracy=4, speed_accuracy=3, timestamp=100.0, timestamp_accuracy=0),
}
MESSAGE_TYPES = {cls.msgname for cls in BASELINES}
# Senders other than the pair's (its rate cap is its own). The hostile UAV's position, heartbeat and
# landed state come from one system, so they are one UAV's, not many UAVs at one spot alerting against
# each other; the Remote ID basic ids and locations from one, so a location may find its id.
SENDER = {mavlink.MAVLink_adsb_vehicle_message: 2, mavlink.MAVLink_global_position_int_message: 3,
          mavlink.MAVLink_heartbeat_message: 3, mavlink.MAVLink_extended_sys_state_message: 3,
          mavlink.MAVLink_wind_message: 4, mavlink.MAVLink_wind_cov_message: 4,
          mavlink.MAVLink_open_drone_id_basic_id_message: 5, mavlink.MAVLink_open_drone_id_location_message: 5}

# Each is certain to come from one of the single-field packets below (a latitude of ±214.7°, ICAO 2³²−1, …).
EXPECTED_REASONS = {"adsb_icao_out_of_range", "adsb_icao_zero", "latitude_out_of_range", "longitude_out_of_range",
                    "altitude_out_of_range", "wind_out_of_range", "remote_id_non_finite_value",
                    "remote_id_latitude_out_of_range", "remote_id_id_type_unknown"}


def _fields(cls) -> list[tuple[str, str, int]]:
    """(name, wire type, array length or 0) of each field."""
    return [(name, cls.fieldtypes[cls.fieldnames.index(name)], length)
            for name, length in zip(cls.ordered_fieldnames, cls.array_lengths)]


def _int_range(kind: str) -> tuple[int, int]:
    bits = int(kind.removeprefix("u").removeprefix("int").removesuffix("_t"))
    return (0, 2**bits - 1) if kind.startswith("u") else (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1)


def _specials(kind: str) -> tuple:
    if kind == "float":
        return SPECIAL_FLOATS
    lo, hi = _int_range(kind)
    return (lo, hi) if lo == 0 else (lo, hi, -1)


def _float32(bits: int) -> float:
    return struct.unpack("<f", struct.pack("<I", bits))[0]


def _hostile(kind: str, length: int):
    """A field's hostile values: the specials of its wire type, or any of its bit patterns."""
    if kind == "char":
        return st.binary(max_size=length)
    bits = st.integers(0, 2**32 - 1).map(_float32) if kind == "float" else st.integers(*_int_range(kind))
    scalar = st.one_of(st.sampled_from(_specials(kind)), bits)
    return st.lists(scalar, min_size=length, max_size=length) if length else scalar


def _packet(cls, fields: dict) -> bytes:
    packer = mavlink.MAVLink(None, srcSystem=SENDER[cls], srcComponent=1)
    return bytes(cls(**fields).pack(packer))


def single_field_packets() -> list[bytes]:
    """Each baseline as is (the Remote ID basic id before the locations that need it), then once per
    numeric field and special value of its type, with only that field changed."""
    packets = [_packet(cls, fields) for cls, fields in BASELINES.items()]
    for cls, base in BASELINES.items():
        for name, kind, length in _fields(cls):
            if kind == "char":
                continue
            for value in _specials(kind):
                packets.append(_packet(cls, {**base, name: [value] * length if length else value}))
    return packets


@st.composite
def hostile_packet(draw) -> bytes:
    """One message of any type read, with every numeric field hostile or (at random) some kept valid."""
    cls = draw(st.sampled_from(list(BASELINES)))
    every_field = draw(st.booleans())
    fields = {}
    for name, kind, length in _fields(cls):
        hostile = _hostile(kind, length)
        fields[name] = draw(hostile if every_field else st.one_of(st.just(BASELINES[cls][name]), hostile))
    return _packet(cls, fields)


# One daemon (or one tlog) takes many examples; a failure is reported as generated, not shrunk:
# shrinking would restart the daemon hundreds of times.
ONE_RUN = dict(deadline=None, phases=(Phase.explicit, Phase.generate), database=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _summary(text: str) -> tuple[dict[str, int], dict[str, int]]:
    """(messages read by type, rejects by reason) from the summary a replay prints and a live stop logs."""
    assert "messages read:" in text, f"no summary in\n{text[-3000:]}"
    text = text[text.rindex("messages read:"):]
    read = re.match(r"messages read: \d+ \((.*)\)", text)
    messages = {kind: int(n) for kind, n in (item.rsplit(" ", 1) for item in read.group(1).split(", "))}
    rejected = re.search(r"rejected: \d+((?:\n  [^\n]+: \d+)*)", text)
    return messages, {reason: int(n) for reason, n in re.findall(r"\n  ([^\n]+): (\d+)", rejected.group(1))}


def _check_counted(messages: dict[str, int], rejects: dict[str, int], output: str) -> None:
    assert MESSAGE_TYPES <= messages.keys(), messages
    assert EXPECTED_REASONS <= rejects.keys(), rejects
    assert "internal error" not in rejects, output[-5000:]


def _pair_raises(alerts: Path) -> list[dict]:
    """The pair's raised events so far; a line still being written is not read yet."""
    lines = alerts.read_text().split("\n")[:-1] if alerts.exists() else []
    records = [json.loads(line) for line in lines]
    return [r for r in records if r["event"] == "raised" and r["aircraft"] == PAIR_IDS]


def _wait_for(condition, what: str, process: subprocess.Popen) -> None:
    deadline = time.monotonic() + DEADLINE_S
    while not condition():
        assert process.poll() is None, f"utm-predict exited with {process.returncode} before {what}"
        assert time.monotonic() < deadline, f"no {what} within {DEADLINE_S:.0f} s"
        time.sleep(0.05)


def _messages_handled(port: int) -> int:
    """The daemon's count of messages read, from its /metrics."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as response:
            text = response.read().decode()
    except OSError:
        return -1
    return int(sum(float(v) for v in re.findall(r"^utm_predict_messages_total\{[^}]*\} (\S+)$", text, re.M)))


class _Sender:
    """Sends datagrams to the daemon, hostile ones paced well under its rate caps and throughput."""

    HOSTILE_PER_S = 250.0

    def __init__(self, port: int) -> None:
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.address = ("127.0.0.1", port)
        self.lock = threading.Lock()
        self.sent = self.hostile = 0
        self.started = time.monotonic()

    def send(self, packet: bytes) -> None:
        with self.lock:
            self.socket.sendto(packet, self.address)
            self.sent += 1

    def send_hostile(self, packet: bytes) -> None:
        self.send(packet)
        self.hostile += 1
        ahead = self.hostile / self.HOSTILE_PER_S - (time.monotonic() - self.started)
        if ahead > 0:
            time.sleep(ahead)


@pytest.mark.slow
def test_hostile_fields_live_over_udp(tmp_path: Path, free_port, live_daemon) -> None:
    port, metrics_port = free_port(), free_port(socket.SOCK_STREAM)
    alerts = tmp_path / "alerts.jsonl"
    daemon = live_daemon("--connect", f"udpin:127.0.0.1:{port}", "--set", "predictor=cv", "--alerts", str(alerts),
                         "--metrics-port", str(metrics_port))
    stop_pair = threading.Event()
    sender = None
    try:
        sender = _Sender(port)

        def fly_pair() -> None:
            """The pair at 1 Hz on the wall clock, until the loss of separation or the test is done."""
            for second in itertools.count():
                if second > LOS_S or stop_pair.wait(max(0.0, sender.started + second - time.monotonic())):
                    return
                for packet in _pair_packets(time.monotonic() - sender.started):
                    sender.send(packet)

        pair = threading.Thread(target=fly_pair, daemon=True)
        pair.start()
        for packet in single_field_packets():
            sender.send_hostile(packet)

        @settings(max_examples=40, **ONE_RUN)
        @given(st.lists(hostile_packet(), min_size=1, max_size=30))
        def send_into_the_running_daemon(packets: list[bytes]) -> None:
            for packet in packets:
                sender.send_hostile(packet)

        send_into_the_running_daemon()
        with sender.lock:
            sent = sender.sent
        _wait_for(lambda: _messages_handled(metrics_port) >= sent, f"{sent} messages handled", daemon.process)
        _wait_for(lambda: _pair_raises(alerts), "alert for the pair", daemon.process)
        assert daemon.process.poll() is None
    finally:
        stop_pair.set()
        output = daemon.stop(signal.SIGTERM)
        if sender is not None:
            sender.socket.close()
    assert daemon.returncode == 0, output[-5000:]
    _check_counted(*_summary(output), output)
    (raised,) = _pair_raises(alerts)
    assert not raised["current_los"] and raised["time_to_los_s"] > 0, raised


def _write_tlog(path: Path, hostile: list[bytes]) -> None:
    """The pair once a second until past its loss of separation; the hostile packets spread over its
    first 20 s, between the pair's reports."""
    records = [(T0 + second, packet) for second in range(int(LOS_S) + 3) for packet in _pair_packets(second)]
    records += [(T0 + 0.5 + 20.0 * k / len(hostile), packet) for k, packet in enumerate(hostile)]
    with TlogWriter(path) as tlog:
        for t, packet in sorted(records, key=lambda r: r[0]):
            tlog.write(packet, t)


def _replay(tlog: Path, alerts: Path) -> subprocess.CompletedProcess:
    alerts.unlink(missing_ok=True)
    return subprocess.run([sys.executable, "-m", "utm_predict.cli", "replay", str(tlog), "--set", "predictor=cv",
                           "--alerts", str(alerts)], capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_hostile_fields_in_a_replayed_tlog(tmp_path: Path) -> None:
    tlog, alerts = tmp_path / "hostile.tlog", tmp_path / "alerts.jsonl"
    _write_tlog(tlog, [])
    clean = _replay(tlog, alerts)
    assert clean.returncode == 0, clean.stderr
    (undisturbed,) = _pair_raises(alerts)
    assert undisturbed["time"] < T0 + LOS_S
    systematic = single_field_packets()

    @settings(max_examples=3, **ONE_RUN)
    @given(st.lists(hostile_packet(), min_size=50, max_size=150))
    def replay_with(mixed: list[bytes]) -> None:
        _write_tlog(tlog, systematic + mixed)
        run = _replay(tlog, alerts)
        assert run.returncode == 0, run.stderr[-5000:]
        _check_counted(*_summary(run.stdout), run.stdout + run.stderr)
        (raised,) = _pair_raises(alerts)
        assert (raised["time"], raised["level"]) == (undisturbed["time"], undisturbed["level"])

    replay_with()
