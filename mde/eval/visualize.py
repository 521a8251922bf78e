"""Colour coding of depth, sparse GT and error maps (uint8 RGB arrays; no figures).

* Depth: a matplotlib colormap (``magma`` by default) on **inverse** depth, so near is bright;
  the range is ``[min, 95th percentile]`` of the inverse depth unless given (pass the same range
  to compare models).
* Sparse GT: the same coding at valid pixels, black elsewhere, dilated for visibility.
* Error: per valid GT pixel, ``abs_rel`` = |d − d*|/d* (default, range 0–0.3) or ``abs`` =
  |d − d*| in metres (the thesis's Fig. 4.6, range 0–10 m), colour coded with ``turbo`` on black.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mde.errors import InputError
from mde.scoring.metrics import MAX_DEPTH, MIN_DEPTH, clamp_prediction, valid_mask

__all__ = [
    "ERROR_KINDS",
    "inverse_depth_range",
    "colorize_depth",
    "colorize_sparse_depth",
    "error_map",
    "colorize_error",
    "dilate",
    "hstack",
    "vstack",
]

ERROR_KINDS = {"abs_rel": 0.3, "abs": 10.0}  # kind → default colour-scale maximum


def _cmap(name: str):  # noqa: ANN202
    import matplotlib

    return matplotlib.colormaps[name]


def _to_rgb(values01: np.ndarray, cmap: str) -> np.ndarray:
    rgba = _cmap(cmap)(np.clip(values01, 0.0, 1.0))
    return (rgba[..., :3] * 255.0 + 0.5).astype(np.uint8)


def inverse_depth_range(depths: Sequence[np.ndarray], percentile: float = 95.0) -> tuple[float, float]:
    """``(vmin, vmax)`` of inverse depth pooled over ``depths`` (valid, positive values)."""
    inv = np.concatenate([1.0 / clamp_prediction(d).ravel() for d in depths])
    return float(inv.min()), float(max(np.percentile(inv, percentile), inv.min() + 1e-6))


def colorize_depth(
    depth: np.ndarray, cmap: str = "magma", vrange: tuple[float, float] | None = None
) -> np.ndarray:
    """``H × W × 3`` uint8 colour coding of a dense depth map (metres) on inverse depth."""
    inv = 1.0 / clamp_prediction(depth)
    vmin, vmax = vrange if vrange is not None else inverse_depth_range([depth])
    return _to_rgb((inv - vmin) / max(vmax - vmin, 1e-12), cmap)


def dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """Square max-dilation of a boolean mask (pure numpy)."""
    if radius <= 0:
        return mask
    h, w = mask.shape
    p = np.pad(mask, radius)
    out = np.zeros_like(mask)
    for dy in range(2 * radius + 1):
        for dx in range(2 * radius + 1):
            out |= p[dy:dy + h, dx:dx + w]
    return out


def _spread(values: np.ndarray, mask: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Fill pixels near valid ones with the value of a valid neighbour (for display only)."""
    if radius <= 0:
        return values, mask
    h, w = mask.shape
    vals = np.where(mask, values, np.nan)
    p = np.pad(vals, radius, constant_values=np.nan)
    out = vals.copy()
    for dy in range(2 * radius + 1):
        for dx in range(2 * radius + 1):
            cand = p[dy:dy + h, dx:dx + w]
            fill = np.isnan(out) & ~np.isnan(cand)
            out[fill] = cand[fill]
    ok = ~np.isnan(out)
    return np.where(ok, out, 0.0), ok


def colorize_sparse_depth(
    gt: np.ndarray,
    cmap: str = "magma",
    vrange: tuple[float, float] | None = None,
    radius: int = 1,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
) -> np.ndarray:
    """Sparse GT coded like :func:`colorize_depth` at valid pixels (dilated by ``radius``),
    black elsewhere."""
    mask = valid_mask(gt, min_depth, max_depth)
    if vrange is None:
        vrange = inverse_depth_range([gt[mask]]) if mask.any() else (0.0, 1.0)
    vals, ok = _spread(np.where(mask, gt, 1.0).astype(np.float64), mask, radius)
    rgb = colorize_depth(np.where(ok, vals, 1.0), cmap, vrange)
    rgb[~ok] = 0
    return rgb


def error_map(
    pred: np.ndarray,
    gt: np.ndarray,
    kind: str = "abs_rel",
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
) -> tuple[np.ndarray, np.ndarray]:
    """``(error, valid)``: per-pixel error (NaN off the valid GT) of a prediction on the GT grid."""
    if kind not in ERROR_KINDS:
        raise ValueError(f"error kind must be one of {tuple(ERROR_KINDS)}, got {kind!r}")
    if pred.shape != gt.shape:
        raise InputError(f"prediction {pred.shape} and GT {gt.shape} differ in shape")
    mask = valid_mask(gt, min_depth, max_depth)
    p = clamp_prediction(pred, min_depth, max_depth)
    g = np.where(mask, gt, 1.0).astype(np.float64)
    err = np.abs(p - g)
    if kind == "abs_rel":
        err = err / g
    return np.where(mask, err, np.nan), mask


def colorize_error(
    pred: np.ndarray,
    gt: np.ndarray,
    kind: str = "abs_rel",
    vmax: float | None = None,
    cmap: str = "turbo",
    radius: int = 1,
) -> np.ndarray:
    """Colour-coded error map on black: 0 → dark blue … ``vmax`` (default per kind) → dark red."""
    err, mask = error_map(pred, gt, kind)
    vmax = ERROR_KINDS[kind] if vmax is None else vmax
    vals, ok = _spread(np.nan_to_num(err), mask, radius)
    rgb = _to_rgb(vals / vmax, cmap)
    rgb[~ok] = 0
    return rgb


def _same(arrs: Sequence[np.ndarray], axis: int) -> None:
    sizes = {a.shape[1 - axis] for a in arrs}
    if len(sizes) != 1:
        raise ValueError(f"panels differ in size: {[a.shape for a in arrs]}")


def hstack(panels: Sequence[np.ndarray], gap: int = 0) -> np.ndarray:
    """Panels left to right (equal heights), optional white gap."""
    _same(panels, 1)
    parts: list[np.ndarray] = []
    for i, p in enumerate(panels):
        if i and gap:
            parts.append(np.full((p.shape[0], gap, 3), 255, np.uint8))
        parts.append(p)
    return np.concatenate(parts, axis=1)


def vstack(panels: Sequence[np.ndarray], gap: int = 0) -> np.ndarray:
    """Panels top to bottom (equal widths), optional white gap."""
    _same(panels, 0)
    parts: list[np.ndarray] = []
    for i, p in enumerate(panels):
        if i and gap:
            parts.append(np.full((gap, p.shape[1], 3), 255, np.uint8))
        parts.append(p)
    return np.concatenate(parts, axis=0)
