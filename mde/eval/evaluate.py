"""Score predictions against a prepared test split under one or more protocols (SPEC §3).

Per test row with GT: get the prediction (from a :class:`~mde.predictor.Predictor` or a
:class:`~mde.eval.predictions.PredictionStore`), resize it bilinearly to the GT's grid (values
unchanged), and score every requested protocol's crop box on that one prediction (the per-image
scorer is :mod:`mde.scoring.score`, which training's validation shares). Rows whose
``depth`` is NULL are reported (count + keys) and excluded; rows with no valid GT pixel inside a
protocol's box are reported per protocol and excluded from that protocol. Nothing is zero-filled.
Frames of the test list that a split leaves out for lack of its GT (``test-annotated``'s
``missing_gt_keys``) are reported with the NULL ones.

:func:`evaluate_gt_variants` scores every GT variant a dataset holds (the improved GT in
``test-annotated``, raw LiDAR in ``test``), one :class:`EvalResult` per variant.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mde.errors import InputError
from mde.scoring.metrics import MAX_DEPTH, MIN_DEPTH
from mde.scoring.score import ProtocolResult, Scorer, expand_protocols
from mde.scoring.testset import TestSetInfo, gt_variant_splits, iter_test_rows, read_test_info

__all__ = ["EvalResult", "evaluate", "evaluate_gt_variants", "describe_source"]


@dataclass
class EvalResult:
    """All protocols for one model (checkpoint or prediction set)."""

    model: str
    train_data: str
    generation: int | None
    source: str  # "checkpoint" | "predictions" | "callable"
    source_path: str | None
    checkpoint_sha256: str | None
    data_dir: str
    split: str
    gt_variant: str
    n_rows: int  # frames of the test list: rows of the split plus those it leaves out for lack of GT
    excluded_null: list[str]  # frames without GT of this kind (NULL rows and left-out frames)
    protocols: dict[str, ProtocolResult]

    def to_dict(self) -> dict[str, Any]:
        return {
            "model": self.model,
            "train_data": self.train_data,
            "generation": self.generation,
            "source": self.source,
            "source_path": self.source_path,
            "checkpoint_sha256": self.checkpoint_sha256,
            "data_dir": self.data_dir,
            "split": self.split,
            "gt_variant": self.gt_variant,
            "n_rows": self.n_rows,
            "n_excluded_null": len(self.excluded_null),
            "excluded_null": list(self.excluded_null),
            "protocols": {k: v.to_dict() for k, v in self.protocols.items()},
        }


Source = Any  # Predictor | PredictionStore | Callable[[list[dict]], list[np.ndarray]]


def describe_source(source: Source) -> tuple[str, str, int | None, str, str | None, str | None, bool]:
    """(name, train_data, generation, kind, path, sha256, flip) of a prediction source."""
    from mde.eval.predictions import NpzPredictions, PngPredictions

    if isinstance(source, (NpzPredictions, PngPredictions)):
        return (source.source.stem or str(source.source), "", None, "predictions",
                str(source.source), None, False)
    if hasattr(source, "predict_batch"):
        ck = getattr(source, "checkpoint", None)
        return (source.name, getattr(source, "train_data", ""), getattr(source, "generation", None),
                "checkpoint" if ck else "model", str(ck) if ck else None,
                getattr(source, "checkpoint_sha256", None), bool(getattr(source, "flip", False)))
    return (getattr(source, "__name__", "callable"), "", None, "callable", None, None, False)


def evaluate(
    source: Source,
    data_dir: str | Path,
    *,
    protocols: Iterable[str] | str = ("garg",),
    median_scaling: bool = False,
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
    split: str = "test",
    batch_size: int = 4,
    keep_per_image: bool = False,
    name: str | None = None,
    train_data: str | None = None,
    progress: bool = False,
    limit: int | None = None,
    baseline: float | None = None,
) -> EvalResult:
    """Evaluate one prediction source on ``data_dir/<split>``.

    ``source`` is a Predictor (its ``flip`` setting applies), a PredictionStore (``--predictions``),
    or a callable mapping a list of row dicts to a list of depth maps. ``limit`` scores only the
    first N rows that have GT (smoke tests). A disparity model's prediction becomes depth
    ``(fx/W)·B/d`` on the GT grid (:mod:`mde.scoring.stereo_depth`), with ``baseline`` or, if it
    is None, the baseline of each row's date from the raw calibration.
    """
    protocols = expand_protocols(protocols)
    info: TestSetInfo = read_test_info(data_dir, split)
    label, tdata, generation, kind, path, sha, flip = describe_source(source)
    scorer = Scorer(protocols, median_scaling=median_scaling, min_depth=min_depth,
                     max_depth=max_depth, keep_per_image=keep_per_image)
    needs_images = kind in ("checkpoint", "model", "callable")
    if kind == "predictions":
        def predict(rows: list[dict[str, Any]]) -> list[np.ndarray]:
            return [source.get(r["key"]) for r in rows]
    elif hasattr(source, "predict_batch") and getattr(source, "kind", "depth") == "disparity":
        from mde.scoring.stereo_depth import depth_predictor

        to_depth = depth_predictor(source, info.split_dir, baseline)

        def predict(rows: list[dict[str, Any]]) -> list[np.ndarray]:
            return to_depth(rows)
    elif hasattr(source, "predict_batch"):
        def predict(rows: list[dict[str, Any]]) -> list[np.ndarray]:
            return list(source.predict_batch([r["image"] for r in rows]))
    elif callable(source):
        predict = source
    else:
        raise TypeError(f"cannot evaluate a {type(source).__name__}")

    excluded_null: list[str] = list(info.missing_gt_keys)
    missing: list[str] = []
    n_rows = len(info.missing_gt_keys)
    n_scored = 0
    warned = False
    pending: list[dict[str, Any]] = []

    def flush() -> None:
        if not pending:
            return
        preds = predict(pending)
        if len(preds) != len(pending):
            raise RuntimeError(f"source returned {len(preds)} predictions for {len(pending)} rows")
        for row, pred in zip(pending, preds):
            scorer.add(row["key"], pred, row["depth"])
        pending.clear()

    rows: Iterable[dict[str, Any]] = iter_test_rows(data_dir, split, with_images=needs_images)
    if progress:
        from tqdm import tqdm

        rows = tqdm(rows, total=info.rows, desc=f"evaluate {label}", unit="img")
    for row in rows:
        n_rows += 1
        key = row["key"]
        if row["depth"] is None:
            excluded_null.append(key)
            continue
        if limit is not None and n_scored >= limit:
            continue
        if kind == "predictions" and key not in source:
            missing.append(key)
            continue
        nh, nw = row.get("native_height"), row.get("native_width")
        if not warned and nh is not None and (nh, nw) != row["depth"].shape:
            warnings.warn(
                f"{row['shard']}: GT is stored at {row['depth'].shape}, not the native "
                f"{nh}x{nw}; scoring on the stored grid (crop boxes computed for that size)",
                stacklevel=2,
            )
            warned = True
        n_scored += 1
        pending.append(row)
        if len(pending) >= max(1, batch_size):
            flush()
    flush()
    if missing:
        shown = ", ".join(repr(k) for k in missing[:5])
        raise InputError(
            f"{path}: no prediction for {len(missing)} test key(s) with GT, e.g. {shown}"
        )
    if n_scored == 0:
        raise InputError(f"{info.split_dir}: no row has GT depth ({len(excluded_null)} without GT)")
    return EvalResult(
        model=name or label,
        train_data=tdata if train_data is None else train_data,
        generation=generation,
        source=kind,
        source_path=path,
        checkpoint_sha256=sha,
        data_dir=str(info.split_dir),
        split=info.split,
        gt_variant=info.depth_source,
        n_rows=n_rows,
        excluded_null=excluded_null,
        protocols=scorer.results(info.depth_source, flip),
    )


def evaluate_gt_variants(
    source: Source,
    data_dir: str | Path,
    *,
    split: str = "test",
    gt: str = "all",
    **kwargs: Any,
) -> list[EvalResult]:
    """:func:`evaluate` on every GT variant of ``split`` in ``data_dir``
    (:func:`mde.scoring.testset.gt_variant_splits`): ``test-annotated`` (improved GT) and ``test``
    (raw LiDAR) when both exist, in that order; ``gt`` = ``raw`` or ``annotated`` keeps one.
    A dataset with a single test GT gives one result. Other keyword arguments go to
    :func:`evaluate`; the model runs once per variant."""
    infos = gt_variant_splits(data_dir, split, gt)
    return [evaluate(source, info.split_dir.parent, split=info.split_dir.name, **kwargs) for info in infos]
