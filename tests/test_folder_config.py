"""prepare-folder's config (mde.folder.config): the fingerprint options a dataset was prepared
with stay the same keys, order and values (so datasets prepared before keep resuming)."""

from __future__ import annotations

import json

import pytest

from mde.folder.prepare import FolderPrepareConfig

# The options of datasets prepared before the config was pydantic, computed with that code
# (`mde prepare-folder` with the flags of each case): keys, order and values are the fingerprint
# a resume compares.
DEFAULT_OPTIONS = {
    "root": "data/root", "image_size": [256, 512], "labeled_ratio": "1:6", "seed": 0, "partition": "frame",
    "labeled_sequences": None, "val_sequences": None, "test_sequences": None, "test_fraction": 0.2, "gt": "auto",
    "val": True, "sides": ["l", "r"], "compression": "zstd", "compression_level": None, "image_filter": "bilinear",
    "depth_resize": "nearest", "shard_rows": 512, "batch_rows": 1, "allow_overlap": False,
}
# --image-size native --labeled-ratio 1:1 --seed 3 --partition sequence --test-fraction 0 --gt depth
# --no-val --cameras left --compression lz4 --shard-rows 4 --workers 2 --allow-overlap --no-progress
OPTIONS_A = {
    **DEFAULT_OPTIONS, "root": "/r", "image_size": None, "labeled_ratio": "1:1", "seed": 3, "partition": "sequence",
    "test_fraction": 0.0, "gt": "depth", "val": False, "sides": ["l"], "compression": "lz4", "shard_rows": 4,
    "allow_overlap": True,
}
# --image-size 8x16 --labeled-sequences seq_a,seq_b/0003 --val-sequences @FILE (the same two)
# --test-sequences seq_c --compression-level 5 --test-fraction 0.5
OPTIONS_B = {
    **DEFAULT_OPTIONS, "root": "/r", "image_size": [8, 16], "labeled_sequences": ["seq_a", "seq_b/0003"],
    "val_sequences": ["seq_a", "seq_b/0003"], "test_sequences": ["seq_c"], "test_fraction": 0.5,
    "compression_level": 5,
}


def _text(opts: dict) -> str:
    return json.dumps(opts)  # order and int/float included


@pytest.mark.parametrize("kw, want", [
    (dict(root="data/root", out="o"), DEFAULT_OPTIONS),
    (dict(root="/r", out="o", image_size=None, labeled_ratio="1:1", seed=3, partition="sequence", test_fraction=0.0,
          gt="depth", val=False, sides=("l",), compression="lz4", shard_rows=4, workers=2, allow_overlap=True,
          progress=False), OPTIONS_A),
    (dict(root="/r", out="o", image_size=(8, 16), labeled_sequences=["seq_a", "seq_b/0003"],
          val_sequences=["seq_a", "seq_b/0003"], test_sequences=["seq_c"], compression_level=5, test_fraction=0.5),
     OPTIONS_B),
])
def test_api_keeps_the_fingerprint(kw, want):
    assert _text(FolderPrepareConfig(**kw).fingerprint_options()) == _text(want)
