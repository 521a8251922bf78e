"""The campaign's world and commands (tools/chaos.py): the synthetic world built once, the size
presets, and the command line of each stage."""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Preset:
    drives: int
    frames: int
    image_size: tuple[int, int]
    shard_rows: int  # prepare-kitti rows per shard
    epochs: int
    steps_per_epoch: int
    checkpoint_every: int
    pseudo_shard_rows: int


PRESETS = {
    # ~13 minutes for 20 kills on a busy 2-core machine (iterate is ~50 s of it per kill).
    "tiny": Preset(drives=6, frames=6, image_size=(32, 64), shard_rows=4, epochs=2, steps_per_epoch=4,
                   checkpoint_every=2, pseudo_shard_rows=8),
    # For the test: the smallest world that still has labeled, unlabeled, val and test drives.
    "micro": Preset(drives=4, frames=4, image_size=(32, 64), shard_rows=2, epochs=2, steps_per_epoch=1,
                    checkpoint_every=1, pseudo_shard_rows=4),
}


def build_world(work: Path, p: Preset, seed: int) -> dict[str, Path]:
    """The synthetic KITTI world and the split files prepare-kitti reads (as ``mde demo``: labeled
    and val drives keep only frames with annotated GT; the last unlabeled drive is val)."""
    from mde.format import write_lines_atomic
    from mde.synthetic import make_synthetic

    world = work / "world"
    info = make_synthetic(world / "kitti", drives=p.drives, frames=p.frames, seed=seed, annotated=True, progress=False)
    date = info.date
    labeled = [f"{date}/{d}" for d in info.labeled_drives]
    others = [f"{date}/{d}" for d in info.train_drives if d not in info.labeled_drives]
    val = others[-1:] if len(others) >= 2 else []
    lines = []
    for d in info.train_drives:
        dd = f"{date}/{d}"
        keep = info.annotated_frames.get(d, []) if dd in labeled or dd in val else info.frames[d]
        lines += [f"{dd} {f:010d} l" for f in keep]
    splits = world / "splits"
    write_lines_atomic(splits / "train.txt", lines)
    write_lines_atomic(splits / "labeled_drives.txt", labeled)
    write_lines_atomic(splits / "val_drives.txt", val)
    return {"raw": world / "kitti", "annotated": world / "kitti" / "data_depth_annotated",
            "train": splits / "train.txt", "test": Path(info.split_files["test"]),
            "labeled": splits / "labeled_drives.txt", "val": splits / "val_drives.txt"}


def config_sets(p: Preset) -> list[str]:
    sets = [
        "data.input_size=null", "data.val_limit=4",
        f"train.epochs={p.epochs}", f"train.steps_per_epoch={p.steps_per_epoch}",
        f"train.checkpoint_every={p.checkpoint_every}", "train.log_every=1",
        f"iterate.student.train.epochs={p.epochs}", f"iterate.student.train.steps_per_epoch={p.steps_per_epoch}",
        "pseudo.batch_size=4", f"pseudo.shard_rows={p.pseudo_shard_rows}", "iterate.eval_protocols=[garg]",
    ]
    return sum((["--set", s] for s in sets), [])


def command(stage: str, out: Path, work: Path, world: dict[str, Path], p: Preset) -> list[str]:
    mde = [sys.executable, "-m", "mde.cli", "-q"]
    data = work / "ref" / "prepare-kitti"
    if stage == "prepare-kitti":
        h, w = p.image_size
        return mde + ["prepare-kitti", "--raw", str(world["raw"]), "--annotated", str(world["annotated"]),
                      "--train-split", str(world["train"]), "--test-split", str(world["test"]),
                      "--labeled-drives", str(world["labeled"]), "--val-drives", str(world["val"]),
                      "--image-size", f"{h}x{w}", "--test-gt", "annotated", "--shard-rows", str(p.shard_rows),
                      "--workers", "1", "--no-progress", "--out", str(out)]
    common = ["--config", "tiny", "--no-progress", *config_sets(p)]
    if stage == "train":
        return mde + ["train", "--data", str(data), "--out", str(out), "--resume", *common]
    if stage == "pseudo-label":
        teacher = work / "ref" / "train" / "checkpoint.safetensors"
        return mde + ["pseudo-label", "--teacher", str(teacher), "--data", str(data), "--out", str(out), *common]
    if stage == "iterate":
        return mde + ["iterate", "--data", str(data), "--out", str(out), "--generations", "2", *common]
    raise ValueError(stage)


def child_env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + (os.pathsep + e["PYTHONPATH"] if e.get("PYTHONPATH") else "")
    e["SOURCE_DATE_EPOCH"] = "1700000000"  # the pseudo-label shards' "time" field
    e["PYTHONWARNINGS"] = "ignore"
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        e.setdefault(k, "1")
    return e
