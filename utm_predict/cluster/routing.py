"""Which cells each accepted MAVLink frame goes to, and the ticks that keep quiet cells' cycles going.

A frame with a position goes to every cell whose halo holds it (`Cells.of`). A frame without one
(a HEARTBEAT, a Remote ID basic id, a WIND) goes where its sender's last position went, so that
the worker holding a UAV's cells learns it is armed, and the one holding a Remote ID aircraft its
identity. A sender not yet placed has its last frame of each type kept, and sent ahead of its
first position, to that position's cells.

Senders are keyed as the decoder keys aircraft: a vehicle on a link by (link, system id), a
Remote ID transmitter as `remote_id.transmitter` keys it. An ADS-B report is placed by its own
position and places no sender: the receiver relaying it is not the aircraft.

Positions are validated by the project's own decoder with the run's link policy, so what the
gateway forwards is what `run` would have accepted, and a forged report fans out to no cell.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass

from utm_predict.cluster.cells import Cells
from utm_predict.cluster.wire import Envelope, Kind
from utm_predict.config import Config
from utm_predict.ingest import WIND_MESSAGES
from utm_predict.mavlink.decode import Decoder
from utm_predict.mavlink.remote_id import transmitter
from utm_predict.mavlink.tlog import MAX_BACKSTEP_S
from utm_predict.rejects import Rejects

# Senders with no position yet whose frames are kept: a flood of forged senders costs at most this
# many, each at most one frame per message type.
MAX_WAITING_SENDERS = 4096
MAX_WAITING_TYPES = 32
# Senders whose last cells are remembered (least recently heard forgotten first).
MAX_PLACED_SENDERS = 65536
TICK_S = 1.0

Sender = Hashable


@dataclass(frozen=True, slots=True)
class Routed:
    """One envelope and the cells it goes to."""

    cells: tuple[str, ...]
    envelope: Envelope


class Router:
    """Accepted frames → envelopes by cell, on the reading thread, one message at a time."""

    def __init__(self, cfg: Config, rejects: Rejects, link_sources: list[frozenset[str]] | None = None) -> None:
        self.cells = Cells.from_config(cfg)
        self.rejects = rejects
        self.decoder = Decoder.from_config(cfg, rejects)
        self.link_sources = [] if link_sources is None else list(link_sources)
        self.stream_age_s = cfg.cluster.stream_age_s
        self._placed: OrderedDict[Sender, tuple[str, ...]] = OrderedDict()
        self.waiting: OrderedDict[Sender, dict[str, Envelope]] = OrderedDict()
        self._last_sent: dict[str, float] = {}  # cell → message time of its last frame
        self._next_tick: float | None = None

    def route(self, time: float, msg, link: int) -> list[Routed]:
        """What to publish for one message at message time `time` from input link `link`."""
        kind = msg.get_type()
        frame = Envelope(Kind.FRAME, time, link, bytes(msg.get_msgbuf()))
        rejected_before = self.rejects.total
        allowed = self.link_sources[link] if link < len(self.link_sources) else None
        if kind in WIND_MESSAGES:
            # As Ingest: a wind report comes from a vehicle on our own link, never from a traffic receiver.
            if allowed is not None and "own_uav" not in allowed:
                self.rejects.add("source not allowed on link", f"{kind} on link {link}")
                return []
            if self.decoder.wind(msg) is None:
                return []
            return self._follow_sender(_sender(msg, link), kind, frame)
        obs = self.decoder.decode(msg, time, link)
        if obs is None:
            if self.rejects.total > rejected_before:
                return []  # rejected and counted by the decoder: no worker would take it either
            return self._follow_sender(_sender(msg, link), kind, frame)
        if allowed is not None and obs.source not in allowed:
            self.rejects.add("source not allowed on link", f"{obs.source} report of {obs.aircraft_id} on link {link}")
            return []
        cells = self.cells.of(*self.decoder.reported_lat_lon)
        routed = []
        if obs.source != "adsb":
            sender = _sender(msg, link)
            self._placed[sender] = cells
            self._placed.move_to_end(sender)
            if len(self._placed) > MAX_PLACED_SENDERS:
                self._placed.popitem(last=False)
            kept = self.waiting.pop(sender, {})
            # Sent first, in the order heard; no older than the position by more than a worker takes
            # as sub-second jitter between links, so that it is never read as a new recording.
            for envelope in sorted(kept.values(), key=lambda e: e.time):
                routed.append(Routed(cells, Envelope(Kind.FRAME, max(envelope.time, time - MAX_BACKSTEP_S),
                                                     envelope.link, envelope.frame)))
        routed.append(Routed(cells, frame))
        self._sent(cells, time)
        return routed

    def _follow_sender(self, sender: Sender, kind: str, frame: Envelope) -> list[Routed]:
        cells = self._placed.get(sender)
        if cells is not None:
            self._placed.move_to_end(sender)
            self._sent(cells, frame.time)
            return [Routed(cells, frame)]
        kept = self.waiting.pop(sender, None)
        if kept is None:
            kept = {}
            if len(self.waiting) >= MAX_WAITING_SENDERS:
                self.waiting.popitem(last=False)
        if kind in kept or len(kept) < MAX_WAITING_TYPES:
            kept[kind] = frame
        self.waiting[sender] = kept
        return []

    def _sent(self, cells: tuple[str, ...], time: float) -> None:
        for cell in cells:
            self._last_sent[cell] = max(time, self._last_sent.get(cell, time))

    def ticks(self, time: float) -> list[Routed]:
        """A TICK, once a second of message time, to every cell sent a frame within `stream_age_s`."""
        if self._next_tick is None:
            self._next_tick = time + TICK_S
            return []
        if time < self._next_tick:
            return []
        self._next_tick = time + TICK_S
        for cell in [c for c, last in self._last_sent.items() if last < time - self.stream_age_s]:
            del self._last_sent[cell]
        if not self._last_sent:
            return []
        return [Routed(tuple(sorted(self._last_sent)), Envelope(Kind.TICK, time))]


def _sender(msg, link: int) -> Sender:
    """The decoder's key for whoever sent `msg`: a Remote ID transmitter, else (link, system id)."""
    if msg.get_type().startswith("OPEN_DRONE_ID_") and hasattr(msg, "id_or_mac"):
        return ("remote_id", *transmitter(msg))
    return ("mavlink", link, msg.get_srcSystem())
