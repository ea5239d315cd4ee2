"""Predictor checkpoints: one file format for every fitted predictor.

A checkpoint is a `torch.save` file of a plain dict, read back with
`torch.load(weights_only=True)` so loading never runs pickled code:

    format    "utm_predict-checkpoint"
    version   FORMAT_VERSION (int)
    kind      predictor name, e.g. "gmr"
    settings  dict of fit settings (str → int/float/str/bool/None/list)
    data      dict saying what it was fitted on: subsets, split, stride, windows, ...
    seed      int
    arrays    dict str → torch.Tensor: the fitted numbers (NumPy arrays on the API side)
    state     dict str → tensors or nested dicts of tensors (network state dicts), may be empty
    card      dict: the site it was trained at and its domain (`domain.ModelCard`)

Version 1 files have no card: every one of them was fitted on TrajAir, so
they are read with the TrajAir KBTP card.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from utm_predict.predict.domain import TRAJAIR_KBTP_CARD, ModelCard

FORMAT = "utm_predict-checkpoint"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)


class CheckpointError(ValueError):
    """A checkpoint file that is missing, unreadable, or not what the caller needs."""


@dataclass(frozen=True)
class Checkpoint:
    kind: str
    settings: dict[str, Any]
    data: dict[str, Any]
    seed: int
    arrays: dict[str, np.ndarray]
    state: dict[str, Any] = field(default_factory=dict)
    card: ModelCard = TRAJAIR_KBTP_CARD

    def describe(self) -> str:
        """The model card as text: what `utm-predict model-info` prints."""
        data = self.data
        if "tlogs" in data:
            trained_on = (f"{len(data['tlogs'])} recording(s), {data.get('hours', 0):.1f} h of traffic: "
                          + ", ".join(data["tlogs"][:5]) + (" …" if len(data["tlogs"]) > 5 else ""))
        elif "subsets" in data:
            trained_on = f"TrajAir {', '.join(data['subsets'])}, {data.get('split', 'train')} split"
        else:
            trained_on = "not recorded"
        windows = data.get("windows", data.get("train_windows", data.get("mixture_windows")))
        lines = [
            f"predictor   {self.kind}",
            f"site        {self.card.site.describe()}",
            f"domain      {self.card.domain.describe()}",
            f"trained on  {trained_on}" + (f"; {windows} windows at stride {data.get('stride', '?')}"
                                           if windows is not None else ""),
            *([f"init from   {data['init_from']}"] if data.get("init_from") else []),
            f"settings    {', '.join(f'{k}={v}' for k, v in self.settings.items() if not isinstance(v, dict))}",
            *([f"network     TCN {'/'.join(map(str, self.settings['guide_config']['tcn_channels']))}, latent "
               f"{self.settings['guide_config']['latent_dim']}"] if "guide_config" in self.settings else []),
            f"seed        {self.seed}",
        ]
        return "\n".join(lines)

    def array(self, name: str) -> np.ndarray:
        try:
            return self.arrays[name]
        except KeyError:
            raise CheckpointError(f"{self.kind} checkpoint has no array {name!r}") from None


def save(path: str | Path, checkpoint: Checkpoint) -> Path:
    """Write `checkpoint` to `path` (parent folders created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "kind": checkpoint.kind,
        "settings": dict(checkpoint.settings),
        "data": dict(checkpoint.data),
        "seed": int(checkpoint.seed),
        "arrays": {name: torch.from_numpy(np.ascontiguousarray(a)) for name, a in checkpoint.arrays.items()},
        "state": checkpoint.state,
        "card": checkpoint.card.to_dict(),
    }
    # Write then rename, so an interrupted save never leaves a half file under the real name.
    partial = path.with_name(path.name + ".partial")
    torch.save(payload, partial)
    partial.replace(path)
    return path


def load(path: str | Path, kind: str | None = None) -> Checkpoint:
    """Read a checkpoint; `kind` given, insist on that predictor kind."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged file
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a utm_predict checkpoint")
    version = payload.get("version")
    if version not in READABLE_VERSIONS:
        raise CheckpointError(f"{path}: checkpoint format version {version} "
                              f"(this build reads versions {', '.join(map(str, READABLE_VERSIONS))})")
    required = ("kind", "settings", "data", "seed", "arrays") + (("card",) if version >= 2 else ())
    missing = [key for key in required if key not in payload]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks {', '.join(missing)}")
    if kind is not None and payload["kind"] != kind:
        raise CheckpointError(f"{path}: a {payload['kind']!r} checkpoint, not {kind!r}")
    arrays = {name: t.numpy() for name, t in payload["arrays"].items()}
    try:
        card = ModelCard.from_dict(payload["card"]) if version >= 2 else TRAJAIR_KBTP_CARD
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: unreadable model card ({type(exc).__name__}: {exc})") from None
    return Checkpoint(payload["kind"], payload["settings"], payload["data"], payload["seed"], arrays,
                      payload.get("state", {}), card)
