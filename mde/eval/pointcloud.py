"""Coloured point clouds from a depth map and pinhole intrinsics (``mde predict --ply``).

Intrinsics are ``fx, fy, cx, cy`` in pixels of the frame as given (before any resize): the
string ``"fx,fy,cx,cy"`` or a ``calib.json`` holding ``{"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]}``.
Pixel ``(u, v)`` (column, row, from 0; pixel centres at integer coordinates, OpenCV's convention)
with depth ``z`` becomes the camera-frame point ``x = (u − cx)·z/fx``, ``y = (v − cy)·z/fy``, ``z``
(metres; x right, y down, z forward).

PLY: binary little-endian 1.0, one ``vertex`` element with ``float x, y, z`` and ``uchar red,
green, blue`` (15 bytes a point), row-major over the pixels that hold a depth, i.e. exactly the
pixels of the 16-bit depth PNG written beside it that are neither 0 (no depth) nor 65535 (saturated:
z ≥ 255.998 m, beyond what the PNG holds).
Written atomically.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mde.errors import InputError, MissingInputError
from mde.eval.predictions import DEPTH_PNG_SCALE
from mde.format.atomic import write_bytes_atomic

__all__ = ["Intrinsics", "parse_intrinsics", "valid_depth", "points", "ply_bytes", "write_ply"]

_MAX_CALIB_BYTES = 1 << 16
_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (self.fx, self.fy, self.cx, self.cy)) or self.fx <= 0 or self.fy <= 0:
            raise InputError(f"--intrinsics: fx and fy must be > 0 and all four finite, got {self}")


def _number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _from_json(path: Path) -> Intrinsics:
    if not path.is_file():
        raise InputError(f"{path}: --intrinsics file is not a file")
    if path.stat().st_size > _MAX_CALIB_BYTES:
        raise InputError(f"{path}: {path.stat().st_size} bytes, too large for a calibration file")
    try:
        doc = json.loads(path.read_text())
    except (ValueError, RecursionError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not JSON ({type(exc).__name__}: {str(exc)[:100]})") from None
    k: Any = doc.get("K") if isinstance(doc, dict) else None
    ok = (isinstance(k, list) and len(k) == 3 and all(isinstance(r, list) and len(r) == 3 for r in k)
          and all(_number(v) for r in k for v in r))
    if not ok:
        raise InputError(f'{path}: needs "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (3×3 numbers)')
    zeros = (k[0][1], k[1][0], k[2][0], k[2][1])
    if any(abs(v) > 1e-9 for v in zeros) or abs(k[2][2] - 1) > 1e-9:
        raise InputError(f'{path}: "K" must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {k}')
    try:
        return Intrinsics(float(k[0][0]), float(k[1][1]), float(k[0][2]), float(k[1][2]))
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


def parse_intrinsics(value: str) -> Intrinsics:
    """``"fx,fy,cx,cy"`` or the path of a ``calib.json``."""
    parts = value.split(",")
    if len(parts) == 4:
        try:
            return Intrinsics(*(float(p) for p in parts))
        except ValueError:
            raise InputError(f"--intrinsics: expected fx,fy,cx,cy numbers, got {value[:80]!r}") from None
    path = Path(value)
    if not path.exists():
        raise MissingInputError(f"{path}: --intrinsics is neither fx,fy,cx,cy nor an existing calib.json")
    return _from_json(path)


def valid_depth(depth: np.ndarray) -> np.ndarray:
    """Pixels the 16-bit depth PNG holds a depth for: neither 0 (none) nor 65535 (saturated)."""
    with np.errstate(invalid="ignore"):
        q = np.rint(np.asarray(depth, np.float64) * DEPTH_PNG_SCALE)
    return np.isfinite(q) & (q > 0) & (q < 65535)


def points(depth: np.ndarray, rgb: np.ndarray, k: Intrinsics) -> np.ndarray:
    """Structured vertex array (x, y, z, red, green, blue) of the valid pixels, row-major."""
    h, w = depth.shape
    if rgb.shape[:2] != (h, w):
        raise ValueError(f"depth {depth.shape} and image {rgb.shape} differ in size")
    v, u = np.nonzero(valid_depth(depth))
    z = depth[v, u].astype(np.float64)
    out = np.empty(len(z), _VERTEX)
    out["x"] = (u - k.cx) * z / k.fx
    out["y"] = (v - k.cy) * z / k.fy
    out["z"] = z
    for i, c in enumerate(("red", "green", "blue")):
        out[c] = rgb[v, u, i]
    return out


def ply_bytes(vertices: np.ndarray, comments: tuple[str, ...] = ()) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", *(f"comment {c}" for c in comments),
             f"element vertex {len(vertices)}", "property float x", "property float y", "property float z",
             "property uchar red", "property uchar green", "property uchar blue", "end_header"]
    return ("\n".join(lines) + "\n").encode("ascii") + vertices.astype(_VERTEX, copy=False).tobytes()


def write_ply(path: str | Path, depth: np.ndarray, rgb: np.ndarray, k: Intrinsics, source: str = "") -> int:
    """Write the point cloud of ``depth`` coloured by ``rgb``; returns the vertex count."""
    verts = points(depth, rgb, k)
    comments: tuple[str, ...] = ("mde predict: camera frame, x right, y down, z forward, metres",
                f"intrinsics fx={k.fx:g} fy={k.fy:g} cx={k.cx:g} cy={k.cy:g}")
    if source:
        comments += (f"source {' '.join(source.split())[:200]}",)
    write_bytes_atomic(path, ply_bytes(verts, comments))
    return len(verts)
