"""Depth model: EfficientNet B0–B7 encoder (timm, random init) + waterfall-ASPP decoder.

    >>> from mde.model import create, silog_loss
    >>> model = create("effnet-b7-wasp", noise=True)      # student: dropout + stochastic depth
    >>> depth = model(images)                             # N×1×256×512, metres in (0, 80)
    >>> loss = silog_loss(depth, gt, min_depth=1.0)

See docs/model.md for the architecture and the choices behind it.
"""

from typing import TYPE_CHECKING, Any

from mde.model.config import DEFAULT_DROP_PATH_RATE, VARIANTS, ModelConfig
from mde.model.rates import WASP_RATE_PRESETS, WaspRateWarning

if TYPE_CHECKING:
    from mde.model.loss import LOSS_FORMS, silog_loss
    from mde.model.net import DepthModel, count_parameters
    from mde.model.registry import MODEL_KINDS, create, create_from_config, list_models, models_table
    from mde.model.stereo import STEREO_MODELS, StereoDisparityModel, StereoModelConfig

# The torch-backed names load on first use: configs (mde.model.config) and `mde --help` must not
# pay for importing torch.
_LAZY = {"LOSS_FORMS": "loss", "silog_loss": "loss", "DepthModel": "net", "count_parameters": "net",
         "MODEL_KINDS": "registry", "create": "registry", "create_from_config": "registry",
         "list_models": "registry", "models_table": "registry", "STEREO_MODELS": "stereo",
         "StereoDisparityModel": "stereo", "StereoModelConfig": "stereo"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(f"mde.model.{_LAZY[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'mde.model' has no attribute {name!r}")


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
