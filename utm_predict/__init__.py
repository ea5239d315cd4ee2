"""utm_predict: conflict alerts from predicted aircraft trajectories around an airfield."""

__version__ = "0.1.0"
