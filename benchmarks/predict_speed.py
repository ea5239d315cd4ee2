"""Prediction time of one daemon-sized call: 100 aircraft × 5 samples × 120 steps.

Prints the median of several timed calls (after a warm-up) for each shipped
predictor, network and mixture together for GMR-net. The aircraft are real
TrajAir test windows (7days1 test, stride 10, whole scenes), so attention
sees realistic neighbour counts.

    python benchmarks/predict_speed.py [--data DIR] [--aircraft 100] [--samples 5] [--repeats 15]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from utm_predict.offline.trajair import load_windows
from utm_predict.predict.base import PastBatch
from utm_predict.predict.registry import load_predictor

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "trajair"
BUDGET_S = 0.050


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(DEFAULT_DATA))
    parser.add_argument("--aircraft", type=int, default=100)
    parser.add_argument("--samples", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--predictor", action="append", help="default: cv, gmr, gmrnet, trajair10, trajair1")
    args = parser.parse_args()

    windows = load_windows(args.data, "7days1", "test", 10)
    batch = PastBatch(windows.past[:args.aircraft], windows.wind[:args.aircraft], windows.scene[:args.aircraft])
    print(f"{len(batch)} aircraft × {args.samples} samples × 120 steps, median of {args.repeats} calls")
    for name in args.predictor or ["cv", "gmr", "gmrnet", "trajair10", "trajair1"]:
        try:
            predictor = load_predictor(name)
        except (FileNotFoundError, ValueError) as exc:
            print(f"{name:<10} not available: {exc}")
            continue
        rng = np.random.default_rng(0)
        predictor.predict(batch, args.samples, rng)  # warm-up: first-call allocations and thread start
        times = []
        for _ in range(args.repeats):
            started = time.perf_counter()
            predictor.predict(batch, args.samples, rng)
            times.append(time.perf_counter() - started)
        median = float(np.median(times))
        mark = ""
        if name == "gmrnet":
            mark = "  (within the 50 ms budget)" if median < BUDGET_S else "  OVER the 50 ms budget"
        print(f"{name:<10} {1e3 * median:7.2f} ms  (min {1e3 * min(times):.2f}, max {1e3 * max(times):.2f}){mark}")


if __name__ == "__main__":
    main()
