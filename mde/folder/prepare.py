"""``mde prepare-folder``: a generic dataset folder (docs/datasets.md) → the same labeled /
unlabeled / val / test shards, manifests, integrity and resume as ``mde prepare-kitti``.

Python reads the layout, checks every file's header and plans the splits (mde.folder.layout,
checks, plan); the shards are written by the shared writer (mde.format.splitwriter) with the
Rust core doing the per-frame work: the same PNG decode, lidar projection (camera z, nearest
point per pixel), resize and packing as for KITTI frames (``mde._native.FolderPrepareWriter``).

Each split's manifest records its sequences' calibration, and ``baselines`` (metres per
sequence), which is where the stereo and hybrid objectives read a folder dataset's baseline
(:func:`mde.scoring.stereo_depth.split_baselines`).
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Any

from mde.errors import InputError, MissingInputError
from mde.folder import checks
from mde.folder.config import SECTION, FolderPrepareConfig
from mde.folder.layout import Sequence, scan_root
from mde.folder.plan import DEPTH_PNG, LIDAR, FolderPlan, RowSource, plan_folder
from mde.format import PREPARE_STATE
from mde.format.provenance import ManifestMeta
from mde.format.splitwriter import PlannedSplit, check_resume, frames_per_call, write_splits
from mde.runlock import hold

# FolderPrepareConfig lives in mde.folder.config (the CLI's --print-config needs no more); it is
# re-exported here, where callers of prepare_folder import it.
__all__ = ["FolderPrepareConfig", "prepare_folder", "LAYOUT"]

log = logging.getLogger(__name__)

LAYOUT = "folder-v1"


def prepare_folder(cfg: FolderPrepareConfig) -> dict[str, Any]:
    """Run (or resume) the preparation; returns a summary. Holds ``OUT/.mde.lock`` throughout."""
    with hold(Path(cfg.out), "mde prepare-folder"):
        return _prepare(cfg)


def _check_options(cfg: FolderPrepareConfig) -> None:
    # What the types leave open (gt, compression and each side's letter are checked by the config).
    if cfg.shard_rows < 1 or cfg.batch_rows < 1:
        raise InputError(f"--shard-rows ({SECTION}.shard_rows) and {SECTION}.batch_rows must be positive, got "
                         f"{cfg.shard_rows} and {cfg.batch_rows}")
    if cfg.compression_level is not None and (cfg.compression != "zstd" or not 1 <= cfg.compression_level <= 22):
        raise InputError(f"--compression-level ({SECTION}.compression_level) {cfg.compression_level}: only zstd "
                         "takes a level, from 1 to 22")
    if "l" not in cfg.sides:
        raise InputError(f"{SECTION}.sides (--cameras) must be [l] or [l, r], got {list(cfg.sides)}")


def _check_files(plan: FolderPlan, seqs: dict[str, Sequence]) -> None:
    """Headers of every planned file, before anything is written (mde.folder.checks)."""
    seen: set[str] = set()
    for row in plan.rows.values():
        calib = seqs[row.frame.sequence].calib
        want = (calib.height, calib.width)
        if row.image not in seen:
            checks.check_image(Path(row.image), want, calib.path)
            seen.add(row.image)
        if row.label is not None and row.label[1] not in seen:
            kind, path = row.label
            if kind == DEPTH_PNG:
                checks.check_depth_png(Path(path), want)
            else:
                checks.check_scan(Path(path))
            seen.add(path)


def _frame(row: RowSource, key: str, seq: Sequence) -> Any:
    from mde import _native

    c = seq.calib
    kind, path = row.label if row.label is not None else ("", None)
    return _native.FolderFrame(
        key, seq.name, row.frame.frame, row.side, row.image, size=(c.height, c.width), intrinsics=c.intrinsics,
        calib=str(c.path), depth_png=path if kind == DEPTH_PNG else None, lidar=path if kind == LIDAR else None,
        lidar_to_camera=list(c.lidar_to_camera(row.side) or ()) if kind == LIDAR else None)


class _Shard:
    """A folder shard writer fed by key, as the shared writer feeds prepare-kitti's."""

    def __init__(self, writer: Any, plan: FolderPlan, seqs: dict[str, Sequence]) -> None:
        self.writer, self.plan, self.seqs = writer, plan, seqs

    def add(self, keys: list[str]) -> list[str]:
        rows = self.plan.rows
        return list(self.writer.add([_frame(rows[k], k, self.seqs[rows[k].frame.sequence]) for k in keys]))

    def finish(self) -> int:
        return int(self.writer.finish())

    def abort(self) -> None:
        self.writer.abort()


def _sequence_info(seqs: list[Sequence]) -> dict[str, Any]:
    return {s.name: {"frames": len(s.frames), "numbered_by": s.numbered_by, "calib": s.calib.as_json(),
                     "calib_sha256": hashlib.sha256(s.calib.path.read_bytes()).hexdigest()} for s in seqs}


def _prepare(cfg: FolderPrepareConfig) -> dict[str, Any]:
    from mde import _native

    if not cfg.root.is_dir():  # a file there is bad input (2), nothing there missing input (3)
        cls = InputError if cfg.root.exists() else MissingInputError
        raise cls(f"{cfg.root}: not a directory (the dataset folder, docs/datasets.md)")
    _check_options(cfg)
    seqs = scan_root(cfg.root)
    by_name = {s.name: s for s in seqs}
    plan = plan_folder(seqs, image_size=cfg.image_size, labeled_ratio=cfg.labeled_ratio, seed=cfg.seed,
                       partition=cfg.partition, labeled=cfg.labeled_sequences, val=cfg.val_sequences,
                       test=cfg.test_sequences, test_fraction=cfg.test_fraction, gt=cfg.gt, with_val=cfg.val,
                       sides=cfg.sides, allow_overlap=cfg.allow_overlap)
    names = [p.name for p in plan.splits]
    if "labeled" not in names:
        raise InputError(f"{cfg.root}: no frame has GT (depth/ or lidar/ with T_cam_lidar; --gt {cfg.gt}), so "
                         "nothing can be labeled")
    if "test" not in names:
        log.warning(f"warning: {cfg.root}: no test split (pass --test-sequences, or give a sequence with GT to test)")
    _check_files(plan, by_name)
    for p in plan.splits:  # a changed calibration changes the rows: their shards are rebuilt
        used = sorted({plan.rows[k].frame.sequence for k in p.keys})
        p.inputs_sha256 = hashlib.sha256(json.dumps({n: by_name[n].calib.as_json() for n in used},
                                                    sort_keys=True).encode()).hexdigest()
    opts = cfg.fingerprint_options()
    check_resume(cfg.out, cfg.out / PREPARE_STATE, opts)
    info = {"layout": LAYOUT, "root": str(cfg.root), **plan.info, "sequences": _sequence_info(seqs)}

    def manifest_meta(p: PlannedSplit) -> ManifestMeta:
        used = sorted({plan.rows[k].frame.sequence for k in p.keys})
        return ManifestMeta.folder_source(
            source_root=str(cfg.root),
            layout=LAYOUT,
            options=opts,
            sequences=used,
            baselines={n: b for n in used if (b := by_name[n].calib.baseline) is not None},
            calibration={n: by_name[n].calib.as_json() for n in used},
            depth_rows=plan.info["depth_rows"].get(p.name, {}),  # type: ignore[attr-defined]
            depth_precedence="depth/ over lidar/ where both exist" if cfg.gt == "auto" else f"--gt {cfg.gt}",
        )

    def open_shard(p: PlannedSplit, path: Path, metadata: dict[str, str]) -> _Shard:
        w = _native.FolderPrepareWriter(
            str(path), depth=p.depth != "none", size=p.size, image_filter=cfg.image_filter,
            depth_resize=cfg.depth_resize, compression=cfg.compression, compression_level=cfg.compression_level,
            metadata=metadata, workers=cfg.workers, batch_rows=cfg.batch_rows)
        return _Shard(w, plan, by_name)

    frames_tsv = ["sequence\tframe\tstem"] + [f"{s.name}\t{f.frame}\t{f.stem}" for s in seqs for f in s.frames]
    return write_splits(
        cfg.out, plan.splits, state={"options": opts, **info}, manifest_meta=manifest_meta, open_shard=open_shard,
        compression=cfg.compression, shard_rows=cfg.shard_rows, step=frames_per_call(cfg.batch_rows, cfg.workers),
        progress=cfg.progress, desc="prepare-folder", extra_lists={"lists/frames.tsv": frames_tsv})
