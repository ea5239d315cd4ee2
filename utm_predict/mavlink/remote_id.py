"""Remote ID (ASTM F3411) relayed over MAVLink → plain reports in SI units.

A Remote ID receiver relays what it hears as OPEN_DRONE_ID_* messages (MAVLink
2 only: their ids exceed 255). The identity (BASIC_ID) and the position
(LOCATION) arrive in separate messages, so a decoder remembers the identity
of each transmitter and attaches it to that transmitter's locations.

Transmitter: `id_or_mac` (the MAC address or id of an aircraft heard over the
air) when it is non-zero, otherwise the packet's (source system, component),
which is a Remote ID module on the link itself.

UAS id text by `id_type`: a serial number (ANSI/CTA-2063-A) or a CAA
registration is ASCII, NULs and spaces stripped; a UTM-assigned UUID is 16
binary bytes, given in RFC 4122 text form; a specific session id is 20 binary
bytes (the first one names its kind), given as 40 lower-case hex digits. A
transmitter may send several basic ids (a serial number and a registration);
the report carries the first of them in that order, so its id stays the same
whichever arrived last.

Altitude: `altitude_barometric` is pressure altitude on 1013.25 hPa, taken as
MSL like ADS-B pressure altitude in `decode`. When it is unknown, the
WGS84 ellipsoid height `altitude_geodetic` minus the site's geoid height
gives MSL.

Invalid values: a field holding its documented "unknown" value is unknown
(velocity None, height None, …). A number outside its field's range is not a
value any conforming sender writes, so the whole message is rejected. An enum
value this dialect does not know (a newer standard) is read as "not declared".

Velocity: None when the horizontal speed is unknown, or the direction is
unknown while moving. An unknown vertical speed with a known horizontal one
is written as 0 with `climb_known` False: a small UAS's horizontal motion
matters far more than its climb, which the altitudes also show.
"""

from __future__ import annotations

import math
import uuid
from collections import OrderedDict
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict.core import AircraftId
from utm_predict.mavlink.fields import CDEG, CM_S, DEGE7, MAX_ALTITUDE_M, MIN_ALTITUDE_M
from utm_predict.rejects import Rejects

MESSAGE_TYPES = frozenset({"OPEN_DRONE_ID_BASIC_ID", "OPEN_DRONE_ID_LOCATION"})
MAX_TRANSMITTERS = 1024
# The geoid undulation lies within about −107 m and +86 m everywhere on Earth.
MAX_GEOID_HEIGHT_M = 120.0

# The F3411 "unknown" values as MAVLink carries them.
UNKNOWN_ALTITUDE_M = -1000.0
UNKNOWN_DIRECTION_CDEG = 36100
UNKNOWN_SPEED_CM_S = 25500
UNKNOWN_CLIMB_CM_S = 6300
UNKNOWN_TIMESTAMP_S = 65535.0
MAX_DIRECTION_CDEG = 35999
MAX_SPEED_CM_S = 25425
MAX_CLIMB_CM_S = 6200
SECONDS_PER_HOUR = 3600.0

UUID_BYTES = 16
ASCII_ID_TYPES = (mavlink.MAV_ODID_ID_TYPE_SERIAL_NUMBER, mavlink.MAV_ODID_ID_TYPE_CAA_REGISTRATION_ID)
# Order of preference when one transmitter sends several basic ids.
ID_TYPE_PREFERENCE = (*ASCII_ID_TYPES, mavlink.MAV_ODID_ID_TYPE_UTM_ASSIGNED_UUID,
                      mavlink.MAV_ODID_ID_TYPE_SPECIFIC_SESSION_ID)
ON_GROUND = {mavlink.MAV_ODID_STATUS_GROUND: True, mavlink.MAV_ODID_STATUS_AIRBORNE: False,
             mavlink.MAV_ODID_STATUS_EMERGENCY: False}
# MAV_ODID_HOR_ACC → the bound it declares (95 %), metres; 0 (unknown) is not listed.
HORIZONTAL_ACCURACY_M = {1: 18520.0, 2: 7408.0, 3: 3704.0, 4: 1852.0, 5: 926.0, 6: 555.6, 7: 185.2, 8: 92.6,
                         9: 30.0, 10: 10.0, 11: 3.0, 12: 1.0}
HEIGHT_REFERENCES = (mavlink.MAV_ODID_HEIGHT_REF_OVER_TAKEOFF, mavlink.MAV_ODID_HEIGHT_REF_OVER_GROUND)


@dataclass(frozen=True, slots=True)
class RemoteIdReport:
    """One Remote ID location with its transmitter's identity, in SI units.

    aircraft_id, id_type: the identity from the basic id (its UAS id in the text form above; id_type a
                     MAV_ODID_ID_TYPE).
    ua_type:         MAV_ODID_UA_TYPE as sent (0, NONE, for values this dialect does not know).
    lat_deg, lon_deg: WGS84 degrees.
    alt_msl_m:       metres above mean sea level; altitude_source "barometric" or "geodetic".
    velocity_enu_ms: (east, north, up) m/s, or None (see the module notes); climb_known: up was sent.
    on_ground:       True for status GROUND, False for AIRBORNE or EMERGENCY, None when undeclared.
    height_m:        metres above height_reference (a MAV_ODID_HEIGHT_REF), both None when unknown.
    timestamp_s:     seconds past the UTC hour of the fix, None when unknown.
    horizontal_accuracy_m: the declared 95 % horizontal accuracy, NaN when unknown.
    """

    aircraft_id: AircraftId
    id_type: int
    ua_type: int
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    altitude_source: str
    velocity_enu_ms: tuple[float, float, float] | None
    climb_known: bool
    on_ground: bool | None
    emergency: bool
    height_m: float | None
    height_reference: int | None
    timestamp_s: float | None
    horizontal_accuracy_m: float = math.nan


@dataclass(slots=True)
class _Transmitter:
    ids: dict[int, AircraftId]  # by id type
    ua_type: int


class RemoteIdDecoder:
    """Learns identities from OPEN_DRONE_ID_BASIC_ID and reports OPEN_DRONE_ID_LOCATION.

    geoid_height_m: the geoid undulation N at the site (metres, ellipsoid minus
    MSL), used only when a location has no barometric altitude.
    max_transmitters: identities kept; a radio can invent ids without end, so
    the least recently heard transmitter is forgotten first.
    Rejected messages are counted in `rejects` with a "remote_id_…" reason.
    """

    def __init__(self, rejects: Rejects, *, geoid_height_m: float,
                 max_transmitters: int = MAX_TRANSMITTERS) -> None:
        if not (math.isfinite(geoid_height_m) and abs(geoid_height_m) <= MAX_GEOID_HEIGHT_M):
            raise ValueError(f"geoid_height_m must be within ±{MAX_GEOID_HEIGHT_M} m, got {geoid_height_m!r}")
        if max_transmitters < 1:
            raise ValueError(f"max_transmitters must be at least 1, got {max_transmitters!r}")
        self.rejects = rejects
        self.geoid_height_m = float(geoid_height_m)
        self.max_transmitters = max_transmitters
        self._transmitters: OrderedDict[tuple, _Transmitter] = OrderedDict()

    def __len__(self) -> int:
        """Transmitters whose identity is known."""
        return len(self._transmitters)

    def decode(self, msg: mavlink.MAVLink_message) -> RemoteIdReport | None:
        """A report for a usable location; None for a basic id (remembered) or a rejected message."""
        kind = msg.get_type()
        if kind == "OPEN_DRONE_ID_BASIC_ID":
            self._basic_id(msg)
            return None
        if kind == "OPEN_DRONE_ID_LOCATION":
            return self._location(msg)
        raise ValueError(f"not a Remote ID message this decoder reads: {kind}")

    def _basic_id(self, msg: mavlink.MAVLink_message) -> None:
        key = transmitter(msg)
        uas_id = self._uas_id(msg.id_type, bytes(msg.uas_id), key)
        if uas_id is None:
            return
        ua_type = msg.ua_type if msg.ua_type < mavlink.MAV_ODID_UA_TYPE_ENUM_END else mavlink.MAV_ODID_UA_TYPE_NONE
        entry = self._transmitters.get(key)
        if entry is None:
            if len(self._transmitters) >= self.max_transmitters:
                self._transmitters.popitem(last=False)
            entry = self._transmitters[key] = _Transmitter({}, ua_type)
        self._transmitters.move_to_end(key)
        known = entry.ids.get(msg.id_type)
        if known is None or known.uas_id != uas_id:  # a basic id comes as often as a location: build it once
            entry.ids[msg.id_type] = AircraftId.remote_id(uas_id)
        entry.ua_type = ua_type

    def _uas_id(self, id_type: int, raw: bytes, key: tuple) -> str | None:
        if id_type == mavlink.MAV_ODID_ID_TYPE_NONE:
            self.rejects.add("remote_id_id_type_none", _describe(key))
            return None
        if id_type not in ID_TYPE_PREFERENCE:
            # Without its format the id cannot be read, let alone compared.
            self.rejects.add("remote_id_id_type_unknown", f"{_describe(key)}: id_type {id_type}")
            return None
        if id_type in ASCII_ID_TYPES:
            text = raw.strip(b"\x00 ")
            if text and not all(0x20 <= byte <= 0x7E for byte in text):
                self.rejects.add("remote_id_uas_id_not_printable", f"{_describe(key)}: {raw!r}")
                return None
            uas_id = text.decode("ascii")
        elif id_type == mavlink.MAV_ODID_ID_TYPE_UTM_ASSIGNED_UUID:
            uas_id = str(uuid.UUID(bytes=raw[:UUID_BYTES])) if any(raw[:UUID_BYTES]) else ""
        else:
            uas_id = raw.hex() if any(raw) else ""
        if not uas_id:
            self.rejects.add("remote_id_uas_id_empty", _describe(key))
            return None
        return uas_id

    def _location(self, msg: mavlink.MAVLink_message) -> RemoteIdReport | None:
        key = transmitter(msg)
        problem = self._problem(msg)
        if problem is None and key not in self._transmitters:
            problem = "remote_id_no_basic_id", ""
        if problem is not None:
            reason, detail = problem
            self.rejects.add(reason, f"{_describe(key)}{': ' if detail else ''}{detail}")
            return None
        entry = self._transmitters[key]
        self._transmitters.move_to_end(key)
        id_type = next(kind for kind in ID_TYPE_PREFERENCE if kind in entry.ids)
        status = msg.status
        height = None if msg.height == UNKNOWN_ALTITUDE_M else float(msg.height)
        reference = msg.height_reference if height is not None and msg.height_reference in HEIGHT_REFERENCES else None
        alt_msl_m, altitude_source = self._altitude(msg)
        return RemoteIdReport(
            aircraft_id=entry.ids[id_type],
            id_type=id_type,
            ua_type=entry.ua_type,
            lat_deg=msg.latitude * DEGE7,
            lon_deg=msg.longitude * DEGE7,
            alt_msl_m=alt_msl_m,
            altitude_source=altitude_source,
            velocity_enu_ms=_velocity(msg.direction, msg.speed_horizontal, msg.speed_vertical),
            climb_known=msg.speed_vertical != UNKNOWN_CLIMB_CM_S,
            on_ground=ON_GROUND.get(status),
            emergency=status == mavlink.MAV_ODID_STATUS_EMERGENCY,
            height_m=None if reference is None else height,
            height_reference=reference,
            timestamp_s=None if msg.timestamp == UNKNOWN_TIMESTAMP_S else float(msg.timestamp),
            horizontal_accuracy_m=HORIZONTAL_ACCURACY_M.get(msg.horizontal_accuracy, math.nan),
        )

    def _problem(self, msg: mavlink.MAVLink_message) -> tuple[str, str] | None:
        """(reason, detail) of the first reason not to trust a location, or None."""
        if msg.status == mavlink.MAV_ODID_STATUS_REMOTE_ID_SYSTEM_FAILURE:
            # The transmitter itself says its data cannot be trusted.
            return "remote_id_system_failure", ""
        floats = (msg.altitude_barometric, msg.altitude_geodetic, msg.height, msg.timestamp)
        if not all(math.isfinite(value) for value in floats):
            return "remote_id_non_finite_value", str(floats)
        if msg.latitude == 0 and msg.longitude == 0:
            return "remote_id_position_unknown", ""
        if abs(msg.latitude * DEGE7) > 90.0:
            return "remote_id_latitude_out_of_range", f"{msg.latitude * DEGE7:.7f} deg"
        if abs(msg.longitude * DEGE7) > 180.0:
            return "remote_id_longitude_out_of_range", f"{msg.longitude * DEGE7:.7f} deg"
        if msg.altitude_barometric == UNKNOWN_ALTITUDE_M and msg.altitude_geodetic == UNKNOWN_ALTITUDE_M:
            return "remote_id_altitude_unknown", ""
        alt_msl_m, source = self._altitude(msg)
        if not MIN_ALTITUDE_M <= alt_msl_m <= MAX_ALTITUDE_M:
            return "remote_id_altitude_out_of_range", f"{alt_msl_m:.1f} m MSL ({source})"
        if msg.height != UNKNOWN_ALTITUDE_M and not MIN_ALTITUDE_M <= msg.height <= MAX_ALTITUDE_M:
            return "remote_id_height_out_of_range", f"{msg.height:.1f} m"
        if msg.timestamp != UNKNOWN_TIMESTAMP_S and not 0.0 <= msg.timestamp <= SECONDS_PER_HOUR:
            return "remote_id_timestamp_out_of_range", f"{msg.timestamp} s past the hour"
        if msg.direction > MAX_DIRECTION_CDEG and msg.direction != UNKNOWN_DIRECTION_CDEG:
            return "remote_id_direction_out_of_range", f"{msg.direction} cdeg"
        if msg.speed_horizontal > MAX_SPEED_CM_S and msg.speed_horizontal != UNKNOWN_SPEED_CM_S:
            return "remote_id_speed_out_of_range", f"{msg.speed_horizontal} cm/s"
        if abs(msg.speed_vertical) > MAX_CLIMB_CM_S and msg.speed_vertical != UNKNOWN_CLIMB_CM_S:
            return "remote_id_climb_out_of_range", f"{msg.speed_vertical} cm/s"
        return None

    def _altitude(self, msg: mavlink.MAVLink_message) -> tuple[float, str]:
        """(metres MSL, source) of a location with at least one altitude known."""
        if msg.altitude_barometric != UNKNOWN_ALTITUDE_M:
            return float(msg.altitude_barometric), "barometric"
        return msg.altitude_geodetic - self.geoid_height_m, "geodetic"


def _velocity(direction: int, speed: int, climb: int) -> tuple[float, float, float] | None:
    """(east, north, up) m/s from in-range MAVLink fields, or None when the horizontal motion is unknown."""
    # Standing still needs no direction; hovering multirotors often send none.
    if speed == UNKNOWN_SPEED_CM_S or (direction == UNKNOWN_DIRECTION_CDEG and speed != 0):
        return None
    course = math.radians(0.0 if direction == UNKNOWN_DIRECTION_CDEG else direction * CDEG)
    up = 0.0 if climb == UNKNOWN_CLIMB_CM_S else climb * CM_S
    return speed * CM_S * math.sin(course), speed * CM_S * math.cos(course), up


def transmitter(msg: mavlink.MAVLink_message) -> tuple:
    """The key a transmitter is known by: its id_or_mac when it sends one, else its system and component."""
    id_or_mac = bytes(msg.id_or_mac)
    if any(id_or_mac):
        return ("air", id_or_mac)
    return ("link", msg.get_srcSystem(), msg.get_srcComponent())


def _describe(key: tuple) -> str:
    return f"id_or_mac {key[1].rstrip(bytes(1)).hex()}" if key[0] == "air" else f"system {key[1]} component {key[2]}"
