"""Predicted loss of separation between aircraft, from each aircraft's future samples.

Two aircraft lose separation at a second when their horizontal distance is
under `separation.horizontal_m` and their vertical distance under
`separation.vertical_m` at that second. Separation is checked on the 1 Hz
grid of the predictions (seconds 0 … lookahead), so the separation volume
should be wider than the distance two aircraft close in one second.

Broad phase: each aircraft's present position and samples over the lookahead
span an axis-aligned box; only pairs whose boxes come within the separation
of each other can lose it. A k-d tree over the box centres finds those pairs
without comparing all N² of them. Narrow phase: every sample of one aircraft
against every sample of the other at every second, vectorised over pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from utm_predict.config import Separation

# Elements of one (pairs × S × S × seconds) block: bounds the narrow phase's memory (~100 MB peak).
CHUNK_ELEMENTS = 1_000_000


@dataclass(frozen=True)
class Conflict:
    """A pair predicted to lose separation within the lookahead.

    probability:      share of sample pairs (S_a × S_b) that lose separation at
                      some second within the lookahead; 1.0 for a current loss.
    time_to_los_s:    earliest second of loss over the losing sample pairs; 0.0 now.
    min_horizontal_m, min_vertical_m: the distances at the closest approach, the
                      smallest max(h/H, v/V) over all sample pairs and seconds.
    """

    aircraft: tuple[str, str]  # sorted
    probability: float
    time_to_los_s: float
    min_horizontal_m: float
    min_vertical_m: float
    current_los: bool


class ConflictDetector:
    def __init__(self, separation: Separation, lookahead_s: float) -> None:
        self.horizontal_m = float(separation.horizontal_m)
        self.vertical_m = float(separation.vertical_m)
        self.lookahead_steps = int(lookahead_s)  # whole seconds of the 1 Hz samples
        if self.lookahead_steps < 1:
            raise ValueError("lookahead_s must be at least 1 s")
        self.last_candidate_pairs = 0  # pairs that passed the broad phase in the last detect()

    def detect(self, ids: list[str], now_positions: np.ndarray, samples: np.ndarray,
               on_ground: np.ndarray, at_field_level: np.ndarray | None = None) -> list[Conflict]:
        """Conflicts sorted by pair.

        ids: A aircraft ids; now_positions: (A, 3) m ENU; samples: (A, S, ≥lookahead, 3)
        m ENU at t+1, t+2, … s; on_ground: (A,) bool (two aircraft on the ground never conflict).
        at_field_level: (A,) bool, default on_ground: an aircraft on the ground and one at field
        level (a take-off or landing roll past a holding aircraft) are runway traffic, which
        airborne separation does not govern, so they are not a conflict either.
        """
        now = np.asarray(now_positions, dtype=float)
        samples = np.asarray(samples, dtype=float)
        on_ground = np.asarray(on_ground, dtype=bool)
        at_field_level = on_ground if at_field_level is None else np.asarray(at_field_level, dtype=bool) | on_ground
        a = len(ids)
        if now.shape != (a, 3) or on_ground.shape != (a,) or at_field_level.shape != (a,) or samples.ndim != 4 or samples.shape[0] != a \
                or samples.shape[3] != 3 or samples.shape[2] < self.lookahead_steps:
            raise ValueError(f"detect: expected ids A, now (A, 3), samples (A, S, >={self.lookahead_steps}, 3), "
                             f"on_ground (A,); got {a}, {now.shape}, {samples.shape}, {on_ground.shape}")
        future = samples[:, :, :self.lookahead_steps]
        first, second = self._candidates(now, future, on_ground, at_field_level)
        self.last_candidate_pairs = len(first)
        conflicts = []
        pairs_per_chunk = max(1, CHUNK_ELEMENTS // (future.shape[1] ** 2 * future.shape[2]))
        for start in range(0, len(first), pairs_per_chunk):
            i, j = first[start:start + pairs_per_chunk], second[start:start + pairs_per_chunk]
            losing, probability, time_to_los, min_h, min_v, current = self._narrow(now[i], now[j], future[i], future[j])
            for n, k in enumerate(losing):
                conflicts.append(Conflict(tuple(sorted((ids[i[k]], ids[j[k]]))), float(probability[n]),
                                          float(time_to_los[n]), float(min_h[n]), float(min_v[n]), bool(current[n])))
        conflicts.sort(key=lambda c: c.aircraft)
        return conflicts

    def _candidates(self, now: np.ndarray, future: np.ndarray, on_ground: np.ndarray,
                    at_field_level: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index pairs (i < j) whose boxes come within the separation, not runway traffic."""
        empty = np.zeros(0, dtype=np.int64)
        if len(now) < 2:
            return empty, empty
        # Per coordinate: reducing over a trailing axis of 3 is several times slower.
        flat = [future[..., k].reshape(len(now), -1) for k in range(3)]
        low = np.minimum(now, np.column_stack([f.min(axis=1) for f in flat]))
        high = np.maximum(now, np.column_stack([f.max(axis=1) for f in flat]))
        # Scale up so the vertical separation measures the same as the horizontal one:
        # one query radius then serves all three axes.
        scale = np.array([1.0, 1.0, self.horizontal_m / self.vertical_m])
        centre = (low + high) / 2 * scale
        half = (high - low) / 2 * scale
        radius = 2 * half.max() + self.horizontal_m
        pairs = cKDTree(centre).query_pairs(radius, p=np.inf, output_type="ndarray")
        if len(pairs) == 0:
            return empty, empty
        i, j = pairs[:, 0], pairs[:, 1]
        near = np.all(np.abs(centre[i] - centre[j]) <= half[i] + half[j] + self.horizontal_m, axis=1)
        runway = (on_ground[i] & at_field_level[j]) | (at_field_level[i] & on_ground[j])
        keep = near & ~runway
        order = np.lexsort((j[keep], i[keep]))  # repeatable order, whatever the tree returns
        return i[keep][order], j[keep][order]

    def _narrow(self, now_a, now_b, future_a, future_b):
        """The pairs that lose separation: their indices, probability, time to LoS,
        distances at the closest approach and whether separation is lost now."""
        h_sep2, v_sep2 = self.horizontal_m**2, self.vertical_m**2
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
        los = (h2 < h_sep2) & (v2 < v_sep2)
        lost = los.any(axis=-1)  # (P, Sa, Sb)
        losing = np.flatnonzero(current | lost.any(axis=(1, 2)))
        current, lost, los = current[losing], lost[losing], los[losing]
        probability = np.where(current, 1.0, lost.mean(axis=(1, 2)))
        first_second = np.where(lost, los.argmax(axis=-1) + 1, np.inf).min(axis=(1, 2))
        time_to_los = np.where(current, 0.0, first_second)

        n = len(losing)
        if n == 0:
            return losing, probability, time_to_los, time_to_los, time_to_los, current
        h2, v2 = h2[losing].reshape(n, -1), v2[losing].reshape(n, -1)
        severity = np.maximum(h2 * (1 / h_sep2), v2 * (1 / v_sep2))  # max(h/H, v/V), squared
        closest = severity.argmin(axis=1)
        rows = np.arange(n)
        h2_now, v2_now = h2_now[losing], v2_now[losing]
        later = severity[rows, closest] < np.maximum(h2_now / h_sep2, v2_now / v_sep2)
        min_h = np.sqrt(np.where(later, h2[rows, closest], h2_now))
        min_v = np.sqrt(np.where(later, v2[rows, closest], v2_now))
        return losing, probability, time_to_los, min_h, min_v, current
