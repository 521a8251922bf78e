"""``train.objective = stereo``: Monodepth's self-supervision of a disparity model (thesis
Table 4.5). The loader hands over stereo pairs in [0, 1]; the network sees the left view
ImageNet-normalised, as the predictor feeds it; validation scores the left disparity as depth
``(fx/W)·B/d`` with each date's baseline from the raw calibration.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mde.errors import InputError
from mde.train.config_sections import LossSection
from mde.train.data import IMAGENET_MEAN, IMAGENET_STD, SourceSpec
from mde.train.objectives.base import Forward, RunContext
from mde.train.valset import ValSet

__all__ = ["StereoObjective", "STEREO_TERMS", "ImageNet"]

# The loss parts recorded per epoch (mde.stereo.StereoLossTerms, unweighted)
STEREO_TERMS = ("appearance", "smoothness", "lr_consistency")


class ImageNet:
    """ImageNet normalisation of [0, 1] images, its constants put on the device once."""

    def __init__(self) -> None:
        self._mean_std: tuple[Any, Any] | None = None

    def __call__(self, x: Any) -> Any:
        import torch

        if self._mean_std is None:
            self._mean_std = (torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1),
                              torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1))
        mean, std = self._mean_std
        return (x - mean) / std


def refuse_pseudo_labels(sources: list[SourceSpec], what: str) -> None:
    pseudo = [s for s in sources if s.depth_from is not None]
    if pseudo:
        raise InputError(f"train.objective = stereo {what}: drop the pseudo-label source {pseudo[0].depth_from}")


def load_baselines(val: ValSet, data_dir: Any, split: str) -> None:
    """Each val date's stereo baseline (a disparity model's depth needs it)."""
    from mde.scoring.stereo_depth import split_baselines

    if not len(val):
        return
    try:
        val.baselines = split_baselines(Path(data_dir) / split, val.keys)
    except InputError as e:
        raise InputError(f"validating a disparity model: {e}; or train without validation "
                         "(--set \"data.val_split=''\")") from None


class StereoObjective:
    terms: tuple[str, ...] = STEREO_TERMS
    pairs = True
    normalize = "none"  # the photometric loss compares RGB in [0, 1]

    def __init__(self, loss: LossSection) -> None:
        from mde.stereo import StereoLossConfig

        # Monodepth's loss constants, with the config's choice of smoothness axes
        self.loss_config = StereoLossConfig(smoothness_axes=loss.smoothness_axes)
        self.imagenet = ImageNet()
        self.device = "cpu"

    def check_sources(self, sources: list[SourceSpec]) -> None:
        refuse_pseudo_labels(sources, "learns from stereo pairs, not depth")

    def wants_confidence(self, sources: list[SourceSpec]) -> bool:
        return False

    def setup(self, ctx: RunContext) -> None:
        self.device = ctx.device

    def loss(self, b: dict[str, Any], left: Any, forward: Forward) -> tuple[Any, dict[str, float]]:
        import torch

        from mde.stereo import stereo_loss

        right = torch.from_numpy(np.asarray(b["image_right"])).to(self.device, non_blocking=True)
        terms = stereo_loss(forward(self.imagenet(left)), left, right, self.loss_config)
        parts = torch.stack([terms.appearance, terms.smoothness, terms.lr]).detach().tolist()  # one copy
        return terms.total, dict(zip(STEREO_TERMS, parts))

    def prepare_val(self, val: ValSet, data_dir: Any) -> None:
        load_baselines(val, data_dir, val.split)

    def val_depths(self, out: Any, val: ValSet, start: int) -> list[Any]:
        from mde.scoring.stereo_depth import disparity_to_depth, row_date

        disp = out[0][:, 0].float().cpu().numpy()  # the left disparity → depth on the GT grid
        return [disparity_to_depth(d, val.fx_over_w[start + j], val.baselines[row_date(val.keys[start + j])],
                                   size=val.depths[start + j].shape) for j, d in enumerate(disp)]

    def describe(self, rec: dict[str, Any]) -> str:
        return f" (photometric {rec['appearance']:.4f})" if "appearance" in rec else ""
