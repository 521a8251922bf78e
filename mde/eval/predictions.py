"""Precomputed predictions (``--predictions PATH``) and the 16-bit depth PNG convention.

Two formats, both holding depth **in metres** at any size (each map is resized bilinearly to the
GT's native size before scoring):

* an ``.npz`` keyed by test key (``np.savez(path, **{key: depth})``), each value an ``H × W`` float
  array. Keys may also be given in file-name form (:func:`key_to_stem`).
* a folder of 16-bit grey PNGs holding ``round(depth · 256)`` (0 = no prediction, read back as
  0 m, which the clamp turns into 1e-3 m), one per key, named :func:`key_to_filename`:
  ``/`` → ``__``, `` `` → ``_``, plus ``.png``::

      2011_09_26/2011_09_26_drive_0009_sync 0000000016 l
      → 2011_09_26__2011_09_26_drive_0009_sync_0000000016_l.png

``mde predict`` writes exactly this folder layout (``depth16/``), so its output can be scored.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Protocol

import numpy as np

from mde.errors import InputError, MissingInputError

__all__ = [
    "DEPTH_PNG_SCALE",
    "key_to_stem",
    "key_to_filename",
    "stem_to_key",
    "read_depth_png",
    "write_depth_png",
    "PredictionStore",
    "NpzPredictions",
    "PngPredictions",
    "open_predictions",
]

DEPTH_PNG_SCALE = 256.0


def key_to_stem(key: str) -> str:
    """File-name form of a test key, without extension: ``/`` → ``__``, space → ``_``."""
    return key.replace("/", "__").replace(" ", "_")


def key_to_filename(key: str) -> str:
    """PNG file name of a test key: :func:`key_to_stem` plus ``.png``."""
    return key_to_stem(key) + ".png"


def stem_to_key(stem: str) -> str:
    """Inverse of :func:`key_to_stem` for standard keys ``<date>/<drive> <frame> <side>``.

    The drive contains underscores, so the last two ``_``-fields are frame and side."""
    date, sep, rest = stem.partition("__")
    if not sep:
        raise InputError(f"{stem!r} is not a key stem (no '__')")
    drive, frame, side = rest.rsplit("_", 2)
    return f"{date}/{drive} {frame} {side}"


def read_depth_png(path: str | Path, scale: float = DEPTH_PNG_SCALE) -> np.ndarray:
    """``H × W`` float32 metres from a 16-bit PNG holding depth·``scale`` (KITTI convention)."""
    from mde import _native

    path = Path(path)
    try:
        a = _native.read_depth_png(path)
    except (OSError, _native.MdeError) as exc:
        raise InputError(f"{path}: cannot read PNG; depth PNGs must be single-channel 16-bit "
                             f"(depth·256) ({exc})") from exc
    return a.astype(np.float32) / np.float32(scale)


def write_depth_png(path: str | Path, depth: np.ndarray, scale: float = DEPTH_PNG_SCALE) -> None:
    """Write ``round(depth·scale)`` clipped to uint16 as a 16-bit grey PNG (NaN → 0)."""
    from mde import _native

    d = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0, posinf=65535 / scale)
    q = np.clip(np.rint(d * scale), 0, 65535).astype(np.uint16)
    _native.write_png(Path(path), q)


class PredictionStore(Protocol):
    """Lookup of predicted depth by test key."""

    source: Path

    def __contains__(self, key: str) -> bool: ...

    def get(self, key: str) -> np.ndarray: ...

    def keys(self) -> Iterator[str]: ...


def _check_map(a: np.ndarray, where: str) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim == 3 and a.shape[0] == 1:
        a = a[0]
    if a.ndim != 2 or a.size == 0 or not np.issubdtype(a.dtype, np.number):
        raise InputError(f"{where}: expected an H×W numeric depth map, got {a.dtype} {a.shape}")
    return a


class NpzPredictions:
    """``.npz`` keyed by test key (or its file-name stem)."""

    def __init__(self, path: str | Path) -> None:
        self.source = Path(path)
        try:
            self._npz = np.load(self.source, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"{self.source}: cannot read .npz ({exc})") from exc
        self._names = set(self._npz.files)

    def _name(self, key: str) -> str | None:
        if key in self._names:
            return key
        stem = key_to_stem(key)
        return stem if stem in self._names else None

    def __contains__(self, key: str) -> bool:
        return self._name(key) is not None

    def get(self, key: str) -> np.ndarray:
        name = self._name(key)
        if name is None:
            raise KeyError(key)
        return _check_map(self._npz[name], f"{self.source}[{name!r}]")

    def keys(self) -> Iterator[str]:
        return iter(sorted(self._names))


class PngPredictions:
    """Folder of :func:`key_to_filename` 16-bit PNGs."""

    def __init__(self, path: str | Path) -> None:
        self.source = Path(path)
        self._files = {p.name: p for p in self.source.glob("*.png")}

    def __contains__(self, key: str) -> bool:
        return key_to_filename(key) in self._files

    def get(self, key: str) -> np.ndarray:
        return read_depth_png(self._files[key_to_filename(key)])

    def keys(self) -> Iterator[str]:
        return iter(sorted(p[:-4] for p in self._files))


def open_predictions(path: str | Path) -> NpzPredictions | PngPredictions:
    """Open ``path`` as an ``.npz`` file or a PNG folder."""
    path = Path(path)
    if path.is_dir():
        store = PngPredictions(path)
        if not store._files:
            raise InputError(f"{path}: folder holds no .png predictions")
        return store
    if path.is_file():
        return NpzPredictions(path)
    if not path.exists():
        raise MissingInputError(f"{path}: no such prediction file or folder")
    raise InputError(f"{path}: not a prediction file or folder")
