"""Predictors by name: what the config's `predictor` key and `--predictor` select."""

from __future__ import annotations

from utm_predict.predict.base import Predictor
from utm_predict.predict.cv import ConstantVelocityPredictor


def load_predictor(name: str, checkpoint: str | None = None) -> Predictor:
    """A ready predictor; `checkpoint` None takes the model shipped with the package."""
    if name == "cv":
        return ConstantVelocityPredictor()
    raise ValueError(f"unknown predictor {name!r}")
