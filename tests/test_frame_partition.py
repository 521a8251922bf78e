"""The synthetic world's frame partition (the thesis's layout, issue 21 item 6): labeled and
unlabeled frames come from the same drives. Its own file: it renders a world of its own, and the
suite's parallel workers take one file each."""

from __future__ import annotations

import pytest

from test_hybrid import _keys


def test_frame_partition_puts_labeled_and_unlabeled_frames_in_the_same_drives(tmp_path):
    from mde.format import Manifest

    data = __import__("mde.loop.demo", fromlist=["make_dataset"]).make_dataset(
        tmp_path, drives=5, frames=6, image_size=(32, 64), seed=2, partition="frame")
    drives = {}
    for split in ("labeled", "unlabeled", "val"):
        keys = [k for e in Manifest.read(data / split).shards for k in _keys(data / split / e.file)]
        drives[split] = {k.split(" ")[0] for k in keys}
        assert keys, split
    assert drives["labeled"] & drives["unlabeled"], "frame partition: labeled and unlabeled share drives"
    with pytest.raises(Exception, match="partition must be drive or frame"):
        __import__("mde.loop.demo", fromlist=["make_dataset"]).make_dataset(
            tmp_path / "x", drives=5, frames=6, image_size=(32, 64), partition="scene")
