"""Stereo self-supervision (Modified Monodepth, thesis Table 4.5): Monodepth's loss and pair
augmentation. The disparity networks are in :mod:`mde.model.stereo` (``mde.model.create(
"monodepth-effnet-b7")``); scoring is :mod:`mde.eval.stereo2015` (``protocol="monodepth"``).

    >>> from mde.model import create
    >>> from mde.stereo import stereo_loss, photometric_pair, random_flip_swap
    >>> model = create("monodepth-effnet-b7-wasp")
    >>> left, right, _ = random_flip_swap(left, right)
    >>> left, right = photometric_pair(left, right)          # [0, 1] RGB, same draw for both
    >>> disps = model(normalise(left))                         # 4 scales of N×2×h×w
    >>> terms = stereo_loss(disps, left, right)                # terms.total.backward()
"""

from mde.stereo.augment import (
    MONODEPTH_PHOTOMETRIC,
    PhotometricParams,
    apply_photometric,
    draw_photometric,
    flip_swap,
    photometric_pair,
    random_flip_swap,
)
from mde.stereo.loss import (
    StereoLoss,
    StereoLossConfig,
    StereoLossTerms,
    appearance_loss,
    dssim,
    image_pyramid,
    lr_consistency_loss,
    sample_horizontal,
    smoothness_loss,
    split_disparities,
    ssim,
    stereo_loss,
    warp_left,
    warp_right,
)

__all__ = [
    "MONODEPTH_PHOTOMETRIC",
    "PhotometricParams",
    "StereoLoss",
    "StereoLossConfig",
    "StereoLossTerms",
    "apply_photometric",
    "appearance_loss",
    "draw_photometric",
    "dssim",
    "flip_swap",
    "image_pyramid",
    "lr_consistency_loss",
    "photometric_pair",
    "random_flip_swap",
    "sample_horizontal",
    "smoothness_loss",
    "split_disparities",
    "ssim",
    "stereo_loss",
    "warp_left",
    "warp_right",
]
