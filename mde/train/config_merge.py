"""Merging a partial config (an overlay: ``--set`` overrides, a student's config) over another:
mde.config.overlay's merge with the training config's two-way spellings."""

from __future__ import annotations

from typing import Any

from mde.config.overlay import deep_merge as _merge

__all__ = ["SPELLINGS", "deep_merge"]


# Keys that spell the same setting two ways: an overlay that uses one spelling replaces the
# base's other one (an iterate.student `cutmix: true` over a resolved `cutmix_p` is no conflict).
SPELLINGS: dict[str, tuple[str, ...]] = {"cutmix": ("cutmix_p", "cutmix_area")}


def deep_merge(base: dict[str, Any], overlay: dict[str, Any]) -> dict[str, Any]:
    return _merge(base, overlay, SPELLINGS)
