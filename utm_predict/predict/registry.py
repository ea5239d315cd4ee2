"""Predictors by name: what the config's `predictor` key and `--predictor` select.

Each name has one `PredictorEntry`: its loader (taking an optional checkpoint
path, None for the model shipped in `utm_predict/models/`), its output grid,
whether it is a learnt model (whose checkpoint's card says where it may be
trusted), its trainer and the trainer's fit settings. A new predictor adds one
loader and one entry.

This module imports no learnt model: a learnt model's modules (and torch) are
imported only when its loader, trainer or settings class is asked for, so that
help, config errors and a cv-only run start without torch.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from utm_predict.predict.base import FUTURE_STEPS, Predictor
from utm_predict.predict.cv import ConstantVelocityPredictor

if TYPE_CHECKING:
    from utm_predict.predict.domain import ModelCard


GMR_FILE, NETWORK_FILE = "gmr.pt", "gmrnet.pt"  # the checkpoints shipped in utm_predict/models/
SHIPPED = (NETWORK_FILE, GMR_FILE)


def shipped_checkpoint(filename: str) -> Path:
    """Path of a checkpoint shipped with the package (it may not exist)."""
    return Path(str(resources.files("utm_predict") / "models" / filename))


def _checkpoint_path(name: str, checkpoint: str | Path | None, shipped: str) -> Path:
    from utm_predict.predict.checkpoint import CheckpointError

    if checkpoint is not None:
        return Path(checkpoint)
    path = shipped_checkpoint(shipped)
    if not path.is_file():
        raise CheckpointError(f"no {name} model is shipped ({path} missing); "
                              f"train one with `utm-predict train --predictor {name}` and pass its path")
    return path


def _load_cv(checkpoint: str | Path | None) -> Predictor:
    if checkpoint is not None:
        raise ValueError("the cv predictor takes no checkpoint")
    return ConstantVelocityPredictor()


def _load_gmr(checkpoint: str | Path | None) -> Predictor:
    from utm_predict.predict.gmr import GMRPredictor

    return GMRPredictor.load(_checkpoint_path("gmr", checkpoint, GMR_FILE))


def _load_network(name: str) -> Callable[[str | Path | None], Predictor]:
    """GMR-net and both TrajAirNet baselines live in one checkpoint (gmrnet.pt)."""
    def load(checkpoint: str | Path | None) -> Predictor:
        import torch

        from utm_predict.predict import checkpoint as ckpt
        from utm_predict.predict.gmrnet import load_gmrnet, load_trajair

        # One intra-op thread: torch's own pool spins waiting for busy cores (100 aircraft x 5
        # samples on a 2-core machine under load: 28 ms with one thread, 890 ms with two). A large
        # batch uses more cores by splitting its aircraft across threads (`predict.parallel`).
        torch.set_num_threads(1)

        stored = ckpt.load(_checkpoint_path("gmrnet", checkpoint, NETWORK_FILE), kind="gmrnet")
        return load_gmrnet(stored) if name == "gmrnet" else load_trajair(stored, name)
    return load


@dataclass(frozen=True)
class PredictorEntry:
    """Everything about one predictor name: how to load it, where it may be trusted, how to train it.

    load(checkpoint): a ready predictor; checkpoint None takes the shipped model.
    output_steps: the future points it really predicts: 120 (1 Hz) or 12 (10 s, drawn
    straight between them at 1 Hz); only 1 Hz predictors can run the daemon.
    learnt: its model was fitted to one site's traffic, and the loaded predictor's `card`
    (`domain.ModelCard`, from its checkpoint) says which; False for one that applies
    anywhere, as cv does.
    trainer: the offline function that fits it, as "module:function" so the
    daemon never imports training code; None when it cannot be trained.
    settings: the trainer's fit settings dataclass, as "module:Class": its fields are
    the keys of `train --option KEY=VALUE`; None when it cannot be trained.
    shipped: the file in utm_predict/models/ that `load(None)` reads; None for none.
    """

    name: str
    load: Callable[[str | Path | None], Predictor]
    output_steps: int
    learnt: bool
    trainer: str | None
    settings: str | None
    shipped: str | None


ENTRIES: dict[str, PredictorEntry] = {e.name: e for e in (
    PredictorEntry("cv", _load_cv, FUTURE_STEPS, False, None, None, None),
    PredictorEntry("gmr", _load_gmr, FUTURE_STEPS, True, "utm_predict.offline.training:train_gmr",
                   "utm_predict.predict.gmr:GMRSettings", GMR_FILE),
    PredictorEntry("gmrnet", _load_network("gmrnet"), FUTURE_STEPS, True,
                   "utm_predict.offline.training:train_gmrnet",
                   "utm_predict.offline.guide_training:GMRNetTrainingOptions", NETWORK_FILE),
    # The TrajAirNet baselines live in GMR-net's checkpoint and are trained with it.
    PredictorEntry("trajair10", _load_network("trajair10"), 12, True, None, None, NETWORK_FILE),
    PredictorEntry("trajair1", _load_network("trajair1"), FUTURE_STEPS, True, None, None, NETWORK_FILE),
)}


def names() -> list[str]:
    return list(ENTRIES)


def daemon_names() -> list[str]:
    """The predictors the daemon can run: those that predict every second."""
    return [n for n, e in ENTRIES.items() if e.output_steps == FUTURE_STEPS]


def trainable_names() -> list[str]:
    return [n for n, e in ENTRIES.items() if e.trainer]


def entry(name: str) -> PredictorEntry:
    try:
        return ENTRIES[name]
    except KeyError:
        raise ValueError(f"unknown predictor {name!r}; expected one of {', '.join(ENTRIES)}") from None


def load_predictor(name: str, checkpoint: str | Path | None = None) -> Predictor:
    """A ready predictor; `checkpoint` None takes the model shipped with the package."""
    return entry(name).load(checkpoint)


def card_of(predictor: Predictor) -> ModelCard | None:
    """Where a loaded predictor's model was trained and may be trusted; None for one that applies anywhere."""
    return predictor.card if entry(predictor.name).learnt else None


def trainer_of(name: str) -> Callable:
    """The offline function that trains `name` (imported on demand)."""
    return _trained_by(name, entry(name).trainer)


def settings_of(name: str) -> type:
    """The fit settings dataclass of `name`'s trainer (imported on demand: it imports torch)."""
    return _trained_by(name, entry(name).settings)


def _trained_by(name: str, target: str | None) -> Any:
    if target is None:
        raise ValueError(f"the {name} predictor is not trained on its own; trainable: {', '.join(trainable_names())}")
    module, _, attribute = target.partition(":")
    return getattr(importlib.import_module(module), attribute)
