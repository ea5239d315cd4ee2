"""Trajectory predictors behind one interface (see `base.Predictor`)."""

from utm_predict.predict.base import FUTURE_STEPS, PAST_STEPS, PastBatch, Predictor

__all__ = ["FUTURE_STEPS", "PAST_STEPS", "PastBatch", "Predictor"]
