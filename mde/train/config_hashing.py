"""What of a config is hashed: canonical JSON, the keys left out of the hash (operational ones)
and the keys left out while they hold their default (added after configs were first hashed)."""

from __future__ import annotations

import hashlib
import json
from typing import Any

__all__ = ["OPERATIONAL", "OMIT_AT_DEFAULT", "canonical_json", "config_hash"]


# Keys that change how a run is executed, not what it computes: left out of the hash, so they
# may differ between a run and its resume.
OPERATIONAL = {
    ("data", "threads"),
    ("data", "prefetch"),
    ("train", "progress"),
    ("train", "log_every"),
    ("train", "checkpoint_every"),
    ("train", "keep_epochs"),
    ("train", "device"),
    ("pseudo", "batch_size"),
}


# Keys added after configs were first hashed: left out of ``to_dict`` (and so of every hash,
# checkpoint and run.json) while they hold their default, so configs that predate them keep
# their hashes and resume.
OMIT_AT_DEFAULT: dict[tuple[str, str], Any] = {
    ("train", "budget"): "epochs",
    ("iterate", "teacher_budget"): "own",
    ("data", "unlabeled_ratio"): 0,
    ("loss", "balance"): "pooled",
    ("loss", "pseudo_coverage"): "full",
    ("loss", "pseudo_top"): 0.0,
    ("model", "dropout_at"): "wasp",
    ("loss", "confidence"): "off",
    ("loss", "confidence_threshold"): 0.5,
    ("loss", "confidence_keep"): 0.8,
    ("pseudo", "mc_passes"): 8,
    ("train", "objective"): "supervised",
    ("loss", "smoothness_axes"): "xy",
    ("loss", "pseudo_drop_top"): 0.0,
    ("loss", "photometric_weight"): 20.0,  # 1.0 before the default changed: a hybrid config at 1 now hashes it
    ("loss", "photometric_scales"): 1,
    ("loss", "smoothness_weight"): 0.1,
    ("data", "stereo_splits"): None,
    ("pseudo", "bf16"): False,
}


def canonical_json(obj: Any) -> str:
    """Sorted keys, no whitespace, floats in repr form: equal configs give equal bytes."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def config_hash(obj: Any) -> str:
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()
