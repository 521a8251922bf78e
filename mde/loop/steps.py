"""A run as a sequence of steps over its ledger (mde.format.ledger): each step is its inputs'
hashes, one done check, the work, and the record it leaves.

Every rank walks the same steps. Rank 0 decides whether a step is done (file checks must agree
across ranks) and writes its marker and run.json; the work runs on every rank, or on rank 0 alone
for a step that is rank 0's (evaluation). Every step ends at a barrier, so the next step's inputs
(read from the markers just written) are the same on every rank.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar

from pydantic import BaseModel

from mde.errors import MdeError
from mde.format.ledger import RunRecord, current, write_record
from mde.train import ddp

log = logging.getLogger(__name__)

__all__ = ["Step", "Ledger", "run_step", "decide", "say"]

R = TypeVar("R", bound=BaseModel)
T = TypeVar("T")


def say(msg: str) -> None:
    if ddp.is_main():
        log.info(f"[iterate] {msg}")


def decide(fn: Callable[[], Any]) -> Any:
    """``fn()`` evaluated on rank 0 and its answer shared; an mde error there is raised on every
    rank (the others would otherwise wait for an answer that never comes)."""
    answer: tuple[Any, MdeError | None] | None = None
    if ddp.is_main():
        try:
            answer = (fn(), None)
        except MdeError as e:
            answer = (None, e)
    value, err = ddp.broadcast_object(answer)
    if err is not None:
        raise err
    return value


@dataclass
class Ledger:
    """The run's ``run.json``, rewritten (by rank 0) as each step finishes."""

    path: Path
    record: RunRecord
    main: bool

    def note(self, step: str, facts: dict[str, Any]) -> None:
        if self.main:
            self.record.steps[step] = {**self.record.steps.get(step, {}), **facts}
            write_record(self.path, self.record)


@dataclass
class Step(Generic[R, T]):
    name: str  # its entry in run.json's steps: pseudo-1, train-1, eval-1
    marker: Path
    schema: type[R]  # the marker's record
    inputs: dict[str, Any]  # the marker's fields that say what the step runs on
    outputs: Callable[[], dict[str, Any] | None]  # the marker's fields its outputs on disk hash to now
    run: Callable[[], T]  # the work; resumes its own unfinished output
    record: Callable[[T], tuple[R, dict[str, Any]]]  # the marker and run.json's facts, from the result
    kept: str  # what the log says of a done step
    doing: str  # ... and of one starting
    every_rank: bool = True  # False: rank 0 alone runs it


def run_step(step: Step[Any, Any], ledger: Ledger) -> bool:
    """Run ``step`` unless it is done; True when it ran."""
    if decide(lambda: current(step.marker, step.schema, step.inputs, step.outputs) is not None):
        say(step.kept)
        ddp.barrier()
        return False
    if step.every_rank or ledger.main:
        t = time.perf_counter()
        say(step.doing)
        result = step.run()
        if ledger.main:
            rec, facts = step.record(result)
            write_record(step.marker, rec)
            ledger.note(step.name, {"seconds": round(time.perf_counter() - t, 2), **facts})
    ddp.barrier()
    return True
