"""``mde prepare-kitti``'s config: one section, ``prepare``, a pydantic dataclass. The CLI builds
it from ``--config FILE`` ⊕ ``--set prepare.KEY=VALUE`` ⊕ its flags (each flag is sugar for one
key; mde.kitti.cli), so the defaults live here only; the docs' key table is rendered from it
(docs/datasets.md, tools/key_tables.py).

The dataset's fingerprint is :meth:`PrepareConfig.fingerprint_options`: the keys, in this order,
that change the output bytes. A key added later must stay out of it at its default (as ``subset``
is), or every dataset prepared before it stops resuming.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, StrictBool, StrictInt, StrictStr
from pydantic.dataclasses import dataclass

from mde.config.types import STRICT, ImageSize, Number, Ratio, Workers
from mde.format.splitwriter import DEFAULT_BATCH_ROWS

__all__ = ["PrepareConfig", "SECTION", "resolve_test_gt"]

SECTION = "prepare"


@dataclass(frozen=True, config=STRICT)
class PrepareConfig:
    # The descriptions are the notes of the key table (docs/datasets.md); each names its flag.
    raw: Annotated[Path, Field(description="`--raw`: the KITTI raw root, holding <date>/calib_*.txt and <date>/<drive>/")]
    out: Annotated[Path, Field(description="`--out`: the dataset directory")]
    annotated: Annotated[Path | None, Field(description="`--annotated`: the annotated depth root, holding train/ and val/")] = None
    train_split: Annotated[StrictStr, Field(description="`--train-split`: a bundled split name or a file of frame lines")] = (
        "eigen-bts")
    test_split: Annotated[StrictStr, Field(description="`--test-split`: eigen = the 697 Eigen test frames")] = "eigen"
    image_size: Annotated[ImageSize, Field(
        description="`--image-size`: the train splits' stored size, [H, W] or HxW; null or native = the source's")] = (256, 512)
    labeled_ratio: Annotated[Ratio, Field(
        description="`--labeled-ratio`: labeled : unlabeled frames; quote it in YAML")] = "1:6"
    seed: Annotated[StrictInt, Field(description="`--seed`: of the partition and the subset")] = 0
    # A seeded fraction of the train list's frames (None = all)
    subset: Annotated[Number | None, Field(description="`--subset`: a seeded fraction of the train frames")] = None
    train_gt: Annotated[Literal["auto", "raw", "annotated"], Field(
        description="`--train-gt`: auto = annotated when `annotated` is given, else raw")] = "auto"
    test_gt: Annotated[Literal["auto", "both", "raw", "annotated"], Field(
        description="`--test-gt`: auto = both when `annotated` is given, else raw")] = "auto"
    val: Annotated[StrictBool, Field(description="`--no-val` = false")] = True
    labeled_drives: Annotated[list[StrictStr] | None, Field(
        description="`--labeled-drives FILE`: partition by drive")] = None
    val_drives: Annotated[list[StrictStr] | None, Field(description="`--val-drives FILE`")] = None
    sides: Annotated[tuple[Literal["l", "r"], ...], Field(description="`--cameras both` = [l, r], `left` = [l]")] = (
        "l", "r")
    compression: Annotated[Literal["zstd", "lz4", "none"], Field(description="`--compression`")] = "zstd"
    compression_level: Annotated[StrictInt | None, Field(
        description="`--compression-level`: zstd only, 1-22; null = 1")] = None  # images barely compress further
    image_filter: Annotated[Literal["bilinear", "area"], Field(description="the train images' resize filter; no flag")] = (
        "bilinear")
    depth_resize: Annotated[Literal["nearest", "min", "min-pool", "closest"], Field(
        description="the rule that resizes sparse depth; no flag")] = "nearest"
    shard_rows: Annotated[StrictInt, Field(description="`--shard-rows`")] = 512
    batch_rows: Annotated[StrictInt, Field(description="rows per record batch; a dataset resumes with its own")] = (
        DEFAULT_BATCH_ROWS)
    # Resolved at construction (null → the count), so --print-config shows the count a run uses.
    workers: Workers = Field(default=None, validate_default=True,
                             description="`--workers`: null = the available cores, at most 8")
    skip_missing: Annotated[StrictBool, Field(description="`--skip-missing`")] = False
    allow_overlap: Annotated[StrictBool, Field(description="`--allow-overlap`")] = False
    progress: Annotated[StrictBool, Field(description="`--no-progress` = false")] = True

    def fingerprint_options(self) -> dict[str, Any]:
        """Options that change the output bytes (workers, progress do not)."""
        d = asdict(self)
        for k in ("out", "workers", "progress", "skip_missing"):
            d.pop(k)
        if d["subset"] is None:
            d.pop("subset")  # added later: datasets prepared before it keep their options and resume
        d["test_gt"] = resolve_test_gt(self)
        return json.loads(json.dumps(d, default=str))


def resolve_test_gt(cfg: PrepareConfig) -> str:
    """``test_gt`` with ``auto`` resolved: ``both`` when ``annotated`` is given, else ``raw``."""
    if cfg.test_gt == "auto":
        return "both" if cfg.annotated else "raw"
    return cfg.test_gt
