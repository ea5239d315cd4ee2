"""Alert lifecycle (raised, updated, loss, cleared) and the sinks that record it.

Each pair is judged with one set of levels: `alert_levels_uas` when its conflict
is judged on the UAS minima (`Conflict.uas_minima`), `alert_levels` otherwise.
Both sets name the same levels in the same order, so a level index means the
same for every pair; "the first level" below is the first of the pair's set.

A pair meets a level when the share of its sample pairs whose first loss of
separation comes within that level's `max_time_to_los_s` reaches the level's
`min_probability` (`Conflict.probability_within`). Its alert is raised when it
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
(`Conflict.current_los`), and again each time it is lost anew within one
alert; a loss of separation with no alert yet raises the alert, then emits
`loss` in the same cycle.

A cleared event says why (`reason`): `resolved` (the pair no longer meets the
clearing threshold), `aircraft lost` (one of the two is no longer tracked),
`new recording` (a replay's message time jumped back) or `restart` (an alert
an earlier run left open in the alerts file, see `JsonlSink`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Protocol

from utm_predict.config import AlertLevel, Hysteresis
from utm_predict.conflict import Conflict
from utm_predict.core import AircraftId

log = logging.getLogger("utm_predict.alerts")


@dataclass(frozen=True)
class AlertEvent:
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


class _Alert:
    """The live episode of one pair."""

    __slots__ = ("alert_id", "pair", "uas", "level", "conflict", "predictor", "classes", "below_since",
                 "released_since", "reported_time_to_los_s", "reported_at", "in_loss")

    def __init__(self, alert_id: str, pair: tuple[AircraftId, AircraftId], level: int, conflict: Conflict,
                 predictor: str, classes: tuple[str, str]) -> None:
        self.alert_id = alert_id
        self.pair = pair
        self.uas = conflict.uas_minima  # judged with the UAS levels
        self.level = level  # index into the pair's levels
        self.conflict: Conflict | None = conflict  # this cycle's; None when no loss is predicted
        self.predictor = predictor
        self.classes = classes
        self.below_since: float | None = None  # under the current level since
        self.released_since: float | None = None  # under the clearing threshold (or absent) since
        self.reported_time_to_los_s: float | None = None  # the figure of the last event, and its time
        self.reported_at = 0.0
        self.in_loss = conflict.current_los

    def strayed(self, now: float) -> bool:
        """Whether the time to loss now differs by TIME_TO_LOS_MOVE_S from the count-down of the one
        last reported, or is predicted again after an event that predicted no loss.

        A figure that goes is not reported by itself: a cycle or two without a losing sample pair
        is the samples' noise, and a loss that stays unpredicted lowers the level or clears the
        alert after `clear_after_s`, which is reported."""
        if self.conflict is None:
            return False
        if self.reported_time_to_los_s is None:
            return True
        counted = max(0.0, self.reported_time_to_los_s - (now - self.reported_at))
        return abs(self.conflict.time_to_los_s - counted) >= TIME_TO_LOS_MOVE_S


class AlertManager:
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
        self._alerts: dict[tuple[AircraftId, AircraftId], _Alert] = {}
        self._qualifying_since: dict[tuple[AircraftId, AircraftId], float] = {}  # pairs without an alert yet
        self._started = False

    @property
    def active(self) -> dict[tuple[AircraftId, AircraftId], str]:
        """Pairs with a live alert → their level name."""
        return {pair: self.levels[a.level].name for pair, a in self._alerts.items()}

    def levels_for(self, uas_minima: bool) -> tuple[AlertLevel, ...]:
        return self.levels_uas if uas_minima else self.levels

    def level_of(self, conflict: Conflict) -> int:
        """Index of the most severe level of its set the conflict meets, -1 for none."""
        levels = self.levels_for(conflict.uas_minima)
        if conflict.current_los:
            return len(levels) - 1
        for k in range(len(levels) - 1, -1, -1):
            level = levels[k]
            if conflict.probability_within(level.max_time_to_los_s) >= level.min_probability:
                return k
        return -1

    def update(self, now: float, conflicts: list[Conflict],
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
        if not conflicts and not self._alerts and not self._qualifying_since:
            return []  # most cycles of a quiet sky: nothing to advance
        tracked = predictor_of if isinstance(predictor_of, Mapping) else None
        name_of = predictor_of.__getitem__ if isinstance(predictor_of, Mapping) else predictor_of
        class_of = class_of or {}
        current = {c.aircraft: c for c in conflicts}
        hold = self.hysteresis.clear_after_s
        events = []
        for pair in sorted(current.keys() | self._alerts.keys() | self._qualifying_since.keys()):
            conflict = current.get(pair)
            target = -1 if conflict is None else self.level_of(conflict)
            alert = self._alerts.get(pair)
            predictor = None if conflict is None else "+".join(sorted({name_of(pair[0]), name_of(pair[1])}))
            if alert is None:
                if target < 0:
                    self._qualifying_since.pop(pair, None)
                    continue
                since = self._qualifying_since.setdefault(pair, now)
                if conflict.current_los or now - since >= self.hysteresis.raise_after_s:
                    del self._qualifying_since[pair]
                    classes = (class_of.get(pair[0], "unknown"), class_of.get(pair[1], "unknown"))
                    alert = _Alert(_alert_id(pair, now), pair, target, conflict, predictor, classes)
                    self._alerts[pair] = alert
                    self._emit(events, now, "raised", alert)
                    if conflict.current_los:
                        self._emit(events, now, "loss", alert)
                continue
            alert.conflict = conflict
            if conflict is not None:
                alert.predictor, alert.uas = predictor, conflict.uas_minima
            first = self.levels_for(alert.uas)[0]

            if conflict is None or (conflict.probability_within(first.max_time_to_los_s)
                                    < first.min_probability * self.hysteresis.clear_probability_factor):
                alert.released_since = now if alert.released_since is None else alert.released_since
                if now - alert.released_since >= hold:
                    del self._alerts[pair]
                    lost = tracked is not None and not (pair[0] in tracked and pair[1] in tracked)
                    self._emit(events, now, "cleared", alert, reason="aircraft lost" if lost else "resolved")
                    continue
            else:
                alert.released_since = None

            changed = False
            if target >= alert.level:
                alert.below_since = None
                if target > alert.level:
                    alert.level, changed = target, True
            else:
                alert.below_since = now if alert.below_since is None else alert.below_since
                lower = max(target, 0)  # an alert that has not cleared holds at least the first level
                if now - alert.below_since >= hold and lower != alert.level:
                    alert.level, alert.below_since, changed = lower, None, True
            in_loss = conflict is not None and conflict.current_los
            new_loss, regained = in_loss and not alert.in_loss, alert.in_loss and not in_loss
            alert.in_loss = in_loss
            # A loss reports the figures itself; a regained separation ends what the loss reported. A
            # level held only by the hysteresis has no figures of its own to correct: the next event
            # is its fall, or the pair meeting it again.
            strayed = not new_loss and target >= alert.level and alert.strayed(now)
            if changed or regained or strayed:
                self._emit(events, now, "updated", alert)
            if new_loss:
                self._emit(events, now, "loss", alert)
        return events

    def clear_all(self, now: float) -> list[AlertEvent]:
        """Clear every live alert at once (a replay's message time jumped back: the recording they were
        about has ended); returns the events."""
        events = []
        for pair in sorted(self._alerts):
            self._emit(events, now, "cleared", self._alerts.pop(pair), reason="new recording")
        self._qualifying_since.clear()
        return events

    def close(self, now: float) -> None:
        """On shutdown: live alerts stay as last reported; the sinks are flushed and closed."""
        if self._alerts:
            log.info("shutting down at %.1f with %d alert(s) still raised", now, len(self._alerts))
        for sink in self.sinks:
            sink.close()

    def _emit(self, events: list[AlertEvent], now: float, kind: str, alert: _Alert,
              reason: str | None = None) -> None:
        """Hand the event to every sink as soon as it happens, and collect it (figures: AlertEvent)."""
        levels = self.levels_for(alert.uas)
        c = alert.conflict
        if kind == "cleared":
            c = c if reason == "resolved" else None  # the last cycle's conflict no longer applies
            probability = None if c is None else c.probability_within(levels[0].max_time_to_los_s)
            times = None, None
            current_los = False if reason == "resolved" else None
        else:
            probability = None if c is None else c.probability_within(levels[alert.level].max_time_to_los_s)
            times = (None, None) if c is None else (c.time_to_los_s, c.earliest_time_to_los_s)
            current_los = c is not None and c.current_los
            alert.reported_time_to_los_s, alert.reported_at = times[0], now
        distances = (None, None) if c is None else (c.min_horizontal_m, c.min_vertical_m)
        event = AlertEvent(now, kind, levels[alert.level].name, alert.pair, probability, *times, *distances,
                           alert.predictor, current_los, alert.alert_id, alert.classes, reason)
        for sink in self.sinks:
            sink.emit(event)
        events.append(event)


def _alert_id(pair: tuple[AircraftId, AircraftId], raised_at: float) -> str:
    """Short id of one pair episode, the same on every replay of the same input."""
    return hashlib.blake2s(f"{pair[0]}|{pair[1]}|{raised_at!r}".encode(), digest_size=4).hexdigest()
