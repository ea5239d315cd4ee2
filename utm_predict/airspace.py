"""The airspace rules: what each aircraft is, who is on the ground, which pairs can conflict,
the separation minima of each pair and when two tracks are one aircraft.

Every rule that decides whether a pair of aircraft can be a conflict lives
here. The daemon (tracking, conflict detection) and every scorer
(`alert_quality`) call these functions, so an alert and the truth it is
judged against always follow the same rules.

The rules, in full:

1. Class. Every aircraft has an `AircraftClass`: a UAV reporting on our own
   MAVLink link (GLOBAL_POSITION_INT) or by Remote ID is a UAV; ADS-B traffic
   takes the class of its emitter type (decode.py maps it).
2. On the ground.
   - A UAV on our own link is first what its autopilot's last HEARTBEAT
     says, for `decode.HEARTBEAT_TIMEOUT_S` after it, and only one from the
     link, system id and component id that send its position (a HEARTBEAT
     from anywhere else speaks for nobody here):
     - armed (MAV_MODE_FLAG_SAFETY_ARMED): airborne where it stands, whatever
       its landed state or height above take-off says: it may leave the pad
       any second.
     - disarmed, with EXTENDED_SYS_STATE ON_GROUND, undefined or never sent:
       parked. A parked UAV is on the ground and conflicts with nothing
       (rule 3): disarmed on the ground, it cannot leave.
     - disarmed while EXTENDED_SYS_STATE says in the air (taking off,
       flying, landing): the link contradicts itself, and the safe reading
       is airborne: an autopilot disarms in the air when its motors are cut
       and the UAV falls, and a landing detector that lags a touchdown costs
       at most an alert. It is not parked, and is judged as below.
   - A UAV whose armed state is unknown (Remote ID only, no HEARTBEAT or none
     lately) or that is disarmed in the air: on the ground when its link or
     Remote ID says so (EXTENDED_SYS_STATE ON_GROUND, Remote ID status
     "ground"), or when it reports a height above its take-off point under
     `UAV_LANDED_HEIGHT_M` and does not move; otherwise airborne. On the
     ground it is still judged against airborne traffic: nothing says it
     cannot leave.
   - Never from a height band: small UAVs fly low and slow.
   - Manned fixed-wing traffic (and unknown ADS-B traffic): slower than
     `ground.max_speed_ms` and lower than `ground.max_height_m` above the
     reference (pressure altitude is coarse, so the band is wide).
   - Rotorcraft and balloons hover, so they count as on the ground only when
     also nearly still (`ground.rotorcraft_max_speed_ms`).
   - Surface vehicles and point obstacles are always on the ground.
3. Pairs that are never a conflict: any pair with a parked UAV (like a
   parked aircraft, even under an airborne manned one); two aircraft on the
   ground; a manned aircraft on the ground and a manned aircraft at field
   level (a take-off or landing roll past it: runway traffic, which airborne
   separation does not govern); two tracks of one aircraft (rule 5); an id
   and its suspect twin (`twin_pairs`: one id heard from two places at once,
   one of which is not there), each still judged against every other
   aircraft. Nothing else is excluded: a UAV on the ground but not parked
   against a manned aircraft on its take-off roll is judged.
4. Minima: `separation_uas` when neither aircraft is manned (UAV, surface
   vehicle or obstacle against one another), `separation` for every pair
   with a manned aircraft, unknown ADS-B traffic counting as manned.
5. One aircraft, one track. Two tracks from different sources (our link,
   Remote ID, ADS-B) are one aircraft when the config maps their ids
   (`identity.same_aircraft`), or when neither declares a manned class and
   they have stayed together (within `identity.fuse_horizontal_m`,
   `fuse_vertical_m` and `fuse_speed_ms`) at every cycle since both were
   tracked, for `identity.fuse_after_s`. While such a pair is still together
   from its start it is "pending" and does not alert against itself. Two
   aircraft that were ever apart are never fused: converging aircraft alert.
6. A full track table (`tracking.max_aircraft`) keeps, whatever their
   distance, confirmed airborne tracks first, then airborne before grounded
   (a parked UAV is grounded), moving before stationary, confirmed before
   unconfirmed, then the tracks with more reports and the most recent
   (`keep_rank`). A new id takes the place of the lowest-ranked track only
   when it outranks it, so it never evicts a confirmed airborne track: forged
   ids, parked or new each second, cannot buy a real aircraft's place.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from utm_predict.config import Config, Ground, Identity, Separation
from utm_predict.core import AircraftClass, AircraftId

# A UAV reporting less than this height above its take-off point, and slower than
# UAV_STILL_SPEED_MS, sits on its pad: GNSS/baro height noise is about a metre.
UAV_LANDED_HEIGHT_M = 1.5
UAV_STILL_SPEED_MS = 0.5
# Rule 6: a track is confirmed after this many reports taken over at least this long (a
# forged id must keep its story up for seconds), and moving above this speed.
CONFIRM_REPORTS = 4
CONFIRM_AFTER_S = 3.0
MOVING_SPEED_MS = 1.0


_ALWAYS_ON_GROUND = frozenset({AircraftClass.SURFACE, AircraftClass.OBSTACLE})


@dataclass(frozen=True)
class AirspaceState:
    """Per-aircraft facts the pair rules read, at one time (all (A,) bool)."""

    on_ground: np.ndarray
    manned_at_field_level: np.ndarray  # manned and below ground.max_height_m, at any speed
    manned: np.ndarray
    parked: np.ndarray  # a UAV its own link says is disarmed on the ground: in no conflict (also on_ground)

    def __len__(self) -> int:
        return len(self.on_ground)


class AirspaceRules:
    """The rules above for one config's separation, UAS separation and ground settings."""

    def __init__(self, separation: Separation, separation_uas: Separation, ground: Ground) -> None:
        self.separation = separation
        self.separation_uas = separation_uas
        self.ground = ground
        # The broad phase needs one volume that holds both.
        self.widest = Separation(horizontal_m=max(separation.horizontal_m, separation_uas.horizontal_m),
                                 vertical_m=max(separation.vertical_m, separation_uas.vertical_m))

    @classmethod
    def from_config(cls, cfg: Config) -> "AirspaceRules":
        return cls(cfg.separation, cfg.separation_uas, cfg.ground)

    def state(self, classes: Sequence[AircraftClass], height_m: np.ndarray, speed_ms: np.ndarray,
              reported_on_ground: np.ndarray, height_above_takeoff_m: np.ndarray,
              parked: np.ndarray | None = None, armed: np.ndarray | None = None) -> AirspaceState:
        """Rule 2 for A aircraft.

        height_m: (A,) m above the reference elevation. speed_ms: (A,) m/s, NaN when unknown
        (an unknown speed is not slow). reported_on_ground: (A,) bool, the aircraft's own
        link or Remote ID says it is on the ground. height_above_takeoff_m: (A,) m, NaN when
        the aircraft does not report one. parked, armed: (A,) bool, what a UAV's own autopilot
        says (`Observation.parked`, `.armed`); None: nobody's says anything.
        """
        height_m = np.asarray(height_m, dtype=float)
        speed_ms = np.asarray(speed_ms, dtype=float)
        uav = np.fromiter((c is AircraftClass.UAV for c in classes), bool, len(classes))
        armed = uav & (False if armed is None else np.asarray(armed, bool))
        parked = uav & ~armed & (False if parked is None else np.asarray(parked, bool))
        manned = np.fromiter((c.manned for c in classes), bool, len(classes))
        hovers = np.fromiter((c.hovers for c in classes), bool, len(classes))
        fixed = np.fromiter((c in _ALWAYS_ON_GROUND for c in classes), bool, len(classes))
        with np.errstate(invalid="ignore"):
            at_field_level = height_m < self.ground.max_height_m
            max_speed = np.where(hovers, self.ground.rotorcraft_max_speed_ms, self.ground.max_speed_ms)
            manned_on_ground = manned & at_field_level & (speed_ms < max_speed)
            uav_on_ground = uav & ~armed & (parked | np.asarray(reported_on_ground, bool)
                                            | ((np.asarray(height_above_takeoff_m, float) < UAV_LANDED_HEIGHT_M)
                                               & (speed_ms < UAV_STILL_SPEED_MS)))
        return AirspaceState(manned_on_ground | uav_on_ground | fixed, manned & at_field_level, manned, parked)

    def on_ground(self, aircraft_class: AircraftClass, height_m: float, speed_ms: float, reported_on_ground: bool,
                  height_above_takeoff_m: float, parked: bool = False, armed: bool = False) -> bool:
        """Rule 2 for one aircraft, as `state` decides it, without arrays (a new track at a full table)."""
        if aircraft_class in _ALWAYS_ON_GROUND:
            return True
        if aircraft_class is AircraftClass.UAV:
            return not armed and (bool(parked) or bool(reported_on_ground)
                                  or (height_above_takeoff_m < UAV_LANDED_HEIGHT_M and speed_ms < UAV_STILL_SPEED_MS))
        max_speed = self.ground.rotorcraft_max_speed_ms if aircraft_class.hovers else self.ground.max_speed_ms
        return aircraft_class.manned and height_m < self.ground.max_height_m and speed_ms < max_speed

    def may_conflict(self, state: AirspaceState, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Rule 3 (without rule 5, which the tracker applies): (P,) bool for index pairs i, j."""
        g, f, parked = state.on_ground, state.manned_at_field_level, state.parked
        manned_on_ground = g & state.manned
        return ~(parked[i] | parked[j] | (g[i] & g[j]) | (manned_on_ground[i] & f[j]) | (f[i] & manned_on_ground[j]))

    def minima(self, state: AirspaceState, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rule 4: (horizontal m, vertical m), each (P,), for index pairs i, j."""
        manned = state.manned[i] | state.manned[j]
        return (np.where(manned, self.separation.horizontal_m, self.separation_uas.horizontal_m),
                np.where(manned, self.separation.vertical_m, self.separation_uas.vertical_m))


def may_fuse(aircraft_class: AircraftClass) -> bool:
    """Whether a track of this class may be fused automatically: it does not declare itself manned.

    Unknown ADS-B traffic may be a UAV's own ADS-B Out without an emitter category.
    """
    return aircraft_class is AircraftClass.UAV or aircraft_class is AircraftClass.UNKNOWN


def may_be_one_aircraft(source_a: str, class_a: AircraftClass, source_b: str, class_b: AircraftClass) -> bool:
    """Rule 5's precondition for automatic fusion: different sources, neither declares itself manned."""
    return source_a != source_b and may_fuse(class_a) and may_fuse(class_b)


def together(identity: Identity, gap_m: np.ndarray, velocity_gap_ms: np.ndarray) -> np.ndarray:
    """Rule 5's test of one instant: (P, 3) position gaps, (P, 3) velocity gaps → (P,) bool."""
    gap_m, velocity_gap_ms = np.asarray(gap_m, float), np.asarray(velocity_gap_ms, float)
    return ((np.hypot(gap_m[:, 0], gap_m[:, 1]) <= identity.fuse_horizontal_m)
            & (np.abs(gap_m[:, 2]) <= identity.fuse_vertical_m)
            & (np.linalg.norm(velocity_gap_ms, axis=1) <= identity.fuse_speed_ms))


# Which source's track survives a fusion: our own link is the most precise, then Remote ID.
SOURCE_PRIORITY = {"own_uav": 0, "remote_id": 1, "adsb": 2}


def twin_pairs(ids: Sequence[AircraftId]) -> np.ndarray:
    """Rule 3's twins: (P, 2) index pairs of an id and its suspect twin, both in `ids`."""
    index = {a: k for k, a in enumerate(ids)}
    pairs = [(index[a.base], k) for k, a in enumerate(ids) if a.twin and a.base in index]
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def confirmed(reports: int, span_s: float) -> bool:
    """Rule 6: several reports consistent with the track, over some seconds."""
    return reports >= CONFIRM_REPORTS and span_s >= CONFIRM_AFTER_S


def keep_rank(is_confirmed: bool, on_ground: bool, speed_ms: float, reports: int, last_time: float) -> tuple:
    """Rule 6: the order in which a full track table keeps its tracks; the lowest gives way first.

    speed_ms is NaN when unknown (not shown to move). A new id is ranked as unconfirmed with one report.
    """
    airborne = not on_ground
    return (is_confirmed and airborne, airborne, speed_ms >= MOVING_SPEED_MS, is_confirmed,
            min(reports, CONFIRM_REPORTS), last_time)
