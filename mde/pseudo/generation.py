"""A pseudo-label generation's directory: where it may be written, whether it is complete, and
the check that its shards hold every source row once before the manifest marks it done."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from mde.errors import InputError
from mde.format import Manifest, manifest_path
from mde.format.rows import shard_keys

__all__ = ["refuse_overlap", "verify_generation", "check_complete"]


def refuse_overlap(out: Path, source: Path) -> None:
    """A generation is written beside the split it labels, never into it (or around it): its
    manifest and shards would replace the split's own."""
    o, src = Path(os.path.realpath(out)), Path(os.path.realpath(source))
    if o == src or src in o.parents or o in src.parents:
        raise InputError(f"--out {out} overlaps the split it labels ({source}); write the pseudo-labels to their "
                         "own directory, e.g. runs/gen1/pseudo")


def verify_generation(out: Path, *, deep: bool = False) -> Manifest | None:
    """The manifest of a complete generation whose shards are all present (and, with ``deep``,
    match their sha256), else None."""
    if not manifest_path(out).is_file():
        return None
    try:
        man = Manifest.read(out)
    except InputError:
        return None
    if not man.complete or not all(c.ok for c in man.verify(out, deep=deep)):
        return None
    return man


def check_complete(out: Path, entries: list[dict[str, Any]], keys: list[str]) -> None:
    """Every key of the source split exactly once across the shards (read back from the files)."""
    seen: list[str] = []
    for e in entries:
        seen += shard_keys(out / e["file"])
    if len(seen) != len(set(seen)):
        raise InputError(f"{out}: a key was written twice across the shards")
    if set(seen) != set(keys):
        missing = sorted(set(keys) - set(seen))
        raise InputError(f"{out}: {len(missing)} source rows have no pseudo-label (e.g. {missing[:1]}); rerun")
