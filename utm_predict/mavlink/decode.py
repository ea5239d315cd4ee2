"""MAVLink messages → validated Observations in the daemon's ENU frame.

This is the only module that knows MAVLink units (degE7, mm, cm/s, cdeg).
Everything it returns is SI in the local ENU frame of `geo.LocalFrame`.

ADSB_VEHICLE altitude: both altitude types (0, barometric on QNH; 1, GNSS)
are taken as altitude above mean sea level. They differ by the local pressure
offset or the geoid height, a few tens of metres that stay nearly constant
for one aircraft, and the TrajAir model was trained on barometric altitudes
handled exactly this way.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict import geo
from utm_predict.rejects import Rejects

MAX_SPEED_MS = 400.0
MIN_ALTITUDE_M = -1000.0
MAX_ALTITUDE_M = 20000.0
MAX_ICAO_ADDRESS = 0xFFFFFF
MAX_WIND_MS = 100.0

DEGE7 = 1e-7
MM = 1e-3
CM_S = 1e-2
CDEG = 1e-2


@dataclass(frozen=True, slots=True)
class Observation:
    """One position report, in SI units in the daemon's ENU frame.

    aircraft_id: ADS-B traffic by ICAO address as 6 upper-case hex digits
                 ("A1B2C3"); a UAV reporting GLOBAL_POSITION_INT as "sys<id>".
    time:        message time, Unix seconds.
    position:    (3,) metres ENU at the reference; up = altitude MSL − reference elevation.
    velocity:    (3,) m/s ENU, or None when the message has no valid velocity.
    kind:        "adsb" or "uav".
    report_age_s: ADS-B time since the receiver last heard the aircraft (tslc).
    """

    aircraft_id: str
    time: float
    position: np.ndarray
    velocity: np.ndarray | None
    kind: str
    callsign: str = ""
    report_age_s: float = 0.0


class Decoder:
    """Turns ADSB_VEHICLE and GLOBAL_POSITION_INT into Observations.

    Messages that cannot give a trustworthy position are skipped and their
    reason counted in `rejects`. Other known message types (HEARTBEAT, …)
    are normal link traffic: they are tallied in `ignored`, not rejected.
    """

    def __init__(self, frame: geo.LocalFrame, rejects: Rejects) -> None:
        self.frame = frame
        self.rejects = rejects
        self.ignored: Counter[str] = Counter()

    def decode(self, msg, time: float) -> Observation | None:
        kind = msg.get_type()
        if kind == "ADSB_VEHICLE":
            return self._adsb_vehicle(msg, time)
        if kind == "GLOBAL_POSITION_INT":
            return self._global_position_int(msg, time)
        if kind == "BAD_DATA":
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
        the air's velocity in NED, the direction it blows to.
        """
        if msg.get_type() == "WIND":
            toward = math.radians(msg.direction + 180.0)
            east, north = msg.speed * math.sin(toward), msg.speed * math.cos(toward)
        else:
            east, north = msg.wind_y, msg.wind_x
        if not (math.isfinite(east) and math.isfinite(north)) or math.hypot(east, north) > MAX_WIND_MS:
            self.rejects.add("wind_out_of_range", f"{msg.get_type()}: ({east}, {north}) m/s")
            return None
        return np.array([east, north])

    def _adsb_vehicle(self, msg, time: float) -> Observation | None:
        flags = msg.flags
        icao = msg.ICAO_address
        if icao > MAX_ICAO_ADDRESS:
            self.rejects.add("adsb_icao_out_of_range", f"ICAO address {icao:#x} has more than 24 bits")
            return None
        aircraft_id = f"{icao:06X}"
        if not flags & mavlink.ADSB_FLAGS_VALID_COORDS:
            self.rejects.add("adsb_coords_not_valid", aircraft_id)
            return None
        if not flags & mavlink.ADSB_FLAGS_VALID_ALTITUDE:
            self.rejects.add("adsb_altitude_not_valid", aircraft_id)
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
        return self._observation(aircraft_id, time, msg.lat * DEGE7, msg.lon * DEGE7, msg.altitude * MM,
                                 velocity, "adsb", callsign, float(msg.tslc))

    def _global_position_int(self, msg, time: float) -> Observation | None:
        # GLOBAL_POSITION_INT velocity is NED: north vx, east vy, down vz.
        velocity = (msg.vy * CM_S, msg.vx * CM_S, -msg.vz * CM_S)
        return self._observation(f"sys{msg.get_srcSystem()}", time, msg.lat * DEGE7, msg.lon * DEGE7,
                                 msg.alt * MM, velocity, "uav", "", 0.0)

    def _observation(self, aircraft_id: str, time: float, lat: float, lon: float, alt_m: float,
                     velocity: tuple[float, float, float] | None, kind: str, callsign: str,
                     report_age_s: float) -> Observation | None:
        values = (lat, lon, alt_m, *(velocity or ()))
        if not all(math.isfinite(v) for v in values):
            self.rejects.add("non_finite_value", f"{aircraft_id}: {values}")
            return None
        if abs(lat) > 90.0:
            self.rejects.add("latitude_out_of_range", f"{aircraft_id}: {lat:.7f} deg")
            return None
        if abs(lon) > 180.0:
            self.rejects.add("longitude_out_of_range", f"{aircraft_id}: {lon:.7f} deg")
            return None
        if lat == 0.0 and lon == 0.0:
            # What a GPS without a fix reports; no aircraft of ours is there.
            self.rejects.add("null_island", aircraft_id)
            return None
        if not MIN_ALTITUDE_M <= alt_m <= MAX_ALTITUDE_M:
            self.rejects.add("altitude_out_of_range", f"{aircraft_id}: {alt_m:.1f} m MSL")
            return None
        if velocity is not None and math.hypot(*velocity) > MAX_SPEED_MS:
            self.rejects.add("speed_out_of_range", f"{aircraft_id}: {math.hypot(*velocity):.1f} m/s")
            return None
        position = self.frame.to_enu(lat, lon, alt_m)
        position.flags.writeable = False
        if velocity is not None:
            velocity = np.array(velocity)
            velocity.flags.writeable = False
        return Observation(aircraft_id, float(time), position, velocity, kind, callsign, report_age_s)
