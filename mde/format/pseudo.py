"""Pseudo-label shard files, Python side: decoding cells and reading a generation (the files are
written by the Rust ``mde._native.PseudoWriter``).

Schema (ENGINEERING §3.3, variable-size form): ``key: utf8``, ``height: int32``, ``width: int32``,
``depth: binary``, and with confidences ``confidence: binary`` (H·W uint8, round(c·255)). Schema
metadata ``"mde"`` holds the JSON provenance and ``"depth_encoding"`` the layout of a depth cell:
``dxdy_zigzag_byteplanes_zstd`` (written with zstd, the default: one zstd frame per cell, in an
Arrow file without IPC compression) or ``dxdy_zigzag_byteplanes`` (with lz4 or none): the H·W
uint16 map, metres·256, 0 = invalid, replaced by the residual of the planar predictor
``q[i,j] − q[i−1,j] − q[i,j−1] + q[i−1,j−1]`` (wrapping, pixels outside the map 0), zigzag-mapped
as int16 (``(r << 1) ^ (r >> 15)``), stored as all low bytes then all high bytes;
:func:`decode_depth` undoes it. Older files: ``vdelta_byteplanes`` (row deltas, same byte planes,
no zigzag) or ``raw`` / absent (plain H·W uint16 little-endian). ``"confidence_encoding"`` is
``zstd`` when confidence cells are zstd frames (zstd shards), absent for raw H·W bytes.
Quantisation: ``round(d·256)`` clamped to [1, 65535] for finite d > 0, else 0.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mde.errors import ShardError

__all__ = ["read_pseudo", "read_shard_metadata", "decode_depth", "decode_confidence", "quantize_depth",
           "quantize_confidence", "ENCODING", "PLANES", "VDELTA"]

PLANES = "dxdy_zigzag_byteplanes"
ENCODING = PLANES + "_zstd"  # what zstd shards (the default) are written with
VDELTA = "vdelta_byteplanes"


def decode_depth(cell: bytes, height: int, width: int, encoding: str | None = ENCODING) -> np.ndarray:
    """A ``depth`` cell → the H×W uint16 map (KITTI units), for any of the encodings."""
    import pyarrow as pa

    if encoding in (None, "raw"):
        return np.frombuffer(cell, "<u2").reshape(height, width)
    if encoding not in (ENCODING, PLANES, VDELTA):
        raise ShardError(f"unknown depth encoding {encoding!r} (written by a newer mde?)")
    if encoding == ENCODING:
        cell = pa.Codec("zstd").decompress(cell, decompressed_size=2 * height * width, asbytes=True)
    b = np.frombuffer(cell, np.uint8).reshape(2, height, width).astype(np.uint16)
    z = b[0] | (b[1] << 8)
    if encoding == VDELTA:
        return np.cumsum(z, axis=0, dtype=np.uint16)
    r = (z >> 1) ^ -(z & 1)
    return np.cumsum(np.cumsum(r, axis=1, dtype=np.uint16), axis=0, dtype=np.uint16)


def decode_confidence(cell: bytes, height: int, width: int, encoding: str | None) -> np.ndarray:
    """A ``confidence`` cell → H×W uint8 (``encoding``: the ``confidence_encoding`` metadata)."""
    import pyarrow as pa

    if encoding == "zstd":
        cell = pa.Codec("zstd").decompress(cell, decompressed_size=height * width, asbytes=True)
    elif encoding is not None:
        raise ShardError(f"unknown confidence encoding {encoding!r} (written by a newer mde?)")
    return np.frombuffer(cell, np.uint8).reshape(height, width)


def quantize_depth(depth: np.ndarray) -> np.ndarray:
    """Metres → KITTI units as the Rust writer quantises: round(d·256) in [1, 65535], 0 = invalid."""
    d = np.asarray(depth, np.float64)
    ok = np.isfinite(d) & (d > 0)
    q = np.clip(np.floor(np.where(ok, d, 0.0) * 256.0 + 0.5), 1, 65535)  # round half away from 0 (d > 0)
    return np.where(ok, q, 0).astype("<u2")


def quantize_confidence(conf: np.ndarray) -> np.ndarray:
    """[0, 1] → round(c·255) as the Rust writer stores it (NaN → 0)."""
    c = np.asarray(conf, np.float64)
    ok = np.isfinite(c)
    return np.where(ok, np.floor(np.clip(np.where(ok, c, 0.0), 0, 1) * 255.0 + 0.5), 0).astype(np.uint8)


def read_shard_metadata(path: str | Path) -> dict[str, Any]:
    """The ``b"mde"`` metadata of one shard as its JSON object (``{}`` when it has none), each
    key held to its type by :class:`~mde.format.shard_meta.ShardMeta`."""
    from mde.format.rows import open_shard, shard_metadata

    meta = shard_metadata(open_shard(path), path)
    return {} if meta is None else meta.to_dict()


def read_pseudo(gen_dir: str | Path, *, confidence: bool = False) -> dict[str, Any]:
    """``{key: depth H×W float32 metres}`` (or ``{key: (depth, confidence)}``) of a generation,
    every shard listed in its manifest (each held to its entry first: size, sha256, rows)."""
    from mde.format import Manifest
    from mde.format.integrity import check_rows, check_shard
    from mde.format.rows import open_shard

    gen_dir = Path(gen_dir)
    out: dict[str, Any] = {}
    for e in Manifest.read(gen_dir).shards:
        path = check_shard(gen_dir, e)
        t = open_shard(path).read_all()
        check_rows(path, e, t.num_rows)
        md = t.schema.metadata or {}
        enc = md.get(b"depth_encoding", b"raw").decode()
        cenc = md[b"confidence_encoding"].decode() if b"confidence_encoding" in md else None
        keys = t.column("key").to_pylist()
        hs, ws = t.column("height").to_pylist(), t.column("width").to_pylist()
        ds = t.column("depth").to_pylist()
        cs = t.column("confidence").to_pylist() if confidence and "confidence" in t.column_names else None
        for i, k in enumerate(keys):
            d = decode_depth(ds[i], hs[i], ws[i], enc).astype(np.float32) / np.float32(256.0)
            if cs is not None:
                c = decode_confidence(cs[i], hs[i], ws[i], cenc).astype(np.float32) / 255.0
                out[k] = (d, c)
            else:
                out[k] = d
    return out
