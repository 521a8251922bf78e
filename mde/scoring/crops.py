"""Evaluation crop boxes (SPEC §2.5 and §3).

All boxes are half-open ``[top, bottom) × [left, right)`` in **full-frame** pixel coordinates of an
``H × W`` KITTI frame. The Garg and Eigen boxes are fractions of the frame truncated with ``int()``,
as every reference implementation does; the KB (KITTI benchmark) crop is a fixed 352×1216 window
anchored at the bottom and centred horizontally. The boxes themselves come from the Rust core
(``mde._native.crop_box``, ``rust/mde-core/src/crop.rs``), the one place their fractions are
written down, so evaluation scores the pixels the data pipeline crops.

Protocols (what pixels are scored):

``garg``     Garg box on the full frame (mde's primary protocol; BTS README, monodepth2 ``eigen``).
``kb-garg``  KB crop first, then the Garg fractions applied to the 352×1216 crop (BTS training loop,
             AdaBins, NeWCRFs, …). Expressed here as the equivalent box in full-frame coordinates.
``eigen``    Eigen rows on the full frame, Garg columns.
``none``     The whole frame.
"""

from __future__ import annotations

from typing import Any, NamedTuple, cast

import numpy as np

__all__ = [
    "Box",
    "PROTOCOLS",
    "PROTOCOL_DESCRIPTIONS",
    "garg_box",
    "eigen_box",
    "kb_crop_box",
    "kb_garg_box",
    "protocol_box",
    "protocol_mask",
]

PROTOCOLS = ("garg", "kb-garg", "eigen", "none")
PROTOCOL_DESCRIPTIONS = {
    "garg": "Garg box on the full frame",
    "kb-garg": "KB crop (352x1216) first, then Garg fractions on the crop",
    "eigen": "Eigen box on the full frame (Eigen rows, Garg columns)",
    "none": "full frame, no crop",
}


class Box(NamedTuple):
    """Half-open pixel box ``rows [top, bottom) × cols [left, right)``."""

    top: int
    bottom: int
    left: int
    right: int

    @property
    def height(self) -> int:
        return self.bottom - self.top

    @property
    def width(self) -> int:
        return self.right - self.left

    @property
    def slices(self) -> tuple[slice, slice]:
        """``(rows, cols)`` for indexing a 2-D array: ``a[box.slices]``."""
        return slice(self.top, self.bottom), slice(self.left, self.right)

    def shifted(self, dy: int, dx: int) -> Box:
        return Box(self.top + dy, self.bottom + dy, self.left + dx, self.right + dx)


def _check_size(height: int, width: int) -> None:
    if int(height) <= 0 or int(width) <= 0:
        raise ValueError(f"frame size must be positive, got {height}x{width}")


def _native_box(name: str, height: int, width: int) -> Box:
    from mde import _native

    _check_size(height, width)
    # the core names an unknown crop in its InputError; InputError on a smaller frame too
    return Box(*_native.crop_box(cast(Any, name), int(height), int(width)))


def garg_box(height: int, width: int) -> Box:
    """Garg et al. crop of an ``height × width`` frame (375×1242 → rows 153:371, cols 44:1197)."""
    return _native_box("garg", height, width)


def eigen_box(height: int, width: int) -> Box:
    """Eigen et al. crop: Eigen rows, Garg columns (375×1242 → rows 124:342, cols 44:1197)."""
    return _native_box("eigen", height, width)


def kb_crop_box(height: int, width: int) -> Box:
    """KITTI-benchmark crop: 352×1216 with ``top = H − 352`` and ``left = (W − 1216) // 2``
    (InputError on a smaller frame)."""
    return _native_box("kb", height, width)


def kb_garg_box(height: int, width: int) -> Box:
    """``kb-garg``: Garg fractions of the 352×1216 KB crop (rows 143:349, cols 43:1172 inside it),
    returned in full-frame coordinates (375×1242 → rows 166:372, cols 56:1185)."""
    kb = kb_crop_box(height, width)
    return garg_box(kb.height, kb.width).shifted(kb.top, kb.left)


def protocol_box(protocol: str, height: int, width: int) -> Box:
    """The full-frame box scored by ``protocol`` (one of :data:`PROTOCOLS`)."""
    if protocol == "garg":
        return garg_box(height, width)
    if protocol == "kb-garg":
        return kb_garg_box(height, width)
    if protocol == "eigen":
        return eigen_box(height, width)
    if protocol == "none":
        _check_size(height, width)
        return Box(0, int(height), 0, int(width))
    raise ValueError(f"unknown protocol {protocol!r}; choose one of {PROTOCOLS}")


def protocol_mask(protocol: str, height: int, width: int) -> np.ndarray:
    """Boolean ``H × W`` mask, True inside :func:`protocol_box`."""
    mask = np.zeros((int(height), int(width)), dtype=bool)
    mask[protocol_box(protocol, height, width).slices] = True
    return mask
