"""The prepared-shard schema Python writers use (mde.format.schema) is the one the Rust writer
writes: taken from Rust, not restated."""

from __future__ import annotations

import pyarrow as pa

from mde.format.rows import open_shard
from mde.format.schema import prepared_schema


def test_prepared_schema_is_the_rust_writers(tiny_data):
    for split, with_depth in (("labeled", True), ("unlabeled", False), ("test", True)):
        shard = sorted((tiny_data / split).glob("part-*.arrow"))[0]
        written = open_shard(shard).schema
        ours = prepared_schema(with_depth=with_depth, metadata={"mde": "{}"})
        assert ours.remove_metadata().equals(written.remove_metadata()), split
        assert [f.nullable for f in ours] == [f.nullable for f in written], split
        assert ours.metadata == {b"mde": b"{}"}
    assert prepared_schema(with_depth=True).field("depth").type == pa.binary()
    assert "depth" not in prepared_schema(with_depth=False).names


def test_synthetic_split_carries_the_schema(tmp_path):
    from mde.data.synth import write_split

    write_split(tmp_path, 3, 8, 12, depth=True)
    s = open_shard(tmp_path / "part-00000.arrow").schema
    assert s.remove_metadata().equals(prepared_schema(with_depth=True).remove_metadata())
