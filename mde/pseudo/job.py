"""What a pseudo-labelling run is asked to do (``PseudoJob``) and what it reports (``PseudoResult``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

__all__ = ["PseudoJob", "PseudoResult"]


@dataclass
class PseudoJob:
    teacher: Path
    data: Path  # a prepared dataset directory (holding ``split``), or the split directory itself
    out: Path
    split: str = "unlabeled"
    generation: int | None = None  # default: the teacher's generation + 1
    batch_size: int = 8
    shard_rows: int = 512
    # False, True / "flip" (flip consistency) or "mc_dropout" (mc_passes passes, dropout on)
    confidence: bool | str = False
    mc_passes: int = 8
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    device: str = "auto"
    amp: bool = False
    threads: int | None = None  # torch intra-op threads (labels' last bits depend on it on CPU)
    progress: bool = True
    overwrite: bool = False
    # Called on every rank after each finished shard with (shard path, rank); see
    # mde.train.runtime.Callbacks.
    on_shard_written: Callable[[Path, int], None] | None = None


@dataclass
class PseudoResult:
    out: Path
    rows: int
    shards: int
    fingerprint: str
    generation: int
    already_complete: bool = False
    labeled_here: int = 0
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)  # read, model, write seconds (this rank)
