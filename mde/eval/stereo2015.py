"""KITTI stereo 2015 scoring (thesis Table 4.5 style): depth GT from ``disp_occ_0``.

``disp_occ_0/<id>_10.png`` is uint16 disparity·256 with 0 = invalid; the GT depth is
``focal · baseline / disparity`` (focal in pixels, baseline in metres). KITTI 2015 ships no
calibration with the images, so focal and baseline must be given, either directly or through a
calibration file in the ``calib_cam_to_cam`` format (``P_rect_02``/``P_rect_03``; a folder of
``<id>.txt`` files as in ``data_scene_flow_calib/training/calib_cam_to_cam/`` also works). There is
deliberately no default: the "f = 721.5377, B = 0.54" shortcut is only right for 2011_09_26-sized
frames.

Scoring is then identical to the Eigen protocols (clamp, cap, macro mean); the default crop is
``none`` (full frame, Monodepth's KITTI-split evaluation). Keys are the file stems
(``000046_10``), which is also how ``--predictions`` files must name these frames.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mde.errors import InputError
from mde.eval.evaluate import EvalResult, _describe, _Scorer, expand_protocols
from mde.eval.metrics import MAX_DEPTH, MIN_DEPTH

__all__ = [
    "GT_VARIANT",
    "StereoFrame",
    "read_disparity_png",
    "disparity_to_depth",
    "read_stereo_calibration",
    "find_stereo2015_frames",
    "evaluate_stereo2015",
]

GT_VARIANT = "kitti2015_disp_occ_0"


@dataclass(frozen=True)
class StereoFrame:
    key: str  # "000046_10"
    image: Path  # image_2/<key>.png
    disparity: Path  # disp_occ_0/<key>.png


def read_disparity_png(path: str | Path) -> np.ndarray:
    """Float32 disparity in pixels (uint16 / 256); 0 = invalid."""
    from mde import _native

    path = Path(path)
    try:
        a = _native.read_depth_png(path)  # KITTI's 16-bit grey PNG, whatever the quantity
    except (OSError, _native.MdeError) as exc:
        raise InputError(f"{path}: cannot read disparity PNG; expected a 16-bit single-channel "
                             f"disparity PNG ({exc})") from exc
    return a.astype(np.float32) / np.float32(256.0)


def disparity_to_depth(disparity: np.ndarray, focal: float, baseline: float) -> np.ndarray:
    """``focal·baseline / disparity`` (float64) where disparity > 0, else 0 (invalid)."""
    if not (focal > 0 and baseline > 0):
        raise InputError(f"focal and baseline must be positive, got {focal}, {baseline}")
    d = np.asarray(disparity, dtype=np.float64)
    out = np.zeros_like(d)
    ok = d > 0
    out[ok] = focal * baseline / d[ok]
    return out


def read_stereo_calibration(path: str | Path, left: int = 2, right: int = 3) -> tuple[float, float]:
    """``(focal, baseline)`` from a ``calib_cam_to_cam`` file: focal = ``P_rect_02[0,0]``,
    baseline = ``(P_rect_02[0,3] − P_rect_03[0,3]) / focal`` (metres)."""
    from mde import _native

    path = Path(path)
    try:
        vals = _native.read_calib(path)  # the KITTI calibration parser of the data pipeline
    except (OSError, _native.MdeError) as exc:
        raise InputError(f"{path}: cannot read calibration ({exc})") from exc
    p_l, p_r = vals.get(f"P_rect_0{left}"), vals.get(f"P_rect_0{right}")
    if not (isinstance(p_l, list) and len(p_l) == 12 and isinstance(p_r, list) and len(p_r) == 12):
        raise InputError(f"{path}: needs P_rect_0{left} and P_rect_0{right} (3×4)")
    m_l, m_r = np.array(p_l, np.float64).reshape(3, 4), np.array(p_r, np.float64).reshape(3, 4)
    focal = float(m_l[0, 0])
    baseline = float((m_l[0, 3] - m_r[0, 3]) / focal)
    if not (focal > 0 and baseline > 0):
        raise InputError(f"{path}: implausible focal {focal} / baseline {baseline}")
    return focal, baseline


def find_stereo2015_frames(stereo_dir: str | Path) -> list[StereoFrame]:
    """Frames with both ``image_2/<id>_10.png`` and ``disp_occ_0/<id>_10.png``, sorted.

    ``stereo_dir`` is the ``training`` folder or its parent."""
    root = Path(stereo_dir)
    if not (root / "disp_occ_0").is_dir() and (root / "training" / "disp_occ_0").is_dir():
        root = root / "training"
    disp_dir = root / "disp_occ_0"
    if not disp_dir.is_dir():
        raise InputError(f"{disp_dir}: not found (expected a KITTI 2015 training folder)")
    frames = []
    for d in sorted(disp_dir.glob("*_10.png")):
        img = root / "image_2" / d.name
        if not img.is_file():
            raise InputError(f"{img}: missing left image for {d}")
        frames.append(StereoFrame(d.stem, img, d))
    if not frames:
        raise InputError(f"{disp_dir}: holds no *_10.png disparity maps")
    return frames


def _frame_calib(
    frame: StereoFrame, focal: float | None, baseline: float | None, calib: Path | None
) -> tuple[float, float]:
    if calib is not None:
        path = calib / f"{frame.key.split('_')[0]}.txt" if calib.is_dir() else calib
        return read_stereo_calibration(path)
    if focal is None or baseline is None:
        raise InputError(
            "KITTI 2015 scoring needs --focal and --baseline (or a calibration file): "
            f"{frame.disparity.parent} ships without calibration"
        )
    return float(focal), float(baseline)


def evaluate_stereo2015(
    source: Any,
    stereo_dir: str | Path,
    *,
    focal: float | None = None,
    baseline: float | None = None,
    calib: str | Path | None = None,
    protocols: Iterable[str] | str = ("none",),
    median_scaling: bool = False,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
    keep_per_image: bool = False,
    name: str | None = None,
) -> EvalResult:
    """Score a Predictor or PredictionStore (keys = file stems) on KITTI 2015 ``disp_occ_0``."""
    from mde import _native

    frames = find_stereo2015_frames(stereo_dir)
    calib_path = Path(calib) if calib is not None else None
    label, tdata, generation, kind, path, sha, flip = _describe(source)
    scorer = _Scorer(expand_protocols(protocols), median_scaling=median_scaling,
                     min_depth=min_depth, max_depth=max_depth, keep_per_image=keep_per_image)
    missing = []
    for fr in frames:
        f, b = _frame_calib(fr, focal, baseline, calib_path)
        gt = disparity_to_depth(read_disparity_png(fr.disparity), f, b)
        if kind == "predictions":
            if fr.key not in source:
                missing.append(fr.key)
                continue
            pred = source.get(fr.key)
        else:
            try:
                rgb = _native.read_rgb_png(fr.image)
            except (OSError, _native.MdeError) as exc:
                raise InputError(f"{fr.image}: cannot read image ({exc})") from exc
            pred = source.predict(rgb)
        scorer.add(fr.key, pred, gt)
    if missing:
        raise InputError(f"{path}: no prediction for {len(missing)} frame(s), e.g. {missing[:5]}")
    return EvalResult(
        model=name or label, train_data=tdata, generation=generation, source=kind,
        source_path=path, checkpoint_sha256=sha, data_dir=str(frames[0].disparity.parent.parent),
        split="kitti2015-training", gt_variant=GT_VARIANT, n_rows=len(frames), excluded_null=[],
        protocols=scorer.results(GT_VARIANT, flip),
    )
