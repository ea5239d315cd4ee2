"""Fit predictors on TrajAir train splits and write their checkpoints.

`train(name, ...)` calls the trainer named in the predictor's registry entry
(`predict.registry`); each trainer takes (data_dir, subsets, split, out,
stride, seed, options) and returns the checkpoint path. `split` is "train",
or "fit" (train less its validation part) for a model that settings are
chosen with on the validation part.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

from utm_predict.offline.trajair import SUBSETS, Windows, concatenate, load_windows
from utm_predict.predict import registry

log = logging.getLogger(__name__)

def train(predictor: str, data_dir: str, subsets: list[str], out: str, stride: int | None = None, seed: int = 0,
          options: dict[str, Any] | None = None, split: str = "train") -> Path:
    """Fit `predictor` on the train splits (or their fit parts) of `subsets`, pooled, and save a
    checkpoint at `out`."""
    if split not in ("train", "fit"):
        raise ValueError(f"a predictor is trained on train or fit, not {split!r}")
    trainer = registry.trainer_of(predictor)
    unknown = [s for s in subsets if s not in SUBSETS]
    if unknown or not subsets:
        raise ValueError(f"unknown TrajAir subset(s) {unknown or subsets}; expected some of {', '.join(SUBSETS)}")
    # Training is a command of its own: show its progress records unless logging was set quieter on purpose.
    package_log = logging.getLogger("utm_predict")
    if package_log.getEffectiveLevel() > logging.INFO:
        package_log.setLevel(logging.INFO)
    return trainer(data_dir, list(subsets), split, out, stride, seed, dict(options or {}))


def train_windows(data_dir: str, subsets: list[str], stride: int, split: str = "train") -> Windows:
    """The `split` windows of several subsets as one set, scenes kept apart."""
    parts = [load_windows(data_dir, s, split, stride) for s in subsets]
    for subset, part in zip(subsets, parts):
        log.info("%s/%s: %d windows at stride %d", subset, split, len(part), stride)
    return concatenate(parts)


def settings_from_options(settings_type: type, options: dict[str, Any]):
    """A settings dataclass from --option KEY=VALUE pairs, with clear errors for unknown keys and bad types."""
    fields = {f.name: f for f in dataclasses.fields(settings_type)}
    unknown = sorted(set(options) - set(fields))
    if unknown:
        raise ValueError(f"unknown option(s) {', '.join(unknown)}; expected {', '.join(fields)}")
    defaults = settings_type()
    values = {}
    for key, value in options.items():
        default = getattr(defaults, key)
        if value is not None and default is not None and not isinstance(default, (bool, str)):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"option {key} must be a number, got {value!r}")
            if isinstance(default, int) and value != int(value):
                raise ValueError(f"option {key} must be a whole number, got {value!r}")
            value = type(default)(value)
        values[key] = value
    return settings_type(**values)


def train_gmr(data_dir: str, subsets: list[str], split: str, out: str, stride: int | None, seed: int,
              options: dict[str, Any]) -> Path:
    from utm_predict.predict.gmr import GMRPredictor, GMRSettings

    settings = settings_from_options(GMRSettings, options)
    stride = stride or 10
    windows = train_windows(data_dir, subsets, stride, split)
    data = {"subsets": subsets, "split": split, "stride": stride, "data_dir": str(data_dir)}
    log.info("fitting gmr: %s", settings)
    predictor, report = GMRPredictor.fit(windows, settings, seed=seed, data=data)
    log.info("EM %s after %d iterations in %.1f s, mean log-likelihood %.3f",
             "converged" if report.converged else "stopped", report.iterations, report.seconds,
             report.mean_log_likelihood)
    path = Path(out)
    predictor.save(path)
    log.info("wrote %s (%.2f MB)", path, path.stat().st_size / 1e6)
    return path


def train_gmrnet(data_dir: str, subsets: list[str], split: str, out: str, stride: int | None, seed: int,
                 options: dict[str, Any]) -> Path:
    """Guide network (also TrajAir10), TrajAir1 network, then the GMR-net mixture, in one checkpoint."""
    from utm_predict.offline import guide_training

    settings = settings_from_options(guide_training.GMRNetTrainingOptions, options)
    stride = stride or 10
    windows = train_windows(data_dir, subsets, stride, split)
    data = {"subsets": subsets, "split": split, "stride": stride, "data_dir": str(data_dir)}
    return guide_training.train_gmrnet(windows, out, settings, seed, data)
