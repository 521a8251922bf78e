"""The training budget of each generation: how many steps a teacher and its students take.

The thesis gives every model 50 epochs over its own training set, so a student, whose set is
the labeled frames plus six times as many pseudo-labeled ones, takes about 7× the teacher's
optimiser steps. That confounds "pseudo-labels help" with "more steps help"; two settings take
the confound apart (issue 12):

- ``train.budget = "steps"``: every student takes exactly the teacher's steps (its epochs and
  batches per epoch), whatever the size of its set.
- ``iterate.teacher_budget = "student"``: the teacher takes as many steps as generation 1's
  student, on the labeled frames only (the equal-budget control): its epochs stretch until the
  steps match (to within one of its epochs) and its lr schedule stretches with them, so the
  schedule has the student's shape in steps.

Step counts use the single-process batch count (``rows // batch_size`` with drop_last, capped by
``train.steps_per_epoch``); under DDP each rank's count is the same up to rounding.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mde.errors import InputError
from mde.train.config import Config

__all__ = ["Budget", "TrainRows", "epoch_batches", "generation_config", "describe_rule", "split_rows"]


@dataclass(frozen=True)
class TrainRows:
    labeled: int
    unlabeled: int


@dataclass(frozen=True)
class Budget:
    epochs: int
    batches_per_epoch: int

    @property
    def steps(self) -> int:
        return self.epochs * self.batches_per_epoch


def split_rows(data: Path) -> TrainRows:
    """Rows of the labeled and unlabeled splits of a prepared dataset (0 where absent)."""
    from mde.format import Manifest, manifest_path

    def rows(name: str) -> int:
        d = Path(data) / name
        return Manifest.read(d).total_rows() if manifest_path(d).is_file() else 0

    return TrainRows(rows("labeled"), rows("unlabeled"))


def epoch_batches(rows: int, batch_size: int, cap: int | None) -> int:
    n = rows // batch_size
    return min(n, cap) if cap else n


def _own_budget(gcfg: Config, rows: int, unlabeled: int = 0) -> Budget:
    """A student with separate batches (``data.unlabeled_ratio`` r > 0) steps through its
    pseudo-labelled rows ``r × batch_size`` at a time; otherwise a model steps through its rows."""
    t, r = gcfg.train, gcfg.data.unlabeled_ratio
    if r > 0 and unlabeled > 0:
        return Budget(t.epochs, epoch_batches(unlabeled, t.batch_size * r, t.steps_per_epoch))
    return Budget(t.epochs, epoch_batches(rows, t.batch_size, t.steps_per_epoch))


def generation_config(cfg: Config, generation: int, rows: TrainRows) -> tuple[Config, Budget]:
    """Generation ``generation``'s training config with the budget rule applied, and its budget."""
    train_rows = rows.labeled if generation == 0 else rows.labeled + rows.unlabeled
    if generation == 0:
        gcfg = cfg.for_generation(0)
        if cfg.iterate.teacher_budget == "student":
            if rows.unlabeled < 1:
                raise InputError("iterate.teacher_budget = student needs the unlabeled split "
                                 "(the student's set decides the budget)")
            target = generation_config(cfg, 1, rows)[1].steps
            own = _own_budget(gcfg, train_rows)
            if own.batches_per_epoch < 1:
                raise InputError(f"the labeled split ({rows.labeled} rows) is smaller than one batch")
            epochs = max(1, round(target / own.batches_per_epoch))
            f = epochs / own.epochs
            o = gcfg.optim
            gcfg = gcfg.replace({"train": {"epochs": epochs},
                                 "optim": {"lr_decay_start": round(o.lr_decay_start * f),
                                           "lr_decay_every": max(1, round(o.lr_decay_every * f))}},
                                where="iterate.teacher_budget = student")
        return gcfg, _own_budget(gcfg, train_rows)
    gcfg = cfg.for_generation(generation)
    if gcfg.train.budget == "steps":
        teacher = _own_budget(cfg.for_generation(0), rows.labeled)
        gcfg = gcfg.replace({"train": {"epochs": teacher.epochs, "steps_per_epoch": teacher.batches_per_epoch}},
                            where="train.budget = steps")
    return gcfg, _own_budget(gcfg, train_rows, rows.unlabeled)


def describe_rule(cfg: Config) -> str:
    """The caption's sentence for the budget rule of a run."""
    if cfg.train.budget == "steps":
        rule = "budget rule `steps`: every student takes the teacher's number of steps"
    else:
        rule = ("budget rule `epochs` (the thesis): every model trains the same number of epochs over its "
                "own training set")
    if cfg.iterate.teacher_budget == "student":
        rule += "; the teacher takes Student-1's number of steps on the labeled frames only (equal-budget control)"
    return rule
