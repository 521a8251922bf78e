"""Depth model: EfficientNet B0–B7 encoder (timm, random init) + waterfall-ASPP decoder.

    >>> from mde.model import create, silog_loss
    >>> model = create("effnet-b7-wasp", noise=True)      # student: dropout + stochastic depth
    >>> depth = model(images)                             # N×1×256×512, metres in (0, 80)
    >>> loss = silog_loss(depth, gt, min_depth=1.0)

See docs/model.md for the architecture and the choices behind it.
"""

from mde.model.config import DEFAULT_DROP_PATH_RATE, VARIANTS, ModelConfig
from mde.model.loss import LOSS_FORMS, silog_loss
from mde.model.net import DepthModel, count_parameters
from mde.model.registry import MODEL_KINDS, create, create_from_config, list_models, models_table
from mde.model.stereo import STEREO_MODELS, StereoDisparityModel, StereoModelConfig
from mde.model.wasp import WASP_RATE_PRESETS, WaspRateWarning

__all__ = [
    "DEFAULT_DROP_PATH_RATE",
    "LOSS_FORMS",
    "MODEL_KINDS",
    "STEREO_MODELS",
    "VARIANTS",
    "WASP_RATE_PRESETS",
    "DepthModel",
    "ModelConfig",
    "StereoDisparityModel",
    "StereoModelConfig",
    "WaspRateWarning",
    "count_parameters",
    "create",
    "create_from_config",
    "list_models",
    "models_table",
    "silog_loss",
]
