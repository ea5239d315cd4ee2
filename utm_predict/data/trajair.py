"""TrajAir dataset loading: files → 1 Hz runs → scenes → 131-frame windows."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from utm_predict.predict.base import FUTURE_STEPS, PAST_STEPS, PastBatch


@dataclass(frozen=True)
class Windows:
    """Prediction windows of one split, grouped into scenes.

    past:    (N, 11, 3) km, runway frame, past[:, -1] is the present.
    future:  (N, 120, 3) km, t+1 … t+120 s.
    wind:    (N, 11, 2) m/s over the past frames.
    scene:   (N,) int; windows with the same value share one (file group, start
             frame) and are each other's neighbours. Sorted ascending.
    aircraft:(N,) int ICAO address.
    start_frame: (N,) int frame of past[:, 0].
    """

    past: np.ndarray
    future: np.ndarray
    wind: np.ndarray
    scene: np.ndarray
    aircraft: np.ndarray
    start_frame: np.ndarray

    def __len__(self) -> int:
        return self.past.shape[0]

    def batch(self, index: np.ndarray | slice = slice(None)) -> PastBatch:
        return PastBatch(self.past[index], self.wind[index], self.scene[index])

    def subset(self, index: np.ndarray) -> "Windows":
        return Windows(*(getattr(self, f)[index] for f in
                         ("past", "future", "wind", "scene", "aircraft", "start_frame")))


SPLITS = ("train", "test")
SUBSETS = ("7days1", "7days2", "7days3", "7days4")
ROW_FIELDS = ("group", "frame", "aircraft", "x", "y", "z", "wind_x", "wind_y")


def split_files(data_dir: str | Path, subset: str, split: str) -> list[Path]:
    """The segment files of one subset and split, sorted by name."""
    if subset not in SUBSETS:
        raise ValueError(f"unknown TrajAir subset {subset!r}; expected one of {', '.join(SUBSETS)}")
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected train or test")
    folder = Path(data_dir) / subset / split
    if not folder.is_dir():
        raise FileNotFoundError(f"TrajAir split folder not found: {folder}")
    return sorted(folder.glob("*.txt"))


def read_rows(data_dir: str | Path, subset: str, split: str) -> np.ndarray:
    """All rows of a split as a (R, 8) float array with columns ROW_FIELDS.

    `group` is the leading integer S of the file name: frames are comparable
    only within one group. Rows are sorted by (group, aircraft, frame) with
    duplicate (group, aircraft, frame) rows removed.
    """
    parts = []
    for path in split_files(data_dir, subset, split):
        rows = np.loadtxt(path, ndmin=2)
        if rows.size == 0:
            continue
        if rows.shape[1] != 7:
            raise ValueError(f"{path}: expected 7 columns, got {rows.shape[1]}")
        group = float(path.name.split("_", 1)[0])
        parts.append(np.column_stack([np.full(len(rows), group), rows]))
    if not parts:
        return np.zeros((0, len(ROW_FIELDS)))
    rows = np.concatenate(parts)
    order = np.lexsort((rows[:, 1], rows[:, 2], rows[:, 0]))
    rows = rows[order]
    keep = np.ones(len(rows), dtype=bool)
    keep[1:] = np.any(rows[1:, :3] != rows[:-1, :3], axis=1)
    return rows[keep]
