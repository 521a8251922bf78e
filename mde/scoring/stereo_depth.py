"""Depth from a disparity model on prepared KITTI-raw rows (validation, ``mde evaluate --data``).

A disparity model (``train.objective = stereo``) predicts the left view's disparity ``d`` as a
fraction of the image width. On a row of stored width ``W`` with focal length ``fx`` at that
size (both stored in the row) the disparity is ``d·W`` pixels and the depth

    Z = fx · B / (d · W) = (fx / W) · B / d,

where ``fx / W`` does not change when the image is resized, so the prediction may be resized
to the GT grid first (bilinear, as disparity: Monodepth's order) and converted there.

``B`` is the stereo baseline of the row's recording date: ``(P_rect_02[0,3] − P_rect_03[0,3]) /
P_rect_02[0,0]`` of the ``calib_cam_to_cam.txt`` under the raw root the dataset was prepared
from (its manifest's ``source_root``; 0.532–0.537 m on KITTI's dates, where Monodepth's KITTI
2015 scoring uses 0.54 for every frame), or one value given by the caller. A split prepared by
``mde prepare-folder`` lists each sequence's baseline (from its ``calib.json``) in its manifest's
``baselines``, and a row's group there is its sequence.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from mde.errors import InputError, MissingInputError
from mde.format import Manifest, manifest_path
from mde.scoring.resize import resize_bilinear

__all__ = ["row_date", "read_stereo_calibration", "split_baselines", "disparity_to_depth", "depth_predictor",
           "MIN_DISPARITY"]

# A disparity below this (a fraction of the width) is treated as this: depth stays finite and
# the evaluator's clamp to max_depth decides (1e-6 of 1242 px is ~300 km at KITTI's f·B).
MIN_DISPARITY = 1e-6


def row_date(key: str) -> str:
    """The calibration group of a row key: ``2011_09_26`` of a KITTI key ``2011_09_26/<drive>
    <frame> <side>``, the sequence of a folder dataset's ``<sequence> <frame> <side>``."""
    return key.split(" ", 1)[0].split("/", 1)[0]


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


def split_baselines(split_dir: str | Path, keys: Iterable[str], baseline: float | None = None) -> dict[str, float]:
    """Baseline (metres) per recording date (folder datasets: per sequence) of ``keys``:
    ``baseline`` for all of them when given, else the manifest's ``baselines`` (prepare-folder),
    else read from the raw calibration the split was prepared from."""
    dates = sorted({row_date(k) for k in keys})
    if baseline is not None:
        if not baseline > 0:
            raise InputError(f"baseline must be > 0 metres, got {baseline}")
        return {d: float(baseline) for d in dates}
    man = Manifest.read(split_dir)
    listed = man.meta.get("baselines")
    if isinstance(listed, dict) and man.meta.get("layout"):
        missing = [d for d in dates if not isinstance(listed.get(d), (int, float)) or not listed[d] > 0]
        if missing:
            raise MissingInputError(
                f"{manifest_path(split_dir)}: no stereo baseline for sequence {missing[0]} (its calib.json has no "
                "baseline); add one and prepare again, or give it directly (mde evaluate --baseline METRES)")
        return {d: float(listed[d]) for d in dates}
    root = man.meta.get("source_root") or man.options.get("raw")
    out = {}
    for d in dates:
        calib = Path(str(root)) / d / "calib_cam_to_cam.txt" if root else None
        if calib is None or not calib.is_file():
            where = calib if calib is not None else f"{split_dir}/manifest.json (no source_root)"
            raise MissingInputError(
                f"{where}: not found; a disparity model's depth needs the stereo baseline of {d}. "
                "Give it directly (mde evaluate --baseline METRES), or make the raw root available again")
        out[d] = read_stereo_calibration(calib)[1]
    return out


def disparity_to_depth(disparity: np.ndarray, fx_over_width: float, baseline: float,
                       size: tuple[int, int] | None = None) -> np.ndarray:
    """Depth in metres of a disparity map (a fraction of the width), resized to ``size``
    (H, W) first when given."""
    d = np.asarray(disparity, np.float64)
    if size is not None and d.shape != tuple(size):
        d = resize_bilinear(d, size)
    return (float(fx_over_width) * float(baseline) / np.maximum(d, MIN_DISPARITY)).astype(np.float32)


def depth_predictor(source: Any, split_dir: str | Path,
                    baseline: float | None = None) -> Callable[[list[dict[str, Any]]], list[np.ndarray]]:
    """``rows → depth maps`` of a disparity predictor on the rows of ``split_dir`` (each row's
    ``image``, ``fx``, ``width``, ``key`` and GT grid ``depth``): the disparity resized to the GT
    grid and converted with the baseline of the row's date (read when a date first appears)."""
    baselines: dict[str, float] = {}

    def predict(rows: list[dict[str, Any]]) -> list[np.ndarray]:
        new = [r["key"] for r in rows if row_date(r["key"]) not in baselines]
        if new:
            baselines.update(split_baselines(split_dir, new, baseline))
        disps = source.predict_batch([r["image"] for r in rows])
        return [disparity_to_depth(d, float(r["fx"]) / float(r["width"]), baselines[row_date(r["key"])],
                                   size=r["depth"].shape) for r, d in zip(rows, disps)]

    return predict
