"""One snapshot of the daemon's figures, and its two text renderings.

The status line, the run summary, `/metrics` and the live page all render the same `Stats`
value, taken by `Daemon.stats()` between messages; none of them reads a stage.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

ALERT_EVENTS = ("raised", "updated", "loss", "cleared")


@dataclass
class CycleTimes:
    """Wall time of recent cycles (a measurement, not a clock the stages read)."""

    durations_s: deque = field(default_factory=lambda: deque(maxlen=10_000))
    count: int = 0
    overruns: int = 0  # cycles longer than the cycle period
    skipped: int = 0  # cycles not run, live, to catch up after an overrun

    def add(self, seconds: float, period_s: float) -> None:
        self.durations_s.append(seconds)
        self.count += 1
        if seconds > period_s:
            self.overruns += 1

    def percentile_ms(self, q: float) -> float:
        if not self.durations_s:
            return math.nan
        return float(np.percentile(np.fromiter(self.durations_s, float), q) * 1000.0)


@dataclass(frozen=True, kw_only=True)
class Stats:
    """The daemon's figures at one moment (counts since the start)."""

    now: float | None  # message time of the latest message or tick
    messages: dict[str, int]  # by MAVLink message type
    rejects: dict[str, int]  # by reason
    aircraft: int  # live tracks
    report_ages_s: tuple[tuple[str, float], ...]  # (aircraft, message time since its last report), by id
    aircraft_seen: int
    fusions: int
    identity_conflicts: int
    superseded: int
    recordings: int
    alert_events: dict[str, int]  # by event kind, of the first alert settings
    alerts_active: int
    cycles: int
    cycle_p50_ms: float
    cycle_p99_ms: float
    overruns: int
    skipped: int
    cycle_s: float
    predictor: str
    predictions: dict[str, int]  # aircraft-cycles by predictor

    @property
    def messages_total(self) -> int:
        return sum(self.messages.values())

    @property
    def rejects_total(self) -> int:
        return sum(self.rejects.values())

    def status_line(self, messages_per_s: float) -> str:
        return (f"aircraft {self.aircraft}, messages/s {messages_per_s:.1f}, rejects {self.rejects_total}, "
                f"alerts raised {self.alert_events['raised']}, cycle p50 {self.cycle_p50_ms:.1f} ms "
                f"p99 {self.cycle_p99_ms:.1f} ms, cycle overruns {self.overruns} ({self.skipped} cycles skipped)")

    def summary(self) -> str:
        by_type = sorted(self.messages.items(), key=lambda kv: -kv[1])  # ties in first-seen order
        predicted = sorted(self.predictions.items(), key=lambda kv: -kv[1])  # ties in first-seen order
        lines = [
            f"messages read: {self.messages_total} ({', '.join(f'{k} {v}' for k, v in by_type)})",
            f"rejected: {self.rejects_total}" + "".join(f"\n  {reason}: {n}" for reason, n in sorted(self.rejects.items())),
            f"aircraft tracked: {self.aircraft_seen}"
            + (f" ({self.fusions} fused with another source's track)" if self.fusions else ""),
            *([f"recordings: {self.recordings} (message time jumped back)"] if self.recordings > 1 else []),
            f"cycles: {self.cycles} (p50 {self.cycle_p50_ms:.1f} ms, p99 {self.cycle_p99_ms:.1f} ms"
            + (f", {self.overruns} over the {self.cycle_s:g} s period, {self.skipped} skipped" if self.overruns else "")
            + f"), predictor {self.predictor}"
            + (f" (aircraft-cycles: {', '.join(f'{k} {v}' for k, v in predicted)})" if predicted else ""),
            f"alerts: raised {self.alert_events['raised']}, updated {self.alert_events['updated']}, "
            f"losses of separation {self.alert_events['loss']}, cleared {self.alert_events['cleared']}",
        ]
        return "\n".join(lines)
