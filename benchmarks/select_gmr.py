"""Choose the plain GMR's fit settings on the validation part of the TrajAir train splits.

Each setting (components × PCA coefficients) is fitted on the fit parts of the
four train splits pooled, and scored on each split's validation part (best of
5, 1 Hz grid, stride 10). The test splits are not read. Every result is
appended to a JSON file as soon as it is measured, and settings already in it
are skipped, so a stopped run resumes where it left off. Prints the table;
it does not pass or fail.

    python benchmarks/select_gmr.py [--data ../shared/data/trajair] [--components 50,100,150] [--basis 12,24]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from utm_predict.offline.evaluation import evaluate
from utm_predict.offline.trajair import SUBSETS, load_windows
from utm_predict.offline.training import train_windows
from utm_predict.predict.gmr import GMRPredictor, GMRSettings

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "trajair")
    parser.add_argument("--components", default="50,100,150")
    parser.add_argument("--basis", default="12,24")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "selection_gmr.json")
    args = parser.parse_args()
    if not args.data.is_dir():
        print(f"TrajAir data not found at {args.data}; nothing to measure")
        return 0
    results = json.loads(args.out.read_text()) if args.out.is_file() else []
    done = {(r["components"], r["basis"]) for r in results}
    fit = train_windows(str(args.data), list(SUBSETS), 10, "fit")
    validation = {s: load_windows(args.data, s, "validation", 10) for s in SUBSETS}
    print(f"fit windows {len(fit)}; validation windows "
          + ", ".join(f"{s} {len(w)}" for s, w in validation.items()), flush=True)
    for components in (int(c) for c in args.components.split(",")):
        for basis in (int(b) for b in args.basis.split(",")):
            if (components, basis) in done:
                continue
            settings = GMRSettings(components=components, basis=basis)
            started = time.perf_counter()
            predictor, report = GMRPredictor.fit(fit, settings, seed=args.seed, progress=False)
            fit_s = time.perf_counter() - started
            scores = {s: evaluate(predictor, w, 5, np.random.default_rng(0), progress=False)
                      for s, w in validation.items()}
            result = {"components": components, "basis": basis, "seed": args.seed, "fit_seconds": fit_s,
                      "em_iterations": report.iterations, "converged": report.converged,
                      "validation": {s: {"ade": f.ade_1hz, "fde": f.fde_1hz} for s, f in scores.items()}}
            result["mean_ade"] = float(np.mean([v["ade"] for v in result["validation"].values()]))
            results.append(result)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(results, indent=1) + "\n")
            print(row(result), flush=True)
    print("\n| components | PCA | " + " | ".join(SUBSETS) + " | mean ADE | fit (s) |")
    print("|---|---|" + "---|" * len(SUBSETS) + "---|---|")
    for result in sorted(results, key=lambda r: (r["components"], r["basis"])):
        print(row(result))
    best = min(results, key=lambda r: r["mean_ade"])
    print(f"\nlowest mean validation ADE: {best['components']} components, {best['basis']} PCA coefficients")
    return 0


def row(result: dict) -> str:
    cells = " | ".join(f"{result['validation'][s]['ade']:.3f}/{result['validation'][s]['fde']:.3f}" for s in SUBSETS)
    return (f"| {result['components']} | {result['basis']} | {cells} | {result['mean_ade']:.3f} | "
            f"{result['fit_seconds']:.0f} |")


if __name__ == "__main__":
    sys.exit(main())
