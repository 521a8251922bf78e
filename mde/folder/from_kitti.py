"""KITTI raw → the folder layout: a date's calibration as ``calib.json``, a drive's frames as a
sequence (image_02 → image/, image_03 → image_right/, velodyne_points → lidar/).

The calibration is rewritten so the folder path projects a scan exactly as prepare-kitti does:

* ``K`` is ``P_rect_02[:, :3]`` (P_rect_03 has the same K in KITTI's rectified frame).
* KITTI projects with ``P_rect_0c · R_rect_00 · [R|T]``, and ``P_rect_0c = K · [I | t_c]`` with
  ``t_c = K⁻¹ · P_rect_0c[:, 3]`` (camera c's offset from camera 0). So
  ``T_cam_lidar = [I | t_2] · R_rect_00 · [R|T]`` and ``T_right_lidar = [I | t_3] · R_rect_00 ·
  [R|T]``, as 4×4; ``K · T`` is then KITTI's projection matrix up to float rounding.
* ``baseline = (P_rect_02[0,3] − P_rect_03[0,3]) / fx`` (mde.eval.stereo2015's formula).

Products are summed in a fixed order in plain float64 (no BLAS), so the file is reproducible.
Used by the equivalence test (tests/test_prepare_folder.py) and ``mde make-synthetic --layout folder``.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["folder_calib", "folder_calib_from_kitti", "kitti_drive_to_folder"]

Mat = list[list[float]]


def _mul(a: Mat, b: Mat) -> Mat:
    return [[sum(a[i][k] * b[k][j] for k in range(len(b))) for j in range(len(b[0]))] for i in range(len(a))]


def _rigid(r: Sequence[float], t: Sequence[float]) -> Mat:
    return [[*r[3 * i : 3 * i + 3], t[i]] for i in range(3)] + [[0.0, 0.0, 0.0, 1.0]]


def _offset(p: Sequence[float]) -> list[float]:
    """``K⁻¹ · P[:, 3]`` of a row-major 3×4 ``P = K · [I | t]`` (K upper triangular, no skew)."""
    fx, cx, fy, cy = p[0], p[2], p[5], p[6]
    tz = p[11]
    return [(p[3] - cx * tz) / fx, (p[7] - cy * tz) / fy, tz]


def folder_calib(p_rect_02: Sequence[float], p_rect_03: Sequence[float], r_rect_00: Sequence[float],
                 r_velo: Sequence[float], t_velo: Sequence[float], size_hw: tuple[int, int]) -> dict[str, Any]:
    """The ``calib.json`` of a KITTI date (row-major P_rect 3×4, R_rect_00 3×3, velo R 3×3 and T)."""
    p2, p3 = [float(x) for x in p_rect_02], [float(x) for x in p_rect_03]
    k = [[p2[0], 0.0, p2[2]], [0.0, p2[5], p2[6]], [0.0, 0.0, 1.0]]
    rect_velo = _mul(_rigid(r_rect_00, (0.0, 0.0, 0.0)), _rigid(r_velo, t_velo))
    return {
        "K": k,
        "size": [int(size_hw[0]), int(size_hw[1])],
        "baseline": (p2[3] - p3[3]) / p2[0],
        "T_cam_lidar": _mul(_rigid((1, 0, 0, 0, 1, 0, 0, 0, 1), _offset(p2)), rect_velo),
        "T_right_lidar": _mul(_rigid((1, 0, 0, 0, 1, 0, 0, 0, 1), _offset(p3)), rect_velo),
    }


def _read_kitti_calib(path: Path) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    for line in path.read_text().splitlines():
        key, _, value = line.partition(":")
        try:
            out[key.strip()] = [float(v) for v in value.split()]
        except ValueError:
            continue  # calib_time and other text
    return out


def folder_calib_from_kitti(date_dir: Path) -> dict[str, Any]:
    """:func:`folder_calib` of ``<raw>/<date>/calib_cam_to_cam.txt`` and ``calib_velo_to_cam.txt``."""
    c = _read_kitti_calib(date_dir / "calib_cam_to_cam.txt")
    v = _read_kitti_calib(date_dir / "calib_velo_to_cam.txt")
    w, h = c["S_rect_02"]
    return folder_calib(c["P_rect_02"], c["P_rect_03"], c["R_rect_00"], v["R"], v["T"], (int(h), int(w)))


def kitti_drive_to_folder(raw: Path, drive: str, out: Path, frames: Iterable[int] | None = None,
                          *, right: bool = True, lidar: bool = True) -> Path:
    """Copy ``<raw>/<date>/<drive>`` (``drive`` = ``<date>/<date>_drive_<n>_sync``) to the sequence
    ``out/<drive name>``; ``frames`` limits the frames copied. Returns the sequence folder."""
    src = raw / drive
    date_dir = raw / drive.split("/")[0]
    seq = out / drive.split("/")[1]
    stems = sorted(p.stem for p in (src / "image_02" / "data").glob("*.png"))
    if frames is not None:
        keep = {f"{int(f):010d}" for f in frames}
        stems = [s for s in stems if s in keep]
    for sub, dst, suffix, wanted in (("image_02/data", "image", ".png", True),
                                     ("image_03/data", "image_right", ".png", right),
                                     ("velodyne_points/data", "lidar", ".bin", lidar)):
        if not wanted:
            continue
        (seq / dst).mkdir(parents=True, exist_ok=True)
        for s in stems:
            shutil.copyfile(src / sub / f"{s}{suffix}", seq / dst / f"{s}{suffix}")
    (seq / "calib.json").write_text(json.dumps(folder_calib_from_kitti(date_dir), indent=1) + "\n")
    return seq
