"""File names inside a prepared dataset and a pseudo-label generation (docs/shards.md)."""

from __future__ import annotations

from pathlib import Path

from mde.errors import MissingInputError

__all__ = ["MANIFEST", "PREPARE_STATE", "part_name", "pseudo_name", "pseudo_prefix", "pseudo_world_tag",
           "find_split_dir"]

MANIFEST = "manifest.json"
PREPARE_STATE = "prepare.json"  # a prepared dataset's options and split lists, beside its split folders


def part_name(index: int) -> str:
    """Shard ``index`` of a prepared split."""
    return f"part-{index:05d}.arrow"


def pseudo_name(rank: int, world: int, part: int) -> str:
    """Part ``part`` of what rank ``rank`` of ``world`` labelled."""
    return f"{pseudo_prefix(rank, world)}{part:05d}.arrow"


def pseudo_prefix(rank: int, world: int) -> str:
    """Start of every file name of one rank's shards."""
    return f"pseudo-{rank:05d}{pseudo_world_tag(world)}"


def pseudo_world_tag(world: int) -> str:
    """The part of a pseudo-label file name that says which world size wrote it."""
    return f"-of-{world:05d}-"


def find_split_dir(data: str | Path, split: str) -> Path:
    """``DATA/<split>`` if it holds a manifest, else ``DATA`` itself if it does (a split directory
    given directly)."""
    data = Path(data)
    for cand in (data / split, data):
        if (cand / MANIFEST).is_file():
            return cand
    raise MissingInputError(
        f"{data / split / MANIFEST}: not found (expected a prepared dataset directory with "
        f"{split}/{MANIFEST}, as written by `mde prepare-kitti`)"
    )
