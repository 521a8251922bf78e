"""Waterfall ASPP (WASP, Artacho & Savakis) on the encoder head, without image pooling.

Rate choice
-----------
WASP's rates (6, 12, 18, 24) were tuned for an output-stride-16 map of a ~512 px image. mde
runs WASP on the stride-32 head of a 256×512 input, an **8×16** map. A 3×3 tap at offset r
lands inside an n-pixel axis only if r ≤ n − 1, so with the paper rates r = 6 is partly valid,
r = 12 keeps only horizontal taps and r = 18, 24 read nothing but zero padding: they collapse
to a 1×1 conv. The default preset ``auto`` therefore resolves to ``compact`` = (1, 2, 4, 6),
whose cascaded receptive field 3 → 7 → 15 → 27 grows within and then covers the 8×16 map.
``paper`` stays selectable for fidelity studies and triggers a ``WaspRateWarning`` at the
first forward whose map is too small for it.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from mde.model.rates import WASP_RATE_PRESETS, WaspRateWarning, resolve_rates

__all__ = ["WASP", "WASP_RATE_PRESETS", "WaspRateWarning", "resolve_rates", "make_activation"]

def make_activation(name: str) -> nn.Module:
    if name == "elu":
        return nn.ELU(alpha=1.0)
    if name == "relu":
        return nn.ReLU()
    raise ValueError(f"activation must be 'elu' or 'relu', got {name!r}")


def conv_bn_act(
    in_ch: int, out_ch: int, activation: str, kernel_size: int = 3, dilation: int = 1
) -> nn.Sequential:
    # No conv bias: the following BN has its own shift, a bias would be a dead parameter.
    padding = dilation * (kernel_size // 2)
    return nn.Sequential(
        nn.Conv2d(in_ch, out_ch, kernel_size, padding=padding, dilation=dilation, bias=False),
        nn.BatchNorm2d(out_ch),
        make_activation(activation),
    )


class WASP(nn.Module):
    """Waterfall ASPP without the image-pooling branch.

    Cascade A_i = act(BN(conv3x3_{r_i}(A_{i-1}))), 256 channels; each A_i → two 1×1 convs;
    concat → 1×1 → BN → act → dropout. The dropout is the decoder's model noise (SPEC §1.6).
    """

    def __init__(
        self,
        in_channels: int,
        rates: Sequence[int],
        width: int = 256,
        activation: str = "elu",
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.rates = resolve_rates(rates)
        self.cascade = nn.ModuleList(
            conv_bn_act(in_channels if i == 0 else width, width, activation, 3, r)
            for i, r in enumerate(self.rates)
        )
        # The WASP reference applies one shared 1×1 conv twice to every branch, most likely by
        # accident; here every branch owns its pair. The pair is kept linear (no BN/act between)
        # to match the reference wiring.
        self.branches = nn.ModuleList(
            nn.Sequential(
                nn.Conv2d(width, width, 1, bias=False), nn.Conv2d(width, width, 1, bias=False)
            )
            for _ in self.rates
        )
        self.fuse = nn.Sequential(
            nn.Conv2d(width * len(self.rates), width, 1, bias=False),
            nn.BatchNorm2d(width),
            make_activation(activation),
            nn.Dropout(dropout),
        )
        self._rate_warned = False

    def _check_rates(self, h: int, w: int) -> None:
        too_big = [r for r in self.rates if r >= min(h, w)]
        if not too_big:
            return
        collapsed = [r for r in too_big if r >= max(h, w)]
        warnings.warn(
            f"WASP rates {too_big} are >= the {h}x{w} feature map: their off-centre taps fall in "
            f"zero padding along at least one axis"
            + (f", and rates {collapsed} collapse to a 1x1 conv" if collapsed else "")
            + f". rates='compact' {WASP_RATE_PRESETS['compact']} fits maps from 7x7 up "
            "(the mde default 'auto').",
            WaspRateWarning,
        )
        self._rate_warned = True

    def forward(self, x: Tensor) -> Tensor:
        # Compiled graphs skip the check (shapes are fixed there and a warning would break the
        # graph); an eager call, or the first eager call before compiling, reports it.
        if not torch.compiler.is_compiling() and not self._rate_warned:
            self._check_rates(int(x.shape[-2]), int(x.shape[-1]))
        branches = []
        for conv, branch in zip(self.cascade, self.branches):
            x = conv(x)
            branches.append(branch(x))
        return self.fuse(torch.cat(branches, dim=1))
