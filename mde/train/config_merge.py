"""Merging a partial config (an overlay: ``--set`` overrides, a student's config) over another."""

from __future__ import annotations

import copy
from typing import Any

__all__ = ["SPELLINGS", "deep_merge"]


# Keys that spell the same setting two ways: an overlay that uses one spelling replaces the
# base's other one (an iterate.student `cutmix: true` over a resolved `cutmix_p` is no conflict).
SPELLINGS: dict[str, tuple[str, ...]] = {"cutmix": ("cutmix_p", "cutmix_area")}


def deep_merge(base: dict[str, Any], overlay: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for sugar, flat in SPELLINGS.items():
        if sugar in (overlay or {}):
            for k in flat:
                out.pop(k, None)
        elif any(k in (overlay or {}) for k in flat):
            out.pop(sugar, None)
    for k, v in (overlay or {}).items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out
