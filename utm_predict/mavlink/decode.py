"""MAVLink messages → validated Observations in the daemon's ENU frame.

This module (with `remote_id`, for the Remote ID messages) is the only one
that knows MAVLink units (degE7, mm, cm/s, cdeg). Everything it returns is SI
in the local ENU frame of `geo.LocalFrame`.

ADSB_VEHICLE altitude: both altitude types (0, barometric on QNH; 1, GNSS)
are taken as altitude above mean sea level. They differ by the local pressure
offset or the geoid height, a few tens of metres that stay nearly constant
for one aircraft, and the TrajAir model was trained on barometric altitudes
handled exactly this way.

Every report carries what the aircraft is (`airspace.AircraftClass`): a UAV
for GLOBAL_POSITION_INT (a vehicle on our own link) and Remote ID, the
emitter type for ADS-B. A UAV on our link also states whether it is armed
(HEARTBEAT) and whether it is on the ground (EXTENDED_SYS_STATE landed
state); its reports carry what that makes of it by airspace rule 2: armed,
parked, or reported on the ground.
"""

from __future__ import annotations

import functools
import math
from collections import Counter
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict import geo
from utm_predict.core import MAX_ICAO_ADDRESS, AircraftClass, AircraftId, Observation
from utm_predict.mavlink import remote_id
from utm_predict.mavlink.fields import CDEG, CM_S, DEGE7, MAX_ALTITUDE_M, MAX_SPEED_MS, MIN_ALTITUDE_M, MM
from utm_predict.rejects import Rejects

if TYPE_CHECKING:
    from utm_predict.config import Config

MAX_WIND_MS = 100.0
# No wind field (degrees, m/s) is sane beyond this; it bounds the arithmetic on it too.
MAX_WIND_FIELD = 1000.0

# Each id is built once, not per message: the ingest decodes tens of thousands a second. Bounded,
# since a flood can invent addresses without end.
ID_CACHE_SIZE = 4096
_adsb_id = functools.lru_cache(maxsize=ID_CACHE_SIZE)(AircraftId.adsb)
_own_uav_id = functools.lru_cache(maxsize=ID_CACHE_SIZE)(AircraftId.own_uav)

EMITTER_CLASSES = {
    mavlink.ADSB_EMITTER_TYPE_LIGHT: AircraftClass.LIGHT,
    mavlink.ADSB_EMITTER_TYPE_SMALL: AircraftClass.SMALL,
    mavlink.ADSB_EMITTER_TYPE_LARGE: AircraftClass.LARGE,
    mavlink.ADSB_EMITTER_TYPE_HIGH_VORTEX_LARGE: AircraftClass.LARGE,
    mavlink.ADSB_EMITTER_TYPE_HEAVY: AircraftClass.LARGE,
    mavlink.ADSB_EMITTER_TYPE_HIGHLY_MANUV: AircraftClass.LARGE,
    mavlink.ADSB_EMITTER_TYPE_ROTOCRAFT: AircraftClass.ROTORCRAFT,
    mavlink.ADSB_EMITTER_TYPE_GLIDER: AircraftClass.GLIDER,
    mavlink.ADSB_EMITTER_TYPE_ULTRA_LIGHT: AircraftClass.GLIDER,
    mavlink.ADSB_EMITTER_TYPE_PARACHUTE: AircraftClass.GLIDER,
    mavlink.ADSB_EMITTER_TYPE_LIGHTER_AIR: AircraftClass.BALLOON,
    mavlink.ADSB_EMITTER_TYPE_UAV: AircraftClass.UAV,
    mavlink.ADSB_EMITTER_TYPE_EMERGENCY_SURFACE: AircraftClass.SURFACE,
    mavlink.ADSB_EMITTER_TYPE_SERVICE_SURFACE: AircraftClass.SURFACE,
    mavlink.ADSB_EMITTER_TYPE_POINT_OBSTACLE: AircraftClass.OBSTACLE,
}  # the rest (no information, unassigned, space vehicle) are UNKNOWN
LANDED_STATES = {mavlink.MAV_LANDED_STATE_ON_GROUND: True, mavlink.MAV_LANDED_STATE_IN_AIR: False,
                 mavlink.MAV_LANDED_STATE_TAKEOFF: False, mavlink.MAV_LANDED_STATE_LANDING: False}
# A HEARTBEAT's armed flag holds this long: MAVLink links count a system lost after four or five
# missed 1 Hz heartbeats, and a stale "disarmed" must not keep a UAV that took off since parked.
HEARTBEAT_TIMEOUT_S = 5.0


class Decoder:
    """Turns ADSB_VEHICLE, GLOBAL_POSITION_INT and OPEN_DRONE_ID_LOCATION into Observations.

    Messages that cannot give a trustworthy position are skipped and their
    reason counted in `rejects`. HEARTBEAT and EXTENDED_SYS_STATE update what
    a UAV's link says of it; they and the other known message types are
    normal link traffic, tallied in `ignored`, not rejected.

    max_report_age_s: ADS-B reports heard longer ago than this (tslc) are rejected.
    min_height_m: reports lower than this height above the reference are rejected.
    geoid_height_m: the geoid undulation at the reference, for Remote ID's geodetic altitude.
    area_radius_m: reports farther than this horizontally from the reference are rejected.
    """

    def __init__(self, frame: geo.LocalFrame, rejects: Rejects, *, max_report_age_s: float = math.inf,
                 min_height_m: float = -math.inf, geoid_height_m: float = 0.0,
                 area_radius_m: float = math.inf) -> None:
        self.frame = frame
        self.rejects = rejects
        self._remote_id = remote_id.RemoteIdDecoder(rejects, geoid_height_m=geoid_height_m)
        self.max_report_age_s = max_report_age_s
        self.area_radius_m = area_radius_m
        self.min_altitude_m = frame.elevation_m + min_height_m
        self.ignored: Counter[str] = Counter()
        # (UAV id, component id) → what that autopilot last said: (time heard, armed), and landed.
        # Keyed by link and component too, so no other sender's word is taken for the one that
        # reports the position.
        self._armed: dict[tuple[AircraftId, int], tuple[float, bool]] = {}
        self._landed: dict[tuple[AircraftId, int], bool] = {}
        # The WGS84 latitude and longitude of the last report `decode` accepted, as reported: what
        # the cluster's gateway routes on, without converting the frame's position back.
        self.reported_lat_lon: tuple[float, float] | None = None

    @classmethod
    def from_config(cls, cfg: "Config", rejects: Rejects) -> "Decoder":
        frame = geo.LocalFrame(cfg.reference.lat, cfg.reference.lon, cfg.reference.elevation_m)
        return cls(frame, rejects, max_report_age_s=cfg.tracking.max_report_age_s,
                   min_height_m=cfg.tracking.min_height_m, geoid_height_m=cfg.reference.geoid_height_m,
                   area_radius_m=cfg.reference.area_radius_km * 1000.0)

    def decode(self, msg, time: float, link: int = 0) -> Observation | None:
        """One message received at `time` on input link number `link` (0-based)."""
        kind = msg.get_type()
        if kind == "ADSB_VEHICLE":
            return self._adsb_vehicle(msg, time, link)
        if kind == "GLOBAL_POSITION_INT":
            return self._global_position_int(msg, time, link)
        if kind in remote_id.MESSAGE_TYPES:
            return self._remote_id_report(self._remote_id.decode(msg), time, (link, msg.get_srcSystem()))
        if kind == "HEARTBEAT":
            self._heartbeat(msg, time, link)
        elif kind == "EXTENDED_SYS_STATE":
            self._extended_sys_state(msg, link)
        if kind in ("HEARTBEAT", "EXTENDED_SYS_STATE"):
            self.ignored[kind] += 1
        elif kind == "BAD_DATA":
            self.rejects.add("bad_data", getattr(msg, "reason", ""))
        elif kind.startswith("UNKNOWN_"):
            # pymavlink names a message id missing from the dialect UNKNOWN_<id>.
            self.rejects.add("unknown_message_type", kind)
        else:
            self.ignored[kind] += 1
        return None

    def wind(self, msg) -> np.ndarray | None:
        """WIND or WIND_COV → (east, north) m/s velocity of the air mass, or None (counted) when unusable.

        WIND (ArduPilot) gives the direction the wind comes from; WIND_COV gives
        the air's velocity in NED, the direction it blows to. Every field is checked before
        any arithmetic: an infinite direction has no sine.
        """
        if msg.get_type() == "WIND":
            fields = (msg.direction, msg.speed)
        else:
            fields = (msg.wind_x, msg.wind_y)
        if not all(math.isfinite(v) and abs(v) <= MAX_WIND_FIELD for v in fields) or abs(fields[1]) > MAX_WIND_MS:
            self.rejects.add("wind_out_of_range", f"{msg.get_type()}: {fields}")
            return None
        if msg.get_type() == "WIND":
            toward = math.radians(msg.direction + 180.0)
            east, north = msg.speed * math.sin(toward), msg.speed * math.cos(toward)
        else:
            east, north = msg.wind_y, msg.wind_x
        if math.hypot(east, north) > MAX_WIND_MS:
            self.rejects.add("wind_out_of_range", f"{msg.get_type()}: ({east}, {north}) m/s")
            return None
        return np.array([east, north])

    def _adsb_vehicle(self, msg, time: float, link: int) -> Observation | None:
        flags = msg.flags
        icao = msg.ICAO_address
        if icao > MAX_ICAO_ADDRESS:
            self.rejects.add("adsb_icao_out_of_range", f"ICAO address {icao:#x} has more than 24 bits")
            return None
        if icao == 0:
            # Not an address anyone is assigned: every such transmitter would merge into one track.
            self.rejects.add("adsb_icao_zero", "ICAO address 0 identifies no aircraft")
            return None
        aircraft_id = _adsb_id(icao)
        if msg.tslc > self.max_report_age_s:
            self.rejects.add("adsb_report_too_old", f"{aircraft_id} last heard {msg.tslc} s before the report")
            return None
        if not flags & mavlink.ADSB_FLAGS_VALID_COORDS:
            self.rejects.add("adsb_coords_not_valid", str(aircraft_id))
            return None
        if not flags & mavlink.ADSB_FLAGS_VALID_ALTITUDE:
            self.rejects.add("adsb_altitude_not_valid", str(aircraft_id))
            return None
        velocity = None
        # A horizontal speed without a course has no direction. VALID_VELOCITY
        # covers ver_velocity too, as in the message's original definition;
        # senders that set only VERTICAL_VELOCITY_VALID are rare.
        if flags & mavlink.ADSB_FLAGS_VALID_VELOCITY and flags & mavlink.ADSB_FLAGS_VALID_HEADING:
            speed = msg.hor_velocity * CM_S
            course = math.radians(msg.heading * CDEG)
            velocity = (speed * math.sin(course), speed * math.cos(course), msg.ver_velocity * CM_S)
        callsign = ""
        if flags & mavlink.ADSB_FLAGS_VALID_CALLSIGN:
            callsign = msg.callsign.decode("ascii", "replace") if isinstance(msg.callsign, bytes) else msg.callsign
            callsign = callsign.strip("\x00 ")
        return self._observation(aircraft_id, time - msg.tslc, msg.lat * DEGE7, msg.lon * DEGE7,
                                 msg.altitude * MM, velocity, "adsb",
                                 EMITTER_CLASSES.get(msg.emitter_type, AircraftClass.UNKNOWN), callsign,
                                 sender=(link, msg.get_srcSystem()))

    def _global_position_int(self, msg, time: float, link: int) -> Observation | None:
        # GLOBAL_POSITION_INT velocity is NED: north vx, east vy, down vz.
        velocity = (msg.vy * CM_S, msg.vx * CM_S, -msg.vz * CM_S)
        aircraft_id = _own_uav_id(msg.get_srcSystem(), link)
        autopilot = (aircraft_id, msg.get_srcComponent())
        heard = self._armed.get(autopilot)
        # Unknown (None) when its autopilot has sent no HEARTBEAT, or none lately.
        armed = heard[1] if heard is not None and abs(time - heard[0]) <= HEARTBEAT_TIMEOUT_S else None
        landed = self._landed.get(autopilot)  # None: undefined or never sent
        # Disarmed but in the air (a motor cut, a lagging landing detector) is not parked: rule 2.
        parked = armed is False and landed is not False
        return self._observation(aircraft_id, time, msg.lat * DEGE7, msg.lon * DEGE7, msg.alt * MM, velocity,
                                 "own_uav", AircraftClass.UAV, "", landed is True, msg.relative_alt * MM,
                                 sender=(link, msg.get_srcSystem()), parked=parked, armed=armed is True)

    def _remote_id_report(self, report: remote_id.RemoteIdReport | None, time: float,
                          sender: tuple[int, int]) -> Observation | None:
        if report is None:
            return None  # a basic id, or a location rejected and counted
        # Every Remote ID aircraft is a UAS, whatever its UA type.
        return self._observation(report.aircraft_id, time, report.lat_deg, report.lon_deg, report.alt_msl_m,
                                 report.velocity_enu_ms, "remote_id", AircraftClass.UAV, "",
                                 report.on_ground is True,
                                 math.nan if report.height_m is None else report.height_m,
                                 report.horizontal_accuracy_m, sender)

    def _heartbeat(self, msg, time: float, link: int) -> None:
        # Ground stations, ADS-B receivers and companions send heartbeats too; only an autopilot's is the vehicle's.
        if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return
        self._armed[(_own_uav_id(msg.get_srcSystem(), link), msg.get_srcComponent())] = (
            time, bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED))

    def _extended_sys_state(self, msg, link: int) -> None:
        autopilot = (_own_uav_id(msg.get_srcSystem(), link), msg.get_srcComponent())
        landed = LANDED_STATES.get(msg.landed_state)
        if landed is None:
            self._landed.pop(autopilot, None)  # undefined: as if it sent none
        else:
            self._landed[autopilot] = landed

    def _observation(self, aircraft_id: AircraftId, time: float, lat: float, lon: float, alt_m: float,
                     velocity: tuple[float, float, float] | None, source: str, aircraft_class: AircraftClass,
                     callsign: str, reported_on_ground: bool = False,
                     height_above_takeoff_m: float = math.nan, horizontal_accuracy_m: float = math.nan,
                     sender: tuple[int, int] = (0, 0), *, parked: bool = False,
                     armed: bool = False) -> Observation | None:
        total = lat + lon + alt_m + (velocity[0] + velocity[1] + velocity[2] if velocity is not None else 0.0)
        if total - total != 0.0:  # NaN for a NaN or an infinity anywhere in the sum
            self.rejects.add("non_finite_value", f"{aircraft_id}: {(lat, lon, alt_m, *(velocity or ()))}")
            return None
        if abs(lat) > 90.0:
            self.rejects.add("latitude_out_of_range", f"{aircraft_id}: {lat:.7f} deg")
            return None
        if abs(lon) > 180.0:
            self.rejects.add("longitude_out_of_range", f"{aircraft_id}: {lon:.7f} deg")
            return None
        if lat == 0.0 and lon == 0.0:
            # What a GPS without a fix reports; no aircraft of ours is there.
            self.rejects.add("null_island", str(aircraft_id))
            return None
        if not MIN_ALTITUDE_M <= alt_m <= MAX_ALTITUDE_M:
            self.rejects.add("altitude_out_of_range", f"{aircraft_id}: {alt_m:.1f} m MSL")
            return None
        if alt_m < self.min_altitude_m:
            self.rejects.add("altitude_below_field", f"{aircraft_id}: {alt_m:.1f} m MSL, "
                                                     f"{self.frame.elevation_m - alt_m:.0f} m below the reference")
            return None
        if velocity is not None and math.hypot(*velocity) > MAX_SPEED_MS:
            self.rejects.add("speed_out_of_range", f"{aircraft_id}: {math.hypot(*velocity):.1f} m/s")
            return None
        east, north, up = self.frame.point_to_enu(lat, lon, alt_m)
        if east * east + north * north > self.area_radius_m * self.area_radius_m:
            # Far outside the site: not our traffic, and a flat frame that far out is distorted.
            self.rejects.add("outside_site_area", f"{aircraft_id}: {math.hypot(east, north) / 1000:.0f} km "
                                                  f"from the reference")
            return None
        position = np.array((east, north, up))
        position.flags.writeable = False
        self.reported_lat_lon = (lat, lon)
        if velocity is not None:
            velocity = np.array(velocity)
            velocity.flags.writeable = False
        return Observation(aircraft_id, float(time), position, velocity, source, aircraft_class, callsign,
                           reported_on_ground, float(height_above_takeoff_m), float(horizontal_accuracy_m), sender,
                           parked, armed)
