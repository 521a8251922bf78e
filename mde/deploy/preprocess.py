"""The checkpoint predictor's input pipeline in numpy, for running an exported model without torch.

:class:`mde.predictor.Predictor` scales a uint8 frame to [0, 1], resizes it with
``F.interpolate(mode="bilinear", align_corners=False, antialias=True)`` and normalises it with
ImageNet mean/std. The resize here computes the same weights: for output pixel ``i`` the centre
``c = (i + 0.5)·s`` in input pixels (``s = n_in / n_out``), a triangle filter of half-width
``max(s, 1)`` over the input pixel centres ``j + 0.5``, weights normalised to sum 1 over the pixels
inside the frame (which is also how plain bilinear treats the border when upsampling). It is
separable, so a frame is two matrix products, one per axis.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from mde.errors import InputError

__all__ = ["resize_weights", "resize_antialiased", "prepare_batch"]


@lru_cache(maxsize=16)
def resize_weights(n_in: int, n_out: int) -> np.ndarray:
    """``n_out × n_in`` float32 matrix of the antialiased bilinear resize along one axis."""
    scale = n_in / n_out
    support = max(scale, 1.0)
    centres = (np.arange(n_out, dtype=np.float64) + 0.5) * scale
    taps = np.arange(n_in, dtype=np.float64) + 0.5
    w = np.clip(1.0 - np.abs(taps[None, :] - centres[:, None]) / support, 0.0, None)
    w /= w.sum(axis=1, keepdims=True)
    return w.astype(np.float32)


def resize_antialiased(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``H × W × C`` float32 → ``h × w × C`` float32 (a copy when the size already matches)."""
    h, w = size
    a = np.asarray(image, dtype=np.float32)
    if a.shape[:2] == (h, w):
        return a.copy()
    rows = np.tensordot(resize_weights(a.shape[0], h), a, axes=(1, 0))  # h × W × C
    return np.ascontiguousarray(np.tensordot(rows, resize_weights(a.shape[1], w), axes=(1, 1)).transpose(0, 2, 1))


def prepare_batch(images: Sequence[np.ndarray], size: tuple[int, int], mean: Sequence[float],
                  std: Sequence[float]) -> np.ndarray:
    """``N × 3 × h × w`` float32 network input from ``H × W × 3`` uint8 RGB frames."""
    m = np.asarray(mean, np.float32).reshape(1, 1, 3)
    s = np.asarray(std, np.float32).reshape(1, 1, 3)
    out = []
    for img in images:
        a = np.asarray(img)
        if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
            raise InputError(f"expected an H×W×3 uint8 RGB image, got {a.dtype} {a.shape}")
        x = resize_antialiased(a.astype(np.float32) / np.float32(255.0), size)
        out.append(((x - m) / s).transpose(2, 0, 1))
    return np.ascontiguousarray(np.stack(out), dtype=np.float32)
