"""The stereo photometric term of a *depth* network (``train.objective = hybrid``, issue 21).

A depth model predicts metric depth Z of the left view; its stereo partner is the right view of
the same rectified rig, so the disparity the depth implies is ``d = fx·B / Z`` pixels, or
``(fx/W)·B / Z`` as a fraction of the width W (invariant under resizing, so the prepared rows'
``fx``/``width`` serve at any training size). The left view is then reconstructed from the
right one, ``Ĩ_l(x) = I_r(x − d(x))`` (bilinear, horizontal only, :func:`mde.stereo.warp_left`),
and scored with Monodepth's appearance term ``α · DSSIM + (1 − α) · L1`` (α 0.85, 3×3 SSIM).

Pixels whose sample position falls outside the right image are left out of both means: there
the reconstruction repeats the border column (:func:`mde.stereo.sample_horizontal`), which says
nothing about the depth. A 3×3 SSIM window counts only when all nine of its pixels are inside.

With ``scales`` n > 1 (``loss.photometric_scales``) the appearance term is also computed on the
views and the disparity area-downsampled by 2, 4, … 2^(n−1) and averaged over the n scales. The
depth head has one output, so the coarse scales see that same depth averaged: where a pixel's
disparity is a pixel or less (the top of a 64×128 frame), a match at half or a quarter of the
size still moves it, and the mean of the fine scale's gradient alone does not.

The regulariser is Monodepth's edge-aware smoothness on the *mean-normalised* disparity
``d / mean(d)`` per image (Monodepth2's normalisation), so it does not pull the depth scale, which
the lidar and pseudo-label terms fix; it is taken at the full size only.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from mde.stereo.loss import dssim, smoothness_loss, warp_left

__all__ = ["DepthPhotometric", "depth_to_disparity", "depth_photometric", "scales_fit"]

DEPTH_MIN = 1e-3  # the depth head's sigmoid can reach 0 in low precision


class DepthPhotometric(NamedTuple):
    """The photometric term (appearance over the in-bounds pixels), the smoothness term, and
    the fraction of pixels that were in bounds (a diagnostic; 0-d tensors)."""

    photometric: Tensor
    smoothness: Tensor
    inside: Tensor


def depth_to_disparity(depth: Tensor, fx_over_width: Tensor, baseline: Tensor) -> Tensor:
    """N×1×H×W metric depth → disparity as a fraction of the width, ``(fx/W)·B / Z``;
    ``fx_over_width`` and ``baseline`` hold one value per image."""
    k = (fx_over_width.to(depth.dtype) * baseline.to(depth.dtype)).view(-1, 1, 1, 1)
    return k / depth.clamp_min(DEPTH_MIN)


def _masked_mean(value: Tensor, mask: Tensor) -> Tensor:
    m = mask.to(value.dtype)
    return (value * m).sum() / m.sum().clamp_min(1.0)


def scales_fit(height: int, width: int, scales: int) -> bool:
    """Whether ``scales`` photometric scales of a ``height`` × ``width`` image leave at least the
    3×3 SSIM window at the coarsest."""
    return scales >= 1 and (height >> (scales - 1)) >= 3 and (width >> (scales - 1)) >= 3


def _appearance(disp: Tensor, il: Tensor, ir: Tensor, alpha: float) -> tuple[Tensor, Tensor]:
    """(masked appearance term, in-bounds mask) of the left view rebuilt from ``ir`` with ``disp``."""
    w = il.shape[-1]
    x = torch.arange(w, device=il.device, dtype=disp.dtype).view(1, 1, 1, w) - disp * w
    inside = ((x >= 0) & (x <= w - 1)).to(torch.float32)
    est = warp_left(ir, disp)
    l1 = (il - est).abs().mean(dim=1, keepdim=True)
    ds = dssim(est, il).mean(dim=1, keepdim=True)  # (H−2)×(W−2): valid 3×3 positions
    inside3 = -F.max_pool2d(-inside, 3, 1)  # a window counts when all nine pixels are inside
    return alpha * _masked_mean(ds, inside3) + (1.0 - alpha) * _masked_mean(l1, inside), inside


def depth_photometric(depth: Tensor, left: Tensor, right: Tensor, fx_over_width: Tensor, baseline: Tensor,
                      *, alpha: float = 0.85, smoothness_axes: str = "xy", scales: int = 1) -> DepthPhotometric:
    """The left view reconstructed from ``right`` with the disparity of ``depth`` (see the module
    docstring). ``left``/``right`` are N×3×H×W RGB in [0, 1], ``depth`` N×1×H×W metres at the same
    size. Computed in fp32, also under autocast. ``inside`` is the full size's in-bounds share."""
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must be N×1×H×W, got {tuple(depth.shape)}")
    if left.shape != right.shape or left.shape[0] != depth.shape[0] or left.shape[-2:] != depth.shape[-2:]:
        raise ValueError(f"left {tuple(left.shape)}, right {tuple(right.shape)} and depth {tuple(depth.shape)} "
                         "must share N, H and W")
    h, w = left.shape[-2:]
    if not scales_fit(h, w, scales):
        raise ValueError(f"{scales} photometric scales of a {h}×{w} image leave less than 3×3 at the coarsest")
    with torch.autocast(device_type=left.device.type, enabled=False):
        z, il, ir = depth.float(), left.float(), right.float()
        disp = depth_to_disparity(z, fx_over_width.float(), baseline.float())
        photometric, inside = _appearance(disp, il, ir, alpha)
        for s in range(1, scales):
            size = (h >> s, w >> s)
            down = [F.interpolate(t, size=size, mode="area") for t in (disp, il, ir)]
            photometric = photometric + _appearance(down[0], down[1], down[2], alpha)[0]
        photometric = photometric / scales
        norm = disp / disp.mean(dim=(2, 3), keepdim=True).clamp_min(1e-12)
        smooth = smoothness_loss(norm, il, smoothness_axes)
    return DepthPhotometric(photometric, smooth, inside.mean())
