"""The depth network: EfficientNet encoder → WASP decoder → depth in (0, max_depth) metres."""

from __future__ import annotations

from torch import Tensor, nn

from mde.errors import InputError
from mde.model.config import ModelConfig
from mde.model.decoder import DepthDecoder
from mde.model.encoder import EfficientNetEncoder

__all__ = ["DepthModel", "check_input", "count_parameters"]

STRIDE = 32


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def check_input(x: Tensor) -> None:
    """ValueError unless ``x`` is N×3×H×W with H and W multiples of the encoder stride."""
    if x.dim() != 4 or x.shape[1] != 3:
        raise InputError(f"expected images of shape N×3×H×W, got {tuple(x.shape)}")
    h, w = int(x.shape[-2]), int(x.shape[-1])
    if h % STRIDE or w % STRIDE:
        raise InputError(
            f"input height and width must be multiples of {STRIDE} (the encoder's output "
            f"stride), got {h}×{w}; resize or pad, e.g. to 256×512"
        )


class DepthModel(nn.Module):
    """``forward(images N×3×H×W) -> depth N×1×H×W``; H and W must be multiples of 32.

    Noise (dropout, stochastic depth) follows module semantics: active in ``train()``, off in
    ``eval()``. ``config`` is kept so checkpoints can store ``model.config.to_dict()``.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = EfficientNetEncoder(config.variant, config.effective_drop_path_rate)
        self.decoder = DepthDecoder(
            self.encoder.skip_channels,
            self.encoder.head_channels,
            config.rates,
            activation=config.activation,
            dropout=config.effective_dropout,
            max_depth=config.max_depth,
            dropout_at=config.dropout_at,
        )

    @property
    def feature_channels(self) -> tuple[int, ...]:
        """Channels of the skips at strides 2, 4, 8, 16, 32, then of the head."""
        return (*self.encoder.skip_channels, self.encoder.head_channels)

    def forward(self, x: Tensor) -> Tensor:
        check_input(x)
        feats, head = self.encoder(x)
        return self.decoder(feats, head)
