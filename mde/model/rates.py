"""WASP dilation-rate presets, torch-free so that configs validate without importing torch
(``mde --help`` and config parsing load this; mde.model.wasp explains the choice of rates)."""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["WASP_RATE_PRESETS", "WaspRateWarning", "resolve_rates"]

WASP_RATE_PRESETS: dict[str, tuple[int, ...]] = {
    "paper": (6, 12, 18, 24),
    "compact": (1, 2, 4, 6),
}
# "auto" is the mde default: the preset that fits the project's fixed 256×512 input (mde.model.wasp's docstring).
WASP_RATE_PRESETS["auto"] = WASP_RATE_PRESETS["compact"]


class WaspRateWarning(UserWarning):
    """A dilation rate is at least as large as the feature map it is applied to."""


def resolve_rates(rates: str | Sequence[int]) -> tuple[int, ...]:
    if isinstance(rates, str):
        try:
            return WASP_RATE_PRESETS[rates]
        except KeyError:
            raise ValueError(
                f"unknown WASP rate preset {rates!r}; use one of {sorted(WASP_RATE_PRESETS)} "
                "or a sequence of positive ints"
            ) from None
    out = tuple(rates)
    if not out or not all(isinstance(r, int) and not isinstance(r, bool) and r >= 1 for r in out):
        raise ValueError(f"WASP rates must be a non-empty sequence of positive ints, got {rates!r}")
    return out
