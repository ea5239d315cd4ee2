"""Alerts as MAVLink COLLISION messages, for ground stations and autopilots on a link.

COLLISION names one threat: `src` and `id` say which aircraft it is (an
ADS-B ICAO address, or the MAVLink system id of a vehicle reporting
GLOBAL_POSITION_INT). An alert is about a pair, so each event is sent as two
messages, each naming one aircraft of the pair as the threat to the other; a
vehicle ignores the one that names itself.

    threat_level               NONE when the alert clears (sent once), HIGH at the
                               most severe alert level and for a loss of separation
                               (the `loss` event), LOW at the others
    time_to_minimum_delta      the alert's time to loss of separation, s (0 while it is lost)
    altitude_minimum_delta     vertical distance at the closest approach, m
    horizontal_minimum_delta   horizontal distance at the closest approach, m

A figure the event does not have (a cleared alert's times, the distances of a
pair no longer predicted to lose separation) is sent as NaN, MAVLink's
"unknown" for a float, never as a number left over from earlier.
"""

from __future__ import annotations

import logging
import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from utm_predict.alerts import AlertEvent, Sink
from utm_predict.config import AlertLevel, CollisionOutput
from utm_predict.core import AircraftId
from utm_predict.mavlink.source import MessageSource, MultiLinkSource, _connect

log = logging.getLogger(__name__)

# The identity of the daemon on the link: a ground station (255), as its input link uses.
SYSTEM_ID = 255
COMPONENT_ID = mavlink.MAV_COMP_ID_ADSB


def threat_of(aircraft_id: AircraftId) -> tuple[int, int] | None:
    """(MAV_COLLISION_SRC, id) of an aircraft id, or None when COLLISION cannot name it.

    ADS-B traffic by its ICAO address, a UAV on our link by its MAVLink system id (whatever
    its link); a suspect twin names the same address. A Remote ID has no MAVLink collision source.
    """
    if aircraft_id.system_id is not None:
        return mavlink.MAV_COLLISION_SRC_MAVLINK_GPS_GLOBAL_INT, aircraft_id.system_id
    if aircraft_id.icao is not None:
        return mavlink.MAV_COLLISION_SRC_ADSB, aircraft_id.icao
    return None


class CollisionSink(Sink):
    """An alert sink (emit/close, as JsonlSink) writing COLLISION packets to `link`.

    link: anything with write(bytes), e.g. a pymavlink connection. A failed
    write is logged and counted, never raised: the alert is already recorded
    by the other sinks and the daemon must go on.
    """

    def __init__(self, levels: tuple[AlertLevel, ...], link, close_link: bool = True, signing=None) -> None:
        """`signing`: the link's signing state, so that what it is sent is signed with its key."""
        self._most_severe = levels[-1].name
        self._link = link
        self._close_link = close_link
        self._packer = mavlink.MAVLink(link, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        if signing is not None:
            self._packer.signing = signing
        self.sent = 0
        self.failed = 0
        self.unnamed = 0  # threats COLLISION has no source for (Remote ID)

    def threat_level(self, event: AlertEvent) -> int:
        if event.event == "cleared":
            return mavlink.MAV_COLLISION_THREAT_LEVEL_NONE
        if event.event == "loss" or event.level == self._most_severe:
            return mavlink.MAV_COLLISION_THREAT_LEVEL_HIGH
        return mavlink.MAV_COLLISION_THREAT_LEVEL_LOW

    def emit(self, event: AlertEvent) -> None:
        level = self.threat_level(event)
        figures = [math.nan if v is None else v
                   for v in (event.time_to_los_s, event.min_vertical_m, event.min_horizontal_m)]
        for threat in event.aircraft:
            named = threat_of(threat)
            if named is None:
                if not self.unnamed:
                    log.warning("COLLISION cannot name %s (no MAVLink collision source for it); such threats "
                                "are only counted", threat)
                self.unnamed += 1
                continue
            src, threat_id = named
            try:
                self._packer.collision_send(src, threat_id, mavlink.MAV_COLLISION_ACTION_REPORT, level, *figures)
            except OSError as exc:
                if not self.failed:
                    log.warning("cannot send COLLISION (%s); further failures are only counted", exc)
                self.failed += 1
            else:
                self.sent += 1

    def close(self) -> None:
        if self._close_link:
            self._link.close()


def open_sinks(output: CollisionOutput, levels: tuple[AlertLevel, ...],
               source: MessageSource | MultiLinkSource | None) -> list[CollisionSink]:
    """The sinks `output` asks for: on its own connection, or one on each input link of a live
    `source` (each signing with its link's key, if it has one).

    None (with a warning) when it asks for the input link and there is none: `source` is None
    (a replay) or a tlog.
    """
    if not output.enabled:
        return []
    if output.connect is not None:
        return [CollisionSink(levels, _connect(output.connect))]
    if source is not None and source.live:  # the source closes its own links
        links = getattr(source, "links", [source])
        return [CollisionSink(levels, link, close_link=False, signing=getattr(link, "signing", None)) for link in links]
    log.warning("collision_output.connect is null and a replay has no link to send on: no COLLISION output")
    return []
