"""Atomic, deterministic file writing: PNG (8-bit RGB, 16-bit grey), .npy, text.

PNGs are encoded here with zlib (no Pillow at runtime) so bytes depend only on the pixel data.
Every write goes to a hidden temp name in the target directory and is ``os.replace``d into place,
so a killed run never leaves a half-written file under a real name.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from pathlib import Path

import numpy as np

TMP_MARK = ".tmp-"


def temp_name(path: Path) -> Path:
    """Hidden temp sibling of ``path``; never matches ``*.png`` / ``*.bin`` / ``*.npy`` globs."""
    return path.with_name(f".{path.name}{TMP_MARK}{os.getpid()}")


def write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in path.parent.glob(f".{path.name}{TMP_MARK}*"):  # left by a killed run
        try:
            stale.unlink()
        except OSError:
            pass
    tmp = temp_name(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise


def write_if_changed(path: Path, data: bytes) -> bool:
    """Atomically write ``data`` unless ``path`` already holds exactly it; True if written."""
    try:
        if path.read_bytes() == data:
            return False
    except OSError:
        pass
    write_atomic(path, data)
    return True


def _chunk(kind: bytes, payload: bytes) -> bytes:
    crc = zlib.crc32(kind + payload) & 0xFFFFFFFF
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", crc)


def _png(raw_rows: np.ndarray, width: int, height: int, bit_depth: int, colour_type: int,
         level: int) -> bytes:
    """``raw_rows``: (H, rowbytes) uint8, already filtered, without the filter-type byte."""
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    return b"".join([
        b"\x89PNG\r\n\x1a\n",
        _chunk(b"IHDR", ihdr),
        _chunk(b"IDAT", zlib.compress(raw_rows.tobytes(), level)),
        _chunk(b"IEND", b""),
    ])


def png_rgb8(img: np.ndarray, level: int = 2) -> bytes:
    """Encode an (H, W, 3) uint8 image; rows use PNG's 'Sub' filter (good on textured images)."""
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    h, w, _ = img.shape
    flat = img.reshape(h, w * 3)
    rows = np.empty((h, w * 3 + 1), dtype=np.uint8)
    rows[:, 0] = 1  # filter type Sub
    rows[:, 1:4] = flat[:, :3]
    np.subtract(flat[:, 3:], flat[:, :-3], out=rows[:, 4:])  # uint8 wraps mod 256, as PNG wants
    return _png(rows, w, h, 8, 2, level)


def png_gray16(img: np.ndarray, level: int = 3) -> bytes:
    """Encode an (H, W) uint16 image (big-endian samples, filter None)."""
    assert img.dtype == np.uint16 and img.ndim == 2
    h, w = img.shape
    rows = np.zeros((h, w * 2 + 1), dtype=np.uint8)
    rows[:, 1:] = img.astype(">u2").view(np.uint8).reshape(h, w * 2)
    return _png(rows, w, h, 16, 0, level)


def npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()
