"""A plain-pyarrow + numpy implementation of the pseudo-label file format (docs/shards.md): the
oracle the tests hold the Rust writer (``mde._native.PseudoWriter``) and reader
(``mde._native.read_pseudo``, behind ``mde.format.pseudo.read_pseudo``) against. Files written by
either are interchangeable. mde itself has one codec, the Rust one; this one lives in the tests.

The cell layout: ``depth_encoding`` ``dxdy_zigzag_byteplanes_zstd`` (zstd shards, the default: one
zstd frame per cell, in an Arrow file without IPC compression) or ``dxdy_zigzag_byteplanes`` (lz4
or none): the H·W uint16 map, metres·256, 0 = invalid, replaced by the residual of the planar
predictor ``q[i,j] − q[i−1,j] − q[i,j−1] + q[i−1,j−1]`` (wrapping, pixels outside the map 0),
zigzag-mapped as int16 (``(r << 1) ^ (r >> 15)``), stored as all low bytes then all high bytes.
Older files: ``vdelta_byteplanes`` (row deltas, same byte planes, no zigzag) or ``raw`` / absent
(plain H·W uint16 little-endian). ``confidence_encoding`` is ``zstd`` when confidence cells are
zstd frames, absent for raw H·W bytes (round(c·255)). Quantisation: ``round(d·256)`` clamped to
[1, 65535] for finite d > 0, else 0.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from mde.errors import ShardError

ZSTD_LEVEL = 1  # as the Rust writer
PLANES = "dxdy_zigzag_byteplanes"
ENCODING = PLANES + "_zstd"  # what zstd shards (the default) are written with
VDELTA = "vdelta_byteplanes"


def quantize_depth(depth: np.ndarray) -> np.ndarray:
    """Metres → KITTI units: round(d·256) in [1, 65535], 0 = invalid."""
    d = np.asarray(depth, np.float64)
    ok = np.isfinite(d) & (d > 0)
    q = np.clip(np.floor(np.where(ok, d, 0.0) * 256.0 + 0.5), 1, 65535)  # round half away from 0 (d > 0)
    return np.where(ok, q, 0).astype("<u2")


def quantize_confidence(conf: np.ndarray) -> np.ndarray:
    """[0, 1] → round(c·255) (NaN → 0)."""
    c = np.asarray(conf, np.float64)
    ok = np.isfinite(c)
    return np.where(ok, np.floor(np.clip(np.where(ok, c, 0.0), 0, 1) * 255.0 + 0.5), 0).astype(np.uint8)


def decode_depth(cell: bytes, height: int, width: int, encoding: str | None = ENCODING) -> np.ndarray:
    """A ``depth`` cell → the H×W uint16 map (KITTI units), for any of the encodings."""
    import pyarrow as pa

    if encoding in (None, "raw"):
        return np.frombuffer(cell, "<u2").reshape(height, width)
    if encoding not in (ENCODING, PLANES, VDELTA):
        raise ShardError(f"unknown depth encoding {encoding!r}")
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
        raise ShardError(f"unknown confidence encoding {encoding!r}")
    return np.frombuffer(cell, np.uint8).reshape(height, width)


def read_pseudo_file(path: str | os.PathLike[str]) -> list[tuple[str, np.ndarray, np.ndarray | None]]:
    """Every row of one pseudo-label shard as (key, H×W uint16, H×W uint8 or None), decoded in
    numpy from the pyarrow table: what ``mde._native.read_pseudo(path, confidence=True)`` must give."""
    import pyarrow as pa

    with pa.memory_map(str(path)) as src:
        t = pa.ipc.open_file(src).read_all()
    md = t.schema.metadata or {}
    enc = md.get(b"depth_encoding", b"raw").decode()
    cenc = md[b"confidence_encoding"].decode() if b"confidence_encoding" in md else None
    hs, ws = t.column("height").to_pylist(), t.column("width").to_pylist()
    ds = t.column("depth").to_pylist()
    cs = t.column("confidence").to_pylist() if "confidence" in t.column_names else [None] * len(ds)
    return [(k, decode_depth(d, h, w, enc), None if c is None else decode_confidence(c, h, w, cenc))
            for k, h, w, d, c in zip(t.column("key").to_pylist(), hs, ws, ds, cs)]


def encode_depth(q: np.ndarray, *, zstd: bool = True) -> bytes:
    """One H×W uint16 map → a ``dxdy_zigzag_byteplanes`` cell, as one zstd frame when ``zstd``."""
    import pyarrow as pa

    q = np.asarray(q, "<u2")
    v = q.copy()
    v[1:] -= q[:-1]  # wraps modulo 2^16
    r = v.copy()
    r[:, 1:] -= v[:, :-1]
    s = r.view(np.int16)
    z = ((s << 1) ^ (s >> 15)).view(np.uint16)
    planes = z.astype("<u2").view(np.uint8).reshape(-1, 2).T.tobytes()
    return pa.Codec("zstd", compression_level=ZSTD_LEVEL).compress(planes, asbytes=True) if zstd else planes


class PyPseudoWriter:
    """``PseudoWriter(path, height, width, *, compression, metadata)`` in pyarrow: temp file,
    footer, fsync, rename on :meth:`finish`; :meth:`abort` leaves nothing under ``path``."""

    def __init__(self, path: str | os.PathLike[str], height: int, width: int, *, compression: str = "zstd",
                 metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self.h, self.w = int(height), int(width)
        if self.h < 1 or self.w < 1:
            raise ValueError(f"pseudo-label size {height}x{width} must be positive")
        if not self.path.parent.is_dir():
            raise FileNotFoundError(f"{self.path.parent}: no such directory")
        self.compression = None if compression == "none" else compression
        self.zstd = compression == "zstd"
        self.metadata = {k.encode(): v.encode() for k, v in (metadata or {}).items()}
        self.tmp = self.path.with_name(f".{self.path.name}.tmp")
        self._writer: Any = None
        self._sink: Any = None
        self._conf: bool | None = None
        self._rows = 0

    @property
    def rows(self) -> int:
        return self._rows

    def _schema(self, conf: bool) -> Any:
        import pyarrow as pa

        fields = [pa.field("key", pa.utf8(), False), pa.field("height", pa.int32(), False),
                  pa.field("width", pa.int32(), False), pa.field("depth", pa.binary(), False)]
        if conf:
            fields.append(pa.field("confidence", pa.binary(), False))
        md = {**self.metadata, b"depth_encoding": (ENCODING if self.zstd else PLANES).encode()}
        if conf and self.zstd:
            md[b"confidence_encoding"] = b"zstd"
        return pa.schema(fields, metadata=md)

    def write(self, keys: list[str], depth: np.ndarray, confidence: np.ndarray | None = None) -> None:
        import pyarrow as pa

        depth = np.asarray(depth)
        n = len(keys)
        if depth.shape != (n, self.h, self.w):
            raise ValueError(f"depth has shape {depth.shape}, expected ({n}, {self.h}, {self.w})")
        conf = confidence is not None
        if self._conf is None:
            self._conf = conf
            self._sink = pa.OSFile(str(self.tmp), "wb")
            # zstd: compressed cells in an uncompressed file, as the Rust writer.
            opts = pa.ipc.IpcWriteOptions(compression=None if self.zstd else self.compression)
            self._arrow_schema = self._schema(conf)
            self._writer = pa.ipc.new_file(self._sink, self._arrow_schema, options=opts)
        elif self._conf != conf:
            raise ValueError(f"{self.path}: every write must {'pass' if self._conf else 'omit'} a confidence map")
        if n == 0:
            return
        q = quantize_depth(depth)
        cols = [pa.array(keys, pa.utf8()), pa.array([self.h] * n, pa.int32()), pa.array([self.w] * n, pa.int32()),
                pa.array([encode_depth(r, zstd=self.zstd) for r in q], pa.binary())]
        if conf:
            c = quantize_confidence(np.asarray(confidence).reshape(n, -1))
            zc = pa.Codec("zstd", compression_level=ZSTD_LEVEL)
            cols.append(pa.array([zc.compress(r.tobytes(), asbytes=True) if self.zstd else r.tobytes() for r in c],
                                 pa.binary()))
        self._writer.write_batch(pa.record_batch(cols, schema=self._arrow_schema))
        self._rows += n

    def finish(self) -> int:
        if self._writer is None:
            self.write([], np.zeros((0, self.h, self.w), np.float32))
        self._writer.close()
        self._sink.close()
        with open(self.tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(self.tmp, self.path)
        self._writer = None
        return self._rows

    def abort(self) -> None:
        try:
            if self._writer is not None:
                self._writer.close()
                self._sink.close()
        except Exception:
            pass
        self._writer = None
        self.tmp.unlink(missing_ok=True)
