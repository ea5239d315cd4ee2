"""Calibration of the predicted probability of losing separation, on TrajAir windows.

Pairs: every two windows of one scene (`Windows.scene`: one file group, one
start frame, so the two aircraft fly at the same time), kept when the
daemon's airspace rules would compare them at the present (rule 3 of
`utm_predict.airspace`: not two aircraft on the ground, nor one on the ground
and one at field level). Who is on the ground follows the daemon's default
ground settings, from the present height above the field and the mean
horizontal speed over the 10 s of past. TrajAir carries no emitter category,
so every aircraft is manned (ADS-B without a category) and the manned minima
apply. A pair already losing separation at the present is left out and
counted: the daemon raises that at once, there is nothing to predict.

Predicted: what `utm_predict.conflict.Conflict.probability_within(T)` gives
for the pair, the share of its S × S sample pairs whose first loss of
separation comes within T s. Loss of separation at a second: horizontal AND
vertical distance both strictly under the minima, on the 1 Hz grid t+1 …
t+120 s, as `ConflictDetector` checks it. Observed: whether the two recorded
futures lose separation at some second 1 … T. The model frame is km (x, y
in the runway frame, z the pressure altitude): distances are taken in metres.

Brier score: mean over pairs of (predicted − observed)²; 0 is perfect, and
always predicting the observed base rate b scores b(1 − b) (reported beside
it). Reliability: predictions binned as {0}, (0, 0.1], (0.1, 0.2] … (0.9, 1],
each bin with its pair count, mean prediction and observed frequency. p = 0
has a bin of its own because most pairs are far apart and predicted never to
meet: the losses the predictor ruled out entirely are the misses that matter.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from utm_predict import config
from utm_predict.airspace import AirspaceRules
from utm_predict.core import AircraftClass
from utm_predict.config import Ground, Separation
from utm_predict.predict.base import FUTURE_STEPS, PAST_STEPS

THRESHOLDS: dict[str, Separation] = {
    "1 nmi / 500 ft": Separation(horizontal_m=1852.0, vertical_m=152.4),
    "2000 ft / 250 ft": Separation(horizontal_m=609.6, vertical_m=76.2),  # the daemon's default
}
HORIZONS_S = (20, 60, 120)
BIN_EDGES = np.arange(11) / 10  # exact tenths, so p = 0.7 falls in (0.6, 0.7], not the bin above
M_PER_KM = 1000.0
# Elements of one (pairs × S × S × seconds) block: bounds memory (~50 MB peak).
CHUNK_ELEMENTS = 1_000_000


def scene_pairs(scene: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i < j) of windows with the same scene, sorted; `scene` must be sorted."""
    scene = np.asarray(scene)
    if len(scene) < 2:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    starts = np.flatnonzero(np.r_[True, scene[1:] != scene[:-1]])
    largest = int(np.diff(np.r_[starts, len(scene)]).max())
    # A scene's windows are consecutive: pair each window with the one k places on, k < the largest scene.
    firsts, seconds = [np.zeros(0, dtype=np.int64)], [np.zeros(0, dtype=np.int64)]
    for k in range(1, largest):
        same = np.flatnonzero(scene[:-k] == scene[k:])
        firsts.append(same)
        seconds.append(same + k)
    i, j = np.concatenate(firsts), np.concatenate(seconds)
    order = np.lexsort((j, i))
    return i[order].astype(np.int64), j[order].astype(np.int64)


def first_loss_seconds(a: np.ndarray, b: np.ndarray, horizontal_m: float, vertical_m: float) -> np.ndarray:
    """First second of loss of separation of every sample pair, as `ConflictDetector` finds it.

    a (P, Sa, T, 3), b (P, Sb, T, 3) m at t+1 … t+T → (P, Sa, Sb) seconds in
    1 … T, inf where the pair never loses separation.
    """
    gap = a[:, :, None] - b[:, None]  # (P, Sa, Sb, T, 3)
    los = (gap[..., 0] ** 2 + gap[..., 1] ** 2 < horizontal_m**2) & (gap[..., 2] ** 2 < vertical_m**2)
    return np.where(los.any(axis=-1), los.argmax(axis=-1) + 1.0, np.inf)


def loss_probability(first: np.ndarray, horizons_s: Sequence[float]) -> np.ndarray:
    """(P, Sa, Sb) first-loss seconds → (P, H) share of sample pairs whose first loss is within each horizon."""
    flat = first.reshape(len(first), -1)
    return (flat[:, :, None] <= np.asarray(horizons_s, float)).mean(axis=1)


@dataclass(frozen=True)
class ReliabilityBin:
    """Pairs whose prediction lies in (low, high]; the first bin is p = 0 exactly (low = high = 0)."""

    low: float
    high: float
    pairs: int
    mean_predicted: float | None  # None for an empty bin
    observed_frequency: float | None


@dataclass(frozen=True)
class Calibration:
    """Predicted probability of losing separation within `horizon_s` against the recorded futures."""

    thresholds: str
    horizontal_m: float
    vertical_m: float
    horizon_s: int
    pairs: int  # pairs scored
    losses: int  # of which the recorded futures lose separation within horizon_s
    brier: float | None  # None without pairs
    brier_base_rate: float | None  # b(1 − b), b = losses / pairs: the score of always predicting b
    mean_predicted: float | None
    pairs_lost_now: int  # left out: losing separation at the present already
    pairs_not_compared: int  # left out: the airspace rules never compare them (ground traffic)
    reliability: tuple[ReliabilityBin, ...]


def reliability(predicted: np.ndarray, observed: np.ndarray) -> tuple[ReliabilityBin, ...]:
    """(P,) predictions and (P,) outcomes binned as in the module doc."""
    index = np.searchsorted(BIN_EDGES, predicted, side="left")  # 0 for p = 0, k for p in (k-1, k]/10
    bins = len(BIN_EDGES)
    count = np.bincount(index, minlength=bins)
    total_p = np.bincount(index, weights=predicted, minlength=bins)
    total_o = np.bincount(index, weights=observed.astype(float), minlength=bins)
    lows = np.r_[0.0, BIN_EDGES[:-1]]
    return tuple(ReliabilityBin(float(lows[k]), float(BIN_EDGES[k]), int(count[k]),
                                float(total_p[k] / count[k]) if count[k] else None,
                                float(total_o[k] / count[k]) if count[k] else None) for k in range(bins))


def calibration(name: str, separation: Separation, horizon_s: int, predicted: np.ndarray, observed: np.ndarray,
                lost_now: int = 0, not_compared: int = 0) -> Calibration:
    """The figures of (P,) predictions against (P,) bool outcomes."""
    pairs = len(predicted)
    base = float(observed.mean()) if pairs else None
    return Calibration(
        thresholds=name, horizontal_m=separation.horizontal_m, vertical_m=separation.vertical_m,
        horizon_s=int(horizon_s), pairs=pairs, losses=int(observed.sum()),
        brier=float(np.mean((predicted - observed) ** 2)) if pairs else None,
        brier_base_rate=base * (1 - base) if base is not None else None,
        mean_predicted=float(predicted.mean()) if pairs else None,
        pairs_lost_now=lost_now, pairs_not_compared=not_compared, reliability=reliability(predicted, observed))


def pool(parts: Sequence[Calibration]) -> Calibration:
    """Several window sets' figures of one threshold and horizon as one (e.g. all four subsets)."""
    first = parts[0]
    if any((p.thresholds, p.horizon_s) != (first.thresholds, first.horizon_s) for p in parts):
        raise ValueError("pool: all parts must have the same thresholds and horizon")
    pairs = sum(p.pairs for p in parts)
    losses = sum(p.losses for p in parts)

    def weighted(values: list[float | None], weights: list[int]) -> float | None:
        total = sum(weights)
        return sum(v * w for v, w in zip(values, weights) if w) / total if total else None

    bins = []
    for k, template in enumerate(first.reliability):
        counts = [p.reliability[k].pairs for p in parts]
        bins.append(ReliabilityBin(template.low, template.high, sum(counts),
                                   weighted([p.reliability[k].mean_predicted for p in parts], counts),
                                   weighted([p.reliability[k].observed_frequency for p in parts], counts)))
    base = losses / pairs if pairs else None
    return Calibration(
        thresholds=first.thresholds, horizontal_m=first.horizontal_m, vertical_m=first.vertical_m,
        horizon_s=first.horizon_s, pairs=pairs, losses=losses,
        brier=weighted([p.brier for p in parts], [p.pairs for p in parts]),
        brier_base_rate=base * (1 - base) if base is not None else None,
        mean_predicted=weighted([p.mean_predicted for p in parts], [p.pairs for p in parts]),
        pairs_lost_now=sum(p.pairs_lost_now for p in parts),
        pairs_not_compared=sum(p.pairs_not_compared for p in parts), reliability=tuple(bins))


class PairCalibration:
    """Collects every pair's predicted probabilities and outcomes over batches of whole scenes."""

    def __init__(self, thresholds: dict[str, Separation] | None = None, horizons_s: Sequence[int] = HORIZONS_S,
                 ground: Ground | None = None, elevation_m: float | None = None) -> None:
        defaults = config.load() if ground is None or elevation_m is None else None
        self.thresholds = dict(THRESHOLDS if thresholds is None else thresholds)
        self.horizons_s = tuple(int(h) for h in horizons_s)
        if not self.thresholds or not self.horizons_s or not all(1 <= h <= FUTURE_STEPS for h in self.horizons_s):
            raise ValueError(f"need thresholds and horizons within 1 … {FUTURE_STEPS} s")
        self.elevation_m = elevation_m if elevation_m is not None else defaults.reference.elevation_m
        # Only rules 2 and 3 are read from it, and they do not depend on the minima.
        some = next(iter(self.thresholds.values()))
        self.rules = AirspaceRules(some, some, ground if ground is not None else defaults.ground)
        self._predicted: dict[str, list[np.ndarray]] = {n: [] for n in self.thresholds}
        self._observed: dict[str, list[np.ndarray]] = {n: [] for n in self.thresholds}
        self._lost_now = dict.fromkeys(self.thresholds, 0)
        self._not_compared = 0

    def add(self, past: np.ndarray, future: np.ndarray, scene: np.ndarray, samples: np.ndarray) -> None:
        """One batch of whole scenes: past (N, 11, 3), future (N, 120, 3), samples (N, S, 120, 3), km."""
        i, j = scene_pairs(scene)
        if len(i) == 0:
            return
        n = len(past)
        # Rule 2's inputs as the daemon would see them: height above the field and ground speed, m and m/s.
        height_m = past[:, -1, 2] * M_PER_KM - self.elevation_m
        speed_ms = np.linalg.norm(past[:, -1, :2] - past[:, 0, :2], axis=1) * M_PER_KM / (PAST_STEPS - 1)
        state = self.rules.state([AircraftClass.UNKNOWN] * n, height_m, speed_ms, np.zeros(n, bool),
                                 np.full(n, np.nan))
        compared = self.rules.may_conflict(state, i, j)
        self._not_compared += int((~compared).sum())
        i, j = i[compared], j[compared]

        horizon = max(self.horizons_s)
        horizons = np.asarray(self.horizons_s, float)
        gap_now = (past[i, -1] - past[j, -1]) * M_PER_KM
        truth, sampled = future[:, :horizon] * M_PER_KM, samples[:, :, :horizon] * M_PER_KM
        per_chunk = max(1, CHUNK_ELEMENTS // (sampled.shape[1] ** 2 * horizon))
        # Every aircraft is manned, so rule 4 gives each pair the threshold itself.
        for name, sep in self.thresholds.items():
            lost_now = ((gap_now[:, 0] ** 2 + gap_now[:, 1] ** 2 < sep.horizontal_m**2)
                        & (gap_now[:, 2] ** 2 < sep.vertical_m**2))
            self._lost_now[name] += int(lost_now.sum())
            pi, pj = i[~lost_now], j[~lost_now]
            observed = first_loss_seconds(truth[pi, None], truth[pj, None], sep.horizontal_m, sep.vertical_m)
            self._observed[name].append(observed[:, 0, 0, None] <= horizons)
            for start in range(0, len(pi), per_chunk):
                a, b = sampled[pi[start:start + per_chunk]], sampled[pj[start:start + per_chunk]]
                first = first_loss_seconds(a, b, sep.horizontal_m, sep.vertical_m)
                self._predicted[name].append(loss_probability(first, self.horizons_s))

    def results(self) -> list[Calibration]:
        """One `Calibration` per threshold and horizon, thresholds in order, horizons ascending."""
        out = []
        width = len(self.horizons_s)
        for name, separation in self.thresholds.items():
            predicted = np.concatenate(self._predicted[name] or [np.zeros((0, width))])
            observed = np.concatenate(self._observed[name] or [np.zeros((0, width), bool)])
            for k, horizon in enumerate(self.horizons_s):
                out.append(calibration(name, separation, horizon, predicted[:, k], observed[:, k],
                                       self._lost_now[name], self._not_compared))
        return out


def draw_reliability(ax, curves: dict[str, Calibration], title: str) -> None:
    """Observed frequency against mean prediction per bin on `ax`, one line per predictor."""
    ax.plot([0, 1], [0, 1], color="grey", linestyle=":", linewidth=1)
    for name, c in curves.items():
        filled = [b for b in c.reliability if b.pairs]
        brier = "—" if c.brier is None else f"{c.brier:.4f}"
        ax.plot([b.mean_predicted for b in filled], [b.observed_frequency for b in filled], marker="o",
                markersize=4, label=f"{name} (Brier {brier})")
    # A little margin, so points at exactly 0 or 1 stay visible.
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("predicted probability (bin mean)")
    ax.set_ylabel("observed frequency")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def plot_reliability(results: dict[str, list[Calibration]], path: str | Path, title: str) -> None:
    """Reliability diagrams, one panel per threshold (rows) and horizon (columns), one line per predictor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(dict.fromkeys((c.thresholds, c.horizon_s) for cs in results.values() for c in cs))
    rows = list(dict.fromkeys(k[0] for k in keys))
    cols = list(dict.fromkeys(k[1] for k in keys))
    fig, axes = plt.subplots(len(rows), len(cols), figsize=(4 * len(cols), 3.8 * len(rows)), squeeze=False)
    for r, thresholds in enumerate(rows):
        for c, horizon in enumerate(cols):
            curves = {name: x for name, cs in results.items() for x in cs
                      if (x.thresholds, x.horizon_s) == (thresholds, horizon)}
            pairs = next(iter(curves.values()), None)
            note = "" if pairs is None else f", {pairs.pairs} pairs, {pairs.losses} losses"
            draw_reliability(axes[r, c], curves, f"{thresholds}, within {horizon} s{note}")
    fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
