"""The validation rows a run scores after every epoch, kept in memory (mde.train.validation scores
them; an objective's val_depths reads them).

Its own module so the objectives, which read it, and validation, which calls an objective, do
not import each other.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["ValSet"]


class ValSet:
    """The first ``limit`` rows with GT of a val split, kept in memory."""

    def __init__(self, data_dir: Path, split: str, limit: int | None) -> None:
        from mde.scoring.testset import iter_test_rows

        self.split = split
        self.keys: list[str] = []
        self.images: list[np.ndarray] = []
        self.depths: list[np.ndarray] = []
        self.fx_over_w: list[float] = []  # a disparity model's depth is (fx/W)·B/d
        self.baselines: dict[str, float] = {}  # per date; filled for a disparity model
        for row in iter_test_rows(data_dir, split):
            if row["depth"] is None:
                continue
            self.keys.append(row["key"])
            self.images.append(np.array(row["image"]))
            self.depths.append(np.array(row["depth"]))
            self.fx_over_w.append(float(row["fx"]) / float(row["width"]))
            if limit is not None and len(self.keys) >= limit:
                break

    def __len__(self) -> int:
        return len(self.keys)
