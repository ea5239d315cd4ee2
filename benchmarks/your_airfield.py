"""At your airfield: training on recordings, the frame at another site, and how much traffic it takes.

    python benchmarks/your_airfield.py round-trip [--data DIR] [--work DIR]
    python benchmarks/your_airfield.py frames [--data DIR] [--work DIR] [--subsets 7days1,7days4]
    python benchmarks/your_airfield.py traffic [--data DIR] [--work DIR] [--hours 3,24]

round-trip: the TrajAir train splits written to tlogs (`convert-trajair`),
  trained on with `train --tlogs` at the shipped models' own settings, and
  scored on the TrajAir test splits against the shipped models (trained from
  the text files). The tlog path sees the traffic through the daemon's
  decoding and Kalman filter, so the two differ by the tracker's smoothing and
  by training noise.
frames: test-split recordings moved to another latitude, longitude and runway
  heading (`offline.relocate`), with the config and the model's card moved the
  same way, replayed through the daemon: the alerts raised at both sites,
  pair by pair and second by second.
traffic: test ADE against the hours of recorded traffic trained on (the first
  H hours of the train-split recordings), gmr and gmrnet from scratch and
  gmrnet with `--init-from` the shipped model. The shipped model was trained
  on all of the train splits, so its fine-tuned rows say what a site gains
  from a model of similar traffic, not from one of another airfield.

Writes benchmarks/results/your_airfield_<measure>.md and .json. TrajAir
(Patrikar et al., ICRA 2022) must be present; exits 0 with a note when it is not.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from utm_predict import cli, config, geo
from utm_predict.offline import recorded, trajair_tlog, training
from utm_predict.offline.evaluation import evaluate
from utm_predict.offline.relocate import relocate_tlog
from utm_predict.offline.trajair import SUBSETS, load_windows, windows_from_rows
from utm_predict.predict import checkpoint as ckpt
from utm_predict.predict import registry
from utm_predict.predict.domain import ModelCard

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
# Another site for the frame check: Zurich's latitude, runway 14's heading, KBTP's elevation (the
# model's z is the altitude above mean sea level, so a model only transfers to a field as high).
HOME = geo.Site.from_reference(config.load().reference)
ELSEWHERE = geo.Site(47.4582, 8.5480, HOME.elevation_m, 137.0)


def convert_splits(data: Path, work: Path, split: str, subsets: list[str]) -> list[Path]:
    paths = []
    for subset in subsets:
        path = work / "tlogs" / f"{subset}_{split}.tlog"
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            print(trajair_tlog.convert(data, subset, split, path))
        paths.append(path)
    return paths


def shipped_options(name: str, **changes) -> dict:
    """The fit settings of the shipped model, for a model trained the same way (GMR-net without its
    TrajAir1 baseline network, which these measurements do not score)."""
    stored = ckpt.load(registry.shipped_checkpoint(f"{name}.pt"))
    if name == "gmrnet":
        return dict(stored.data["options"], trajair1_epochs=0, **changes)
    return {k: v for k, v in stored.settings.items()}


def test_scores(name: str, checkpoint: Path | None, data: Path) -> dict[str, tuple[float, float]]:
    predictor = registry.load_predictor(name, checkpoint)
    scores = {}
    for subset in SUBSETS:
        f = evaluate(predictor, load_windows(data, subset, "test"), 5, np.random.default_rng(0), progress=False)
        scores[subset] = (f.ade_1hz, f.fde_1hz)
    return scores


def _row(label: str, scores: dict[str, tuple[float, float]]) -> str:
    cells = " | ".join(f"{scores[s][0]:.3f} / {scores[s][1]:.3f}" for s in SUBSETS)
    mean = np.mean([scores[s][0] for s in SUBSETS])
    return f"| {label} | {cells} | {mean:.3f} |"


TABLE_HEAD = "| model | " + " | ".join(SUBSETS) + " | mean ADE |\n|---|" + "---|" * (len(SUBSETS) + 1)


def round_trip(data: Path, work: Path) -> tuple[str, dict]:
    tlogs = convert_splits(data, work, "train", list(SUBSETS))
    cfg = config.load()
    lines = ["# Round trip: TrajAir train splits → tlogs → `train --tlogs` → TrajAir test splits", "",
             "    python benchmarks/your_airfield.py round-trip", "",
             "Best of 5, 1 Hz, stride 10, ADE / FDE km. The tlog models are trained at the shipped "
             "models' settings on the same traffic, seen through the daemon's decoding and tracking.", "",
             TABLE_HEAD]
    figures = {}
    for name in ("gmr", "gmrnet"):
        out = work / f"{name}_tlogs.pt"
        if not out.exists():
            training.train_on_tlogs(name, [str(p) for p in tlogs], cfg, str(out), options=shipped_options(name))
        text, tlog = test_scores(name, None, data), test_scores(name, out, data)
        figures[name] = {"text_files": text, "tlogs": tlog, "hours": ckpt.load(out).data["hours"]}
        lines += [_row(f"{name}, from the text files (shipped)", text), _row(f"{name}, from the tlogs", tlog)]
    lines += ["", "Change from the text files to the tlogs, per split (ADE, FDE):", ""]
    for name, f in figures.items():
        change = [f"{s} {100 * (f['tlogs'][s][0] / f['text_files'][s][0] - 1):+.1f}% / "
                  f"{100 * (f['tlogs'][s][1] / f['text_files'][s][1] - 1):+.1f}%" for s in SUBSETS]
        lines.append(f"- {name} ({f['hours']:.0f} h of recorded traffic): " + ", ".join(change))
    return "\n".join(lines) + "\n", figures


def _raised(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [e for e in map(json.loads, path.read_text().splitlines()) if e["event"] == "raised"]


def frames(data: Path, work: Path, subsets: list[str]) -> tuple[str, dict]:
    tlogs = convert_splits(data, work, "test", subsets)
    model = ckpt.load(registry.shipped_checkpoint("gmrnet.pt"))
    moved_model = work / "gmrnet_elsewhere.pt"
    ckpt.save(moved_model, replace(model, card=ModelCard(ELSEWHERE, model.card.domain)))
    site_overrides = [f"reference.{k}={v}" for k, v in ELSEWHERE.to_dict().items()]
    figures = {}
    for tlog in tlogs:
        moved = work / "moved" / tlog.name
        moved.parent.mkdir(parents=True, exist_ok=True)
        relocate_tlog(tlog, moved, HOME, ELSEWHERE)
        runs = {}
        for label, path, sets in (("kbtp", tlog, []),
                                  ("elsewhere", moved, site_overrides + [f"checkpoint={moved_model}"])):
            alerts = work / "alerts" / f"{tlog.stem}_{label}.jsonl"
            alerts.parent.mkdir(parents=True, exist_ok=True)
            alerts.unlink(missing_ok=True)
            args = ["replay", str(path), "--alerts", str(alerts), "--set", "log_level=ERROR"]
            for s in sets:
                args += ["--set", s]
            if cli.main(args) != 0:
                raise SystemExit(f"replay of {path} failed")
            runs[label] = _raised(alerts)
        at_home = {(tuple(a["aircraft"]), a["time"], a["level"]): a for a in runs["kbtp"]}
        away = {(tuple(a["aircraft"]), a["time"], a["level"]): a for a in runs["elsewhere"]}
        same = at_home.keys() & away.keys()
        pairs_home = {k[0] for k in at_home}
        pairs_away = {k[0] for k in away}
        probability = [abs(at_home[k]["probability"] - away[k]["probability"]) for k in same]
        figures[tlog.stem] = {
            "raised_kbtp": len(at_home), "raised_elsewhere": len(away), "same_pair_time_level": len(same),
            "pairs_kbtp": len(pairs_home), "pairs_elsewhere": len(pairs_away),
            "pairs_in_both": len(pairs_home & pairs_away),
            "max_probability_difference": max(probability, default=0.0),
            "predictors": sorted({a["predictor"] for a in runs["elsewhere"]}),
        }
    lines = ["# Frame invariance: the same recordings at another site", "",
             f"    python benchmarks/your_airfield.py frames --subsets {','.join(subsets)}", "",
             f"TrajAir test recordings replayed with the shipped GMR-net at KBTP, and moved to "
             f"{ELSEWHERE.describe()} with the config's reference and the model's card moved the same way.", "",
             "| recording | alerts raised at KBTP | raised elsewhere | same pair, second and level | "
             "pairs alerted at KBTP / elsewhere / both | largest probability difference |",
             "|---|---|---|---|---|---|"]
    for name, f in figures.items():
        lines.append(f"| {name} | {f['raised_kbtp']} | {f['raised_elsewhere']} | {f['same_pair_time_level']} | "
                     f"{f['pairs_kbtp']} / {f['pairs_elsewhere']} / {f['pairs_in_both']} | "
                     f"{f['max_probability_difference']:.2f} |")
    return "\n".join(lines) + "\n", figures


def traffic(data: Path, work: Path, hours: list[float], epochs: int) -> tuple[str, dict]:
    tlogs = convert_splits(data, work, "train", list(SUBSETS))
    cfg = config.load()
    recorded_traffic = recorded.read_traffic(tlogs, cfg, training.MODEL_CLASSES)
    rows = recorded_traffic.rows
    # Seconds with traffic, group by group in recording order: the first H hours are the first groups.
    group_seconds = np.unique(rows[:, :2], axis=0)  # (group, frame) with some traffic
    groups, seconds = np.unique(group_seconds[:, 0], return_counts=True)
    total_h = seconds.sum() / 3600
    figures = {"total_hours": total_h, "runs": []}
    shipped = registry.shipped_checkpoint("gmrnet.pt")
    for h in hours:
        chosen = groups[: int(np.searchsorted(np.cumsum(seconds), h * 3600)) + 1]
        windows = windows_from_rows(rows[np.isin(rows[:, 0], chosen)], training.DEFAULT_STRIDE)
        for name, init in (("gmr", None), ("gmrnet", None), ("gmrnet", shipped)):
            label = f"{name}{' from the shipped model' if init else ''}"
            out = work / "traffic" / f"{name}_{h:g}h{'_init' if init else ''}.pt"
            out.parent.mkdir(parents=True, exist_ok=True)
            if not out.exists():
                card = training.recorded_card(cfg, windows, recorded_traffic)
                trainer = registry.trainer_of(name)
                options = shipped_options(name, epochs=epochs) if name == "gmrnet" else shipped_options(name)
                trainer(windows, {"source": "tlogs", "hours": h, "stride": training.DEFAULT_STRIDE}, card, str(out),
                        0, options, str(init) if init else None)
            scores = test_scores(name, out, data)
            figures["runs"].append({"hours": h, "model": label, "windows": len(windows), "test": scores})
            print(_row(f"{label}, {h:g} h", scores), flush=True)
    lines = ["# How much recorded traffic a site needs", "",
             f"    python benchmarks/your_airfield.py traffic --hours {','.join(f'{h:g}' for h in hours)} "
             f"--epochs {epochs}", "",
             f"The first H hours with traffic of the four train-split recordings ({total_h:.0f} h in all), "
             f"trained at the shipped settings (GMR-net's networks for at most {epochs} epochs), scored on the "
             "four test splits (best of 5, 1 Hz, ADE / FDE km). "
             "All of it is the round trip's tlog row (`your_airfield_round-trip.md`).", "",
             "| model | hours | windows | " + " | ".join(SUBSETS) + " | mean ADE |",
             "|---|---|---|" + "---|" * (len(SUBSETS) + 1)]
    for run in figures["runs"]:
        cells = " | ".join(f"{run['test'][s][0]:.3f} / {run['test'][s][1]:.3f}" for s in SUBSETS)
        mean = np.mean([run["test"][s][0] for s in SUBSETS])
        lines.append(f"| {run['model']} | {run['hours']:g} | {run['windows']} | {cells} | {mean:.3f} |")
    return "\n".join(lines) + "\n", figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("measure", choices=("round-trip", "frames", "traffic"))
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "trajair")
    parser.add_argument("--work", type=Path, default=REPO / "benchmarks" / "work", help="converted tlogs and models")
    parser.add_argument("--subsets", default="7days1,7days4", help="frames: the test recordings to move")
    parser.add_argument("--hours", default="3,24", help="traffic: hours of recorded traffic to train on")
    parser.add_argument("--epochs", type=int, default=20, help="traffic: GMR-net network epochs, at most")
    args = parser.parse_args()
    if not (args.data / "7days1").is_dir():
        print(f"TrajAir not found at {args.data}: nothing measured")
        return 0
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    args.work.mkdir(parents=True, exist_ok=True)
    if args.measure == "round-trip":
        text, figures = round_trip(args.data, args.work)
    elif args.measure == "frames":
        text, figures = frames(args.data, args.work, args.subsets.split(","))
    else:
        text, figures = traffic(args.data, args.work, [float(h) for h in args.hours.split(",")], args.epochs)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"your_airfield_{args.measure}.md").write_text(text)
    (RESULTS / f"your_airfield_{args.measure}.json").write_text(json.dumps(figures, indent=1) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
