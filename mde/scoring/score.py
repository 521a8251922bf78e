"""Per-image scoring of depth predictions against GT under the KITTI protocols' crops.

The pure core that training's validation and ``mde evaluate`` share (numpy only): a prediction is
resized bilinearly to the GT's grid (values unchanged) and every requested protocol's crop box is
scored on that one prediction; frames with no valid GT pixel inside a protocol's box are reported
per protocol and excluded from it. Reading the test split is :mod:`mde.scoring.testset`; running a
model over it and the per-model record are :mod:`mde.eval.evaluate`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from mde.errors import InputError
from mde.scoring import crops
from mde.scoring.metrics import MAX_DEPTH, MIN_DEPTH, MetricAccumulator, image_pixel_sums
from mde.scoring.resize import resize_bilinear

__all__ = ["ProtocolResult", "Scorer", "expand_protocols", "prediction_hw", "score_frames"]


def expand_protocols(names: Iterable[str] | str | None) -> tuple[str, ...]:
    """Validate protocol names; ``all`` expands to every protocol; duplicates are dropped."""
    if names is None:
        return ("garg",)
    if isinstance(names, str):
        names = [names]
    out: list[str] = []
    for n in names:
        for p in crops.PROTOCOLS if n == "all" else (n,):
            if p not in crops.PROTOCOLS:
                raise ValueError(f"unknown protocol {p!r}; choose from {crops.PROTOCOLS} or 'all'")
            if p not in out:
                out.append(p)
    if not out:
        raise ValueError("no protocol given")
    return tuple(out)


@dataclass
class ProtocolResult:
    """One protocol's figures for one model, plus everything needed to state the protocol."""

    protocol: str
    crop: str
    gt_variant: str
    n_images: int
    averaging: str
    min_depth: float
    cap: float
    median_scaling: bool
    flip: bool
    metrics: dict[str, float]
    micro: dict[str, float]
    n_pixels: int
    excluded_empty: list[str] = field(default_factory=list)
    median_ratio: dict[str, float] | None = None
    per_image: list[dict[str, Any]] | None = None
    # Protocols that define validity differently from `min_depth < d* < cap` state it here
    # (the caption prints it instead); extra_metrics are further columns in `metrics` (e.g.
    # KITTI 2015's d1_all); notes are further caption facts (focal length, baseline, ...).
    valid_rule: str | None = None
    extra_metrics: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["n_excluded_empty"] = len(self.excluded_empty)
        if d["per_image"] is None:
            del d["per_image"]
        return d


def prediction_hw(key: str, pred: np.ndarray) -> np.ndarray:
    """A prediction as an H×W array (a 1×H×W one squeezed); anything else is an InputError."""
    pred = np.asarray(pred)
    if pred.ndim == 3 and pred.shape[0] == 1:
        pred = pred[0]
    if pred.ndim != 2:
        raise InputError(f"prediction for {key!r} has shape {pred.shape}; expected H×W")
    return pred


class Scorer:
    """Accumulates every protocol for a stream of (key, prediction, gt) frames."""

    def __init__(
        self,
        protocols: Sequence[str],
        *,
        median_scaling: bool,
        min_depth: float,
        max_depth: float,
        keep_per_image: bool,
    ) -> None:
        self.protocols = tuple(protocols)
        self.median_scaling = median_scaling
        self.min_depth = min_depth
        self.max_depth = max_depth
        self.keep_per_image = keep_per_image
        self.acc = {p: MetricAccumulator() for p in self.protocols}
        self.empty: dict[str, list[str]] = {p: [] for p in self.protocols}
        self._masks: dict[tuple[str, int, int], np.ndarray] = {}

    def _mask(self, protocol: str, h: int, w: int) -> np.ndarray:
        k = (protocol, h, w)
        if k not in self._masks:
            self._masks[k] = crops.protocol_mask(protocol, h, w)
        return self._masks[k]

    def add(self, key: str, pred: np.ndarray, gt: np.ndarray) -> None:
        pred = prediction_hw(key, pred)
        h, w = gt.shape
        full = resize_bilinear(pred, (h, w))
        for p in self.protocols:
            res = image_pixel_sums(
                full, gt, self._mask(p, h, w), median_scaling=self.median_scaling,
                min_depth=self.min_depth, max_depth=self.max_depth,
            )
            if res is None:
                self.empty[p].append(key)
                continue
            self.acc[p].add(key, res[0], res[1])

    def results(self, gt_variant: str, flip: bool) -> dict[str, ProtocolResult]:
        out = {}
        for p in self.protocols:
            acc = self.acc[p]
            if len(acc) == 0:
                raise InputError(f"protocol {p!r}: no frame has a valid GT pixel to score")
            ratios = None
            if self.median_scaling and acc.median_ratios:
                r = np.asarray(acc.median_ratios)
                ratios = {"mean": float(r.mean()), "std": float(r.std()),
                          "median": float(np.median(r))}
            per_image = None
            if self.keep_per_image:
                per_image = [
                    {"key": k, "n_pixels": n, **m}
                    for k, n, m in zip(acc.keys, acc.n_pixels, acc.per_image)
                ]
            out[p] = ProtocolResult(
                protocol=p,
                crop=crops.PROTOCOL_DESCRIPTIONS[p],
                gt_variant=gt_variant,
                n_images=len(acc),
                averaging="macro",
                min_depth=self.min_depth,
                cap=self.max_depth,
                median_scaling=self.median_scaling,
                flip=flip,
                metrics=acc.macro(),
                micro=acc.micro(),
                n_pixels=int(sum(acc.n_pixels)),
                excluded_empty=list(self.empty[p]),
                median_ratio=ratios,
                per_image=per_image,
            )
        return out


def score_frames(
    frames: Iterable[tuple[str, np.ndarray, np.ndarray]],
    *,
    protocols: Iterable[str] | str = ("garg",),
    median_scaling: bool = False,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
    gt_variant: str = "unknown",
    flip: bool = False,
    keep_per_image: bool = False,
) -> dict[str, ProtocolResult]:
    """Score in-memory ``(key, prediction, gt)`` triples (GT in metres on its native grid)."""
    scorer = Scorer(expand_protocols(protocols), median_scaling=median_scaling,
                     min_depth=min_depth, max_depth=max_depth, keep_per_image=keep_per_image)
    for key, pred, gt in frames:
        scorer.add(key, pred, np.asarray(gt))
    return scorer.results(gt_variant, flip)
