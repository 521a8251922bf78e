"""Depth metrics (SPEC §3; thesis eq. 4.1–4.5), computed in float64.

Per image, over the *valid* pixels (``min_depth < gt < max_depth``, strict, inside the protocol's
crop box), after clamping the prediction to ``[min_depth, max_depth]`` with NaN → ``min_depth`` and
±inf → the nearest bound:

``abs_rel``   mean(|d − d*| / d*)
``sq_rel``    mean((d − d*)² / d*)
``rmse``      √mean((d − d*)²)
``rmse_log``  √mean((ln d − ln d*)²)
``a1..a3``    fraction with max(d/d*, d*/d) < 1.25ᵏ
``silog``     100·√(mean e² − (mean e)²), e = ln d − ln d*
``log10``     mean(|log₁₀ d − log₁₀ d*|)

The table figure is the **macro** mean over images (the thesis and monodepth2/BTS). The **micro**
figures pool all valid pixels of all images first (iDisc); for the root metrics that means the root
of the pooled mean.

Median scaling (off by default; only for relative-depth models): per image the prediction is
multiplied by median(d*)/median(d) over the valid pixels, then clamped again.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "METRIC_NAMES",
    "TABLE_METRICS",
    "LOWER_IS_BETTER",
    "MIN_DEPTH",
    "MAX_DEPTH",
    "clamp_prediction",
    "valid_mask",
    "compute_metrics",
    "PixelSums",
    "image_pixel_sums",
    "pixel_sums",
    "mean_of",
    "MetricAccumulator",
]

MIN_DEPTH = 1e-3
MAX_DEPTH = 80.0

METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "silog", "log10")
# The seven columns of the thesis's tables, in order.
TABLE_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
# δ accuracies (a1..a3) are higher-is-better; every error (abs_rel included) lower-is-better.
LOWER_IS_BETTER = {m: m not in ("a1", "a2", "a3") for m in METRIC_NAMES}


def clamp_prediction(
    pred: np.ndarray, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH
) -> np.ndarray:
    """float64 copy of ``pred`` clamped to ``[min_depth, max_depth]``; NaN → ``min_depth``,
    +inf → ``max_depth``, −inf → ``min_depth``."""
    out = np.array(pred, dtype=np.float64, copy=True)
    out[np.isnan(out)] = min_depth
    np.clip(out, min_depth, max_depth, out=out)
    return out


def valid_mask(
    gt: np.ndarray,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
    region: np.ndarray | None = None,
) -> np.ndarray:
    """``min_depth < gt < max_depth`` (strict; NaN is invalid), and-ed with ``region`` if given."""
    gt = np.asarray(gt)
    with np.errstate(invalid="ignore"):
        mask = (gt > min_depth) & (gt < max_depth)
    if region is not None:
        if region.shape != gt.shape:
            raise ValueError(f"region mask {region.shape} does not match GT {gt.shape}")
        mask &= region
    return mask


@dataclass
class PixelSums:
    """Sufficient statistics of one image's valid pixels; sums add across images (micro)."""

    n: int = 0
    abs_rel: float = 0.0
    sq_rel: float = 0.0
    sq: float = 0.0
    log_sq: float = 0.0
    a1: int = 0
    a2: int = 0
    a3: int = 0
    log_e: float = 0.0
    log10: float = 0.0

    def __iadd__(self, other: PixelSums) -> PixelSums:
        for f in self.__dataclass_fields__:
            setattr(self, f, getattr(self, f) + getattr(other, f))
        return self

    def metrics(self) -> dict[str, float]:
        """The metrics of the pooled pixels (for one image: that image's metrics)."""
        n = self.n
        if n == 0:
            raise ValueError("no valid pixels")
        mean_e = self.log_e / n
        mean_e2 = self.log_sq / n
        # Guard the tiny negative that cancellation can produce for a constant log ratio.
        var = max(mean_e2 - mean_e * mean_e, 0.0)
        return {
            "abs_rel": self.abs_rel / n,
            "sq_rel": self.sq_rel / n,
            "rmse": math.sqrt(self.sq / n),
            "rmse_log": math.sqrt(mean_e2),
            "a1": self.a1 / n,
            "a2": self.a2 / n,
            "a3": self.a3 / n,
            "silog": 100.0 * math.sqrt(var),
            "log10": self.log10 / n,
        }


def pixel_sums(pred: np.ndarray, gt: np.ndarray) -> PixelSums:
    """Statistics of already-masked 1-D float64 arrays."""
    diff = pred - gt
    e = np.log(pred) - np.log(gt)
    ratio = np.maximum(pred / gt, gt / pred)
    return PixelSums(
        n=int(gt.size),
        abs_rel=float(np.sum(np.abs(diff) / gt)),
        sq_rel=float(np.sum(diff * diff / gt)),
        sq=float(np.sum(diff * diff)),
        log_sq=float(np.sum(e * e)),
        a1=int(np.count_nonzero(ratio < 1.25)),
        a2=int(np.count_nonzero(ratio < 1.25**2)),
        a3=int(np.count_nonzero(ratio < 1.25**3)),
        log_e=float(np.sum(e)),
        log10=float(np.sum(np.abs(np.log10(pred) - np.log10(gt)))),
    )


def image_pixel_sums(
    pred: np.ndarray,
    gt: np.ndarray,
    region: np.ndarray | None = None,
    *,
    median_scaling: bool = False,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
) -> tuple[PixelSums, float | None] | None:
    """Pixel statistics of one image, and the median ratio if median scaling was applied.

    ``pred`` and ``gt`` are ``H × W`` in metres on the same grid. Returns None when the image has
    no valid pixel (the caller reports it; it is never scored as zero).
    """
    pred = np.asarray(pred)
    gt = np.asarray(gt)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and GT {gt.shape} differ in shape")
    mask = valid_mask(gt, min_depth, max_depth, region)
    if not mask.any():
        return None
    g = gt[mask].astype(np.float64)
    p = clamp_prediction(pred[mask], min_depth, max_depth)
    ratio = None
    if median_scaling:
        ratio = float(np.median(g) / np.median(p))
        p = np.clip(p * ratio, min_depth, max_depth)
    return pixel_sums(p, g), ratio


def compute_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    region: np.ndarray | None = None,
    *,
    median_scaling: bool = False,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
) -> dict[str, float] | None:
    """Per-image metrics (dict keyed by :data:`METRIC_NAMES`), or None if no pixel is valid."""
    res = image_pixel_sums(
        pred, gt, region, median_scaling=median_scaling, min_depth=min_depth, max_depth=max_depth
    )
    return None if res is None else res[0].metrics()


@dataclass
class MetricAccumulator:
    """Collects per-image results; :meth:`macro` is the table figure, :meth:`micro` the pooled one."""

    keys: list[str] = field(default_factory=list)
    per_image: list[dict[str, float]] = field(default_factory=list)
    n_pixels: list[int] = field(default_factory=list)
    median_ratios: list[float] = field(default_factory=list)
    pooled: PixelSums = field(default_factory=PixelSums)

    def add(self, key: str, sums: PixelSums, median_ratio: float | None = None) -> dict[str, float]:
        m = sums.metrics()
        self.keys.append(key)
        self.per_image.append(m)
        self.n_pixels.append(sums.n)
        if median_ratio is not None:
            self.median_ratios.append(median_ratio)
        self.pooled += sums
        return m

    def __len__(self) -> int:
        return len(self.per_image)

    def macro(self) -> dict[str, float]:
        """Mean over images of the per-image metrics (NaN-free; raises if empty)."""
        if not self.per_image:
            raise ValueError("no image was scored")
        return {k: float(np.mean([m[k] for m in self.per_image], dtype=np.float64)) for k in METRIC_NAMES}

    def micro(self) -> dict[str, float]:
        """Metrics over all valid pixels of all images pooled."""
        return self.pooled.metrics()


def mean_of(rows: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Macro mean of metric dicts (helper for callers that keep their own per-image lists)."""
    rows = list(rows)
    if not rows:
        raise ValueError("no rows")
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
