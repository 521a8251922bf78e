"""The per-pixel confidence of a pseudo-label (``pseudo.confidence``): which kind a job asks
for, the formula its files record, and the entry it adds to the labelling fingerprint."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from mde.errors import InputError

if TYPE_CHECKING:
    from mde.pseudo.job import PseudoJob

__all__ = ["CONFIDENCE_FORMULA", "MC_CONFIDENCE_FORMULA", "confidence_kind", "confidence_formula",
           "label_confidence", "is_stochastic"]

CONFIDENCE_FORMULA = "clip(1 - 4*|d - flip(f(flip(x)))| / d, 0, 1)"
MC_CONFIDENCE_FORMULA = "clip(1 - 4*std_k(f_k(x)) / mean_k(f_k(x)), 0, 1) over {k} passes with dropout on"


def confidence_kind(confidence: bool | str) -> str | None:
    """``pseudo.confidence`` as None, ``"flip"`` or ``"mc_dropout"``."""
    if confidence is True or confidence == "flip":
        return "flip"
    if confidence is False or confidence is None:
        return None
    if confidence == "mc_dropout":
        return "mc_dropout"
    raise InputError(f"pseudo.confidence must be false, true, flip or mc_dropout, got {confidence!r}")


def confidence_formula(job: PseudoJob) -> str | None:
    """What a generation's files state its confidence column holds (None: no such column)."""
    kind = confidence_kind(job.confidence)
    if kind == "mc_dropout":
        return MC_CONFIDENCE_FORMULA.format(k=job.mc_passes)
    return CONFIDENCE_FORMULA if kind == "flip" else None


def label_confidence(job: PseudoJob) -> Any:
    """The confidence entry of the labelling config: True for flip (as before mc_dropout existed,
    so earlier generations keep their fingerprint), the kind and passes for mc_dropout."""
    kind = confidence_kind(job.confidence)
    if kind == "mc_dropout":
        return {"kind": "mc_dropout", "passes": int(job.mc_passes)}
    return kind == "flip"


def is_stochastic(m: Any) -> bool:
    """A layer that draws when in train mode (dropout, stochastic depth): what MC dropout switches on."""
    import torch.nn as nn

    if isinstance(m, nn.modules.dropout._DropoutNd):
        return m.p > 0
    return type(m).__name__ == "DropPath" and float(getattr(m, "drop_prob", 0.0)) > 0
