"""Benchmark figures of a GMR-net checkpoint and its baselines on the four TrajAir test splits.

Best of 5, stride-10 test windows (the published convention), every predictor
drawing from its own generator seeded alike. Prints one table per split and
writes the metadata file that ships beside the checkpoint: what it was
trained on, its settings, and these figures.

    python benchmarks/gmrnet_figures.py [--checkpoint utm_predict/models/gmrnet.pt]
        [--gmr utm_predict/models/gmr.pt] [--json utm_predict/models/gmrnet.json]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from utm_predict.offline.trajair import SUBSETS, load_windows
from utm_predict.offline.evaluation import evaluate, format_table
from utm_predict.predict import checkpoint as ckpt
from utm_predict.predict.registry import load_predictor, shipped_checkpoint

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "trajair"
PUBLISHED = {  # Xiang & Chen, best of 5, km, 7days1 … 7days4
    "gmrnet": {"ade": [0.72, 0.87, 0.92, 0.80], "fde": [1.26, 1.55, 1.69, 1.45]},
    "trajair10": {"ade": [0.74, 0.87, 0.89, 0.93], "fde": [1.51, 1.78, 1.76, 1.94]},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(DEFAULT_DATA))
    parser.add_argument("--checkpoint", default=str(shipped_checkpoint("gmrnet.pt")))
    parser.add_argument("--gmr", default=str(shipped_checkpoint("gmr.pt")), help="plain GMR checkpoint to compare")
    parser.add_argument("--json", default=None, help="metadata file to write (default: beside the checkpoint)")
    parser.add_argument("--samples", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    predictors = [load_predictor(name, args.checkpoint) for name in ("gmrnet", "trajair10", "trajair1")]
    if Path(args.gmr).is_file():
        predictors.append(load_predictor("gmr", args.gmr))
    figures: dict[str, dict] = {}
    for subset in SUBSETS:
        windows = load_windows(args.data, subset, "test", 10)
        results = [evaluate(p, windows, args.samples, np.random.default_rng(args.seed), progress=False)
                   for p in predictors]
        print(format_table(results, f"{subset}/test: {len(windows)} windows, stride 10, best of {args.samples}, km"))
        print()
        figures[subset] = {r.predictor: {k: v for k, v in asdict(r).items() if k != "horizon_error"}
                           for r in results}

    stored = ckpt.load(args.checkpoint, kind="gmrnet")
    # The data folder is this machine's; the metadata ships with the package.
    training = {k: ("the TrajAir data folder" if k == "data_dir" else v) for k, v in stored.data.items()}
    metadata = {"checkpoint": Path(args.checkpoint).name, "training": training, "settings": stored.settings,
                "seed": stored.seed,
                "test_figures": {"windows": "stride 10 from each scene's first frame", "samples": args.samples,
                                 "seed": args.seed, "gmr_checkpoint": Path(args.gmr).name
                                 if Path(args.gmr).is_file() else None, "by_subset": figures},
                "published_best_of_5": PUBLISHED}
    out = Path(args.json) if args.json else Path(args.checkpoint).with_suffix(".json")
    out.write_text(json.dumps(metadata, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
