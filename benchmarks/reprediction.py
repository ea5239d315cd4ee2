"""Prediction error of reused predictions, as the cycle would serve them, on TrajAir validation.

Every validation window at stride 1 is one aircraft at one second; the windows of one file
group and start frame are one scene (the cycle's scene: the traffic of one terminal area).
Second by second through each group, the cycle's reuse rule (`utm_predict.cycle`: `is_due`,
`rota_phase`, `within_rota`, `strays`, `shifted`) decides per aircraft whether it is predicted
afresh or served its last prediction shifted by the seconds elapsed: afresh when due, when it
strays by more than `stray_sigmas` times the Kalman measurement noise (tracking), or when its
last prediction is older than the rota allows. As in the cycle, GMR-net predicts the fresh
aircraft of a second attending to every member of their scene, the others through the features
their own last predictions were made with (`SceneModel.predict_members`). The served samples
are scored like `offline.evaluation` scores a predictor: best of 5 at 1 Hz, ADE and FDE km
against the window's true future. k = 1 is every aircraft predicted afresh every second; it is
drawn twice, with two seeds, to show how far sampling alone moves the figures.

The positions a stray is judged on are the raw ADS-B positions of the data, not the Kalman
filter's (the daemon's are smoother), so strays count here at least as often as in the daemon.

Choice, fixed before measuring: the largest k whose validation ADE differs from k = 1 by less
than 1 %, and for it the stray threshold (of those under the 1 % bound) that saves the most
aircraft predictions.

    python benchmarks/reprediction.py [--data ../shared/data/trajair] [--out benchmarks/results/reprediction.md]
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import numpy as np

from utm_predict import config
from utm_predict.core import AircraftId
from utm_predict.cycle import is_due, rota_phase, shifted, strays, within_rota
from utm_predict.offline import trajair
from utm_predict.offline.evaluation import best_of_n, displacement_errors
from utm_predict.predict.registry import load_predictor

ROOT = Path(__file__).resolve().parents[1]
EVERY = (2, 3, 4)
STRAY_SIGMAS = (2.0, 3.0, 5.0, 10.0, float("inf"))
SAMPLES = 5
SEEDS = (0, 1, 2)


def serve(windows, group: np.ndarray, own: np.ndarray, predictor, every: int, limit_km: tuple[float, float],
          phase: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, int, int]:
    """(N, S, 120, 3) the samples the cycle serves each window (of file groups `group` (N,), whose
    own features are `own`), aircraft-seconds predicted afresh and reused. The groups are stepped
    through side by side, one scene (second) of each at a time."""
    served = np.empty((len(windows), SAMPLES, 120, 3))
    starts = np.flatnonzero(np.r_[True, np.diff(windows.scene) != 0])
    ends = np.r_[starts[1:], len(windows)]
    scene_group = group[starts]
    rank = np.zeros(len(starts), dtype=np.int64)  # each scene's place in its group's seconds
    for g in np.unique(scene_group):
        members = scene_group == g
        rank[members] = np.arange(members.sum())
    held_row: dict[tuple[int, int], int] = {}  # (group, aircraft) → window row whose prediction is held
    made_at = np.zeros(len(windows), dtype=np.int64)  # frame each row's fresh prediction was made at
    predicted = reused = 0
    for r in range(rank.max() + 1):
        now = np.flatnonzero(rank == r)
        rows = np.concatenate([np.arange(starts[k], ends[k]) for k in now])
        frame = windows.start_frame[rows]
        held = np.array([held_row.get((int(group[i]), int(windows.aircraft[i])), -1) for i in rows])
        fits = held >= 0
        elapsed = np.where(fits, frame - made_at[np.maximum(held, 0)], 0)
        fits[fits] = within_rota(elapsed[fits].astype(float), 1.0, every)
        fits &= ~is_due(frame, 1.0, phase[rows], every)
        if fits.any():
            fits[fits] = ~strays(served[held[fits]], elapsed[fits], windows.past[rows[fits], -1], limit_km)
        if fits.any():
            served[rows[fits]] = shifted(served[held[fits]], elapsed[fits])
        fresh = rows[~fits]
        if len(fresh):
            attended = np.isin(windows.scene[rows], windows.scene[fresh])
            features = own[np.where(fits, held, rows)]
            served[fresh] = predictor.predict_members(windows.batch(rows[attended]), features[attended],
                                                      ~fits[attended], SAMPLES, rng)
            made_at[fresh] = windows.start_frame[fresh]
            held_row.update(((int(group[i]), int(windows.aircraft[i])), int(i)) for i in fresh)
        predicted += len(fresh)
        reused += int(fits.sum())
    return served, predicted, reused


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "trajair")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "reprediction.md")
    args = parser.parse_args()
    cfg = config.load()
    sigma_km = (cfg.tracking.measurement_noise_horizontal_m / 1000.0, cfg.tracking.measurement_noise_vertical_m / 1000.0)
    predictor = load_predictor("gmrnet", None)
    cases = [(1, float("inf"))] + [(k, x) for k in EVERY for x in STRAY_SIGMAS]
    ade = {(c, seed): [] for c in cases for seed in SEEDS}
    fde = {(c, seed): [] for c in cases for seed in SEEDS}
    counts = {c: [0, 0] for c in cases}
    started = time.perf_counter()
    n_windows = 0
    for subset in trajair.SUBSETS:
        rows = trajair.read_rows(args.data, subset, "validation")
        # Windows are cut per file group (frames are comparable within one); the groups are then
        # stepped through side by side, one second of each at a time.
        by_group = [trajair.windows_from_rows(rows[rows[:, 0] == g], stride=1) for g in np.unique(rows[:, 0])]
        by_group = [(g, w) for g, w in enumerate(by_group) if len(w)]
        group = trajair.concatenate([w for _, w in by_group])
        labels = np.concatenate([np.full(len(w), g) for g, w in by_group])
        n_windows += len(group)
        own = predictor.own_features(group.batch())
        phase = np.array([rota_phase(AircraftId.adsb(int(a))) for a in group.aircraft], dtype=np.int64)
        for (k, x), seed in itertools.product(cases, SEEDS):
            rng = np.random.default_rng([seed, len(ade[(k, x), seed])])
            if k == 1:
                served, predicted, reused = predictor.predict(group.batch(), SAMPLES, rng), len(group), 0
            else:
                limit = (x * sigma_km[0], x * sigma_km[1])
                served, predicted, reused = serve(group, labels, own, predictor, k, limit, phase, rng)
            a, f, _ = best_of_n(displacement_errors(served, group.future))
            ade[(k, x), seed].append(a)
            fde[(k, x), seed].append(f)
            if seed == SEEDS[0]:
                counts[k, x][0] += predicted
                counts[k, x][1] += reused
        print(f"{subset}: {n_windows} windows so far, {time.perf_counter() - started:.0f} s", flush=True)

    def mean_over_seeds(figures: dict, case) -> tuple[float, np.ndarray]:
        per_seed = np.array([np.concatenate(figures[case, seed]).mean() for seed in SEEDS])
        return float(per_seed.mean()), per_seed

    base_ade, base_per_seed = mean_over_seeds(ade, (1, float("inf")))
    rows, eligible = [], []
    for k, x in cases:
        (a, per_seed), (f, _) = mean_over_seeds(ade, (k, x)), mean_over_seeds(fde, (k, x))
        predicted, reused = counts[k, x]
        change = a / base_ade - 1.0
        saved = reused / (predicted + reused)
        threshold = "—" if k == 1 else ("off" if x == float("inf") else f"{x:g}")
        rows.append(f"| {k} | {threshold} | {a:.4f} | {per_seed.min():.4f} – {per_seed.max():.4f} | {change:+.2%} "
                    f"| {f:.4f} | {saved:.1%} |")
        if k > 1 and abs(change) < 0.01:
            eligible.append((k, saved, x))
    k_best = max(k for k, _, _ in eligible)
    _, saved_best, x_best = max((e for e in eligible if e[0] == k_best), key=lambda e: e[1])
    text = "\n".join([
        "# Reusing an aircraft's last GMR-net prediction: validation error by rota length and stray threshold",
        "",
        "    python benchmarks/reprediction.py",
        "",
        f"TrajAir validation (the held-out part of the train splits, all four subsets), {n_windows} windows at "
        f"stride 1, each a scene member at one second; GMR-net, {SAMPLES} samples, served second by second as the "
        "cycle's reuse rule decides, per aircraft, the fresh ones attending to their scene through the kept "
        "features of the others (see the script's doc). Stray threshold in "
        f"Kalman measurement-noise sigmas ({cfg.tracking.measurement_noise_horizontal_m:g} m horizontally, "
        f"{cfg.tracking.measurement_noise_vertical_m:g} m vertically); 'off': no stray rule. ADE / FDE: best of "
        f"{SAMPLES} at 1 Hz, km, the mean over {len(SEEDS)} sampling seeds (each case draws its own samples, so "
        f"the seeds' range shows how far sampling alone moves a figure). Saved: share of aircraft-seconds served "
        f"from a reused prediction. Simulated in {time.perf_counter() - started:.0f} s.",
        "",
        "| k | stray σ | ADE km | ADE over the seeds | ADE vs k = 1 | FDE km | saved |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
        "Rule, fixed before measuring: the largest k whose ADE moves by less than 1 % from k = 1, with the stray "
        "threshold (under that bound) that saves the most.",
        "",
        f"Chosen: k = {k_best}, stray threshold {x_best:g} σ ({saved_best:.1%} of aircraft predictions saved).",
        "",
    ])
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
