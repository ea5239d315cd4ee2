"""Recorded tlogs → training windows, through the daemon's own Ingest stage.

The recordings are read as one stream, in the order given (a folder's tlogs
in name order, which `run --record` makes time order). Every whole second of
message time, each tracked aircraft heard within the last `MAX_GAP_S` gives one
row: its filtered position at that second in the site's model frame, the
wind of the moment along the model axes (WIND messages, else the config's),
exactly what the daemon would feed a predictor. Aircraft of classes the model
is not for are left out. Rows then become TrajAir-style rows: a group is a
stretch of traffic cut where the airspace is empty, at a UTC midnight or where
message time jumps back (another recording); the frame is the second of the
UTC day. `trajair.windows_from_rows` cuts the same 131-frame windows from
them as from the TrajAir files.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from utm_predict import geo
from utm_predict.config import Config
from utm_predict.core import AircraftClass, AircraftId
from utm_predict.ingest import Ingest
from utm_predict.offline.trajair import Windows, windows_from_rows
from utm_predict.replay import replay
from utm_predict.tracking import MAX_GAP_S

log = logging.getLogger(__name__)

SECONDS_PER_DAY = 86400
ICAO_CODES = 1 << 24  # ADS-B ids keep their address as the aircraft number; others are numbered above


def tlog_paths(items: Sequence[str | Path]) -> list[Path]:
    """Files as given and every *.tlog in a folder (name order), each once."""
    paths: list[Path] = []
    for item in items:
        item = Path(item)
        if item.is_dir():
            found = sorted(item.glob("*.tlog"))
            if not found:
                raise FileNotFoundError(f"no .tlog files in {item}")
            paths.extend(found)
        elif item.is_file():
            paths.append(item)
        else:
            raise FileNotFoundError(f"tlog not found: {item}")
    unique = list(dict.fromkeys(p.resolve() for p in paths))
    return unique


@dataclass(frozen=True)
class RecordedTraffic:
    """Rows (R, 8) in `trajair.ROW_FIELDS` order, and what went into them."""

    rows: np.ndarray
    seconds: int  # seconds of message time with at least one aircraft kept
    aircraft: int
    messages: int
    rejects: dict[str, int]
    classes: dict[int, frozenset[AircraftClass]]  # by aircraft number (rows' column 2): what it was tracked as

    @property
    def hours(self) -> float:
        return self.seconds / 3600.0

    def classes_of(self, aircraft: np.ndarray) -> frozenset[AircraftClass]:
        """The classes the given aircraft numbers (e.g. `Windows.aircraft`) were tracked as in their rows."""
        return frozenset().union(*(self.classes[int(a)] for a in np.unique(aircraft)))


class _RowBuilder:
    """The daemon's ingest over a message stream, sampled every whole second."""

    def __init__(self, cfg: Config, classes: frozenset[AircraftClass]) -> None:
        self.ingest = Ingest(cfg)
        self.rejects = self.ingest.rejects
        self.tracks = self.ingest.tracks
        self.frame_map = geo.FrameMap.between(self.ingest.site.local_frame(), self.ingest.site.runway_frame())
        self.classes = classes
        self.codes: dict[AircraftId, int] = {}
        self.classes_seen: dict[int, set[AircraftClass]] = {}
        self.parts: list[np.ndarray] = []
        self.group = 0
        self.group_day: int | None = None
        self.airspace_empty = True
        self.next_second: int | None = None
        self.messages = 0
        self.seconds = 0

    def handle(self, time: float, msg, link: int | None = 0) -> None:
        self.messages += 1
        if self.ingest.starts_recording(time):
            self.next_second = None
            self.airspace_empty = True
        if self.ingest.now is None or time >= self.ingest.now:  # a slightly late report is applied, as the daemon does
            self._advance(time)
        self.ingest.receive(time, msg, 0 if link is None else link)

    def _advance(self, time: float) -> None:
        if self.next_second is None or (len(self.tracks) == 0 and time - self.next_second > 1):
            self.next_second = math.ceil(time)
        while time >= self.next_second:
            self._sample(self.next_second)
            self.next_second += 1
            if len(self.tracks) == 0:
                # The last track timed out: the seconds until `time` are empty, and stepping each
                # (3 s a day of gap) would stall on recordings months apart.
                self.next_second = max(self.next_second, math.ceil(time))

    def _sample(self, second: int) -> None:
        snapshot = self.ingest.snapshot(second)
        fresh = np.array([second - self.tracks.track(a).time <= MAX_GAP_S for a in snapshot.ids], dtype=bool)
        keep = fresh & np.array([c in self.classes for c in snapshot.classes], dtype=bool)
        day = second // SECONDS_PER_DAY
        if not keep.any():
            self.airspace_empty = True
            return
        if self.airspace_empty or day != self.group_day:
            self.group += 1
            self.group_day = day
            self.airspace_empty = False
        ids = [a for a, k in zip(snapshot.ids, keep) if k]
        codes = [self._code(a) for a in ids]
        for code, aircraft_class in zip(codes, (c for c, k in zip(snapshot.classes, keep) if k)):
            self.classes_seen.setdefault(code, set()).add(AircraftClass(aircraft_class))
        xyz = self.frame_map.to_model(snapshot.positions[keep, -1])
        part = np.empty((len(ids), 8))
        part[:, 0] = self.group
        part[:, 1] = second - day * SECONDS_PER_DAY
        part[:, 2] = codes
        part[:, 3:6] = xyz
        part[:, 6:8] = self.frame_map.velocity_to_model(self.ingest.wind_ms)
        self.parts.append(part)
        self.seconds += 1

    def _code(self, aircraft_id: AircraftId) -> int:
        code = self.codes.get(aircraft_id)
        if code is None:
            is_icao = aircraft_id.icao is not None and not aircraft_id.twin  # a twin is another aircraft
            code = aircraft_id.icao if is_icao else ICAO_CODES + len(self.codes)
            self.codes[aircraft_id] = code
        return code

    def rows(self) -> np.ndarray:
        if not self.parts:
            return np.zeros((0, 8))
        rows = np.concatenate(self.parts)
        # TrajAir order: (group, aircraft, frame).
        return rows[np.lexsort((rows[:, 1], rows[:, 2], rows[:, 0]))]


def read_traffic(paths: Iterable[str | Path], cfg: Config, classes: Iterable[AircraftClass]) -> RecordedTraffic:
    """Every kept aircraft's 1 Hz filtered positions in the recordings, as TrajAir-style rows."""
    builder = _RowBuilder(cfg, frozenset(classes))
    paths = list(paths)
    for path in tqdm(paths, desc="reading recordings", unit=" file", mininterval=5, leave=False):
        replay(path, builder)
    rows = builder.rows()
    log.info("recordings: %d messages, %.1f h with traffic kept, %d aircraft, %d rows, %d rejected",
             builder.messages, builder.seconds / 3600, len(np.unique(rows[:, 2])), len(rows), builder.rejects.total)
    return RecordedTraffic(rows, builder.seconds, int(len(np.unique(rows[:, 2]))), builder.messages,
                           dict(builder.rejects.counts),
                           {code: frozenset(seen) for code, seen in builder.classes_seen.items()})


def load_tlog_windows(paths: Sequence[str | Path], cfg: Config, classes: Iterable[AircraftClass],
                      stride: int = 10) -> tuple[Windows, RecordedTraffic]:
    """The prediction windows of recorded traffic (see the module docstring)."""
    traffic = read_traffic(paths, cfg, classes)
    return windows_from_rows(traffic.rows, stride), traffic
