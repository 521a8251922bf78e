"""Scale-invariant log loss (SILog; thesis eq. 3.3–3.5, BTS).

d = log gt − log pred over the valid pixels of the whole batch (mean over all of them, as BTS).
  form="bts"    : alpha · sqrt(mean(d²) − lam · mean(d)²)     (BTS code; lam 0.85, alpha 10)
  form="thesis" : mean(d²) − lam · mean(d)²                   (eq. 3.4; eq. 3.5 is the same)
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["silog_loss", "LOSS_FORMS"]

LOSS_FORMS = ("bts", "thesis")
PRED_MIN = 1e-3  # a bf16/fp16 sigmoid can reach exactly 0; log(0) would poison the batch
SQRT_EPS = 1e-8  # the sqrt argument is 0 for a perfect fit, where sqrt's derivative is infinite


def _match(name: str, t: Tensor, pred: Tensor) -> Tensor:
    # Data code hands out N×H×W targets; the model predicts N×1×H×W.
    if t.dim() == pred.dim() - 1 and pred.shape[1] == 1:
        t = t.unsqueeze(1)
    if t.shape != pred.shape:
        raise ValueError(f"{name} shape {tuple(t.shape)} does not match pred {tuple(pred.shape)}")
    return t


def silog_loss(
    pred: Tensor,
    gt: Tensor,
    *,
    form: str = "bts",
    lam: float = 0.85,
    alpha: float = 10.0,
    min_depth: float = 0.0,
    mask: Tensor | None = None,
) -> Tensor:
    """SILog loss over pixels with ``gt > min_depth`` (and finite), intersected with ``mask``.

    Always computed in fp32, also under autocast. With no valid pixel the result is exactly 0
    and still depends on ``pred``, so ``backward()`` works and yields zero gradients.
    """
    if form not in LOSS_FORMS:
        raise ValueError(f"form must be one of {LOSS_FORMS}, got {form!r}")
    gt = _match("gt", gt, pred)
    with torch.autocast(device_type=pred.device.type, enabled=False):
        pred32 = pred.float()
        gt32 = gt.float()
        valid = (gt32 > min_depth) & torch.isfinite(gt32)
        if mask is not None:
            valid = valid & _match("mask", mask, pred).bool()
        weight = valid.to(torch.float32)
        # Invalid pixels get log(1) = 0 on the gt side; masking by multiplication (not indexing)
        # keeps shapes static for torch.compile and avoids 0 · (−inf) = NaN.
        log_gt = torch.log(torch.where(valid, gt32, torch.ones_like(gt32)))
        d = (log_gt - torch.log(pred32.clamp_min(PRED_MIN))) * weight
        n = weight.sum()
        n_safe = n.clamp_min(1.0)
        mean_d = d.sum() / n_safe
        mean_d2 = (d * d).sum() / n_safe
        value = mean_d2 - lam * mean_d * mean_d
        if form == "bts":
            value = alpha * torch.sqrt(value.clamp_min(SQRT_EPS))
        # Exactly 0 for an empty mask; multiplying keeps the graph (gradient 0) instead of
        # returning a detached constant.
        return value * (n > 0).to(value.dtype)
