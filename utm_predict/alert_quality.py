"""How good the alerts of a run were, judged against the positions the aircraft really flew.

The truth is the recorded tlog itself: every report is decoded into the
daemon's ENU frame and kept once per aircraft per whole second (the last
report of that second). At each second, every pair of aircraft present is
compared; a pair inside both `separation.horizontal_m` and
`separation.vertical_m` is losing separation, and consecutive such seconds of
one pair are one loss of separation episode. Pairs with both aircraft on the
ground, or one on the ground and the other at field level (a take-off or
landing roll past a holding aircraft), are left out everywhere, as the daemon
leaves them out: they are never an episode, and an alert about them is a
false one.

    detection rate   share of episodes with a raised alert for the pair before
                     the episode's first second, not cleared by then
    lead time        episode start − raise time of that alert (median, 10th percentile)
    false alert      a raised alert whose pair never came within FALSE_ALERT_MARGIN
                     times both thresholds from the raise time to lookahead_s after it
    flight hours     airborne aircraft-seconds / 3600
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from utm_predict import geo
from utm_predict.alerts import AlertEvent
from utm_predict.config import Config
from utm_predict.mavlink.decode import Decoder
from utm_predict.mavlink.source import TlogSource
from utm_predict.rejects import Rejects

FALSE_ALERT_MARGIN = 1.5
# Pair-seconds compared in one vectorised block: bounds memory on long, busy logs.
PAIR_CHUNK = 2_000_000


@dataclass(frozen=True)
class Episode:
    """Seconds `start` … `end` (inclusive, Unix s) of one pair's loss of separation."""

    aircraft: tuple[str, str]
    start: float
    end: float
    raised_at: float | None  # the alert that was active when the episode began, if any

    @property
    def lead_time_s(self) -> float | None:
        return None if self.raised_at is None else self.start - self.raised_at


@dataclass(frozen=True)
class RaisedAlert:
    aircraft: tuple[str, str]
    time: float
    cleared_at: float | None
    false_alert: bool


@dataclass(frozen=True)
class AlertScore:
    episodes: tuple[Episode, ...]
    alerts: tuple[RaisedAlert, ...]
    flight_hours: float
    lookahead_s: float

    @property
    def detected(self) -> int:
        return sum(e.raised_at is not None for e in self.episodes)

    @property
    def detection_rate(self) -> float:
        return self.detected / len(self.episodes) if self.episodes else math.nan

    @property
    def lead_times_s(self) -> np.ndarray:
        return np.array([e.lead_time_s for e in self.episodes if e.raised_at is not None], dtype=float)

    @property
    def lead_time_median_s(self) -> float:
        lead = self.lead_times_s
        return float(np.median(lead)) if len(lead) else math.nan

    @property
    def lead_time_p10_s(self) -> float:
        lead = self.lead_times_s
        return float(np.percentile(lead, 10)) if len(lead) else math.nan

    @property
    def false_alerts(self) -> int:
        return sum(a.false_alert for a in self.alerts)

    @property
    def false_alerts_per_flight_hour(self) -> float:
        return self.false_alerts / self.flight_hours if self.flight_hours > 0 else math.nan

    def to_dict(self) -> dict:
        return {
            "episodes": len(self.episodes),
            "detected": self.detected,
            "detection_rate": self.detection_rate,
            "lead_time_median_s": self.lead_time_median_s,
            "lead_time_p10_s": self.lead_time_p10_s,
            "alerts_raised": len(self.alerts),
            "false_alerts": self.false_alerts,
            "flight_hours": self.flight_hours,
            "false_alerts_per_flight_hour": self.false_alerts_per_flight_hour,
            "false_alert_margin": FALSE_ALERT_MARGIN,
            "lookahead_s": self.lookahead_s,
            "episode_list": [{**asdict(e), "lead_time_s": e.lead_time_s} for e in self.episodes],
            "alert_list": [asdict(a) for a in self.alerts],
        }

    def table(self) -> str:
        def seconds(value: float) -> str:
            return "-" if math.isnan(value) else f"{value:.1f} s"

        rate = "-" if math.isnan(self.detection_rate) else f"{100 * self.detection_rate:.1f} %"
        per_hour = self.false_alerts_per_flight_hour
        rows = [
            ("loss of separation episodes", f"{len(self.episodes)}"),
            ("detected before they began", f"{self.detected} ({rate})"),
            ("lead time median / p10", f"{seconds(self.lead_time_median_s)} / {seconds(self.lead_time_p10_s)}"),
            ("alerts raised", f"{len(self.alerts)}"),
            ("false alerts", f"{self.false_alerts} ({'-' if math.isnan(per_hour) else f'{per_hour:.2f}'} "
                             f"per flight hour, {self.flight_hours:.2f} flight hours)"),
        ]
        lines = [f"{name:<30} {value}" for name, value in rows]
        for e in self.episodes:
            lead = "missed" if e.raised_at is None else f"lead {e.lead_time_s:.0f} s"
            lines.append(f"  episode {e.aircraft[0]}-{e.aircraft[1]} {e.start:.0f}…{e.end:.0f}: {lead}")
        return "\n".join(lines)


@dataclass
class Truth:
    """The truth tlog once per aircraft per whole second, rows sorted by (second, aircraft)."""

    ids: list[str]  # sorted, so aircraft index order is id order
    index: dict[str, int]
    second: np.ndarray  # (N,) int64
    aircraft: np.ndarray  # (N,) int64 index into ids
    position: np.ndarray  # (N, 3) m ENU
    on_ground: np.ndarray  # (N,) bool
    at_field_level: np.ndarray  # (N,) bool, below ground.max_height_m at any speed


def score(cfg: Config, alerts: str | Path | Iterable[Mapping | AlertEvent], truth: str | Path | Truth) -> AlertScore:
    """Score `alerts` (a JSON-lines path, or events as dicts or AlertEvents) against a truth tlog.

    `truth` may also be the tlog already read with `read_truth` (with the same
    reference and ground settings), to score many runs on one recording.
    """
    if not isinstance(truth, Truth):
        truth = read_truth(cfg, truth)
    code, second, los = _near_pair_seconds(cfg, truth)
    n_ids = len(truth.ids)
    near_seconds = _seconds_by_pair(code, second)

    raised = _alert_intervals(_events(alerts))
    scored_alerts = []
    for pair, time, cleared_at in raised:
        known = pair[0] in truth.index and pair[1] in truth.index
        code_of_pair = truth.index[pair[0]] * n_ids + truth.index[pair[1]] if known else None
        seconds = near_seconds.get(code_of_pair, np.zeros(0, dtype=np.int64))
        # Whole seconds from the one holding the raise time to the end of the lookahead.
        lo = np.searchsorted(seconds, math.floor(time))
        hi = np.searchsorted(seconds, time + cfg.lookahead_s, side="right")
        scored_alerts.append(RaisedAlert(pair, time, cleared_at, bool(hi <= lo)))

    episodes = []
    for pair_code, start, end in _episodes(code[los], second[los]):
        pair = (truth.ids[pair_code // n_ids], truth.ids[pair_code % n_ids])
        # At most one alert of a pair is active at a time: the latest raised before the start.
        active = [t for p, t, cleared in raised if p == pair and t < start and (cleared is None or cleared > start)]
        episodes.append(Episode(pair, float(start), float(end), max(active) if active else None))

    flight_hours = float(np.count_nonzero(~truth.on_ground)) / 3600.0
    return AlertScore(tuple(episodes), tuple(scored_alerts), flight_hours, float(cfg.lookahead_s))


def read_truth(cfg: Config, tlog_path: str | Path) -> Truth:
    """The positions recorded in `tlog_path`, once per aircraft per second, in `cfg`'s frame."""
    frame = geo.LocalFrame(cfg.reference.lat, cfg.reference.lon, cfg.reference.elevation_m)
    rejects = Rejects()
    decoder = Decoder(frame, rejects)
    names, seconds, positions, speeds = [], [], [], []
    with TlogSource(tlog_path, rejects) as source:
        for time, msg in source:
            obs = decoder.decode(msg, time)
            if obs is None:
                continue
            names.append(obs.aircraft_id)
            seconds.append(math.floor(obs.time))
            positions.append(obs.position)
            speeds.append(math.nan if obs.velocity is None else float(np.linalg.norm(obs.velocity)))
    ids = sorted(set(names))
    index = {a: i for i, a in enumerate(ids)}
    aircraft = np.array([index[a] for a in names], dtype=np.int64)
    second = np.array(seconds, dtype=np.int64)
    position = np.array(positions, dtype=float).reshape(-1, 3)
    speed = np.array(speeds, dtype=float)

    # Per aircraft, the last report of each second (a stable sort keeps file order within a second).
    order = np.lexsort((second, aircraft))
    aircraft, second, position, speed = aircraft[order], second[order], position[order], speed[order]
    last_of_second = np.r_[(aircraft[1:] != aircraft[:-1]) | (second[1:] != second[:-1]), True][:len(aircraft)]
    aircraft, second, position, speed = (a[last_of_second] for a in (aircraft, second, position, speed))
    speed = np.where(np.isnan(speed), _speed_from_positions(aircraft, second, position), speed)
    # An unknown speed (a lone report without velocity) counts as airborne, so the pair is judged.
    at_field_level = position[:, 2] < cfg.ground.max_height_m
    on_ground = (speed < cfg.ground.max_speed_ms) & at_field_level

    order = np.lexsort((aircraft, second))
    return Truth(ids, index, second[order], aircraft[order], position[order], on_ground[order],
                  at_field_level[order])


def _speed_from_positions(aircraft: np.ndarray, second: np.ndarray, position: np.ndarray) -> np.ndarray:
    """Per row (sorted by aircraft, second): speed from the previous report of the aircraft, else the next."""
    same = aircraft[1:] == aircraft[:-1]
    step = np.linalg.norm(np.diff(position, axis=0), axis=1) / np.maximum(np.diff(second), 1)
    step = np.where(same, step, np.nan)
    before, after = np.r_[np.nan, step], np.r_[step, np.nan]
    return np.where(np.isnan(before), after, before)


def _near_pair_seconds(cfg: Config, truth: Truth) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pair code, second, inside both thresholds) of every pair-second within the false-alert
    margin and not runway traffic, sorted by (pair code, second).

    Pair code: i * len(ids) + j with i < j, the aircraft indices (so ids[i] < ids[j]).
    """
    n = len(truth.second)
    n_ids = len(truth.ids)
    h_sep, v_sep = cfg.separation.horizontal_m, cfg.separation.vertical_m
    # Rows after each row within its second: the partners it is paired with.
    group_end = np.searchsorted(truth.second, truth.second, side="right")
    partners = group_end - np.arange(n) - 1
    cumulative = np.cumsum(partners)
    edges = np.unique(np.r_[0, np.searchsorted(cumulative, np.arange(PAIR_CHUNK, cumulative[-1] if n else 0,
                                                                      PAIR_CHUNK)), n])
    codes, seconds, losing = [], [], []
    for r0, r1 in zip(edges[:-1], edges[1:]):
        counts = partners[r0:r1]
        first = np.repeat(np.arange(r0, r1), counts)
        run_start = np.repeat(np.cumsum(counts) - counts, counts)
        second_row = first + 1 + np.arange(len(first)) - run_start
        gap = truth.position[first] - truth.position[second_row]
        horizontal = np.hypot(gap[:, 0], gap[:, 1])
        vertical = np.abs(gap[:, 2])
        near = ((horizontal < FALSE_ALERT_MARGIN * h_sep) & (vertical < FALSE_ALERT_MARGIN * v_sep)
                & ~_runway_traffic(truth, first, second_row))
        first, second_row = first[near], second_row[near]
        codes.append(truth.aircraft[first] * n_ids + truth.aircraft[second_row])
        seconds.append(truth.second[first])
        losing.append((horizontal[near] < h_sep) & (vertical[near] < v_sep))
    if not codes:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0, dtype=bool)
    code, second, los = np.concatenate(codes), np.concatenate(seconds), np.concatenate(losing)
    order = np.lexsort((second, code))
    return code[order], second[order], los[order]


def _runway_traffic(truth: Truth, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """The daemon's rule (conflict.ConflictDetector): an aircraft on the ground and one at field
    level (parked, taxiing, or on a take-off or landing roll) are not an airborne encounter."""
    return ((truth.on_ground[first] & truth.at_field_level[second])
            | (truth.at_field_level[first] & truth.on_ground[second]))


def _seconds_by_pair(code: np.ndarray, second: np.ndarray) -> dict[int, np.ndarray]:
    """Pair code → its sorted seconds, from arrays sorted by (code, second)."""
    unique, starts = np.unique(code, return_index=True)
    return {int(c): s for c, s in zip(unique, np.split(second, starts[1:]))}


def _episodes(code: np.ndarray, second: np.ndarray):
    """(pair code, first second, last second) of each run of consecutive seconds of one pair."""
    if len(code) == 0:
        return []
    new = np.r_[True, (code[1:] != code[:-1]) | (np.diff(second) > 1)]
    starts = np.flatnonzero(new)
    ends = np.r_[starts[1:], len(code)] - 1
    return zip(code[starts].tolist(), second[starts].tolist(), second[ends].tolist())


def _events(alerts: str | Path | Iterable[Mapping | AlertEvent]) -> list[tuple[float, str, tuple[str, str]]]:
    """(time, event, sorted pair) of every alert event, in time order."""
    if isinstance(alerts, (str, Path)):
        path = Path(alerts)
        if not path.is_file():
            raise FileNotFoundError(f"alerts file not found: {path}")
        records = []
        for number, line in enumerate(path.read_text().splitlines(), 1):
            if line.strip():
                try:
                    records.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{path} line {number} is not JSON: {exc.msg}") from None
    else:
        records = [a.to_dict() if isinstance(a, AlertEvent) else a for a in alerts]
    events = []
    for number, record in enumerate(records, 1):
        try:
            pair = tuple(sorted(str(a) for a in record["aircraft"]))
            if len(pair) != 2:
                raise ValueError
            events.append((float(record["time"]), str(record["event"]), pair))
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"alert {number} needs time, event and a pair of aircraft: {record!r}") from None
    events.sort(key=lambda e: e[0])  # stable: events of one time keep their written order
    return events


def _alert_intervals(events: list[tuple[float, str, tuple[str, str]]]
                     ) -> list[tuple[tuple[str, str], float, float | None]]:
    """(pair, raise time, clear time or None) of every raised alert."""
    open_at: dict[tuple[str, str], int] = {}
    intervals: list[list] = []
    for time, event, pair in events:
        if event == "raised":
            open_at[pair] = len(intervals)
            intervals.append([pair, time, None])
        elif event == "cleared" and pair in open_at:
            intervals[open_at.pop(pair)][2] = time
    return [tuple(i) for i in intervals]


def write_json(result: AlertScore, path: str | Path) -> None:
    """Every figure, with null for one that is undefined (no episode, no flight time)."""
    def plain(value):
        if isinstance(value, float) and math.isnan(value):
            return None
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        return value

    Path(path).write_text(json.dumps(plain(result.to_dict()), indent=2) + "\n")
