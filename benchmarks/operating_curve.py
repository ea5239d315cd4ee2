"""The operating curve: how much warning each predictor gives at a given rate of false alerts.

Each TrajAir split part is converted to an ADSB_VEHICLE tlog and replayed
through the daemon once per predictor, on its message time. On the same
predictions, one single-level alert rule per (horizon, probability cut-off)
alerts, and each is scored at 1 nmi / 500 ft against the recorded positions
(`offline/alert_quality.py`): losses of separation detected before they
began, the median and 10th-percentile lead over the detected ones, and false
alerts per hour of recording. The config's own alert levels alert alongside
and are scored level by level.

Choosing the levels (on the validation part only): for each level of the
config, among the horizons of its band (LEVEL_BANDS), the rule with the
longest median lead over all losses of separation, a missed one counting as
0 s, whose false alerts per hour of recording stay within the level's
`false_alerts_per_h` budget; ties go to the fewer false alerts. A missed loss
counts in the median so that a cut-off too strict to fire cannot win on the
few it catches. Where no rule of the band keeps within the budget, the one
with the fewest false alerts per hour is taken (then the longest lead), and
the table says it is over budget.

    # the choice, with models trained on the fit part only:
    python benchmarks/operating_curve.py --split validation \\
        --checkpoint gmr=gmr_fit.pt --checkpoint gmrnet=gmrnet_fit.pt
    # the shipped models and levels, scored once after the choice:
    python benchmarks/operating_curve.py --split test

A run per predictor can go on each core; `--combine` then writes the tables,
the choice and the plot from their JSON files:

    python benchmarks/operating_curve.py --split test --predictors cv --out /tmp/cv   # and gmr, gmrnet
    python benchmarks/operating_curve.py --split test --combine /tmp/cv.json /tmp/gmr.json /tmp/gmrnet.json

Writes benchmarks/results/operating_curve_<split>.{md,json,png}; it does not
pass or fail.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from utm_predict import config
from utm_predict.offline import alert_quality
from utm_predict.offline.trajair import SUBSETS

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
# The minima the budgets are stated at: wider than the default small-UAS well clear, so the
# manned traffic of TrajAir has losses of separation enough to measure lead on.
THRESHOLDS = config.Separation(horizontal_m=1852.0, vertical_m=152.4)
HORIZONS_S = (8, 10, 12, 15, 20, 25, 30, 45, 60, 75, 90, 120)
CUTOFFS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.96, 1.0)
# Horizons each level may take (s): the early notice about a minute ahead, the caution 20-30 s,
# the warning about 10 s, as DAIDALUS's DO-365 alerting spaces its levels.
LEVEL_BANDS = {"advisory": (45, 90), "caution": (20, 30), "warning": (8, 15)}
PREDICTORS = ("cv", "gmr", "gmrnet")
RULE_LEVEL = "alert"  # the name of each single-level rule's one level


@dataclasses.dataclass(frozen=True)
class Rule:
    horizon_s: float
    cutoff: float

    def apply(self, cfg: config.Config) -> config.Config:
        level = (config.AlertLevel(name=RULE_LEVEL, min_probability=self.cutoff, max_time_to_los_s=self.horizon_s),)
        return cfg.replaced(alert_levels=level, alert_levels_uas=level)


def figures(scores: list[alert_quality.AlertScore]) -> dict:
    """Counts summed over splits; lead percentiles over all their losses of separation."""
    lead = np.concatenate([s.lead_times_s for s in scores])
    episodes = sum(len(s.episodes) for s in scores)
    hours = sum(s.recording_hours for s in scores)
    false = sum(s.false_alerts for s in scores)
    # A missed loss of separation had no warning: 0 s in the median over all of them.
    lead_all = np.r_[lead, np.zeros(episodes - len(lead))]

    def pct(values: np.ndarray, q: float) -> float | None:
        return float(np.percentile(values, q)) if len(values) else None

    return {"episodes": episodes, "detected": len(lead),
            "lead_median_s": pct(lead, 50), "lead_p10_s": pct(lead, 10),
            "lead_median_all_s": pct(lead_all, 50),
            "alerts": sum(len(s.alerts) for s in scores), "false_alerts": false,
            "recording_hours": hours, "false_per_h": false / hours if hours else None}


def choose(curve: list[dict], levels: tuple[config.AlertLevel, ...]) -> dict[str, dict | None]:
    """Each level's rule by the module's rule, from one predictor's curve rows."""
    chosen = {}
    for level in levels:
        low, high = LEVEL_BANDS[level.name]
        budget = level.false_alerts_per_h
        band = [r for r in curve if low <= r["horizon_s"] <= high and r["false_per_h"] is not None]
        within = [r for r in band if budget is None or r["false_per_h"] <= budget]
        if within:
            best = max(within, key=lambda r: (r["lead_median_all_s"] or 0.0, -r["false_per_h"], r["cutoff"]))
        else:
            best = min(band, key=lambda r: (r["false_per_h"], -(r["lead_median_all_s"] or 0.0)), default=None)
        chosen[level.name] = None if best is None else {**best, "within_budget": bool(within)}
    return chosen


def frontier(curve: list[dict]) -> list[dict]:
    """The rows no other row beats on both false alerts per hour and median lead."""
    rows = sorted(curve, key=lambda r: (r["false_per_h"], -(r["lead_median_all_s"] or 0.0)))
    best, kept = -1.0, []
    for r in rows:
        if (r["lead_median_all_s"] or 0.0) > best:
            kept.append(r)
            best = r["lead_median_all_s"] or 0.0
    return kept


def plot(curves: dict[str, list[dict]], levels: tuple[config.AlertLevel, ...], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for predictor, curve in curves.items():
        kept = frontier(curve)
        ax.step([max(r["false_per_h"], 0.03) for r in kept], [r["lead_median_all_s"] for r in kept], where="post",
                marker="o", markersize=3, label=predictor)
    for level, style in zip(levels, (":", "--", "-.")):
        if level.false_alerts_per_h is not None:
            ax.axvline(level.false_alerts_per_h, color="grey", linestyle=style, linewidth=1,
                       label=f"{level.name} budget {level.false_alerts_per_h:g}/h")
    ax.set_xscale("log")  # a rule with no false alert at all sits on the left edge
    ax.set_xlim(left=0.03)
    ax.set_xlabel("false alerts per hour of recording")
    ax.set_ylabel("median lead over all losses of separation (s)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _cell(value: float | None, fmt: str = "{:.0f}") -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else fmt.format(value)


def markdown(split: str, curves: dict[str, list[dict]], own: dict[str, dict[str, dict]],
             chosen: dict[str, dict], base: config.Config, commands: list[str], walls: dict[str, float]) -> str:
    levels = ", ".join(f"{lv.name} p >= {lv.min_probability:g} within {lv.max_time_to_los_s:g} s" +
                       (f" (budget {lv.false_alerts_per_h:g}/h)" if lv.false_alerts_per_h is not None else "")
                       for lv in base.alert_levels)
    text = [f"# Operating curve on the TrajAir {split} parts", "",
            *(f"    {command}" for command in commands), "",
            "Every rule below is one alert level (p >= cut-off within the horizon) alerting on the same replay, "
            f"at {THRESHOLDS.horizontal_m:g} m / {THRESHOLDS.vertical_m:g} m (1 nmi / 500 ft), "
            f"{base.samples} samples, clear after {base.hysteresis.clear_after_s:g} s. "
            "Lead: episode start minus the raise of the alert active then; `lead p50` over the detected losses "
            "of separation, `lead p50 all` over all of them with a missed one as 0 s. False: a raised alert "
            f"whose pair never came within {alert_quality.FALSE_ALERT_MARGIN}x both minima in the lookahead. "
            "Per hour of recording: seconds in which the recording holds any report.", "",
            "Replay wall time: " + ", ".join(f"{p} {w / 60:.1f} min" for p, w in walls.items()), ""]
    if chosen:
        heading = ("The levels chosen by the rule" if split == "validation"
                   else "The rules each predictor's validation run chose, scored here")
        text += [f"## {heading}", "",
                 "| predictor | level | band (s) | budget /h | horizon (s) | cut-off | detected | lead p50 all (s) "
                 "| lead p50 / p10 (s) | false /h |", "|---|---|---|---|---|---|---|---|---|---|"]
        for predictor, by_level in chosen.items():
            for lv in base.alert_levels:
                r = by_level.get(lv.name)
                band = "{}-{}".format(*LEVEL_BANDS[lv.name])
                budget = _cell(lv.false_alerts_per_h, "{:g}")
                if r is None:
                    text.append(f"| {predictor} | {lv.name} | {band} | {budget} | no rule in the band | | | | | |")
                    continue
                over = "" if r.get("within_budget", True) else " (over budget)"
                text.append(f"| {predictor} | {lv.name} | {band} | {budget}{over} | {r['horizon_s']:g} | "
                            f"{r['cutoff']:g} | "
                            f"{r['detected']}/{r['episodes']} | {_cell(r['lead_median_all_s'])} | "
                            f"{_cell(r['lead_median_s'])} / {_cell(r['lead_p10_s'])} | "
                            f"{_cell(r['false_per_h'], '{:.3f}')} |")
        text.append("")
    if split == "validation":  # there the config's levels are still the ones being chosen
        own = {}
    else:
        text += [f"## The config's levels ({levels}), scored level by level", "",
                 "An alert counts for every level it reached, as false for each of them if its pair never came near.",
                 "", "| predictor | level | detected | lead p50 all (s) | lead p50 / p10 (s) | alerts | false "
                 "| false /h |", "|---|---|---|---|---|---|---|---|"]
    for predictor, by_level in own.items():
        for name, f in by_level.items():
            text.append(f"| {predictor} | {name} | {f['detected']}/{f['episodes']} | {_cell(f['lead_median_all_s'])} | "
                        f"{_cell(f['lead_median_s'])} / {_cell(f['lead_p10_s'])} | {f['alerts']} | "
                        f"{f['false_alerts']} | {_cell(f['false_per_h'], '{:.3f}')} |")
    text += ["", "## Every rule", "",
             "| predictor | horizon (s) | cut-off | detected | lead p50 all (s) | lead p50 / p10 (s) | alerts "
             "| false | false /h |", "|---|---|---|---|---|---|---|---|---|"]
    for predictor, curve in curves.items():
        for r in curve:
            text.append(f"| {predictor} | {r['horizon_s']:g} | {r['cutoff']:g} | {r['detected']}/{r['episodes']} | "
                        f"{_cell(r['lead_median_all_s'])} | {_cell(r['lead_median_s'])} / {_cell(r['lead_p10_s'])} | "
                        f"{r['alerts']} | {r['false_alerts']} | {_cell(r['false_per_h'], '{:.3f}')} |")
    return "\n".join(text) + "\n"


def _without_directories(arg: str) -> str:
    """A command-line word with any absolute path in it cut to its file name: no machine paths in results."""
    key, sep, value = arg.rpartition("=")
    return f"{key}{sep}{Path(value).name}" if os.path.isabs(value) else arg


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "trajair")
    parser.add_argument("--split", default="validation", choices=("validation", "test"))
    parser.add_argument("--predictors", default=",".join(PREDICTORS))
    parser.add_argument("--subsets", default=",".join(SUBSETS))
    parser.add_argument("--checkpoint", action="append", default=[], metavar="PREDICTOR=FILE",
                        help="a predictor's model (default: the shipped one); on validation, one trained on "
                             "the fit part")
    parser.add_argument("--horizons", default=",".join(map(str, HORIZONS_S)))
    parser.add_argument("--cutoffs", default=",".join(map(str, CUTOFFS)))
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--tlogs", type=Path, default=None, help="keep the converted tlogs here (reused if present)")
    parser.add_argument("--out", type=Path, default=None, help="default benchmarks/results/operating_curve_<split>")
    parser.add_argument("--chosen", type=Path, metavar="JSON",
                        help="on test: the validation run's JSON, whose chosen rules are shown with their test figures")
    parser.add_argument("--combine", type=Path, nargs="+", metavar="JSON",
                        help="write the results of earlier runs (one per predictor) together; replays nothing")
    args = parser.parse_args()
    base = config.load(overrides=[*args.overrides, f"separation.horizontal_m={THRESHOLDS.horizontal_m}",
                                  f"separation.vertical_m={THRESHOLDS.vertical_m}"])
    out = args.out or RESULTS / f"operating_curve_{args.split}"
    if args.combine:
        runs = [json.loads(path.read_text()) for path in args.combine]
        if any(run["split"] != args.split for run in runs):
            print(f"--combine takes runs on the {args.split} split only")
            return 2
        write(out, args.split, runs[0]["subsets"], [c for run in runs for c in run["commands"]],
              {p: c for run in runs for p, c in run["curves"].items()},
              {p: o for run in runs for p, o in run["config_levels"].items()},
              {p: w for run in runs for p, w in run["replay_wall_s"].items()}, base, args.chosen)
        return 0
    if not args.data.is_dir():
        print(f"TrajAir data not found at {args.data}; nothing to measure")
        return 0
    checkpoints = dict(c.split("=", 1) for c in args.checkpoint)
    predictors = args.predictors.split(",")
    if args.split == "validation" and any(p != "cv" and p not in checkpoints for p in predictors):
        print("on validation every learned predictor needs --checkpoint NAME=FILE, trained on the fit part")
        return 2
    rules = [Rule(float(h), float(c)) for h in args.horizons.split(",") for c in args.cutoffs.split(",")]
    command = "python benchmarks/operating_curve.py " + " ".join(_without_directories(a) for a in sys.argv[1:])

    rule_scores: dict[str, list[list]] = {p: [[] for _ in rules] for p in predictors}
    own_scores: dict[str, dict[str, list]] = {p: {lv.name: [] for lv in base.alert_levels} for p in predictors}
    walls = dict.fromkeys(predictors, 0.0)
    recordings = alert_quality.trajair_recordings(base, args.data, args.subsets.split(","), args.split, args.tlogs)
    for subset, tlog, truth in recordings:
        for predictor in predictors:
            cfg = base.replaced(predictor=predictor, checkpoint=checkpoints.get(predictor))
            wall, (own_events, *events) = alert_quality.replay_settings([cfg, *(r.apply(cfg) for r in rules)], tlog)
            walls[predictor] += wall
            for k, (rule, rule_events) in enumerate(zip(rules, events)):
                rule_scores[predictor][k].append(alert_quality.score(rule.apply(cfg), rule_events, truth))
            for lv in base.alert_levels:
                own_scores[predictor][lv.name].append(alert_quality.score(cfg, own_events, truth, level=lv.name))
            print(f"{subset} {predictor}: replay {wall:.0f} s", flush=True)

    curves = {p: [{"horizon_s": r.horizon_s, "cutoff": r.cutoff, **figures(s)}
                  for r, s in zip(rules, rule_scores[p])] for p in predictors}
    own = {p: {name: figures(s) for name, s in by_level.items()} for p, by_level in own_scores.items()}
    write(out, args.split, args.subsets.split(","), [command], curves, own, walls, base, args.chosen)
    return 0


def write(out: Path, split: str, subsets: list[str], commands: list[str], curves: dict[str, list[dict]],
          own: dict[str, dict[str, dict]], walls: dict[str, float], base: config.Config,
          chosen_on: Path | None = None) -> None:
    """The markdown, JSON and plot of one split's curves; on validation with the levels chosen, elsewhere
    with the figures of the rules a validation run (`chosen_on`, its JSON) chose."""
    if split == "validation":
        chosen = {p: choose(c, base.alert_levels) for p, c in curves.items()}
    elif chosen_on is not None:
        picked = json.loads(chosen_on.read_text())["chosen"]
        chosen = {p: {name: next((r for r in curves[p] if r["horizon_s"] == rule["horizon_s"]
                                  and r["cutoff"] == rule["cutoff"]), None) if rule else None
                      for name, rule in by_level.items()}
                  for p, by_level in picked.items() if p in curves}
    else:
        chosen = {}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text(markdown(split, curves, own, chosen, base, commands, walls))
    out.with_suffix(".json").write_text(json.dumps(
        {"split": split, "subsets": subsets, "commands": commands,
         "thresholds_m": THRESHOLDS.model_dump(), "samples": base.samples,
         "levels": [lv.model_dump() for lv in base.alert_levels], "level_bands_s": LEVEL_BANDS,
         "chosen": chosen, "config_levels": own, "curves": curves, "replay_wall_s": walls}, indent=1) + "\n")
    plot(curves, base.alert_levels, out.with_suffix(".png"), f"TrajAir {split}, 1 nmi / 500 ft")
    print(out.with_suffix(".md").read_text())


if __name__ == "__main__":
    sys.exit(main())
