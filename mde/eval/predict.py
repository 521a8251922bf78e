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
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mde.errors import InputError, MissingInputError
from mde.eval import visualize as vis
from mde.eval.predictions import key_to_stem, read_depth_png, write_depth_png
from mde.eval.resize import resize_bilinear

__all__ = ["PredictOutput", "raw_image_key", "find_annotated_gt", "load_rgb", "predict",
           "predict_grid"]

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


def _as_predictors(checkpoints: Any, flip: bool, device: str) -> list[Any]:
    from mde.eval.predictor import load_predictor

    items = checkpoints if isinstance(checkpoints, (list, tuple)) else [checkpoints]
    preds = [c if hasattr(c, "predict_batch") else load_predictor(c, flip=flip, device=device)
             for c in items]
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
        raise ValueError(f"gt lists {len(gts)} entries for {len(images)} images")
    return [None if g is None else Path(g) for g in gts]


def _load_gt(path: Path, gt_disparity: tuple[float, float] | None) -> np.ndarray:
    if gt_disparity is None:
        return read_depth_png(path)
    from mde.eval.stereo2015 import disparity_to_depth, read_disparity_png

    return disparity_to_depth(read_disparity_png(path), *gt_disparity)


def _stems(images: Sequence[Path]) -> list[str]:
    stems, seen = [], set()
    for im in images:
        key = raw_image_key(im)
        s = key_to_stem(key) if key else im.stem
        base, i = s, 1
        while s in seen:
            i += 1
            s = f"{base}-{i}"
        seen.add(s)
        stems.append(s)
    return stems


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", name).strip("_") or "model"


def predict(
    checkpoint: Any,
    images: Sequence[str | Path],
    out_dir: str | Path,
    *,
    error_map: bool = False,
    gt: Any = None,
    gt_disparity: tuple[float, float] | None = None,
    error_kind: str = "abs_rel",
    error_vmax: float | None = None,
    flip: bool = False,
    device: str = "cpu",
    cmap: str = "magma",
    grid: bool | None = None,
) -> list[PredictOutput]:
    """Predict ``images`` with one or more checkpoints (paths, dicts or Predictors).

    ``gt``: None; a folder searched for annotated GT (:func:`find_annotated_gt`); a list of
    depth-PNG paths (or None) parallel to ``images``; or a mapping image path → GT path.
    ``gt_disparity=(focal, baseline)`` reads the GT PNGs as KITTI-2015 disparity instead.
    ``error_map`` needs GT; images without GT get no error panel (with a warning).
    ``grid`` (default: when there are several models) writes ``out_dir/grid.png``.
    """
    paths = [Path(p) for p in images]
    if not paths:
        raise ValueError("no images given")
    predictors = _as_predictors(checkpoint, flip, device)
    out_dir = Path(out_dir)
    gts = _resolve_gt(paths, gt)
    if error_map and not any(gts):
        raise InputError("--error-map needs GT: none found for any of the images")
    stems = _stems(paths)
    names = [_safe(p.name) for p in predictors]
    if len(set(names)) != len(names):
        names = [f"{i}-{n}" for i, n in enumerate(names)]
    outputs: list[PredictOutput] = []
    preds_per_model: list[list[np.ndarray]] = [[] for _ in predictors]
    gt_maps: list[np.ndarray | None] = []
    rgbs = []
    for im_path, gt_path, stem in zip(paths, gts, stems):
        rgb = load_rgb(im_path)
        rgbs.append(rgb)
        h, w = rgb.shape[:2]
        gt_map = _load_gt(gt_path, gt_disparity) if gt_path is not None else None
        if gt_map is not None and gt_map.shape != (h, w):
            raise InputError(f"{gt_path}: GT is {gt_map.shape}, image {im_path} is {(h, w)}")
        gt_maps.append(gt_map)
        if error_map and gt_map is None:
            warnings.warn(f"{im_path}: no GT found, writing no error map for it", stacklevel=2)
        for m, (pred_obj, name) in enumerate(zip(predictors, names)):
            sub = out_dir / name if len(predictors) > 1 else out_dir
            depth = resize_bilinear(pred_obj.predict(rgb), (h, w))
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
            outputs.append(PredictOutput(
                model=pred_obj.name, image=im_path, key=raw_image_key(im_path), composite=comp,
                depth16=d16, gt=gt_path, error_map=bool(error_map and gt_map is not None),
                size=(h, w),
            ))
    if grid if grid is not None else len(predictors) > 1:
        predict_grid_from_arrays(rgbs, gt_maps, [p.name for p in predictors], preds_per_model,
                                 out_dir / "grid.png", cmap=cmap)
    return outputs


def predict_grid_from_arrays(
    rgbs: Sequence[np.ndarray],
    gts: Sequence[np.ndarray | None],
    model_names: Sequence[str],
    preds: Sequence[Sequence[np.ndarray]],
    out_png: str | Path,
    *,
    cmap: str = "magma",
    dpi: int = 100,
) -> Path:
    """Figure with rows input / GT (if any) / each model, columns = images. Per column, all
    models share one inverse-depth colour range, so rows are comparable."""
    from mde.eval.plots import save_figure

    fig = grid_figure(rgbs, gts, model_names, preds, cmap=cmap)
    return save_figure(fig, out_png, dpi=dpi)


def grid_figure(
    rgbs: Sequence[np.ndarray],
    gts: Sequence[np.ndarray | None],
    model_names: Sequence[str],
    preds: Sequence[Sequence[np.ndarray]],
    *,
    cmap: str = "magma",
) -> Any:
    """The figure of :func:`predict_grid_from_arrays`, unsaved."""
    from mde.eval.plots import new_figure

    has_gt = any(g is not None for g in gts)
    row_names = ["input"] + (["GT"] if has_gt else []) + list(model_names)
    n_rows, n_cols = len(row_names), len(rgbs)
    aspect = rgbs[0].shape[1] / rgbs[0].shape[0]
    # A left margin sized for the longest row label: tight_layout alone let "Noisy-Teacher" run
    # off the figure's edge ("-Teacher").
    margin = 0.25 + 0.085 * max(len(n) for n in row_names)
    width = n_cols * 1.8 * aspect + margin + 0.1
    fig = new_figure(figsize=(width, n_rows * 1.8))
    axes = fig.subplots(n_rows, n_cols, squeeze=False)
    for c in range(n_cols):
        vrange = vis.inverse_depth_range([p[c] for p in preds])
        column = [rgbs[c]]
        if has_gt:
            g = gts[c]
            column.append(vis.colorize_sparse_depth(g, cmap, vrange) if g is not None
                          else np.zeros_like(rgbs[c]))
        column += [vis.colorize_depth(p[c], cmap, vrange) for p in preds]
        for r, img in enumerate(column):
            ax = axes[r][c]
            ax.imshow(img, interpolation="bilinear")
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(row_names[r], rotation=0, ha="right", va="center", fontsize=10)
    fig.subplots_adjust(left=margin / width, right=1 - 0.1 / width, bottom=0.02, top=0.98, wspace=0.04, hspace=0.06)
    return fig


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
