"""``mde prepare-kitti``: KITTI raw drives → labeled / unlabeled / val / test Arrow shards.

The test frames are kept once per test GT (``--test-gt``; both when ``--annotated`` is given):
``test/`` holds raw LiDAR (x_velo) for every frame of the test list (697 Eigen frames) and
``test-annotated/`` the improved GT for the frames that have it (652); its manifest lists the
others as ``missing_gt_keys``. Both are ordinary prepared splits at native resolution.

Python plans (splits, partition, shard boundaries, manifests, resume); the Rust core does the
per-frame work (decode, project, resize, encode) in parallel with the GIL released.
Each shard is finished under a temporary name and renamed; the split's manifest is rewritten
atomically after every shard, so a killed run resumes at the first shard not in the manifest.
"""

from __future__ import annotations

import json
import logging
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal

from mde.errors import InputError, MissingInputError
from mde.format import PREPARE_STATE
from mde.format.provenance import ManifestMeta
from mde.format.splitwriter import PlannedSplit, check_resume, frames_per_call
from mde.kitti.config import PrepareConfig, resolve_test_gt
from mde.kitti.splits import SplitList, parse_ratio, partition_frames, resolve_split, subset_frames
from mde.runlock import hold

log = logging.getLogger(__name__)


__all__ = ["PrepareConfig", "prepare", "plan", "find_missing", "resolve_test_gt", "TEST_GT_SPLITS"]

DepthName = Literal["none", "camera_z", "velo_x", "annotated"]

SplitPlan = PlannedSplit  # the shared planned-split record (mde.format.splitwriter)


# Test GT kind → (split directory, depth source). Published practice: the raw Eigen test GT is the
# lidar forward distance x_velo; training GT uses camera z.
TEST_GT_SPLITS: dict[str, tuple[str, DepthName]] = {"raw": ("test", "velo_x"), "annotated": ("test-annotated", "annotated")}


def _test_gt_kinds(cfg: PrepareConfig) -> list[str]:
    test_gt = resolve_test_gt(cfg)  # the config's type holds it to auto, both, raw or annotated
    return ["raw", "annotated"] if test_gt == "both" else [test_gt]


def _depth_names(cfg: PrepareConfig) -> tuple[DepthName, list[str]]:
    """(training depth source, test GT kinds)."""
    train_gt = cfg.train_gt
    if train_gt == "auto":
        train_gt = "annotated" if cfg.annotated else "raw"
    tests = _test_gt_kinds(cfg)
    if "annotated" in [train_gt, *tests] and cfg.annotated is None:
        raise InputError("annotated GT requested (--train-gt/--test-gt annotated or both) but no --annotated ROOT given")
    train: DepthName = "annotated" if train_gt == "annotated" else "camera_z"
    return train, tests


def _annotated_file(root: Path, key: str) -> Path | None:
    """The annotated depth PNG of ``key`` (looked up as the Rust core does), or None."""
    drive, frame, side = key.split(" ")
    cam = "image_02" if side == "l" else "image_03"
    rel = Path(drive.split("/")[1]) / "proj_depth" / "groundtruth" / cam / f"{frame}.png"
    for c in (root / "train" / rel, root / "val" / rel, root / rel):
        if c.is_file():
            return c
    return None


def plan(cfg: PrepareConfig) -> tuple[list[SplitPlan], dict[str, Any]]:
    train_list = resolve_split(cfg.train_split)
    train = train_list
    if cfg.subset is not None:
        train = replace(train_list, keys=subset_frames(train_list.keys, cfg.subset, cfg.seed))
    test = resolve_split(cfg.test_split)
    ratio = parse_ratio(cfg.labeled_ratio)
    train_depth, test_kinds = _depth_names(cfg)
    test_drives = {k.split(" ")[0] for k in test.keys}
    overlap = sorted({k.split(" ")[0] for k in train.keys} & test_drives)
    if overlap and not cfg.allow_overlap:
        raise InputError(
            f"train split {train.name} and test split {test.name} share {len(overlap)} drives "
            f"(e.g. {overlap[0]}): test frames would leak into training. Use --allow-overlap to proceed anyway."
        )
    part = partition_frames(
        train.keys,
        ratio=ratio,
        seed=cfg.seed,
        sides=cfg.sides,
        labeled_drives=set(cfg.labeled_drives) if cfg.labeled_drives else None,
        val_drives=set(cfg.val_drives) if cfg.val_drives else None,
    )
    plans = [
        SplitPlan("labeled", part.labeled, train_depth, cfg.image_size),
        SplitPlan("unlabeled", part.unlabeled, "none", cfg.image_size),
    ]
    if cfg.val and part.val:
        plans.append(SplitPlan("val", part.val, train_depth, cfg.image_size))
    # Test GT stays at native resolution: evaluation resizes predictions to it. One split per test
    # GT; the annotated one keeps only the frames that have improved GT (the Rust writer would
    # still store a NULL for one that vanished in between).
    test_keys = list(dict.fromkeys(test.keys))
    for kind in test_kinds:
        name, depth = TEST_GT_SPLITS[kind]
        if kind == "annotated":
            root = Path(cfg.annotated)  # type: ignore[arg-type]
            has = [_annotated_file(root, k) is not None for k in test_keys]
            keys = [k for k, h in zip(test_keys, has) if h]
            plans.append(SplitPlan(name, keys, depth, None, null_ok=True, gt_kind=kind,
                                   missing_gt=[k for k, h in zip(test_keys, has) if not h]))
            if not keys:
                log.warning(f"warning: no test frame of {test.name} has annotated GT under {root}; "
                            f"{name} is not written")
        else:
            plans.append(SplitPlan(name, test_keys, depth, None, gt_kind=kind))
    info = {
        "train_split": {**_split_info(train_list),
                        **({"subset": cfg.subset, "subset_lines": len(train.keys)} if cfg.subset is not None else {})},
        "test_split": _split_info(test),
        "counts": {p.name: len(p.keys) for p in plans},
        "test_gt": {p.name: {"kind": p.gt_kind, "depth_source": p.depth, "rows": len(p.keys),
                             "missing_gt": len(p.missing_gt)} for p in plans if p.gt_kind},
    }
    return [p for p in plans if p.keys], info


def _split_info(s: SplitList) -> dict[str, Any]:
    return {"name": s.name, "path": str(s.path), "sha256": s.sha256, "lines": len(s.keys)}


def _required_files(p: SplitPlan, cfg: PrepareConfig, key: str) -> list[Path]:
    drive, frame, side = key.split(" ")
    cam = "image_02" if side == "l" else "image_03"
    base = cfg.raw / drive
    files = [base / cam / "data" / f"{frame}.png"]
    if p.depth in ("camera_z", "velo_x"):
        files.append(base / "velodyne_points" / "data" / f"{frame}.bin")
    if p.depth == "annotated" and not p.null_ok:
        root = Path(cfg.annotated)  # type: ignore[arg-type]
        if _annotated_file(root, key) is None:
            files.append(root / "train" / drive.split("/")[1] / "proj_depth" / "groundtruth" / cam / f"{frame}.png")
    return [f for f in files if not f.is_file()]


def _check_calibration(cfg: PrepareConfig, plans: list[SplitPlan]) -> None:
    dates = sorted({k.split("/")[0] for p in plans for k in p.keys})
    missing = [
        cfg.raw / d / n
        for d in dates
        for n in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt")
        if not (cfg.raw / d / n).is_file()
    ]
    if missing:
        raise MissingInputError(
            f"{len(missing)} calibration files missing under {cfg.raw}, e.g. {missing[0]}"
        )


def find_missing(cfg: PrepareConfig, plans: list[SplitPlan]) -> dict[str, list[tuple[str, Path]]]:
    out: dict[str, list[tuple[str, Path]]] = {}
    for p in plans:
        miss = [(k, f) for k in p.keys for f in _required_files(p, cfg, k)]
        if miss:
            out[p.name] = miss
    return out


def _adds_annotated_test(changed: list[str], old: dict[str, Any], new: dict[str, Any]) -> bool:
    """Adding the improved-GT test split to a raw-GT dataset: everything else is kept."""
    if changed == ["test_gt"] and old.get("test_gt") == "raw" and new["test_gt"] == "both":
        log.info("adding test-annotated (improved test GT) to a dataset prepared with --test-gt raw")
        return True
    return False


def prepare(cfg: PrepareConfig) -> dict[str, Any]:
    """Run (or resume) the whole preparation; returns a summary dict. Holds ``OUT/.mde.lock``
    throughout (mde.runlock): a second prepare of the same OUT is refused while this one runs."""
    with hold(cfg.out, "mde prepare-kitti"):
        return _prepare(cfg)


def _prepare(cfg: PrepareConfig) -> dict[str, Any]:
    from mde import _native

    if not cfg.raw.is_dir():
        raise MissingInputError(f"--raw {cfg.raw}: not a directory")
    if cfg.annotated is not None and not Path(cfg.annotated).is_dir():
        raise MissingInputError(f"--annotated {cfg.annotated}: not a directory")
    if cfg.shard_rows < 1 or cfg.batch_rows < 1:
        raise InputError("--shard-rows (prepare.shard_rows) and prepare.batch_rows must be positive")
    if cfg.compression_level is not None and (cfg.compression != "zstd" or not 1 <= cfg.compression_level <= 22):
        raise InputError(f"--compression-level (prepare.compression_level) {cfg.compression_level}: only zstd "
                         "takes a level, from 1 to 22")
    plans, info = plan(cfg)
    _check_calibration(cfg, plans)

    opts = cfg.fingerprint_options()
    state_path = cfg.out / PREPARE_STATE
    old_opts = json.loads(state_path.read_text()).get("options", {}) if state_path.is_file() else {}
    if isinstance(old_opts.get("batch_rows"), int) and old_opts["batch_rows"] != cfg.batch_rows:
        # Record batches group rows and change no cell: a dataset resumes with its own (16, the
        # default before 1), so all its shards keep one layout.
        log.info(f"{cfg.out}: resuming with its batch_rows {old_opts['batch_rows']} (not {cfg.batch_rows})")
        cfg = replace(cfg, batch_rows=old_opts["batch_rows"])
        opts = cfg.fingerprint_options()
    check_resume(cfg.out, cfg.out / PREPARE_STATE, opts, _adds_annotated_test)

    missing = find_missing(cfg, plans)
    skipped: dict[str, list[str]] = {}
    if missing:
        n = sum(len(v) for v in missing.values())
        first = [str(f) for v in missing.values() for _, f in v][:5]
        if not cfg.skip_missing:
            raise MissingInputError(
                f"{n} input files are missing ({', '.join(f'{k}: {len(v)}' for k, v in missing.items())}); first: "
                + "; ".join(first)
                + "\nUse --skip-missing to leave those images out and go on."
            )
        for p in plans:
            bad = {k for k, _ in missing.get(p.name, [])}
            if bad:
                skipped[p.name] = sorted(bad)
                p.keys = [k for k in p.keys if k not in bad]
        plans = [p for p in plans if p.keys]
        log.warning(f"warning: skipping {sum(len(v) for v in skipped.values())} images with missing files "
                    f"(listed in {cfg.out / 'missing.txt'}); first: {'; '.join(first)}")

    from mde.format.splitwriter import write_splits

    def open_shard(p: SplitPlan, path: Path, metadata: dict[str, str]) -> Any:
        return _native.PrepareWriter(
            str(path),
            str(cfg.raw),
            p.depth,  # type: ignore[arg-type]  # one of DepthName: the plan made it
            annotated_root=str(cfg.annotated) if cfg.annotated else None,
            size=p.size,
            image_filter=cfg.image_filter,
            depth_resize=cfg.depth_resize,
            missing_depth_is_null=p.null_ok,
            compression=cfg.compression,
            compression_level=cfg.compression_level,
            metadata=metadata,
            workers=cfg.workers,
            batch_rows=cfg.batch_rows,
        )

    summary = write_splits(
        cfg.out, plans,
        state={"options": opts, **info},
        manifest_meta=lambda p: _manifest_meta(cfg, info),
        open_shard=open_shard,
        compression=cfg.compression,
        shard_rows=cfg.shard_rows,
        step=frames_per_call(cfg.batch_rows, cfg.workers),
        progress=cfg.progress,
        desc="prepare-kitti",
        extra_lists={"missing.txt": [f"{s}\t{k}" for s, ks in skipped.items() for k in ks]},
    )
    return {**summary, "skipped": {k: len(v) for k, v in skipped.items()}}


def _manifest_meta(cfg: PrepareConfig, info: dict[str, Any]) -> ManifestMeta:
    return ManifestMeta.kitti_source(
        source_root=str(cfg.raw),
        annotated_root=str(cfg.annotated) if cfg.annotated else None,
        split_lists={"train": info["train_split"], "test": info["test_split"]},
        options=cfg.fingerprint_options(),
    )
