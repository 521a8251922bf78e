"""``mde demo``: synthetic KITTI world → prepared shards → 2 generations of iterate, on CPU.

Writes under OUT (default ``./mde-demo``)::

    OUT/world/   the synthetic KITTI-format world (mde.synthetic.make_synthetic)
    OUT/splits/  the train list used (labeled/val drives: frames with annotated GT only)
    OUT/data/    prepared shards: labeled (a few drives), val (one drive), unlabeled (the other
                 train drives), test (unseen drives, raw lidar GT at native resolution) and
                 test-annotated (the same drives' frames with annotated GT)
    OUT/run/     the iterate run: gen0 (teacher), gen1, gen2 (students), results.md, plots/

Every stage resumes, so rerunning the command after an interruption continues where it
stopped. The table proves only that the loop runs and the numbers are sane: at this size the
seed-to-seed spread is as large as any teacher/student difference.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from mde.format import write_lines_atomic

log = logging.getLogger(__name__)

__all__ = ["DEMO_PRESETS", "DemoPreset", "make_dataset", "run_demo", "DEMO_NOTE"]


@dataclass(frozen=True)
class DemoPreset:
    drives: int
    frames: int
    image_size: tuple[int, int]
    config: str  # a mde.train.config preset name
    labeled_drives: int | None = None  # None = the synthetic world's own choice (~1/3 of train)
    sides: tuple[Literal["l", "r"], ...] = ("l", "r")  # cameras of the train splits (the test split keeps its list's)


# The default is laid out as the thesis's data (issue 12): 2 labeled drives (16 frames with GT),
# 1 val drive, 10 unlabeled drives (100 frames, 1 : 6.25), 4 unseen test drives, the left camera
# of the train drives; the thesis's budget rule (every model 8 epochs over its own set).
DEMO_PRESETS = {
    "tiny": DemoPreset(drives=17, frames=10, image_size=(64, 128), config="demo", labeled_drives=2, sides=("l",)),
    "small": DemoPreset(drives=17, frames=10, image_size=(128, 256), config="small", labeled_drives=2, sides=("l",)),
}

DEMO_NOTE = (
    "**Read this table as a smoke test, not as evidence.** It shows that the loop runs end to end "
    "(teacher → pseudo-labels → students from scratch → evaluation) and that the numbers are sane "
    "(errors well below a constant guess, δ1 far above 0). It is one seed of a B0 at 64×128 trained "
    "for a few hundred CPU steps on a tiny synthetic world: the seed-to-seed spread is as large as "
    "the differences shown, and the students take ~7× the teacher's steps (the thesis's budget rule), "
    "so a better student here need not be the pseudo-labels' doing. `mde study --config cpu-study` "
    "runs the seeded comparison with the equal-budget control."
)


def make_dataset(out: Path, *, drives: int, frames: int, image_size: tuple[int, int], seed: int = 0,
                 progress: bool = False, shard_rows: int = 64, labeled_drives: int | None = None,
                 val_drives: int = 1, sides: tuple[Literal["l", "r"], ...] = ("l", "r"), partition: str = "drive",
                 layout: str = "kitti", workers: int | None = None) -> Path:
    """Synthetic world + prepared dataset under ``out`` (resumable); returns the data dir.

    ``layout`` ``kitti`` renders the world in KITTI's raw layout and runs prepare-kitti (test GT
    both ways: ``test`` raw lidar, ``test-annotated``); ``folder`` renders the same world in the
    generic folder layout and runs prepare-folder (``--gt depth``, the annotated GT: ``test`` holds
    the test drives' frames that have it, the others are listed as missing GT).

    The world's last quarter of drives is the test split (seen by no model). ``partition``:

    * ``drive`` (the CPU studies' layout, as users meet the method on their own data): of the
      train drives the first ``labeled_drives`` are labeled (default: the world's choice, ~1/3),
      the last ``val_drives`` of the others val, the rest unlabeled, so unlabeled frames never
      come from a labeled drive. Labeled and val drives keep only frames with annotated GT (the
      first and last frame of a synthetic drive have none, as in KITTI).
    * ``frame`` (the thesis's layout, prepare-kitti's default): the train drives' frames with
      annotated GT are partitioned by frame, seeded, 1 : 1 : 6 into labeled, val and unlabeled,
      so labeled and unlabeled frames come from the same drives (``labeled_drives`` and
      ``val_drives`` do not apply).
    """
    from mde.errors import InputError
    from mde.kitti.prepare import PrepareConfig, prepare
    from mde.synthetic import make_synthetic

    out = Path(out)
    if layout not in ("kitti", "folder"):
        raise InputError(f"layout must be kitti or folder, got {layout!r}")
    world = out / "world"
    from mde.cpus import default_workers

    info = make_synthetic(world, drives=drives, frames=frames, seed=seed, annotated=True, progress=progress,
                          layout=layout, workers=default_workers() if workers is None else workers)
    date = info.date
    if partition not in ("drive", "frame"):
        raise InputError(f"partition must be drive or frame, got {partition!r}")
    n_lab = len(info.labeled_drives) if labeled_drives is None else int(labeled_drives)
    if not 1 <= n_lab <= len(info.train_drives) - 1:
        raise InputError(f"labeled_drives {n_lab}: the world has {len(info.train_drives)} train drives "
                         "(at least one must stay unlabeled)")
    if layout == "folder":
        return _prepare_folder_world(out, info, n_lab=n_lab, val_drives=val_drives, partition=partition,
                                     image_size=image_size, shard_rows=shard_rows, progress=progress, sides=sides)
    labeled = [f"{date}/{d}" for d in info.train_drives[:n_lab]]
    others = [f"{date}/{d}" for d in info.train_drives[n_lab:]]
    val = others[-val_drives:] if val_drives > 0 and len(others) > val_drives else []
    lines = []
    for d in info.train_drives:
        dd = f"{date}/{d}"
        annotated_only = partition == "frame" or dd in labeled or dd in val
        keep = info.annotated_frames.get(d, []) if annotated_only else info.frames[d]
        lines += [f"{dd} {f:010d} l" for f in keep]
    if partition == "frame":
        labeled, val = [], []
    write_lines_atomic(out / "splits" / "train.txt", lines)
    cfg = PrepareConfig(
        raw=world, out=out / "data", annotated=world / "data_depth_annotated",
        train_split=str(out / "splits" / "train.txt"), test_split=str(info.split_files["test"]),
        image_size=(int(image_size[0]), int(image_size[1])), labeled_drives=labeled or None, val_drives=val or None,
        test_gt="both",
        shard_rows=shard_rows, progress=progress, workers=2, sides=tuple(sides),
    )
    prepare(cfg)
    return out / "data"


def _prepare_folder_world(out: Path, info: Any, *, n_lab: int, val_drives: int, partition: str,
                          image_size: tuple[int, int], shard_rows: int, progress: bool,
                          sides: tuple[Literal["l", "r"], ...]) -> Path:
    """:func:`make_dataset`'s split of a folder-layout world, by ``mde prepare-folder``: the same
    labeled / val / test drives (drive partition) or the seeded frame partition of the train drives."""
    from mde.folder.prepare import FolderPrepareConfig, prepare_folder

    labeled = info.train_drives[:n_lab]
    others = info.train_drives[n_lab:]
    val = others[-val_drives:] if val_drives > 0 and len(others) > val_drives else []
    by_drive = partition == "drive"
    prepare_folder(FolderPrepareConfig(
        root=info.root, out=out / "data", image_size=(int(image_size[0]), int(image_size[1])),
        partition="frame", labeled_sequences=labeled if by_drive else None,
        val_sequences=(val or None) if by_drive else None, test_sequences=list(info.test_drives), gt="depth",
        shard_rows=shard_rows, progress=progress, workers=2, sides=tuple(sides)))
    return out / "data"


def run_demo(out: Path = Path("mde-demo"), *, seed: int = 0, preset: str = "tiny", device: str = "auto",
             progress: bool = True, generations: int = 2, layout: str = "kitti") -> dict[str, Any]:
    from mde.loop.iterate import IterateJob, iterate
    from mde.train.config import load_config

    if preset not in DEMO_PRESETS:
        from mde.errors import InputError

        raise InputError(f"--preset must be one of {', '.join(DEMO_PRESETS)}, got {preset!r}")
    p = DEMO_PRESETS[preset]
    out = Path(out)
    t0 = time.perf_counter()
    log.info(f"[demo] 1/3 synthetic world + prepared shards in {out} ({p.drives} drives × {p.frames} frames, "
             f"{p.image_size[0]}x{p.image_size[1]})")
    data = make_dataset(out, drives=p.drives, frames=p.frames, image_size=p.image_size, seed=seed,
                        progress=progress, labeled_drives=p.labeled_drives, sides=p.sides, layout=layout)
    t1 = time.perf_counter()
    cfg = load_config(p.config, [f"train.seed={seed}"])
    log.info(f"[demo] 2/3 iterate: teacher + {generations} students ({cfg.model.name}, preset {p.config}) "
             f"[data ready in {t1 - t0:.0f} s]")
    summary = iterate(IterateJob(config=cfg, data=data, out=out / "run", generations=generations,
                                 device=device, progress=progress, note=DEMO_NOTE))
    summary["seconds"] = time.perf_counter() - t0
    summary["data_seconds"] = t1 - t0
    return summary
