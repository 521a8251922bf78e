"""``--set section.key=value`` overrides as an overlay dict, and merging an overlay (``--set``,
a command's flags, a student's config) over a base config: the same for every command."""

from __future__ import annotations

import copy
from collections.abc import Iterable, Mapping
from typing import Any

from mde.config.files import parse_value
from mde.errors import ConfigError

__all__ = ["deep_merge", "parse_overrides", "flag_overlay"]


def parse_overrides(items: list[str] | None, sections: Iterable[str]) -> dict[str, Any]:
    """``["train.epochs=3", "model.noise=true"]`` → a nested overlay dict; ``sections`` (the
    command's section names) are listed when an item names none."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected section.key=value, e.g. train.epochs=3")
        path, value = item.split("=", 1)
        parts = [p for p in path.strip().split(".") if p]
        if len(parts) < 2:
            raise ConfigError(
                f"--set {item!r}: expected section.key=value; sections are: {', '.join(sections)}"
            )
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item!r}: {p} is set to a value and used as a section")
        node[parts[-1]] = parse_value(value)
    return out


def deep_merge(base: dict[str, Any], overlay: dict[str, Any],
               spellings: Mapping[str, tuple[str, ...]] | None = None) -> dict[str, Any]:
    """``overlay`` over ``base`` (nested mappings merge, anything else is replaced). ``spellings``:
    keys that spell one setting two ways (sugar → its flat keys): an overlay that uses one spelling
    drops the base's other one, so the two never conflict."""
    out = copy.deepcopy(base)
    for sugar, flat in (spellings or {}).items():
        if sugar in (overlay or {}):
            for k in flat:
                out.pop(k, None)
        elif any(k in (overlay or {}) for k in flat):
            out.pop(sugar, None)
    for k, v in (overlay or {}).items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v, spellings)
        else:
            out[k] = copy.deepcopy(v)
    return out


def flag_overlay(values: Mapping[str, Any], flags: Mapping[str, str]) -> dict[str, dict[str, Any]]:
    """The flags given on a command line (argparse dest → value, None = not given) as the
    overlay they stand for: ``flags`` maps each dest to its ``section.key``."""
    out: dict[str, dict[str, Any]] = {}
    for dest, key in flags.items():
        value = values.get(dest)
        if value is not None:
            section, name = key.split(".")
            out.setdefault(section, {})[name] = value
    return out
