"""Reading a config file (YAML, TOML or JSON) and a ``--set`` value, bounded against hostile input:
the same for every command's config (train's sections, prepare-kitti's, evaluate's)."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from mde.errors import ConfigError, MissingInputError

__all__ = ["CONFIG_MAX_BYTES", "YAML_MAX_ALIASES", "yaml_load", "read_config_file", "parse_value"]


# A config is a few kB; these bound what a hostile file can make the parser do.
CONFIG_MAX_BYTES = 1 << 20
YAML_MAX_ALIASES = 64


def yaml_load(text: str, where: Path | str) -> Any:
    """``yaml.safe_load`` after counting aliases: a billion-laughs file (aliases of aliases)
    is refused before anything is built from it."""
    import yaml

    aliases = 0
    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(event, yaml.AliasEvent):
            aliases += 1
            if aliases > YAML_MAX_ALIASES:
                raise ConfigError(f"{where}: more than {YAML_MAX_ALIASES} YAML aliases (*name); a config needs "
                                  "none, write the values out")
    return yaml.safe_load(text)


def read_config_file(path: str | Path, presets: Iterable[str] = ()) -> dict[str, Any]:
    """A YAML (``.yaml``/``.yml``) or TOML (``.toml``) file, or a JSON file, as a dict. ``presets``:
    the names the command also takes instead of a file (named in the message for a missing one)."""
    p = Path(path)
    if not p.exists():
        named = f" (or a preset name: {', '.join(presets)})" if presets else ""
        raise MissingInputError(f"--config {path}: no such file{named}")
    if not p.is_file():
        raise ConfigError(f"--config {path}: not a regular file")
    if p.stat().st_size > CONFIG_MAX_BYTES:
        raise ConfigError(f"{p}: {p.stat().st_size} bytes; a config file is at most {CONFIG_MAX_BYTES} bytes")
    try:
        text = p.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not UTF-8 text (byte {e.start}: {e.reason})") from None
    try:
        if p.suffix == ".toml":
            import sys

            if sys.version_info >= (3, 11):
                import tomllib
            else:  # the same parser, before it joined the standard library
                import tomli as tomllib

            data = tomllib.loads(text)
        elif p.suffix == ".json":
            data = json.loads(text)
        else:
            data = yaml_load(text, p)
    except ConfigError:
        raise
    except Exception as e:  # yaml/toml/json each raise their own error types
        raise ConfigError(f"{p}: cannot parse ({type(e).__name__}: {e})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: the top level must be a mapping of sections")
    return data


def parse_value(text: str) -> Any:
    """An override's value: a YAML scalar/list (``3``, ``1e-4``, ``true``, ``null``, ``[64, 128]``)."""
    import yaml

    try:
        v = yaml_load(text, f"--set value {text[:40]!r}")
    except yaml.YAMLError:
        return text
    # YAML 1.1 reads 1e-4 as a string; accept it as a float.
    if isinstance(v, str):
        try:
            return float(v) if any(c in v for c in ".eE") else v
        except ValueError:
            return v
    return v
