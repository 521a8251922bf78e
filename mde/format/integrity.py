"""Shards held to their manifest entry before anything reads them (docs/shards.md, "Integrity").

Every reader (the Rust loader, ``read_pseudo``, evaluation, ``mde inspect``, the pyarrow readers
of :mod:`mde.format.rows`) checks a shard's **size** (free; catches truncation), its **sha256**
and, after reading, its **row count** against the manifest entry that lists it. A mismatch is a
:class:`~mde.errors.VerifyError` (exit code 4) naming the file and what differs.

The sha256 pass reads the whole file once, before the file's first use, and is remembered per
process (by the file's device, inode, size, mtime and ctime, and the expected digest) in the
native module, shared with the Rust readers: a file a loader already verified is not hashed again
by the evaluation in the same process, and a file rewritten since is. ``MDE_VERIFY=0`` (or
``false`` / ``off`` / ``no``) skips the sha256 pass, for data known good on slow storage; sizes
and row counts are still checked.
"""

from __future__ import annotations

import os
from pathlib import Path

from mde.errors import VerifyError
from mde.format.manifest import Manifest, ShardEntry
from mde.format.naming import MANIFEST
from mde.format.paths import resolve_entry

__all__ = ["VERIFY_ENV", "sha256_enabled", "check_shard", "check_rows", "listed_entry", "check_listed",
           "hashes_computed"]

VERIFY_ENV = "MDE_VERIFY"


def sha256_enabled() -> bool:
    """Whether readers hash shards against their manifest (the default; see ``MDE_VERIFY``)."""
    return os.environ.get(VERIFY_ENV, "").strip().lower() not in ("0", "false", "off", "no")


def check_shard(directory: str | Path, entry: ShardEntry) -> Path:
    """``directory / entry.file`` held to ``entry``: its size, and its sha256 once per process
    (unless ``MDE_VERIFY=0``). Returns the path; raises :class:`VerifyError` naming it, or
    :class:`~mde.errors.ShardError` when the entry leads out of ``directory``
    (:func:`mde.format.paths.resolve_entry`; nothing outside is opened)."""
    from mde import _native

    path = resolve_entry(directory, entry.file)
    _native.check_shard(str(path), bytes=entry.bytes, sha256=entry.sha256)
    return path


def check_rows(path: str | Path, entry: ShardEntry | None, rows: int) -> None:
    """A reader's row count of ``path`` against its manifest entry."""
    if entry is not None and entry.rows is not None and entry.rows != rows:
        raise VerifyError(f"{path}: {rows} rows but the manifest says {entry.rows} rows")


def listed_entry(path: str | Path) -> ShardEntry | None:
    """The entry of the manifest beside ``path`` (in its directory) that lists it, if any: how a
    reader handed one shard file finds what it must be."""
    path = Path(path)
    if not (path.parent / MANIFEST).is_file():
        return None
    return next((e for e in Manifest.read(path.parent).shards if e.file == path.name), None)


def check_listed(path: str | Path) -> ShardEntry | None:
    """:func:`check_shard` against the manifest beside ``path`` when one lists it; returns the
    entry (for :func:`check_rows`)."""
    entry = listed_entry(path)
    if entry is not None:
        check_shard(Path(path).parent, entry)
    return entry


def hashes_computed() -> int:
    """Full-file sha256 passes run by this process (Rust and Python readers together)."""
    from mde import _native

    return int(_native.shard_hashes_computed())
