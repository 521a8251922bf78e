"""Monodepth's stereo self-supervised objective (Godard et al. 2017; thesis Table 4.5).

From the **left** image the network predicts a left and a right disparity at four scales
(``0.3 · sigmoid``, as a fraction of the image width; scale s has size H/2^s × W/2^s). Per scale
and per view:

* **appearance**: ``α · mean((1 − SSIM(I, Ĩ)) / 2) + (1 − α) · mean(|I − Ĩ|)``, α = 0.85, SSIM over
  3×3 windows (valid positions only, so the SSIM map is (h−2)×(w−2)); Ĩ is the *other* view
  sampled with the disparity, bilinear and horizontal only:
  ``Ĩ_l(x) = I_r(x − d_l(x)·w)`` and ``Ĩ_r(x) = I_l(x + d_r(x)·w)``; a position beyond the
  border reads the border pixel (mde's choice: Monodepth's bilinear sampler reads zeros there);
* **edge-aware smoothness**: ``mean(|∂_x d| · exp(−mean_c |∂_x I|))`` (+ the same along y),
  weighted ``0.1 / 2^s``;
* **left-right consistency**: ``mean(|d_l − d_r sampled with d_l|)`` and the mirrored term for
  d_r, weight 1.0.

The images of scale s are the inputs area-downsampled to the disparity's size. The total is
``Σ_s Σ_views appearance + 0.1 · Σ_s Σ_views smoothness / 2^s + 1.0 · Σ_s Σ_views lr``.

Images are RGB in [0, 1], **not** ImageNet-normalised: normalise the network's input, not the
loss's. The formulas and constants are Monodepth's; the code is written from them.

Monodepth's published code concatenates the x and y smoothness lists and then reads only the
first four entries, so it trains with the x term alone (mrharicot/monodepth PR #206);
``smoothness_axes="x"`` reproduces that, the default ``"xy"`` is the paper's formula.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "StereoLossConfig",
    "StereoLossTerms",
    "StereoLoss",
    "stereo_loss",
    "ssim",
    "dssim",
    "appearance_loss",
    "sample_horizontal",
    "warp_left",
    "warp_right",
    "image_pyramid",
    "smoothness_loss",
    "lr_consistency_loss",
    "split_disparities",
]

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


@dataclass(frozen=True)
class StereoLossConfig:
    """Monodepth's loss hyper-parameters (its defaults)."""

    alpha: float = 0.85  # SSIM share of the appearance term
    smoothness_weight: float = 0.1  # divided by 2^s at scale s
    lr_weight: float = 1.0
    scales: int = 4
    smoothness_axes: str = "xy"  # "x" = Monodepth's released code (see the module docstring)

    def __post_init__(self) -> None:
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {self.alpha}")
        if self.smoothness_weight < 0 or self.lr_weight < 0:
            raise ValueError("loss weights must be >= 0")
        if self.scales < 1:
            raise ValueError(f"scales must be >= 1, got {self.scales}")
        if self.smoothness_axes not in ("x", "xy"):
            raise ValueError(f"smoothness_axes must be 'x' or 'xy', got {self.smoothness_axes!r}")


class StereoLossTerms(NamedTuple):
    """The total and its three weighted-sum parts (before the 0.1 / 1.0 weights for the last
    two, which ``total`` applies), each a 0-d tensor."""

    total: Tensor
    appearance: Tensor  # Σ_s Σ_views α·DSSIM + (1−α)·L1: the photometric loss
    smoothness: Tensor  # Σ_s Σ_views smoothness / 2^s (unweighted by 0.1)
    lr: Tensor  # Σ_s Σ_views left-right term (unweighted by 1.0)


# ------------------------------------------------------------------------------------- sampling


def sample_horizontal(img: Tensor, offset: Tensor) -> Tensor:
    """``out[..., y, x] = img[..., y, x + offset[..., y, x] · W]``, linear along x only.

    ``img`` is N×C×H×W, ``offset`` N×1×H×W (a fraction of the width W; broadcast over C).
    Positions beyond the border read the border pixel (the sample position is clamped to
    [0, W−1]), so the gradient w.r.t. ``offset`` is zero there.
    """
    if img.dim() != 4 or offset.dim() != 4 or offset.shape[1] != 1:
        raise ValueError(f"expected img N×C×H×W and offset N×1×H×W, got {tuple(img.shape)}, "
                         f"{tuple(offset.shape)}")
    if offset.shape[0] != img.shape[0] or offset.shape[2:] != img.shape[2:]:
        raise ValueError(f"offset {tuple(offset.shape)} does not match img {tuple(img.shape)}")
    n, c, h, w = img.shape
    base = torch.arange(w, device=img.device, dtype=offset.dtype).view(1, 1, 1, w)
    x = (base + offset * w).clamp(0.0, float(w - 1))
    x0 = x.detach().floor()
    frac = (x - x0).to(img.dtype)
    i0 = x0.long()
    i1 = (i0 + 1).clamp(max=w - 1)
    shape = (n, c, h, w)
    v0 = img.gather(3, i0.expand(shape))
    v1 = img.gather(3, i1.expand(shape))
    return v0 + frac * (v1 - v0)


def warp_left(right: Tensor, disp_left: Tensor) -> Tensor:
    """The left view reconstructed from the right one: ``right`` sampled at x − d_l·W."""
    return sample_horizontal(right, -disp_left)


def warp_right(left: Tensor, disp_right: Tensor) -> Tensor:
    """The right view reconstructed from the left one: ``left`` sampled at x + d_r·W."""
    return sample_horizontal(left, disp_right)


# ---------------------------------------------------------------------------------- appearance


def ssim(x: Tensor, y: Tensor) -> Tensor:
    """SSIM index map over 3×3 windows (box filter, valid positions: N×C×(H−2)×(W−2)),
    C1 = 0.01², C2 = 0.03², population (biased) variances."""
    mu_x = F.avg_pool2d(x, 3, 1)
    mu_y = F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x * mu_x
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y * mu_y
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return num / den


def dssim(x: Tensor, y: Tensor) -> Tensor:
    """Structural dissimilarity ``clamp((1 − SSIM) / 2, 0, 1)`` (valid 3×3 positions)."""
    return ((1.0 - ssim(x, y)) / 2.0).clamp(0.0, 1.0)


def appearance_loss(img: Tensor, est: Tensor, alpha: float = 0.85) -> Tensor:
    """``α · mean(DSSIM) + (1 − α) · mean(|img − est|)`` (each mean over its own map)."""
    return alpha * dssim(est, img).mean() + (1.0 - alpha) * (img - est).abs().mean()


# --------------------------------------------------------------------------- regularisers


def _grad_x(t: Tensor) -> Tensor:
    return t[..., :, :-1] - t[..., :, 1:]


def _grad_y(t: Tensor) -> Tensor:
    return t[..., :-1, :] - t[..., 1:, :]


def smoothness_loss(disp: Tensor, img: Tensor, axes: str = "xy") -> Tensor:
    """Edge-aware smoothness ``mean(|∂d| · exp(−mean_c |∂I|))`` summed over ``axes``."""
    terms = [(_grad_x, "x"), (_grad_y, "y")]
    total = disp.new_zeros(())
    for grad, axis in terms:
        if axis not in axes:
            continue
        weight = torch.exp(-grad(img).abs().mean(dim=1, keepdim=True))
        total = total + (grad(disp).abs() * weight).mean()
    return total


def lr_consistency_loss(disp_left: Tensor, disp_right: Tensor) -> tuple[Tensor, Tensor]:
    """``(mean|d_l − warp_left(d_r, d_l)|, mean|d_r − warp_right(d_l, d_r)|)``."""
    right_to_left = warp_left(disp_right, disp_left)
    left_to_right = warp_right(disp_left, disp_right)
    return (disp_left - right_to_left).abs().mean(), (disp_right - left_to_right).abs().mean()


def image_pyramid(img: Tensor, sizes: Sequence[tuple[int, int]]) -> list[Tensor]:
    """``img`` area-downsampled to each size (the input itself where the size matches)."""
    out = []
    for size in sizes:
        size = (int(size[0]), int(size[1]))
        out.append(img if tuple(img.shape[-2:]) == size else F.interpolate(img, size=size, mode="area"))
    return out


def split_disparities(disps: Sequence[Tensor]) -> tuple[list[Tensor], list[Tensor]]:
    """Per scale N×2×h×w → (left N×1×h×w list, right N×1×h×w list)."""
    for i, d in enumerate(disps):
        if d.dim() != 4 or d.shape[1] != 2:
            raise ValueError(f"disparity scale {i} has shape {tuple(d.shape)}; expected N×2×h×w "
                             "(channel 0 = left, 1 = right)")
    return [d[:, 0:1] for d in disps], [d[:, 1:2] for d in disps]


# ------------------------------------------------------------------------------------ total


def stereo_loss(
    disps: Sequence[Tensor],
    left: Tensor,
    right: Tensor,
    config: StereoLossConfig | None = None,
) -> StereoLossTerms:
    """Monodepth's loss for ``disps`` (finest first, each N×2×h×w) of the pair ``left``,
    ``right`` (N×3×H×W in [0, 1]; H×W = the size of the finest disparity).

    Computed in fp32, also under autocast.
    """
    cfg = config or StereoLossConfig()
    disps = list(disps)
    if len(disps) != cfg.scales:
        raise ValueError(f"expected {cfg.scales} disparity scales, got {len(disps)}")
    if left.shape != right.shape or left.dim() != 4:
        raise ValueError(f"left {tuple(left.shape)} and right {tuple(right.shape)} must be equal N×C×H×W")
    if tuple(disps[0].shape[-2:]) != tuple(left.shape[-2:]) or disps[0].shape[0] != left.shape[0]:
        raise ValueError(f"finest disparity {tuple(disps[0].shape)} does not match the images "
                         f"{tuple(left.shape)}")
    with torch.autocast(device_type=left.device.type, enabled=False):
        disps = [d.float() for d in disps]
        d_left, d_right = split_disparities(disps)
        sizes = [tuple(d.shape[-2:]) for d in disps]
        left_pyr = image_pyramid(left.float(), sizes)  # type: ignore[arg-type]
        right_pyr = image_pyramid(right.float(), sizes)  # type: ignore[arg-type]
        appearance = left.new_zeros((), dtype=torch.float32)
        smooth = appearance.clone()
        lr = appearance.clone()
        for s, (dl, dr, il, ir) in enumerate(zip(d_left, d_right, left_pyr, right_pyr)):
            appearance = appearance + appearance_loss(il, warp_left(ir, dl), cfg.alpha)
            appearance = appearance + appearance_loss(ir, warp_right(il, dr), cfg.alpha)
            scale = 1.0 / 2**s
            smooth = smooth + scale * (smoothness_loss(dl, il, cfg.smoothness_axes)
                                       + smoothness_loss(dr, ir, cfg.smoothness_axes))
            lr_l, lr_r = lr_consistency_loss(dl, dr)
            lr = lr + lr_l + lr_r
        total = appearance + cfg.smoothness_weight * smooth + cfg.lr_weight * lr
    return StereoLossTerms(total, appearance, smooth, lr)


class StereoLoss(nn.Module):
    """``nn.Module`` wrapper: ``StereoLoss(config)(disps, left, right) -> StereoLossTerms``."""

    def __init__(self, config: StereoLossConfig | None = None) -> None:
        super().__init__()
        self.config = config or StereoLossConfig()

    def forward(self, disps: Sequence[Tensor], left: Tensor, right: Tensor) -> StereoLossTerms:
        return stereo_loss(disps, left, right, self.config)
