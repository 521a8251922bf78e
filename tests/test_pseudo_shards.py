"""Pseudo-label shards written by Rust (`_native.PseudoWriter`) and read back by plain pyarrow."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pytest

from mde import _native

H, W = 24, 40


def read_arrow(path):
    with pa.memory_map(str(path)) as src:
        r = pa.ipc.open_file(src)
        return r.schema, pa.Table.from_batches([r.get_batch(i) for i in range(r.num_record_batches)], r.schema), r.num_record_batches


def depth_maps(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = (rng.random((n, H, W)) * 90).astype(np.float32)
    d[:, 0, 0] = 0.0
    d[:, 0, 1] = -3.0
    d[:, 0, 2] = np.nan
    d[:, 0, 3] = np.inf
    d[:, 0, 4] = 1e-6  # tiny but valid → 1
    d[:, 0, 5] = 1000.0  # beyond uint16 range → 65535
    return d


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_roundtrip_with_pyarrow(tmp_path, compression):
    p = tmp_path / f"pseudo-{compression}.arrow"
    meta = {"format_version": 1, "generation": 2, "model": "effnet-b7-wasp", "height": H, "width": W}
    w = _native.PseudoWriter(str(p), H, W, compression=compression, metadata={"mde": json.dumps(meta)})
    keys = [f"2011_09_26/2011_09_26_drive_0001_sync {i:010d} l" for i in range(7)]
    d = depth_maps(7)
    w.write(keys[:4], d[:4])
    w.write(keys[4:], d[4:])
    w.write([], np.zeros((0, H, W), np.float32))  # an empty write is a no-op
    assert w.rows == 7
    assert not p.exists(), "nothing under the final name before finish"
    assert w.finish() == 7
    assert sorted(x.name for x in tmp_path.iterdir()) == [p.name]  # no temporary left
    schema, t, nb = read_arrow(p)
    assert nb == 2
    assert [f.name for f in schema] == ["key", "height", "width", "depth"]
    assert schema.field("key").type == pa.utf8() and schema.field("depth").type == pa.binary()
    assert json.loads(schema.metadata[b"mde"]) == meta
    assert t.column("key").to_pylist() == keys
    assert t.column("height").to_pylist() == [H] * 7 and t.column("width").to_pylist() == [W] * 7
    # The documented layout, decoded here independently of mde: row deltas as byte planes.
    assert schema.metadata[b"depth_encoding"] == b"vdelta_byteplanes"
    cells = [np.frombuffer(b, np.uint8).reshape(2, H, W) for b in t.column("depth").to_pylist()]
    deltas = np.stack([c[0].astype(np.int64) + 256 * c[1].astype(np.int64) for c in cells])
    q = (np.cumsum(deltas, axis=1) % 65536).astype(np.uint16)
    assert (q[:, 0, :4] == 0).all()  # 0, negative, NaN, inf → invalid
    assert (q[:, 0, 4] == 1).all() and (q[:, 0, 5] == 65535).all()
    ok = np.isfinite(d) & (d >= 1 / 512) & (d < 255.99)  # below 1/512 clamps to 1 (still valid)
    assert (q[ok] > 0).all()
    assert np.abs(d[ok] - q[ok] / 256.0).max() <= 1 / 512 + 1e-6
    # The Rust reader and the numpy helpers agree.
    back = _native.read_pseudo(str(p))
    assert [k for k, _ in back] == keys and all(np.array_equal(a, q[i]) for i, (_, a) in enumerate(back))
    from mde.train.pseudo_io import decode_depth, encode_depth, quantize_depth

    cells_b = t.column("depth").to_pylist()
    assert all(np.array_equal(decode_depth(c, H, W), q[i]) for i, c in enumerate(cells_b))
    assert all(encode_depth(q[i]) == c for i, c in enumerate(cells_b))
    assert np.array_equal(q, quantize_depth(d))


def test_raw_depth_cells_still_read(tmp_path):
    """Files from before the encoding (no depth_encoding key) read as plain uint16 maps."""
    from mde.train.pseudo_io import read_pseudo

    q = np.arange(H * W, dtype="<u2").reshape(H, W) * 3
    schema = pa.schema([pa.field("key", pa.utf8(), False), pa.field("height", pa.int32(), False),
                        pa.field("width", pa.int32(), False), pa.field("depth", pa.binary(), False)])
    p = tmp_path / "old.arrow"
    with pa.OSFile(str(p), "wb") as f, pa.ipc.new_file(f, schema) as w:
        w.write_batch(pa.record_batch([pa.array(["k"]), pa.array([H], pa.int32()), pa.array([W], pa.int32()),
                                       pa.array([q.tobytes()], pa.binary())], schema=schema))
    assert np.array_equal(_native.read_pseudo(str(p))[0][1], q)
    (tmp_path / "manifest.json").write_text(json.dumps({"shards": [{"file": "old.arrow"}]}))
    assert np.array_equal(read_pseudo(tmp_path)["k"], q.astype(np.float32) / 256)


def test_confidence_column(tmp_path):
    p = tmp_path / "c.arrow"
    w = _native.PseudoWriter(str(p), H, W, compression="zstd", metadata={"mde": "{}"})
    conf = np.linspace(0, 1, 3 * H * W, dtype=np.float32).reshape(3, H, W)
    w.write(["a", "b", "c"], depth_maps(3), conf)
    with pytest.raises(ValueError, match="confidence"):
        w.write(["d"], depth_maps(1))  # the first write fixed the schema
    w.write(["d"], depth_maps(1), np.full((1, H, W), 200, np.uint8))
    assert w.finish() == 4
    schema, t, _ = read_arrow(p)
    assert schema.field("confidence").type == pa.binary()
    c = np.stack([np.frombuffer(b, np.uint8).reshape(H, W) for b in t.column("confidence").to_pylist()])
    assert np.array_equal(c[:3], np.round(conf * 255).astype(np.uint8)) and (c[3] == 200).all()


def test_abort_and_drop_leave_no_file(tmp_path):
    p = tmp_path / "aborted.arrow"
    w = _native.PseudoWriter(str(p), H, W)
    w.write(["a"], depth_maps(1))
    w.abort()
    w.abort()  # idempotent
    with pytest.raises(ValueError, match="finished or aborted"):
        w.write(["b"], depth_maps(1))
    q = tmp_path / "dropped.arrow"
    w2 = _native.PseudoWriter(str(q), H, W)
    w2.write(["a"], depth_maps(1))
    del w2
    assert list(tmp_path.iterdir()) == []


def test_bad_arguments(tmp_path):
    w = _native.PseudoWriter(str(tmp_path / "x.arrow"), H, W)
    with pytest.raises(ValueError, match="one map per key"):
        w.write(["a", "b"], depth_maps(1))
    with pytest.raises(TypeError):
        w.write(["a"], depth_maps(1).astype(np.float64))
    with pytest.raises(ValueError, match="compression"):
        _native.PseudoWriter(str(tmp_path / "y.arrow"), H, W, compression="gzip")
    with pytest.raises(FileNotFoundError):
        _native.PseudoWriter(str(tmp_path / "no" / "dir.arrow"), H, W)
    # Non-contiguous input is fine (quantised as a view).
    d = depth_maps(2)[:, :, :]
    w.write(["a", "b"], np.ascontiguousarray(d[::-1])[::1])
    assert w.finish() == 2
    assert len(_native.read_pseudo(str(tmp_path / "x.arrow"))) == 2
    # An empty generation is a valid, readable shard.
    e = _native.PseudoWriter(str(tmp_path / "empty.arrow"), H, W, metadata={"mde": "{}"})
    assert e.finish() == 0
    schema, t, _ = read_arrow(tmp_path / "empty.arrow")
    assert t.num_rows == 0 and schema.metadata[b"mde"] == b"{}"
