"""Tune the track filter's noise on real TrajAir tracks (Patrikar et al., ICRA 2022).

Truth: real 1 Hz tracks, km → m, cut at gaps, missing altitudes and outlier
jumps, then smoothed (Savitzky–Golay, 11 s, quadratic) so that what is left is
aircraft motion. Measurements: the truth plus noise of a known size. Every
setting runs through `TrackTable` itself, and the tables print the RMS error of
the raw reports and of the filtered track against the truth (after each track's
first 10 s), the RMS velocity error, and the mean normalised innovation squared
(NIS; for a consistent filter 2 horizontally, 1 vertically).

1. Gaussian report noise of a known size (the configured one and a noisier
   feed's): sweeps the process noise. The filter's axes are independent, so
   one sweep pairs horizontal and vertical values and reads each off its own
   columns.
2. Altitude on the ADS-B 25 ft and 100 ft grids, as the raw 7days2–4 data
   shows it, from the smooth 7days1 altitudes: sweeps vertical measurement and
   process noise.
3. The raw tracks as recorded, outliers included: the innovations' mean
   log-likelihood over a grid of measurement and process noise (the maximum is
   the data's own noise), NIS, and gate rejections.

    python benchmarks/tune_tracking.py [--data DIR] [--split train] [--rows 20000]
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np
from scipy.signal import savgol_filter

from utm_predict import config
from utm_predict.airspace import AirspaceRules
from utm_predict.core import AircraftClass, AircraftId
from utm_predict.core import Observation
from utm_predict.offline.trajair import SUBSETS, read_rows
from utm_predict.rejects import Rejects
from utm_predict.tracking import TrackTable

FT = 0.3048
WARM_UP_S = 10
SMOOTH_S = 11
MIN_RUN_S = 60
T0 = 1_767_225_600.0


def runs(rows: np.ndarray, clean: bool) -> list[np.ndarray]:
    """(n, 3) m tracks at 1 Hz: one aircraft, no gap, no missing altitude; `clean` also cuts at outliers."""
    group, frame, aircraft = rows[:, 0], rows[:, 1], rows[:, 2]
    xyz = rows[:, 3:6] * 1000.0
    cut = np.ones(len(rows), dtype=bool)
    cut[1:] = (group[1:] != group[:-1]) | (aircraft[1:] != aircraft[:-1]) | (frame[1:] != frame[:-1] + 1)
    missing = xyz[:, 2] == 0.0  # z = 0 marks a missing altitude
    cut |= missing
    if clean:
        step = np.zeros(len(rows))
        step[1:] = np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1)
        climb = np.zeros(len(rows))
        climb[1:] = np.abs(np.diff(xyz[:, 2]))
        cut |= (step > 150.0) | (climb > 2 * 100 * FT)  # past a 100 ft altitude step: an outlier
    starts = np.flatnonzero(cut)
    ends = np.append(starts[1:], len(rows))
    return [xyz[s:e][~missing[s:e]] for s, e in zip(starts, ends) if e - s >= MIN_RUN_S and not missing[s + 1:e].any()]


def sample_runs(tracks: list[np.ndarray], rows: int, rng: np.random.Generator) -> list[np.ndarray]:
    picked, total = [], 0
    for k in rng.permutation(len(tracks)):
        if total >= rows:
            break
        picked.append(tracks[k])
        total += len(tracks[k])
    return picked


def smooth(track: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return savgol_filter(track, SMOOTH_S, 2, axis=0), savgol_filter(track, SMOOTH_S, 2, deriv=1, axis=0)


def run_filter(tracking: config.Tracking, cfg: config.Config, measured: list[np.ndarray],
               truth: list[np.ndarray] | None = None, velocity: list[np.ndarray] | None = None) -> dict:
    """Filter every track through one TrackTable; errors against truth where given."""
    rejects = Rejects()
    table = TrackTable(tracking, cfg.identity, AirspaceRules.from_config(cfg), rejects)
    raw_err, filt_err, vel_err, innovation, spread = [], [], [], [], []
    for k, z in enumerate(measured):
        aircraft = AircraftId.adsb(k)
        for t in range(len(z)):
            if not table.update(Observation(aircraft, T0 + t, z[t], None, "adsb", AircraftClass.UNKNOWN)):
                continue
            kf = table.track(aircraft).kf
            if t > 0 and np.diag(kf.S).all():  # a track just restarted from a run has no innovation yet
                innovation.append(kf.y)
                spread.append(np.diag(kf.S))  # S is diagonal: no velocity measured, axes independent
            if truth is not None and t >= WARM_UP_S:
                raw_err.append(z[t] - truth[k][t])
                filt_err.append(kf.x[:3] - truth[k][t])
                vel_err.append(kf.x[3:] - velocity[k][t])
    innovation, spread = np.array(innovation), np.array(spread)
    nis = innovation**2 / spread
    loglik = -0.5 * (nis + np.log(2 * np.pi * spread))
    out = {"nis_h": float(nis[:, :2].sum(1).mean()), "nis_v": float(nis[:, 2].mean()),
           "loglik_h": float(loglik[:, :2].sum(1).mean()), "loglik_v": float(loglik[:, 2].mean()),
           "innovation": innovation, "gated": rejects.counts["implausible jump"],
           "reports": sum(len(z) for z in measured)}
    if truth is not None:
        out |= {"raw": np.array(raw_err), "filtered": np.array(filt_err), "velocity": np.array(vel_err)}
    return out


def rms_h(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2)))  # horizontal radial


def rms_v(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e[:, 2] ** 2)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data" / "trajair"))
    ap.add_argument("--split", default="train", choices=("train", "test"))
    ap.add_argument("--rows", type=int, default=20000, help="reports per experiment (runs are sampled)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    logging.getLogger("utm_predict.rejects").setLevel(logging.ERROR)  # gate rejections are counted in the tables
    rng = np.random.default_rng(args.seed)
    cfg = config.load()
    base = cfg.tracking
    started = time.perf_counter()

    rows = {s: read_rows(args.data, s, args.split) for s in SUBSETS}
    clean = {s: runs(r, clean=True) for s, r in rows.items()}
    print(f"TrajAir {args.split}: clean 1 Hz runs ≥ {MIN_RUN_S} s per subset: "
          + ", ".join(f"{s} {len(t)} ({sum(map(len, t))} s)" for s, t in clean.items()))
    print("Real track roughness, RMS of raw minus the 11 s smooth (m): "
          + ", ".join(f"{s} h {rms_h(np.concatenate([t - smooth(t)[0] for t in ts])):.1f} "
                      f"v {rms_v(np.concatenate([t - smooth(t)[0] for t in ts])):.1f}" for s, ts in clean.items()))

    # 1. Gaussian noise of a known size (the configured one, and a noisier feed), process noise swept.
    tracks = sample_runs([t for ts in clean.values() for t in ts], args.rows, rng)
    truth, velocity = zip(*(smooth(t) for t in tracks))
    print(f"\n1. Smoothed tracks + Gaussian noise, the filter's R set to that noise; {len(tracks)} tracks, "
          f"{sum(map(len, tracks))} reports, all subsets")
    print(f"{'σh m':>5} {'σv m':>5} {'q_h':>5} {'q_v':>5} | {'raw h':>6} {'filt h':>6} {'vel h':>6} | "
          f"{'raw v':>6} {'filt v':>6} {'vel v':>6} | {'NIS h':>5} {'NIS v':>5}")
    for sh, sv in [(base.measurement_noise_horizontal_m, base.measurement_noise_vertical_m), (15.0, 10.0)]:
        measured = [p + rng.normal(size=p.shape) * [sh, sh, sv] for p in truth]
        for qh, qv in [(1.0, 0.25), (2.0, 0.5), (3.0, 0.75), (4.0, 1.0), (6.0, 1.5)]:
            tr = base.replaced(measurement_noise_horizontal_m=sh, measurement_noise_vertical_m=sv,
                               process_noise_horizontal_ms2=qh, process_noise_vertical_ms2=qv)
            r = run_filter(tr, cfg, measured, list(truth), list(velocity))
            print(f"{sh:5.1f} {sv:5.1f} {qh:5.2f} {qv:5.2f} | {rms_h(r['raw']):6.1f} {rms_h(r['filtered']):6.1f} "
                  f"{rms_h(r['velocity']):6.2f} | {rms_v(r['raw']):6.1f} {rms_v(r['filtered']):6.1f} "
                  f"{rms_v(r['velocity']):6.2f} | {r['nis_h']:5.2f} {r['nis_v']:5.2f}")

    # 2. Altitude reported on the 25 ft and 100 ft grids (random pressure offset per track).
    smooth_alt = sample_runs(clean["7days1"], args.rows, rng)
    truth, velocity = zip(*(smooth(t) for t in smooth_alt))
    print(f"\n2. Smooth 7days1 altitude reported on an ADS-B altitude grid; {len(smooth_alt)} tracks "
          "(vertical columns only; horizontal reports exact)")
    print(f"{'grid':>6} {'σv m':>5} {'q_v m/s²':>9} | {'raw v':>6} {'filt v':>6} {'vel v':>6}")
    for grid_ft in (25, 100):
        step = grid_ft * FT
        measured = []
        for p in truth:
            z = p.copy()
            offset = rng.uniform(0, step)
            z[:, 2] = np.round((z[:, 2] + offset) / step) * step - offset
            measured.append(z)
        for sigma_v in (3.0, 5.0, 10.0):
            for qv in (0.25, 0.75, 1.5):
                tr = base.replaced(measurement_noise_vertical_m=sigma_v, process_noise_vertical_ms2=qv)
                r = run_filter(tr, cfg, measured, list(truth), list(velocity))
                print(f"{grid_ft:4d}ft {sigma_v:5.1f} {qv:9.2f} | {rms_v(r['raw']):6.1f} {rms_v(r['filtered']):6.1f} "
                      f"{rms_v(r['velocity']):6.2f}")

    # 3. Raw tracks as recorded (outliers included): what the innovations say.
    raw = sample_runs([t for r in rows.values() for t in runs(r, clean=False)], args.rows, rng)
    print(f"\n3. Raw tracks as recorded, {len(raw)} tracks, {sum(map(len, raw))} reports, all subsets: "
          "1 s innovations (h: per horizontal axis pair, v: vertical)")
    print(f"{'σh m':>5} {'q_h':>5} {'σv m':>5} {'q_v':>5} | {'innov h':>7} {'loglik h':>8} {'NIS h':>5} | "
          f"{'innov v':>7} {'loglik v':>8} {'NIS v':>5} | gated")
    for sigma_h, sigma_v in [(4.0, 3.0), (6.0, 5.0), (8.0, 7.0), (15.0, 10.0)]:
        for qh, qv in [(1.0, 0.25), (2.0, 0.5), (3.0, 0.75), (5.0, 1.0)]:
            tr = base.replaced(measurement_noise_horizontal_m=sigma_h, measurement_noise_vertical_m=sigma_v,
                               process_noise_horizontal_ms2=qh, process_noise_vertical_ms2=qv)
            r = run_filter(tr, cfg, raw)
            print(f"{sigma_h:5.1f} {qh:5.2f} {sigma_v:5.1f} {qv:5.2f} | {rms_h(r['innovation']):7.1f} "
                  f"{r['loglik_h']:8.2f} {r['nis_h']:5.2f} | {rms_v(r['innovation']):7.1f} {r['loglik_v']:8.2f} "
                  f"{r['nis_v']:5.2f} | {r['gated']}")
    print(f"\n({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
