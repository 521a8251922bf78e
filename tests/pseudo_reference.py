"""A plain-pyarrow implementation of the pseudo-label file format (docs/training.md): the
reference the tests hold the Rust writer (``mde._native.PseudoWriter``) against. Files written
by either are interchangeable."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from mde.format.pseudo import ENCODING, PLANES, quantize_confidence, quantize_depth

ZSTD_LEVEL = 1  # as the Rust writer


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
