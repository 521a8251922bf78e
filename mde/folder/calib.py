"""``<sequence>/calib.json``: one sequence's camera, stereo baseline and lidar extrinsics.

::

    {"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],   the rectified (left) camera, pixels
     "size": [H, W],                               every image of the sequence, pixels
     "baseline": B,                                metres; needed when image_right/ is used
     "T_cam_lidar": [[...4...], x4],               lidar -> camera, row-major 4x4; needed for lidar/
     "T_right_lidar": [[...4...], x4]}             optional: lidar -> right camera (default:
                                                   T_cam_lidar moved by the baseline along x)

Every failure is an :class:`~mde.errors.InputError` (exit 2) naming the file and the key.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mde.errors import InputError, MissingInputError

__all__ = ["SequenceCalib", "read_calib", "CALIB_NAME", "MAX_CALIB_BYTES", "KNOWN_KEYS"]

CALIB_NAME = "calib.json"
# A calibration is a few hundred bytes; the limit stops a planted multi-GB file before it is read.
MAX_CALIB_BYTES = 1 << 16
KNOWN_KEYS = ("K", "size", "baseline", "T_cam_lidar", "T_right_lidar")


@dataclass(frozen=True)
class SequenceCalib:
    path: Path
    fx: float
    fy: float
    cx: float
    cy: float
    height: int
    width: int
    baseline: float | None
    t_cam_lidar: tuple[float, ...] | None  # 16 values, row-major
    t_right_lidar: tuple[float, ...] | None  # given, or derived from T_cam_lidar and the baseline

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        return self.fx, self.fy, self.cx, self.cy

    def lidar_to_camera(self, side: str) -> tuple[float, ...] | None:
        """The 4x4 lidar -> camera matrix of side ``l`` or ``r`` (None: no lidar extrinsics)."""
        return self.t_cam_lidar if side == "l" else self.t_right_lidar

    def as_json(self) -> dict[str, Any]:
        """The calibration as recorded in the dataset's manifests."""
        return {"K": [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]],
                "size": [self.height, self.width], "baseline": self.baseline,
                "T_cam_lidar": _rows(self.t_cam_lidar), "T_right_lidar": _rows(self.t_right_lidar)}


def _rows(m: tuple[float, ...] | None) -> list[list[float]] | None:
    return None if m is None else [list(m[4 * i : 4 * i + 4]) for i in range(4)]


def _number(path: Path, key: str, v: Any) -> float:
    # bool is an int to Python; true/false in a matrix is a typo, not 1/0.
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(f"{path}: key {key}: expected a finite number, got {json.dumps(v)[:40]}")
    return float(v)


def _matrix(path: Path, key: str, v: Any, rows: int, cols: int) -> list[list[float]]:
    shape = f"{rows}x{cols} matrix (a list of {rows} rows of {cols} numbers)"
    if not isinstance(v, list) or len(v) != rows or not all(isinstance(r, list) and len(r) == cols for r in v):
        raise InputError(f"{path}: key {key}: expected a {shape}")
    return [[_number(path, key, x) for x in r] for r in v]


def read_calib(path: Path) -> SequenceCalib:
    """Parse and check one ``calib.json``."""
    if not path.exists():
        raise MissingInputError(f"{path}: missing (every sequence needs a calib.json with K and size)")
    if not path.is_file():
        raise InputError(f"{path}: not a regular file")
    size = path.stat().st_size
    if size > MAX_CALIB_BYTES:
        raise InputError(f"{path}: {size} bytes, over the {MAX_CALIB_BYTES}-byte limit of a calibration file")
    try:
        doc = json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise InputError(f"{path}: not valid JSON ({type(e).__name__}: {str(e)[:120]})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{path}: expected a JSON object with keys K and size")
    unknown = sorted(set(doc) - set(KNOWN_KEYS))
    if unknown:
        raise InputError(f"{path}: unknown key {unknown[0]} (known: {', '.join(KNOWN_KEYS)})")
    for key in ("K", "size"):
        if key not in doc:
            raise InputError(f"{path}: missing key {key}")
    k = _matrix(path, "K", doc["K"], 3, 3)
    fx, fy, cx, cy = k[0][0], k[1][1], k[0][2], k[1][2]
    # The stored rows keep fx, fy, cx, cy only: a skewed or non-normalised K would be lost.
    if k[0][1] != 0 or k[1][0] != 0 or k[2] != [0.0, 0.0, 1.0]:
        raise InputError(f"{path}: key K: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {k}")
    if not (fx > 0 and fy > 0):
        raise InputError(f"{path}: key K: focal lengths must be positive, got fx={fx}, fy={fy}")
    s = doc["size"]
    if (not isinstance(s, list) or len(s) != 2 or not all(isinstance(x, int) and not isinstance(x, bool) for x in s)
            or not all(1 <= x <= 65535 for x in s)):
        raise InputError(f"{path}: key size: expected [H, W], two whole numbers from 1 to 65535, got "
                         f"{json.dumps(s)[:60]}")
    height, width = int(s[0]), int(s[1])
    baseline = None
    if doc.get("baseline") is not None:
        baseline = _number(path, "baseline", doc["baseline"])
        if not baseline > 0:
            raise InputError(f"{path}: key baseline: must be > 0 metres (the right camera's distance from the "
                             f"left), got {baseline}")
    t_cam = _extrinsic(path, "T_cam_lidar", doc.get("T_cam_lidar"))
    t_right = _extrinsic(path, "T_right_lidar", doc.get("T_right_lidar"))
    if t_right is None and t_cam is not None and baseline is not None:
        # Rectified stereo: a point at x in the left camera is at x - B in the right one.
        t_right = (*t_cam[:3], t_cam[3] - baseline, *t_cam[4:])
    return SequenceCalib(path, fx, fy, cx, cy, height, width, baseline, t_cam, t_right)


def _extrinsic(path: Path, key: str, v: Any) -> tuple[float, ...] | None:
    if v is None:
        return None
    m = _matrix(path, key, v, 4, 4)
    if m[3] != [0.0, 0.0, 0.0, 1.0]:
        raise InputError(f"{path}: key {key}: the last row of a rigid transform must be [0, 0, 0, 1], got {m[3]}")
    return tuple(x for r in m for x in r)
