"""What one training run is asked to do (:class:`TrainJob`) and what it did (:class:`TrainResult`);
mde.train.loop runs it (and re-exports both)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mde.train.config import Config, ResolvedConfig
from mde.train.data import SourceSpec

__all__ = ["TrainJob", "TrainResult"]


@dataclass
class TrainJob:
    config: Config
    sources: list[SourceSpec]
    out: Path
    val_data: Path | None = None  # a prepared dataset dir holding config.data.val_split
    name: str = "model"
    generation: int = 0
    train_data: str = "GT"
    resume: bool = True
    # A checkpoint of another config or other data is discarded (iterate, after an upstream
    # step was redone) instead of refused.
    restart_stale: bool = False
    # Called on rank 0 after every optimiser step with (step, loss); see mde.train.runtime.Callbacks.
    on_step: Callable[[int, float], None] | None = None
    # ``config.resolved()`` where the caller made it already (iterate's plan); else made here.
    resolved: ResolvedConfig | None = None


@dataclass
class TrainResult:
    checkpoint: Path
    sha256: str
    steps: int
    epochs: int
    history: list[dict[str, Any]]
    resumed_from: list[int] = field(default_factory=list)
    seconds: float = 0.0
    already_complete: bool = False
