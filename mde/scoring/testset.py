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

Schema metadata ``b"mde"`` (:class:`~mde.format.shard_meta.ShardMeta`) is JSON with at least
``format_version`` (1), ``split`` and ``depth_source`` (``velo_x`` | ``camera_z`` | ``annotated``;
the Rust core's long forms ``velodyne_velo_x`` | ``velodyne_camera_z`` mean the same).

Test GT variants: ``mde prepare-kitti --annotated`` writes the test frames twice, once per GT:
``DATA/test`` (raw LiDAR, every frame of the test list, 697 for Eigen) and ``DATA/test-annotated``
(the improved GT, only the frames that have it, 652 for Eigen; the others are listed in its
manifest as ``missing_gt_keys``). :func:`gt_variant_splits` finds the variants a dataset holds.

Each shard is held to its manifest entry (size, sha256 once per process, rows) before it is
opened (:mod:`mde.format.integrity`): a difference is a :class:`~mde.errors.VerifyError` naming it.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mde.errors import InputError, VerifyError
from mde.format import Manifest, ShardEntry, find_split_dir
from mde.format.integrity import check_rows, check_shard
from mde.format.paths import resolve_entry
from mde.format.rows import decode_depth, decode_image, iter_shard_rows, open_shard, shard_metadata
from mde.format.shard_meta import ShardMeta

__all__ = [
    "SUPPORTED_FORMAT_VERSIONS",
    "DEPTH_SOURCES",
    "TestSetInfo",
    "GT_KINDS",
    "gt_kind",
    "gt_description",
    "annotated_split",
    "gt_variant_splits",
    "resolve_split_dir",
    "read_test_info",
    "iter_test_rows",
    "decode_image",
    "decode_depth",
]

SUPPORTED_FORMAT_VERSIONS = (1,)
DEPTH_SOURCES = {
    "annotated": "improved/annotated GT (KITTI depth completion)",
    # The names prepare-kitti writes (velo_x, camera_z) and the Rust core's long forms.
    "velo_x": "raw LiDAR, depth = x_velo (monodepth2 eigen export)",
    "camera_z": "raw LiDAR, depth = camera z",
    "velodyne_velo_x": "raw LiDAR, depth = x_velo (monodepth2 eigen export)",
    "velodyne_camera_z": "raw LiDAR, depth = camera z",
    # mde prepare-folder's sources (docs/datasets.md): the dataset's own depth PNGs, its projected
    # lidar scans (camera z), or both (the PNG wins where a frame has both).
    "depth_png": "the dataset's depth PNGs (depth/)",
    "lidar": "projected LiDAR, depth = camera z (lidar/)",
    "depth_png+lidar": "the dataset's depth PNGs, projected LiDAR (camera z) where a frame has none",
    # Not a shard source: the GT of mde.eval.stereo2015, listed so captions can describe it.
    "kitti2015_disp_occ_0": "KITTI 2015 disp_occ_0, all pixels incl. occluded, depth = f·B/disparity",
    "kitti2015_disp_noc_0": "KITTI 2015 disp_noc_0, non-occluded pixels, depth = f·B/disparity",
}
GT_KINDS = ("raw", "annotated")
ANNOTATED_SUFFIX = "-annotated"


def gt_description(depth_source: str) -> str:
    """What a ``depth_source`` name means, for captions (the name itself if unknown)."""
    return DEPTH_SOURCES.get(depth_source, depth_source)


def gt_kind(depth_source: str) -> str:
    """``annotated`` (improved GT), ``raw`` (projected LiDAR) or the name itself (other GT)."""
    if depth_source == "annotated":
        return "annotated"
    if depth_source.removeprefix("velodyne_") in ("velo_x", "camera_z", "lidar"):
        return "raw"
    return depth_source


def annotated_split(split: str) -> str:
    """The split directory holding the improved-GT copy of ``split`` (``test`` → ``test-annotated``)."""
    return split if split.endswith(ANNOTATED_SUFFIX) else split + ANNOTATED_SUFFIX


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
    # Frames of the test list left out of this split because they have no GT of this kind
    # (manifest ``missing_gt_keys``; e.g. the 45 Eigen frames in ``test-annotated``).
    missing_gt_keys: tuple[str, ...] = ()
    entries: tuple[ShardEntry, ...] = field(default=(), repr=False, compare=False)  # the manifest's

    @property
    def rows(self) -> int | None:
        """Total rows according to the manifest (None if a shard entry lacks ``rows``)."""
        if any(r is None for r in self.shard_rows):
            return None
        return sum(r for r in self.shard_rows if r is not None)

    @property
    def gt_description(self) -> str:
        return gt_description(self.depth_source)

    @property
    def gt_kind(self) -> str:
        return gt_kind(self.depth_source)


def resolve_split_dir(data_dir: str | Path, split: str = "test") -> Path:
    """``DATA/<split>`` if it has a manifest, else ``DATA`` itself if *it* has one."""
    return find_split_dir(data_dir, split)


def _listed_shards(split_dir: Path) -> tuple[list[Path], list[ShardEntry], Manifest]:
    manifest = Manifest.read(split_dir)
    path = split_dir / "manifest.json"
    shards = [resolve_entry(split_dir, e.file, manifest=path) for e in manifest.shards]
    if not shards:
        raise InputError(f"{path}: lists no shards")
    for s in shards:
        if not s.is_file():
            raise VerifyError(f"{s}: listed in {path} but missing")  # as inspect and the loader say
    return shards, manifest.shards, manifest


def _schema_meta(path: Path, reader: Any) -> ShardMeta:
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
    shards, entries, manifest = _listed_shards(split_dir)
    reader = open_shard(check_shard(split_dir, entries[0]))
    _check_schema(shards[0], reader)
    meta = _schema_meta(shards[0], reader)
    version = meta.format_version
    if version not in SUPPORTED_FORMAT_VERSIONS:
        raise InputError(
            f"{shards[0]}: format_version {version!r} is not supported (supported: "
            f"{SUPPORTED_FORMAT_VERSIONS})"
        )
    depth_source = meta.depth_source
    if depth_source is None:
        raise InputError(f"{shards[0]}: schema metadata lacks depth_source")
    return TestSetInfo(
        split_dir=split_dir,
        split=split if meta.split is None else meta.split,
        depth_source=depth_source,
        format_version=int(version),
        shards=tuple(shards),
        shard_rows=tuple(None if e.rows is None else int(e.rows) for e in entries),
        metadata=meta.to_dict(),
        missing_gt_keys=tuple(str(k) for k in manifest.meta.get("missing_gt_keys") or ()),
        entries=tuple(entries),
    )


def gt_variant_splits(data_dir: str | Path, split: str = "test", gt: str = "all") -> list[TestSetInfo]:
    """Every GT variant of ``split`` that ``data_dir`` holds: the improved-GT copy
    ``<split>-annotated`` (:func:`annotated_split`; SPEC §3's primary figures) and ``split`` itself
    (raw LiDAR), in that order, whichever exist.

    ``gt`` keeps only one kind: ``raw`` (LiDAR) or ``annotated``; ``all`` (default) keeps both.
    A dataset prepared before the two variants existed has ``test`` only, holding whichever GT
    ``--test-gt`` chose; that one is returned. ``data_dir`` may also be a split directory itself.
    """
    if gt not in ("all",) + GT_KINDS:
        raise InputError(f"GT kind must be all, raw or annotated, got {gt!r}")
    data = Path(data_dir)
    cands = list(dict.fromkeys([annotated_split(split), split]))
    found = [c for c in cands if (data / c / "manifest.json").is_file()]
    infos = [read_test_info(data, c) for c in found] if found else [read_test_info(data, split)]
    if gt != "all":
        kept = [i for i in infos if i.gt_kind == gt]
        if not kept:
            have = ", ".join(f"{i.split_dir.name} ({i.depth_source})" for i in infos)
            hint = "; prepare with `mde prepare-kitti --annotated ROOT`" if gt == "annotated" else ""
            raise InputError(f"{data}: no {gt} GT for split {split!r} (found: {have}){hint}")
        infos = kept
    return infos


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
        if meta.depth_source != info.depth_source:
            raise InputError(
                f"{path}: depth_source {meta.depth_source!r} differs from "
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
