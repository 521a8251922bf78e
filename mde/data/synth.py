"""Small synthetic shard datasets in the prepared-split schema (for tests and benchmarks).

``write_split`` writes ``part-00000.arrow`` … and ``manifest.json`` with plain pyarrow, in the
schema the Rust core defines (mde.format.schema; docs/shards.md), so the loader can be exercised without KITTI or the prepare
pipeline. Frames are structured (gradients, a texture, an asymmetric bright block on the left,
sparse depth that grows with the row), deterministic in ``seed``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Sequence

import numpy as np

if TYPE_CHECKING:
    from mde.format.shard_meta import ShardMeta

DRIVE = "2011_09_26/2011_09_26_drive_9001_sync"


def synth_frame(i: int, height: int, width: int, *, seed: int = 0, density: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``i``: (H, W, 3) uint8 image and (H, W) uint16 depth (metres·256, 0 = invalid)."""
    rng = np.random.default_rng([seed, i])
    yy, xx = np.mgrid[0:height, 0:width]
    img = np.empty((height, width, 3), np.int32)
    img[..., 0] = xx * 200 // max(1, width - 1)
    img[..., 1] = yy * 200 // max(1, height - 1)
    img[..., 2] = (xx + 2 * yy + 13 * i) % 200
    img += rng.integers(0, 40, (height, width, 3))
    img[: height // 2, : max(1, width // 6)] = (250, 250, 40)  # asymmetric marker, top-left
    depth_m = 2.0 + 60.0 * (yy / max(1, height - 1)) + 0.05 * (xx % 17) + 0.5 * (i % 7)
    valid = rng.random((height, width)) < density
    depth = np.where(valid, np.round(depth_m * 256.0), 0).astype(np.uint16)
    return np.clip(img, 0, 255).astype(np.uint8), depth


def key_of(i: int, side: str = "l", drive: str = DRIVE) -> str:
    return f"{drive} {i:010d} {side}"


def write_split(
    out: str | os.PathLike[str],
    n: int,
    height: int,
    width: int,
    *,
    shard_rows: int = 64,
    batch_rows: int = 16,
    compression: str | None = None,
    depth: bool = True,
    seed: int = 0,
    first: int = 0,
    side: str = "l",
    density: float = 0.2,
    null_depth_every: int = 0,
    frames: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
    cell_zstd: bool = False,
) -> list[str]:
    """Write a split of ``n`` rows; returns the keys in order. ``compression``: None, "lz4" or
    "zstd". Every ``null_depth_every``-th row gets a null depth (no GT). ``frames`` overrides the
    synthetic frames. ``cell_zstd``: every image and depth cell one zstd frame (level 1) in an
    uncompressed file (schema keys ``image_encoding`` = ``zstd``, ``depth_encoding`` =
    ``raw_zstd``): the per-cell candidate of tools/bench_loader.py, which only the Rust loader
    reads."""
    import pyarrow as pa

    from mde.format import Manifest, ShardEntry, part_name, sha256_file
    from mde.format.provenance import ManifestMeta
    from mde.format.schema import prepared_schema
    from mde.format.shard_meta import ShardMeta

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta = ShardMeta.synthetic().to_metadata()
    if cell_zstd:
        if compression is not None:
            raise ValueError("cell_zstd shards have no Arrow body compression")
        meta |= {"image_encoding": "zstd", "depth_encoding": "raw_zstd"}
    codec = pa.Codec("zstd", 1) if cell_zstd else None

    def cell(b: bytes) -> bytes:
        return b if codec is None else codec.compress(b, asbytes=True)

    schema = prepared_schema(with_depth=depth, metadata=meta)
    opts = pa.ipc.IpcWriteOptions(compression=compression)
    keys = [key_of(first + i, side) for i in range(n)]
    entries = []
    for s, start in enumerate(range(0, n, shard_rows)):
        name = part_name(s)
        path = out / name
        with pa.OSFile(str(path), "wb") as f, pa.ipc.new_file(f, schema, options=opts) as w:
            for b0 in range(start, min(n, start + shard_rows), batch_rows):
                idx = range(b0, min(n, start + shard_rows, b0 + batch_rows))
                fr = [frames[i] if frames is not None else synth_frame(first + i, height, width, seed=seed, density=density) for i in idx]
                cols = {
                    "key": [keys[i] for i in idx],
                    "drive": [DRIVE] * len(idx),
                    "frame": [first + i for i in idx],
                    "side": [side] * len(idx),
                    "height": [height] * len(idx),
                    "width": [width] * len(idx),
                    "native_height": [375] * len(idx),
                    "native_width": [1242] * len(idx),
                    "fx": [721.5377 * width / 1242] * len(idx),
                    "fy": [721.5377 * height / 375] * len(idx),
                    "cx": [609.5593 * width / 1242] * len(idx),
                    "cy": [172.854 * height / 375] * len(idx),
                    "image": [cell(im.tobytes()) for im, _ in fr],
                }
                if depth:
                    cols["depth"] = [
                        None if null_depth_every and (i + 1) % null_depth_every == 0 else cell(d.astype("<u2").tobytes())
                        for i, (_, d) in zip(idx, fr)
                    ]
                w.write_batch(pa.record_batch([pa.array(cols[f.name], f.type) for f in schema], schema=schema))
        rows = min(n, start + shard_rows) - start
        entries.append(ShardEntry(index=s, file=name, rows=rows, bytes=path.stat().st_size, sha256=sha256_file(path)))
    Manifest(shards=entries, rows=n, complete=True, meta=ManifestMeta.synthetic().to_dict()).write_atomic(out)
    return keys


def write_pseudo_split(
    out: str | os.PathLike[str],
    keys: Sequence[str],
    depth: np.ndarray,
    *,
    shard_rows: int = 64,
    batch_rows: int = 16,
    compression: Literal["zstd", "lz4", "none"] = "zstd",
    metadata: ShardMeta | None = None,
    confidence: np.ndarray | None = None,
) -> list[Path]:
    """Write a pseudo-label generation (``PseudoWriter`` shards + manifest.json) for ``keys``
    with ``depth`` float32 (N, H, W) metres (and ``confidence`` (N, H, W) float32 in [0, 1] or
    uint8); ``metadata``: the shards' ``b"mde"`` metadata (default :meth:`ShardMeta.synthetic_pseudo`)."""
    from mde import _native
    from mde.format import Manifest, ShardEntry, pseudo_name, sha256_file
    from mde.format.shard_meta import ShardMeta

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n, h, w = depth.shape
    if n != len(keys):
        raise ValueError(f"{len(keys)} keys for {n} depth maps")
    meta = (ShardMeta.synthetic_pseudo(height=h, width=w) if metadata is None else metadata).to_metadata()
    entries, paths = [], []
    parts = list(range(0, n, shard_rows))
    for s, start in enumerate(parts):
        name = pseudo_name(0, 1, s)
        p = out / name
        wr = _native.PseudoWriter(str(p), h, w, compression=compression, metadata=meta)
        try:
            for b0 in range(start, min(n, start + shard_rows), batch_rows):
                b1 = min(n, start + shard_rows, b0 + batch_rows)
                wr.write(list(keys[b0:b1]), np.ascontiguousarray(depth[b0:b1], np.float32),
                         None if confidence is None else np.ascontiguousarray(confidence[b0:b1]))
            rows = wr.finish()
        except BaseException:
            wr.abort()
            raise
        entries.append(ShardEntry(file=name, rows=rows, bytes=p.stat().st_size, sha256=sha256_file(p)))
        paths.append(p)
    Manifest(shards=entries, rows=n, complete=True).write_atomic(out)
    return paths
