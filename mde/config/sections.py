"""A command's config of named sections (``prepare:``, ``evaluate:``): a file ⊕ ``--set`` ⊕ the
command's flags, validated by the section's pydantic dataclass with errors that name the key,
and printed back with every key (``--print-config``). The training config has seven sections and
its own loader (mde.train.config); a command with one section loads it here."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from mde.config.errors import config_error, unknown_message
from mde.config.files import read_config_file
from mde.config.overlay import deep_merge
from mde.errors import ConfigError

__all__ = ["build_section", "load_section", "load_cli_section", "dump_sections"]

T = TypeVar("T")


def build_section(cls: type[T], name: str, d: Any, where: str = "config") -> T:
    """``d`` (a mapping of keys) as section ``name`` of class ``cls``: a ConfigError names the key."""
    from pydantic import TypeAdapter, ValidationError

    if d is None:  # an empty YAML section (``prepare:``) means "all defaults"
        d = {}
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: {name}: expected a mapping of keys, got {type(d).__name__}")
    try:
        return TypeAdapter(cls).validate_python(d)
    except ValidationError as e:
        raise config_error(e, where, {name: cls}, section=name) from None


def load_section(cls: type[T], name: str, source: str | Path | None, overlay: dict[str, Any] | None = None) -> T:
    """Section ``name`` of the config file ``source`` (None: none) ⊕ ``overlay`` (``--set`` and
    the flags, as ``{name: {key: value}}``), validated. Other sections are an error: a file is
    one command's config."""
    base = {} if source is None else read_config_file(source)
    where = "config" if source is None else str(source)
    if overlay:
        where += " + --set"
    merged = deep_merge(base, overlay or {})
    other = [k for k in merged if k != name]
    if other:
        raise ConfigError(unknown_message(where, (), other, {name: cls}))
    return build_section(cls, name, merged.get(name), where)


def load_cli_section(cls: type[T], name: str, args: Any, flags: Mapping[str, str], *,
                     values: Mapping[str, Any] | None = None, required: Sequence[str] = ()) -> T:
    """A one-section command's config from its parsed arguments: ``--config FILE`` ⊕ ``--set
    NAME.KEY=VALUE`` ⊕ the flags given (``flags``: argparse dest → key; ``values``: the
    namespace's values where a flag is spelled otherwise than its key, default ``vars(args)``).
    Without a file, the ``required`` keys no flag or ``--set`` gave are named as argparse named
    required flags."""
    from mde.config.overlay import flag_overlay, parse_overrides

    given = vars(args) if values is None else values
    overlay = deep_merge(parse_overrides(getattr(args, "overrides", None), [name]), flag_overlay(given, flags))
    source = getattr(args, "config", None)
    if source is None:
        missing = [f"--{k} ({name}.{k})" for k in required if k not in overlay.get(name, {})]
        if missing:
            raise ConfigError(f"required: {', '.join(missing)}")
    return load_section(cls, name, source, overlay)


def dump_sections(sections: dict[str, Any]) -> str:
    """Sections (name → dataclass instance) as YAML, every key with its value, defaults
    included (paths as strings, tuples as lists)."""
    import yaml

    plain = {name: json.loads(json.dumps(dataclasses.asdict(v), default=str)) for name, v in sections.items()}
    return yaml.safe_dump(plain, sort_keys=False)
