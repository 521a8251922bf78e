"""What ``mde inspect`` prints: a shard file, a split directory or a whole prepared dataset,
each shard verified against its manifest (size, rows and, unless ``--quick``, sha256; a shard
file is held to the manifest beside it, and one that differs is reported, not parsed). A
manifest entry that breaks the path rule (:mod:`mde.format.paths`: absolute, ``..``, a symlink
out of the directory, listed twice) is refused before anything is opened (exit 2)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from mde.errors import MissingInputError, ShardError
from mde.format.integrity import listed_entry
from mde.format.manifest import Manifest, ShardCheck, ShardEntry
from mde.format.naming import MANIFEST, PREPARE_STATE
from mde.format.shard_meta import ShardMeta

__all__ = ["describe_shard", "inspect_path"]


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} TiB"


def _or(value: object, absent: str) -> str:
    return absent if value is None else str(value)


def describe_shard(path: Path) -> list[str]:
    import pyarrow as pa

    try:
        return _describe(pa, path)
    except (OSError, pa.ArrowException) as e:
        raise ShardError(f"{path}: not a readable Arrow IPC shard ({e})") from e


def _describe(pa: Any, path: Path) -> list[str]:
    lines = []
    with pa.memory_map(str(path)) as src:
        r = pa.ipc.open_file(src)
        rows = sum(r.get_batch(i).num_rows for i in range(r.num_record_batches))
        # A malformed b"mde" entry does not stop the description (the file's rows and columns
        # are still worth showing); it is named on a line of its own instead of being guessed at.
        problem = None
        try:
            meta = ShardMeta.from_schema(r.schema.metadata, path) or ShardMeta()
        except ShardError as e:
            meta, problem = ShardMeta(), str(e)
        lines.append(f"{path}: {rows} rows in {r.num_record_batches} record batches, {_fmt_bytes(path.stat().st_size)}")
        lines.append(f"  compression: {_or(meta.compression, 'unknown')}, split: {_or(meta.split, '?')}, "
                     f"depth: {_or(meta.depth_source, '-')}, format v{_or(meta.format_version, '?')}")
        if problem is not None:
            lines.append(f"  metadata not read: {problem}")
        lines.append("  columns:")
        b0 = r.get_batch(0) if r.num_record_batches else None
        for f in r.schema:
            extra = ""
            if b0 is not None and b0.num_rows and pa.types.is_binary(f.type):
                col = b0.column(f.name)
                nulls = col.null_count
                extra = f"  ({_fmt_bytes(col.nbytes / max(1, b0.num_rows))}/row in memory{f', {nulls} null in batch 0' if nulls else ''})"
            lines.append(f"    {f.name:<14} {str(f.type):<8}{' nullable' if f.nullable else ''}{extra}")
        if b0 is not None and b0.num_rows:
            h, w = b0.column("height")[0].as_py(), b0.column("width")[0].as_py()
            lines.append(f"  stored size (row 0): {h}x{w}")
    return lines


def _check(entry: ShardEntry, directory: Path, deep: bool) -> ShardCheck:
    """:meth:`ShardEntry.check`, then the entry's row count against the file's."""
    from mde.format.rows import count_rows

    c = entry.check(directory, deep=deep)
    if not c.ok or entry.rows is None:
        return c
    try:
        n = count_rows(directory / entry.file)
    except ShardError as e:
        return ShardCheck(entry.file, False, f"unreadable ({e})")
    if n != entry.rows:
        return ShardCheck(entry.file, False, f"{n} rows != manifest {entry.rows}")
    return c


def inspect_path(path: Path, *, deep: bool = True) -> tuple[list[str], bool]:
    """Summary lines for a shard, a split directory or a prepared dataset; and whether all is ok."""
    path = Path(path)
    if path.is_file():
        entry = listed_entry(path)
        if entry is not None:
            c = _check(entry, path.parent, deep)
            if not c.ok:
                return [f"{path}: differs from {path.parent / MANIFEST}: {c.problem}"], False
        return describe_shard(path), True
    if (path / MANIFEST).is_file():
        return _inspect_split(path, deep=deep)
    subs = sorted(p for p in path.iterdir() if (p / MANIFEST).is_file()) if path.is_dir() else []
    if not subs:
        raise MissingInputError(f"{path}: not a shard file, a split directory or a prepared dataset")
    lines, ok = [], True
    prep = path / PREPARE_STATE
    if prep.is_file():
        try:
            info = json.loads(prep.read_text())
        except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
            raise ShardError(f"{prep}: corrupt ({e})") from None
        if not isinstance(info, dict):
            raise ShardError(f"{prep}: corrupt (not a JSON object)")
        opts = info.get("options")
        seed = opts.get("seed") if isinstance(opts, dict) else None
        lines.append(f"dataset {path} (mde {info.get('mde_version')}, seed {seed})")
    for s in subs:
        sl, sok = _inspect_split(s, deep=deep)
        lines += sl
        ok &= sok
    return lines, ok


def _inspect_split(d: Path, *, deep: bool) -> tuple[list[str], bool]:
    man = Manifest.read(d)
    checks = [_check(e, d, deep) for e in man.shards]
    ok = all(c.ok for c in checks) and bool(man.complete)
    total = sum(e.bytes or 0 for e in man.shards)
    lines = [
        f"{d.name}: {man.rows} rows in {len(man.shards)} shards, {_fmt_bytes(total)}, "
        f"compression {man.options.get('compression')}, depth {man.depth_source}, "
        f"size {man.meta.get('stored_size') or 'native'}; "
        + ("complete" if man.complete else "INCOMPLETE (rerun the prepare command to resume)")
    ]
    if man.null_depth_keys:
        lines.append(f"  {len(man.null_depth_keys)} rows without GT of this kind (null depth), e.g. {man.null_depth_keys[0]}")
    bad = [c for c in checks if not c.ok]
    lines.append(f"  manifest verification ({'sha256' if deep else 'sizes'}): "
                 + ("all shards ok" if not bad else f"{len(bad)} bad: " + "; ".join(f"{c.file}: {c.problem}" for c in bad[:5])))
    return lines, ok
