"""How a batch of GT and pseudo-labelled images becomes one loss (issue 13, items 2 and 3).

A 256×512 pseudo-label map has ~131k valid pixels, a raw-lidar GT map ~5 % of that, so with
the thesis's loss (one SILog pooled over every valid pixel of the batch) the GT images, 1 in 7,
carry a few percent of the loss. Two levers, both off by default so ``thesis`` stays the thesis:

``loss.balance``
    ``pooled`` (thesis, BTS): one SILog over all valid pixels of the batch.
    ``image``: SILog per image (the scale-invariant term is defined per depth map), then the
    mean over images, pseudo-labelled ones weighted ``loss.pseudo_weight``: a sparse GT map
    weighs as much as a dense pseudo-label map, so the 1 : 6 image ratio holds in the loss.
    ``source``: SILog pooled within the GT images and within the pseudo-labelled images,
    ``L = L_gt + loss.pseudo_weight · L_pseudo`` (a source absent from the batch adds 0).

``loss.pseudo_coverage``
    ``full`` (thesis): every pixel of a pseudo-label counts.
    ``gt_rows``: only rows where lidar GT exists in the labeled set (the teacher was never
    supervised above them): the top row is the 5th percentile over labeled images of their
    topmost valid GT row, found once per run.
    ``top``: a fixed top fraction ``loss.pseudo_top`` of the rows is left out.
The masks are in output coordinates; under geometric augmentation (scale, crop) they are the
un-augmented rows, an approximation the docs state.

``loss.confidence`` (item 1; the loader delivers each pseudo-label's stored confidence under
the same geometry as its depth, and 1 on GT rows)
    ``off`` (thesis): confidence is not read.
    ``threshold``: pseudo-label pixels with confidence < ``loss.confidence_threshold`` are left out.
    ``keep``: of each pseudo-labelled image's valid (and covered) pixels, the most confident
    ``loss.confidence_keep`` fraction is kept (density control, as Cho et al. keep ~80 %): the
    pixels at or above the ⌈q·n⌉-th largest confidence, so ties at the cut are all kept.
    ``weight``: every pixel enters the SILog with weight = its confidence (GT pixels 1):
    mean and mean square of the log error are weighted means.

``loss.pseudo_drop_top`` (issue 21; Depth Anything V2 ignores each pseudo-labelled image's 10 %
largest-loss pixels): of each pseudo-labelled image's n valid (covered, confidence-kept) pixels
exactly ⌈(1 − q)·n⌉ stay, those with the smallest per-pixel error |log gt − log pred| (the
quantity SILog squares; ties broken by position), chosen anew every step without gradient. GT
images keep every pixel.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mde.model.loss import PRED_MIN, SQRT_EPS, silog_loss

__all__ = ["batch_loss", "per_image_silog", "weighted_silog", "confidence_mask", "coverage_mask",
           "gt_top_row_fraction", "loss_filter_mask", "kept_count"]


def per_image_silog(pred: Tensor, gt: Tensor, *, form: str, lam: float, alpha: float, min_depth: float,
                    mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """(SILog of each image, whether it has a valid pixel): N values from N×1×H×W maps."""
    pred32, gt32 = pred.float(), gt.float()
    valid = (gt32 > min_depth) & torch.isfinite(gt32)
    if mask is not None:
        valid = valid & mask.bool()
    w = valid.to(torch.float32)
    log_gt = torch.log(torch.where(valid, gt32, torch.ones_like(gt32)))
    d = (log_gt - torch.log(pred32.clamp_min(PRED_MIN))) * w
    dims = tuple(range(1, d.dim()))
    n = w.sum(dim=dims)
    n_safe = n.clamp_min(1.0)
    mean_d = d.sum(dim=dims) / n_safe
    mean_d2 = (d * d).sum(dim=dims) / n_safe
    value = mean_d2 - lam * mean_d * mean_d
    if form == "bts":
        value = alpha * torch.sqrt(value.clamp_min(SQRT_EPS))
    has = n > 0
    return value * has.to(value.dtype), has


def weighted_silog(pred: Tensor, gt: Tensor, weight: Tensor, *, form: str, lam: float, alpha: float,
                   min_depth: float, per_image: bool = False) -> tuple[Tensor, Tensor]:
    """SILog with per-pixel weights (0 = left out): (value, whether any weight is positive),
    pooled over the batch or, with ``per_image``, one per image."""
    pred32, gt32 = pred.float(), gt.float()
    valid = (gt32 > min_depth) & torch.isfinite(gt32)
    w = torch.where(valid, weight.float(), torch.zeros_like(gt32))
    g = torch.log(torch.where(valid, gt32, torch.ones_like(gt32))) - torch.log(pred32.clamp_min(PRED_MIN))
    dims = tuple(range(1, g.dim())) if per_image else tuple(range(g.dim()))
    total = w.sum(dim=dims)
    t_safe = total.clamp_min(1e-12)
    mean_d = (w * g).sum(dim=dims) / t_safe
    mean_d2 = (w * g * g).sum(dim=dims) / t_safe
    value = mean_d2 - lam * mean_d * mean_d
    if form == "bts":
        value = alpha * torch.sqrt(value.clamp_min(SQRT_EPS))
    has = total > 0
    return value * has.to(value.dtype), has


def confidence_mask(conf: Tensor, valid: Tensor, is_pseudo: Tensor, mode: str, *, threshold: float,
                    keep: float) -> Tensor:
    """N×1×H×W bool: the pixels ``loss.confidence`` = ``threshold`` or ``keep`` leaves in (GT
    images keep every pixel). ``valid`` marks the pixels that would count without it."""
    if mode == "threshold":
        kept = conf >= threshold
    elif mode == "keep":
        kept = torch.zeros_like(valid)
        for i in range(conf.shape[0]):
            c = conf[i][valid[i]]
            if c.numel():
                k = max(1, int(np.ceil(keep * c.numel())))
                cut = torch.topk(c.float(), k).values[-1]
                kept[i] = conf[i] >= cut
    else:
        raise ValueError(f"confidence_mask: mode must be threshold or keep, got {mode!r}")
    return torch.where(is_pseudo.view(-1, 1, 1, 1), kept, torch.ones_like(kept))


def kept_count(n: int, drop: float) -> int:
    """⌈(1 − drop)·n⌉, robust to the float error of 1 − drop (0.9·10 is 9.000000000000002)."""
    return min(n, int(np.ceil((1.0 - drop) * n - 1e-9)))


def loss_filter_mask(pred: Tensor, gt: Tensor, valid: Tensor, is_pseudo: Tensor, drop: float) -> Tensor:
    """N×1×H×W bool: ``loss.pseudo_drop_top`` = ``drop`` applied to ``valid`` (see the module
    docstring); GT images keep ``valid`` as it is."""
    with torch.no_grad():
        err = (torch.log(torch.where(valid, gt.float(), torch.ones_like(gt, dtype=torch.float32)))
               - torch.log(pred.float().clamp_min(PRED_MIN))).abs()
        kept = valid.clone()
        for i in torch.nonzero(is_pseudo).flatten().tolist():
            v = valid[i].flatten()
            idx = torch.nonzero(v).flatten()
            k = kept_count(int(idx.numel()), drop)
            if k == idx.numel():
                continue
            e = err[i].flatten()[idx]
            # a stable order (error, then position) keeps exactly k pixels, ties included
            order = torch.argsort(e, stable=True)
            row = torch.zeros_like(v)
            row[idx[order[:k]]] = True
            kept[i] = row.view_as(kept[i])
    return kept


def coverage_mask(shape: tuple[int, ...], top_fraction: float, device: Any = None) -> Tensor:
    """N×1×H×W bool: False on the top ``top_fraction`` of the rows."""
    n, _, h, w = shape
    first = int(round(top_fraction * h))
    rows = torch.arange(h, device=device) >= first
    return rows.view(1, 1, h, 1).expand(n, 1, h, w)


def gt_top_row_fraction(split_dir: Path, quantile: float = 0.05, limit: int = 512) -> float:
    """The topmost row (as a fraction of the height) where the labeled set has GT: the
    ``quantile`` over images of each image's first row with a valid pixel."""
    from mde.format import iter_rows

    tops = []
    for i, row in enumerate(iter_rows(split_dir, columns=["depth", "height", "width"])):
        if i >= limit:
            break
        d = np.asarray(row["depth"])
        valid_rows = np.flatnonzero((d > 0).any(axis=-1))
        if valid_rows.size:
            tops.append(valid_rows[0] / d.shape[0])
    return float(np.quantile(tops, quantile)) if tops else 0.0


def batch_loss(pred: Tensor, gt: Tensor, is_pseudo: Tensor, lo: Any, top_fraction: float = 0.0,
               confidence: Tensor | None = None, pseudo_weight: float | None = None) -> Tensor:
    """The training loss of a batch under ``lo`` (the config's loss section). ``is_pseudo`` is a
    bool per image; ``top_fraction`` the rows left out of pseudo-labels (coverage);
    ``confidence`` the loader's N×1×H×W confidence map (needed unless loss.confidence is off);
    ``pseudo_weight`` the resolved loss.pseudo_weight (``Config.pseudo_weight()``; by default
    ``lo.pseudo_weight``, which must then be a number)."""
    kw = dict(form=lo.form, lam=lo.lam, alpha=lo.alpha, min_depth=lo.min_depth)
    if gt.dim() == pred.dim() - 1:
        gt = gt.unsqueeze(1)
    mode = getattr(lo, "confidence", "off")
    mask = None
    if top_fraction > 0 and bool(is_pseudo.any()):
        cover = coverage_mask(tuple(pred.shape), top_fraction, pred.device)
        keep_all = torch.ones_like(cover)
        mask = torch.where(is_pseudo.view(-1, 1, 1, 1), cover, keep_all)
    pixel_w = None
    if mode != "off" and bool(is_pseudo.any()):
        if confidence is None:
            raise ValueError(f"loss.confidence = {mode} needs the loader's confidence map")
        conf = confidence.to(pred.device).float()
        if conf.dim() == pred.dim() - 1:
            conf = conf.unsqueeze(1)
        if mode == "weight":
            w = torch.where(is_pseudo.view(-1, 1, 1, 1), conf, torch.ones_like(conf))
            pixel_w = w if mask is None else w * mask.to(w.dtype)
        else:
            valid = (gt > lo.min_depth) & torch.isfinite(gt)
            if mask is not None:
                valid = valid & mask
            kept = confidence_mask(conf, valid, is_pseudo, mode, threshold=float(lo.confidence_threshold),
                                   keep=float(lo.confidence_keep))
            mask = kept if mask is None else mask & kept
    drop = float(getattr(lo, "pseudo_drop_top", 0.0))
    if drop > 0 and bool(is_pseudo.any()):
        valid = (gt > lo.min_depth) & torch.isfinite(gt)
        if mask is not None:
            valid = valid & mask
        if pixel_w is not None:
            valid = valid & (pixel_w > 0)
        kept = loss_filter_mask(pred, gt, valid, is_pseudo, drop)
        mask = kept if mask is None else mask & kept
        if pixel_w is not None:
            pixel_w = pixel_w * kept.to(pixel_w.dtype)

    def pooled(p: Tensor, g: Tensor, m: Tensor | None, pw: Tensor | None) -> Tensor:
        if pw is not None:
            return weighted_silog(p, g, pw, **kw)[0]
        return silog_loss(p, g, mask=m, **kw)

    if lo.balance == "pooled":
        return pooled(pred, gt, mask, pixel_w)
    if pseudo_weight is None:  # "auto" without the data section to resolve it: weight 1
        pseudo_weight = 1.0 if lo.pseudo_weight == "auto" else float(lo.pseudo_weight)
    w_p = float(pseudo_weight)
    if lo.balance == "image":
        if pixel_w is not None:
            values, has = weighted_silog(pred, gt, pixel_w, per_image=True, **kw)
        else:
            values, has = per_image_silog(pred, gt, mask=mask, **kw)
        weights = torch.where(is_pseudo, torch.full_like(values, w_p), torch.ones_like(values)) * has.to(values.dtype)
        return (values * weights).sum() / weights.sum().clamp_min(1e-12)
    if lo.balance == "source":
        total = pred.sum() * 0.0  # keeps the graph when a source is absent
        for sel, scale in ((~is_pseudo, 1.0), (is_pseudo, w_p)):
            if bool(sel.any()):
                m = None if mask is None else mask[sel]
                pw = None if pixel_w is None else pixel_w[sel]
                total = total + scale * pooled(pred[sel], gt[sel], m, pw)
        return total
    raise ValueError(f"loss.balance must be pooled, image or source, got {lo.balance!r}")
