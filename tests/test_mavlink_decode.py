"""MAVLink message → Observation: units, frames, validity flags and rejected values."""

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict import geo
from utm_predict.core import AircraftClass, AircraftId
from utm_predict.mavlink import Decoder, encode_adsb_vehicle, encode_global_position_int
from utm_predict.rejects import Rejects

FRAME = geo.LocalFrame(40.774548, -79.959237, 380.4)
LAT, LON, ALT = 40.7812345, -79.9512345, 612.5


def parse(packet: bytes):
    """The packet through pymavlink's own stream parser, as it arrives from a link."""
    parser = mavlink.MAVLink(None)
    messages = parser.parse_buffer(packet)
    assert messages is not None and len(messages) == 1
    return messages[0]


@pytest.fixture
def decoder():
    return Decoder(FRAME, Rejects())


def test_adsb_vehicle_round_trip_mavlink2(decoder):
    packet = encode_adsb_vehicle(0xA1B2C3, LAT, LON, ALT, heading_deg=90.0, speed_ms=36.0, climb_ms=-2.5,
                                 callsign="N123AB", report_age_s=2)
    assert packet[0] == mavlink.PROTOCOL_MARKER_V2
    msg = parse(packet)
    # The wire carries MAVLink units.
    assert (msg.lat, msg.lon, msg.altitude) == (407812345, -799512345, 612500)
    assert (msg.heading, msg.hor_velocity, msg.ver_velocity) == (9000, 3600, -250)

    obs = decoder.decode(msg, 1767225600.5)
    assert obs.aircraft_id == AircraftId.adsb(0xA1B2C3) and obs.source == "adsb"
    assert obs.aircraft_class is AircraftClass.UNKNOWN
    assert obs.time == 1767225600.5 - 2  # when the receiver last heard it (tslc 2 s)
    np.testing.assert_allclose(obs.position, FRAME.to_enu(LAT, LON, ALT), atol=0.01)
    assert obs.position[2] == pytest.approx(ALT - FRAME.elevation_m)
    np.testing.assert_allclose(obs.velocity, [36.0, 0.0, -2.5], atol=1e-9)  # course 90°: due east, descending
    assert obs.callsign == "N123AB"
    assert decoder.rejects.total == 0


def test_adsb_course_and_small_icao(decoder):
    obs = decoder.decode(parse(encode_adsb_vehicle(0x00AB01, LAT, LON, ALT, heading_deg=225.0, speed_ms=10.0,
                                                   climb_ms=0.0)), 0.0)
    assert obs.aircraft_id == AircraftId.adsb(0x00AB01) and str(obs.aircraft_id) == "00AB01"
    np.testing.assert_allclose(obs.velocity, [-10 / math.sqrt(2), -10 / math.sqrt(2), 0.0], atol=1e-9)


def test_global_position_int_round_trip_mavlink1(decoder):
    packet = encode_global_position_int(7, LAT, LON, ALT, velocity_enu_ms=(1.5, -2.0, 3.25), mavlink1=True)
    assert packet[0] == mavlink.PROTOCOL_MARKER_V1
    msg = parse(packet)
    assert msg.get_srcSystem() == 7
    assert (msg.vx, msg.vy, msg.vz) == (-200, 150, -325)  # NED cm/s: north, east, down
    obs = decoder.decode(msg, 5.0)
    assert obs.aircraft_id == AircraftId.own_uav(7) and obs.source == "own_uav"
    assert obs.aircraft_class is AircraftClass.UAV
    np.testing.assert_allclose(obs.position, FRAME.to_enu(LAT, LON, ALT), atol=0.01)
    np.testing.assert_allclose(obs.velocity, [1.5, -2.0, 3.25])


def test_observation_arrays_are_read_only(decoder):
    obs = decoder.decode(parse(encode_adsb_vehicle(1, LAT, LON, ALT, heading_deg=0.0, speed_ms=1.0)), 0.0)
    with pytest.raises(ValueError):
        obs.position[0] = 0.0
    with pytest.raises(ValueError):
        obs.velocity[0] = 0.0


@pytest.mark.parametrize("missing", ["velocity", "heading"])
def test_velocity_needs_speed_and_course_flags(decoder, missing):
    flags = (mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE | mavlink.ADSB_FLAGS_VALID_HEADING
             | mavlink.ADSB_FLAGS_VALID_VELOCITY | mavlink.ADSB_FLAGS_VALID_CALLSIGN)
    flags &= ~(mavlink.ADSB_FLAGS_VALID_VELOCITY if missing == "velocity" else mavlink.ADSB_FLAGS_VALID_HEADING)
    obs = decoder.decode(parse(encode_adsb_vehicle(0xA1B2C3, LAT, LON, ALT, heading_deg=90.0, speed_ms=36.0,
                                                   callsign="N1", flags=flags)), 0.0)
    assert obs.velocity is None and obs.callsign == "N1"
    assert decoder.rejects.total == 0


def test_callsign_needs_its_flag(decoder):
    flags = mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE
    obs = decoder.decode(parse(encode_adsb_vehicle(1, LAT, LON, ALT, callsign="N1", flags=flags)), 0.0)
    assert obs.callsign == ""


@pytest.mark.parametrize("flag, reason", [
    (mavlink.ADSB_FLAGS_VALID_COORDS, "adsb_coords_not_valid"),
    (mavlink.ADSB_FLAGS_VALID_ALTITUDE, "adsb_altitude_not_valid"),
])
def test_adsb_without_valid_position_is_rejected(decoder, flag, reason):
    all_flags = mavlink.ADSB_FLAGS_VALID_COORDS | mavlink.ADSB_FLAGS_VALID_ALTITUDE
    assert decoder.decode(parse(encode_adsb_vehicle(1, LAT, LON, ALT, flags=all_flags & ~flag)), 0.0) is None
    assert decoder.rejects.counts == {reason: 1}


@pytest.mark.parametrize("packet, reason", [
    (encode_adsb_vehicle(1, 95.0, LON, ALT), "latitude_out_of_range"),
    (encode_global_position_int(1, LAT, 200.0, ALT), "longitude_out_of_range"),
    (encode_global_position_int(1, 0.0, 0.0, ALT), "null_island"),
    (encode_adsb_vehicle(1, LAT, LON, -20_000.0), "altitude_out_of_range"),
    (encode_global_position_int(1, LAT, LON, 25_000.0), "altitude_out_of_range"),
    (encode_adsb_vehicle(1, LAT, LON, ALT, heading_deg=0.0, speed_ms=450.0), "speed_out_of_range"),
    (encode_global_position_int(1, LAT, LON, ALT, (300.0, 300.0, 0.0)), "speed_out_of_range"),
    (encode_adsb_vehicle(0x1000000, LAT, LON, ALT), "adsb_icao_out_of_range"),
])
def test_impossible_values_are_rejected(decoder, packet, reason):
    assert decoder.decode(parse(packet), 0.0) is None
    assert decoder.rejects.counts == {reason: 1}


def test_nan_altitude_is_rejected(decoder):
    # Integer fields cannot carry NaN on the wire, but a message built in
    # process (a simulator, another decoder) can.
    msg = mavlink.MAVLink_global_position_int_message(0, 407812345, -799512345, float("nan"), 0, 0, 0, 0, 65535)
    assert decoder.decode(msg, 0.0) is None
    assert decoder.rejects.counts == {"non_finite_value": 1}


def test_good_messages_decode_after_rejected_ones(decoder):
    packets = [encode_adsb_vehicle(1, 95.0, LON, ALT), encode_adsb_vehicle(2, LAT, LON, ALT),
               encode_global_position_int(3, 0.0, 0.0, ALT), encode_global_position_int(4, LAT, LON, ALT)]
    ids = [obs.aircraft_id for obs in (decoder.decode(parse(p), 0.0) for p in packets) if obs is not None]
    assert ids == [AircraftId.adsb(2), AircraftId.own_uav(4)]
    assert decoder.rejects.total == 2


def test_other_traffic_is_ignored_not_rejected(decoder):
    heartbeat = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    assert decoder.decode(heartbeat, 0.0) is None
    assert decoder.ignored == {"HEARTBEAT": 1}
    assert decoder.rejects.total == 0


def test_unknown_message_id_is_rejected(decoder):
    assert decoder.decode(mavlink.MAVLink_unknown(65000, b"\x00" * 12), 0.0) is None
    assert decoder.rejects.counts == {"unknown_message_type": 1}


@pytest.mark.parametrize("call", [
    lambda: encode_adsb_vehicle(1, float("nan"), LON, ALT),
    lambda: encode_adsb_vehicle(1, LAT, LON, ALT, callsign="TOOLONG123"),
    lambda: encode_adsb_vehicle(1, LAT, LON, ALT, heading_deg=0.0, speed_ms=-1.0),
    lambda: encode_global_position_int(1, LAT, LON, ALT, (400.0, 0.0, 0.0)),
])
def test_encoders_refuse_values_that_do_not_fit(call):
    with pytest.raises(ValueError):
        call()
