"""Fit predictors on TrajAir train splits or recorded traffic and write their checkpoints.

`train(name, ...)` (TrajAir text files) and `train_on_tlogs(name, ...)`
(recorded traffic) build the windows and call the trainer named in the
predictor's registry entry (`predict.registry`); each trainer takes (windows,
data description, model card, out, seed, options, init_from) and returns the
checkpoint path. `split` is "train", or "fit" (train less its validation
part) for a model that settings are chosen with on the validation part.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

import numpy as np

from utm_predict import geo
from utm_predict.config import Config
from utm_predict.offline import recorded
from utm_predict.offline.trajair import SUBSETS, Windows, concatenate, load_windows
from utm_predict.predict import registry
from utm_predict.predict.domain import TRAJAIR_KBTP, TRAJAIR_KBTP_CARD, ModelCard, ModelDomain

log = logging.getLogger(__name__)

DEFAULT_STRIDE = 10  # the benchmark's window stride
# A model learns the traffic the shipped ones were trained on: manned aircraft (UAVs, rotorcraft
# and the like are predicted by cv, `predict.domain`). Recorded traffic of these classes is read; a
# model's card names those of them its windows held.
MODEL_CLASSES = TRAJAIR_KBTP.classes
# Windows needed per mixture component: a component fitted to one or two windows has no spread of its
# own (its covariance is reg_covar alone) and EM "converges" on such a mixture at once (issue 20). Five a
# component leaves each a handful; reg_covar, not the window count, keeps the full covariances invertible
# whatever the dimension of the fitted vector, so the minimum scales with the components only.
WINDOWS_PER_COMPONENT = 5


def train(predictor: str, data_dir: str, subsets: list[str], out: str, stride: int | None = None, seed: int = 0,
          options: dict[str, Any] | None = None, split: str = "train", init_from: str | None = None) -> Path:
    """Fit `predictor` on the TrajAir train splits (or their fit parts) of `subsets`, pooled, and
    save a checkpoint at `out`. TrajAir's frame is KBTP runway 08: the model's card says so."""
    if split not in ("train", "fit"):
        raise ValueError(f"a predictor is trained on train or fit, not {split!r}")
    trainer = registry.trainer_of(predictor)
    settings = fit_settings(predictor, options or {})  # a wrong --option is refused before any data is read
    unknown = [s for s in subsets if s not in SUBSETS]
    if unknown or not subsets:
        raise ValueError(f"unknown TrajAir subset(s) {unknown or subsets}; expected some of {', '.join(SUBSETS)}")
    _show_progress()
    stride = stride or DEFAULT_STRIDE
    windows = train_windows(data_dir, subsets, stride, split)
    _require_windows(len(windows), settings, f"the TrajAir {split} windows of {', '.join(subsets)} are {len(windows)}",
                     "train on more subsets")
    data = {"source": "TrajAir", "subsets": list(subsets), "split": split, "stride": stride}
    return trainer(windows, data, TRAJAIR_KBTP_CARD, out, seed, dict(options or {}), init_from)


def train_on_tlogs(predictor: str, tlogs: list[str], cfg: Config, out: str, stride: int | None = None, seed: int = 0,
                   options: dict[str, Any] | None = None, init_from: str | None = None) -> Path:
    """Fit `predictor` on recorded traffic (`recorded.load_tlog_windows`) at the site of `cfg`'s
    reference; the checkpoint's card records that site and the domain the traffic covered."""
    trainer = registry.trainer_of(predictor)
    settings = fit_settings(predictor, options or {})  # a wrong --option is refused before any data is read
    _show_progress()
    stride = stride or DEFAULT_STRIDE
    paths = recorded.tlog_paths(tlogs)
    windows, traffic = recorded.load_tlog_windows(paths, cfg, MODEL_CLASSES, stride)
    _require_windows(len(windows), settings,
                     f"the recordings hold {len(windows)} prediction windows ({traffic.hours:.1f} h of traffic, "
                     f"{traffic.aircraft} aircraft of the classes {', '.join(sorted(c.value for c in MODEL_CLASSES))})",
                     "record more traffic")
    card = recorded_card(cfg, windows, traffic)
    data = {"source": "tlogs", "tlogs": [p.name for p in paths], "hours": round(traffic.hours, 2),
            "aircraft": traffic.aircraft, "messages": traffic.messages, "stride": stride}
    log.info("%d windows from %.1f h of recorded traffic; model domain %s", len(windows), traffic.hours,
             card.domain.describe())
    return trainer(windows, data, card, out, seed, dict(options or {}), init_from)


def recorded_card(cfg: Config, windows: Windows, traffic: recorded.RecordedTraffic) -> ModelCard:
    """The card of a model fitted on `windows` of recorded traffic: the site of `cfg`'s reference, the
    cylinder the windows cover and the classes their aircraft were tracked as (not all that were read)."""
    return ModelCard(geo.Site.from_reference(cfg.reference),
                     ModelDomain.covering(np.concatenate([windows.past, windows.future], axis=1),
                                          traffic.classes_of(windows.aircraft)))


def min_windows(settings) -> int:
    """Training windows that a fit with these settings needs (`WINDOWS_PER_COMPONENT`)."""
    return WINDOWS_PER_COMPONENT * settings.components


def _require_windows(count: int, settings, held: str, more: str) -> None:
    needed = min_windows(settings)
    if count < needed:
        fewer = count // WINDOWS_PER_COMPONENT
        raise ValueError(f"{held}; {needed} are needed for components={settings.components} "
                         f"({WINDOWS_PER_COMPONENT} a component): {more}"
                         + (f", or fit fewer components: --option components={fewer}" if fewer >= 1 else ""))


def _show_progress() -> None:
    # Training is a command of its own: show its progress records unless logging was set quieter on purpose.
    package_log = logging.getLogger("utm_predict")
    if package_log.getEffectiveLevel() > logging.INFO:
        package_log.setLevel(logging.INFO)


def train_windows(data_dir: str, subsets: list[str], stride: int, split: str = "train") -> Windows:
    """The `split` windows of several subsets as one set, scenes kept apart."""
    parts = [load_windows(data_dir, s, split, stride) for s in subsets]
    for subset, part in zip(subsets, parts):
        log.info("%s/%s: %d windows at stride %d", subset, split, len(part), stride)
    return concatenate(parts)


def fit_settings(predictor: str, options: dict[str, Any]):
    """`predictor`'s fit settings (`registry.settings_of`) from --option KEY=VALUE pairs, with clear
    errors for unknown keys and bad types."""
    settings_type = registry.settings_of(predictor)
    fields = {f.name: f for f in dataclasses.fields(settings_type)}
    unknown = sorted(set(options) - set(fields))
    if unknown:
        raise ValueError(f"unknown --option {', '.join(unknown)} for {predictor}; expected {', '.join(fields)}")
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


def train_gmr(windows: Windows, data: dict[str, Any], card: ModelCard, out: str, seed: int,
              options: dict[str, Any], init_from: str | None) -> Path:
    from utm_predict.predict.gmr import GMRPredictor

    if init_from is not None:
        raise ValueError("--init-from starts a guide network from another model: it is for gmrnet, not gmr")
    settings = fit_settings("gmr", options)
    log.info("fitting gmr: %s", settings)
    predictor, report = GMRPredictor.fit(windows, settings, seed=seed, data=data, card=card)
    log.info("EM %s after %d iterations in %.1f s, mean log-likelihood %.3f",
             "converged" if report.converged else "stopped", report.iterations, report.seconds,
             report.mean_log_likelihood)
    path = Path(out)
    predictor.save(path)
    log.info("wrote %s (%.2f MB)", path, path.stat().st_size / 1e6)
    return path


def train_gmrnet(windows: Windows, data: dict[str, Any], card: ModelCard, out: str, seed: int,
                 options: dict[str, Any], init_from: str | None) -> Path:
    """Guide network (also TrajAir10), TrajAir1 network, then the GMR-net mixture, in one checkpoint."""
    from utm_predict.offline import guide_training

    settings = fit_settings("gmrnet", options)
    return guide_training.train_gmrnet(windows, out, settings, seed, data, card, init_from)
