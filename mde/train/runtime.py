"""What a training run and a pseudo-labelling run share: the device and torch numerics, seeding,
the stop signal, the progress bar, and the callbacks an embedding program (a test, a notebook)
passes to observe or pace a run.

Torch is imported inside the functions, so importing this module stays cheap.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["Callbacks", "resolve_device", "setup_torch", "seed_all", "StopFlag", "Progress"]


@dataclass(frozen=True)
class Callbacks:
    """Observers of ``mde train`` / ``pseudo-label`` / ``iterate``, for programs that run them
    in process (``mde.cli.main(argv, callbacks=...)`` or the job dataclasses). A callback that
    raises ends the run as a kill would: nothing is saved after the last checkpoint."""

    # rank 0, after every optimiser step: (step, loss)
    on_step: Callable[[int, float], None] | None = None
    # every rank, after each pseudo-label shard is finished and recorded: (shard path, rank)
    on_shard_written: Callable[[Path, int], None] | None = None


def resolve_device(device: str, local_rank: int = 0) -> str:
    import torch

    if device == "auto":
        return f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        return f"cuda:{local_rank}"
    return device


def setup_torch(device: str, *, threads: int | None = None, deterministic: bool | str = "auto",
                cuda_speedups: bool = True) -> None:
    """Process-wide torch numerics. ``deterministic="auto"`` means on CPU only. ``cuda_speedups``
    (cudnn autotuning, TF32) is for training; pseudo-labelling keeps plain fp32 so labels do
    not depend on what the autotuner picked."""
    import torch

    if threads:
        torch.set_num_threads(int(threads))
    if device == "cpu":
        # Tiny feature maps of a randomly initialised net produce denormals; on x86 CPUs they
        # make convolutions 10-60x slower. Flushing them changes nothing measurable.
        torch.set_flush_denormal(True)
    det = deterministic if deterministic != "auto" else device == "cpu"
    if det:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False
    elif device.startswith("cuda") and cuda_speedups:
        torch.backends.cudnn.benchmark = True
    if device.startswith("cuda") and cuda_speedups:
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True


def seed_all(seed: int) -> None:
    import random

    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class StopFlag:
    """While entered, SIGTERM/SIGINT only set :attr:`set`; the run stops at its next safe point
    (after saving what it has). A second signal gets the previous handler's behaviour, so
    Ctrl-C twice still interrupts at once. Off the main thread signals cannot be caught, and
    the flag never sets."""

    def __init__(self) -> None:
        self.set = False
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def _handler(self, signum: int, frame: Any) -> None:
        if self.set:
            old = self._old.get(signum)
            if callable(old):
                old(signum, frame)
            else:
                raise KeyboardInterrupt
            return
        self.set = True
        self.signum = signum

    def __enter__(self) -> StopFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        for num, h in self._old.items():
            signal.signal(num, h)
        self._old.clear()


class Progress:
    """A tqdm bar on stderr, or nothing when disabled; :meth:`write` prints above the bar."""

    def __init__(self, total: int, *, desc: str, unit: str, enabled: bool, initial: int = 0,
                 smoothing: float | None = None) -> None:
        self.bar: Any = None
        if enabled:
            from tqdm import tqdm

            kw: dict[str, Any] = {} if smoothing is None else {"smoothing": smoothing}
            self.bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True,
                            file=sys.stderr, **kw)

    def update(self, n: int = 1, postfix: str | None = None) -> None:
        if self.bar is not None:
            self.bar.update(n)
            if postfix is not None:
                self.bar.set_postfix_str(postfix)

    def write(self, msg: str) -> None:
        log.info(msg)  # mde.log's handler writes through tqdm.write, so a running bar stays intact

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
