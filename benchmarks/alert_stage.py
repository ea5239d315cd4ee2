"""The alert stage alone, on the conflict sets of the dense scale case.

Runs the dense scene of `scale.py` (every aircraft in the one terminal area, a share of them
UAS) through the daemon's prediction and conflict detection once, keeping each cycle's
`ConflictSet`; then feeds those same cycles to a fresh `AlertManager` and times each
`update`. Prints the median and p99 of the update, the median pairs in conflict and the
median events per cycle (the pairs that need Python work), after the first 11 s, and the
first update alone: every pair in conflict is new to the fresh manager, so it raises them
all at once (a daemon's first cycle over busy traffic). The sets are kept in memory:
N = 1000 for 40 cycles is a few tens of MiB.

    python benchmarks/alert_stage.py [--data ../shared/data/trajair] [--size 1000] [--seconds 51] [--predictor cv]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scale import START_TIME, TiledAirfields, airborne_segments, uas_lines

from utm_predict import config
from utm_predict.alerts import AlertManager
from utm_predict.conflict import ConflictSet
from utm_predict.core import AircraftClass, AircraftId, Observation
from utm_predict.daemon import Daemon
from utm_predict.predict.base import PAST_STEPS
from utm_predict.predict.registry import load_predictor

ROOT = Path(__file__).resolve().parents[1]


def recorded_cycles(cfg: config.Config, tracks_km: np.ndarray, uas_m: np.ndarray) -> list[tuple]:
    """(now, conflicts, predictor_of, class_of) of each cycle after the history has filled."""
    daemon = Daemon(cfg, load_predictor(cfg.predictor, cfg.checkpoint), sinks=[])
    daemon.cycle.predictor = TiledAirfields(daemon.cycle.predictor)
    positions = np.concatenate([daemon.cycle.frame_map.to_enu(tracks_km), uas_m])  # (N, T, 3) m
    classes = [AircraftClass.UNKNOWN] * len(tracks_km) + [AircraftClass.UAV] * len(uas_m)
    velocity = np.gradient(positions, axis=1)  # m/s: 1 s apart
    ids = [AircraftId.adsb(0x100000 + i) for i in range(len(positions))]
    cycles = []
    for second in range(positions.shape[1]):
        now = START_TIME + second
        for i, aircraft in enumerate(ids):
            daemon.tracks.update(Observation(aircraft, now - 0.5, positions[i, second], velocity[i, second],
                                             "own_uav" if classes[i] is AircraftClass.UAV else "adsb", classes[i]))
        prediction = daemon.cycle.predict(daemon.ingest.snapshot(now), daemon.ingest.wind_ms)
        conflicts: ConflictSet = daemon.cycle.pipeline.detect(prediction)
        if second >= PAST_STEPS:
            cycles.append((now, conflicts, prediction.predictor_of, prediction.class_of))
    return cycles


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "trajair")
    parser.add_argument("--size", type=int, default=1000, help="aircraft, UAS included")
    parser.add_argument("--uas-share", type=float, default=0.3)
    parser.add_argument("--seconds", type=int, default=PAST_STEPS + 40, help="seconds fed")
    parser.add_argument("--predictor", default="cv")
    args = parser.parse_args()
    if not args.data.is_dir():
        print(f"TrajAir data not found at {args.data}; nothing to measure")
        return 0
    cfg = config.load(overrides=[f"predictor={args.predictor}", f"tracking.max_aircraft={args.size}"])
    segments = airborne_segments(args.data, args.seconds)
    rng = np.random.default_rng(0)  # the scene scale.py --dense lays out for one size
    uas = round(args.size * args.uas_share)
    tracks = segments[rng.choice(len(segments), args.size - uas, replace=False)]
    cycles = recorded_cycles(cfg, tracks, uas_lines(uas, args.seconds, rng))
    manager = AlertManager(cfg.alert_levels, cfg.alert_levels_uas, cfg.hysteresis, [])
    seconds, events = [], []
    for now, conflicts, predictor_of, class_of in cycles:
        started = time.perf_counter()
        events.append(len(manager.update(now, conflicts, predictor_of, class_of)))
        seconds.append(time.perf_counter() - started)
    ms = np.array(seconds) * 1000
    print(f"N = {args.size} dense ({args.uas_share:.0%} UAS), predictor {cfg.predictor}, {len(cycles)} cycles: "
          f"alert update p50 {np.median(ms):.1f} ms, p99 {np.percentile(ms, 99):.1f} ms; "
          f"median {np.median([len(c[1]) for c in cycles]):.0f} pairs in conflict, "
          f"{np.median(events):.0f} events per cycle; the first update {ms[0]:.1f} ms, {events[0]} events")
    return 0


if __name__ == "__main__":
    sys.exit(main())
