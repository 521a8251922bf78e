"""Modified Monodepth (thesis Table 4.5): EfficientNet encoder → disparity decoder.

Two decoders on the depth model's EfficientNet encoder (:class:`~mde.model.encoder.EfficientNetEncoder`,
skips at strides 2–32 plus the 1×1 conv head):

``monodepth-effnet-bN``       Monodepth's decoder: upconv → concat skip → iconv at strides 32 … 1
                              (512, 256, 128, 64, 32, 16 channels), disparity heads at strides 8, 4,
                              2, 1, each coarser disparity upsampled (nearest ×2) and concatenated
                              into the next iconv, as Monodepth does.
``monodepth-effnet-bN-wasp``  mde's WASP decoder (:class:`~mde.model.decoder.DepthDecoder`, the
                              depth model's, unchanged up to stride 1) with the same disparity
                              heads on its stride-8, 4 and 2 maps; at stride 1 the depth output's
                              conv → act → conv ends in 2 channels instead of 1.

A head is a 3×3 conv to 2 channels → ``max_disparity · sigmoid`` (0.3, a fraction of the image
width; channel 0 = left, 1 = right), run outside autocast in fp32. ``forward`` returns the four
scales finest first: ``[N×2×H×W, N×2×H/2×W/2, N×2×H/4×W/4, N×2×H/8×W/8]`` (Monodepth's order,
what :func:`mde.stereo.stereo_loss` takes).

Decoder convs are mde's ``conv_bn_act`` (3×3 conv → BN → ELU): Monodepth's convs have no BN;
mde keeps BN as in its depth decoder (thesis §3) [decision]. The WASP variant does not feed
coarse disparities into the finer levels, so its decoder stays the depth decoder [decision].
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, cast

import torch
import torch.nn.functional as F
from pydantic import StrictBool, StrictInt, StrictStr
from pydantic.dataclasses import dataclass as pydantic_dataclass
from torch import Tensor, nn

from mde.model.config import STRICT, VARIANTS, ModelConfig, Number, Variant, from_known_keys, stereo_variant
from mde.model.decoder import LEVEL_WIDTHS, OUT_WIDTH, DepthDecoder, UpConv
from mde.model.encoder import EfficientNetEncoder
from mde.model.net import check_input
from mde.model.wasp import conv_bn_act, resolve_rates

__all__ = [
    "STEREO_MODELS",
    "DECODERS",
    "MAX_DISPARITY",
    "StereoModelConfig",
    "DisparityHead",
    "MonodepthDecoder",
    "WaspDisparityDecoder",
    "StereoDisparityModel",
    "left_disparity",
]

MAX_DISPARITY = 0.3  # Monodepth: disparity = 0.3 · sigmoid, a fraction of the image width
DECODERS = ("monodepth", "wasp")
MONODEPTH_WIDTHS = (512, 256, 128, 64, 32, 16)  # strides 32, 16, 8, 4, 2, 1

STEREO_MODELS: tuple[str, ...] = tuple(
    f"monodepth-effnet-{v.key}{suffix}" for suffix in ("", "-wasp") for v in VARIANTS.values()
)


def _parse(name: str) -> tuple[Variant, str]:
    parsed = stereo_variant(name)
    if parsed is None:
        raise ValueError(f"unknown stereo model {name!r}; choose one of {list(STEREO_MODELS)}")
    return parsed


@pydantic_dataclass(frozen=True, config=STRICT)
class StereoModelConfig:
    """What to build for stereo self-supervision. The encoder options mean what they mean in
    :class:`~mde.model.config.ModelConfig` (which validates them: :attr:`encoder_config`);
    ``wasp_rates`` only matters for the ``-wasp`` decoder."""

    name: StrictStr = "monodepth-effnet-b7-wasp"
    noise: StrictBool = False
    max_disparity: Number = MAX_DISPARITY
    dropout: Number | None = None
    drop_path_rate: Number | None = None
    wasp_rates: StrictStr | tuple[StrictInt, ...] = "auto"
    activation: StrictStr = "elu"

    def __post_init__(self) -> None:
        _parse(self.name)
        if not 0.0 < self.max_disparity <= 1.0:
            raise ValueError(f"max_disparity must be in (0, 1] (a fraction of the width), got {self.max_disparity!r}")
        _ = self.encoder_config  # validates noise, dropout, drop_path_rate, wasp_rates, activation

    @property
    def variant(self) -> Variant:
        return _parse(self.name)[0]

    @property
    def decoder(self) -> str:
        return _parse(self.name)[1]

    @property
    def encoder_config(self) -> ModelConfig:
        """The depth-model config with the same encoder and noise settings."""
        return ModelConfig(
            name=self.variant.model_name, noise=self.noise, dropout=self.dropout,
            drop_path_rate=self.drop_path_rate, wasp_rates=self.wasp_rates, activation=self.activation,
        )

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["wasp_rates"] = list(resolve_rates(self.wasp_rates))
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StereoModelConfig:
        return cast(StereoModelConfig, from_known_keys(cls, d))


class DisparityHead(nn.Module):
    """3×3 conv → 2 channels (left, right) → ``max_disparity · sigmoid``, in fp32."""

    def __init__(self, in_ch: int, max_disparity: float = MAX_DISPARITY) -> None:
        super().__init__()
        self.max_disparity = float(max_disparity)
        self.conv = nn.Conv2d(in_ch, 2, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        # outside autocast, as the depth output: bf16 would quantise 0.3·W px in ~0.5 px steps
        with torch.autocast(device_type=x.device.type, enabled=False):
            return self.max_disparity * torch.sigmoid(self.conv(x.to(self.conv.weight.dtype)))


def _xavier(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


def _up_disp(d: Tensor) -> Tensor:
    return F.interpolate(d, scale_factor=2.0, mode="nearest")


class MonodepthDecoder(nn.Module):
    """Monodepth's decoder on EfficientNet features; returns 4 disparity scales, finest first."""

    def __init__(
        self,
        skip_channels: Sequence[int],
        head_channels: int,
        *,
        activation: str = "elu",
        dropout: float = 0.0,
        max_disparity: float = MAX_DISPARITY,
    ) -> None:
        super().__init__()
        if len(skip_channels) != 5:
            raise ValueError(f"expected 5 skip levels (strides 2..32), got {len(skip_channels)}")
        w32, w16, w8, w4, w2, w1 = MONODEPTH_WIDTHS
        s2, s4, s8, s16, s32 = skip_channels
        self.iconv32 = conv_bn_act(head_channels + s32, w32, activation)
        self.dropout = nn.Dropout(dropout)  # the decoder's model noise, as after WASP
        self.up16, self.iconv16 = UpConv(w32, w16, activation), conv_bn_act(w16 + s16, w16, activation)
        self.up8, self.iconv8 = UpConv(w16, w8, activation), conv_bn_act(w8 + s8, w8, activation)
        self.up4, self.iconv4 = UpConv(w8, w4, activation), conv_bn_act(w4 + s4 + 2, w4, activation)
        self.up2, self.iconv2 = UpConv(w4, w2, activation), conv_bn_act(w2 + s2 + 2, w2, activation)
        self.up1, self.iconv1 = UpConv(w2, w1, activation), conv_bn_act(w1 + 2, w1, activation)
        self.heads = nn.ModuleList(DisparityHead(c, max_disparity) for c in (w1, w2, w4, w8))
        _xavier(self)

    def forward(self, feats: Sequence[Tensor], head: Tensor) -> list[Tensor]:
        x = self.dropout(self.iconv32(torch.cat([head, feats[4]], dim=1)))
        x = self.iconv16(torch.cat([self.up16(x), feats[3]], dim=1))
        x = self.iconv8(torch.cat([self.up8(x), feats[2]], dim=1))
        d8 = self.heads[3](x)
        x = self.iconv4(torch.cat([self.up4(x), feats[1], _up_disp(d8).to(x.dtype)], dim=1))
        d4 = self.heads[2](x)
        x = self.iconv2(torch.cat([self.up2(x), feats[0], _up_disp(d4).to(x.dtype)], dim=1))
        d2 = self.heads[1](x)
        x = self.iconv1(torch.cat([self.up1(x), _up_disp(d2).to(x.dtype)], dim=1))
        return [self.heads[0](x), d2, d4, d8]


class WaspDisparityDecoder(DepthDecoder):
    """The depth model's WASP decoder with disparity heads at strides 8, 4, 2 and 1."""

    def __init__(
        self,
        skip_channels: Sequence[int],
        head_channels: int,
        rates: Sequence[int],
        *,
        activation: str = "elu",
        dropout: float = 0.0,
        max_disparity: float = MAX_DISPARITY,
    ) -> None:
        super().__init__(skip_channels, head_channels, rates, activation=activation, dropout=dropout)
        self.max_disparity = float(max_disparity)
        # stride 1: the depth output's conv → act → conv, ending in 2 channels (left, right)
        self.out[-1] = nn.Conv2d(OUT_WIDTH, 2, 3, padding=1)
        # strides 2, 4, 8 (LEVEL_WIDTHS runs 16, 8, 4, 2)
        self.side_heads = nn.ModuleList(DisparityHead(c, max_disparity) for c in LEVEL_WIDTHS[:0:-1])
        self._init_weights()

    def forward(self, feats: Sequence[Tensor], head: Tensor) -> list[Tensor]:  # type: ignore[override]
        levels = self.levels(feats, head)  # strides 32, 16, 8, 4, 2, 1
        with torch.autocast(device_type=head.device.type, enabled=False):
            x = levels[-1].to(cast(nn.Conv2d, self.out[0]).weight.dtype)
            d1 = self.max_disparity * torch.sigmoid(self.out(x))
        d2, d4, d8 = (h(levels[i]) for h, i in zip(self.side_heads, (4, 3, 2)))
        return [d1, d2, d4, d8]


class StereoDisparityModel(nn.Module):
    """``forward(left N×3×H×W) -> [N×2×H×W, …, N×2×H/8×W/8]`` (left, right disparity as a fraction
    of the width); H and W must be multiples of 32. Noise follows module train/eval semantics."""

    prediction_kind = "disparity"  # what mde.eval's Predictor reads to score disparities

    def __init__(self, config: StereoModelConfig) -> None:
        super().__init__()
        self.config = config
        enc = config.encoder_config
        self.encoder = EfficientNetEncoder(enc.variant, enc.effective_drop_path_rate)
        self.decoder: nn.Module
        if config.decoder == "wasp":
            self.decoder = WaspDisparityDecoder(
                self.encoder.skip_channels, self.encoder.head_channels, enc.rates,
                activation=enc.activation, dropout=enc.effective_dropout,
                max_disparity=config.max_disparity,
            )
        else:
            self.decoder = MonodepthDecoder(
                self.encoder.skip_channels, self.encoder.head_channels, activation=enc.activation,
                dropout=enc.effective_dropout, max_disparity=config.max_disparity,
            )

    @property
    def feature_channels(self) -> tuple[int, ...]:
        return (*self.encoder.skip_channels, self.encoder.head_channels)

    def forward(self, x: Tensor) -> list[Tensor]:
        check_input(x)
        feats, head = self.encoder(x)
        return self.decoder(feats, head)


def left_disparity(outputs: Sequence[Tensor]) -> Tensor:
    """The left view's full-resolution disparity, N×1×H×W (what is scored)."""
    return outputs[0][:, 0:1]
