"""OUT/scalars.csv and, when tensorboard is installed, OUT/tb/: the per-step and per-epoch
curves of a training run, written by rank 0."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

from mde.format import write_lines_atomic

__all__ = ["Scalars"]


class Scalars:
    """scalars.csv (+ TensorBoard if installed) on rank 0; truncated to the resume step."""

    FIELDS = ("step", "epoch", "loss", "lr", "elapsed_s")

    def __init__(self, out: Path, resume_step: int, enabled: bool) -> None:
        self.enabled = enabled
        self.path = out / "scalars.csv"
        self.tb = None
        if not enabled:
            return
        rows: list[list[str]] = []
        if self.path.is_file() and resume_step > 0:
            with self.path.open() as f:
                r = csv.reader(f)
                next(r, None)
                rows = [row for row in r if row and int(row[0]) <= resume_step]
        write_lines_atomic(self.path, [",".join(self.FIELDS)] + [",".join(r) for r in rows])
        self.f = self.path.open("a")
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out / "tb"), purge_step=resume_step + 1 if resume_step else None)
        except Exception:  # tensorboard not installed
            self.tb = None

    def add(self, step: int, epoch: int, loss: float, lr: float, elapsed: float) -> None:
        if not self.enabled:
            return
        self.f.write(f"{step},{epoch},{loss:.6g},{lr:.6g},{elapsed:.2f}\n")
        self.f.flush()
        if self.tb is not None:
            self.tb.add_scalar("train/loss", loss, step)
            self.tb.add_scalar("train/lr", lr, step)

    def add_epoch(self, step: int, rec: dict[str, Any]) -> None:
        if self.tb is not None:
            for k, v in rec.items():
                if k.startswith("val_") or k == "loss":
                    self.tb.add_scalar(f"epoch/{k}", v, step)

    def close(self) -> None:
        if self.enabled:
            self.f.close()
            if self.tb is not None:
                self.tb.close()
