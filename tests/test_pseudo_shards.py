"""Pseudo-label shards written by Rust (`_native.PseudoWriter`) and read back by plain pyarrow."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pyarrow as pa
import pytest

from mde import _native
from mde.errors import InputError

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
    assert nb == 2  # one record batch per write
    assert [f.name for f in schema] == ["key", "height", "width", "depth"]
    assert schema.field("key").type == pa.utf8() and schema.field("depth").type == pa.binary()
    assert json.loads(schema.metadata[b"mde"]) == meta
    assert t.column("key").to_pylist() == keys
    assert t.column("height").to_pylist() == [H] * 7 and t.column("width").to_pylist() == [W] * 7
    # The documented layout, decoded here independently of mde (integer arithmetic, no wrapping
    # dtypes): byte planes → zigzag → planar residuals → 2-D prefix sums modulo 2^16.
    # zstd: each cell is one zstd frame (in a file without IPC compression); otherwise the planes.
    zstd = compression == "zstd"
    assert schema.metadata[b"depth_encoding"] == (b"dxdy_zigzag_byteplanes_zstd" if zstd else b"dxdy_zigzag_byteplanes")
    zc = pa.Codec("zstd")
    raw = t.column("depth").to_pylist()
    assert all((c[:4] == b"\x28\xb5\x2f\xfd") == zstd for c in raw)  # the zstd frame magic
    planes = [zc.decompress(c, decompressed_size=2 * H * W, asbytes=True) if zstd else c for c in raw]
    cells = [np.frombuffer(c, np.uint8).reshape(2, H, W) for c in planes]
    z = np.stack([c[0].astype(np.int64) + 256 * c[1].astype(np.int64) for c in cells])
    r = np.where(z % 2 == 0, z // 2, -(z + 1) // 2)
    q = (np.cumsum(np.cumsum(r, axis=2), axis=1) % 65536).astype(np.uint16)
    assert (q[:, 0, :4] == 0).all()  # 0, negative, NaN, inf → invalid
    assert (q[:, 0, 4] == 1).all() and (q[:, 0, 5] == 65535).all()
    ok = np.isfinite(d) & (d >= 1 / 512) & (d < 255.99)  # below 1/512 clamps to 1 (still valid)
    assert (q[ok] > 0).all()
    assert np.abs(d[ok] - q[ok] / 256.0).max() <= 1 / 512 + 1e-6
    # The Rust reader and the numpy helpers agree.
    back = _native.read_pseudo(str(p))
    assert [k for k, _ in back] == keys and all(np.array_equal(a, q[i]) for i, (_, a) in enumerate(back))
    from pseudo_reference import decode_depth, encode_depth, quantize_depth

    enc = schema.metadata[b"depth_encoding"].decode()
    assert all(np.array_equal(decode_depth(c, H, W, enc), q[i]) for i, c in enumerate(raw))
    # The numpy reference encoder gives the same planes (zstd frames may differ byte-wise).
    assert all(encode_depth(q[i], zstd=False) == planes[i] for i in range(len(q)))
    assert all(np.array_equal(decode_depth(encode_depth(q[i]), H, W), q[i]) for i in range(len(q)))
    assert np.array_equal(q, quantize_depth(d))


@pytest.mark.parametrize("encoding", [None, "vdelta_byteplanes"])
def test_older_depth_encodings_still_read(tmp_path, encoding):
    """Files from before the current encoding: no depth_encoding key (plain uint16 maps) and
    row-delta byte planes. Both readers decode them."""
    from mde.format.pseudo import read_pseudo

    q = (np.arange(H * W, dtype=np.int64).reshape(H, W) * 2654435761 % 65536).astype("<u2")
    if encoding is None:
        cell, md = q.tobytes(), None
    else:
        d = q.astype(np.int64)
        d[1:] -= q[:-1].astype(np.int64)
        d %= 65536
        cell, md = (d % 256).astype(np.uint8).tobytes() + (d // 256).astype(np.uint8).tobytes(), {
            b"depth_encoding": encoding.encode()}
    schema = pa.schema([pa.field("key", pa.utf8(), False), pa.field("height", pa.int32(), False),
                        pa.field("width", pa.int32(), False), pa.field("depth", pa.binary(), False)], metadata=md)
    p = tmp_path / "old.arrow"
    with pa.OSFile(str(p), "wb") as f, pa.ipc.new_file(f, schema) as w:
        w.write_batch(pa.record_batch([pa.array(["k"]), pa.array([H], pa.int32()), pa.array([W], pa.int32()),
                                       pa.array([cell], pa.binary())], schema=schema))
    assert np.array_equal(_native.read_pseudo(str(p))[0][1], q)
    (tmp_path / "manifest.json").write_text(json.dumps({"shards": [{"file": "old.arrow"}]}))
    assert np.array_equal(read_pseudo(tmp_path)["k"], q.astype(np.float32) / 256)


def test_confidence_column(tmp_path):
    p = tmp_path / "c.arrow"
    w = _native.PseudoWriter(str(p), H, W, compression="zstd", metadata={"mde": "{}"})
    conf = np.linspace(0, 1, 3 * H * W, dtype=np.float32).reshape(3, H, W)
    w.write(["a", "b", "c"], depth_maps(3), conf)
    with pytest.raises(InputError, match="confidence"):
        w.write(["d"], depth_maps(1))  # the first write fixed the schema
    w.write(["d"], depth_maps(1), np.full((1, H, W), 200, np.uint8))
    assert w.finish() == 4
    schema, t, _ = read_arrow(p)
    assert schema.field("confidence").type == pa.binary()
    assert schema.metadata[b"confidence_encoding"] == b"zstd"
    zc = pa.Codec("zstd")
    c = np.stack([np.frombuffer(zc.decompress(b, decompressed_size=H * W, asbytes=True), np.uint8).reshape(H, W)
                  for b in t.column("confidence").to_pylist()])
    assert np.array_equal(c[:3], np.round(conf * 255).astype(np.uint8)) and (c[3] == 200).all()
    # The Rust reader gives the same confidences, and the metres/[0, 1] reader divides them.
    back = _native.read_pseudo(str(p), confidence=True)
    assert [k for k, _, _ in back] == list("abcd") and all(np.array_equal(b[2], c[i]) for i, b in enumerate(back))
    from mde.format.pseudo import read_pseudo

    (tmp_path / "manifest.json").write_text(json.dumps({"shards": [{"file": p.name}]}))
    got = read_pseudo(tmp_path, confidence=True)
    assert all(np.array_equal(got[k][1], c[i].astype(np.float32) / np.float32(255)) for i, k in enumerate("abcd"))
    assert got["a"][1].dtype == np.float32 and got["a"][0].dtype == np.float32


def test_abort_and_drop_leave_no_file(tmp_path):
    p = tmp_path / "aborted.arrow"
    w = _native.PseudoWriter(str(p), H, W)
    w.write(["a"], depth_maps(1))
    w.abort()
    w.abort()  # idempotent
    with pytest.raises(InputError, match="finished or aborted"):
        w.write(["b"], depth_maps(1))
    q = tmp_path / "dropped.arrow"
    w2 = _native.PseudoWriter(str(q), H, W)
    w2.write(["a"], depth_maps(1))
    del w2
    assert list(tmp_path.iterdir()) == []


def test_uint16_input_equals_metres(tmp_path):
    """Maps already in KITTI units (uint16) give the same shard content as metres."""
    from pseudo_reference import quantize_depth

    d = depth_maps(3)
    for name, arr in (("f", d), ("q", quantize_depth(d)), ("strided", quantize_depth(d)[:, :, ::-1].copy()[:, :, ::-1])):
        w = _native.PseudoWriter(str(tmp_path / f"{name}.arrow"), H, W, metadata={"mde": "{}"})
        w.write(["a", "b", "c"], arr)
        w.finish()
    f, q, s = (_native.read_pseudo(str(tmp_path / f"{n}.arrow")) for n in ("f", "q", "strided"))
    assert len(f) == 3 and not quantize_depth(d)[:, :, ::-1].copy()[:, :, ::-1].flags.c_contiguous
    assert all(np.array_equal(a[1], b[1]) and np.array_equal(a[1], c[1]) for a, b, c in zip(f, q, s, strict=True))


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_writer_works_in_a_forked_child(tmp_path):
    """Encoding threads are per call: a child forked after the parent wrote can write too."""
    w = _native.PseudoWriter(str(tmp_path / "parent.arrow"), H, W)
    w.write(["a", "b", "c"], depth_maps(3))
    w.finish()
    pid = os.fork()
    if pid == 0:  # the child: exit code says whether it worked
        code = 1
        try:
            c = _native.PseudoWriter(str(tmp_path / "child.arrow"), H, W)
            c.write(["a", "b", "c"], depth_maps(3))
            c.finish()
            code = 0 if len(_native.read_pseudo(str(tmp_path / "child.arrow"))) == 3 else 2
        finally:
            os._exit(code)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        time.sleep(0.05)
    else:
        os.kill(pid, 9)
        pytest.fail("the forked child hung")
    assert os.waitstatus_to_exitcode(status) == 0


def test_bad_arguments(tmp_path):
    w = _native.PseudoWriter(str(tmp_path / "x.arrow"), H, W)
    with pytest.raises(InputError, match="one map per key"):
        w.write(["a", "b"], depth_maps(1))
    with pytest.raises(TypeError):
        w.write(["a"], depth_maps(1).astype(np.float64))
    with pytest.raises(InputError, match="compression"):
        _native.PseudoWriter(str(tmp_path / "y.arrow"), H, W, compression="gzip")
    with pytest.raises(FileNotFoundError):
        _native.PseudoWriter(str(tmp_path / "no" / "dir.arrow"), H, W)
    # Non-contiguous input is fine (quantised as a view): it stores what its contiguous copy does,
    # the maps in the view's order and layout, not the buffer's.
    from pseudo_reference import quantize_depth

    d = depth_maps(4, seed=1)
    views = {"reversed": d[::-1], "every_other_row": np.repeat(d, 2, axis=1)[:, ::2],
             "column_reversed": d[:, :, ::-1], "fortran": np.asfortranarray(d)}
    keys = ["a", "b", "c", "d"]
    for name, v in views.items():
        assert v.shape == (4, H, W) and not v.flags.c_contiguous, name
        path = tmp_path / ("x.arrow" if name == "reversed" else f"{name}.arrow")
        out = w if name == "reversed" else _native.PseudoWriter(str(path), H, W)
        out.write(keys, v)
        assert out.finish() == 4
        ref = _native.PseudoWriter(str(tmp_path / f"{name}-copy.arrow"), H, W)
        ref.write(keys, np.ascontiguousarray(v))
        ref.finish()
        got = _native.read_pseudo(str(path))
        want = _native.read_pseudo(str(tmp_path / f"{name}-copy.arrow"))
        assert [k for k, _ in got] == [k for k, _ in want] == keys, name
        assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(got, want, strict=True)), name
        assert all(np.array_equal(a, quantize_depth(v[i])) for i, (_, a) in enumerate(got)), name
    # An empty generation is a valid, readable shard.
    e = _native.PseudoWriter(str(tmp_path / "empty.arrow"), H, W, metadata={"mde": "{}"})
    assert e.finish() == 0
    schema, t, _ = read_arrow(tmp_path / "empty.arrow")
    assert t.num_rows == 0 and schema.metadata[b"mde"] == b"{}"


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_rust_reader_matches_numpy_oracle_on_real_frames(tmp_path, kitti_annotated, kitti_raw, compression):
    """The real annotated depth maps (sparse, with KITTI's 0 = no value) as labels and a real
    camera image's green channel as confidences: the Rust reader gives, bit for bit, what the
    tests' numpy decoder of the documented layout reads from the same file, and both are the maps
    written."""
    from PIL import Image
    from pseudo_reference import read_pseudo_file

    pngs = sorted(kitti_annotated.rglob("groundtruth/image_0[23]/*.png"))
    cams = sorted(kitti_raw.rglob("image_02/data/*.png"))
    assert pngs and cams
    maps = [np.asarray(Image.open(p), np.uint16) for p in pngs]
    h, w = maps[0].shape
    maps = [m for m in maps if m.shape == (h, w)]
    conf = np.asarray(Image.open(cams[0]).convert("RGB"))[:h, :w, 1]
    assert conf.shape == (h, w) and (maps[0] == 0).any() and maps[0].max() > 256 * 20
    p = tmp_path / "real.arrow"
    wr = _native.PseudoWriter(str(p), h, w, compression=compression, metadata={"mde": "{}"})
    keys = [f"real {i}" for i in range(len(maps))]
    wr.write(keys, np.stack(maps), np.stack([conf] * len(maps)))
    assert wr.finish() == len(maps)
    rust = _native.read_pseudo(str(p), confidence=True)
    oracle = read_pseudo_file(p)
    assert [r[0] for r in rust] == [o[0] for o in oracle] == keys
    for (_, d, c), (_, od, oc), m in zip(rust, oracle, maps):
        assert d.dtype == np.uint16 and c.dtype == np.uint8
        assert np.array_equal(d, od) and np.array_equal(d, m)
        assert np.array_equal(c, oc) and np.array_equal(c, conf)
