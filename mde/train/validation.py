"""Validation during training: the first ``data.val_limit`` rows with GT of the val split, kept in
memory and scored after every epoch (no crop, no median scaling). What the network's output
means as depth is the objective's (mde.train.objectives)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mde.errors import InputError
from mde.train.data import normalize_images
from mde.train.valset import ValSet

if TYPE_CHECKING:
    from mde.train.objectives.base import Objective

log = logging.getLogger(__name__)

__all__ = ["validate", "missing_val_split", "ValSet"]  # ValSet: what validate() takes (owned by valset)


def validate(model: Any, val: ValSet, objective: Objective, *, device: str, size: tuple[int, int], amp: bool,
             batch: int) -> dict[str, float]:
    """AbsRel, RMSE, δ1 and the image count of ``model`` on ``val`` (the model's train/eval
    mode is restored afterwards)."""
    import torch
    import torch.nn.functional as F

    from mde.scoring.score import score_frames

    was_training = model.training
    model.eval()
    frames = []
    with torch.inference_mode():
        for i in range(0, len(val), batch):
            x = torch.from_numpy(normalize_images(np.stack(val.images[i : i + batch]))).to(device)
            if tuple(x.shape[-2:]) != size:
                x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
            with torch.autocast(device_type=device.split(":")[0], dtype=torch.bfloat16, enabled=amp):
                out = model(x)
            y = objective.val_depths(out, val, i)
            frames += list(zip(val.keys[i : i + batch], y, val.depths[i : i + batch]))
    model.train(was_training)
    res = score_frames(frames, protocols=("none",))["none"]
    return {"abs_rel": res.metrics["abs_rel"], "rmse": res.metrics["rmse"], "a1": res.metrics["a1"],
            "n": res.n_images}


def missing_val_split(data: Path, split: str, main: bool, name: str) -> None:
    """The default split ``val`` may be absent (``prepare-kitti --no-val``): training goes on
    without validation and says so. A split the user named must exist."""
    if split != "val":
        import difflib

        have = sorted(p.parent.name for p in data.glob("*/manifest.json"))
        close = difflib.get_close_matches(split, have, n=1)
        raise InputError(f"data.val_split {split!r}: no such split in {data}"
                         + (f" (did you mean {close[0]!r}?)" if close else "")
                         + f"; splits there: {', '.join(have) or 'none'}; or --set \"data.val_split=''\" for none")
    if main:
        log.info(f"{name}: {data} has no val split; training without validation")
