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
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

FORMAT = "utm_predict-checkpoint"
FORMAT_VERSION = 1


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
    if payload.get("version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {payload.get('version')} "
                              f"(this build reads version {FORMAT_VERSION})")
    missing = [key for key in ("kind", "settings", "data", "seed", "arrays") if key not in payload]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks {', '.join(missing)}")
    if kind is not None and payload["kind"] != kind:
        raise CheckpointError(f"{path}: a {payload['kind']!r} checkpoint, not {kind!r}")
    arrays = {name: t.numpy() for name, t in payload["arrays"].items()}
    return Checkpoint(payload["kind"], payload["settings"], payload["data"], payload["seed"], arrays,
                      payload.get("state", {}))
