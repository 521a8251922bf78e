"""A study's models against the synthetic world's exact depth over the whole test frame.

The KITTI protocols score where lidar reaches (both test GTs, Garg or Eigen crop); a world
renders every pixel's depth, so each model is also scored over the full frame of the test
drives (0 < exact ≤ 80 m, no crop, no median scaling), the rows above the lidar included: the
part of the frame where lidar-only supervision is blind and stereo supervision is not. Scores
are cached next to each checkpoint, keyed by its sha256, so a report rerun scores nothing twice.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from mde.format import read_json_or_empty, sha256_file, write_json_atomic
from mde.study.pseudo_quality import CAP, exact_depth

__all__ = ["exact_test_metrics", "EXACT_CAPTION", "CACHE"]

CACHE = "exact_test.json"
EXACT_CAPTION = ("GT `exact` (the synthetic world's rendered depth of the test drives' left frames) · protocol "
                 "`full frame` (every pixel with 0 < d ≤ 80 m, no crop, no median scaling)")


def exact_test_metrics(checkpoint: Path, test_dir: Path, world: Path, batch: int = 8) -> dict[str, float] | None:
    """Eigen metrics of ``checkpoint`` on the rows of ``test_dir`` against the exact depth (None
    when the world has no dense depth for them)."""
    from mde.format import iter_rows
    from mde.predictor import load_predictor
    from mde.scoring.score import score_frames

    cache = Path(checkpoint).parent / CACHE
    sha = sha256_file(checkpoint)
    got = read_json_or_empty(cache)
    if got.get("checkpoint_sha256") == sha and got.get("test_dir") == str(test_dir):
        return got.get("metrics")
    predictor = load_predictor(checkpoint)
    frames: list[tuple[str, np.ndarray, np.ndarray]] = []
    pending: list[tuple[str, np.ndarray, np.ndarray]] = []

    def flush() -> None:
        preds = predictor.predict_batch([img for _, img, _ in pending])
        frames.extend((k, p, gt) for (k, _, gt), p in zip(pending, preds))
        pending.clear()

    for row in iter_rows(test_dir, columns=["key", "image", "height", "width"]):
        img = np.asarray(row["image"])
        exact = exact_depth(world, str(row["key"]), img.shape[:2])
        if exact is None:
            continue
        pending.append((str(row["key"]), img, np.where(exact <= CAP, exact, 0.0).astype(np.float32)))
        if len(pending) == batch:
            flush()
    if pending:
        flush()
    metrics = None
    if frames:
        res = score_frames(frames, protocols=("none",), gt_variant="exact")["none"]
        metrics = {k: float(v) for k, v in res.metrics.items()}
        metrics["n_images"] = float(res.n_images)
    write_json_atomic(cache, {"checkpoint_sha256": sha, "test_dir": str(test_dir), "metrics": metrics})
    return json.loads(json.dumps(metrics)) if metrics is not None else None


def collect_exact(runs: list[Any], data: Path, world: Path) -> dict[str, Any] | None:
    """The exact-depth table in the shape of :func:`mde.study.report.collect`'s tables."""
    test = Path(data) / "test"
    if not (test / "manifest.json").is_file():
        return None
    models: dict[str, dict[int, dict[str, float]]] = {}
    for r in runs:
        for g in range(len(r.keys)):
            ck = r.run_dir / f"gen{g}" / "checkpoint.safetensors"
            if ck.is_file():
                m = exact_test_metrics(ck, test, world)
                if m is not None:
                    models.setdefault(f"{r.variant}/gen{g}", {})[r.seed] = m
    if not models:
        return None
    return {"protocol": "full frame", "gt_variant": "exact", "averaging": "per-image mean",
            "caption": EXACT_CAPTION, "models": models, "n_images": None}
