"""How good the alerts of a run were, judged against the positions the aircraft really flew.

The truth is the recorded tlog itself: every report is decoded by the
daemon's own decoder into its ENU frame and kept once per aircraft per whole
second (the last report of that second). Aircraft are named by their ids'
text, as the alerts file names them: an alert is matched to the truth by
the names an operator reads, with nothing read back into an id. At each second, every pair of
aircraft present is compared; a pair inside both minima of its class pair is
losing separation, and consecutive such seconds of one pair are one loss of
separation episode. Who is on the ground, which pairs can never conflict,
the minima of each pair and which tracks are one aircraft are decided by
`airspace.AirspaceRules`, the daemon's own rules: a pair the daemon leaves
out is never an episode, and an alert about it is a false one.

    detection rate   share of episodes with a raised alert for the pair before
                     the episode's first second, not cleared by then
    lead time        episode start − raise time of that alert (median, 10th percentile)
    false alert      a raised alert whose pair never came within FALSE_ALERT_MARGIN
                     times both thresholds from the raise time to lookahead_s after it
    flight hours     airborne aircraft-seconds / 3600
    recording hours  seconds in which the recording holds a report of any aircraft / 3600:
                     the time the receiver had traffic to watch. (TrajAir keeps only those
                     stretches, so a live receiver's idle hours never dilute the rate.)

Scored for one alert level (`level=`), an alert is the stretch during which
the pair's alert is at that level or a more severe one: it is raised when the
alert reaches the level (raised there, or updated up to it) and ends when the
alert falls below it or clears. So an alert counts as false for every level it
reached, and a loss of separation is detected at a level only if that level
was reached before it began. Without `level`, an alert runs from raised to
cleared, whatever its level.
"""

from __future__ import annotations

import json
import math
import tempfile
from time import perf_counter
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from utm_predict import airspace
from utm_predict.airspace import AirspaceRules, AirspaceState
from utm_predict.core import AircraftClass
from utm_predict.alerts import AlertEvent, MemorySink
from utm_predict.config import Config
from utm_predict.daemon import Daemon
from utm_predict.mavlink.decode import Decoder
from utm_predict.mavlink.source import TlogSource
from utm_predict.offline.trajair_tlog import converted
from utm_predict.predict.registry import load_predictor
from utm_predict.rejects import Rejects
from utm_predict.replay import replay
from utm_predict.tracking import PAIR_START_GRACE_S, configured_alias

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
    recording_hours: float
    level: str | None = None  # the level scored; None: whole alerts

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

    @property
    def false_alerts_per_recording_hour(self) -> float:
        return self.false_alerts / self.recording_hours if self.recording_hours > 0 else math.nan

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
            "recording_hours": self.recording_hours,
            "false_alerts_per_recording_hour": self.false_alerts_per_recording_hour,
            "level": self.level,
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
        per_recording_hour = self.false_alerts_per_recording_hour
        rows = [*([("alert level", f"{self.level} or more severe")] if self.level else []),
            ("loss of separation episodes", f"{len(self.episodes)}"),
            ("detected before they began", f"{self.detected} ({rate})"),
            ("lead time median / p10", f"{seconds(self.lead_time_median_s)} / {seconds(self.lead_time_p10_s)}"),
            ("alerts raised", f"{len(self.alerts)}"),
            ("false alerts", f"{self.false_alerts} ({'-' if math.isnan(per_hour) else f'{per_hour:.2f}'} "
                             f"per flight hour, {self.flight_hours:.2f} flight hours; "
                             f"{'-' if math.isnan(per_recording_hour) else f'{per_recording_hour:.2f}'} "
                             f"per hour of recording, {self.recording_hours:.2f} h)"),
        ]
        lines = [f"{name:<30} {value}" for name, value in rows]
        for e in self.episodes:
            lead = "missed" if e.raised_at is None else f"lead {e.lead_time_s:.0f} s"
            lines.append(f"  episode {e.aircraft[0]}-{e.aircraft[1]} {e.start:.0f}…{e.end:.0f}: {lead}")
        return "\n".join(lines)


@dataclass
class Truth:
    """The truth tlog once per aircraft per whole second, rows sorted by (second, aircraft)."""

    ids: list[str]  # the ids' text, sorted (as the ids sort), so aircraft index order is id order
    index: dict[str, int]
    second: np.ndarray  # (N,) int64
    aircraft: np.ndarray  # (N,) int64 index into ids
    position: np.ndarray  # (N, 3) m ENU
    state: AirspaceState  # of each row: on the ground, manned, manned at field level
    fused: dict[str, str]  # id of a second source's track → the aircraft it was folded into
    recording_hours: float  # seconds holding any report / 3600


def score(cfg: Config, alerts: str | Path | Iterable[Mapping | AlertEvent], truth: str | Path | Truth,
          level: str | None = None) -> AlertScore:
    """Score `alerts` (a JSON-lines path, or events as dicts or AlertEvents) against a truth tlog.

    `truth` may also be the tlog already read with `read_truth` (with the same
    reference and ground settings), to score many runs on one recording. `level`: score
    the alerts at that level of `cfg.alert_levels` or above (module docstring).
    """
    if not isinstance(truth, Truth):
        truth = read_truth(cfg, truth)
    code, second, los = _near_pair_seconds(cfg, truth)
    n_ids = len(truth.ids)
    near_seconds = _seconds_by_pair(code, second)

    severity = None
    if level is not None:
        names = [lv.name for lv in cfg.alert_levels]
        if level not in names:
            raise ValueError(f"no alert level {level!r} in the config (levels: {', '.join(names)})")
        severity = {name: k for k, name in enumerate(names)}, names.index(level)
    raised = _alert_intervals(_events(alerts), truth.fused, severity)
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

    flight_hours = float(np.count_nonzero(~truth.state.on_ground)) / 3600.0
    return AlertScore(tuple(episodes), tuple(scored_alerts), flight_hours, float(cfg.lookahead_s),
                      truth.recording_hours, level)


def read_truth(cfg: Config, tlog_path: str | Path) -> Truth:
    """The positions recorded in `tlog_path`, once per aircraft per second, in `cfg`'s frame."""
    rejects = Rejects()
    decoder = Decoder.from_config(cfg, rejects)
    folded_into = configured_alias(cfg.identity)
    names, seconds, positions, velocities, reported, heights_above_takeoff = [], [], [], [], [], []
    reported_parked, reported_armed = [], []
    class_of, source_of = {}, {}
    with TlogSource(tlog_path, rejects) as source:
        for time, msg in source:
            obs = decoder.decode(msg, time)
            if obs is None:
                continue
            aircraft_id = folded_into.get(obs.aircraft_id, obs.aircraft_id)
            name = str(aircraft_id)
            if aircraft_id == obs.aircraft_id:
                class_of[name], source_of[name] = obs.aircraft_class, obs.source
            names.append(name)
            seconds.append(math.floor(obs.time))
            positions.append(obs.position)
            velocities.append((math.nan,) * 3 if obs.velocity is None else obs.velocity)
            reported.append(obs.reported_on_ground)
            heights_above_takeoff.append(obs.height_above_takeoff_m)
            reported_parked.append(obs.parked)
            reported_armed.append(obs.armed)
    for name in names:  # an id only ever heard under a mapping still needs a class
        class_of.setdefault(name, AircraftClass.UNKNOWN)
        source_of.setdefault(name, "adsb")
    ids = sorted(set(names))
    index = {a: i for i, a in enumerate(ids)}
    aircraft = np.array([index[a] for a in names], dtype=np.int64)
    second = np.array(seconds, dtype=np.int64)
    position = np.array(positions, dtype=float).reshape(-1, 3)
    velocity = np.array(velocities, dtype=float).reshape(-1, 3)
    reported_on_ground = np.array(reported, dtype=bool)
    height_above_takeoff = np.array(heights_above_takeoff, dtype=float)
    parked, armed = np.array(reported_parked, dtype=bool), np.array(reported_armed, dtype=bool)

    # Per aircraft, the last report of each second (a stable sort keeps file order within a second).
    recording_hours = len(np.unique(second)) / 3600.0
    order = np.lexsort((second, aircraft))
    columns = (aircraft, second, position, velocity, reported_on_ground, height_above_takeoff, parked, armed)
    columns = tuple(c[order] for c in columns)
    aircraft, second = columns[0], columns[1]
    last_of_second = np.r_[(aircraft[1:] != aircraft[:-1]) | (second[1:] != second[:-1]), True][:len(aircraft)]
    aircraft, second, position, velocity, reported_on_ground, height_above_takeoff, parked, armed = (
        c[last_of_second] for c in columns)
    velocity = np.where(np.isnan(velocity), _velocity_from_positions(aircraft, second, position), velocity)

    fused = _one_aircraft(cfg, ids, class_of, source_of, aircraft, second, position, velocity)
    keep = ~np.isin(aircraft, [index[a] for a in fused])
    aircraft, second, position, velocity, reported_on_ground, height_above_takeoff, parked, armed = (
        c[keep] for c in (aircraft, second, position, velocity, reported_on_ground, height_above_takeoff, parked,
                          armed))

    # An unknown speed (a lone report without velocity) counts as airborne, so the pair is judged.
    rules = AirspaceRules.from_config(cfg)
    state = rules.state([class_of[ids[a]] for a in aircraft.tolist()], position[:, 2],
                        np.linalg.norm(velocity, axis=1), reported_on_ground, height_above_takeoff, parked, armed)
    order = np.lexsort((aircraft, second))
    return Truth(ids, index, second[order], aircraft[order], position[order],
                 AirspaceState(*(getattr(state, f)[order] for f in ("on_ground", "manned_at_field_level",
                                                                    "manned", "parked"))), fused, recording_hours)


def _one_aircraft(cfg: Config, ids: list[str], class_of: dict, source_of: dict, aircraft: np.ndarray,
                  second: np.ndarray, position: np.ndarray, velocity: np.ndarray) -> dict[str, str]:
    """Rule 5 on the recording: folded id → kept id for the pairs the daemon fuses automatically.

    A pair is one aircraft when it is together from its first common second (no later than
    PAIR_START_GRACE_S after the younger one began) for identity.fuse_after_s.
    """
    if not cfg.identity.auto_fuse:
        return {}
    candidates = [k for k, a in enumerate(ids) if airspace.may_fuse(class_of[a])]
    # Rows are sorted by (aircraft, second): each aircraft's rows are one run.
    start, end = np.searchsorted(aircraft, candidates), np.searchsorted(aircraft, candidates, side="right")
    rows = {k: np.arange(a, b) for k, a, b in zip(candidates, start, end)}
    fused: dict[str, str] = {}
    for n, i in enumerate(candidates):
        for j in candidates[n + 1:]:
            a, b = ids[i], ids[j]
            if a in fused or b in fused or not airspace.may_be_one_aircraft(
                    source_of[a], class_of[a], source_of[b], class_of[b]):
                continue
            common, ri, rj = np.intersect1d(second[rows[i]], second[rows[j]], return_indices=True)
            began = max(second[rows[i]][0], second[rows[j]][0])
            if len(common) == 0 or common[0] - began > PAIR_START_GRACE_S:
                continue
            ri, rj = rows[i][ri], rows[j][rj]
            together = airspace.together(cfg.identity, position[ri] - position[rj], velocity[ri] - velocity[rj])
            run = np.argmin(together) if not together.all() else len(together)  # together from the start
            consecutive = np.all(np.diff(common[:run]) == 1)
            if run and consecutive and common[run - 1] - common[0] >= cfg.identity.fuse_after_s:
                kept, folded = sorted((a, b), key=lambda x: (airspace.SOURCE_PRIORITY.get(source_of[x], 9), x))
                fused[folded] = kept
    return fused


def _velocity_from_positions(aircraft: np.ndarray, second: np.ndarray, position: np.ndarray) -> np.ndarray:
    """Per row (sorted by aircraft, second): (N, 3) velocity from the previous report of the
    aircraft, else the next; NaN for a lone report."""
    same = (aircraft[1:] == aircraft[:-1])[:, None]
    step = np.diff(position, axis=0) / np.maximum(np.diff(second), 1)[:, None]
    step = np.where(same, step, np.nan)
    nothing = np.full((1, 3), np.nan)
    before, after = np.r_[nothing, step], np.r_[step, nothing]
    return np.where(np.isnan(before), after, before)


def _near_pair_seconds(cfg: Config, truth: Truth) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pair code, second, inside both minima) of every pair-second within the false-alert
    margin of its minima and able to conflict, sorted by (pair code, second).

    Pair code: i * len(ids) + j with i < j, the aircraft indices (so ids[i] < ids[j]).
    """
    n = len(truth.second)
    n_ids = len(truth.ids)
    rules = AirspaceRules.from_config(cfg)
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
        h_sep, v_sep = rules.minima(truth.state, first, second_row)
        near = ((horizontal < FALSE_ALERT_MARGIN * h_sep) & (vertical < FALSE_ALERT_MARGIN * v_sep)
                & rules.may_conflict(truth.state, first, second_row))
        first, second_row = first[near], second_row[near]
        codes.append(truth.aircraft[first] * n_ids + truth.aircraft[second_row])
        seconds.append(truth.second[first])
        losing.append((horizontal[near] < h_sep[near]) & (vertical[near] < v_sep[near]))
    if not codes:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0, dtype=bool)
    code, second, los = np.concatenate(codes), np.concatenate(seconds), np.concatenate(losing)
    order = np.lexsort((second, code))
    return code[order], second[order], los[order]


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


def _events(alerts: str | Path | Iterable[Mapping | AlertEvent]) -> list[tuple[float, str, tuple[str, str], str | None]]:
    """(time, event, sorted pair, level name) of every alert event, in time order."""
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
            level = record.get("level")
            events.append((float(record["time"]), str(record["event"]), pair,
                           level if isinstance(level, str) else None))
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"alert {number} needs time, event and a pair of aircraft: {record!r}") from None
    events.sort(key=lambda e: e[0])  # stable: events of one time keep their written order
    return events


def _alert_intervals(events: list[tuple[float, str, tuple[str, str], str | None]], fused: Mapping[str, str],
                     severity: tuple[dict[str, int], int] | None = None
                     ) -> list[tuple[tuple[str, str], float, float | None]]:
    """(pair, raise time, clear time or None) of every raised alert, a folded id read as its aircraft.

    severity: (level name → index, the index scored): each stretch at that level or above
    is an alert of its own; an event of a level the config does not name counts as the least
    severe."""
    open_at: dict[tuple[str, str], int] = {}
    intervals: list[list] = []
    for time, event, pair, level in events:
        pair = tuple(sorted(fused.get(a, a) for a in pair))
        if event == "cleared":
            reached = False
        elif event in ("raised", "updated"):
            reached = severity is None or severity[0].get(level, 0) >= severity[1]
            if severity is None and event == "updated":
                continue
        else:  # loss and any later kind: no change of level
            continue
        if reached and pair not in open_at:
            open_at[pair] = len(intervals)
            intervals.append([pair, time, None])
        elif not reached and pair in open_at:
            intervals[open_at.pop(pair)][2] = time
    return [tuple(i) for i in intervals]


def replay_settings(settings: list[Config], tlog: str | Path) -> tuple[float, list[list[AlertEvent]]]:
    """Replay `tlog` once with the first config's predictor, every config's alert settings alerting on
    the same predictions: (wall seconds of the replay, each config's events, in order)."""
    sinks = [MemorySink() for _ in settings]
    first = settings[0]
    daemon = Daemon(first, load_predictor(first.predictor, first.checkpoint), [sinks[0]])
    for cfg, sink in zip(settings[1:], sinks[1:]):
        daemon.cycle.add_alert_settings(cfg, [sink])
    started = perf_counter()
    replay(tlog, daemon)
    daemon.finish()
    return perf_counter() - started, [sink.events for sink in sinks]


def trajair_recordings(cfg: Config, data_dir: str | Path, subsets: Iterable[str], split: str,
                       directory: str | Path | None = None) -> Iterator[tuple[str, Path, Truth]]:
    """(subset, tlog, its truth) of each TrajAir split part, converted into `directory` and reused from
    there (None: a scratch folder, removed after)."""
    with tempfile.TemporaryDirectory() as scratch:
        folder = Path(directory or scratch)
        folder.mkdir(parents=True, exist_ok=True)
        for subset in subsets:
            tlog = converted(data_dir, subset, split, folder)
            yield subset, tlog, read_truth(cfg, tlog)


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
