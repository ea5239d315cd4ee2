"""Predicted loss of separation between aircraft, from each aircraft's future samples.

Two aircraft lose separation at a second when their horizontal distance is
under the horizontal minimum and their vertical distance under the vertical
minimum of their class pair (`airspace.AirspaceRules.minima`) at that second.
Separation is checked on the 1 Hz grid of the predictions (seconds 0 …
lookahead), so the separation volume should be wider than the distance two
aircraft close in one second.

Each of the S_a x S_b sample pairs of two aircraft has a first second of loss
(or none); a `Conflict` keeps them all, so that each alert level judges the
share of sample pairs losing separation within its own horizon.

Broad phase: each aircraft's present position and samples over the lookahead
span an axis-aligned box; only pairs whose boxes come within the widest
separation of each other can lose it, and only pairs the airspace rules let
conflict are kept. A k-d tree over the box centres finds those pairs without
comparing all N² of them. Narrow phase: every sample of one aircraft against
every sample of the other at every second, vectorised over pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from utm_predict.airspace import AirspaceRules, AirspaceState

# Elements of one (pairs × S × S × seconds) block: bounds the narrow phase's memory (~100 MB peak).
CHUNK_ELEMENTS = 1_000_000


@dataclass(frozen=True)
class Conflict:
    """A pair predicted to lose separation within the lookahead.

    first_loss_s:     sorted first second of loss (1 … lookahead) of every sample pair that
                      loses separation; all 0.0 for a loss of separation now.
    sample_pairs:     S_a × S_b, the sample pairs compared.
    min_horizontal_m, min_vertical_m: the distances at the closest approach, the
                      smallest max(h/H, v/V) over all sample pairs and seconds.
    """

    aircraft: tuple[str, str]  # sorted
    first_loss_s: tuple[float, ...]
    sample_pairs: int
    min_horizontal_m: float
    min_vertical_m: float
    current_los: bool

    def probability_within(self, horizon_s: float) -> float:
        """Share of sample pairs whose first loss of separation comes within `horizon_s`; 1.0 now."""
        if self.current_los:
            return 1.0
        return float(np.searchsorted(self.first_loss_s, horizon_s, side="right")) / self.sample_pairs

    @property
    def probability(self) -> float:
        """Share of sample pairs losing separation anywhere within the lookahead."""
        return 1.0 if self.current_los else len(self.first_loss_s) / self.sample_pairs

    @property
    def time_to_los_s(self) -> float:
        """Median first-loss second over the sample pairs that lose separation; 0.0 now."""
        return float(np.median(self.first_loss_s))

    @property
    def earliest_time_to_los_s(self) -> float:
        return self.first_loss_s[0]


class ConflictDetector:
    def __init__(self, rules: AirspaceRules, lookahead_s: float) -> None:
        self.rules = rules
        self.lookahead_steps = int(lookahead_s)  # whole seconds of the 1 Hz samples
        if self.lookahead_steps < 1:
            raise ValueError("lookahead_s must be at least 1 s")
        self.last_candidate_pairs = 0  # pairs that passed the broad phase in the last detect()

    def detect(self, ids: list[str], now_positions: np.ndarray, samples: np.ndarray, state: AirspaceState,
               exempt: np.ndarray | None = None) -> list[Conflict]:
        """Conflicts sorted by pair.

        ids: A aircraft ids; now_positions: (A, 3) m ENU; samples: (A, S, ≥lookahead, 3)
        m ENU at t+1, t+2, … s; state: the aircraft's airspace facts (who is on the ground, manned);
        exempt: (P, 2) index pairs never to compare (two tracks that may be one aircraft).
        """
        now = np.asarray(now_positions, dtype=float)
        samples = np.asarray(samples, dtype=float)
        a = len(ids)
        if now.shape != (a, 3) or len(state) != a or samples.ndim != 4 or samples.shape[0] != a \
                or samples.shape[3] != 3 or samples.shape[2] < self.lookahead_steps:
            raise ValueError(f"detect: expected ids A, now (A, 3), samples (A, S, >={self.lookahead_steps}, 3), "
                             f"state of A aircraft; got {a}, {now.shape}, {samples.shape}, {len(state)}")
        future = samples[:, :, :self.lookahead_steps]
        first, second = self._candidates(now, future, state, exempt)
        self.last_candidate_pairs = len(first)
        conflicts = []
        s = future.shape[1]
        pairs_per_chunk = max(1, CHUNK_ELEMENTS // (s * s * future.shape[2]))
        for start in range(0, len(first), pairs_per_chunk):
            i, j = first[start:start + pairs_per_chunk], second[start:start + pairs_per_chunk]
            h_sep, v_sep = self.rules.minima(state, i, j)
            losing, first_loss, min_h, min_v, current = self._narrow(now[i], now[j], future[i], future[j],
                                                                      h_sep, v_sep)
            for n, k in enumerate(losing):
                conflicts.append(Conflict(tuple(sorted((ids[i[k]], ids[j[k]]))), first_loss[n], s * s,
                                          float(min_h[n]), float(min_v[n]), bool(current[n])))
        conflicts.sort(key=lambda c: c.aircraft)
        return conflicts

    def _candidates(self, now: np.ndarray, future: np.ndarray, state: AirspaceState,
                    exempt: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Index pairs (i < j) whose boxes come within the widest separation and that may conflict."""
        empty = np.zeros(0, dtype=np.int64)
        if len(now) < 2:
            return empty, empty
        widest = self.rules.widest
        # Per coordinate: reducing over a trailing axis of 3 is several times slower.
        flat = [future[..., k].reshape(len(now), -1) for k in range(3)]
        low = np.minimum(now, np.column_stack([f.min(axis=1) for f in flat]))
        high = np.maximum(now, np.column_stack([f.max(axis=1) for f in flat]))
        # Scale up so the vertical separation measures the same as the horizontal one:
        # one query radius then serves all three axes.
        scale = np.array([1.0, 1.0, widest.horizontal_m / widest.vertical_m])
        centre = (low + high) / 2 * scale
        half = (high - low) / 2 * scale
        radius = 2 * half.max() + widest.horizontal_m
        pairs = cKDTree(centre).query_pairs(radius, p=np.inf, output_type="ndarray")
        if len(pairs) == 0:
            return empty, empty
        i, j = pairs.min(axis=1), pairs.max(axis=1)
        keep = np.all(np.abs(centre[i] - centre[j]) <= half[i] + half[j] + widest.horizontal_m, axis=1)
        keep &= self.rules.may_conflict(state, i, j)
        if exempt is not None and len(exempt):
            n = len(now)
            keep &= ~np.isin(i * n + j, exempt.min(axis=1) * n + exempt.max(axis=1))
        order = np.lexsort((j[keep], i[keep]))  # repeatable order, whatever the tree returns
        return i[keep][order], j[keep][order]

    def _narrow(self, now_a, now_b, future_a, future_b, h_sep, v_sep):
        """The pairs that lose separation: their indices, each one's sorted first-loss seconds,
        distances at the closest approach and whether separation is lost now."""
        h_sep2, v_sep2 = h_sep**2, v_sep**2  # (P,)
        gap_now = now_a - now_b  # (P, 3)
        h2_now = gap_now[:, 0] ** 2 + gap_now[:, 1] ** 2
        v2_now = gap_now[:, 2] ** 2
        current = (h2_now < h_sep2) & (v2_now < v_sep2)

        # Coordinate-major copies, so each squared gap (P, Sa, Sb, T) is built from contiguous rows.
        a, b = np.moveaxis(future_a, -1, 0).copy(), np.moveaxis(future_b, -1, 0).copy()

        def squared_gap(axis):
            d = a[axis][:, :, None] - b[axis][:, None]
            return np.multiply(d, d, out=d)

        h2 = squared_gap(0)
        h2 += squared_gap(1)
        v2 = squared_gap(2)
        los = (h2 < h_sep2[:, None, None, None]) & (v2 < v_sep2[:, None, None, None])
        lost = los.any(axis=-1)  # (P, Sa, Sb)
        losing = np.flatnonzero(current | lost.any(axis=(1, 2)))
        current, lost, los = current[losing], lost[losing], los[losing]
        n = len(losing)
        # First second of loss of every sample pair, inf where it never loses separation.
        first_second = np.where(lost, los.argmax(axis=-1) + 1, np.inf).reshape(n, lost.shape[1] * lost.shape[2])
        first_loss = [(0.0,) * first_second.shape[1] if now_lost else tuple(np.sort(row[np.isfinite(row)]).tolist())
                      for row, now_lost in zip(first_second, current.tolist())]
        if n == 0:
            nothing = np.zeros(0)
            return losing, first_loss, nothing, nothing, current
        h2, v2 = h2[losing].reshape(n, -1), v2[losing].reshape(n, -1)
        h_sep2, v_sep2 = h_sep2[losing], v_sep2[losing]
        severity = np.maximum(h2 / h_sep2[:, None], v2 / v_sep2[:, None])  # max(h/H, v/V), squared
        closest = severity.argmin(axis=1)
        rows = np.arange(n)
        h2_now, v2_now = h2_now[losing], v2_now[losing]
        later = severity[rows, closest] < np.maximum(h2_now / h_sep2, v2_now / v_sep2)
        min_h = np.sqrt(np.where(later, h2[rows, closest], h2_now))
        min_v = np.sqrt(np.where(later, v2[rows, closest], v2_now))
        return losing, first_loss, min_h, min_v, current
