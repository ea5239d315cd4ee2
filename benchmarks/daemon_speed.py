"""Replay throughput and the time of one daemon cycle for 10, 100 and 1000 aircraft.

Prints figures; it does not pass or fail. Run: python benchmarks/daemon_speed.py
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from utm_predict import config
from utm_predict.daemon import Daemon
from utm_predict.core import AircraftClass, AircraftId
from utm_predict.core import Observation
from utm_predict.predict.registry import load_predictor
from utm_predict.replay import replay

ROOT = Path(__file__).resolve().parents[1]


def replay_throughput(tlog: Path, cfg: config.Config) -> tuple[int, float, float]:
    """(messages, seconds of wall time, seconds of message time) for a replay of `tlog`."""
    daemon = Daemon(cfg, load_predictor(cfg.predictor, cfg.checkpoint), sinks=[])
    started = time.perf_counter()
    replayed = replay(tlog, daemon)
    daemon.finish()
    span = replayed.last_time - replayed.first_time if replayed.messages else 0.0
    return replayed.messages, time.perf_counter() - started, span


def cycle_times(n_aircraft: int, cfg: config.Config, seconds: int = 30, seed: int = 0) -> np.ndarray:
    """Wall time of each cycle (tracking updates + prediction + detection) with `n_aircraft` on straight lines.

    Aircraft are spread over a square whose area grows with their number, so the
    density stays that of a busy terminal area (about one aircraft per 4 km²).
    """
    rng = np.random.default_rng(seed)
    half_side = np.sqrt(n_aircraft * 4e6) / 2
    position = np.column_stack([rng.uniform(-half_side, half_side, (n_aircraft, 2)), rng.uniform(200, 1500, n_aircraft)])
    heading = rng.uniform(0, 2 * np.pi, n_aircraft)
    velocity = np.column_stack([40 * np.sin(heading), 40 * np.cos(heading), rng.normal(0, 2, n_aircraft)])
    ids = [AircraftId.adsb(0xA00000 + i) for i in range(n_aircraft)]
    daemon = Daemon(cfg, load_predictor(cfg.predictor, cfg.checkpoint), sinks=[])
    t0 = 1_767_225_600.0
    durations = []
    for second in range(seconds):
        now = t0 + second
        started = time.perf_counter()
        here = position + velocity * second
        for i, aircraft in enumerate(ids):
            daemon.tracks.update(Observation(aircraft, now - 0.5, here[i], velocity[i], "adsb",
                                             AircraftClass.UNKNOWN))
        daemon.run_cycle(now)
        durations.append(time.perf_counter() - started)
    # The first 11 cycles build the history; the steady state is what the daemon lives in.
    return np.array(durations[11:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--predictor", default="cv")
    parser.add_argument("--sizes", default="10,100,1000")
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    cfg = config.load(overrides=[f"predictor={args.predictor}", f"tracking.max_aircraft={max(sizes)}"])
    for tlog in sorted((ROOT / "replay_logs").glob("*.tlog")):
        messages, wall, recorded = replay_throughput(tlog, cfg)
        print(f"replay {tlog.name}: {messages} messages in {wall:.2f} s = {messages / wall:,.0f} messages/s, "
              f"{recorded / wall:,.0f}x real time")
    for n in sizes:
        d = cycle_times(n, cfg) * 1000
        print(f"cycle with {n:5d} aircraft ({args.predictor}): p50 {np.median(d):7.1f} ms, "
              f"p99 {np.percentile(d, 99):7.1f} ms, max {d.max():7.1f} ms")


if __name__ == "__main__":
    main()
