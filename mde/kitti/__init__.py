"""KITTI raw data: bundled split lists, the labeled/unlabeled/val partition, and
``prepare-kitti`` (raw drives → Arrow shards, the heavy lifting in the Rust core)."""

from mde.kitti.splits import NAMED_SPLITS, Partition, partition_frames, resolve_split

__all__ = ["NAMED_SPLITS", "Partition", "partition_frames", "resolve_split"]
