"""The docs' key tables, rendered from a config's schema, so that a default or a note written in
the code is the one the docs show (tools/key_tables.py rewrites the docs; a test fails when a
doc and the schema disagree).

A table has one row per section, its keys in schema order, each as ``key`` default (note), or
(``per_key``, for a config of one long section) one row per key: ``section.key`` | default | note.
The default is the field's default (or its factory's value; ``required`` where it has none), the
note the field's ``Field(description=...)``, written as a table reader needs it (short; the
code's comments say why).
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from typing import Any

__all__ = ["format_default", "key_table", "replace_block", "BEGIN", "END"]

# The marker comments around a generated block: ``<!-- keys:NAME ... -->`` … ``<!-- /keys:NAME -->``.
BEGIN = "<!-- keys:{name} (generated from the schema by `python tools/key_tables.py`; do not edit by hand) -->"
END = "<!-- /keys:{name} -->"


def format_default(value: Any) -> str:
    """A default as the docs write it: YAML-ish scalars (``null``, ``true``), ``80`` for 80.0,
    ``1e-4`` for 0.0001, lists of bare strings."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if value.is_integer():
            return str(int(value))
        if 0 < abs(value) < 1e-3:  # 1e-4, not 0.0001
            mantissa, exponent = f"{value:e}".split("e")
            return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(format_default(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {format_default(v)}" for k, v in value.items()) + "}"
    return str(value)


def _default(f: dataclasses.Field[Any], info: Any = None) -> tuple[bool, Any]:
    if info is not None:  # pydantic's field: a ``= Field(default=...)`` is its default, not the FieldInfo
        if info.is_required():
            return False, None
        return True, info.get_default(call_default_factory=True)
    if f.default is not dataclasses.MISSING:
        return True, f.default
    if f.default_factory is not dataclasses.MISSING:
        return True, f.default_factory()
    return False, None


def _keys(cls: type) -> list[tuple[str, str, str | None]]:
    """(key, its default as written, its note) in schema order."""
    infos = getattr(cls, "__pydantic_fields__", {})
    out = []
    for f in dataclasses.fields(cls):
        info = infos.get(f.name)
        has_default, value = _default(f, info)
        out.append((f.name, format_default(value) if has_default else "required", info and info.description))
    return out


def section_keys(cls: type) -> str:
    """One section's keys: ``key`` default (note), comma-separated."""
    return ", ".join(f"`{k}` {default}" + (f" ({note})" if note else "") for k, default, note in _keys(cls))


def key_table(sections: Mapping[str, type], *, per_key: bool = False) -> str:
    """The markdown table of every section's keys with their defaults and notes."""
    if per_key:
        rows = ["| key | default | note |", "|---|---|---|"]
        rows += [f"| `{name}.{k}` | {default} | {note or ''} |".replace(" |  |", " | |")
                 for name, cls in sections.items() for k, default, note in _keys(cls)]
    else:
        rows = ["| section | keys (defaults) |", "|---|---|"]
        rows += [f"| `{name}` | {section_keys(cls)} |" for name, cls in sections.items()]
    return "\n".join(rows) + "\n"


def replace_block(text: str, name: str, body: str) -> str:
    """``text`` with the block between ``name``'s marker comments replaced by ``body``.
    Raises LookupError when the markers are missing (a doc that lost them is not silently left
    out of the check)."""
    begin, end = BEGIN.format(name=name), END.format(name=name)
    pattern = re.compile(re.escape(begin) + r"\n.*?" + re.escape(end), re.DOTALL)
    if not pattern.search(text):
        raise LookupError(f"no generated block {name!r}: expected the lines {begin!r} … {end!r}")
    return pattern.sub(lambda _: f"{begin}\n{body}{end}", text, count=1)
