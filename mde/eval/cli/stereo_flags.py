"""The stereo calibration flags (``--focal``, ``--baseline``, ``--stereo-calib``) of ``mde evaluate``
and ``mde predict``: depth = F*B/disparity for KITTI 2015's disparity GT."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

__all__ = ["add_stereo_calib"]


def add_stereo_calib(p: argparse.ArgumentParser | Any) -> None:
    p.add_argument("--focal", type=float, metavar="F",
                   help="focal length in pixels for depth = F*B/disparity (KITTI 2015 has no "
                        "calibration in the image folders; 721.5377 for 1242-wide frames)")
    p.add_argument("--baseline", type=float, metavar="B",
                   help="stereo baseline in metres for depth = F*B/disparity (about 0.54 for KITTI); with "
                        "--data, the baseline of a disparity model's depth (default: each date's, from "
                        "the raw calibration the data was prepared from)")
    p.add_argument("--stereo-calib", type=Path, metavar="PATH",
                   help="calib_cam_to_cam-style file, or a folder of <id>.txt files, to read F and "
                        "B from P_rect_02/P_rect_03 instead of --focal/--baseline")
