"""Monodepth's stereo-pair augmentation as torch functions (the reference for the Rust loader).

* :func:`photometric_pair`: with p = 0.5 per sample, gamma ``I^g`` with g ~ U(0.8, 1.2), then
  brightness ``·b`` with b ~ U(0.5, 2.0), then a per-channel colour gain ``·c_k`` with
  c_k ~ U(0.8, 1.2), then clip to [0, 1]. The **same** draw is applied to both views of a pair
  (the photometric loss compares them).
* :func:`flip_swap`: the stereo-consistent mirror: left ← flip(right), right ← flip(left). A plain
  flip of both views would put the right camera on the left; the swap keeps a valid pair, with
  disparities d_l' = flip(d_r), d_r' = flip(d_l). :func:`random_flip_swap` does it with p = 0.5
  per sample (Monodepth's training-time flip).

Images are ``…×3×H×W`` floats in [0, 1]; a leading batch dimension gets one draw per sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = [
    "MONODEPTH_PHOTOMETRIC",
    "PhotometricParams",
    "draw_photometric",
    "apply_photometric",
    "photometric_pair",
    "flip_swap",
    "random_flip_swap",
]

# Monodepth's ranges; keys follow the Rust loader's colour block (mde.data.augment) so that the
# loader's stereo pairs can be configured with the same numbers.
_P = 0.5
_GAMMA = (0.8, 1.2)
_BRIGHTNESS = (0.5, 2.0)
_GAIN = (0.8, 1.2)
MONODEPTH_PHOTOMETRIC: dict[str, object] = {
    "color_p": _P, "gamma": _GAMMA, "brightness": _BRIGHTNESS, "gain": _GAIN,
}


@dataclass(frozen=True)
class PhotometricParams:
    """One draw per sample: ``apply`` (N bool), ``gamma``, ``brightness`` (N), ``gain`` (N×3)."""

    apply: Tensor
    gamma: Tensor
    brightness: Tensor
    gain: Tensor


def _uniform(n: int, lo_hi: tuple[float, float], generator: torch.Generator | None, *shape: int) -> Tensor:
    lo, hi = lo_hi
    return lo + (hi - lo) * torch.rand((n, *shape), generator=generator)


def draw_photometric(
    n: int,
    generator: torch.Generator | None = None,
    *,
    p: float = _P,
    gamma: tuple[float, float] = _GAMMA,
    brightness: tuple[float, float] = _BRIGHTNESS,
    gain: tuple[float, float] = _GAIN,
) -> PhotometricParams:
    """Draw the parameters for ``n`` samples (on the CPU, from ``generator``)."""
    return PhotometricParams(
        apply=torch.rand(n, generator=generator) < p,
        gamma=_uniform(n, gamma, generator),
        brightness=_uniform(n, brightness, generator),
        gain=_uniform(n, gain, generator, 3),
    )


def apply_photometric(img: Tensor, params: PhotometricParams) -> Tensor:
    """Apply a draw to ``img`` (N×3×H×W, or 3×H×W with a draw of one); untouched samples are
    returned as they are (not clipped)."""
    single = img.dim() == 3
    x = img.unsqueeze(0) if single else img
    if x.dim() != 4 or x.shape[1] != 3:
        raise ValueError(f"expected N×3×H×W or 3×H×W images, got {tuple(img.shape)}")
    if params.apply.shape[0] != x.shape[0]:
        raise ValueError(f"{params.apply.shape[0]} draws for {x.shape[0]} images")
    dev, dt = x.device, x.dtype
    g = params.gamma.to(dev, dt).view(-1, 1, 1, 1)
    b = params.brightness.to(dev, dt).view(-1, 1, 1, 1)
    c = params.gain.to(dev, dt).view(-1, 3, 1, 1)
    aug = (x.clamp_min(0.0) ** g * b * c).clamp(0.0, 1.0)
    out = torch.where(params.apply.to(dev).view(-1, 1, 1, 1), aug, x)
    return out[0] if single else out


def photometric_pair(
    left: Tensor, right: Tensor, generator: torch.Generator | None = None, *, p: float = _P,
    gamma: tuple[float, float] = _GAMMA, brightness: tuple[float, float] = _BRIGHTNESS,
    gain: tuple[float, float] = _GAIN,
) -> tuple[Tensor, Tensor]:
    """Monodepth's colour augmentation, one draw per sample shared by both views."""
    if left.shape != right.shape:
        raise ValueError(f"left {tuple(left.shape)} and right {tuple(right.shape)} differ")
    n = 1 if left.dim() == 3 else int(left.shape[0])
    params = draw_photometric(n, generator, p=p, gamma=gamma, brightness=brightness, gain=gain)
    return apply_photometric(left, params), apply_photometric(right, params)


def flip_swap(left: Tensor, right: Tensor) -> tuple[Tensor, Tensor]:
    """``(flip(right), flip(left))`` along the last (width) axis: a valid stereo pair of the
    mirrored scene. Works for images and for the matching disparities alike."""
    return torch.flip(right, dims=[-1]), torch.flip(left, dims=[-1])


def random_flip_swap(
    left: Tensor, right: Tensor, generator: torch.Generator | None = None, p: float = 0.5
) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`flip_swap` per sample with probability ``p``; returns (left, right, flipped N bool)."""
    if left.shape != right.shape or left.dim() != 4:
        raise ValueError(f"expected two equal N×C×H×W batches, got {tuple(left.shape)}, {tuple(right.shape)}")
    flipped = torch.rand(left.shape[0], generator=generator) < p
    fl, fr = flip_swap(left, right)
    m = flipped.to(left.device).view(-1, 1, 1, 1)
    return torch.where(m, fl, left), torch.where(m, fr, right), flipped
