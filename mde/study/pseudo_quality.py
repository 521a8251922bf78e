"""How good are a study's pseudo-labels, and how much of a student's loss do they carry?

On a synthetic world every pixel's exact depth is known (``dense_depth/image_0X/*.npy``), so
each generation's pseudo-labels can be scored against it, over the whole frame and by row band
(the top of a frame, where no lidar GT exists, was never supervised). The pixel budget of a
student's pooled loss follows from the data: valid GT pixels per labeled image against valid
pseudo-label pixels per unlabeled image, times the images of each.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mde.format import iter_rows

__all__ = ["pseudo_label_quality", "loss_pixel_shares", "exact_depth", "BANDS"]

BANDS = (("top third", 0.0, 1 / 3), ("middle third", 1 / 3, 2 / 3), ("bottom third", 2 / 3, 1.0))
CAP = 80.0


def exact_depth(world: Path, key: str, shape: tuple[int, int]) -> np.ndarray | None:
    """The synthetic world's exact depth of row ``key`` on an ``shape`` grid (None if the world
    has no dense depth for it)."""
    drive_path, frame, side = key.split(" ")
    cam = "image_02" if side == "l" else "image_03"
    f = Path(world) / drive_path / "dense_depth" / cam / f"{int(frame):010d}.npy"
    if not f.is_file():
        return None
    d = np.load(f).astype(np.float32)
    h, w = shape
    # Nearest sampling at the pixel centres of the stored grid (how a depth map is resized).
    rows = np.minimum(((np.arange(h) + 0.5) * d.shape[0] / h).astype(int), d.shape[0] - 1)
    cols = np.minimum(((np.arange(w) + 0.5) * d.shape[1] / w).astype(int), d.shape[1] - 1)
    return d[np.ix_(rows, cols)]


def _selection(pred: np.ndarray, conf: np.ndarray, select: tuple[str, float, float]) -> np.ndarray:
    """Per-pixel weights of a student's ``loss.confidence`` (mode, threshold, keep) on one label:
    the pixels mde.train.objective.confidence_mask keeps (threshold, keep), or the confidence
    (weight)."""
    mode, threshold, keep = select
    valid = pred > 0
    if mode == "weight":
        return np.where(valid, conf, 0.0).astype(np.float64)
    import torch

    from mde.train.objective import confidence_mask

    c, v = torch.from_numpy(conf)[None, None], torch.from_numpy(valid)[None, None]
    kept = confidence_mask(c, v, torch.tensor([True]), mode, threshold=threshold, keep=keep)[0, 0].numpy()
    return (valid & kept).astype(np.float64)


def pseudo_label_quality(pseudo_dir: Path, world: Path, select: tuple[str, float, float] | None = None
                         ) -> dict[str, Any]:
    """AbsRel and RMSE of a pseudo-label generation against the exact depth (pixels with
    0 < exact ≤ 80 m), over the frame and per row band; with ``select`` (a student's
    loss.confidence mode, threshold, keep) also over the pixels it keeps (weighted by the
    confidence for ``weight``), so filtering's effect on label quality shows apart from its
    effect on the student."""
    from mde.format.pseudo import read_pseudo

    labels = read_pseudo(pseudo_dir, confidence=select is not None)
    err = {name: [0.0, 0.0, 0] for name, _, _ in BANDS}
    total = [0.0, 0.0, 0]
    kept = [0.0, 0.0, 0.0, 0]  # weighted |rel| sum, weighted sq sum, weight sum, valid pixels
    n_images = 0
    for key, item in labels.items():
        pred, conf = item if isinstance(item, tuple) else (item, None)
        exact = exact_depth(world, key, pred.shape)
        if exact is None:
            continue
        n_images += 1
        valid = (exact > 0) & (exact <= CAP) & (pred > 0)
        rel = np.abs(pred - exact) / np.where(valid, exact, 1.0)
        sq = (pred - exact) ** 2
        h = pred.shape[0]
        for name, lo, hi in BANDS:
            band = np.zeros_like(valid)
            band[int(round(lo * h)):int(round(hi * h))] = True
            m = valid & band
            err[name][0] += float(rel[m].sum())
            err[name][1] += float(sq[m].sum())
            err[name][2] += int(m.sum())
        total[0] += float(rel[valid].sum())
        total[1] += float(sq[valid].sum())
        total[2] += int(valid.sum())
        if select is not None and conf is not None:
            wgt = _selection(pred, conf, select) * valid
            kept[0] += float((wgt * rel).sum())
            kept[1] += float((wgt * sq).sum())
            kept[2] += float(wgt.sum())
            kept[3] += int(valid.sum())

    def fmt(a: list[float]) -> dict[str, float | int | None]:
        n = int(a[2])
        return {"abs_rel": a[0] / n if n else None, "rmse": float(np.sqrt(a[1] / n)) if n else None, "pixels": n}

    out: dict[str, Any] = {"images": n_images, "all": fmt(total), "bands": {name: fmt(v) for name, v in err.items()}}
    if select is not None:
        w = kept[2]
        out["kept"] = {"mode": select[0], "abs_rel": kept[0] / w if w else None,
                       "rmse": float(np.sqrt(kept[1] / w)) if w else None,
                       "share": w / kept[3] if kept[3] else None}
    return out


def _valid_pixels_per_image(split_dir: Path, limit: int = 256) -> float:
    counts = []
    for i, row in enumerate(iter_rows(split_dir, columns=["depth", "height", "width"])):
        if i >= limit:
            break
        counts.append(int((np.asarray(row["depth"]) > 0).sum()))
    return float(np.mean(counts)) if counts else 0.0


def loss_pixel_shares(data: Path, pseudo_dir: Path) -> dict[str, float]:
    """The share of a student's pooled loss pixels that are GT: per epoch, labeled images × GT
    pixels each against unlabeled images × pseudo-label pixels each."""
    from mde.format import Manifest
    from mde.format.pseudo import read_pseudo

    n_lab = Manifest.read(data / "labeled").total_rows()
    n_unl = Manifest.read(data / "unlabeled").total_rows()
    gt_px = _valid_pixels_per_image(data / "labeled")
    labels = read_pseudo(pseudo_dir)
    ps_px = float(np.mean([int((v > 0).sum()) for v in labels.values()])) if labels else 0.0
    gt_total, ps_total = n_lab * gt_px, n_unl * ps_px
    return {"labeled_images": n_lab, "unlabeled_images": n_unl, "gt_pixels_per_image": gt_px,
            "pseudo_pixels_per_image": ps_px,
            "gt_share_of_loss_pixels": gt_total / (gt_total + ps_total) if gt_total + ps_total else 0.0,
            "gt_share_of_images": n_lab / (n_lab + n_unl) if n_lab + n_unl else 0.0}
