"""Predicted loss of separation between aircraft, from each aircraft's future samples.

Two aircraft lose separation at a second when their horizontal distance is
under the horizontal minimum and their vertical distance under the vertical
minimum of their class pair (`airspace.AirspaceRules.minima`) at that second.
Separation is checked on the 1 Hz grid of the predictions (seconds 0 …
lookahead), so the separation volume should be wider than the distance two
aircraft close in one second.

Each of the S_a x S_b sample pairs of two aircraft has a first second of loss
(or none); a `ConflictSet` keeps them all, as one array over a cycle's pairs, so that
each alert level judges the share of sample pairs losing separation within its own horizon.

Broad phase: each aircraft's present position and samples over the lookahead
span an axis-aligned box; only pairs whose boxes come within the widest
separation of each other can lose it, and only pairs the airspace rules let
conflict are kept. A compiled sweep along x over the boxes
(`conflict_kernels`) finds those pairs without comparing all N² of them. Narrow phase: every sample of one aircraft against
every sample of the other at every second, compiled and pruned exactly by
the boxes of short spans of seconds.
"""

from __future__ import annotations

import bisect
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from utm_predict.airspace import AirspaceRules, AirspaceState
from utm_predict.config import Separation
from utm_predict.core import AircraftId

# Elements of one (pairs × S × S) block of first-loss seconds: bounds the narrow phase's memory.
CHUNK_ELEMENTS = 1_000_000
# Seconds of one time chunk of the narrow phase's pruning.
CHUNK_S = 10


@dataclass(frozen=True)
class Conflict:
    """One pair of a `ConflictSet`, as a record: what an alert event reports of it.

    first_loss_s:     sorted first second of loss (1 … lookahead) of every sample pair that
                      loses separation; all 0.0 for a loss of separation now.
    sample_pairs:     S_a × S_b, the sample pairs compared.
    min_horizontal_m, min_vertical_m: the distances at the closest approach, the
                      smallest max(h/H, v/V) over all sample pairs and seconds.
    uas_minima:       judged on `separation_uas` (neither aircraft manned), so alerted with
                      the UAS alert levels.
    """

    aircraft: tuple[AircraftId, AircraftId]  # sorted
    first_loss_s: tuple[float, ...]
    sample_pairs: int
    min_horizontal_m: float
    min_vertical_m: float
    current_los: bool
    uas_minima: bool

    def probability_within(self, horizon_s: float) -> float:
        """Share of sample pairs whose first loss of separation comes within `horizon_s`; 1.0 now."""
        if self.current_los:
            return 1.0
        # bisect on the sorted tuple: an array made per call costs more than the search.
        return bisect.bisect_right(self.first_loss_s, horizon_s) / self.sample_pairs

    @property
    def probability(self) -> float:
        """Share of sample pairs losing separation anywhere within the lookahead."""
        return 1.0 if self.current_los else len(self.first_loss_s) / self.sample_pairs

    @property
    def time_to_los_s(self) -> float:
        """Median first-loss second over the sample pairs that lose separation; 0.0 now."""
        losses, n = self.first_loss_s, len(self.first_loss_s)  # sorted
        return float(losses[n // 2] if n % 2 else (losses[n // 2 - 1] + losses[n // 2]) / 2)

    @property
    def earliest_time_to_los_s(self) -> float:
        return self.first_loss_s[0]


@dataclass(frozen=True, kw_only=True, eq=False)
class ConflictSet:
    """One cycle's conflicts, as arrays over its L pairs, sorted by pair.

    ids:              the cycle's aircraft, sorted; `first[n]`, `second[n]` index the two
                      aircraft of pair n (first < second, so the pair reads sorted).
    first_loss_s:     (L, S_a·S_b) the first second of loss of each sample pair, sorted along
                      each row, inf for a sample pair that never loses separation; all 0.0 for
                      a loss of separation now. Every row has at least one finite second.
    min_horizontal_m, min_vertical_m: (L,) the distances at the closest approach.
    current_los:      (L,) separation is lost now.
    uas_minima:       (L,) judged on `separation_uas`, so alerted with the UAS alert levels.

    Indexing or iterating gives `Conflict` records, one Python object per pair: for the few
    pairs an alert event reports, not for a whole cycle.
    """

    ids: tuple[AircraftId, ...]
    first: np.ndarray
    second: np.ndarray
    first_loss_s: np.ndarray
    min_horizontal_m: np.ndarray
    min_vertical_m: np.ndarray
    current_los: np.ndarray
    uas_minima: np.ndarray

    @classmethod
    def of(cls, conflicts: Sequence[Conflict]) -> ConflictSet:
        """The set of these records (each pair once, all of one sample pair count), sorted by pair."""
        if len({c.sample_pairs for c in conflicts}) > 1:
            raise ValueError("the conflicts of one set compare the same number of sample pairs")
        ids = tuple(sorted({a for c in conflicts for a in c.aircraft}))
        index = {a: k for k, a in enumerate(ids)}
        ordered = sorted(conflicts, key=lambda c: c.aircraft)
        # No pairs: one column still, as every set has at least one sample pair.
        first_loss = np.full((len(ordered), ordered[0].sample_pairs if ordered else 1), np.inf)
        for row, c in zip(first_loss, ordered):
            row[:len(c.first_loss_s)] = c.first_loss_s
        return cls(ids=ids, first=np.array([index[c.aircraft[0]] for c in ordered], dtype=np.int64),
                   second=np.array([index[c.aircraft[1]] for c in ordered], dtype=np.int64),
                   first_loss_s=first_loss,
                   min_horizontal_m=np.array([c.min_horizontal_m for c in ordered], dtype=float),
                   min_vertical_m=np.array([c.min_vertical_m for c in ordered], dtype=float),
                   current_los=np.array([c.current_los for c in ordered], dtype=bool),
                   uas_minima=np.array([c.uas_minima for c in ordered], dtype=bool))

    def take(self, rows: np.ndarray) -> ConflictSet:
        """These rows of the set, in this order."""
        return ConflictSet(ids=self.ids, first=self.first[rows], second=self.second[rows],
                           first_loss_s=self.first_loss_s[rows], min_horizontal_m=self.min_horizontal_m[rows],
                           min_vertical_m=self.min_vertical_m[rows], current_los=self.current_los[rows],
                           uas_minima=self.uas_minima[rows])

    def __len__(self) -> int:
        return len(self.first)

    def __getitem__(self, n: int) -> Conflict:
        row = self.first_loss_s[n]
        return Conflict((self.ids[self.first[n]], self.ids[self.second[n]]), tuple(row[np.isfinite(row)].tolist()),
                        self.sample_pairs, float(self.min_horizontal_m[n]), float(self.min_vertical_m[n]),
                        bool(self.current_los[n]), bool(self.uas_minima[n]))

    def __iter__(self) -> Iterator[Conflict]:
        return (self[n] for n in range(len(self)))

    def __eq__(self, other: object) -> bool:
        """The same pairs with the same figures, to the last bit."""
        if not isinstance(other, ConflictSet):
            return NotImplemented
        return [self.ids[k] for k in self.first] == [other.ids[k] for k in other.first] \
            and [self.ids[k] for k in self.second] == [other.ids[k] for k in other.second] \
            and all(np.array_equal(getattr(self, name), getattr(other, name))
                    for name in ("first_loss_s", "min_horizontal_m", "min_vertical_m", "current_los", "uas_minima"))

    __hash__ = None  # arrays: no value hash

    @property
    def sample_pairs(self) -> int:
        return self.first_loss_s.shape[1]

    def probability_within(self, horizon_s: float | np.ndarray) -> np.ndarray:
        """(L,) share of sample pairs whose first loss comes within `horizon_s` (one per pair, or one
        for all); 1.0 now. The count over the row divided by the sample pairs, as `Conflict` divides."""
        within = np.count_nonzero(self.first_loss_s <= np.reshape(horizon_s, (-1, 1)), axis=1)
        return np.where(self.current_los, 1.0, within / self.sample_pairs)

    @property
    def time_to_los_s(self) -> np.ndarray:
        """(L,) median first-loss second over the sample pairs that lose separation; 0.0 now."""
        n = np.count_nonzero(np.isfinite(self.first_loss_s), axis=1)
        rows = np.arange(len(n))
        # For an odd count both middles are one second x, and (x + x) / 2 is x exactly.
        return (self.first_loss_s[rows, (n - 1) // 2] + self.first_loss_s[rows, n // 2]) / 2

    @property
    def earliest_time_to_los_s(self) -> np.ndarray:
        return self.first_loss_s[:, 0]


class ConflictDetector:
    def __init__(self, rules: AirspaceRules, lookahead_s: float) -> None:
        self.rules = rules
        self.lookahead_steps = int(lookahead_s)  # whole seconds of the 1 Hz samples
        if self.lookahead_steps < 1:
            raise ValueError("lookahead_s must be at least 1 s")
        # Rule 4 itself, with marker minima, says which minima a pair is judged on, even where
        # the two volumes are configured alike.
        self._uas_marker = AirspaceRules(Separation(horizontal_m=1.0, vertical_m=1.0),
                                         Separation(horizontal_m=2.0, vertical_m=2.0), rules.ground)
        # Measurements of the last detect(): pairs past the broad phase, seconds in each phase.
        self.last_candidate_pairs = self.last_narrow_checks = 0
        self.last_broad_s = self.last_narrow_s = 0.0

    def detect(self, ids: list[AircraftId], now_positions: np.ndarray, samples: np.ndarray, state: AirspaceState,
               exempt: np.ndarray | None = None) -> ConflictSet:
        """The pairs predicted to lose separation, sorted by pair.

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
        started = time.perf_counter()
        first, second = self._candidates(now, future, state, exempt)
        self.last_candidate_pairs, self.last_narrow_checks = len(first), 0
        self.last_broad_s, started = time.perf_counter() - started, time.perf_counter()
        s = future.shape[1]
        if len(first):
            # Once per cycle, not per pair: each aircraft's seconds in chunks and the boxes around them.
            chunked = _chunked(future)
            sample_low, sample_high = _sample_boxes(future)
            boxes = (sample_low, sample_high, sample_low.min(axis=1), sample_high.max(axis=1))
        pairs_per_chunk = max(1, CHUNK_ELEMENTS // (s * s))
        parts = []  # per chunk of pairs: (i, j, first_loss, min_h, min_v, current, uas) of its losing pairs
        for start in range(0, len(first), pairs_per_chunk):
            i, j = first[start:start + pairs_per_chunk], second[start:start + pairs_per_chunk]
            h_sep, v_sep = self.rules.minima(state, i, j)
            losing, first_loss, min_h, min_v, current = self._narrow(now, chunked, boxes, i, j, h_sep, v_sep)
            uas = self._uas_marker.minima(state, i[losing], j[losing])[0] == 2.0
            parts.append((i[losing], j[losing], first_loss, min_h, min_v, current, uas))
        conflicts = _conflict_set(ids, s * s, parts)
        self.last_narrow_s = time.perf_counter() - started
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
        # one margin then serves all three axes.
        scale = np.array([1.0, 1.0, widest.horizontal_m / widest.vertical_m])
        centre = (low + high) / 2 * scale
        half = (high - low) / 2 * scale
        from utm_predict import conflict_kernels  # Numba loads at the first comparison, not at start-up

        pairs = conflict_kernels.box_pairs(centre, half, widest.horizontal_m, np.argsort(centre[:, 0], kind="stable"))
        if len(pairs) == 0:
            return empty, empty
        i, j = pairs[:, 0], pairs[:, 1]
        keep = self.rules.may_conflict(state, i, j)
        if exempt is not None and len(exempt):
            n = len(now)
            keep &= ~np.isin(i * n + j, exempt.min(axis=1) * n + exempt.max(axis=1))
        order = np.lexsort((j[keep], i[keep]))  # by pair, not in the sweep's order
        return i[keep][order], j[keep][order]

    def _narrow(self, now, chunked, boxes, i, j, h_sep, v_sep):
        """The pairs (i, j) that lose separation: their indices (L,); the first-loss second of
        each of their sample pairs (L, S·S), sorted along each row, inf for a sample pair that
        never loses it and all 0.0 for a pair that has lost it now; the distances at the closest
        approach (L,) and (L,); and whether separation is lost now (L,).

        Compiled (`conflict_kernels.narrow_pairs`), with exact pruning by the boxes of each
        aircraft's and each sample's CHUNK_S-second chunks.
        """
        from utm_predict import conflict_kernels  # Numba loads at the first comparison, not at start-up

        h_sep2, v_sep2 = h_sep**2, v_sep**2  # (P,)
        gap_now = now[i] - now[j]  # (P, 3)
        h2_now = gap_now[:, 0] ** 2 + gap_now[:, 1] ** 2
        v2_now = gap_now[:, 2] ** 2
        current = (h2_now < h_sep2) & (v2_now < v_sep2)
        first, best, h2_min, v2_min, checks = conflict_kernels.narrow_pairs(chunked, *boxes, i, j, h_sep2, v_sep2,
                                                                         self.lookahead_steps)
        self.last_narrow_checks += checks
        losing = np.flatnonzero(current | np.isfinite(first).any(axis=1))
        current, first_loss = current[losing], np.sort(first[losing], axis=1)
        first_loss[current] = 0.0
        best, h2_min, v2_min = best[losing], h2_min[losing], v2_min[losing]
        h2_now, v2_now = h2_now[losing], v2_now[losing]
        later = best < np.maximum(h2_now / h_sep2[losing], v2_now / v_sep2[losing])
        min_h = np.sqrt(np.where(later, h2_min, h2_now))
        min_v = np.sqrt(np.where(later, v2_min, v2_now))
        return losing, first_loss, min_h, min_v, current


def _conflict_set(ids: list[AircraftId], sample_pairs: int, parts: list[tuple]) -> ConflictSet:
    """The narrow phase's losing pairs, chunk by chunk, as one set indexed into the sorted ids."""
    order = sorted(range(len(ids)), key=ids.__getitem__)
    rank = np.empty(len(ids), dtype=np.int64)
    rank[order] = np.arange(len(ids))
    i, j, first_loss, min_h, min_v, current, uas = (np.concatenate(column) for column in zip(*parts)) if parts \
        else (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, sample_pairs)),
              np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool), np.zeros(0, dtype=bool))
    a, b = np.minimum(rank[i], rank[j]), np.maximum(rank[i], rank[j])
    by_pair = np.lexsort((b, a))
    return ConflictSet(ids=tuple(ids[k] for k in order), first=a[by_pair], second=b[by_pair],
                       first_loss_s=first_loss[by_pair], min_horizontal_m=min_h[by_pair],
                       min_vertical_m=min_v[by_pair], current_los=current[by_pair], uas_minima=uas[by_pair])


def _chunked(future: np.ndarray) -> np.ndarray:
    """(A, S, T, 3) → (A, S, chunks, CHUNK_S, 3), the seconds past T NaN (never a loss)."""
    a, s, t, _ = future.shape
    chunks = -(-t // CHUNK_S)
    out = np.full((a, s, chunks * CHUNK_S, 3), np.nan)
    out[:, :, :t] = future
    return out.reshape(a, s, chunks, CHUNK_S, 3)


def _sample_boxes(future: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per aircraft, sample and CHUNK_S-second chunk, the (A, S, chunks, 3) low and high corners."""
    starts = np.arange(0, future.shape[2], CHUNK_S)
    return np.minimum.reduceat(future, starts, axis=2), np.maximum.reduceat(future, starts, axis=2)
