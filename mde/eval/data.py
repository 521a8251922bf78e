"""Reader for prepared test shards (written by the Rust core, ``mde prepare-kitti``).

Layout: ``DATA/<split>/manifest.json`` plus Arrow IPC **file**-format shards listed in it, read in
manifest order. One row per test image:

============== ========= ==========================================================
column         type      meaning
============== ========= ==========================================================
key            utf8      ``<date>/<drive> <frame:010d> <l|r>``
drive          utf8      ``<date>_drive_<dddd>_sync``
frame          int32     frame index
side           utf8      ``l`` (image_02) or ``r`` (image_03)
height/width   int32     stored size (test split: the native size, e.g. 375×1242)
native_*       int32     native KITTI size
fx fy cx cy    float32   intrinsics at the stored size
image          binary    H·W·3 uint8 RGB, row-major
depth          binary?   H·W uint16 little-endian, metres·256, 0 = invalid;
                         NULL = the frame has no GT of this kind (e.g. the 45 Eigen frames
                         without annotated GT): reported and excluded, never zero-filled
============== ========= ==========================================================

Schema metadata ``b"mde"`` is JSON with at least ``format_version`` (1), ``split`` and
``depth_source`` (``velodyne_velo_x`` | ``velodyne_camera_z`` | ``annotated``).

Each shard is held to its manifest entry (size, sha256 once per process, rows) before it is
opened (:mod:`mde.format.integrity`): a difference is a :class:`~mde.errors.VerifyError` naming it.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mde.errors import InputError
from mde.format import Manifest, ShardEntry, find_split_dir
from mde.format.integrity import check_rows, check_shard
from mde.format.rows import decode_depth, decode_image, iter_shard_rows, open_shard, shard_metadata

__all__ = [
    "SUPPORTED_FORMAT_VERSIONS",
    "DEPTH_SOURCES",
    "TestSetInfo",
    "resolve_split_dir",
    "read_test_info",
    "iter_test_rows",
    "decode_image",
    "decode_depth",
]

SUPPORTED_FORMAT_VERSIONS = (1,)
DEPTH_SOURCES = {
    "annotated": "improved/annotated GT (KITTI depth completion)",
    "velodyne_velo_x": "raw LiDAR, depth = x_velo (monodepth2 eigen export)",
    "velodyne_camera_z": "raw LiDAR, depth = camera z",
    # Not a shard source: the GT of mde.eval.stereo2015, listed so captions can describe it.
    "kitti2015_disp_occ_0": "KITTI 2015 disp_occ_0, depth = f·B/disparity",
}
_REQUIRED = ("key", "height", "width", "image", "depth")
_SCALAR_COLUMNS = (
    "key", "drive", "frame", "side", "height", "width", "native_height", "native_width",
    "fx", "fy", "cx", "cy",
)


@dataclass(frozen=True)
class TestSetInfo:
    """What a prepared split says about itself (manifest + first shard's schema metadata)."""

    split_dir: Path
    split: str
    depth_source: str
    format_version: int
    shards: tuple[Path, ...]
    shard_rows: tuple[int | None, ...]
    metadata: dict[str, Any] = field(default_factory=dict)
    entries: tuple[ShardEntry, ...] = field(default=(), repr=False, compare=False)  # the manifest's

    @property
    def rows(self) -> int | None:
        """Total rows according to the manifest (None if a shard entry lacks ``rows``)."""
        if any(r is None for r in self.shard_rows):
            return None
        return sum(r for r in self.shard_rows if r is not None)

    @property
    def gt_description(self) -> str:
        return DEPTH_SOURCES.get(self.depth_source, self.depth_source)


def resolve_split_dir(data_dir: str | Path, split: str = "test") -> Path:
    """``DATA/<split>`` if it has a manifest, else ``DATA`` itself if *it* has one."""
    return find_split_dir(data_dir, split)


def _listed_shards(split_dir: Path) -> tuple[list[Path], list[ShardEntry]]:
    manifest = Manifest.read(split_dir)
    path = split_dir / "manifest.json"
    shards = [split_dir / e.file for e in manifest.shards]
    if not shards:
        raise InputError(f"{path}: lists no shards")
    for s in shards:
        if not s.is_file():
            raise InputError(f"{s}: listed in {path} but missing")
    return shards, manifest.shards


def _schema_meta(path: Path, reader: Any) -> dict[str, Any]:
    meta = shard_metadata(reader, path)
    if meta is None:
        raise InputError(f"{path}: schema metadata has no b'mde' entry")
    return meta


def _check_schema(path: Path, reader: Any) -> None:
    names = set(reader.schema.names)
    missing = [c for c in _REQUIRED if c not in names]
    if missing:
        raise InputError(f"{path}: missing column(s) {missing}")


def read_test_info(data_dir: str | Path, split: str = "test") -> TestSetInfo:
    """Describe a prepared split without reading any rows."""
    split_dir = resolve_split_dir(data_dir, split)
    shards, entries = _listed_shards(split_dir)
    reader = open_shard(check_shard(split_dir, entries[0]))
    _check_schema(shards[0], reader)
    meta = _schema_meta(shards[0], reader)
    version = meta.get("format_version")
    if version not in SUPPORTED_FORMAT_VERSIONS:
        raise InputError(
            f"{shards[0]}: format_version {version!r} is not supported (supported: "
            f"{SUPPORTED_FORMAT_VERSIONS})"
        )
    depth_source = meta.get("depth_source")
    if not isinstance(depth_source, str):
        raise InputError(f"{shards[0]}: schema metadata lacks depth_source")
    return TestSetInfo(
        split_dir=split_dir,
        split=str(meta.get("split", split)),
        depth_source=depth_source,
        format_version=int(version),
        shards=tuple(shards),
        shard_rows=tuple(None if e.rows is None else int(e.rows) for e in entries),
        metadata=meta,
        entries=tuple(entries),
    )


def iter_test_rows(
    data_dir: str | Path, split: str = "test", *, with_images: bool = True
) -> Iterator[dict[str, Any]]:
    """Yield one dict per row, shards in manifest order.

    Keys: the scalar columns present (``key``, ``drive``, ``frame``, ``side``, ``height``,
    ``width``, ``native_height``, ``native_width``, ``fx``, ``fy``, ``cx``, ``cy``), ``image``
    (``H×W×3`` uint8, read-only; None if ``with_images=False``) and ``depth`` (``H×W`` float32 m,
    or **None** where the shard stores NULL), plus ``shard`` (the file it came from).
    """
    info = read_test_info(data_dir, split)
    for path, entry in zip(info.shards, info.entries):
        check_shard(info.split_dir, entry)
        reader = open_shard(path)
        _check_schema(path, reader)
        meta = _schema_meta(path, reader)
        if meta.get("depth_source") != info.depth_source:
            raise InputError(
                f"{path}: depth_source {meta.get('depth_source')!r} differs from "
                f"{info.shards[0].name}'s {info.depth_source!r}"
            )
        names = reader.schema.names
        columns = [c for c in _SCALAR_COLUMNS if c in names] + (["image"] if with_images else []) + ["depth"]
        seen = 0
        for row in iter_shard_rows(path, columns):
            if with_images and row["image"] is None:
                raise InputError(f"{path} (key {row['key']!r}): image is NULL")
            row.setdefault("image", None)
            row["shard"] = path
            seen += 1
            yield row
        check_rows(path, entry, seen)
