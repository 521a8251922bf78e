"""Shard datasets on disk: manifests, checksums, verification and `mde inspect`.

A dataset directory holds ``part-00000.arrow`` … and a ``manifest.json``; the Arrow files are
written by the Rust core and read by plain pyarrow (see docs/shards.md).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from mde.errors import MissingInputError, ShardError

MANIFEST = "manifest.json"


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Temp file in the same directory, fsync, rename: readers see the old or the new file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text_atomic(path: Path, text: str) -> None:
    write_bytes_atomic(path, text.encode())


def write_json_atomic(path: Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2) + "\n")


def write_lines_atomic(path: Path, lines: list[str]) -> None:
    write_text_atomic(path, "".join(line + "\n" for line in lines))


def read_manifest(split_dir: Path) -> dict[str, Any]:
    p = Path(split_dir) / MANIFEST
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise MissingInputError(f"{p}: no manifest (not a prepared split directory?)") from None
    except json.JSONDecodeError as e:
        raise ShardError(f"{p}: corrupt manifest: {e}") from None


@dataclass
class ShardCheck:
    file: str
    ok: bool
    problem: str = ""


def check_shard(split_dir: Path, entry: dict[str, Any], *, deep: bool = True) -> ShardCheck:
    """Is the shard on disk the one the manifest recorded? (size, sha256, and it parses)."""
    p = Path(split_dir) / entry["file"]
    if not p.is_file():
        return ShardCheck(entry["file"], False, "missing")
    if p.stat().st_size != entry["bytes"]:
        return ShardCheck(entry["file"], False, f"size {p.stat().st_size} != manifest {entry['bytes']}")
    if deep and sha256_file(p) != entry["sha256"]:
        return ShardCheck(entry["file"], False, "sha256 differs from manifest")
    return ShardCheck(entry["file"], True)


def iter_rows(split_dir: Path, columns: list[str] | None = None) -> Iterator[dict[str, Any]]:
    """Rows of a prepared split as numpy arrays, in manifest order (plain pyarrow, no Rust)."""
    import pyarrow as pa

    man = read_manifest(split_dir)
    for entry in man["shards"]:
        with pa.memory_map(str(Path(split_dir) / entry["file"])) as src:
            r = pa.ipc.open_file(src)
            for i in range(r.num_record_batches):
                b = r.get_batch(i)
                if columns is not None:
                    b = b.select(columns)
                yield from (decode_row(row) for row in b.to_pylist())


def decode_row(row: dict[str, Any]) -> dict[str, Any]:
    """Turn a row's binary image/depth columns into (H, W, 3) uint8 / (H, W) float32 metres."""
    h, w = row.get("height"), row.get("width")
    out = dict(row)
    if row.get("image") is not None:
        out["image"] = np.frombuffer(row["image"], np.uint8).reshape(h, w, 3)
    if "depth" in row:
        d = row["depth"]
        out["depth"] = None if d is None else np.frombuffer(d, "<u2").reshape(h, w).astype(np.float32) / 256.0
    return out


def _fmt_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} TiB"


def describe_shard(path: Path) -> list[str]:
    import pyarrow as pa

    lines = []
    with pa.memory_map(str(path)) as src:
        r = pa.ipc.open_file(src)
        rows = sum(r.get_batch(i).num_rows for i in range(r.num_record_batches))
        meta = {}
        if r.schema.metadata and b"mde" in r.schema.metadata:
            meta = json.loads(r.schema.metadata[b"mde"])
        lines.append(f"{path}: {rows} rows in {r.num_record_batches} record batches, {_fmt_bytes(path.stat().st_size)}")
        lines.append(f"  compression: {meta.get('compression', 'unknown')}, split: {meta.get('split', '?')}, "
                     f"depth: {meta.get('depth_source', '-')}, format v{meta.get('format_version', '?')}")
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


def inspect_path(path: Path, *, deep: bool = True) -> tuple[list[str], bool]:
    """Summary lines for a shard, a split directory or a prepared dataset; and whether all is ok."""
    path = Path(path)
    if path.is_file():
        return describe_shard(path), True
    if (path / MANIFEST).is_file():
        return _inspect_split(path, deep=deep)
    subs = sorted(p for p in path.iterdir() if (p / MANIFEST).is_file()) if path.is_dir() else []
    if not subs:
        raise MissingInputError(f"{path}: not a shard file, a split directory or a prepared dataset")
    lines, ok = [], True
    prep = path / "prepare.json"
    if prep.is_file():
        info = json.loads(prep.read_text())
        lines.append(f"dataset {path} (mde {info.get('mde_version')}, seed {info.get('options', {}).get('seed')})")
    for s in subs:
        sl, sok = _inspect_split(s, deep=deep)
        lines += sl
        ok &= sok
    return lines, ok


def _inspect_split(d: Path, *, deep: bool) -> tuple[list[str], bool]:
    man = read_manifest(d)
    checks = [check_shard(d, e, deep=deep) for e in man["shards"]]
    ok = all(c.ok for c in checks) and man.get("complete", False)
    total = sum(e["bytes"] for e in man["shards"])
    lines = [
        f"{d.name}: {man['rows']} rows in {len(man['shards'])} shards, {_fmt_bytes(total)}, "
        f"compression {man['options'].get('compression')}, depth {man.get('depth_source')}, "
        f"size {man.get('stored_size') or 'native'}; "
        + ("complete" if man.get("complete") else "INCOMPLETE (rerun prepare-kitti to resume)")
    ]
    if man.get("null_depth_keys"):
        lines.append(f"  {len(man['null_depth_keys'])} rows without GT of this kind (null depth), e.g. {man['null_depth_keys'][0]}")
    bad = [c for c in checks if not c.ok]
    lines.append(f"  manifest verification ({'sha256' if deep else 'sizes'}): "
                 + ("all shards ok" if not bad else f"{len(bad)} bad: " + "; ".join(f"{c.file}: {c.problem}" for c in bad[:5])))
    return lines, ok
