"""Atomic, deterministic file writing for the synthetic world: PNG (8-bit RGB, 16-bit grey), .npy, text.

PNGs are encoded by the Rust core (``mde._native.write_png``), so bytes depend only on the pixel
data. Every write goes to a temp name in the target directory and is renamed into place, so a
killed run never leaves a half-written file under a real name. Unlike mde.format.atomic these
writes skip fsync: the world is regenerated from its seed, and a resumed run removes temp files a
killed one left.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

TMP_MARK = ".tmp-"


def temp_name(path: Path) -> Path:
    """Hidden temp sibling of ``path``; never matches ``*.png`` / ``*.bin`` / ``*.npy`` globs."""
    return path.with_name(f".{path.name}{TMP_MARK}{os.getpid()}")


def _remove_stale(path: Path) -> None:
    """Temp files of ``path`` left by a killed run (ours are hidden; the core's are not)."""
    for pattern in (f".{path.name}{TMP_MARK}*", f"{path.name}{TMP_MARK}*"):
        for stale in path.parent.glob(pattern):
            try:
                stale.unlink()
            except OSError:
                pass


def write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale(path)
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


def write_png(path: Path, img: np.ndarray) -> None:
    """(H, W, 3) uint8 as RGB or (H, W) uint16 as 16-bit grey PNG, encoded (deterministically) and
    written atomically by the core, the same PNG code that prepare-kitti decodes with."""
    from mde import _native

    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale(path)
    _native.write_png(path, img)


def npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()
