"""The one path rule for files a manifest names (Python side; the Rust core's is
``Manifest::validate`` in ``rust/mde-core/src/shard/manifest.rs``, the same rule).

Every ``shards[i].file`` of a ``manifest.json`` is a plain file name in the manifest's own
directory: not empty, not ``.`` or ``..``, no ``/`` or ``\\`` (so no absolute path and no ``..``
component), no NUL byte, not a temporary file of an unfinished write (``.tmp`` in the name), and
listed once. On top of the name, a reader resolves the file before opening it: a symlink is
followed only while it stays inside the (resolved) dataset directory, so a manifest can never make
mde read, hash or print anything outside the data it was pointed at. The row count an entry
declares is held to the file by the reader that opens it (:func:`mde.format.integrity.check_rows`).

A bad name or a duplicate is a :class:`~mde.errors.ShardError` (exit 2) naming the manifest and
the entry; it is raised when the manifest is read, before any shard is touched.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from mde.errors import ShardError

__all__ = ["name_problem", "check_entry_names", "resolve_entry", "leads_out"]


def name_problem(name: object) -> str | None:
    """Why ``name`` cannot be a manifest entry's file name (None: it can)."""
    if not isinstance(name, str):
        return f"{name!r} is not a file name"
    if name in ("", ".", ".."):
        return f"{name!r} is not a file name"
    if "\x00" in name:
        return f"{name!r} holds a NUL byte"
    if "/" in name or "\\" in name:
        return f"{name!r} is not a plain file name in the manifest's directory (absolute paths and '..' are refused)"
    if ".tmp" in name:
        return f"{name!r} is the temporary file of an unfinished write, not a finished shard"
    return None


def check_entry_names(names: Iterable[object], where: str | Path) -> None:
    """Every name plain and listed once; :class:`ShardError` naming ``where`` (the manifest) and
    the first bad entry."""
    seen: set[str] = set()
    for i, name in enumerate(names):
        problem = name_problem(name)
        if problem is not None:
            raise ShardError(f"{where}: shard entry {i}: {problem}")
        assert isinstance(name, str)
        if name in seen:
            raise ShardError(f"{where}: shard entry {i}: {name!r} is listed twice")
        seen.add(name)


def resolve_entry(dataset_dir: str | Path, name: str, *, manifest: str | Path | None = None) -> Path:
    """``dataset_dir / name`` once ``name`` passes the rule and the file it resolves to (through
    any symlinks) lies inside the resolved ``dataset_dir``. Returns the unresolved path (what
    messages name). A missing file is not refused here: the caller's size check reports it."""
    d = Path(dataset_dir)
    where = manifest if manifest is not None else d / "manifest.json"
    problem = name_problem(name)
    if problem is not None:
        raise ShardError(f"{where}: shard entry {problem}")
    path = d / name
    if leads_out(d, path):
        # The target is not named: the message must not tell what lies outside.
        raise ShardError(f"{where}: shard entry {name!r} is a symlink that leads out of {d}; "
                         "a dataset's files must lie inside its directory")
    return path


def leads_out(directory: str | Path, path: str | Path) -> bool:
    """Whether ``path`` (a file of ``directory``) is a symlink whose target lies outside the
    resolved ``directory``. The directory itself may be a link (datasets spread over disks)."""
    if not os.path.islink(path):
        return False
    real_dir = os.path.realpath(directory)
    target = os.path.realpath(path)
    return os.path.commonpath([real_dir, target]) != real_dir or target == real_dir
