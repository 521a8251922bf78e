"""Decoder (SPEC §1.3): WASP on the head, then resize-conv upsampling with same-size skips.

Upsampling is nearest ×2 followed by a 3×3 conv (no transposed convs: checkerboard artefacts,
thesis). The output is ``max_depth · sigmoid`` at input resolution.

Dropout (the model noise) sits where ``dropout_at`` says: on the WASP output (default), after
the stride-32 fusion of that output with the stride-32 skip, or on the stride-1 features before
the output convs. Only the last is on every path from the encoder to the output: the skips
concatenated after WASP (stride 32 right after it, then 16 … 2) carry the encoder's features
around a dropout placed earlier (docs/model.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mde.model.wasp import WASP, conv_bn_act, make_activation

__all__ = ["DepthDecoder", "UpConv"]

WASP_WIDTH = 256
LEVEL_WIDTHS = (256, 128, 64, 32)  # strides 16, 8, 4, 2
OUT_WIDTH = 16  # stride 1


class UpConv(nn.Module):
    """Nearest ×2 → 3×3 conv → BN → act."""

    def __init__(self, in_ch: int, out_ch: int, activation: str) -> None:
        super().__init__()
        self.conv = conv_bn_act(in_ch, out_ch, activation)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


class DepthDecoder(nn.Module):
    def __init__(
        self,
        skip_channels: Sequence[int],
        head_channels: int,
        rates: Sequence[int],
        *,
        activation: str = "elu",
        dropout: float = 0.0,
        max_depth: float = 80.0,
        dropout_at: str = "wasp",
    ) -> None:
        super().__init__()
        if len(skip_channels) != 5:
            raise ValueError(f"expected 5 skip levels (strides 2..32), got {len(skip_channels)}")
        if dropout_at not in ("wasp", "s32", "output"):
            raise ValueError(f"dropout_at must be 'wasp', 's32' or 'output', got {dropout_at!r}")
        self.max_depth = float(max_depth)
        self.dropout_at = dropout_at
        # "wasp": WASP's own dropout (its fuse block); otherwise that one is p = 0 and `drop`
        # acts after the stride-32 fusion ("s32") or on the stride-1 features ("output").
        # Neither module has parameters: the state dict is the same for every placement.
        self.wasp = WASP(head_channels, rates, WASP_WIDTH, activation, dropout if dropout_at == "wasp" else 0.0)
        self.drop: nn.Module = nn.Identity() if dropout_at == "wasp" else nn.Dropout(dropout)
        self.iconv32 = conv_bn_act(WASP_WIDTH + skip_channels[4], WASP_WIDTH, activation)
        ups, iconvs = [], []
        prev = WASP_WIDTH
        for width, skip in zip(LEVEL_WIDTHS, reversed(skip_channels[:4])):
            ups.append(UpConv(prev, width, activation))
            iconvs.append(conv_bn_act(width + skip, width, activation))
            prev = width
        self.ups = nn.ModuleList(ups)
        self.iconvs = nn.ModuleList(iconvs)
        self.up1 = UpConv(prev, OUT_WIDTH, activation)
        # No BN before the sigmoid head (SPEC §1.3), so these two convs carry their own biases.
        self.out = nn.Sequential(
            nn.Conv2d(OUT_WIDTH, OUT_WIDTH, 3, padding=1),
            make_activation(activation),
            nn.Conv2d(OUT_WIDTH, 1, 3, padding=1),
        )
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def levels(self, feats: Sequence[Tensor], head: Tensor) -> list[Tensor]:
        """The decoder's feature maps, coarse to fine: strides 32, 16, 8, 4, 2 (after each
        iconv) and 1 (after the last upconv, before the output convs). The disparity decoder
        (:mod:`mde.model.stereo`) attaches its heads to these."""
        x = self.iconv32(torch.cat([self.wasp(head), feats[4]], dim=1))
        if self.dropout_at == "s32":
            x = self.drop(x)
        out = [x]
        for up, iconv, skip in zip(self.ups, self.iconvs, reversed(feats[:4])):
            x = iconv(torch.cat([up(x), skip], dim=1))
            out.append(x)
        x = self.up1(x)
        out.append(self.drop(x) if self.dropout_at == "output" else x)
        return out

    def forward(self, feats: Sequence[Tensor], head: Tensor) -> Tensor:
        x = self.levels(feats, head)[-1]
        # The output layers run outside autocast: a bf16 logit/sigmoid quantises 0–80 m to
        # ~0.3 m steps, far coarser than the 1/256 m of the stored pseudo-labels. They are tiny.
        with torch.autocast(device_type=x.device.type, enabled=False):
            x = x.to(cast(nn.Conv2d, self.out[0]).weight.dtype)
            return self.max_depth * torch.sigmoid(self.out(x))
