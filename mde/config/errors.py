"""pydantic's validation errors as one readable config message: unknown keys first (with a
did-you-mean), then type errors, then a section's own checks; the location as
``section.key[index]``. Every command's config (mde.train.config, prepare-kitti's, evaluate's)
reports its errors through :func:`config_error`."""

from __future__ import annotations

import dataclasses
import difflib
import re
from typing import Any

from pydantic import ValidationError

from mde.errors import ConfigError

__all__ = ["config_error", "expected", "short_repr", "unknown_message"]

REPR_LIMIT = 200  # characters of an offending value shown in a message


def short_repr(value: Any, limit: int = REPR_LIMIT) -> str:
    """``repr(value)`` cut to ``limit`` characters, without building the whole repr of a huge
    value (a YAML alias bomb expands to gigabytes when printed)."""
    import reprlib

    r = reprlib.Repr()
    r.maxlevel, r.maxdict, r.maxlist, r.maxtuple, r.maxset = 3, 8, 8, 8, 8
    r.maxstring, r.maxother, r.maxlong = limit, limit, 40
    text = r.repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."

_EXPECTED = {
    "int_type": "an integer", "bool_type": "true or false", "string_type": "a string",
    "float_type": "a number", "finite_number": "a number", "list_type": "a list",
    "tuple_type": "a list", "dict_type": "a mapping", "dataclass_type": "a mapping of keys",
    "too_short": "at least one item",
}


def config_error(err: ValidationError, where: str, sections: dict[str, Any],
                 section: str | None = None) -> ConfigError:
    """One readable message for pydantic's errors: unknown keys first (with a did-you-mean),
    then type errors, then a section's own checks; the location as ``section.key[index]``.
    ``sections``: name → section class; ``section``: the name of the one section validated, when
    ``err`` is that section's own (its locations start at the key)."""
    errors: list[Any] = list(err.errors())
    if section is not None:
        errors = [{**e, "loc": (section, *e["loc"])} for e in errors]
    unknown = [e for e in errors if e["type"] == "unexpected_keyword_argument"]
    if unknown:
        parent = unknown[0]["loc"][:-1]
        keys = [str(e["loc"][-1]) for e in unknown if e["loc"][:-1] == parent]
        return ConfigError(unknown_message(where, tuple(map(str, parent)), keys, sections))
    e = min(errors, key=lambda e: e["type"] == "value_error")
    loc = e["loc"]
    # Sections are flat: loc is (section, key, then union members' names and list indices).
    path = ".".join(str(p) for p in loc[:2]) + "".join(f"[{p}]" for p in loc[2:] if isinstance(p, int))
    members = [_member_name(str(x["loc"][2])) for x in errors if x["loc"][:2] == loc[:2]
               and len(x["loc"]) > 2 and isinstance(x["loc"][2], str)]
    if members:
        value = next(x["input"] for x in errors if x["loc"][:2] == loc[:2])
        return ConfigError(f"{where}: {path}: {short_repr(value)} fits none of {' | '.join(dict.fromkeys(members))}")
    if e["type"] in ("missing", "missing_argument"):
        return ConfigError(f"{where}: {path}: required (it has no default)")
    if e["type"] == "value_error":  # a section's own check (ModelConfig's)
        return ConfigError(f"{where}: {path}: {e['msg'].removeprefix('Value error, ')}")
    return ConfigError(f"{where}: {path}: expected {expected(e)}, got {short_repr(e['input'])}")


def expected(e: Any) -> str:
    """What a pydantic error (one of ``ValidationError.errors()``) expected, as a config user
    reads it: ``an integer``, ``'drive' or 'frame'``."""
    if e["type"] == "literal_error":
        return str(e["msg"]).removeprefix("Input should be ")
    return _EXPECTED.get(e["type"], e["msg"])


def _member_name(name: str) -> str:
    """pydantic's name of a union member, as a config user writes it: ``'auto' | bool``,
    ``str | list[int]`` (a tuple is a list in YAML)."""
    name = re.sub(r"^literal\[(.*)\]$", r"\1", name)
    return re.sub(r"tuple\[(.*), \.\.\.\]", r"list[\1]", name)


def unknown_message(where: str, parent: tuple[str, ...], keys: list[str], sections: dict[str, Any]) -> str:
    if parent:
        what, valid = "key", [f.name for f in dataclasses.fields(sections[parent[0]])]
        where = f"{where}: {'.'.join(parent)}"
    else:
        what, valid = "section", list(sections)
    close = difflib.get_close_matches(keys[0], valid, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return (f"{where}: unknown {what}{'s' if len(keys) > 1 else ''} {', '.join(map(repr, keys))}"
            f"{hint}; valid {what}s are: {', '.join(valid)}")
