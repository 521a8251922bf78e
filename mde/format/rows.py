"""Rows of the Arrow shards, read with plain pyarrow (no Rust): decoding, iteration, random access.

Columns and encodings are those of docs/shards.md: ``image`` is H·W·3 uint8 RGB, ``depth`` H·W
uint16 little-endian metres·256 (0 = invalid, NULL = no GT of this kind), ``height``/``width`` the
stored size of the row. Schema metadata ``b"mde"`` is a JSON object (format version, split,
depth source, provenance) that :class:`~mde.format.shard_meta.ShardMeta` defines and reads.

The split readers (:func:`iter_rows`, :class:`SplitRows`) hold every shard to its manifest entry
before reading it (:mod:`mde.format.integrity`); the single-file helpers read what they are given.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from mde.errors import ShardError
from mde.format.integrity import check_rows, check_shard
from mde.format.manifest import Manifest
from mde.format.shard_meta import ShardMeta

__all__ = ["decode_image", "decode_depth", "decode_row", "open_shard", "shard_metadata", "count_rows", "shard_keys",
           "iter_shard_rows", "iter_rows", "SplitRows"]


def decode_image(buf: Any, height: int, width: int, *, where: str = "image") -> np.ndarray:
    """``H × W × 3`` uint8 view of an RGB buffer (read-only)."""
    a = np.frombuffer(buf, dtype=np.uint8)
    if a.size != height * width * 3:
        raise ShardError(f"{where}: image has {a.size} bytes, expected {height}*{width}*3")
    return a.reshape(height, width, 3)


def decode_depth(buf: Any, height: int, width: int, *, where: str = "depth") -> np.ndarray:
    """``H × W`` float32 metres from little-endian uint16 depth·256 (0 stays 0 = invalid)."""
    a = np.frombuffer(buf, dtype="<u2")
    if a.size != height * width:
        raise ShardError(f"{where}: depth has {a.size} values, expected {height}*{width}")
    return a.reshape(height, width).astype(np.float32) / np.float32(256.0)


def decode_row(row: dict[str, Any], *, where: str | None = None) -> dict[str, Any]:
    """A row's binary ``image`` / ``depth`` cells as (H, W, 3) uint8 / (H, W) float32 metres
    (a NULL cell stays None)."""
    h, w = row.get("height"), row.get("width")
    where = where or f"row {row.get('key')!r}"
    out = dict(row)
    if row.get("image") is not None:
        out["image"] = decode_image(row["image"], h, w, where=where)  # type: ignore[arg-type]
    if row.get("depth") is not None:
        out["depth"] = decode_depth(row["depth"], h, w, where=where)  # type: ignore[arg-type]
    return out


def open_shard(path: str | Path) -> Any:
    """A ``pyarrow.ipc.RecordBatchFileReader`` over the memory-mapped shard."""
    import pyarrow as pa

    try:
        # No context manager: numpy views handed out keep the mapping alive.
        return pa.ipc.open_file(pa.memory_map(str(path), "r"))
    except (OSError, pa.ArrowInvalid) as exc:
        raise ShardError(f"{path}: not an Arrow IPC file ({exc})") from exc


def shard_metadata(reader: Any, path: str | Path) -> ShardMeta | None:
    """The shard's ``b"mde"`` schema metadata, typed (:class:`~mde.format.shard_meta.ShardMeta`),
    or None when it has none; a malformed one is a ShardError naming ``path`` and the key."""
    return ShardMeta.from_schema(reader.schema.metadata, path)


def count_rows(path: str | Path) -> int:
    """Rows of one shard, decoding only its narrowest column (cheap next to a full read: the
    image cells are never decompressed)."""
    import pyarrow as pa

    try:
        schema = pa.ipc.open_file(pa.memory_map(str(path), "r")).schema
        names = schema.names
        pick = next((names.index(c) for c in ("height", "width", "key") if c in names), 0)
        r = pa.ipc.open_file(pa.memory_map(str(path), "r"), options=pa.ipc.IpcReadOptions(included_fields=[pick]))
        return sum(r.get_batch(i).num_rows for i in range(r.num_record_batches))
    except (OSError, pa.ArrowException) as exc:
        raise ShardError(f"{path}: not an Arrow IPC file ({exc})") from exc


def _batch(r: Any, i: int, path: str | Path) -> Any:
    """Record batch ``i``; a body that does not decode (a bad zstd frame, a bad buffer) is a
    corrupt shard naming the file, not an OSError traceback."""
    import pyarrow as pa

    try:
        return r.get_batch(i)
    except (OSError, pa.ArrowException) as exc:
        raise ShardError(f"{path}: record batch {i} is corrupt ({exc})") from None


def shard_keys(path: str | Path) -> list[str]:
    """The ``key`` column of one shard, in row order."""
    r = open_shard(path)
    keys: list[str] = []
    for i in range(r.num_record_batches):
        keys += _batch(r, i, path).column("key").to_pylist()
    return keys


def iter_shard_rows(path: str | Path, columns: list[str] | None = None) -> Iterator[dict[str, Any]]:
    """Decoded rows of one shard (only ``columns`` when given)."""
    r = open_shard(path)
    for i in range(r.num_record_batches):
        b = _batch(r, i, path)
        if columns is not None:
            b = b.select(columns)
        for row in b.to_pylist():
            yield decode_row(row, where=f"{path} (key {row.get('key')!r})")


def iter_rows(split_dir: str | Path, columns: list[str] | None = None) -> Iterator[dict[str, Any]]:
    """Rows of a prepared split as numpy arrays, in manifest order (each shard checked against
    its manifest entry before its first row)."""
    for entry in Manifest.read(split_dir).shards:
        path = check_shard(split_dir, entry)
        n = 0
        for row in iter_shard_rows(path, columns):
            n += 1
            yield row
        check_rows(path, entry, n)


class SplitRows:
    """Random access to a split's images by global row index (rows numbered in manifest order).

    Keys are read up front; image columns one shard at a time, the two most recent kept."""

    def __init__(self, split_dir: str | Path, manifest: Manifest | None = None) -> None:
        self.dir = Path(split_dir)
        self.manifest = manifest if manifest is not None else Manifest.read(self.dir)
        self.files = [check_shard(self.dir, e) for e in self.manifest.shards]
        keys: list[str] = []
        counts = []
        for f, e in zip(self.files, self.manifest.shards):
            k = shard_keys(f)
            check_rows(f, e, len(k))
            keys += k
            counts.append(len(k))
        self.keys = keys
        self.offsets = np.cumsum([0] + counts)
        self._cache: dict[int, Any] = {}

    def __len__(self) -> int:
        return len(self.keys)

    def _columns(self, s: int) -> Any:
        if s not in self._cache:
            if len(self._cache) >= 2:
                self._cache.pop(next(iter(self._cache)))
            t = open_shard(self.files[s]).read_all().select(["key", "height", "width", "image"])
            self._cache[s] = (t.column("image").combine_chunks(), t.column("height").to_pylist(),
                              t.column("width").to_pylist())
        return self._cache[s]

    def image(self, g: int) -> np.ndarray:
        s = int(np.searchsorted(self.offsets, g, side="right") - 1)
        col, hs, ws = self._columns(s)
        i = g - int(self.offsets[s])
        return np.frombuffer(col[i].as_buffer(), np.uint8).reshape(hs[i], ws[i], 3)
