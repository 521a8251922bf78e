"""``train.objective = supervised``: SILog on depth GT and pseudo-labels (the thesis).

The loss is the thesis's pooled SILog unless a lever of mde.train.objective is set (balance,
coverage, confidence, loss-based filtering): then :func:`mde.train.objective.batch_loss`.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from mde.errors import InputError
from mde.train.config_sections import LossSection
from mde.train.data import SourceSpec
from mde.train.objectives.base import Forward, RunContext
from mde.train.valset import ValSet

log = logging.getLogger(__name__)

__all__ = ["SupervisedObjective"]


class SupervisedObjective:
    terms: tuple[str, ...] = ()
    pairs = False
    normalize = "imagenet"

    def __init__(self, loss: LossSection) -> None:
        self.lo = loss
        self.pseudo_weight = 1.0  # setup: the run's resolved loss.pseudo_weight
        self.top_fraction = 0.0
        self.pseudo_lut = np.zeros(2, dtype=bool)
        self.confidence = False
        self.device = "cpu"

    def check_sources(self, sources: list[SourceSpec]) -> None:
        pass

    def wants_confidence(self, sources: list[SourceSpec]) -> bool:
        # Confidence maps only when the loss reads them (and there are pseudo-labels to have
        # them): the thesis's batches stay as they were.
        return self.lo.confidence != "off" and any(s.depth_from is not None for s in sources)

    def setup(self, ctx: RunContext) -> None:
        self.device = ctx.device
        self.confidence = self.wants_confidence(ctx.sources)
        pseudo = [i for i, s in enumerate(ctx.sources) if s.depth_from is not None]
        if ctx.paired_batches:
            pseudo = [1]  # the paired batch marks its pseudo-labelled rows source 1
        # source id → pseudo-labelled?, built once rather than per step
        self.pseudo_lut = np.zeros(max(len(ctx.sources), 2), dtype=bool)
        self.pseudo_lut[pseudo] = True
        self.top_fraction = self._top_fraction(ctx, bool(pseudo))
        self.pseudo_weight = ctx.pseudo_weight

    def _top_fraction(self, ctx: RunContext, has_pseudo: bool) -> float:
        """Rows of a pseudo-label left out of the loss (``loss.pseudo_coverage``), as a fraction."""
        lo = self.lo
        if lo.pseudo_coverage == "top":
            return float(lo.pseudo_top)
        if lo.pseudo_coverage == "gt_rows" and has_pseudo:
            from mde.train.objective import gt_top_row_fraction

            labeled = [s for s in ctx.sources if s.depth_from is None]
            if not labeled:
                raise InputError("loss.pseudo_coverage = gt_rows needs a labeled source (its GT rows decide)")
            frac = gt_top_row_fraction(labeled[0].path)
            if ctx.main:
                log.info(f"{ctx.name}: pseudo-labels above row {frac:.3f}·H are left out "
                         f"(the labeled set's GT starts there)")
            return frac
        return 0.0

    def depth_loss(self, pred: Any, b: dict[str, Any]) -> Any:
        """SILog of the prediction against the batch's depth target."""
        import torch

        from mde.model import silog_loss

        dev, lo = self.device, self.lo
        y = torch.from_numpy(np.asarray(b["depth"])).to(dev, non_blocking=True)
        if (lo.balance == "pooled" and self.top_fraction == 0 and not self.confidence
                and lo.pseudo_drop_top == 0):
            # the thesis's loss, exactly as before
            return silog_loss(pred.float(), y, form=lo.form, lam=lo.lam, alpha=lo.alpha, min_depth=lo.min_depth)
        from mde.train.objective import batch_loss

        is_pseudo = torch.from_numpy(self.pseudo_lut[np.asarray(b["source"])]).to(dev)
        conf = b.get("confidence")
        c = None if conf is None else torch.from_numpy(np.asarray(conf)).to(dev, non_blocking=True)
        return batch_loss(pred.float(), y, is_pseudo, lo, self.top_fraction, c, pseudo_weight=self.pseudo_weight)

    def loss(self, b: dict[str, Any], x: Any, forward: Forward) -> tuple[Any, dict[str, float]]:
        return self.depth_loss(forward(x), b), {}

    def prepare_val(self, val: ValSet, data_dir: Any) -> None:
        pass

    def val_depths(self, out: Any, val: ValSet, start: int) -> list[Any]:
        return list(out.float()[:, 0].cpu().numpy())

    def describe(self, rec: dict[str, Any]) -> str:
        return ""
