"""Constant-velocity baseline: the straight line through the last past points."""

from __future__ import annotations

import numpy as np

from utm_predict.predict.base import FUTURE_STEPS, PastBatch


class ConstantVelocityPredictor:
    """Velocity from the last `velocity_window_s` seconds of past, held for 120 s.

    A window of one second is the classic last-step extrapolation; a longer
    one averages out ADS-B position jitter.
    """

    name = "cv"
    stochastic = False

    def __init__(self, velocity_window_s: int = 1) -> None:
        if not 1 <= velocity_window_s <= 10:
            raise ValueError("velocity_window_s must be 1 … 10")
        self.velocity_window_s = velocity_window_s

    def predict(self, batch: PastBatch, n_samples: int, rng: np.random.Generator | None = None) -> np.ndarray:
        p = batch.positions
        w = self.velocity_window_s
        velocity = (p[:, -1] - p[:, -1 - w]) / w  # (A, 3) per second
        steps = np.arange(1, FUTURE_STEPS + 1, dtype=float)
        future = p[:, -1, None, :] + steps[None, :, None] * velocity[:, None, :]
        return np.broadcast_to(future[:, None], (len(p), n_samples, FUTURE_STEPS, 3)).copy()
