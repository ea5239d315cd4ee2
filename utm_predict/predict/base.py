"""The predictor slot: a batch of aircraft pasts in, future samples out.

Every predictor works in the model frame (km runway frame, z = pressure
altitude in km; see `utm_predict.geo`). The daemon converts its ENU tracks at
the edge; evaluation feeds TrajAir windows directly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

PAST_STEPS = 11  # 11 s of past at 1 Hz, the last one is "now"
FUTURE_STEPS = 120  # t+1 … t+120 s at 1 Hz


@dataclass(frozen=True)
class PastBatch:
    """The input of one prediction call.

    positions: (A, 11, 3) km, model frame, 1 Hz, positions[:, -1] is now.
    wind:      (A, 11, 2) m/s, head- and cross-wind along the model axes.
    scene:     (A,) int, aircraft with the same value fly at the same time and
               are each other's neighbours (graph attention in GMR-net).
    """

    positions: np.ndarray
    wind: np.ndarray
    scene: np.ndarray

    def __post_init__(self) -> None:
        a = self.positions.shape[0]
        if self.positions.shape != (a, PAST_STEPS, 3):
            raise ValueError(f"positions must be (A, {PAST_STEPS}, 3), got {self.positions.shape}")
        if self.wind.shape != (a, PAST_STEPS, 2):
            raise ValueError(f"wind must be (A, {PAST_STEPS}, 2), got {self.wind.shape}")
        if self.scene.shape != (a,):
            raise ValueError(f"scene must be (A,), got {self.scene.shape}")

    def __len__(self) -> int:
        return self.positions.shape[0]

    def take(self, rows: np.ndarray) -> "PastBatch":
        """The batch of these rows (indices or a mask)."""
        return PastBatch(self.positions[rows], self.wind[rows], self.scene[rows])

    @classmethod
    def single_scene(cls, positions: np.ndarray, wind: np.ndarray | None = None) -> "PastBatch":
        """All aircraft in one scene; calm wind unless given."""
        positions = np.asarray(positions, dtype=float)
        a = positions.shape[0]
        if wind is None:
            wind = np.zeros((a, PAST_STEPS, 2))
        return cls(positions, np.asarray(wind, dtype=float), np.zeros(a, dtype=np.int64))


@dataclass(frozen=True)
class Windows:
    """What a predictor is fitted and scored on: prediction windows, grouped into scenes.

    past:    (N, 11, 3) km, runway frame, past[:, -1] is the present.
    future:  (N, 120, 3) km, t+1 … t+120 s.
    wind:    (N, 11, 2) m/s over the past frames.
    scene:   (N,) int; windows with the same value share one (file group, start
             frame) and are each other's neighbours. Sorted ascending.
    aircraft:(N,) int ICAO address.
    start_frame: (N,) int frame of past[:, 0].
    """

    past: np.ndarray
    future: np.ndarray
    wind: np.ndarray
    scene: np.ndarray
    aircraft: np.ndarray
    start_frame: np.ndarray

    def __len__(self) -> int:
        return self.past.shape[0]

    def batch(self, index: np.ndarray | slice = slice(None)) -> PastBatch:
        return PastBatch(self.past[index], self.wind[index], self.scene[index])

    def subset(self, index: np.ndarray) -> "Windows":
        return Windows(*(getattr(self, f)[index] for f in
                         ("past", "future", "wind", "scene", "aircraft", "start_frame")))


@runtime_checkable
class Predictor(Protocol):
    """predict(batch, n_samples, rng) → (A, n_samples, 120, 3) km, model frame, t+1 … t+120 s."""

    name: str
    stochastic: bool  # False: every sample is the same, callers may ask for one

    def predict(self, batch: PastBatch, n_samples: int, rng: np.random.Generator) -> np.ndarray: ...


@runtime_checkable
class SceneModel(Protocol):
    """A predictor whose aircraft attend to their scene's other members (GMR-net, TrajAirNet).

    Each aircraft's part of the model that sees nothing of its scene, `own_features`, can be
    kept and served for it later, so that a scene member predicted afresh attends to members
    whose last prediction still stands without recomputing theirs. `predict(batch)` is
    `predict_members(batch, own_features(batch), all rows)`.
    """

    def own_features(self, batch: PastBatch) -> np.ndarray:
        """(A, F) float32: each aircraft's features from its own past and wind."""
        ...

    def predict_members(self, batch: PastBatch, own: np.ndarray, wanted: np.ndarray, n_samples: int,
                        rng: np.random.Generator) -> np.ndarray:
        """(W, n_samples, 120, 3) km for the W rows `wanted` (A,) marks, each attending to its scene's
        members in `batch` through their features `own` (A, F), made now or earlier."""
        ...


def straight_between(points: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Points evenly spaced over the horizon, on the 1 Hz grid: (A, S, P, 3) at t+k, t+2k …
    t+120 s (k = 120 / P) and the (A, 3) present → (A, S, 120, 3), straight lines from the
    present to the first point and between the points."""
    step = FUTURE_STEPS // points.shape[2]
    t = np.arange(1, FUTURE_STEPS + 1)
    left = (t - 1) // step  # knot before t; knot 0 is the present, knot k is t + k step
    frac = (t - left * step) / step
    weights = np.zeros((FUTURE_STEPS, points.shape[2] + 1))
    weights[np.arange(FUTURE_STEPS), left] = 1 - frac
    weights[np.arange(FUTURE_STEPS), left + 1] = frac
    knots = np.concatenate([np.broadcast_to(present[:, None, None], (*points.shape[:2], 1, 3)), points], axis=2)
    return np.einsum("tk,askc->astc", weights, knots)
