"""One variant × seed of a study as the runner ran it: the record the report reads.

Its own module so the report (mde.study.report) and the runner (mde.study.runner, which writes
the report at the end) both import it and neither imports the other.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["StudyRun"]


@dataclass
class StudyRun:
    variant: str
    seed: int
    run_dir: Path
    keys: list[str]  # one per generation
    trained: list[bool] = field(default_factory=list)  # per generation: trained by this call
