"""The objective protocol and what an objective may read of its run (see mde.train.objectives).

Its own module so the objectives, which implement it, and the package's :func:`build_objective`,
which imports them, do not import each other.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Protocol

if TYPE_CHECKING:
    from mde.train.data import SourceSpec
    from mde.train.valset import ValSet

__all__ = ["Objective", "RunContext", "Forward", "OBJECTIVES"]

OBJECTIVES = ("supervised", "stereo", "hybrid")


@dataclass
class RunContext:
    """What an objective may read of its run once the loader exists."""

    sources: list[SourceSpec]
    device: str
    main: bool  # rank 0 (logs)
    name: str  # the model's display name (logs)
    paired_batches: bool  # the loader is a PairedLoader (data.unlabeled_ratio > 0)
    pseudo_weight: float  # loss.pseudo_weight resolved (Config.pseudo_weight)
    size: tuple[int, int]  # the training batches' H × W


Forward = Callable[[Any], Any]  # the network under the run's autocast / memory format


class Objective(Protocol):
    terms: tuple[str, ...]  # the loss's logged parts ((): only the loss itself)
    pairs: bool  # the loader yields stereo pairs
    normalize: str  # what the loader hands over: "imagenet" or "none" (RGB in [0, 1])

    def check_sources(self, sources: list[SourceSpec]) -> None:
        """Refuse sources the objective cannot learn from (an InputError naming one)."""

    def wants_confidence(self, sources: list[SourceSpec]) -> bool:
        """Whether the loader must deliver pseudo-label confidence maps."""

    def setup(self, ctx: RunContext) -> None:
        """Per-run state, after the loader is built and before the first step."""

    def loss(self, batch: dict[str, Any], x: Any, forward: Forward) -> tuple[Any, dict[str, float]]:
        """The loss of a batch (``x`` = its images on the device) and its parts by name."""

    def prepare_val(self, val: ValSet, data_dir: Any) -> None:
        """Per-run facts validation needs beyond the rows (a disparity model's baselines)."""

    def val_depths(self, out: Any, val: ValSet, start: int) -> list[Any]:
        """Metric depth maps (numpy, GT grid or model grid) of the network output ``out`` for
        val rows ``start``, ``start + 1``, …"""

    def describe(self, rec: dict[str, Any]) -> str:
        """What the epoch line adds after the loss (e.g. `` (photometric 0.123)``)."""
