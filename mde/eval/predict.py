"""``mde predict``: depth PNGs, error maps and a generations grid for a few images.

For each image and model, written under ``out_dir`` (``out_dir/<model>/`` when several models):

* ``<stem>.png``: the input and the colour-coded depth side by side at the image's native size
  (``magma`` on inverse depth); with GT also the GT and, with ``error_map=True``, the error map
  (panels left to right: input | prediction | GT | error);
* ``depth16/<stem>.png``: the raw prediction as 16-bit depth·256 at native size — a folder that
  ``mde evaluate --predictions`` accepts.

``<stem>`` is :func:`~mde.eval.predictions.key_to_stem` of the KITTI key when the path has the raw
layout ``<date>/<drive>/image_0{2,3}/data/<frame>.png``, else the file stem. With several models a
grid figure (rows: input, GT if any, one row per model; columns: images), like the thesis's
Figures 4.2–4.4, goes to ``out_dir/grid.png``.
"""

from __future__ import annotations

import re
import sys
import time
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mde.errors import InputError, MissingInputError
from mde.eval import visualize as vis
from mde.eval.frames import Source, expand, video_frame_count, video_frames
from mde.eval.grid import grid_figure, predict_grid_from_arrays
from mde.eval.pointcloud import Intrinsics, write_ply
from mde.eval.predictions import key_to_stem, read_depth_png, write_depth_png
from mde.scoring.resize import resize_bilinear

__all__ = ["PredictOutput", "PredictRun", "raw_image_key", "find_annotated_gt", "load_rgb", "predict",
           "predict_run", "predict_grid", "predict_grid_from_arrays", "grid_figure"]

_DATE = re.compile(r"^\d{4}_\d{2}_\d{2}$")


@dataclass
class PredictOutput:
    model: str
    image: Path
    key: str | None
    composite: Path
    depth16: Path
    gt: Path | None
    error_map: bool
    size: tuple[int, int]  # native H, W
    frame: int | None = None  # index in the video, None for an image file
    ply: Path | None = None


def raw_image_key(path: str | Path) -> str | None:
    """KITTI key of a raw-layout image path, else None."""
    p = Path(path)
    parts = p.parts
    if len(parts) < 5 or parts[-2] != "data" or parts[-3] not in ("image_02", "image_03"):
        return None
    date, drive = parts[-5], parts[-4]
    if not _DATE.match(date) or not drive.startswith(date + "_drive_"):
        return None
    side = "l" if parts[-3] == "image_02" else "r"
    return f"{date}/{drive} {p.stem} {side}"


def find_annotated_gt(image: str | Path, root: str | Path) -> Path | None:
    """Annotated-GT PNG for a raw-layout image under ``root`` (the ``data_depth_annotated``
    folder, its parent, or a ``train``/``val`` folder), or None."""
    key = raw_image_key(image)
    if key is None:
        return None
    p = Path(image)
    drive, cam, frame = p.parts[-4], p.parts[-3], p.name
    root = Path(root)
    rel = Path(drive) / "proj_depth" / "groundtruth" / cam / frame
    for base in (root, root / "train", root / "val", root / "data_depth_annotated" / "train",
                 root / "data_depth_annotated" / "val"):
        if (base / rel).is_file():
            return base / rel
    return None


def load_rgb(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8. PNG (KITTI's format) is decoded by the core, as in prepare-kitti; other
    formats a user may hand ``mde predict`` (JPEG, …) need Pillow. Both refuse an image that
    declares more pixels than ``MDE_MAX_IMAGE_PIXELS`` (default 2^26) before decoding it; a
    missing file is a :class:`~mde.errors.MissingInputError` (exit 3)."""
    from mde import _native

    path = Path(path)
    if not path.exists():
        raise MissingInputError(f"{path}: image not found")
    try:
        if path.suffix.lower() == ".png":
            return _native.read_rgb_png(path)
        return _pillow_rgb(path, _native.max_image_pixels())
    except MissingInputError:
        raise
    except (OSError, ValueError, _native.MdeError) as exc:
        raise InputError(f"{path}: cannot read image ({exc})") from exc


def _pillow_rgb(path: Path, max_pixels: int) -> np.ndarray:
    """Pillow under mde's pixel limit: over it (Pillow warns) or over twice it (Pillow raises) is
    an InputError naming the file, before the pixels are decoded."""
    from PIL import Image

    Image.MAX_IMAGE_PIXELS = max_pixels
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                return np.asarray(im.convert("RGB"))
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        raise InputError(f"{path}: image too large ({exc}; set MDE_MAX_IMAGE_PIXELS to allow larger "
                         "images)") from None


def _save_rgb(path: Path, rgb: np.ndarray) -> None:
    from mde import _native

    path.parent.mkdir(parents=True, exist_ok=True)
    _native.write_png(path, np.ascontiguousarray(rgb, np.uint8))


def _load_model(c: Any, flip: bool, device: str) -> Any:
    """A Predictor as given, an exported ``.onnx`` file's (onnxruntime), or a checkpoint's."""
    if hasattr(c, "predict_batch"):
        return c
    if isinstance(c, (str, Path)) and Path(c).suffix.lower() == ".onnx":
        from mde.deploy.onnx_predictor import load_onnx_predictor

        return load_onnx_predictor(c, flip=flip, device=device)
    from mde.predictor import load_predictor

    return load_predictor(c, flip=flip, device=device)


def _as_predictors(checkpoints: Any, flip: bool, device: str) -> list[Any]:
    items = checkpoints if isinstance(checkpoints, (list, tuple)) else [checkpoints]
    preds = [_load_model(c, flip, device) for c in items]
    for p in preds:
        if getattr(p, "kind", "depth") != "depth":
            raise InputError(f"{getattr(p, 'checkpoint', None) or p}: predicts disparity, not depth; "
                             "`mde predict` draws depth models only")
    return preds


def _resolve_gt(images: Sequence[Path], gt: Any) -> list[Path | None]:
    if gt is None:
        return [None] * len(images)
    if isinstance(gt, (str, Path)):
        return [find_annotated_gt(im, gt) for im in images]
    if isinstance(gt, Mapping):
        return [Path(gt[str(im)]) if str(im) in gt else None for im in images]
    gts = list(gt)
    if len(gts) != len(images):
        raise InputError(f"gt lists {len(gts)} entries for {len(images)} images")
    return [None if g is None else Path(g) for g in gts]


def _load_gt(path: Path, gt_disparity: tuple[float, float] | None) -> np.ndarray:
    if gt_disparity is None:
        return read_depth_png(path)
    from mde.eval.stereo2015 import disparity_to_depth, read_disparity_png

    return disparity_to_depth(read_disparity_png(path), *gt_disparity)


class _Namer:
    """Unique output stems in input order: the KITTI key's file-name form for a raw-layout image,
    else the file stem (``<video stem>_<frame:06d>`` for a video frame); repeats get ``-2``, ``-3``."""

    def __init__(self) -> None:
        self.seen: set[str] = set()

    def __call__(self, path: Path, frame: int | None) -> str:
        key = raw_image_key(path) if frame is None else None
        s = key_to_stem(key) if key else (path.stem if frame is None else f"{path.stem}_{frame:06d}")
        base, i = s, 1
        while s in self.seen:
            i += 1
            s = f"{base}-{i}"
        self.seen.add(s)
        return s


def _frames(sources: Sequence[Source], every: int) -> Iterator[tuple[Path, int | None, np.ndarray]]:
    for src in sources:
        if src.video:
            for i, rgb in video_frames(src.path, every):
                yield src.path, i, rgb
        else:
            yield src.path, None, load_rgb(src.path)


def _frame_total(sources: Sequence[Source], every: int) -> int | None:
    total = 0
    for src in sources:
        n = video_frame_count(src.path, every) if src.video else 1
        if n is None:
            return None
        total += n
    return total


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", name).strip("_") or "model"


@dataclass
class PredictRun:
    """What one :func:`predict_run` wrote, and how fast: ``seconds`` is the wall-clock of the whole
    frame loop (reading, predicting, writing), ``model_seconds`` the time inside the models."""

    outputs: list[PredictOutput]
    frames: int
    models: int
    seconds: float
    model_seconds: float

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("inf")

    @property
    def model_frames_per_s(self) -> float:
        return self.frames * self.models / self.model_seconds if self.model_seconds > 0 else float("inf")


def predict(checkpoint: Any, images: Sequence[str | Path], out_dir: str | Path, **kw: Any) -> list[PredictOutput]:
    """The outputs of :func:`predict_run` (same arguments)."""
    return predict_run(checkpoint, images, out_dir, **kw).outputs


def predict_run(
    checkpoint: Any,
    images: Sequence[str | Path],
    out_dir: str | Path,
    *,
    folders: Sequence[str | Path] = (),
    error_map: bool = False,
    gt: Any = None,
    gt_disparity: tuple[float, float] | None = None,
    error_kind: str = "abs_rel",
    error_vmax: float | None = None,
    flip: bool = False,
    device: str = "cpu",
    cmap: str = "magma",
    grid: bool | None = None,
    intrinsics: Intrinsics | None = None,
    every: int = 1,
    progress: bool = False,
) -> PredictRun:
    """Predict ``images`` (image files, or videos by suffix; :mod:`mde.eval.frames`) and the
    images of each of ``folders`` with one or more models: checkpoints, exported ``.onnx`` files
    (:mod:`mde.deploy.onnx_predictor`), dicts or Predictors.

    ``gt``: None; a folder searched for annotated GT (:func:`find_annotated_gt`); a list of
    depth-PNG paths (or None) parallel to the image files (not video frames); or a mapping image
    path → GT path. ``gt_disparity=(focal, baseline)`` reads the GT PNGs as KITTI-2015 disparity.
    ``error_map`` needs GT; images without GT get no error panel (with a warning).
    ``grid`` (default: when there are several models and no video) writes ``out_dir/grid.png``.
    ``intrinsics`` (of the frames as given) writes ``ply/<stem>.ply`` (:mod:`mde.eval.pointcloud`).
    ``every`` keeps every N-th frame of a video.
    """
    from tqdm import tqdm

    sources = expand(images, folders)
    predictors = _as_predictors(checkpoint, flip, device)
    out_dir = Path(out_dir)
    stills = [src.path for src in sources if not src.video]
    has_video = len(stills) < len(sources)
    if grid and has_video:
        raise InputError("--grid draws image files side by side; it does not take a video")
    draw_grid = grid if grid is not None else (len(predictors) > 1 and not has_video)
    gts = _resolve_gt(stills, gt)
    if error_map and not any(gts):
        raise InputError("--error-map needs GT: none found for any of the images")
    names = [_safe(p.name) for p in predictors]
    if len(set(names)) != len(names):
        names = [f"{i}-{n}" for i, n in enumerate(names)]
    name_of = _Namer()
    gt_iter = iter(gts)
    outputs: list[PredictOutput] = []
    preds_per_model: list[list[np.ndarray]] = [[] for _ in predictors]
    gt_maps: list[np.ndarray | None] = []
    rgbs = []
    t0, model_s, n = time.perf_counter(), 0.0, 0
    bar = tqdm(total=_frame_total(sources, every), disable=not progress, desc="predict", unit="frame",
               dynamic_ncols=True, file=sys.stderr)
    for im_path, frame, rgb in _frames(sources, every):
        stem = name_of(im_path, frame)
        h, w = rgb.shape[:2]
        gt_path = next(gt_iter) if frame is None else None
        gt_map = _load_gt(gt_path, gt_disparity) if gt_path is not None else None
        if gt_map is not None and gt_map.shape != (h, w):
            raise InputError(f"{gt_path}: GT is {gt_map.shape}, image {im_path} is {(h, w)}")
        if draw_grid:
            rgbs.append(rgb)
            gt_maps.append(gt_map)
        if error_map and gt_map is None:
            warnings.warn(f"{im_path}: no GT found, writing no error map for it", stacklevel=2)
        for m, (pred_obj, name) in enumerate(zip(predictors, names)):
            sub = out_dir / name if len(predictors) > 1 else out_dir
            t = time.perf_counter()
            raw = pred_obj.predict(rgb)
            model_s += time.perf_counter() - t
            depth = resize_bilinear(raw, (h, w))
            if draw_grid:
                preds_per_model[m].append(depth)
            # GT, when present, sets the colour range so prediction and GT panels compare
            if gt_map is not None and np.any((gt_map > 1e-3) & (gt_map < 80)):
                vrange = vis.inverse_depth_range([gt_map[(gt_map > 1e-3) & (gt_map < 80)]])
            else:
                vrange = vis.inverse_depth_range([depth])
            panels = [rgb, vis.colorize_depth(depth, cmap, vrange)]
            if gt_map is not None:
                panels.append(vis.colorize_sparse_depth(gt_map, cmap, vrange))
                if error_map:
                    panels.append(vis.colorize_error(depth, gt_map, error_kind, error_vmax))
            comp = sub / f"{stem}.png"
            _save_rgb(comp, vis.hstack(panels))
            d16 = sub / "depth16" / f"{stem}.png"
            d16.parent.mkdir(parents=True, exist_ok=True)
            write_depth_png(d16, depth)
            ply = None
            if intrinsics is not None:
                ply = sub / "ply" / f"{stem}.ply"
                write_ply(ply, depth, rgb, intrinsics, source=f"{im_path}" + ("" if frame is None else f" frame {frame}"))
            outputs.append(PredictOutput(
                model=pred_obj.name, image=im_path, key=raw_image_key(im_path) if frame is None else None,
                composite=comp, depth16=d16, gt=gt_path, error_map=bool(error_map and gt_map is not None),
                size=(h, w), frame=frame, ply=ply,
            ))
        n += 1
        bar.update(1)
    bar.close()
    seconds = time.perf_counter() - t0
    if draw_grid:
        predict_grid_from_arrays(rgbs, gt_maps, [p.name for p in predictors], preds_per_model,
                                 out_dir / "grid.png", cmap=cmap)
    return PredictRun(outputs=outputs, frames=n, models=len(predictors), seconds=seconds, model_seconds=model_s)


def predict_grid(
    checkpoints: Sequence[Any],
    images: Sequence[str | Path],
    out_png: str | Path,
    *,
    gt: Any = None,
    flip: bool = False,
    device: str = "cpu",
    cmap: str = "magma",
) -> Path:
    """The same frames across generations: one row per checkpoint (Figures 4.2–4.4)."""
    paths = [Path(p) for p in images]
    predictors = _as_predictors(list(checkpoints), flip, device)
    rgbs = [load_rgb(p) for p in paths]
    gt_maps = [read_depth_png(g) if g is not None else None for g in _resolve_gt(paths, gt)]
    preds = [[resize_bilinear(pr.predict(rgb), rgb.shape[:2]) for rgb in rgbs] for pr in predictors]
    return predict_grid_from_arrays(rgbs, gt_maps, [p.name for p in predictors], preds, out_png,
                                    cmap=cmap)
