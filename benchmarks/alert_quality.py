"""Alert quality on real traffic: the four TrajAir test splits replayed through the daemon.

For each split and predictor, the split is converted to an ADSB_VEHICLE tlog,
replayed on its message time, and its alerts scored against the recorded
positions (detection rate, lead time, false alerts per flight-hour), with the
default thresholds and with 1 nmi / 500 ft. Prints figures and writes
benchmarks/results/alert_quality.md; it does not pass or fail.

    python benchmarks/alert_quality.py [--data ../shared/data/trajair] [--predictors cv,gmrnet]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from utm_predict import alert_quality, config
from utm_predict.alerts import JsonlSink
from utm_predict.daemon import Daemon
from utm_predict.data.trajair import SUBSETS
from utm_predict.mavlink.source import open_source
from utm_predict.mavlink.trajair_tlog import convert
from utm_predict.predict.registry import load_predictor

ROOT = Path(__file__).resolve().parents[1]
THRESHOLDS = {
    "2000 ft / 250 ft": [],
    "1 nmi / 500 ft": ["separation.horizontal_m=1852", "separation.vertical_m=152.4"],
}


def replay(cfg: config.Config, tlog: Path, alerts_path: Path) -> tuple[float, int]:
    """Replay `tlog` with `cfg`; (wall seconds, alert events)."""
    sink = JsonlSink(str(alerts_path))
    daemon = Daemon(cfg, load_predictor(cfg.predictor, cfg.checkpoint), sinks=[sink])
    started = time.perf_counter()
    with open_source(str(tlog), daemon.rejects) as source:
        for t, msg in source:
            daemon.handle(t, msg)
    daemon.finish()
    return time.perf_counter() - started, sum(daemon.events.values())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "trajair")
    parser.add_argument("--predictors", default="cv,gmrnet")
    parser.add_argument("--subsets", default=",".join(SUBSETS))
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "alert_quality.md")
    args = parser.parse_args()
    if not args.data.is_dir():
        print(f"TrajAir data not found at {args.data}; nothing to measure")
        return 0
    rows = []
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        for subset in args.subsets.split(","):
            tlog = work / f"{subset}_test.tlog"
            print(convert(args.data, subset, "test", tlog), flush=True)
            for label, threshold in THRESHOLDS.items():
                for predictor in args.predictors.split(","):
                    cfg = config.load(overrides=[f"predictor={predictor}", *threshold, *args.overrides])
                    alerts = work / f"{subset}_{predictor}_{len(threshold)}.jsonl"
                    wall, _ = replay(cfg, tlog, alerts)
                    result = alert_quality.score(cfg, alerts, tlog)
                    rows.append((subset, label, predictor, result, wall))
                    print(f"{subset} {label:16s} {predictor:7s} episodes {len(result.episodes):4d} "
                          f"detected {result.detection_rate:6.1%} lead p50 {result.lead_time_median_s:5.1f} s "
                          f"p10 {result.lead_time_p10_s:5.1f} s false {result.false_alerts:4d} "
                          f"({result.false_alerts_per_flight_hour:5.2f}/flight-h) replay {wall:5.0f} s", flush=True)
    lines = ["# Alert quality on the TrajAir test splits", "",
             f"Settings: default config{' with ' + ', '.join(args.overrides) if args.overrides else ''}; "
             "false alert = pair never within 1.5x both thresholds in the lookahead after the raise.", "",
             "| split | thresholds | predictor | LoS episodes | detected | lead p50 (s) | lead p10 (s) "
             "| false alerts | false / flight-h |",
             "|---|---|---|---|---|---|---|---|---|"]
    for subset, label, predictor, r, _ in rows:
        lines.append(f"| {subset} | {label} | {predictor} | {len(r.episodes)} | {r.detection_rate:.1%} | "
                     f"{r.lead_time_median_s:.1f} | {r.lead_time_p10_s:.1f} | {r.false_alerts} | "
                     f"{r.false_alerts_per_flight_hour:.2f} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
