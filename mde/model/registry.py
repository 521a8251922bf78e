"""Named variants and their summary table.

Depth models ``effnet-b0-wasp`` … ``effnet-b7-wasp`` (:class:`~mde.model.net.DepthModel`) and the
stereo disparity models ``monodepth-effnet-b0`` … ``monodepth-effnet-b7[-wasp]``
(:class:`~mde.model.stereo.StereoDisparityModel`, thesis Table 4.5); ``create`` and
``create_from_config`` dispatch on the name.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from typing import Any

import torch

from mde.model.config import VARIANTS, ModelConfig
from mde.model.net import DepthModel, count_parameters
from mde.model.stereo import STEREO_MODELS, StereoDisparityModel, StereoModelConfig

__all__ = ["MODEL_KINDS", "create", "create_from_config", "list_models", "models_table"]

_CONFIG_KWARGS = tuple(
    f.name for f in dataclasses.fields(ModelConfig) if f.name not in ("name", "noise", "max_depth")
)
_STEREO_KWARGS = tuple(
    f.name for f in dataclasses.fields(StereoModelConfig) if f.name not in ("name", "noise")
)
MODEL_KINDS = ("depth", "stereo", "all")


def list_models(kind: str = "depth") -> list[str]:
    """Model names: ``depth`` (default; ``effnet-bN-wasp``), ``stereo`` (``monodepth-effnet-bN``,
    ``monodepth-effnet-bN-wasp``) or ``all``."""
    if kind not in MODEL_KINDS:
        raise ValueError(f"kind must be one of {MODEL_KINDS}, got {kind!r}")
    return (list(VARIANTS) if kind != "stereo" else []) + (list(STEREO_MODELS) if kind != "depth" else [])


def create(
    name: str,
    noise: bool = False,
    max_depth: float = 80.0,
    *,
    checkpoint: str | os.PathLike[str] | None = None,
    **kwargs: Any,
) -> DepthModel | StereoDisparityModel:
    """Build a freshly initialised model (never downloads weights).

    ``kwargs`` are further ``ModelConfig`` fields: ``dropout``, ``drop_path_rate`` (both need
    ``noise=True``), ``wasp_rates`` ("auto" | "compact" | "paper" | ints), ``activation``,
    ``dropout_at`` ("wasp" | "s32" | "output": where the decoder's dropout acts).
    ``checkpoint`` loads a local encoder state dict (e.g. timm ImageNet weights); it is not part
    of the config because a trained checkpoint overrides it anyway.

    A stereo name (``monodepth-effnet-b7[-wasp]``) builds a disparity model from
    ``StereoModelConfig`` fields instead (``max_disparity`` rather than ``max_depth``).
    """
    if name in STEREO_MODELS:
        unknown = sorted(set(kwargs) - set(_STEREO_KWARGS))
        if unknown:
            raise TypeError(f"unknown stereo model options {unknown}; allowed: {list(_STEREO_KWARGS)}")
        if max_depth != 80.0:
            raise TypeError("max_depth does not apply to a disparity model (see max_disparity)")
        stereo = StereoDisparityModel(StereoModelConfig(name=name, noise=noise, **kwargs))
        if checkpoint is not None:
            stereo.encoder.load_checkpoint(checkpoint)
        return stereo
    unknown = sorted(set(kwargs) - set(_CONFIG_KWARGS))
    if unknown:
        raise TypeError(f"unknown model options {unknown}; allowed: {list(_CONFIG_KWARGS)}")
    model = DepthModel(ModelConfig(name=name, noise=noise, max_depth=max_depth, **kwargs))
    if checkpoint is not None:
        model.encoder.load_checkpoint(checkpoint)
    return model


def create_from_config(
    config: ModelConfig | StereoModelConfig | Mapping[str, Any],
) -> DepthModel | StereoDisparityModel:
    """Rebuild a model from ``ModelConfig`` / ``StereoModelConfig`` or the dict that its
    ``to_dict()`` wrote (a stereo model name selects the stereo config)."""
    if isinstance(config, StereoModelConfig):
        return StereoDisparityModel(config)
    if isinstance(config, Mapping) and config.get("name") in STEREO_MODELS:
        return StereoDisparityModel(StereoModelConfig.from_dict(dict(config)))
    if not isinstance(config, ModelConfig):
        config = ModelConfig.from_dict(dict(config))
    return DepthModel(config)


def models_table() -> str:
    """Printable table: parameter counts and feature channels of every variant.

    Models are built on the meta device: shapes and counts without allocating or initialising
    weights, so even B7 costs well under a second.
    """
    header = (
        "model",
        "timm encoder",
        "params",
        "encoder",
        "head",
        "decoder",
        "s2",
        "s4",
        "s8",
        "s16",
        "s32",
        "head ch",
        "dropout*",
    )
    rows: list[tuple[str, ...]] = [header]
    for name, variant in VARIANTS.items():
        with torch.device("meta"):
            model = DepthModel(ModelConfig(name=name))
        enc = model.encoder
        body = count_parameters(enc.body)
        total = count_parameters(model)
        rows.append(
            (
                name,
                variant.timm_name,
                _millions(total),
                _millions(body),
                _millions(count_parameters(enc) - body),
                _millions(count_parameters(model.decoder)),
                *(str(c) for c in model.feature_channels),
                f"{variant.dropout:.1f}",
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    lines = [
        "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
        for r in rows
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines.append(
        "encoder = timm features_only body; head = 1x1 conv + BN on s32; "
        "* decoder dropout with noise=True"
    )
    return "\n".join(lines)


def _millions(n: int) -> str:
    return f"{n / 1e6:.2f}M"
