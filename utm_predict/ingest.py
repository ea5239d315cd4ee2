"""The Ingest stage: MAVLink messages → the track snapshot.

One object does everything between a link (or a tlog) and the tracks, for
every command that reads traffic (run, replay, plot, train --tlogs, the
benchmarks): the link policy (which sources a link may report), decoding to
`core.Observation`, the new-ids cap, the wind, the track table, message time
and the start of a new recording. The rate caps and signing act earlier,
where the bytes arrive, on each link's reading thread (`mavlink.source`):
open every source with `caps=ingest.caps`. It knows nothing of prediction.

No message can stop it: the decoder checks every field before any
arithmetic, and an exception while handling one message anyway is counted
("internal error"), logged with its traceback once per message type, and
the message skipped.
"""

from __future__ import annotations

import logging
import math
from collections import Counter, OrderedDict

import numpy as np

from utm_predict import geo
from utm_predict.airspace import AirspaceRules
from utm_predict.config import SOURCES, Config
from utm_predict.core import AircraftId, Observation
from utm_predict.mavlink.decode import Decoder
from utm_predict.mavlink.limits import RateCaps
from utm_predict.mavlink.tlog import MAX_BACKSTEP_S
from utm_predict.rejects import Rejects
from utm_predict.tracking import TrackSnapshot, TrackTable

log = logging.getLogger("utm_predict.ingest")

WIND_MESSAGES = ("WIND", "WIND_COV")
# Distinct aircraft ids remembered for the "aircraft tracked" figure; an id forgotten and heard
# again counts again, so a radio inventing ids without end costs bounded memory.
MAX_REMEMBERED_IDS = 100_000


def wind_enu(from_deg: float, speed_ms: float) -> np.ndarray:
    """A wind blowing from `from_deg` (true) as the (east, north) velocity of the air mass, m/s."""
    toward = math.radians(from_deg + 180.0)
    return np.array([speed_ms * math.sin(toward), speed_ms * math.cos(toward)])


class NewIdCaps:
    """New aircraft ids a second per sender (link, system id): a token bucket per sender.

    A receiver coming up hears the whole sky at once (the burst); a sender that invents an id
    after another (forged addresses scattered around the field) gets `per_s` of them.
    """

    def __init__(self, per_s: float, burst: float, max_senders: int = 4096) -> None:
        self.per_s = per_s
        self.burst = burst
        self.max_senders = max_senders
        self._buckets: OrderedDict[tuple[int, int], tuple[float, float]] = OrderedDict()  # sender → (tokens, time)

    def admit(self, sender: tuple[int, int], time: float) -> bool:
        tokens, last = self._buckets.pop(sender, (self.burst, time))
        tokens = min(self.burst, tokens + max(0.0, time - last) * self.per_s)
        admitted = tokens >= 1.0
        self._buckets[sender] = (tokens - 1.0 if admitted else tokens, max(last, time))
        if len(self._buckets) > self.max_senders:
            self._buckets.popitem(last=False)
        return admitted

    def reset(self) -> None:
        self._buckets.clear()


class Ingest:
    """Messages on message time → tracks; `snapshot(now)` gives them to the cycle.

    Feed it `receive(time, msg, link)` in message-time order; call `starts_recording(time)` first
    where message time may go back (a tlog of concatenated recordings): it resets the tracks.
    `link_sources[link]`: the sources that input link may report (every one where not given;
    `link_policy` reads them from the config).
    """

    def __init__(self, cfg: Config, rejects: Rejects | None = None, *,
                 link_sources: list[frozenset[str]] | None = None) -> None:
        self.cfg = cfg
        self.rejects = Rejects() if rejects is None else rejects
        self.site = geo.Site.from_reference(cfg.reference)
        self.decoder = Decoder.from_config(cfg, self.rejects)
        self.rules = AirspaceRules.from_config(cfg)
        self.tracks = TrackTable(cfg.tracking, cfg.identity, self.rules, self.rejects)
        self.caps = RateCaps(cfg.rate_caps.per_link_per_s, cfg.rate_caps.per_sender_per_s)
        self.new_ids = NewIdCaps(cfg.rate_caps.new_ids_per_sender_per_s, cfg.rate_caps.new_ids_burst)
        self.link_sources = [] if link_sources is None else list(link_sources)
        self.default_wind_ms = wind_enu(cfg.wind.from_deg, cfg.wind.speed_ms)
        self.wind_ms = self.default_wind_ms  # (east, north) of the latest usable WIND message
        self.messages: Counter[str] = Counter()
        self.now: float | None = None
        self.recordings = 1
        self._seen: OrderedDict[AircraftId, None] = OrderedDict()
        self.aircraft_seen = 0
        self._failed_kinds: set[str] = set()

    def starts_recording(self, time: float) -> bool:
        """Whether a message at `time` begins a new recording (message time went back for good):
        then the tracks, the wind and the new-id allowance start afresh."""
        if self.now is None or time >= self.now - MAX_BACKSTEP_S:
            return False
        log.warning("message time jumps back %.1f s: a new recording starts; its tracks and alerts start afresh",
                    self.now - time)
        self.tracks.reset()
        self.new_ids.reset()
        self.wind_ms = self.default_wind_ms
        self.now = None
        self.recordings += 1
        return True

    def receive(self, time: float, msg, link: int = 0) -> Observation | None:
        """One message at message time `time` from input link `link`; the report it gave to a track."""
        if self.now is None or time > self.now:
            self.now = time
        kind = msg.get_type()
        # Ids missing from the dialect count as one type: corrupt input can carry any of 2^24 of them.
        self.messages["UNKNOWN" if kind.startswith("UNKNOWN_") else kind] += 1
        try:
            return self._receive(time, msg, kind, link)
        except Exception:  # one message must never stop the monitor: counted, logged once per type
            self.rejects.add("internal error", kind)
            if kind not in self._failed_kinds:
                self._failed_kinds.add(kind)
                log.exception("internal error handling a %s message (skipped; further ones are only counted)",
                              kind)
            return None

    def _receive(self, time: float, msg, kind: str, link: int) -> Observation | None:
        allowed = self.link_sources[link] if link < len(self.link_sources) else None
        if kind in WIND_MESSAGES:
            # A wind report comes from a vehicle on our own link, never from a traffic receiver.
            if allowed is not None and "own_uav" not in allowed:
                self.rejects.add("source not allowed on link", f"{kind} on link {link}")
                return None
            wind = self.decoder.wind(msg)
            if wind is not None:
                self.wind_ms = wind
            return None
        obs = self.decoder.decode(msg, time, link)
        if obs is None:
            return None
        if allowed is not None and obs.source not in allowed:
            self.rejects.add("source not allowed on link", f"{obs.source} report of {obs.aircraft_id} on link {link}")
            return None
        track_id = self.tracks.track_id(obs.aircraft_id)
        if track_id not in self.tracks and not self.new_ids.admit(obs.sender, obs.time):
            self.rejects.add("rate cap: new ids", f"link {obs.sender[0]}, system {obs.sender[1]}")
            return None
        if not self.tracks.update(obs):
            return None
        self._remember(track_id)
        return obs

    def _remember(self, track_id: AircraftId) -> None:
        if track_id in self._seen:
            self._seen.move_to_end(track_id)
            return
        self._seen[track_id] = None
        self.aircraft_seen += 1
        if len(self._seen) > MAX_REMEMBERED_IDS:
            self._seen.popitem(last=False)

    def snapshot(self, now: float) -> TrackSnapshot:
        """Every live track at `now` (tracks silent too long are dropped first)."""
        self.tracks.prune(now)
        return self.tracks.snapshot(now)

    @staticmethod
    def link_policy(cfg: Config) -> list[frozenset[str]]:
        """Per input link of `cfg.connect`, the sources it may report."""
        return [cfg.links[url].sources if url in cfg.links else frozenset(SOURCES) for url in cfg.connect]
