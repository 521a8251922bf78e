"""Atomic, deterministic file writing for the synthetic world: PNG (8-bit RGB, 16-bit grey), .npy, text.

PNGs are encoded by the Rust core (``mde._native.write_png``), so bytes depend only on the pixel
data. Every write goes through :mod:`mde.format.atomic` (a temp name in the target directory,
renamed into place), so a killed run never leaves a half-written file under a real name. These
writes skip fsync: the world is regenerated from its seed, and a resumed run removes temp files a
killed one left.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from mde.format.atomic import write_bytes_atomic

# The core's temp marker (``NAME.tmp-<pid>``, mde_core::image::tmp_name); mde before the one
# temp-name style also wrote ``.NAME.tmp-<pid>``. Both are cleared like today's ``.NAME.<r>.tmp``.
TMP_MARK = ".tmp-"


def _remove_stale(path: Path) -> None:
    """Temp files of ``path`` left by a killed run (ours are hidden; the core's are not)."""
    for pattern in (f".{path.name}.*.tmp", f".{path.name}{TMP_MARK}*", f"{path.name}{TMP_MARK}*"):
        for stale in path.parent.glob(pattern):
            try:
                stale.unlink()
            except OSError:
                pass


def write_atomic(path: Path, data: bytes) -> None:
    """``data`` under ``path``, atomically, without fsync, with the umask's permissions."""
    if path.parent.is_dir():
        _remove_stale(path)
    write_bytes_atomic(path, data, fsync=False, mode=0o666)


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
