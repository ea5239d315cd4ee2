"""The GMR-net paper's table on this code: every registered predictor on the four TrajAir test subsets.

    python benchmarks/paper_table.py [--data DIR] [--checkpoints DIR] [--out DIR]

Each predictor in the registry gets a row for its shipped model, and another
for CHECKPOINTS/{predictor}_{subset}.pt where those exist (one fitted on each
subset's train split, as in the paper); a predictor with neither is skipped.
The per-subset gmr checkpoints come from

    utm-predict train --predictor gmr --data DIR --subsets 7days1 \
        --out benchmarks/checkpoints/gmr_7days1.pt --option components=50

Writes OUT/paper_table.md (rows predictors, columns 7days1-4, ADE and FDE in
km, mean ± std over windows, best of 5, with published figures alongside),
OUT/paper_table.json (every figure) and OUT/paper_horizon.png. Data: TrajAir
(Patrikar et al., ICRA 2022); exits 0 with a note when it is not present.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

from utm_predict.offline import evaluation
from utm_predict.offline.trajair import SUBSETS, load_windows
from utm_predict.predict import registry
from utm_predict.predict.checkpoint import CheckpointError

REPO = Path(__file__).resolve().parents[1]

# Figures quoted in DESIGN.md: ADE, FDE per subset (km, best of 5; None where not given).
PUBLISHED = {
    "GMR-net (Xiang & Chen)": ([0.72, 0.87, 0.92, 0.80], [1.26, 1.55, 1.69, 1.45]),
    "GMR (Xiang & Chen)": ([1.77, 1.50, 1.24, 1.45], [None] * 4),
    "TrajAir10 (Xiang & Chen)": ([0.74, 0.87, 0.89, 0.93], [1.51, 1.78, 1.76, 1.94]),
    "cv, last-step velocity (DESIGN.md; these are its stride-1 figures)": ([1.64, 1.75, 1.79, 1.72], [4.07, 4.28, 4.34, 4.20]),
    "gmr, 30 components, all 360 future values (DESIGN.md)": ([0.49, 0.53, 0.59, 0.52], [1.07, 1.12, 1.25, 1.16]),
}


def candidates(checkpoint_dir: Path) -> list[tuple[str, str, Path | None]]:
    """(row label, predictor name, per-subset checkpoint pattern or None for the shipped model)."""
    rows = []
    for name in registry.names():
        if any((checkpoint_dir / f"{name}_{s}.pt").is_file() for s in SUBSETS):
            rows.append((f"{name} (per-subset fit)", name, checkpoint_dir / f"{name}_{{subset}}.pt"))
        rows.append((name if name == "cv" else f"{name} (shipped)", name, None))
    return rows


def try_load(name: str, path: Path | None):
    try:
        return registry.load_predictor(name, path)
    except (CheckpointError, FileNotFoundError):
        return None


def batch_seconds_per_step(predictor, windows, aircraft: int = 100, samples: int = 5, repeats: int = 5) -> float:
    """Best-of-`repeats` wall time of one predict() on `aircraft` windows × `samples`, per aircraft-step."""
    import time

    batch = windows.batch(slice(0, aircraft))
    rng = np.random.default_rng(0)
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        predictor.predict(batch, samples, rng)
        times.append(time.perf_counter() - started)
    return min(times) / (len(batch) * 120)


def cell(figures: evaluation.Figures, which: str) -> str:
    one_hz = figures.output_steps == 120
    mean = getattr(figures, f"{which}_1hz" if one_hz else f"{which}_10s")
    std = getattr(figures, f"{which}_1hz_std" if one_hz else f"{which}_10s_std")
    return f"{mean:.2f} ± {std:.2f}" + ("" if one_hz else " ¹")


def markdown(results: dict[str, dict[str, evaluation.Figures]], sources: dict[str, dict[str, str]],
             windows: dict[str, int], batch_timing: dict[str, float], args) -> str:
    head = "| predictor | " + " | ".join(f"{s} ADE | {s} FDE" for s in SUBSETS) + " | s/step | s/step, 100×5 |"
    rule = "|---|" + "---|---|" * len(SUBSETS) + "---|---|"
    lines = [
        "# TrajAir test subsets: ADE / FDE (km)",
        "",
        f"Best of {args.samples} samples, mean ± std over windows; {evaluation.STRIDE_NOTE.format(stride=args.stride)} "
        f"({', '.join(f'{s}: {windows[s]}' for s in SUBSETS)}). 1 Hz grid (t+1 … t+120 s) unless marked ¹ "
        "(10 s grid, a 12-point predictor). s/step: predict() wall time / (windows × 120) over the whole "
        "evaluation; s/step, 100×5: one predict() call on 100 aircraft × 5 samples (best of 5 calls, 7days1), "
        "per aircraft-step; both on this machine. "
        "Data: TrajAir (Patrikar et al., ICRA 2022).",
        "",
        "## Measured here",
        "",
        head,
        rule,
    ]
    for name, per_subset in results.items():
        cells = [f"{cell(per_subset[s], 'ade')} | {cell(per_subset[s], 'fde')}" if s in per_subset else "— | —"
                 for s in SUBSETS]
        step = np.mean([f.seconds_per_step for f in per_subset.values()])
        timing = f"{batch_timing[name]:.1e}" if name in batch_timing else "—"
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {step:.1e} | {timing} |")
    lines += ["", "Checkpoints: " + "; ".join(f"{n}: " + ", ".join(f"{s} {src}" for s, src in srcs.items())
                                            for n, srcs in sources.items()), ""]
    lines += ["## Published (quoted in DESIGN.md)", "",
              "| source | " + " | ".join(f"{s} ADE | {s} FDE" for s in SUBSETS) + " |",
              "|---|" + "---|---|" * len(SUBSETS)]
    for name, (ade, fde) in PUBLISHED.items():
        cells = [f"{a:.2f} | {'—' if f is None else f'{f:.2f}'}" for a, f in zip(ade, fde)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(results: dict[str, dict[str, evaluation.Figures]], path: Path, samples: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8), sharex=True, sharey=True)
    for ax, subset in zip(axes.flat, SUBSETS):
        curves = {name: per[subset].horizon_error for name, per in results.items() if subset in per}
        evaluation.draw_horizon(ax, curves, f"{subset} test, best of {samples}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "trajair")
    parser.add_argument("--checkpoints", type=Path, default=REPO / "benchmarks" / "checkpoints")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    parser.add_argument("--samples", type=int, default=5)
    parser.add_argument("--stride", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if not all((args.data / s / "test").is_dir() for s in SUBSETS):
        print(f"TrajAir data not found under {args.data}; nothing measured")
        return 0

    results: dict[str, dict[str, evaluation.Figures]] = {}
    sources: dict[str, dict[str, str]] = {}
    windows: dict[str, int] = {}
    batch_timing: dict[str, float] = {}
    rows = candidates(args.checkpoints)
    shipped = {name: try_load(name, None) for _, name, pattern in rows if pattern is None}
    for label, name, pattern in rows:
        if pattern is None and shipped[name] is None:
            print(f"{label}: no shipped model, skipped")
    for subset in SUBSETS:
        test = load_windows(args.data, subset, "test", args.stride)
        windows[subset] = len(test)
        for label, name, pattern in rows:
            path = Path(str(pattern).format(subset=subset)) if pattern is not None else None
            predictor = shipped[name] if path is None else try_load(name, path) if path.is_file() else None
            if predictor is None:
                continue
            figures = evaluation.evaluate(predictor, test, args.samples, np.random.default_rng(args.seed))
            figures.predictor = label
            results.setdefault(label, {})[subset] = figures
            sources.setdefault(label, {})[subset] = (str(path.relative_to(REPO) if path.is_relative_to(REPO) else path)
                                                     if path else "—" if name == "cv" else "shipped")
            if subset == SUBSETS[0]:
                batch_timing[label] = batch_seconds_per_step(predictor, test, samples=args.samples)
            print(f"{label:<26} {subset}: ADE {cell(figures, 'ade')}  FDE {cell(figures, 'fde')}", flush=True)

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "paper_table.md").write_text(markdown(results, sources, windows, batch_timing, args))
    record = {"stride": args.stride, "samples": args.samples, "seed": args.seed, "windows": windows,
              "checkpoints": sources, "seconds_per_step_100x5": batch_timing,
              "results": {n: {s: asdict(f) for s, f in per.items()} for n, per in results.items()}}
    (args.out / "paper_table.json").write_text(json.dumps(record, indent=2) + "\n")
    plot(results, args.out / "paper_horizon.png", args.samples)
    print(f"wrote {args.out / 'paper_table.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
