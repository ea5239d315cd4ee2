"""Hostile input never raises, and every Observation that comes out is finite and inside the documented limits.

Three ways in: a tlog of arbitrary and of corrupted records, UDP datagrams of
arbitrary bytes into a live source, and the decoder on messages whose fields
are drawn over their whole wire range (or, built in software, NaN, inf and
huge floats).
"""

from __future__ import annotations

import math
import re
import socket
import struct
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict import geo
from utm_predict.mavlink import Decoder, open_source
from utm_predict.mavlink.fields import MAX_ALTITUDE_M, MAX_SPEED_MS, MIN_ALTITUDE_M
from utm_predict.rejects import Rejects

FRAME = geo.LocalFrame(40.774548, -79.959237, 380.4)
EARTH_DIAMETER_M = 1.28e7
FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
ID = re.compile(r"[0-9A-F]{6}|sys\d{1,3}|rid:[\x20-\x7e]+")
POSITION_TYPES = ("ADSB_VEHICLE", "GLOBAL_POSITION_INT", "OPEN_DRONE_ID_LOCATION")


def int_range(bits: int, signed: bool):
    return st.integers(-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if signed else st.integers(0, 2**bits - 1)


# Coordinates: the whole int32 range, and near the airfield so that many reports are valid.
LAT = st.one_of(int_range(32, True), st.integers(407_745_480 - 10**6, 407_745_480 + 10**6))
LON = st.one_of(int_range(32, True), st.integers(-799_592_370 - 10**6, -799_592_370 + 10**6))
ALT_MM = st.one_of(int_range(32, True), st.integers(-10**6, 5 * 10**6))


def given_or(strategy, default):
    return default if strategy is None else strategy


@st.composite
def adsb_fields(draw, coordinate=None):
    """ADSB_VEHICLE fields; `coordinate` (if given) draws position and velocity instead of their wire ranges."""
    flags = st.one_of(int_range(16, False), st.just(mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE
                                                    | mavlink.ADSB_FLAGS_VALID_HEADING
                                                    | mavlink.ADSB_FLAGS_VALID_VELOCITY))
    return dict(
        ICAO_address=draw(st.one_of(int_range(32, False), int_range(24, False))),
        lat=draw(given_or(coordinate, LAT)), lon=draw(given_or(coordinate, LON)),
        altitude_type=draw(int_range(8, False)), altitude=draw(given_or(coordinate, ALT_MM)),
        heading=draw(int_range(16, False)), hor_velocity=draw(given_or(coordinate, int_range(16, False))),
        ver_velocity=draw(given_or(coordinate, int_range(16, True))), callsign=draw(st.binary(max_size=9)),
        emitter_type=draw(int_range(8, False)), tslc=draw(int_range(8, False)), flags=draw(flags),
        squawk=draw(int_range(16, False)))


@st.composite
def global_position_fields(draw, coordinate=None):
    """GLOBAL_POSITION_INT fields; `coordinate` as for adsb_fields."""
    velocity = given_or(coordinate, int_range(16, True))
    return dict(
        time_boot_ms=draw(int_range(32, False)), lat=draw(given_or(coordinate, LAT)),
        lon=draw(given_or(coordinate, LON)), alt=draw(given_or(coordinate, ALT_MM)),
        relative_alt=draw(int_range(32, True)), vx=draw(velocity), vy=draw(velocity), vz=draw(velocity),
        hdg=draw(int_range(16, False)))


def any_fields(draw, message_class) -> dict:
    """Every field of `message_class` with any value its wire type holds (NaN and infinities for floats)."""
    fields = {}
    for name, length in zip(message_class.ordered_fieldnames, message_class.array_lengths):
        kind = message_class.fieldtypes[message_class.fieldnames.index(name)]
        if kind == "float":
            value = st.floats(width=32)
        elif kind == "char":
            value = st.binary(max_size=length or 1)
        else:
            bits = int(kind.removeprefix("u").removeprefix("int").removesuffix("_t"))
            value = int_range(bits, not kind.startswith("u"))
        fields[name] = draw(st.lists(value, min_size=length, max_size=length) if length and kind != "char" else value)
    return fields


LINK_STATE_MESSAGES = (mavlink.MAVLink_open_drone_id_basic_id_message, mavlink.MAVLink_open_drone_id_location_message,
                       mavlink.MAVLink_heartbeat_message, mavlink.MAVLink_extended_sys_state_message)


@st.composite
def packets(draw) -> bytes:
    """One ADSB_VEHICLE, GLOBAL_POSITION_INT, Remote ID, HEARTBEAT or EXTENDED_SYS_STATE packet with any
    wire values, MAVLink 1 or 2 (Remote ID only in 2: its ids do not fit MAVLink 1)."""
    kind = draw(st.integers(0, 1 + len(LINK_STATE_MESSAGES)))
    if kind == 0:
        msg = mavlink.MAVLink_adsb_vehicle_message(**draw(adsb_fields()))
    elif kind == 1:
        msg = mavlink.MAVLink_global_position_int_message(**draw(global_position_fields()))
    else:
        message_class = LINK_STATE_MESSAGES[kind - 2]
        msg = message_class(**any_fields(draw, message_class))
    packer = mavlink.MAVLink(None, srcSystem=draw(int_range(8, False)), srcComponent=1)
    packer.seq = draw(int_range(8, False))
    return bytes(msg.pack(packer, force_mavlink1=draw(st.booleans()) and msg.id < 256))


@st.composite
def corrupted(draw, data: bytes) -> bytes:
    """`data` with a few bytes overwritten and possibly cut short."""
    data = bytearray(data)
    for _ in range(draw(st.integers(0, 3)) if data else 0):
        data[draw(st.integers(0, len(data) - 1))] = draw(int_range(8, False))
    return bytes(data[:draw(st.integers(0, len(data)))] if draw(st.booleans()) else data)


def hostile_packets():
    return st.one_of(st.binary(max_size=300), packets(), packets().flatmap(corrupted),
                     st.binary(max_size=40).map(lambda b: b"\xfd" + b))


def check(obs, decoder: Decoder, msg, rejects_before: int, msg_time: float) -> None:
    """A sane Observation, or None with the skip counted for a position message."""
    if obs is None:
        if msg.get_type() in POSITION_TYPES:
            assert decoder.rejects.total == rejects_before + 1
        return
    assert ID.fullmatch(str(obs.aircraft_id)) and obs.source in ("adsb", "own_uav", "remote_id")
    assert obs.aircraft_id.source == obs.source and not obs.aircraft_id.twin
    if obs.source == "adsb":
        assert 0 < obs.aircraft_id.icao <= 0xFFFFFF
        # Placed at the time the receiver last heard it: at most 255 s (tslc) before the message.
        assert 0 <= msg_time - obs.time <= 255
    assert math.isfinite(obs.time)
    assert obs.position.shape == (3,) and np.isfinite(obs.position).all()
    assert np.abs(obs.position[:2]).max() <= EARTH_DIAMETER_M
    # The limits apply to the altitude MSL; the frame's subtraction may round by a few ulps.
    assert MIN_ALTITUDE_M - 1e-6 <= obs.position[2] + FRAME.elevation_m <= MAX_ALTITUDE_M + 1e-6
    if obs.velocity is not None:
        assert obs.velocity.shape == (3,) and np.isfinite(obs.velocity).all()
        assert np.linalg.norm(obs.velocity) <= MAX_SPEED_MS


def decode_all(messages, decoder: Decoder) -> None:
    for time, msg in messages:
        if msg is not None:
            before = decoder.rejects.total
            check(decoder.decode(msg, time), decoder, msg, before, time)


@pytest.fixture(scope="module")
def workdir():
    with tempfile.TemporaryDirectory() as directory:
        yield Path(directory)


@FUZZ
@given(data=st.binary(max_size=2048))
def test_arbitrary_bytes_as_a_tlog(workdir: Path, data: bytes) -> None:
    path = workdir / "arbitrary.tlog"
    path.write_bytes(data)
    rejects = Rejects()
    with open_source(str(path), rejects) as source:
        decode_all(source, Decoder(FRAME, rejects))


@st.composite
def tlogs(draw) -> bytes:
    """Records with any timestamp (0 … 2⁶⁴ − 1 µs) and hostile packets, then corrupted as a whole."""
    records = draw(st.lists(st.tuples(int_range(64, False), hostile_packets()), max_size=8))
    return draw(corrupted(b"".join(struct.pack(">Q", t) + p for t, p in records)))


@FUZZ
@given(data=tlogs())
def test_corrupted_tlog_records(workdir: Path, data: bytes) -> None:
    path = workdir / "corrupted.tlog"
    path.write_bytes(data)
    rejects = Rejects()
    with open_source(str(path), rejects) as source:
        times = [t for t, _ in source]
    assert all(math.isfinite(t) for t in times)
    with open_source(str(path), rejects) as source:
        decode_all(source, Decoder(FRAME, rejects))


@pytest.fixture(scope="module")
def live_udp():
    """A live UDP source, its iterator and a socket sending to it."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    rejects = Rejects()
    source = open_source(f"udpin:127.0.0.1:{port}", rejects)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield iter(source), Decoder(FRAME, rejects), lambda data: sender.sendto(data, ("127.0.0.1", port))
    sender.close()
    source.close()


def _sentinel(counter: int) -> bytes:
    """A heartbeat from system 254 that marks the end of one example's datagrams."""
    msg = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, counter, 0, 3)
    return bytes(msg.pack(mavlink.MAVLink(None, srcSystem=254, srcComponent=1)))


_examples = iter(range(1, 2**31))


@FUZZ
@given(datagrams=st.lists(hostile_packets(), max_size=6))
def test_arbitrary_datagrams_into_a_live_source(live_udp, datagrams: list[bytes]) -> None:
    messages, decoder, send = live_udp
    counter = next(_examples)
    for datagram in datagrams:
        if datagram:  # an empty datagram is nothing to read
            send(datagram)
    send(_sentinel(counter))
    idle_ticks = 0
    for time, msg in messages:
        if msg is None:
            idle_ticks += 1
            assert idle_ticks < 6, "the end-of-example heartbeat never came through"
            continue
        if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 254 and msg.custom_mode == counter:
            break
        decode_all([(time, msg)], decoder)


FLOATS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([math.nan, math.inf, -math.inf,
                                                                                      1e308, -1e308, 5e-324]),
                   st.integers(-(2**63), 2**63 - 1))


@FUZZ
@given(fields=adsb_fields(coordinate=FLOATS), system=int_range(8, False))
def test_decoder_on_adsb_vehicle_with_software_values(fields: dict, system: int) -> None:
    decoder = Decoder(FRAME, Rejects())
    msg = mavlink.MAVLink_adsb_vehicle_message(**fields)
    check(decoder.decode(msg, 1_767_225_600.0), decoder, msg, 0, 1_767_225_600.0)


@FUZZ
@given(fields=global_position_fields(coordinate=FLOATS))
def test_decoder_on_global_position_int_with_software_values(fields: dict) -> None:
    decoder = Decoder(FRAME, Rejects())
    msg = mavlink.MAVLink_global_position_int_message(**fields)
    check(decoder.decode(msg, 1_767_225_600.0), decoder, msg, 0, 1_767_225_600.0)


@FUZZ
@given(packet=packets(), time=st.floats(0, 4e9))
def test_decoder_on_any_wire_values(packet: bytes, time: float) -> None:
    decoder = Decoder(FRAME, Rejects())
    (msg,) = mavlink.MAVLink(None).parse_buffer(packet)
    check(decoder.decode(msg, time), decoder, msg, 0, time)
