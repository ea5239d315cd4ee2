"""The ground floor: the types every stage shares. It imports nothing of the project.

- `AircraftClass`: what an aircraft is (the airspace rules read it).
- `Observation`: one validated position report, SI units in the daemon's ENU frame.
- `AircraftId`: who a report or a track is, typed: ADS-B traffic by ICAO address,
  a UAV on our own link by its system id and link, a Remote ID UAS by its UAS
  id, and the suspect twin of an id heard from two places at once. Its text
  ("A1B2C3", "sys7", "sys7@2", "rid:<UAS id>", "A1B2C3~2") is for people and
  files only: the program never reads its own back (`AircraftId.from_text`
  reads what a user writes).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

TWIN_SUFFIX = "~2"
MAX_ICAO_ADDRESS = 0xFFFFFF
MAX_SYSTEM_ID = 255
# What a user writes for a UAV on our link: "sys7", or "sys7@2" for the second link (no leading zeros).
_OWN_UAV_TEXT = re.compile(r"sys(0|[1-9][0-9]*)(?:@([2-9]|[1-9][0-9]+))?")
_ICAO_TEXT = re.compile(r"[0-9A-Fa-f]{6}")


class AircraftClass(str, Enum):
    UAV = "uav"
    ROTORCRAFT = "rotorcraft"
    GLIDER = "glider"  # gliders, ultralights, hang gliders, paragliders, parachutists
    BALLOON = "balloon"  # lighter than air
    LIGHT = "light"  # ADS-B "light": under 15,500 lb
    SMALL = "small"  # 15,500 to 75,000 lb
    LARGE = "large"  # over 75,000 lb, heavy, high vortex, high performance
    SURFACE = "surface"  # surface vehicles
    OBSTACLE = "obstacle"  # point obstacles
    UNKNOWN = "unknown"  # ADS-B without an emitter category: treated as manned

    @property
    def manned(self) -> bool:
        return self not in _NOT_MANNED

    @property
    def hovers(self) -> bool:
        return self in (AircraftClass.ROTORCRAFT, AircraftClass.BALLOON)


_NOT_MANNED = frozenset({AircraftClass.UAV, AircraftClass.SURFACE, AircraftClass.OBSTACLE})


@dataclass(frozen=True, slots=True)
class AircraftId:
    """Who a report or a track is.

    source:    "adsb", "own_uav" or "remote_id", as `Observation.source`.
    icao:      the 24-bit ICAO address of ADS-B traffic, else None.
    system_id: the MAVLink system id of a UAV on our own link, else None.
    uas_id:    the UAS id text a Remote ID transmitter sends, else None.
    link:      the 0-based input link of a UAV on our own link (system ids are per link); 0 otherwise.
    twin:      the suspect second track of an id heard from two places at once.

    One address field per source rather than one shared one, so that a reader
    (COLLISION wants an ICAO address or a system id) takes the field it needs
    and cannot mistake one kind of number for another.

    str() is the id's text: "A1B2C3", "sys7", "sys7@2" (second link),
    "rid:<UAS id>", and "~2" after any of them for a twin. The text is not
    unique (a Remote ID may send "X~2" as its UAS id), so ids are told apart by
    their fields. They sort by their text, as the text ids they replace did, so
    every ordered output stays the same; ids of the same text sort by their fields.
    Build them with `adsb`, `own_uav`, `remote_id`, `twin_of` or `from_text`.
    """

    source: str
    icao: int | None = None
    system_id: int | None = None
    uas_id: str | None = None
    link: int = 0
    twin: bool = False
    # Derived once: ids are compared, hashed and rendered far more often than built.
    _text: str = field(init=False, repr=False, compare=False)
    _order: tuple = field(init=False, repr=False, compare=False)
    _hash: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        fields = (self.source, self.icao, self.system_id, self.uas_id, self.link, self.twin)
        if self.source == "adsb" and self.system_id is None and self.uas_id is None and self.link == 0 \
                and isinstance(self.icao, int) and 0 <= self.icao <= MAX_ICAO_ADDRESS:
            text = f"{self.icao:06X}"
        elif self.source == "own_uav" and self.icao is None and self.uas_id is None \
                and isinstance(self.system_id, int) and 0 <= self.system_id <= MAX_SYSTEM_ID and self.link >= 0:
            text = f"sys{self.system_id}" if self.link == 0 else f"sys{self.system_id}@{self.link + 1}"
        elif self.source == "remote_id" and self.icao is None and self.system_id is None and self.link == 0 \
                and isinstance(self.uas_id, str) and self.uas_id:
            text = f"rid:{self.uas_id}"
        else:
            raise ValueError(f"not an aircraft id: {fields!r}")
        if self.twin:
            text += TWIN_SUFFIX
        object.__setattr__(self, "_text", text)
        object.__setattr__(self, "_order", (text, self.source, -1 if self.icao is None else self.icao,
                                            -1 if self.system_id is None else self.system_id,
                                            self.uas_id or "", self.link, self.twin))
        object.__setattr__(self, "_hash", hash(fields))

    @classmethod
    def adsb(cls, icao: int) -> AircraftId:
        return cls("adsb", icao=icao)

    @classmethod
    def own_uav(cls, system_id: int, link: int = 0) -> AircraftId:
        return cls("own_uav", system_id=system_id, link=link)

    @classmethod
    def remote_id(cls, uas_id: str) -> AircraftId:
        return cls("remote_id", uas_id=uas_id)

    @classmethod
    def from_text(cls, text: str) -> AircraftId:
        """The id a user wrote (a config pair, a command-line argument), in the form str() gives.

        An ICAO address may be written in either case. A trailing "~2" names a twin, so a
        Remote ID whose UAS id itself ends in "~2" cannot be written: the text cannot tell.
        Raises ValueError for text that names no aircraft."""
        body, twin = (text[:-len(TWIN_SUFFIX)], True) if text.endswith(TWIN_SUFFIX) else (text, False)
        if body.startswith("rid:") and len(body) > len("rid:"):
            return cls("remote_id", uas_id=body[len("rid:"):], twin=twin)
        if own := _OWN_UAV_TEXT.fullmatch(body):
            system_id = int(own[1])
            if system_id <= MAX_SYSTEM_ID:
                return cls("own_uav", system_id=system_id, link=int(own[2]) - 1 if own[2] else 0, twin=twin)
        if _ICAO_TEXT.fullmatch(body):
            return cls("adsb", icao=int(body, 16), twin=twin)
        raise ValueError(f"not an aircraft id: {text!r} (an ICAO address as 6 hex digits, sys<system id>, "
                         f"sys<system id>@<link>, rid:<UAS id>, any of them with {TWIN_SUFFIX} for a twin)")

    def twin_of(self) -> AircraftId:
        """The suspect second track of this id."""
        if self.twin:
            raise ValueError(f"{self} is a twin already")
        return AircraftId(self.source, self.icao, self.system_id, self.uas_id, self.link, True)

    @property
    def base(self) -> AircraftId:
        """The id a (possibly suspect) track reports under."""
        return AircraftId(self.source, self.icao, self.system_id, self.uas_id, self.link) if self.twin else self

    def __str__(self) -> str:
        return self._text

    def __hash__(self) -> int:
        return self._hash

    def __lt__(self, other: AircraftId) -> bool:
        return self._order < other._order if isinstance(other, AircraftId) else NotImplemented

    def __le__(self, other: AircraftId) -> bool:
        return self._order <= other._order if isinstance(other, AircraftId) else NotImplemented

    def __gt__(self, other: AircraftId) -> bool:
        return self._order > other._order if isinstance(other, AircraftId) else NotImplemented

    def __ge__(self, other: AircraftId) -> bool:
        return self._order >= other._order if isinstance(other, AircraftId) else NotImplemented


@dataclass(frozen=True, slots=True)
class Observation:
    """One position report, in SI units in the daemon's ENU frame.

    aircraft_id: see the module notes.
    time:        when the position was true, Unix seconds: message time, less the
                 ADS-B receiver's time since it last heard the aircraft (tslc).
    position:    (3,) metres ENU at the reference; up = altitude MSL − reference elevation.
    velocity:    (3,) m/s ENU, or None when the message has no valid velocity.
    source:      "adsb", "own_uav" (GLOBAL_POSITION_INT) or "remote_id".
    aircraft_class: what the aircraft is.
    reported_on_ground: the aircraft's own link (EXTENDED_SYS_STATE) or Remote ID says it is on the ground.
    height_above_takeoff_m: height over its take-off point, NaN when not reported.
    parked:      a UAV whose own autopilot says it is disarmed and not in the air (airspace rule 2).
    armed:       a UAV whose own autopilot says it is armed: airborne where it stands (airspace rule 2).
    horizontal_accuracy_m: the 95 % horizontal position bound the message declares,
                 NaN when it declares none (the tracker then assumes its source's).
    sender:      (link, MAVLink system id) of the packet that carried it: who vouches for it.
    """

    aircraft_id: AircraftId
    time: float
    position: np.ndarray
    velocity: np.ndarray | None
    source: str
    aircraft_class: AircraftClass
    callsign: str = ""
    reported_on_ground: bool = False
    height_above_takeoff_m: float = math.nan
    horizontal_accuracy_m: float = math.nan
    sender: tuple[int, int] = (0, 0)
    parked: bool = False
    armed: bool = False
