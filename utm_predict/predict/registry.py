"""Predictors by name: what the config's `predictor` key and `--predictor` select.

Each name maps to a loader taking an optional checkpoint path (None: the model
shipped in `utm_predict/models/`, where there is one). A new predictor adds
one loader function and one LOADERS entry.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib import resources
from pathlib import Path

from utm_predict.predict.base import Predictor
from utm_predict.predict.checkpoint import CheckpointError
from utm_predict.predict.cv import ConstantVelocityPredictor
from utm_predict.predict.domain import TRAJAIR_KBTP, ModelDomain


def shipped_checkpoint(filename: str) -> Path:
    """Path of a checkpoint shipped with the package (it may not exist)."""
    return Path(str(resources.files("utm_predict") / "models" / filename))


def _checkpoint_path(name: str, checkpoint: str | Path | None, shipped: str) -> Path:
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

    return GMRPredictor.load(_checkpoint_path("gmr", checkpoint, "gmr.pt"))


def _load_network(name: str) -> Callable[[str | Path | None], Predictor]:
    """GMR-net and both TrajAirNet baselines live in one checkpoint (gmrnet.pt)."""
    def load(checkpoint: str | Path | None) -> Predictor:
        import torch

        from utm_predict.predict import checkpoint as ckpt
        from utm_predict.predict.gmrnet import load_gmrnet, load_trajair

        # Prediction batches are small: one intra-op thread is as fast alone and far faster when
        # the cores are busy (100 aircraft x 5 samples on this 2-core machine under load:
        # 28 ms with one thread, 890 ms with two spinning against other work).
        torch.set_num_threads(1)

        stored = ckpt.load(_checkpoint_path("gmrnet", checkpoint, "gmrnet.pt"), kind="gmrnet")
        return load_gmrnet(stored) if name == "gmrnet" else load_trajair(stored, name)
    return load


LOADERS: dict[str, Callable[[str | Path | None], Predictor]] = {
    "cv": _load_cv,
    "gmr": _load_gmr,
    "gmrnet": _load_network("gmrnet"),
    "trajair10": _load_network("trajair10"),
    "trajair1": _load_network("trajair1"),
}


def names() -> list[str]:
    return list(LOADERS)


def load_predictor(name: str, checkpoint: str | Path | None = None) -> Predictor:
    """A ready predictor; `checkpoint` None takes the model shipped with the package."""
    try:
        loader = LOADERS[name]
    except KeyError:
        raise ValueError(f"unknown predictor {name!r}; expected one of {', '.join(LOADERS)}") from None
    return loader(checkpoint)


def domain_of(name: str) -> ModelDomain | None:
    """Where the named predictor was trained: every model here learnt KBTP from TrajAir."""
    return None if name == "cv" else TRAJAIR_KBTP
