"""Planning a folder dataset's splits: which frames are labeled, unlabeled, val and test, and
where each stored row's image and depth come from.

* A frame is *labelable* when its left image has GT (``depth/`` or ``lidar/``, by ``--gt``);
  other frames can only be unlabeled.
* The test set is whole sequences (``--test-sequences``, or a seeded ``--test-fraction`` of the
  labelable ones): their frames never enter training unless ``--allow-overlap``. It holds the
  left image of every labelable test frame at native size; the others are listed in its
  manifest as ``missing_gt_keys``.
* The rest is partitioned as prepare-kitti does: by frame (seeded, labeled : unlabeled at
  ``--labeled-ratio`` plus a val share the size of one labeled part, mde.kitti.splits'
  ``partition_frames``), by sequence (seeded, the same shares of whole sequences), or by the
  ``--labeled-sequences`` / ``--val-sequences`` lists (entries ``SEQ`` or ``SEQ/STEM``).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from mde.errors import InputError
from mde.folder.config import GtChoice
from mde.folder.layout import FolderFrame, Sequence
from mde.format.splitwriter import PlannedSplit
from mde.kitti.splits import parse_ratio, partition_frames

__all__ = ["RowSource", "FolderPlan", "plan_folder", "parse_entries", "label_of", "DEPTH_PNG", "LIDAR"]

DEPTH_PNG = "depth_png"
LIDAR = "lidar"


@dataclass(frozen=True)
class RowSource:
    """Where one stored row comes from."""

    frame: FolderFrame
    side: str
    image: str
    label: tuple[str, str] | None  # (DEPTH_PNG | LIDAR, file) or None


@dataclass
class FolderPlan:
    splits: list[PlannedSplit]
    rows: dict[str, RowSource]  # key -> source, for every planned key
    info: dict[str, object] = field(default_factory=dict)


def label_of(f: FolderFrame, side: str, seq: Sequence, gt: GtChoice) -> tuple[str, str] | None:
    """The GT of one image: its depth PNG or its scan (``auto``: the PNG where both exist)."""
    png = f.depth if side == "l" else f.depth_right
    if png is not None and gt in ("auto", "depth"):
        return DEPTH_PNG, str(png)
    if f.lidar is not None and gt in ("auto", "lidar") and seq.calib.lidar_to_camera(side) is not None:
        return LIDAR, str(f.lidar)
    return None


def parse_entries(option: str, entries: Iterable[str], seqs: dict[str, Sequence]) -> list[FolderFrame]:
    """The frames a ``--*-sequences`` list names: ``SEQ`` (all its frames) or ``SEQ/STEM``."""
    out: list[FolderFrame] = []
    for entry in entries:
        name, _, stem = entry.strip().strip("/").partition("/")
        if name not in seqs:
            known = ", ".join(list(seqs)[:8]) + (", ..." if len(seqs) > 8 else "")
            raise InputError(f"{option}: sequence {name!r} does not exist (sequences: {known})")
        seq = seqs[name]
        if not stem:
            out += seq.frames
            continue
        f = seq.by_stem().get(stem)
        if f is None:
            raise InputError(f"{option}: frame {entry!r} does not exist (no {seq.dir / 'image' / stem}.png or .jpg)")
        out.append(f)
    return list(dict.fromkeys(out))


def _sides(f: FolderFrame, sides: tuple[str, ...]) -> list[str]:
    return [s for s in sides if s == "l" or (s == "r" and f.image_right is not None)]


def _seeded_sequences(names: list[str], n: int, seed: int, stream: int) -> list[str]:
    order = np.random.default_rng([seed, stream]).permutation(len(names))
    return sorted(names[i] for i in order[:n])


def plan_folder(seqs: list[Sequence], *, image_size: tuple[int, int] | None, labeled_ratio: str = "1:6",
                seed: int = 0, partition: str = "frame", labeled: list[str] | None = None,
                val: list[str] | None = None, test: list[str] | None = None, test_fraction: float = 0.2,
                gt: GtChoice = "auto", with_val: bool = True, sides: tuple[str, ...] = ("l", "r"),
                allow_overlap: bool = False) -> FolderPlan:
    by_name = {s.name: s for s in seqs}
    seq_of = {f: by_name[f.sequence] for s in seqs for f in s.frames}
    labelable = {f for s in seqs for f in s.frames if label_of(f, "l", s, gt) is not None}
    a, b = parse_ratio(labeled_ratio)
    if partition not in ("frame", "sequence"):
        raise InputError(f"--partition must be frame or sequence, got {partition!r}")
    if val and not labeled:
        raise InputError("--val-sequences needs --labeled-sequences (without them the partition is seeded)")

    # -- test: whole sequences ------------------------------------------------------------------
    if test is not None:
        test_frames = parse_entries("--test-sequences", test, by_name)
    else:
        if not 0 <= test_fraction < 1:
            raise InputError(f"--test-fraction must be in [0, 1), got {test_fraction}")
        cands = [s.name for s in seqs if any(f in labelable for f in s.frames)]
        n = int(np.floor(len(cands) * test_fraction + 0.5))
        if test_fraction > 0 and len(cands) >= 2:
            n = min(max(n, 1), len(cands) - 1)
        elif len(cands) < 2:
            n = 0
        chosen = set(_seeded_sequences(cands, n, seed, 0x7E57))
        test_frames = [f for s in seqs if s.name in chosen for f in s.frames]
    test_seqs = sorted({f.sequence for f in test_frames})
    pool = [f for s in seqs for f in s.frames if allow_overlap or s.name not in test_seqs]

    # -- labeled / val / unlabeled --------------------------------------------------------------
    if labeled is None and partition == "sequence":
        cands = [s.name for s in seqs if s.name not in test_seqs or allow_overlap]
        cands = [n for n in cands if any(f in labelable for f in by_name[n].frames)]
        n_lab = max(1, int(np.floor(len(cands) * a / (a + b + 1) + 0.5))) if cands else 0
        # the val share is drawn even with --no-val (and then not written), as prepare-kitti does
        n_val = int(np.floor(len(cands) / (a + b + 1) + 0.5))
        n_val = min(n_val, max(0, len(cands) - n_lab))
        perm = np.random.default_rng(seed).permutation(len(cands))
        labeled = sorted(cands[i] for i in perm[:n_lab])
        val = sorted(cands[i] for i in perm[n_lab : n_lab + n_val])
    dropped_val = 0
    if labeled is not None:
        lab_f = parse_entries("--labeled-sequences", labeled, by_name)
        val_f = parse_entries("--val-sequences", val or [], by_name)
        leak = sorted({f.sequence for f in lab_f + val_f} & set(test_seqs))
        if leak and not allow_overlap:
            raise InputError(f"sequence {leak[0]} is both a test sequence and labeled or val: test frames would "
                             "leak into training. Use --allow-overlap to proceed anyway.")
        lab_set = set(lab_f)
        val_keep = [f for f in val_f if f not in lab_set]
        dropped_val = sum(1 for f in val_keep if f not in labelable)
        lab_frames = [f for f in lab_f if f in labelable]
        val_frames = [f for f in val_keep if f in labelable] if with_val else []
        taken = set(lab_frames) | set(val_keep)
        unl_frames = [f for f in pool if f not in taken]
        if not with_val:
            dropped_val = 0
    else:
        ids = {f"{f.sequence} {f.frame:010d}": f for f in pool if f in labelable}
        part = partition_frames([f"{k} l" for k in ids], ratio=(a, b), seed=seed, sides=("l",))
        pick = lambda keys: [ids[k.rsplit(" ", 1)[0]] for k in keys]  # noqa: E731
        lab_frames, unl_frames = pick(part.labeled), pick(part.unlabeled)
        val_frames = pick(part.val) if with_val else []
        unl_frames += [f for f in pool if f not in labelable]
    order = {f: i for i, f in enumerate(f for s in seqs for f in s.frames)}
    ordered = lambda frames: sorted(set(frames), key=order.__getitem__)  # noqa: E731
    rows: dict[str, RowSource] = {}

    def keys(frames: Iterable[FolderFrame], split_sides: tuple[str, ...], with_gt: bool) -> list[str]:
        out = []
        for f in ordered(frames):
            for side in _sides(f, split_sides):
                k = f.key(side)
                img = f.image if side == "l" else f.image_right
                lab = label_of(f, side, seq_of[f], gt) if with_gt else None
                rows.setdefault(k, RowSource(f, side, str(img), lab))
                out.append(k)
        return out

    def depth_name(ks: list[str]) -> str:
        return "+".join(sorted({lab[0] for k in ks if (lab := rows[k].label) is not None})) or "none"

    split_keys = {"labeled": keys(lab_frames, sides, True), "unlabeled": keys(unl_frames, sides, False),
                  "val": keys(val_frames, sides, True), "test": keys([f for f in test_frames if f in labelable],
                                                                     ("l",), True)}
    missing = [f.key("l") for f in ordered(test_frames) if f not in labelable]
    splits = [PlannedSplit(n, split_keys[n], depth_name(split_keys[n]), image_size) for n in ("labeled", "val")]
    splits.insert(1, PlannedSplit("unlabeled", split_keys["unlabeled"], "none", image_size))
    test_depth = depth_name(split_keys["test"])
    splits.append(PlannedSplit("test", split_keys["test"], test_depth, None, gt_kind=test_depth, missing_gt=missing))
    depth_rows = {p.name: {kind: sum(1 for k in p.keys if (rows[k].label or ("",))[0] == kind)
                           for kind in (DEPTH_PNG, LIDAR)} for p in splits if p.depth != "none"}
    info: dict[str, object] = {
        "test_sequences": test_seqs,
        "counts": {p.name: len(p.keys) for p in splits},
        "depth_rows": depth_rows,
        "unlabelable_frames": len([f for f in pool if f not in labelable]),
        "val_frames_without_gt_left_out": dropped_val,
        "test_frames_without_gt": len(missing),
    }
    return FolderPlan([p for p in splits if p.keys], rows, info)
