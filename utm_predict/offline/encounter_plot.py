"""`utm-predict plot`: one encounter of a recording, as the daemon saw it.

The tlog is replayed through the daemon (the config's predictor and rules).
Every cycle the two aircraft's positions are kept, and their predicted samples
at the cycle drawn: by default the one that raised the pair's first alert,
else the cycle of their closest approach. The figure has the plan view (both
tracks, the samples fading with time ahead, the positions at that cycle) and
two timelines, horizontal and vertical separation each against its minimum,
with the alert events marked and the loss of separation (both inside their
minima) shaded.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from utm_predict.alerts import Sink
from utm_predict.config import Config
from utm_predict.core import AircraftId
from utm_predict.cycle import CycleResult
from utm_predict.daemon import Daemon
from utm_predict.predict.registry import load_predictor
from utm_predict.replay import replay
from utm_predict.stats import Stats


@dataclass
class _Encounter(Sink):
    """A cycle listener keeping the pair's positions and samples, and a sink of its alert events."""

    pair: tuple[AircraftId, AircraftId]
    times: list[float] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)  # (2, 3) ENU m per cycle with both
    samples: list[np.ndarray] = field(default_factory=list)  # (2, S, 120, 3) per cycle with both
    events: list = field(default_factory=list)

    def __call__(self, result: CycleResult, stats: Stats) -> None:
        now, prediction = result.time, result.prediction
        if prediction is None or not set(self.pair) <= set(prediction.ids):
            return
        index = [prediction.ids.index(a) for a in self.pair]
        self.times.append(now)
        self.positions.append(prediction.positions_m[index])
        self.samples.append(prediction.samples_m[index])

    # An alert sink of the pair's events.
    def emit(self, event) -> None:
        if tuple(event.aircraft) == self.pair:
            self.events.append(event)


EVENT_COLOURS = {"raised": "red", "updated": "orange", "loss": "darkred"}  # cleared: grey

def record(cfg: Config, tlog: str | Path, pair: tuple[AircraftId, AircraftId]) -> _Encounter:
    if not Path(tlog).is_file():
        raise FileNotFoundError(f"tlog not found: {tlog}")
    encounter = _Encounter(tuple(sorted(pair)))
    daemon = Daemon(cfg, load_predictor(cfg.predictor, cfg.checkpoint), [encounter], listeners=[encounter])
    replay(tlog, daemon)
    daemon.finish()
    if not encounter.times:
        raise ValueError(f"{tlog}: {pair[0]} and {pair[1]} were never tracked at the same time")
    return encounter


def plot(cfg: Config, tlog: str | Path, pair: tuple[AircraftId, AircraftId], out: str | Path,
         at: float | None = None) -> str:
    """Draw the encounter to `out`; returns a line saying which cycle's samples are drawn."""
    import matplotlib.pyplot as plt

    fig, line = draw(cfg, tlog, pair, at)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return f"{out}: {line}"


def draw(cfg: Config, tlog: str | Path, pair: tuple[AircraftId, AircraftId], at: float | None = None):
    """The encounter's figure (plan view, horizontal and vertical separation) and a line saying what it shows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    e = record(cfg, tlog, pair)
    times = np.array(e.times)
    positions = np.stack(e.positions)  # (C, 2, 3)
    gap = positions[:, 0] - positions[:, 1]
    horizontal, vertical = np.hypot(gap[:, 0], gap[:, 1]), np.abs(gap[:, 2])
    raised = [ev for ev in e.events if ev.event == "raised"]
    if at is not None:
        chosen, why = int(np.clip(np.searchsorted(times, at, side="right") - 1, 0, len(times) - 1)), "chosen"
    elif raised:
        chosen, why = int(np.searchsorted(times, raised[0].time)), "first alert"
    else:
        chosen, why = int(np.argmin(horizontal)), "closest approach (no alert)"
    chosen = min(chosen, len(times) - 1)
    separation = cfg.separation  # the manned minima; a pair of UAS is held to separation_uas
    if e.events and all(c == "uav" for c in e.events[0].classes):
        separation = cfg.separation_uas

    fig = plt.figure(figsize=(13, 6.5))
    grid = fig.add_gridspec(2, 2, width_ratios=[1, 1.3])
    plan = fig.add_subplot(grid[:, 0])
    timeline = fig.add_subplot(grid[0, 1])
    vertical_axis = fig.add_subplot(grid[1, 1], sharex=timeline)
    colours = ("tab:blue", "tab:orange")
    samples = e.samples[chosen]  # (2, S, 120, 3)
    for k, aircraft in enumerate(e.pair):
        plan.plot(positions[:, k, 0], positions[:, k, 1], color=colours[k], lw=1.5, label=str(aircraft))
        for sample in samples[k]:
            plan.scatter(sample[::5, 0], sample[::5, 1], s=4, color=colours[k],
                         alpha=np.linspace(0.8, 0.1, len(sample[::5])))
        plan.plot(*positions[chosen, k, :2], "o", color=colours[k], ms=7, mec="black")
    plan.set_aspect("equal")
    plan.set_xlabel("east of the reference, m")
    plan.set_ylabel("north, m")
    plan.set_title(f"tracks, and the samples predicted at {_clock(times[chosen])} ({why})")
    plan.legend(loc="best")

    elapsed = times - times[0]
    timeline.plot(elapsed, horizontal, color="tab:purple", label="horizontal separation")
    timeline.axhline(separation.horizontal_m, color="tab:purple", ls="--", lw=1,
                     label=f"horizontal minimum {separation.horizontal_m:.0f} m")
    vertical_axis.plot(elapsed, vertical, color="tab:green", label="vertical separation")
    vertical_axis.axhline(separation.vertical_m, color="tab:green", ls="--", lw=1,
                          label=f"vertical minimum {separation.vertical_m:.0f} m")
    spans = _runs(elapsed, (horizontal < separation.horizontal_m) & (vertical < separation.vertical_m))
    for axis in (timeline, vertical_axis):
        for k, (start, end) in enumerate(spans):
            axis.axvspan(start, end, color="red", alpha=0.15, lw=0, label=None if k else "loss of separation")
        for ev in e.events:
            axis.axvline(ev.time - times[0], color=EVENT_COLOURS.get(ev.event, "grey"), lw=1)
        axis.axvline(elapsed[chosen], color="black", ls=":", lw=1)
        axis.legend(loc="upper right", fontsize=8)
    for ev in e.events:
        timeline.annotate(f"{ev.event} ({ev.level})", (ev.time - times[0], timeline.get_ylim()[1]),
                          rotation=90, va="top", ha="right", fontsize=8)
    timeline.tick_params(labelbottom=False)
    vertical_axis.set_xlabel(f"seconds after {_clock(times[0])}")
    timeline.set_ylabel("horizontal separation, m")
    vertical_axis.set_ylabel("vertical separation, m")
    # The alerts' own predictor: cv stands in for a model where an aircraft has too little history.
    by = ", ".join(dict.fromkeys(ev.predictor for ev in e.events)) or cfg.predictor
    timeline.set_title(f"{e.pair[0]} – {e.pair[1]}: separation and alert events ({by})")
    fig.tight_layout()
    return fig, (f"{e.pair[0]}–{e.pair[1]}, {len(times)} cycles, {len(e.events)} alert events, "
                 f"samples of the cycle at {_clock(times[chosen])} ({why}); "
                 f"closest {horizontal.min():.0f} m horizontally")


def _runs(elapsed: np.ndarray, inside: np.ndarray) -> list[tuple[float, float]]:
    """(start, end) seconds of each run of cycles `inside`; a cycle spans until the next one."""
    period = float(np.median(np.diff(elapsed))) if len(elapsed) > 1 else 1.0
    ends = np.append(elapsed[1:], elapsed[-1] + period)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(int), [0]])))
    return [(float(elapsed[a]), float(ends[b - 1])) for a, b in zip(edges[::2], edges[1::2])]


def _clock(time: float) -> str:
    import datetime

    return datetime.datetime.fromtimestamp(time, datetime.timezone.utc).strftime("%H:%M:%SZ")
