"""Remote ID over MAVLink: packed OPEN_DRONE_ID_* bytes → pymavlink → RemoteIdReport, and rejected input."""

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict.mavlink.remote_id import MAX_TRANSMITTERS, RemoteIdDecoder, RemoteIdReport
from utm_predict.mavlink.tlog import (TlogWriter, encode_open_drone_id_basic_id, encode_open_drone_id_location,
                                      read_tlog)
from utm_predict.rejects import Rejects

MAC = bytes.fromhex("a4c138112233")
SERIAL = "1596F3ZX6J42KD9Q8T"
LAT, LON = 40.7812345, -79.9512345
GEOID_KBTP_M = -34.0


def parse(packet: bytes):
    """The packet through pymavlink's own stream parser, as it arrives from a link."""
    messages = mavlink.MAVLink(None).parse_buffer(packet)
    assert messages is not None and len(messages) == 1
    return messages[0]


def tampered(packet: bytes, **fields):
    """The packet's message with some fields overwritten, packed again with a valid CRC: what a faulty sender sends."""
    msg = parse(packet)
    for name, value in fields.items():
        setattr(msg, name, value)
    packer = mavlink.MAVLink(None, srcSystem=msg.get_srcSystem(), srcComponent=msg.get_srcComponent())
    return parse(bytes(msg.pack(packer)))


@pytest.fixture
def decoder():
    return RemoteIdDecoder(Rejects(), geoid_height_m=GEOID_KBTP_M)


def known(decoder, id_or_mac=MAC, uas_id=SERIAL, **kwargs):
    """`decoder` after it heard the basic id of `id_or_mac`."""
    assert decoder.decode(parse(encode_open_drone_id_basic_id(id_or_mac, uas_id, **kwargs))) is None
    return decoder


def location(decoder, id_or_mac=MAC, **kwargs) -> RemoteIdReport | None:
    kwargs.setdefault("alt_barometric_m", 412.5)
    return decoder.decode(parse(encode_open_drone_id_location(id_or_mac, LAT, LON, **kwargs)))


def test_basic_id_then_location_round_trip(decoder):
    known(decoder, ua_type=mavlink.MAV_ODID_UA_TYPE_AEROPLANE)
    packet = encode_open_drone_id_location(MAC, LAT, LON, alt_barometric_m=412.5, alt_geodetic_m=380.0,
                                           height_m=31.5, height_reference=mavlink.MAV_ODID_HEIGHT_REF_OVER_GROUND,
                                           heading_deg=90.0, speed_ms=12.5, climb_ms=-1.25, timestamp_s=1234.5)
    assert packet[0] == mavlink.PROTOCOL_MARKER_V2
    msg = parse(packet)
    # The wire carries MAVLink units.
    assert (msg.latitude, msg.longitude) == (407812345, -799512345)
    assert (msg.direction, msg.speed_horizontal, msg.speed_vertical) == (9000, 1250, -125)

    report = decoder.decode(msg)
    assert report.aircraft_id.uas_id == SERIAL and report.id_type == mavlink.MAV_ODID_ID_TYPE_SERIAL_NUMBER
    assert report.ua_type == mavlink.MAV_ODID_UA_TYPE_AEROPLANE
    assert (report.lat_deg, report.lon_deg) == pytest.approx((LAT, LON), abs=1e-9)
    assert report.alt_msl_m == pytest.approx(412.5) and report.altitude_source == "barometric"
    assert report.velocity_enu_ms == pytest.approx((12.5, 0.0, -1.25), abs=1e-9)  # due east, descending
    assert report.climb_known
    assert report.on_ground is False and report.emergency is False
    assert report.height_m == pytest.approx(31.5)
    assert report.height_reference == mavlink.MAV_ODID_HEIGHT_REF_OVER_GROUND
    assert report.timestamp_s == pytest.approx(1234.5)
    assert decoder.rejects.total == 0
    with pytest.raises(AttributeError):
        report.aircraft_id = None


def test_course_to_enu(decoder):
    report = location(known(decoder), heading_deg=225.0, speed_ms=10.0, climb_ms=0.0)
    assert report.velocity_enu_ms == pytest.approx((-10 / math.sqrt(2), -10 / math.sqrt(2), 0.0), abs=1e-9)


def test_barometric_altitude_preferred_over_geodetic(decoder):
    report = location(known(decoder), alt_barometric_m=412.5, alt_geodetic_m=100.0)
    assert report.alt_msl_m == pytest.approx(412.5) and report.altitude_source == "barometric"


def test_geodetic_altitude_through_geoid_height(decoder):
    report = location(known(decoder), alt_barometric_m=None, alt_geodetic_m=340.0)
    # Ellipsoid height minus the geoid undulation (−34 m at KBTP): 34 m higher above MSL.
    assert report.alt_msl_m == pytest.approx(374.0) and report.altitude_source == "geodetic"
    elsewhere = RemoteIdDecoder(Rejects(), geoid_height_m=20.0)
    assert location(known(elsewhere), alt_barometric_m=None, alt_geodetic_m=340.0).alt_msl_m == pytest.approx(320.0)


def test_both_altitudes_unknown_rejected(decoder):
    assert location(known(decoder), alt_barometric_m=None, alt_geodetic_m=None) is None
    assert decoder.rejects.counts == {"remote_id_altitude_unknown": 1}


def test_location_before_basic_id_rejected_and_counted(decoder):
    assert location(decoder) is None
    assert location(decoder) is None
    assert decoder.rejects.counts == {"remote_id_no_basic_id": 2}
    assert location(known(decoder)).aircraft_id.uas_id == SERIAL


def test_transmitters_keyed_by_id_or_mac_else_link_source(decoder):
    known(decoder, b"", "LINKUAS1", system_id=7, component_id=236)
    known(decoder, b"", "LINKUAS2", system_id=8, component_id=236)
    known(decoder, MAC, SERIAL, system_id=7, component_id=236)
    assert len(decoder) == 3
    assert location(decoder, b"", system_id=7, component_id=236).aircraft_id.uas_id == "LINKUAS1"
    assert location(decoder, b"", system_id=8, component_id=236).aircraft_id.uas_id == "LINKUAS2"
    # A relayed aircraft is its own transmitter, whichever receiver relays it.
    assert location(decoder, MAC, system_id=9, component_id=1).aircraft_id.uas_id == SERIAL
    assert location(decoder, bytes.fromhex("a4c138000001")) is None
    assert decoder.rejects.counts == {"remote_id_no_basic_id": 1}


def test_several_basic_ids_report_the_serial_number(decoder):
    known(decoder, uas_id="FIN87astrdge12k8", id_type=mavlink.MAV_ODID_ID_TYPE_CAA_REGISTRATION_ID)
    assert location(decoder).aircraft_id.uas_id == "FIN87astrdge12k8"
    known(decoder)
    known(decoder, uas_id="FIN87astrdge12k8", id_type=mavlink.MAV_ODID_ID_TYPE_CAA_REGISTRATION_ID)
    report = location(decoder)
    assert report.aircraft_id.uas_id == SERIAL and report.id_type == mavlink.MAV_ODID_ID_TYPE_SERIAL_NUMBER


def test_binary_id_types_in_text_form(decoder):
    text_uuid = "5f3b9a2e-0c1d-4e8f-9a7b-123456789abc"
    known(decoder, uas_id=text_uuid, id_type=mavlink.MAV_ODID_ID_TYPE_UTM_ASSIGNED_UUID)
    assert location(decoder).aircraft_id.uas_id == text_uuid
    session = "01" + "ab" * 19
    other = bytes.fromhex("0a0b0c0d0e0f")
    known(decoder, other, session, id_type=mavlink.MAV_ODID_ID_TYPE_SPECIFIC_SESSION_ID)
    assert location(decoder, other).aircraft_id.uas_id == session


def test_uas_id_padding_stripped(decoder):
    msg = tampered(encode_open_drone_id_basic_id(MAC, SERIAL), uas_id=b"  ABC123 \x00\x00".ljust(20, b"\x00"))
    decoder.decode(msg)
    assert location(decoder).aircraft_id.uas_id == "ABC123"


def test_lat_lon_invalid_values_rejected(decoder):
    known(decoder)
    assert decoder.decode(parse(encode_open_drone_id_location(MAC, 0.0, 0.0, alt_barometric_m=400.0))) is None
    assert decoder.decode(parse(encode_open_drone_id_location(MAC, 95.0, LON, alt_barometric_m=400.0))) is None
    assert decoder.decode(parse(encode_open_drone_id_location(MAC, LAT, -200.0, alt_barometric_m=400.0))) is None
    assert decoder.rejects.counts == {"remote_id_position_unknown": 1, "remote_id_latitude_out_of_range": 1,
                                      "remote_id_longitude_out_of_range": 1}
    # Only both zero is the standard's "unknown": the equator is a place.
    equator = decoder.decode(parse(encode_open_drone_id_location(MAC, 0.0, 32.5, alt_barometric_m=1150.0)))
    assert (equator.lat_deg, equator.lon_deg) == (0.0, 32.5)


def test_unknown_speed_or_direction(decoder):
    known(decoder)
    assert location(decoder, heading_deg=90.0, speed_ms=None, climb_ms=1.0).velocity_enu_ms is None
    assert location(decoder, heading_deg=None, speed_ms=5.0, climb_ms=1.0).velocity_enu_ms is None
    # Standing still needs no direction.
    hover = location(decoder, heading_deg=None, speed_ms=0.0, climb_ms=1.5)
    assert hover.velocity_enu_ms == pytest.approx((0.0, 0.0, 1.5))
    level = location(decoder, heading_deg=0.0, speed_ms=8.0, climb_ms=None)
    assert level.velocity_enu_ms == pytest.approx((0.0, 8.0, 0.0), abs=1e-9) and not level.climb_known
    assert decoder.rejects.total == 0


@pytest.mark.parametrize("fields, reason", [
    ({"direction": 36000}, "remote_id_direction_out_of_range"),
    ({"direction": 65535}, "remote_id_direction_out_of_range"),
    ({"speed_horizontal": 25426}, "remote_id_speed_out_of_range"),
    ({"speed_horizontal": 65535}, "remote_id_speed_out_of_range"),
    ({"speed_vertical": -6201}, "remote_id_climb_out_of_range"),
    ({"speed_vertical": 6301}, "remote_id_climb_out_of_range"),
    ({"altitude_barometric": math.nan}, "remote_id_non_finite_value"),
    ({"altitude_geodetic": math.inf}, "remote_id_non_finite_value"),
    ({"height": math.nan}, "remote_id_non_finite_value"),
    ({"altitude_barometric": -20000.0}, "remote_id_altitude_out_of_range"),
    ({"altitude_barometric": -1000.0, "altitude_geodetic": 25000.0}, "remote_id_altitude_out_of_range"),
    ({"height": 1e9}, "remote_id_height_out_of_range"),
    ({"timestamp": 5000.0}, "remote_id_timestamp_out_of_range"),
])
def test_out_of_range_fields_rejected(decoder, fields, reason):
    known(decoder)
    packet = encode_open_drone_id_location(MAC, LAT, LON, alt_barometric_m=400.0, heading_deg=10.0, speed_ms=5.0,
                                           climb_ms=0.5, height_m=20.0, timestamp_s=12.0)
    assert decoder.decode(tampered(packet, **fields)) is None
    assert decoder.rejects.counts == {reason: 1}


def test_extreme_speeds_saturate_as_the_standard_says(decoder):
    report = location(known(decoder), heading_deg=0.0, speed_ms=300.0, climb_ms=-80.0)
    assert report.velocity_enu_ms == pytest.approx((0.0, 254.25, -62.0), abs=1e-9)


def test_status(decoder):
    known(decoder)
    ground = location(decoder, status=mavlink.MAV_ODID_STATUS_GROUND)
    assert ground.on_ground is True and not ground.emergency
    assert location(decoder, status=mavlink.MAV_ODID_STATUS_UNDECLARED).on_ground is None
    emergency = location(decoder, status=mavlink.MAV_ODID_STATUS_EMERGENCY)
    assert emergency.on_ground is False and emergency.emergency
    # A status newer than this dialect is read as undeclared, not trusted to mean airborne.
    assert location(decoder, status=9).on_ground is None
    assert location(decoder, status=mavlink.MAV_ODID_STATUS_REMOTE_ID_SYSTEM_FAILURE) is None
    assert decoder.rejects.counts == {"remote_id_system_failure": 1}


def test_height_unknown_or_without_known_reference(decoder):
    known(decoder)
    unknown = location(decoder, height_m=None)
    assert unknown.height_m is None and unknown.height_reference is None
    takeoff = location(decoder, height_m=45.0)
    assert takeoff.height_m == 45.0 and takeoff.height_reference == mavlink.MAV_ODID_HEIGHT_REF_OVER_TAKEOFF
    odd = location(decoder, height_m=45.0, height_reference=7)
    assert odd.height_m is None and odd.height_reference is None


def test_table_bounded_under_a_flood_of_ids(decoder):
    known(decoder)
    flood = MAX_TRANSMITTERS + 100
    for i in range(flood):
        known(decoder, i.to_bytes(4, "big") + b"\x01", f"FLOOD{i:06d}")
        if i % 100 == 0:
            # A transmitter still heard is not forgotten.
            assert location(decoder) is not None
    assert len(decoder) == MAX_TRANSMITTERS
    assert location(decoder, (0).to_bytes(4, "big") + b"\x01") is None
    latest = location(decoder, (flood - 1).to_bytes(4, "big") + b"\x01")
    assert latest.aircraft_id.uas_id == f"FLOOD{flood - 1:06d}"
    assert location(decoder).aircraft_id.uas_id == SERIAL
    assert decoder.rejects.counts == {"remote_id_no_basic_id": 1}


def test_small_table():
    decoder = RemoteIdDecoder(Rejects(), geoid_height_m=0.0, max_transmitters=2)
    for name in (b"a", b"b", b"c"):
        known(decoder, name, name.decode().upper() * 4)
    assert len(decoder) == 2
    assert location(decoder, b"a") is None and location(decoder, b"c").aircraft_id.uas_id == "CCCC"


@pytest.mark.parametrize("fields, reason", [
    ({"uas_id": bytes([0xFF, 0xFE, 0x41]) + bytes(17)}, "remote_id_uas_id_not_printable"),
    ({"uas_id": b"AB\x00CD".ljust(20, b"\x00")}, "remote_id_uas_id_not_printable"),
    ({"uas_id": b"AB\nCD".ljust(20, b"\x00")}, "remote_id_uas_id_not_printable"),
    ({"uas_id": bytes(20)}, "remote_id_uas_id_empty"),
    ({"uas_id": b" " * 20}, "remote_id_uas_id_empty"),
    ({"id_type": mavlink.MAV_ODID_ID_TYPE_NONE}, "remote_id_id_type_none"),
    ({"id_type": 200}, "remote_id_id_type_unknown"),
    ({"id_type": mavlink.MAV_ODID_ID_TYPE_UTM_ASSIGNED_UUID, "uas_id": bytes(20)}, "remote_id_uas_id_empty"),
])
def test_hostile_basic_id_rejected_not_raised(decoder, fields, reason):
    assert decoder.decode(tampered(encode_open_drone_id_basic_id(MAC, SERIAL), **fields)) is None
    assert len(decoder) == 0
    assert location(decoder) is None
    assert decoder.rejects.counts == {reason: 1, "remote_id_no_basic_id": 1}


def test_unknown_ua_type_reported_as_none(decoder):
    decoder.decode(tampered(encode_open_drone_id_basic_id(MAC, SERIAL), ua_type=250))
    assert location(decoder).ua_type == mavlink.MAV_ODID_UA_TYPE_NONE


def test_through_a_tlog(tmp_path, decoder):
    path = tmp_path / "remote_id.tlog"
    with TlogWriter(path) as tlog:
        tlog.write(encode_open_drone_id_basic_id(MAC, SERIAL, seq=0), 1767225600.0)
        tlog.write(encode_open_drone_id_location(MAC, LAT, LON, alt_barometric_m=400.0, seq=1), 1767225600.5)
    rejects = Rejects()
    reports = [decoder.decode(msg) for _, msg in read_tlog(path, rejects)]
    assert rejects.total == 0 and reports[0] is None
    assert reports[1].aircraft_id.uas_id == SERIAL and reports[1].alt_msl_m == pytest.approx(400.0)


def test_encoders_validate_their_inputs():
    with pytest.raises(ValueError, match="id_or_mac"):
        encode_open_drone_id_basic_id(bytes(21), SERIAL)
    with pytest.raises(ValueError, match="uas_id"):
        encode_open_drone_id_basic_id(MAC, "X" * 21)
    with pytest.raises(ValueError, match="uas_id"):
        encode_open_drone_id_basic_id(MAC, "SERIAL\u00e9")
    with pytest.raises(ValueError, match="uas_id"):
        encode_open_drone_id_basic_id(MAC, "not-a-uuid", id_type=mavlink.MAV_ODID_ID_TYPE_UTM_ASSIGNED_UUID)
    with pytest.raises(ValueError, match="speed_ms"):
        encode_open_drone_id_location(MAC, LAT, LON, speed_ms=-1.0)
    with pytest.raises(ValueError, match="alt_geodetic_m"):
        encode_open_drone_id_location(MAC, LAT, LON, alt_geodetic_m=math.nan)
    with pytest.raises(ValueError, match="timestamp_s"):
        encode_open_drone_id_location(MAC, LAT, LON, timestamp_s=4000.0)


def test_decoder_validates_its_settings():
    with pytest.raises(ValueError, match="geoid_height_m"):
        RemoteIdDecoder(Rejects(), geoid_height_m=math.nan)
    with pytest.raises(ValueError, match="geoid_height_m"):
        RemoteIdDecoder(Rejects(), geoid_height_m=-340.0)
    with pytest.raises(ValueError, match="max_transmitters"):
        RemoteIdDecoder(Rejects(), geoid_height_m=0.0, max_transmitters=0)
    with pytest.raises(ValueError, match="HEARTBEAT"):
        RemoteIdDecoder(Rejects(), geoid_height_m=0.0).decode(mavlink.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3))
