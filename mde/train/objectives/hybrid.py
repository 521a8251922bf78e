"""``train.objective = hybrid``: a depth model supervised where depth exists and by its stereo
partner everywhere (issue 21; the combination of Kuznietsov et al. 2017)::

    L = SILog(depth target) + loss.photometric_weight · photometric + loss.smoothness_weight · smoothness

* The depth target is lidar GT on labeled frames and the pseudo-label on pseudo-labelled ones,
  with every lever of the supervised objective (balance, coverage, ``loss.pseudo_drop_top``).
  Frames with neither (a teacher's unlabeled frames: ``data.stereo_splits``) add nothing to it.
* The photometric and smoothness terms (mde.stereo.photometric) reconstruct the left view from
  the right one with the disparity ``(fx/W)·B/Z`` of the predicted depth: ``fx``/``width`` from
  each frame's prepared row, B from its date's raw calibration (``calib_cam_to_cam.txt`` under
  the manifest's ``source_root``). They cover the whole frame, the rows lidar never reaches
  included, on every frame of the batch.

The loader yields stereo pairs (both cameras of a frame, one augmentation draw, the flip as a
flip-swap: the mirrored right view is a left view whose partner is the mirrored left one), in
[0, 1]; the network sees the left view ImageNet-normalised. A crop or rotation is refused in
pair mode, so ``data.augment: auto`` is Monodepth's pair recipe (``monodepth``). Validation,
evaluation and pseudo-labelling are those of any depth model.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mde.errors import ConfigError, InputError
from mde.train.config_sections import LossSection
from mde.train.data import SourceSpec
from mde.train.objectives.base import Forward, RunContext
from mde.train.objectives.stereo import ImageNet
from mde.train.objectives.supervised import SupervisedObjective
from mde.train.valset import ValSet

__all__ = ["HybridObjective", "HYBRID_TERMS", "PairGeometry"]

HYBRID_TERMS = ("silog", "photometric", "smoothness")


class PairGeometry:
    """``fx/W`` of every key and the stereo baseline of every date of the training sources."""

    def __init__(self, sources: list[SourceSpec]) -> None:
        from mde.format import iter_rows
        from mde.scoring.stereo_depth import row_date, split_baselines

        self.fx_over_w: dict[str, float] = {}
        self.baseline: dict[str, float] = {}
        for s in sources:
            keys = []
            for row in iter_rows(s.path, columns=["key", "fx", "width"]):
                self.fx_over_w[str(row["key"])] = float(row["fx"]) / float(row["width"])
                keys.append(str(row["key"]))
            try:
                self.baseline.update(split_baselines(s.path, keys))
            except InputError as e:
                raise InputError(f"train.objective = hybrid needs each frame's stereo baseline: {e}") from None
        self._date = row_date

    def __call__(self, keys: list[str], device: str) -> tuple[Any, Any]:
        """(fx/W, B) of each key, as float32 tensors on ``device``."""
        import torch

        f = np.array([self.fx_over_w[k] for k in keys], np.float32)
        b = np.array([self.baseline[self._date(k)] for k in keys], np.float32)
        return torch.from_numpy(f).to(device), torch.from_numpy(b).to(device)


class HybridObjective:
    terms: tuple[str, ...] = HYBRID_TERMS
    pairs = True
    normalize = "none"  # the photometric term compares RGB in [0, 1]

    def __init__(self, loss: LossSection) -> None:
        self.lo = loss
        self.depth = SupervisedObjective(loss)
        self.imagenet = ImageNet()
        self.geometry: PairGeometry | None = None
        self.device = "cpu"

    def check_sources(self, sources: list[SourceSpec]) -> None:
        pass

    def wants_confidence(self, sources: list[SourceSpec]) -> bool:
        return False  # refused by the config (the loader has no confidence in pair mode)

    def setup(self, ctx: RunContext) -> None:
        self.device = ctx.device
        from mde.stereo.photometric import scales_fit

        scales = int(self.lo.photometric_scales)
        h, w = ctx.size
        if not scales_fit(h, w, scales):
            raise ConfigError(f"loss.photometric_scales = {scales}: the {h}×{w} training images at 1/{2 ** (scales - 1)} "
                              "leave less than 3×3 pixels for the SSIM window; use fewer scales")
        self.depth.setup(ctx)
        self.geometry = PairGeometry(ctx.sources)

    def loss(self, b: dict[str, Any], left: Any, forward: Forward) -> tuple[Any, dict[str, float]]:
        import torch

        from mde.stereo.photometric import depth_photometric

        assert self.geometry is not None
        lo = self.lo
        right = torch.from_numpy(np.asarray(b["image_right"])).to(self.device, non_blocking=True)
        pred = forward(self.imagenet(left))
        silog = self.depth.depth_loss(pred, b)
        fx_over_w, baseline = self.geometry(list(b["keys"]), self.device)
        ph = depth_photometric(pred.float(), left, right, fx_over_w, baseline, smoothness_axes=lo.smoothness_axes,
                               scales=int(lo.photometric_scales))
        total = silog + float(lo.photometric_weight) * ph.photometric + float(lo.smoothness_weight) * ph.smoothness
        parts = torch.stack([silog.detach().float(), ph.photometric.detach(), ph.smoothness.detach()]).tolist()
        return total, dict(zip(HYBRID_TERMS, parts))

    def prepare_val(self, val: ValSet, data_dir: Any) -> None:
        pass

    def val_depths(self, out: Any, val: ValSet, start: int) -> list[Any]:
        return self.depth.val_depths(out, val, start)

    def describe(self, rec: dict[str, Any]) -> str:
        if "photometric" not in rec:
            return ""
        return f" (SILog {rec['silog']:.4f}, photometric {rec['photometric']:.4f})"
