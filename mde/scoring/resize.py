"""Bilinear resize of a dense depth map to the GT grid, in numpy (no torch needed).

Semantics equal ``torch.nn.functional.interpolate(mode="bilinear", align_corners=False,
antialias=False)``: half-pixel centres, source coordinates clamped at the border. Values are
interpolated, never rescaled (a 256×512 prediction in metres stays in metres at 375×1242).
"""

from __future__ import annotations

import numpy as np

__all__ = ["resize_bilinear", "resize_to"]


def _axis(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    scale = n_in / n_out
    src = (np.arange(n_out, dtype=np.float64) + 0.5) * scale - 0.5
    src = np.maximum(src, 0.0)
    i0 = np.minimum(np.floor(src).astype(np.intp), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    w = src - i0
    return i0, i1, w


def resize_bilinear(a: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize a 2-D array to ``size = (H, W)`` (float64 result). Returns a float64 copy when the
    size already matches."""
    a = np.asarray(a)
    if a.ndim != 2:
        raise ValueError(f"expected a 2-D depth map, got shape {a.shape}")
    h, w = int(size[0]), int(size[1])
    if h <= 0 or w <= 0:
        raise ValueError(f"bad target size {size}")
    src = a.astype(np.float64, copy=False)
    if src.shape == (h, w):
        return src.copy()
    r0, r1, wr = _axis(src.shape[0], h)
    c0, c1, wc = _axis(src.shape[1], w)
    rows = src[r0] * (1.0 - wr)[:, None] + src[r1] * wr[:, None]
    return rows[:, c0] * (1.0 - wc)[None, :] + rows[:, c1] * wc[None, :]


def resize_to(pred: np.ndarray, like: np.ndarray) -> np.ndarray:
    """Resize ``pred`` to the shape of ``like`` (the GT)."""
    return resize_bilinear(pred, like.shape[:2])
