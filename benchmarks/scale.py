"""Daemon cycle time and memory with N simultaneous aircraft from real TrajAir tracks.

Airborne TrajAir tracks from different days are replayed side by side: the
N aircraft are dealt out to copies of the KBTP terminal area, `--per-airfield`
to each (a busy field), and the copies are laid on a grid TILE_SPACING_KM
apart, all flying at once. So the conflict detector sees a realistic traffic
density over a wide area, and no copy's traffic comes near another's. The
model only knows KBTP, so each aircraft is predicted in its own copy's frame
(its past shifted back onto KBTP and its samples shifted out again): it is
then inside the model's domain and predicted by the configured predictor
(GMR-net by default), as traffic at the one real KBTP would be. All N form
one scene, as in the daemon. Every second each aircraft reports once
(through the tracker, as a decoded ADSB_VEHICLE would) and the daemon runs
one cycle: tracking, prediction, conflict detection and alerts.

With `--dense` every aircraft flies in the one terminal area instead: the
TrajAir tracks of different days overlaid on KBTP (some of them leave the
model's 5.9 km domain and are predicted by cv), and a share (`--uas-share`)
of slow low UAS on straight lines within 3 km of the threshold, 20 to 120 m
above the field, predicted by cv as the domain rules say. Most pairs are then
near each other, which is what the narrow phase has to carry.

Prints cycle time p50/p99 after the first 11 s (the history the model needs),
the median time of each stage (prediction with tracking's snapshot, broad
phase, narrow phase, alerts), candidate pairs and the process's resident
memory; it does not pass or fail. Then the narrow phase against its limit:
the (pair, sample pair, second) distances it computed per cycle, and its time
over that of a compiled brute force (every sample pair at every second of
the same candidate pairs, no pruning) run on the same cycle. Targets: spread, p99 under 250 ms at
N = 1000; dense, p99 under 1 s at N = 500 and 2 s at N = 1000 (GMR-net),
150 ms at N = 1000 (cv); under 1 GiB.

    python benchmarks/scale.py [--data ../shared/data/trajair] [--sizes 10,100,500,1000] [--predictor gmrnet]
    python benchmarks/scale.py --dense [--sizes 100,250,500,1000] [--uas-share 0.3] [--predictor cv]

`tracking.max_aircraft` is lifted to the largest N, so every aircraft is tracked.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numba
import numpy as np

from utm_predict import config
from utm_predict.daemon import Daemon, settle_start_up
from utm_predict.offline import trajair
from utm_predict.core import AircraftClass, AircraftId
from utm_predict.core import Observation
from utm_predict.predict.base import PAST_STEPS, PastBatch
from utm_predict.predict.registry import load_predictor

ROOT = Path(__file__).resolve().parents[1]
GROUP, FRAME, AIRCRAFT, X, Y, Z = (trajair.ROW_FIELDS.index(f) for f in ("group", "frame", "aircraft", "x", "y", "z"))
START_TIME = 1_767_225_600.0
# Farther apart than two terminal areas (5.9 km) plus two minutes of flight each way.
TILE_SPACING_KM = 40.0


class TiledAirfields:
    """The daemon's guarded predictor applied to each aircraft in the frame of its own airfield copy."""

    def __init__(self, guarded) -> None:
        self.guarded = guarded
        self.name = guarded.name

    def predict(self, batch: PastBatch, complete: np.ndarray, classes, n_samples: int, rng: np.random.Generator):
        local, offset = self.local(batch)
        samples, used = self.guarded.predict(local, complete, classes, n_samples, rng)
        samples += offset[:, None, None]
        return samples, used

    def by_model(self, batch: PastBatch, complete: np.ndarray, classes) -> np.ndarray:
        return self.guarded.by_model(self.local(batch)[0], complete, classes)

    @property
    def scene_model(self) -> bool:
        return self.guarded.scene_model

    def own_features(self, batch: PastBatch) -> np.ndarray:
        return self.guarded.own_features(self.local(batch)[0])

    def predict_members(self, batch: PastBatch, own: np.ndarray, wanted: np.ndarray, n_samples: int,
                        rng: np.random.Generator) -> np.ndarray:
        local, offset = self.local(batch)
        return self.guarded.predict_members(local, own, wanted, n_samples, rng) + offset[wanted][:, None, None]

    @staticmethod
    def local(batch: PastBatch) -> tuple[PastBatch, np.ndarray]:
        """The batch shifted onto KBTP, and each aircraft's (A, 3) km shift."""
        offset = np.zeros((len(batch), 3))
        offset[:, :2] = np.round(batch.positions[:, -1, :2] / TILE_SPACING_KM) * TILE_SPACING_KM
        return PastBatch(batch.positions - offset[:, None], batch.wind, batch.scene), offset


@numba.njit(cache=True)
def brute_force_narrow(chunked, i, j, h_sep2, v_sep2, steps):
    """The narrow phase's results without pruning: each sample pair's first second of loss
    (P, S·S), the smallest severity and the squared distances there (P,), from every sample
    pair at every second of every pair."""
    p, s, chunk_s = len(i), chunked.shape[1], chunked.shape[3]
    first = np.full((p, s * s), np.inf)
    best, best_h2, best_v2 = np.full(p, np.inf), np.full(p, np.inf), np.full(p, np.inf)
    for q in range(p):
        a, b, h2_sep, v2_sep = i[q], j[q], h_sep2[q], v_sep2[q]
        for sa in range(s):
            for sb in range(s):
                lost = False
                for t in range(steps):
                    c, k = t // chunk_s, t % chunk_s
                    dx = chunked[a, sa, c, k, 0] - chunked[b, sb, c, k, 0]
                    dy = chunked[a, sa, c, k, 1] - chunked[b, sb, c, k, 1]
                    dz = chunked[a, sa, c, k, 2] - chunked[b, sb, c, k, 2]
                    h2, v2 = dx * dx + dy * dy, dz * dz
                    if not lost and h2 < h2_sep and v2 < v2_sep:
                        first[q, sa * s + sb] = t + 1.0
                        lost = True
                    severity_h, severity_v = h2 / h2_sep, v2 / v2_sep
                    if severity_h < best[q] and severity_v < best[q]:
                        best[q] = max(severity_h, severity_v)
                        best_h2[q], best_v2[q] = h2, v2
    return first, best, best_h2, best_v2


class RecordedNarrowPhase:
    """The detector's narrow phase, keeping each call's pairs so the brute force can be run on them."""

    def __init__(self, detector) -> None:
        self.narrow, self.steps = detector._narrow, detector.lookahead_steps
        self.calls: list[tuple] = []
        self.seconds = 0.0  # in the detector's narrow phase proper, without building its conflicts
        detector._narrow = self

    def __call__(self, now, chunked, boxes, i, j, h_sep, v_sep):
        self.calls.append((chunked, i, j, h_sep**2, v_sep**2))
        started = time.perf_counter()
        result = self.narrow(now, chunked, boxes, i, j, h_sep, v_sep)
        self.seconds += time.perf_counter() - started
        return result

    def brute_force(self) -> tuple[float, int]:
        """Seconds of the brute force over the recorded calls, and its distance checks; clears them
        and the narrow phase's seconds."""
        started, checks = time.perf_counter(), 0
        for chunked, i, j, h_sep2, v_sep2 in self.calls:
            brute_force_narrow(chunked, i, j, h_sep2, v_sep2, self.steps)
            checks += len(i) * chunked.shape[1] ** 2 * self.steps
        self.calls.clear()
        self.seconds = 0.0
        return time.perf_counter() - started, checks


def tile_offsets_km(n: int, per_airfield: int) -> np.ndarray:
    """(n, 3) km: aircraft i flies in airfield copy i // per_airfield, on a square grid."""
    tile = np.arange(n) // per_airfield
    side = int(np.ceil(np.sqrt(tile[-1] + 1)))
    offsets = np.zeros((n, 3))
    offsets[:, 0], offsets[:, 1] = tile % side * TILE_SPACING_KM, tile // side * TILE_SPACING_KM
    return offsets


def airborne_segments(data_dir: Path, seconds: int) -> np.ndarray:
    """(K, seconds, 3) km model-frame tracks: gap-free runs with altitude, from every split found."""
    segments = []
    for subset in trajair.SUBSETS:
        for split in ("test", "train"):
            try:
                rows = trajair.read_rows(data_dir, subset, split)
            except FileNotFoundError:
                continue
            if len(rows) == 0:
                continue
            # A run breaks where the track changes, a second is missing or the altitude is unknown.
            breaks = np.r_[True, (rows[1:, GROUP] != rows[:-1, GROUP]) | (rows[1:, AIRCRAFT] != rows[:-1, AIRCRAFT])
                           | (np.diff(rows[:, FRAME]) != 1)] | (rows[:, Z] == 0)
            starts = np.flatnonzero(breaks)
            ends = np.r_[starts[1:], len(rows)]
            for s, e in zip(starts, ends):
                # Several disjoint pieces of one long run are separate aircraft here.
                for first in range(s, e - seconds + 1, seconds):
                    segments.append(rows[first:first + seconds, [X, Y, Z]])
    return np.array(segments).reshape(-1, seconds, 3)


def uas_lines(n: int, seconds: int, rng: np.random.Generator) -> np.ndarray:
    """(n, seconds, 3) m ENU: slow low UAS on straight lines within 3 km of the reference."""
    start = np.column_stack([rng.uniform(-3000, 3000, (n, 2)), rng.uniform(20, 120, n)])
    heading = rng.uniform(0, 2 * np.pi, n)
    speed = rng.uniform(3, 15, n)
    velocity = np.column_stack([speed * np.sin(heading), speed * np.cos(heading), np.zeros(n)])
    return start[:, None] + np.arange(seconds)[None, :, None] * velocity[:, None]


def cycle_times(cfg: config.Config, tracks_km: np.ndarray, per_airfield: int,
                uas_m: np.ndarray | None = None) -> tuple[np.ndarray, dict[str, float], int, dict[str, float]]:
    """Seconds of each cycle after the history has filled, with one aircraft per track (and UAS),
    the median seconds of each stage, the median candidate pairs, and the medians of the narrow
    phase's distance checks and seconds in `_narrow` itself, the brute force's seconds and checks,
    and the narrow stage's and `_narrow`'s time over the brute force's."""
    daemon = Daemon(cfg, load_predictor(cfg.predictor, cfg.checkpoint), sinks=[])
    daemon.cycle.predictor = TiledAirfields(daemon.cycle.predictor)
    settle_start_up()  # as `run` and `replay` do once the model is loaded
    n, seconds, _ = tracks_km.shape
    positions = daemon.cycle.frame_map.to_enu(tracks_km + tile_offsets_km(n, per_airfield)[:, None])  # (N, T, 3) m
    classes = [AircraftClass.UNKNOWN] * n
    if uas_m is not None:
        positions = np.concatenate([positions, uas_m])
        classes += [AircraftClass.UAV] * len(uas_m)
    velocity = np.gradient(positions, axis=1)  # m/s: 1 s apart
    ids = [AircraftId.adsb(0x100000 + i) for i in range(len(positions))]
    durations, stages, pairs, limits = [], [], [], []
    detector = daemon.cycle.pipeline.detector
    recorded = RecordedNarrowPhase(detector)
    for second in range(seconds):
        now = START_TIME + second
        for i, aircraft in enumerate(ids):
            daemon.tracks.update(Observation(aircraft, now - 0.5, positions[i, second], velocity[i, second],
                                             "own_uav" if classes[i] is AircraftClass.UAV else "adsb", classes[i]))
        # The daemon's cycle, stage by stage.
        started = time.perf_counter()
        prediction = daemon.cycle.predict(daemon.ingest.snapshot(now), daemon.ingest.wind_ms)
        predicted = time.perf_counter()
        conflicts = daemon.cycle.pipeline.detect(prediction)
        detected = time.perf_counter()
        daemon.cycle.pipeline.update(now, conflicts, prediction)
        finished = time.perf_counter()
        durations.append(finished - started)
        stages.append((predicted - started, detector.last_broad_s, detector.last_narrow_s, finished - detected))
        pairs.append(detector.last_candidate_pairs)
        if second >= PAST_STEPS:
            narrow_s = recorded.seconds
            brute_s, brute_checks = recorded.brute_force()
            limits.append((detector.last_narrow_checks, narrow_s, brute_s, brute_checks,
                           detector.last_narrow_s / brute_s if brute_s else np.nan,
                           narrow_s / brute_s if brute_s else np.nan))
        recorded.calls.clear()
        recorded.seconds = 0.0
    used = daemon.cycle.predictions.most_common()
    # Before the TCN's limit is measured below, which allocates matrices of its own.
    print(f"  aircraft-cycles by predictor: {', '.join(f'{k} {v}' for k, v in used)}; "
          f"alerts raised {daemon.cycle.pipeline.events['raised']}; peak RSS over the cycles "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB", flush=True)
    reuse = daemon.cycle.reuse
    if reuse is not None:
        print(f"  learned predictions: {reuse.aircraft_predicted} aircraft-cycles fresh, {reuse.aircraft_reused} "
              f"reused (every {reuse.every} cycles at most)", flush=True)
    network = getattr(daemon.cycle.predictor.guarded.model, "net", None)
    if network is not None:
        # Every aircraft the model predicts, in one batch: the cycle's worst case, when none is reused.
        learned = sum(used_by == daemon.cycle.predictor.name for used_by in prediction.predictor_of.values())
        tcn = tcn_limit(network, learned)
        print(f"  prediction: the TCN on all {learned} aircraft the model predicted in the last cycle; "
              f"{tcn['macs'] / 1e9:.2f} G multiply-adds ({tcn['padded_macs'] / 1e9:.2f} G with the padding's "
              f"zeros), on one thread {tcn['tcn_s'] * 1000:.1f} ms ({tcn['macs'] / tcn['tcn_s'] / 1e9:.1f} G/s); "
              f"bare matrix products of the same shapes {tcn['gemm_s'] * 1000:.1f} ms; TCN / matrix products "
              f"{tcn['tcn_s'] / tcn['gemm_s']:.2f}; split across {tcn['threads']} threads "
              f"{tcn['parallel_s'] * 1000:.1f} ms", flush=True)
    median = np.median(np.array(stages[PAST_STEPS:]), axis=0)
    return (np.array(durations[PAST_STEPS:]), dict(zip(("predict", "broad", "narrow", "alerts"), median)),
            int(np.median(pairs[PAST_STEPS:])),
            dict(zip(("checks", "narrow_s", "brute_s", "brute_checks", "ratio", "proper_ratio"),
                     np.median(np.array(limits), axis=0))))


def tcn_limit(network, n_aircraft: int, repeats: int = 5) -> dict[str, float]:
    """The guide network's TCN on `n_aircraft` pasts, on one thread: its multiply-adds (those a
    zero-padded convolution would do, and those with a real input, which it does), its time alone,
    and the time of bare matrix products of the shapes it runs (one GEMM per convolution tap
    over the steps the tap reaches), in this process: the TCN's distance from its limit here.
    Then the time of its features split across the prediction threads (`predict.parallel`)."""
    import torch

    from utm_predict.predict import parallel

    convs = [m for m in network.tcn.modules() if isinstance(m, torch.nn.Conv1d)]
    padded_macs = sum(c.out_channels * c.in_channels * c.kernel_size[0] for c in convs) * PAST_STEPS * n_aircraft
    reached = [(c, PAST_STEPS - c.dilation[0] * (c.kernel_size[0] - 1 - tap)) for c in convs
               for tap in range(c.kernel_size[0])]
    reached = [(c, steps) for c, steps in reached if steps > 0]
    macs = sum(c.out_channels * c.in_channels * steps for c, steps in reached) * n_aircraft
    x = torch.randn(PAST_STEPS, n_aircraft, convs[0].in_channels)
    features_in = torch.randn(n_aircraft, PAST_STEPS, convs[0].in_channels)
    # Into preallocated outputs, as the TCN adds each tap into its layer's output.
    products = [(torch.randn(n_aircraft * steps, c.in_channels), torch.randn(c.in_channels, c.out_channels),
                 torch.empty(n_aircraft * steps, c.out_channels)) for c, steps in reached]

    def best(run) -> float:
        times = []
        for _ in range(repeats):
            started = time.perf_counter()
            run()
            times.append(time.perf_counter() - started)
        return float(np.median(times))

    with torch.inference_mode():
        tcn_s = best(lambda: network.tcn(x))
        gemm_s = best(lambda: [torch.mm(a, b, out=out) for a, b, out in products])
        parallel_s = best(lambda: parallel.by_rows(network.track_features, features_in))
    return {"macs": macs, "padded_macs": padded_macs, "tcn_s": tcn_s, "gemm_s": gemm_s,
            "parallel_s": parallel_s, "threads": parallel.threads()}


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "trajair")
    parser.add_argument("--sizes", default=None, help="aircraft counts (default 10,100,500,1000; dense 100,250,500,1000)")
    parser.add_argument("--predictor", default="gmrnet")
    parser.add_argument("--per-airfield", type=int, default=10, help="aircraft flying at each airfield copy")
    parser.add_argument("--dense", action="store_true", help="every aircraft in one terminal area, with UAS")
    parser.add_argument("--uas-share", type=float, default=0.3, help="dense: share of the N that are UAS")
    parser.add_argument("--seconds", type=int, default=PAST_STEPS + 40, help="seconds fed per size")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    if not args.data.is_dir():
        print(f"TrajAir data not found at {args.data}; nothing to measure")
        return 0
    sizes = [int(s) for s in (args.sizes or ("100,250,500,1000" if args.dense else "10,100,500,1000")).split(",")]
    cfg = config.load(overrides=[f"predictor={args.predictor}", f"tracking.max_aircraft={max(sizes)}",
                                 *args.overrides])
    segments = airborne_segments(args.data, args.seconds)
    rng = np.random.default_rng(0)
    layout = (f"dense: all in one terminal area, {args.uas_share:.0%} UAS" if args.dense
              else f"spread: {args.per_airfield} aircraft per airfield copy")
    print(f"{len(segments)} airborne {args.seconds}-s tracks from TrajAir; predictor {cfg.predictor}, "
          f"{cfg.samples} samples, {layout}, separation {cfg.separation.horizontal_m:.0f} m / "
          f"{cfg.separation.vertical_m:.0f} m (UAS {cfg.separation_uas.horizontal_m:.0f} m / "
          f"{cfg.separation_uas.vertical_m:.0f} m)")
    for n in sizes:
        uas = round(n * args.uas_share) if args.dense else 0
        if n - uas > len(segments):
            print(f"N = {n}: only {len(segments)} tracks, skipped")
            continue
        before = rss_mib()
        tracks = segments[rng.choice(len(segments), n - uas, replace=False)]
        d, stage, pairs, limit = cycle_times(cfg, tracks, n if args.dense else args.per_airfield,
                                             uas_lines(uas, args.seconds, rng) if uas else None)
        d *= 1000
        print(f"N = {n:5d}: cycle p50 {np.median(d):7.1f} ms, p99 {np.percentile(d, 99):7.1f} ms, "
              f"max {d.max():7.1f} ms; stages p50 " + ", ".join(f"{k} {v * 1000:.1f}" for k, v in stage.items())
              + f" ms; {pairs} candidate pairs; RSS {before:.0f} -> {rss_mib():.0f} MiB "
              f"(peak {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB)", flush=True)
        print(f"  narrow phase: {limit['checks']:,.0f} distance checks per cycle, "
              f"{limit['checks'] / limit['brute_checks']:.2%} of the brute force's {limit['brute_checks']:,.0f}; "
              f"brute force {limit['brute_s'] * 1000:.1f} ms ({limit['brute_checks'] / limit['brute_s'] / 1e6:.0f} M "
              f"checks/s); narrow / brute force {limit['ratio']:.3f} "
              f"(the comparisons alone, {limit['narrow_s'] * 1000:.1f} ms: {limit['proper_ratio']:.3f})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
