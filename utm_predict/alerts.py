"""Alert lifecycle (raised, updated, loss, cleared) and the sinks that record it.

Each pair is judged with one set of levels: `alert_levels_uas` when its conflict
is judged on the UAS minima (`ConflictSet.uas_minima`), `alert_levels` otherwise.
Both sets name the same levels in the same order, so a level index means the
same for every pair; "the first level" below is the first of the pair's set.

A pair meets a level when the share of its sample pairs whose first loss of
separation comes within that level's `max_time_to_los_s` reaches the level's
`min_probability` (`ConflictSet.probability_within`). Its alert is raised when it
has met the first level for `hysteresis.raise_after_s` (at once for a loss of
separation now). Its level rises at once; it falls, and the alert clears, only
after the pair has stayed below for `hysteresis.clear_after_s`. Clearing also
needs the first level's probability to fall under its threshold times
`clear_probability_factor`, so a pair hovering at a threshold keeps one alert
instead of flapping.

An alert is `updated` when its level changes, when its time to loss strays by
`TIME_TO_LOS_MOVE_S` or more from the count-down of the figure it last reported
(that figure less the message time since) while the pair still meets the
alert's level, when a loss is predicted again after an event that predicted
none, and when separation is regained after a loss. A
`loss` event marks the first cycle in which separation is lost
(`ConflictSet.current_los`), and again each time it is lost anew within one
alert; a loss of separation with no alert yet raises the alert, then emits
`loss` in the same cycle.

A cleared event says why (`reason`): `resolved` (the pair no longer meets the
clearing threshold), `aircraft lost` (one of the two is no longer tracked),
`new recording` (a replay's message time jumped back) or `restart` (an alert
an earlier run left open in the alerts file, see `JsonlSink`).
"""

from __future__ import annotations

import bisect
import dataclasses
import gc
import hashlib
import json
import logging
import os
import sys
from collections.abc import Callable, Hashable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from itertools import repeat
from typing import Generic, NamedTuple, Protocol, TypeVar

import numpy as np

from utm_predict.config import AlertLevel, Hysteresis
from utm_predict.conflict import ConflictSet
from utm_predict.core import AircraftId

log = logging.getLogger("utm_predict.alerts")


class AlertEvent(NamedTuple):
    """One alert event, with the pair's figures at `time` as they are, whatever the level.

    probability: the share of sample pairs losing separation within the horizon of the
    level the alert is at (1.0 while separation is lost). time_to_los_s: the median
    first-loss second over the sample pairs that lose separation (0.0 while it is lost);
    earliest_time_to_los_s: the earliest; min_horizontal_m, min_vertical_m: the closest
    approach. An event of an alert whose pair no sample pair predicts to lose separation
    within the lookahead at all (a level change while held by the hysteresis, separation
    regained) has null (None) probability, times and distances.

    A cleared event has no time figures (None): the alert they counted down to is over.
    Its probability (within the first level's horizon) and distances are those of the pair
    now if it is still predicted to lose separation (`resolved`), None otherwise;
    current_los is false when resolved, None when the pair can no longer be judged
    (`aircraft lost`, `new recording`, `restart`: not predicted by this run).

    classes: the two aircraft's classes, in the order of `aircraft`. reason: why a cleared
    alert cleared (None for the other events).

    A named tuple: immutable, and built in a fraction of a frozen dataclass's time, which counts
    in a cycle that raises thousands of alerts.
    """

    time: float  # message time, Unix s
    event: str  # raised | updated | loss | cleared
    level: str
    aircraft: tuple[AircraftId, AircraftId]  # sorted
    probability: float | None
    time_to_los_s: float | None
    earliest_time_to_los_s: float | None
    min_horizontal_m: float | None
    min_vertical_m: float | None
    predictor: str
    current_los: bool | None
    alert_id: str
    classes: tuple[str, str]
    reason: str | None = None  # resolved | aircraft lost | new recording | restart

    def to_dict(self) -> dict:
        record = {
            "time": self.time,
            "event": self.event,
            "level": self.level,
            "aircraft": [str(a) for a in self.aircraft],
            "probability": _rounded(self.probability, 3),
            "time_to_los_s": self.time_to_los_s,
            "earliest_time_to_los_s": self.earliest_time_to_los_s,
            "min_horizontal_m": _rounded(self.min_horizontal_m, 1),
            "min_vertical_m": _rounded(self.min_vertical_m, 1),
            "predictor": self.predictor,
            "current_los": self.current_los,
            "alert_id": self.alert_id,
            "classes": list(self.classes),
        }
        if self.event == "cleared":
            record["reason"] = self.reason
        return record

    def to_json(self) -> str:
        return json.dumps(self.to_dict())


class Sink(Protocol):
    """Where alert events go: the alerts file, the log, COLLISION messages, the live page, a list.

    A sink subclassing it inherits the defaults: notices ignored, nothing to close."""

    def emit(self, event: AlertEvent) -> None: ...

    def notice(self, record: dict) -> None:
        """A record that is no alert event (an identity conflict)."""

    def close(self) -> None:
        """The daemon stops: flush and release."""


class MemorySink(Sink):
    """Keeps the events in a list, for a program that scores them (benchmarks/alert_quality.py)."""

    def __init__(self) -> None:
        self.events: list[AlertEvent] = []
        self.closed = False

    def emit(self, event: AlertEvent) -> None:
        self.events.append(event)

    def close(self) -> None:
        self.closed = True


def _rounded(value: float | None, digits: int) -> float | None:
    return None if value is None else round(value, digits)


# Longer lines than this are no record of ours; they are read in pieces, so memory stays bounded.
MAX_LINE_BYTES = 1 << 16


class JsonlSink(Sink):
    """One JSON object per line, appended and flushed per event ("-" is stdout).

    An existing file is read once, line by line, when the sink opens. If its last
    line is torn (a power cut mid-write left no newline), the sink starts on a fresh
    line, so the torn record stays one unreadable line and the next is whole. The
    alerts it shows still open (raised or updated, with no later cleared of the
    same `alert_id` and pair) are closed by `close_open_alerts` with a `cleared` line whose
    `reason` is `restart`: same alert_id, aircraft, level, predictor and classes,
    and null figures (probability, times to loss, distances, current_los). Lines
    that are not JSON, or not alert records, are skipped.

    The restart clears are written at this run's first cycle, with its message
    time, before that cycle's events (the manager calls `close_open_alerts`): the
    time the daemon that closes them started watching, on the file's own clock. So
    an operator reads the earlier alert as open until the restart, and a conflict
    that still holds is raised again after its restart clear. A replay into a file
    of later alerts writes them at the replay's own, earlier, message time. A run
    that stops before its first cycle closes nothing; the next one does.
    """

    def __init__(self, path: str) -> None:
        self.path = path
        self._open_alerts: dict[tuple, dict] = {}
        torn = False
        if path != "-" and os.path.isfile(path):  # never read a pipe or a device: it may be our own output
            self._open_alerts, torn, unreadable = _scan(path)
            if unreadable:
                log.warning("alerts file %s: skipped %d unreadable line(s)", path, unreadable)
        self._file = sys.stdout if path == "-" else open(path, "a", encoding="utf-8")
        if torn:
            log.warning("alerts file %s: its last line is torn (no newline); continuing on a fresh line", path)
            self._file.write("\n")
            self._file.flush()

    def close_open_alerts(self, now: float) -> None:
        """Write the restart clears of the alerts the file left open, at message time `now`.

        Only the first call writes anything."""
        for record in self._open_alerts.values():
            self.notice(_restart_clear(record, now))
        if self._open_alerts:
            log.info("alerts file %s: closed %d alert(s) an earlier run left open (reason restart)",
                     self.path, len(self._open_alerts))
        self._open_alerts = {}

    def emit(self, event: AlertEvent) -> None:
        self._file.write(event.to_json() + "\n")
        self._file.flush()  # a crash must not lose an alert already reported

    def notice(self, record: dict) -> None:
        """A line that is not an alert (an identity conflict), flushed like one."""
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()

    def close(self) -> None:
        if self._file is sys.stdout:
            self._file.flush()
        else:
            self._file.close()


def _restart_clear(record: dict, now: float) -> dict:
    """The `cleared` record (reason restart) of an alert an earlier run left open, as `AlertEvent.to_dict`
    lays one out: the aircraft as the earlier run named them (this run never tracked them)."""
    return {"time": now, "event": "cleared", "level": record["level"], "aircraft": record["aircraft"],
            "probability": None, "time_to_los_s": None, "earliest_time_to_los_s": None, "min_horizontal_m": None,
            "min_vertical_m": None, "predictor": record.get("predictor"), "current_los": None,
            "alert_id": record["alert_id"], "classes": list(record.get("classes") or ("unknown", "unknown")),
            "reason": "restart"}


def _scan(path: str) -> tuple[dict[tuple, dict], bool, int]:
    """One streaming pass over an alerts file: (the latest record of each open alert, by alert_id and
    pair, whether the last line is torn, how many alert lines could not be read).

    The pair is part of the key: 32-bit alert ids of different pairs collide in a file of many alerts."""
    open_alerts: dict[tuple, dict] = {}
    unreadable = 0
    at_line_start = True
    with open(path, "rb") as f:
        while piece := f.readline(MAX_LINE_BYTES):
            whole_line, at_line_start = at_line_start, piece.endswith(b"\n")
            if not whole_line or b'"alert_id"' not in piece:  # the rest of a long line; other notices
                continue
            # json.loads guesses the encoding of bytes, slowly; a byte that is not UTF-8 is replaced.
            record = _alert_record(piece.decode("utf-8", "replace"))
            if record is None:
                unreadable += 1
                continue
            key = record["alert_id"], tuple(record["aircraft"])
            if record["event"] == "cleared":
                open_alerts.pop(key, None)
            elif record["event"] in ("raised", "updated"):
                open_alerts[key] = record
    return open_alerts, not at_line_start, unreadable


def _alert_record(line: str) -> dict | None:
    """The alert record on `line`, or None when it is not one (torn, glued, edited by hand).

    A raised or updated record must also name its level: its restart clear repeats it."""
    try:
        record = json.loads(line)
    except (ValueError, RecursionError):  # not JSON, or nested beyond the parser
        return None
    if not isinstance(record, dict):
        return None
    aircraft, classes = record.get("aircraft"), record.get("classes")
    if not (isinstance(record.get("alert_id"), str) and isinstance(record.get("event"), str)
            and isinstance(aircraft, list) and len(aircraft) == 2 and all(isinstance(a, str) for a in aircraft)):
        return None
    if record["event"] != "cleared" and not (isinstance(record.get("level"), str) and (
            classes is None or (isinstance(classes, list) and len(classes) == 2))):
        return None
    return record


class LogSink(Sink):
    """One log record per event: WARNING for raised, updated and loss, INFO for cleared.

    Figures an event does not have (None) are left out of its line."""

    def __init__(self, logger: logging.Logger) -> None:
        self.logger = logger

    def emit(self, event: AlertEvent) -> None:
        a, b = event.aircraft
        figures = []
        if event.current_los:
            figures.append("separation lost now")
        elif event.time_to_los_s is not None:
            figures.append(f"loss in {event.time_to_los_s:.0f} s (earliest {event.earliest_time_to_los_s:.0f} s)")
        elif event.event != "cleared":
            figures.append("no loss predicted")
        if event.probability is not None:
            figures.append(f"p={event.probability:.2f}")
        if event.min_horizontal_m is not None:
            figures.append(f"closest {event.min_horizontal_m:.0f} m / {event.min_vertical_m:.0f} m")
        self.logger.log(
            logging.INFO if event.event == "cleared" else logging.WARNING,
            "conflict %s %s: %s (%s)–%s (%s)%s (%s, %s)",
            event.level, event.event + (f" ({event.reason})" if event.reason else ""),
            a, event.classes[0], b, event.classes[1], "".join(f", {f}" for f in figures),
            event.predictor, event.alert_id)

    def close(self) -> None:
        """Records are already handed to the logging handlers."""


# An alert's time to loss is read as a count-down from its last report (the live page counts
# it down between reports): a pair closing as predicted keeps to it and is not reported again,
# one whose loss comes this much sooner or later than counted is. A few times the second or two
# the median of a few sample pairs wanders from cycle to cycle, so that noise is not reported;
# small beside the tens of seconds of notice the levels give.
TIME_TO_LOS_MOVE_S = 5.0

# The event kinds, as codes into EVENT_KINDS while a cycle's events are built as columns.
EVENT_KINDS = np.array(["raised", "updated", "loss", "cleared"], dtype=object)
RAISED, UPDATED, LOSS, CLEARED = range(len(EVENT_KINDS))


@dataclass(frozen=True, kw_only=True)
class _Pairs:
    """Every pair with an alert or waiting to raise one, as arrays sorted by `key`.

    key: the two aircraft's codes (`AlertManager._aircraft`), the first's in the high 32 bits.
    NaN is "none" in the time columns."""

    key: np.ndarray  # int64
    alerted: np.ndarray  # bool: an alert is live; else the pair meets the first level, waiting
    qualifying_since: np.ndarray  # meets the first level since (pairs waiting to raise)
    level: np.ndarray  # int64 index into the pair's levels
    uas: np.ndarray  # bool: judged with the UAS levels
    below_since: np.ndarray  # under the current level since
    released_since: np.ndarray  # under the clearing threshold (or absent) since
    reported_time_to_los_s: np.ndarray  # the figure of the last event (NaN: it predicted no loss), and its time
    reported_at: np.ndarray
    in_loss: np.ndarray  # bool
    predictors: np.ndarray  # (M, 2) int64 codes of the two aircraft's predictors (`AlertManager._predictors`)
    alert_id: np.ndarray  # int64: the live alert's 32-bit id (`_alert_ids`)
    classes: np.ndarray  # (M, 2) int64 codes of the two aircraft's classes when raised (`AlertManager._classes`)

    @classmethod
    def none(cls) -> _Pairs:
        no_floats = np.zeros(0)
        return cls(key=np.zeros(0, dtype=np.int64), alerted=np.zeros(0, dtype=bool), qualifying_since=no_floats,
                   level=np.zeros(0, dtype=np.int64), uas=np.zeros(0, dtype=bool), below_since=no_floats,
                   released_since=no_floats, reported_time_to_los_s=no_floats, reported_at=no_floats,
                   in_loss=np.zeros(0, dtype=bool), predictors=np.zeros((0, 2), dtype=np.int64),
                   alert_id=np.zeros(0, dtype=np.int64), classes=np.zeros((0, 2), dtype=np.int64))

    def spread(self, at: np.ndarray, size: int) -> _Pairs:
        """These rows at `at` of `size` rows; the other rows as a pair never seen."""
        fills = {"key": 0, "alerted": False, "qualifying_since": np.nan, "level": 0, "uas": False,
                 "below_since": np.nan, "released_since": np.nan, "reported_time_to_los_s": np.nan,
                 "reported_at": 0.0, "in_loss": False, "predictors": 0, "alert_id": 0, "classes": 0}
        columns = {}
        for name, fill in fills.items():
            values = getattr(self, name)
            column = np.full((size, *values.shape[1:]), fill, dtype=values.dtype)
            column[at] = values
            columns[name] = column
        return _Pairs(**columns)

    def rows(self, keep: np.ndarray) -> _Pairs:
        return _Pairs(**{f.name: getattr(self, f.name)[keep] for f in dataclasses.fields(self)})


# Aircraft codes are compacted (the departed dropped) once this many were handed out and most are unused.
CODES_COMPACTED_AT = 1 << 16


_Coded = TypeVar("_Coded", bound=Hashable)


class _Codes(Generic[_Coded]):
    """Small integer codes for the values an array column names, given in order of first use."""

    def __init__(self, values: list[_Coded] | None = None) -> None:
        self.values: list[_Coded] = values or []
        self._code_of = {value: code for code, value in enumerate(self.values)}

    def code(self, value: _Coded) -> int:
        code = self._code_of.get(value)
        if code is None:
            code = self._code_of[value] = len(self.values)
            self.values.append(value)
        return code

    def __len__(self) -> int:
        return len(self.values)


class AlertManager:
    """The alert lifecycle of every pair at once: each cycle's decisions are array operations over the
    pairs of the cycle's `ConflictSet` and the pairs with live alerts, whose state is arrays too (no
    Python object per alert: a long run holds tens of thousands, which every full garbage collection
    would walk); Python runs per event only, to build the event itself."""

    def __init__(self, levels: tuple[AlertLevel, ...], levels_uas: tuple[AlertLevel, ...], hysteresis: Hysteresis,
                 sinks: list[Sink]) -> None:
        """levels: for pairs with a manned aircraft; levels_uas: for pairs judged on the UAS minima."""
        if not levels or not levels_uas:
            raise ValueError("at least one alert level is needed in each set")
        if [lv.name for lv in levels] != [lv.name for lv in levels_uas]:
            raise ValueError("the UAS alert levels must name the same levels in the same order")
        self.levels = tuple(levels)
        self.levels_uas = tuple(levels_uas)
        self.hysteresis = hysteresis
        self.sinks = list(sinks)
        self._pairs = _Pairs.none()
        self._aircraft: _Codes[AircraftId] = _Codes()  # the codes in the pair keys
        self._classes: _Codes[str] = _Codes()
        self._class_pairs: dict[tuple[int, int], tuple[str, str]] = {}  # one tuple per class pair, shared by events
        self._predictors: _Codes[str] = _Codes()
        self._predictor_pair_names: dict[tuple[int, int], str] = {}
        self._started = False

    @property
    def active(self) -> dict[tuple[AircraftId, AircraftId], str]:
        """Pairs with a live alert → their level name."""
        pairs = self._pairs
        return dict(zip(self._pairs_of(pairs.key[pairs.alerted]),
                        (self.levels[level].name for level in pairs.level[pairs.alerted].tolist())))

    def levels_for(self, uas_minima: bool) -> tuple[AlertLevel, ...]:
        return self.levels_uas if uas_minima else self.levels

    def levels_of(self, conflicts: ConflictSet) -> np.ndarray:
        """(L,) index of the most severe level of its set each conflict meets, -1 for none."""
        uas = conflicts.uas_minima
        target = np.full(len(conflicts), -1, dtype=np.int64)
        for k, (level, level_uas) in enumerate(zip(self.levels, self.levels_uas)):
            horizon = np.where(uas, level_uas.max_time_to_los_s, level.max_time_to_los_s)
            target[conflicts.probability_within(horizon)
                   >= np.where(uas, level_uas.min_probability, level.min_probability)] = k
        target[conflicts.current_los] = len(self.levels) - 1
        return target

    def update(self, now: float, conflicts: ConflictSet,
               predictor_of: Callable[[AircraftId], str] | Mapping[AircraftId, str],
               class_of: Mapping[AircraftId, str] | None = None) -> list[AlertEvent]:
        """Advance every pair's alert to `now`; emits and returns the events, sorted by pair.

        predictor_of: aircraft id → the predictor of its samples; class_of: aircraft id → its class.
        A Mapping predictor_of names every aircraft tracked now: an alert clearing while one of its
        aircraft is missing from it clears as `aircraft lost` (a callable cannot tell: `resolved`).
        The first call has every sink that has `close_open_alerts` (JsonlSink) close the alerts an
        earlier run left open, at `now`, before any event of its own.
        """
        if not self._started:
            self._started = True
            for sink in self.sinks:
                if hasattr(sink, "close_open_alerts"):
                    sink.close_open_alerts(now)
        if not len(conflicts) and not len(self._pairs.key):
            return []  # most cycles of a quiet sky: nothing to advance
        tracked = predictor_of if isinstance(predictor_of, Mapping) else None
        name_of = predictor_of.__getitem__ if isinstance(predictor_of, Mapping) else predictor_of
        keys, predictors = self._keys(conflicts, name_of)
        # Every pair judged this cycle: this cycle's conflicts and the pairs the manager holds.
        held = len(self._pairs.key)
        union, inverse = np.unique(np.concatenate([self._pairs.key, keys]), return_inverse=True)
        was = self._pairs.spread(inverse[:held], len(union))
        row = np.full(len(union), -1, dtype=np.int64)
        row[inverse[held:]] = np.arange(len(keys))
        present = row >= 0

        def this_cycle(values: np.ndarray, fill) -> np.ndarray:
            """A column of the conflicts, over the union (`fill` for the pairs not in conflict now)."""
            column = np.full((len(union), *values.shape[1:]), fill, dtype=values.dtype)
            column[present] = values[row[present]]
            return column

        uas_now = conflicts.uas_minima
        first, first_uas = self.levels[0], self.levels_uas[0]
        p_first = conflicts.probability_within(np.where(uas_now, first_uas.max_time_to_los_s, first.max_time_to_los_s))
        releasing = p_first < (np.where(uas_now, first_uas.min_probability, first.min_probability)
                               * self.hysteresis.clear_probability_factor)
        target = this_cycle(self.levels_of(conflicts), -1)
        releasing = this_cycle(releasing, True)  # a pair not in conflict now is released
        time_to_los = this_cycle(conflicts.time_to_los_s, np.nan)
        current = this_cycle(conflicts.current_los, False)
        uas = np.where(present, this_cycle(uas_now, False), was.uas)
        predictors = np.where(present[:, None], this_cycle(predictors, 0), was.predictors)
        hold = self.hysteresis.clear_after_s

        # Pairs without an alert: raised once they met the first level for raise_after_s, or lose separation now.
        waiting = ~was.alerted & (target >= 0)
        since = np.where(np.isnan(was.qualifying_since), now, was.qualifying_since)
        raised = waiting & (current | (now - since >= self.hysteresis.raise_after_s))
        qualifying = waiting & ~raised
        # Pairs with an alert: cleared after clear_after_s under the clearing threshold or out of conflict.
        release = was.alerted & releasing
        released_since = np.where(release, np.where(np.isnan(was.released_since), now, was.released_since), np.nan)
        cleared = release & (now - released_since >= hold)
        live = was.alerted & ~cleared
        # The level rises at once and falls after clear_after_s below it (to the first level at least).
        rises = live & (target > was.level)
        below_since = np.where(target >= was.level, np.nan,
                               np.where(np.isnan(was.below_since), now, was.below_since))
        lower = np.maximum(target, 0)
        falls = live & (now - below_since >= hold) & (lower != was.level)
        level = np.where(raised | rises, target, np.where(falls, lower, was.level))
        below_since = np.where(falls | raised, np.nan, below_since)
        in_loss = present & current
        new_loss = live & in_loss & ~was.in_loss
        regained = live & was.in_loss & ~in_loss
        # A loss reports the figures itself; a regained separation ends what the loss reported. A
        # level held only by the hysteresis has no figures of its own to correct: the next event
        # is its fall, or the pair meeting it again. See `_strayed`.
        strayed = live & ~new_loss & (target >= level) & present & self._strayed(now, was, time_to_los)
        updated = rises | falls | regained | strayed
        reported = raised | (live & (updated | new_loss))

        alert_id, classes = was.alert_id, was.classes
        if raised.any():
            alert_id, classes = alert_id.copy(), classes.copy()
            new_first, new_second = conflicts.first[row[raised]], conflicts.second[row[raised]]
            alert_id[raised] = _alert_ids(conflicts.ids, new_first, new_second, now)
            classes[raised] = self._class_codes(conflicts.ids, new_first, new_second, class_of or {})

        keep = raised | live | qualifying
        self._pairs = _Pairs(
            key=union, alerted=raised | live, qualifying_since=np.where(qualifying, since, np.nan), level=level,
            uas=uas, below_since=below_since, released_since=np.where(raised, np.nan, released_since),
            reported_time_to_los_s=np.where(reported, time_to_los, was.reported_time_to_los_s),
            reported_at=np.where(reported, now, was.reported_at), in_loss=in_loss, predictors=predictors,
            alert_id=alert_id, classes=classes,
        ).rows(keep)

        emitting = np.flatnonzero(raised | cleared | updated | new_loss)
        with _collection_deferred():
            events = self._events(now, conflicts, union[emitting], row[emitting], *(
                column[emitting] for column in (raised, cleared, updated, new_loss, level, uas, predictors, alert_id,
                                                classes)), tracked) if len(emitting) else []
        self._send(events)
        self._compact_codes()
        return events

    def _events(self, now: float, conflicts: ConflictSet, keys: np.ndarray, rows: np.ndarray, raised: np.ndarray,
                cleared: np.ndarray, updated: np.ndarray, new_loss: np.ndarray, level: np.ndarray, uas: np.ndarray,
                predictors: np.ndarray, alert_id: np.ndarray, classes: np.ndarray,
                tracked: Mapping[AircraftId, str] | None) -> list[AlertEvent]:
        """The events of these pairs (their keys, their rows in `conflicts`, -1 for none, and their columns
        this cycle), sorted by pair: every field as a column over the events first, then one `AlertEvent`
        per event.

        A pair has one event (raised, cleared, updated or loss), or two: raised or updated, then loss.
        A cleared pair one of whose aircraft is no longer tracked clears as `aircraft lost`."""
        order = self._pair_order(keys, conflicts.ids)
        keys, rows, raised, cleared, updated, new_loss, level, uas, predictors, alert_id, classes = (
            column[order] for column in (keys, rows, raised, cleared, updated, new_loss, level, uas, predictors,
                                         alert_id, classes))
        pairs = self._pairs_of(keys)
        lost = np.zeros(len(keys), dtype=bool)
        if tracked is not None and cleared.any():
            lost[cleared] = [not (pairs[n][0] in tracked and pairs[n][1] in tracked)
                             for n in np.flatnonzero(cleared).tolist()]

        # The pair's figures this cycle, None where it is not in conflict now; a cleared event reports the
        # probability within the first level's horizon, no times, and nothing of an aircraft lost.
        present = rows >= 0
        chosen = conflicts.take(rows[present])
        horizons = np.array([[lv.max_time_to_los_s for lv in self.levels],
                             [lv.max_time_to_los_s for lv in self.levels_uas]], dtype=float)
        in_loss = np.zeros(len(keys), dtype=bool)
        in_loss[present] = chosen.current_los

        def figure(values: np.ndarray, none_where: np.ndarray) -> np.ndarray:
            column = np.full(len(keys), None, dtype=object)
            column[present] = values
            column[none_where] = None
            return column

        gone = cleared & lost
        probability = figure(chosen.probability_within(
            horizons[uas[present].astype(int), np.where(cleared, 0, level)[present]]), gone)
        time_to_los = figure(chosen.time_to_los_s, cleared)
        earliest = figure(chosen.earliest_time_to_los_s, cleared)
        horizontal, vertical = figure(chosen.min_horizontal_m, gone), figure(chosen.min_vertical_m, gone)
        current_los = np.array(in_loss, dtype=object)
        current_los[cleared] = False
        current_los[gone] = None
        reason = np.full(len(keys), None, dtype=object)
        reason[cleared] = "resolved"
        reason[gone] = "aircraft lost"

        # Each pair's first event, then its loss (of a raised pair losing separation now, or a loss anew).
        kind = np.where(raised, RAISED, np.where(cleared, CLEARED, np.where(updated, UPDATED, LOSS)))
        then_loss = (raised & in_loss) | (~raised & ~cleared & updated & new_loss)
        kinds = np.column_stack([kind, np.where(then_loss, LOSS, -1)]).ravel()
        at = np.repeat(np.arange(len(keys)), 2)[kinds >= 0]
        names = np.array([lv.name for lv in self.levels], dtype=object)
        predictor = _per_code_pair(predictors, self._predictor_name)
        class_pair = _per_code_pair(classes, self._class_pair)
        ids = np.array([f"{x:08x}" for x in alert_id.tolist()], dtype=object)
        columns = (EVENT_KINDS[kinds[kinds >= 0]], names[level[at]], None, probability[at], time_to_los[at],
                   earliest[at], horizontal[at], vertical[at], predictor[at], current_los[at], ids[at], class_pair[at],
                   reason[at])
        columns = tuple([pairs[n] for n in at.tolist()] if column is None else column.tolist() for column in columns)
        return list(map(AlertEvent, repeat(now), *columns))

    def _send(self, events: list[AlertEvent]) -> None:
        """Hand the events to every sink, in order, each event to all sinks before the next."""
        if self.sinks:
            for event in events:
                for sink in self.sinks:
                    sink.emit(event)

    def _pairs_of(self, keys: np.ndarray) -> list[tuple[AircraftId, AircraftId]]:
        aircraft = self._aircraft.values
        return list(zip([aircraft[c] for c in (keys >> 32).tolist()],
                        [aircraft[c] for c in (keys & 0xFFFFFFFF).tolist()]))

    def _pair_order(self, keys: np.ndarray, ids: tuple[AircraftId, ...]) -> np.ndarray:
        """The order that sorts these pairs by their aircraft. The aircraft among `ids` (sorted: this
        cycle's) take their place there; the few others are placed among them by bisection and sorted
        among themselves."""
        codes, inverse = np.unique(np.concatenate([keys >> 32, keys & 0xFFFFFFFF]), return_inverse=True)
        position = {a: k for k, a in enumerate(ids)} if len(codes) else {}
        aircraft = [self._aircraft.values[c] for c in codes.tolist()]
        # An aircraft at position k ranks at 2k + 1; one that would be inserted before position k at 2k.
        main = np.array([2 * position[a] + 1 if a in position else 2 * bisect.bisect_left(ids, a)
                         for a in aircraft], dtype=np.int64)
        tie = np.zeros(len(codes), dtype=np.int64)
        others = [n for n, a in enumerate(aircraft) if a not in position]
        tie[sorted(others, key=aircraft.__getitem__)] = np.arange(len(others))
        rank = np.empty(len(codes), dtype=np.int64)
        rank[np.lexsort((tie, main))] = np.arange(len(codes))
        first, second = rank[inverse[:len(keys)]], rank[inverse[len(keys):]]
        return np.lexsort((second, first))

    def _class_codes(self, ids: tuple[AircraftId, ...], first: np.ndarray, second: np.ndarray,
                     class_of: Mapping[AircraftId, str]) -> np.ndarray:
        """(R, 2) the class codes of these pairs' aircraft (indices into `ids`); Python per aircraft."""
        aircraft, inverse = np.unique(np.concatenate([first, second]), return_inverse=True)
        codes = np.array([self._classes.code(class_of.get(ids[k], "unknown")) for k in aircraft.tolist()],
                         dtype=np.int64)[inverse]
        return np.column_stack([codes[:len(first)], codes[len(first):]])


    def _class_pair(self, first: int, second: int) -> tuple[str, str]:
        pair = self._class_pairs.get((first, second))
        if pair is None:
            pair = self._class_pairs[first, second] = (self._classes.values[first], self._classes.values[second])
        return pair

    @staticmethod
    def _strayed(now: float, was: _Pairs, time_to_los: np.ndarray) -> np.ndarray:
        """Whether the time to loss now differs by TIME_TO_LOS_MOVE_S from the count-down of the one
        last reported, or is predicted again after an event that predicted no loss (NaN now: no).

        A figure that goes is not reported by itself: a cycle or two without a losing sample pair
        is the samples' noise, and a loss that stays unpredicted lowers the level or clears the
        alert after `clear_after_s`, which is reported."""
        counted = np.maximum(0.0, was.reported_time_to_los_s - (now - was.reported_at))
        return np.isnan(was.reported_time_to_los_s) | (np.abs(time_to_los - counted) >= TIME_TO_LOS_MOVE_S)

    def _keys(self, conflicts: ConflictSet, name_of: Callable[[AircraftId], str]) -> tuple[np.ndarray, np.ndarray]:
        """(L,) the conflicts' pair keys and (L, 2) their aircraft's predictor codes; Python per aircraft."""
        in_pairs = np.unique(np.concatenate([conflicts.first, conflicts.second]))
        code, predictor = np.zeros((2, len(conflicts.ids)), dtype=np.int64)
        aircraft = [conflicts.ids[k] for k in in_pairs]
        code[in_pairs] = [self._aircraft.code(a) for a in aircraft]
        predictor[in_pairs] = [self._predictors.code(name_of(a)) for a in aircraft]
        keys = (code[conflicts.first] << 32) | code[conflicts.second]
        return keys, np.column_stack([predictor[conflicts.first], predictor[conflicts.second]])



    def _predictor_name(self, first: int, second: int) -> str:
        """The pair's predictors, as an event names them: "gmrnet", "cv+gmrnet"."""
        name = self._predictor_pair_names.get((first, second))
        if name is None:
            name = self._predictor_pair_names[first, second] = "+".join(
                sorted({self._predictors.values[first], self._predictors.values[second]}))
        return name

    def _compact_codes(self) -> None:
        """Drop the codes of aircraft in no held pair once most codes are, renumbering the rest in order
        (so the keys keep their order); a long run sees aircraft without end."""
        if len(self._aircraft) < CODES_COMPACTED_AT:
            return
        key = self._pairs.key
        live = np.unique(np.concatenate([key >> 32, key & 0xFFFFFFFF]))
        if 2 * len(live) > len(self._aircraft):
            return
        self._aircraft = _Codes([self._aircraft.values[c] for c in live.tolist()])
        renumbered = (np.searchsorted(live, key >> 32) << 32) | np.searchsorted(live, key & 0xFFFFFFFF)
        self._pairs = dataclasses.replace(self._pairs, key=renumbered)

    def clear_all(self, now: float) -> list[AlertEvent]:
        """Clear every live alert at once (a replay's message time jumped back: the recording they were
        about has ended); returns the events."""
        pairs = self._pairs.rows(self._pairs.alerted)
        pairs = pairs.rows(self._pair_order(pairs.key, ()))
        names = np.array([lv.name for lv in self.levels], dtype=object)
        with _collection_deferred():
            events = [AlertEvent(now, "cleared", level, pair, None, None, None, None, None, predictor, None,
                                 f"{alert_id:08x}", classes, "new recording")
                      for level, pair, predictor, alert_id, classes in zip(
                          names[pairs.level].tolist(), self._pairs_of(pairs.key),
                          _per_code_pair(pairs.predictors, self._predictor_name).tolist(), pairs.alert_id.tolist(),
                          _per_code_pair(pairs.classes, self._class_pair).tolist())]
        self._send(events)
        self._pairs = _Pairs.none()
        return events

    def close(self, now: float) -> None:
        """On shutdown: live alerts stay as last reported; the sinks are flushed and closed."""
        if live := int(np.count_nonzero(self._pairs.alerted)):
            log.info("shutting down at %.1f with %d alert(s) still raised", now, live)
        for sink in self.sinks:
            sink.close()


def _per_code_pair(codes: np.ndarray, value_of: Callable[[int, int], object]) -> np.ndarray:
    """(E,) object column: `value_of` each row of (E, 2) codes, called once per distinct row."""
    distinct, inverse = np.unique((codes[:, 0] << 32) | codes[:, 1], return_inverse=True)
    values = np.empty(len(distinct), dtype=object)
    for n, key in enumerate(distinct.tolist()):  # element by element: a value may be a tuple
        values[n] = value_of(key >> 32, key & 0xFFFFFFFF)
    return values[inverse.ravel()]


@contextmanager
def _collection_deferred() -> Iterator[None]:
    """The cyclic garbage collector held off while a cycle's events are built. They all stay alive (and
    hold no reference cycles), so a collection among them frees nothing and only moves them into older
    generations, bringing on sooner the next full collection: tens of milliseconds in a process of this
    size, paid in a cycle. Building thousands of events sets off a dozen collections otherwise."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _alert_ids(ids: tuple[AircraftId, ...], first: np.ndarray, second: np.ndarray, raised_at: float) -> np.ndarray:
    """Short ids (32 bits, written as 8 hex digits) of pair episodes raised at `raised_at`, the same on
    every replay of the same input."""
    at = f"|{raised_at!r}"
    text = {k: str(ids[k]) for k in np.unique(np.concatenate([first, second])).tolist()}
    return np.array([int.from_bytes(hashlib.blake2s(f"{text[a]}|{text[b]}{at}".encode(), digest_size=4).digest(),
                                    "big") for a, b in zip(first.tolist(), second.tolist())], dtype=np.int64)
