"""Prediction error of reused scene predictions, as the cycle would serve them, on TrajAir validation.

Every validation window at stride 1 is one aircraft at one second; the windows of one file
group and start frame are one scene (the cycle's scene: the traffic of one terminal area).
Each is predicted fresh once (GMR-net, seed 0). Then, second by second through each group,
the cycle's reuse rule (`utm_predict.cycle`: `is_due`, `strays`, `shifted`, `scene_phase`)
decides per scene whether it is predicted afresh or served its last prediction shifted by the
seconds elapsed: afresh when due, when its members changed (an aircraft without a window at
this second counts as gone), when a member strays by more than `stray_sigmas` times the Kalman
measurement noise (tracking), or when the last prediction is older than the rota allows. The
served samples are scored like `offline.evaluation` scores a predictor: best of 5 at 1 Hz, ADE
and FDE km against the window's true future.

The positions a stray is judged on are the raw ADS-B positions of the data, not the Kalman
filter's (the daemon's are smoother), so strays count here at least as often as in the daemon.

Choice, fixed before measuring: the largest k whose validation ADE differs from k = 1 by less
than 1 %, and for it the stray threshold (of those under the 1 % bound) that saves the most
scene predictions.

    python benchmarks/reprediction.py [--data ../shared/data/trajair] [--out benchmarks/results/reprediction.md]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from utm_predict import config
from utm_predict.core import AircraftId
from utm_predict.cycle import is_due, scene_phase, shifted, strays
from utm_predict.offline import trajair
from utm_predict.offline.evaluation import best_of_n, displacement_errors
from utm_predict.predict.registry import load_predictor

ROOT = Path(__file__).resolve().parents[1]
EVERY = (2, 3, 4)
STRAY_SIGMAS = (2.0, 3.0, 5.0, 10.0, float("inf"))
SAMPLES = 5


def serve(windows, group: np.ndarray, fresh: np.ndarray, every: int, limit_km: tuple[float, float],
          phases: np.ndarray) -> tuple[np.ndarray, int, int]:
    """(N, S, 120, 3) the samples the cycle serves each window (of file groups `group` (N,)),
    scenes predicted afresh and scenes reused."""
    served = fresh.copy()
    last_row = {}  # (group, aircraft) → window row of the prediction now held
    last_scene, last_size, made_at = np.zeros(len(windows), np.int64), np.zeros(len(windows), np.int64), np.zeros(len(windows), np.int64)
    starts = np.flatnonzero(np.r_[True, np.diff(windows.scene) != 0])
    predicted = reused = 0
    for number, (s, e) in enumerate(zip(starts, np.r_[starts[1:], len(windows)])):
        rows = np.arange(s, e)
        frame = int(windows.start_frame[s])
        held = np.array([last_row.get((group[s], int(a)), -1) for a in windows.aircraft[rows]])
        holds = bool((held >= 0).all())
        if holds:
            elapsed = frame - made_at[held]
            holds = (len(set(last_scene[held].tolist())) == 1 and last_size[held[0]] == len(rows)
                     and bool(((elapsed >= 1) & (elapsed <= every - 1)).all())
                     and not is_due(frame, 1.0, phases[s:s + 1], every)[0]
                     and not strays(fresh[held], elapsed, windows.past[rows, -1], limit_km).any())
        if holds:
            served[rows] = shifted(fresh[held], elapsed)
            reused += 1
            continue
        predicted += 1
        last_scene[rows], last_size[rows], made_at[rows] = number, len(rows), frame
        last_row.update(((group[s], int(a)), int(r)) for a, r in zip(windows.aircraft[rows], rows))
    return served, predicted, reused


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "trajair")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "reprediction.md")
    args = parser.parse_args()
    cfg = config.load()
    sigma_km = (cfg.tracking.measurement_noise_horizontal_m / 1000.0, cfg.tracking.measurement_noise_vertical_m / 1000.0)
    predictor = load_predictor("gmrnet", None)
    rng = np.random.default_rng(0)
    cases = [(1, float("inf"))] + [(k, x) for k in EVERY for x in STRAY_SIGMAS]
    ade = {c: [] for c in cases}
    fde = {c: [] for c in cases}
    counts = {c: [0, 0] for c in cases}
    started = time.perf_counter()
    n_windows = 0
    for subset in trajair.SUBSETS:
        rows = trajair.read_rows(args.data, subset, "validation")
        # One file group at a time keeps frames comparable; groups are batched for the network.
        by_group = [trajair.windows_from_rows(rows[rows[:, 0] == g], stride=1) for g in np.unique(rows[:, 0])]
        by_group = [(g, w) for g, w in enumerate(by_group) if len(w)]
        n_windows += sum(len(w) for _, w in by_group)
        sizes = np.cumsum([len(w) for _, w in by_group])
        for chunk in np.split(np.arange(len(by_group)), np.flatnonzero(np.diff(sizes // 4096)) + 1):
            group = trajair.concatenate([by_group[i][1] for i in chunk])
            labels = np.concatenate([np.full(len(by_group[i][1]), by_group[i][0]) for i in chunk])
            fresh = predictor.predict(group.batch(), SAMPLES, rng)
            # The smallest aircraft id of each window's scene gives the scene's phase.
            starts = np.flatnonzero(np.r_[True, np.diff(group.scene) != 0])
            smallest = np.minimum.reduceat(group.aircraft, starts)
            phase = np.array([scene_phase(AircraftId.adsb(int(a))) for a in smallest], dtype=np.int64)
            phases = np.repeat(phase, np.diff(np.r_[starts, len(group)]))
            for k, x in cases:
                limit = (x * sigma_km[0], x * sigma_km[1])
                served, predicted, reused = ((fresh, len(starts), 0) if k == 1
                                             else serve(group, labels, fresh, k, limit, phases))
                a, f, _ = best_of_n(displacement_errors(served, group.future))
                ade[k, x].append(a)
                fde[k, x].append(f)
                counts[k, x][0] += predicted
                counts[k, x][1] += reused
        print(f"{subset}: {n_windows} windows so far, {time.perf_counter() - started:.0f} s", flush=True)

    base_ade = float(np.concatenate(ade[1, float("inf")]).mean())
    rows, eligible = [], []
    for k, x in cases:
        a, f = float(np.concatenate(ade[k, x]).mean()), float(np.concatenate(fde[k, x]).mean())
        predicted, reused = counts[k, x]
        change = a / base_ade - 1.0
        saved = reused / (predicted + reused)
        rows.append(f"| {k} | {'—' if k == 1 else ('off' if x == float('inf') else f'{x:g}')} | {a:.4f} | "
                    f"{change:+.2%} | {f:.4f} | {saved:.1%} |")
        if abs(change) < 0.01:
            eligible.append((k, saved, x))
    k_best = max(k for k, _, _ in eligible)
    _, saved_best, x_best = max((e for e in eligible if e[0] == k_best), key=lambda e: e[1])
    text = "\n".join([
        "# Reusing a scene's last GMR-net prediction: validation error by rota length and stray threshold",
        "",
        "    python benchmarks/reprediction.py",
        "",
        f"TrajAir validation (the held-out part of the train splits, all four subsets), {n_windows} windows at "
        f"stride 1, each a scene member at one second; GMR-net, {SAMPLES} samples, seed 0, each window predicted "
        "fresh once and then served as the cycle's reuse rule decides (see the script's doc). Stray threshold in "
        f"Kalman measurement-noise sigmas ({cfg.tracking.measurement_noise_horizontal_m:g} m horizontally, "
        f"{cfg.tracking.measurement_noise_vertical_m:g} m vertically); 'off': no stray rule. ADE / FDE: best of "
        f"{SAMPLES} at 1 Hz, km. Saved: share of scene-cycles served from a reused prediction.",
        "",
        "| k | stray σ | ADE km | ADE vs k = 1 | FDE km | saved |",
        "|---|---|---|---|---|---|",
        *rows,
        "",
        "Rule, fixed before measuring: the largest k whose ADE moves by less than 1 % from k = 1, with the stray "
        "threshold (under that bound) that saves the most.",
        "",
        f"Chosen: k = {k_best}, stray threshold {x_best:g} σ ({saved_best:.1%} of scene predictions saved).",
        "",
    ])
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
