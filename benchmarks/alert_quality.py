"""Alert quality on real traffic: TrajAir splits replayed through the daemon.

Each split is converted to an ADSB_VEHICLE tlog and replayed on its message
time once per predictor. Every combination of thresholds (the default
2000 ft / 250 ft and 1 nmi / 500 ft), probability cut-off and clear delay
alerts on the same predictions of that one replay, and each is scored
against the recorded positions: detection rate, lead time, false alerts per
flight-hour. Prints the figures and writes a markdown and a JSON file; it
does not pass or fail.

    python benchmarks/alert_quality.py [--data ../shared/data/trajair] [--predictors cv,gmrnet]
    # tuning the cut-off and clear delay, on the train splits only:
    python benchmarks/alert_quality.py --split train --cutoffs 0.2,0.4,0.6,0.8 --clear-after 5,10,20 \
        --horizons 20,60,120 --raise-after 0,3

A cut-off sets the first alert level's minimum probability and a horizon
its maximum time to loss of separation (the later levels' are held to at
least that probability and at most that time).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

from utm_predict import config
from utm_predict.offline import alert_quality
from utm_predict.offline.trajair import SUBSETS

ROOT = Path(__file__).resolve().parents[1]
THRESHOLDS = {
    "2000 ft / 250 ft": config.Separation(horizontal_m=609.6, vertical_m=76.2),
    "1 nmi / 500 ft": config.Separation(horizontal_m=1852.0, vertical_m=152.4),
}


@dataclasses.dataclass(frozen=True)
class Variant:
    thresholds: str
    cutoff: float
    clear_after_s: float
    horizon_s: float
    raise_after_s: float

    def apply(self, cfg: config.Config) -> config.Config:
        first, *later = cfg.alert_levels
        levels = (first.replaced(min_probability=self.cutoff, max_time_to_los_s=self.horizon_s),
                  *(level.replaced(min_probability=max(level.min_probability, self.cutoff),
                                   max_time_to_los_s=min(level.max_time_to_los_s, self.horizon_s))
                    for level in later))
        hysteresis = cfg.hysteresis.replaced(clear_after_s=self.clear_after_s, raise_after_s=self.raise_after_s)
        return cfg.replaced(separation=THRESHOLDS[self.thresholds], alert_levels=levels, hysteresis=hysteresis)


def pooled(scores: list[alert_quality.AlertScore]) -> dict:
    """Figures over several splits: counts summed, lead-time percentiles over all detected episodes."""
    lead = np.concatenate([s.lead_times_s for s in scores]) if scores else np.zeros(0)
    episodes = sum(len(s.episodes) for s in scores)
    detected = sum(s.detected for s in scores)
    hours = sum(s.flight_hours for s in scores)
    false = sum(s.false_alerts for s in scores)
    return {"episodes": episodes, "detected": detected,
            "detection_rate": detected / episodes if episodes else math.nan,
            "lead_time_median_s": float(np.median(lead)) if len(lead) else math.nan,
            "lead_time_p10_s": float(np.percentile(lead, 10)) if len(lead) else math.nan,
            "alerts_raised": sum(len(s.alerts) for s in scores), "false_alerts": false,
            "flight_hours": hours, "false_alerts_per_flight_hour": false / hours if hours else math.nan}


def row(subset: str, variant: Variant, predictor: str, f: dict) -> str:
    return (f"| {subset} | {variant.thresholds} | {predictor} | {variant.cutoff:g} | {variant.clear_after_s:g} | "
            f"{variant.horizon_s:g} | {variant.raise_after_s:g} | "
            f"{f['episodes']} | {f['detected']} ({f['detection_rate']:.1%}) | {f['lead_time_median_s']:.1f} | "
            f"{f['lead_time_p10_s']:.1f} | {f['alerts_raised']} | {f['false_alerts']} | "
            f"{f['false_alerts_per_flight_hour']:.2f} |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "trajair")
    parser.add_argument("--split", default="test", choices=("train", "test", "fit", "validation"))
    parser.add_argument("--predictors", default="cv,gmrnet")
    parser.add_argument("--subsets", default=",".join(SUBSETS))
    parser.add_argument("--cutoffs", default=None, help="comma-separated; default: the config's first level")
    parser.add_argument("--clear-after", default=None, help="comma-separated seconds; default: the config's")
    parser.add_argument("--horizons", default=None, help="comma-separated seconds; default: the config's")
    parser.add_argument("--raise-after", default=None, help="comma-separated seconds; default: the config's")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--tlogs", type=Path, default=None, help="keep the converted tlogs here (reused if present)")
    parser.add_argument("--out", type=Path, default=None,
                        help="markdown output; default benchmarks/results/alert_quality[_train].md")
    args = parser.parse_args()
    if not args.data.is_dir():
        print(f"TrajAir data not found at {args.data}; nothing to measure")
        return 0
    base = config.load(overrides=args.overrides)
    cutoffs = [float(c) for c in args.cutoffs.split(",")] if args.cutoffs else [base.alert_levels[0].min_probability]
    clears = [float(c) for c in args.clear_after.split(",")] if args.clear_after else [base.hysteresis.clear_after_s]
    horizons = ([float(h) for h in args.horizons.split(",")] if args.horizons
                else [base.alert_levels[0].max_time_to_los_s])
    raises = [float(r) for r in args.raise_after.split(",")] if args.raise_after else [base.hysteresis.raise_after_s]
    variants = [Variant(t, c, h, z, r) for t in THRESHOLDS for c in cutoffs for h in clears for z in horizons
                for r in raises]
    predictors = args.predictors.split(",")
    out = args.out or ROOT / "benchmarks" / "results" / f"alert_quality{'' if args.split == 'test' else '_' + args.split}.md"

    scores: dict[tuple[Variant, str], list] = {}
    lines = []
    for subset, tlog, truth in alert_quality.trajair_recordings(base, args.data, args.subsets.split(","), args.split,
                                                                args.tlogs):
        for predictor in predictors:
            cfg = base.replaced(predictor=predictor)
            wall, events = alert_quality.replay_settings([v.apply(cfg) for v in variants], tlog)
            print(f"{subset} {predictor}: replay {wall:.0f} s", flush=True)
            for variant, variant_events in zip(variants, events):
                result = alert_quality.score(variant.apply(cfg), variant_events, truth)
                scores.setdefault((variant, predictor), []).append(result)
                lines.append(row(subset, variant, predictor, pooled([result])))
                print(lines[-1], flush=True)

    summary = [row("all", v, p, pooled(s)) for (v, p), s in scores.items()]
    header = ["| split | thresholds | predictor | cut-off | clear after (s) | horizon (s) | raise after (s) "
              "| LoS episodes | detected | lead p50 (s) | lead p10 (s) | alerts | false alerts | false / flight-h |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    text = [f"# Alert quality on the TrajAir {args.split} splits", "",
            f"Config: the defaults{' with ' + ', '.join(args.overrides) if args.overrides else ''}, "
            f"{base.samples} samples; a false alert is a raised alert whose pair never came within "
            f"{alert_quality.FALSE_ALERT_MARGIN}x both thresholds in the lookahead after the raise. "
            f"Detected: raised before the loss of separation began and not cleared by then.", "",
            "## All splits together", "", *header, *summary, "", "## By split", "", *header, *lines]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(text) + "\n")
    figures = [{**dataclasses.asdict(v), "predictor": p,
                **{k: (None if isinstance(x, float) and math.isnan(x) else x) for k, x in pooled(s).items()}}
               for (v, p), s in scores.items()]
    out.with_suffix(".json").write_text(json.dumps({"split": args.split, "subsets": args.subsets.split(","),
                                                    "pooled": figures}, indent=1) + "\n")
    print("\n".join(["", *header, *summary]))
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
