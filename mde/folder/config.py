"""``mde prepare-folder``'s config: one section, ``prepare_folder``, a pydantic dataclass. The CLI
builds it from ``--config FILE`` ⊕ ``--set prepare_folder.KEY=VALUE`` ⊕ its flags (each flag is
sugar for one key; mde.folder.cli), so the defaults live here only; the docs' key table is
rendered from it (docs/datasets.md, tools/key_tables.py).

The dataset's fingerprint is :meth:`FolderPrepareConfig.fingerprint_options`: every key but
``out``, ``workers`` and ``progress``, in this order. A key added later must stay out of it at its
default, or every dataset prepared before it stops resuming (tests/test_folder_config.py holds
the options datasets were prepared with).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BeforeValidator, Field, StrictBool, StrictInt, StrictStr
from pydantic.dataclasses import dataclass

from mde.config.types import STRICT, ImageSize, Number, Ratio, Workers
from mde.format.splitwriter import DEFAULT_BATCH_ROWS

__all__ = ["FolderPrepareConfig", "GtChoice", "SECTION", "parse_entries_text"]

SECTION = "prepare_folder"

GtChoice = Literal["auto", "depth", "lidar"]


def parse_entries_text(text: str) -> list[str]:
    """``a,b/0003`` or ``@FILE`` (one entry per line, # comments) as the entries; ValueError
    naming FILE when it is not a file of UTF-8 text."""
    if text.startswith("@"):
        p = Path(text[1:])
        if not p.is_file():
            raise ValueError(f"{p}: no such file")
        try:
            lines = p.read_text(encoding="utf-8").splitlines()
        except UnicodeDecodeError as e:
            raise ValueError(f"{p}: not UTF-8 text (byte {e.start})") from None
        return [ln.strip() for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]
    return [e.strip() for e in text.split(",") if e.strip()]


def _entries(value: Any) -> Any:
    # The flags' spelling (``a,b/0003``, ``@FILE``) in a --set or a file too; a list stays a list.
    return parse_entries_text(value) if isinstance(value, str) else value


# SEQ or SEQ/FRAME entries (mde.folder.plan.parse_entries checks they exist).
Entries = Annotated[list[StrictStr] | None, BeforeValidator(_entries)]
_LISTS = "SEQ or SEQ/FRAME entries, a list or `a,b/0003` or `@FILE`"


@dataclass(frozen=True, config=STRICT)
class FolderPrepareConfig:
    # The descriptions are the notes of the key table (docs/datasets.md); each names its flag.
    # The fields' order is the fingerprint's: keep it.
    root: Annotated[Path, Field(description="`--root`: the dataset folder, one subfolder per sequence")]
    out: Annotated[Path, Field(description="`--out`: the dataset directory")]
    image_size: Annotated[ImageSize, Field(
        description="`--image-size`: the train splits' stored size, [H, W] or HxW; null or native = the source's")] = (256, 512)
    labeled_ratio: Annotated[Ratio, Field(
        description="`--labeled-ratio`: labeled : unlabeled frames of the seeded partition; quote it in YAML")] = "1:6"
    seed: Annotated[StrictInt, Field(description="`--seed`: of the test choice and the partition")] = 0
    partition: Annotated[Literal["frame", "sequence"], Field(
        description="`--partition`: the seeded partition, by frame or by whole sequence")] = "frame"
    labeled_sequences: Annotated[Entries, Field(
        description=f"`--labeled-sequences`: labeled frames instead of a seeded partition ({_LISTS})")] = None
    val_sequences: Annotated[Entries, Field(
        description="`--val-sequences`: with `labeled_sequences`, the val frames")] = None
    test_sequences: Annotated[Entries, Field(
        description="`--test-sequences`: the test frames; null = a seeded `test_fraction` of the sequences with GT")] = None
    test_fraction: Annotated[Number, Field(
        description="`--test-fraction`: without `test_sequences`, the share of sequences with GT held out as test; "
                    "0 = no test split")] = 0.2
    gt: Annotated[GtChoice, Field(
        description="`--gt`: auto = depth/ PNGs where they exist, else lidar/; depth or lidar = that one only")] = "auto"
    val: Annotated[StrictBool, Field(description="`--no-val` = false")] = True
    sides: Annotated[tuple[Literal["l", "r"], ...], Field(description="`--cameras both` = [l, r], `left` = [l]")] = (
        "l", "r")
    compression: Annotated[Literal["zstd", "lz4", "none"], Field(description="`--compression`")] = "zstd"
    compression_level: Annotated[StrictInt | None, Field(
        description="`--compression-level`: zstd only, 1-22; null = 1")] = None
    image_filter: Annotated[Literal["bilinear", "area"], Field(description="the train images' resize filter; no flag")] = (
        "bilinear")
    depth_resize: Annotated[Literal["nearest", "min", "min-pool", "closest"], Field(
        description="the rule that resizes sparse depth; no flag")] = "nearest"
    shard_rows: Annotated[StrictInt, Field(description="`--shard-rows`")] = 512
    batch_rows: Annotated[StrictInt, Field(description="rows per record batch; no flag")] = DEFAULT_BATCH_ROWS
    # Resolved at construction (null → the count), so --print-config shows the count a run uses.
    workers: Workers = Field(default=None, validate_default=True,
                             description="`--workers`: null = the available cores, at most 8")
    allow_overlap: Annotated[StrictBool, Field(description="`--allow-overlap`")] = False
    progress: Annotated[StrictBool, Field(description="`--no-progress` = false")] = True

    def fingerprint_options(self) -> dict[str, Any]:
        """Options that change the output bytes (out, workers, progress do not)."""
        d = asdict(self)
        for k in ("out", "workers", "progress"):
            d.pop(k)
        return json.loads(json.dumps(d, default=str))
