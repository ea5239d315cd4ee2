"""TrajAir dataset loading: files → 1 Hz runs → scenes → 131-frame windows."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from utm_predict.predict.base import FUTURE_STEPS, PAST_STEPS, PastBatch


@dataclass(frozen=True)
class Windows:
    """Prediction windows of one split, grouped into scenes.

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
