"""``mde prepare-folder``: argument wiring (mounted by mde.cli)."""

from __future__ import annotations

import argparse
from pathlib import Path

from mde.argtypes import image_size
from mde.cpus import default_workers
from mde.errors import EXIT_OK

DESCRIPTION = """\
Turn a generic dataset folder into the Arrow shards that training, pseudo-labelling and
evaluation read: the same OUT/labeled/, unlabeled/, val/, test/ (part-*.arrow + manifest.json),
OUT/lists/ and OUT/prepare.json as `mde prepare-kitti`, so train, iterate, study, evaluate and
inspect work unchanged. The layout (docs/datasets.md):

  ROOT/<sequence>/calib.json         {"K": [[fx,0,cx],[0,fy,cy],[0,0,1]], "size": [H, W],
                                      "baseline": B, "T_cam_lidar": 4x4, "T_right_lidar": 4x4}
                 /image/<frame>.png|.jpg      the (left) camera, 8-bit
                 /image_right/<frame>.*       optional stereo partner (needs baseline)
                 /depth/<frame>.png           optional GT: uint16, metres x 256, 0 = none
                 /depth_right/<frame>.png     optional GT of the right image
                 /lidar/<frame>.bin           optional float32 x, y, z, intensity scan (needs T_cam_lidar)

A sequence plays the role of a KITTI drive: the test set is whole sequences, never trained on
(unless --allow-overlap). Frames whose left image has no GT can only be unlabeled. Train images
are stored at --image-size; test images and GT at native size. Keys are `<sequence> <id> <l|r>`
with id the frame's number (or its sorted position when names are not numbers; OUT/lists/frames.tsv).

Rerunning the same command resumes: finished shards are verified (size, sha256) and kept.

Exit codes: 0 done, 2 bad input or options (the message names the file), 3 missing input,
5 disk full or permission denied, 130 interrupted (rerun to resume). See the README.
"""


def _entries(s: str) -> list[str]:
    """``a,b/0003`` or ``@FILE`` (one entry per line, # comments)."""
    if s.startswith("@"):
        p = Path(s[1:])
        if not p.is_file():
            raise argparse.ArgumentTypeError(f"{p}: no such file")
        return [ln.strip() for ln in p.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    return [e.strip() for e in s.split(",") if e.strip()]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = DESCRIPTION
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    lists = "comma-separated SEQ or SEQ/FRAME entries, or @FILE with one per line"
    p.add_argument("--root", required=True, type=Path, help="the dataset folder (holds <sequence>/calib.json, image/, ...)")
    p.add_argument("--out", required=True, type=Path, help="output dataset directory")
    p.add_argument("--image-size", type=image_size, default=(256, 512),
                   help="stored train image size HxW (default 256x512, the thesis input), or 'native'")
    p.add_argument("--labeled-ratio", default="1:6",
                   help="labeled : unlabeled frames of the seeded partition (default 1:6, the thesis's); a val "
                        "share the size of one labeled part comes on top")
    p.add_argument("--seed", type=int, default=0, help="seed of the test choice and the partition (default 0)")
    p.add_argument("--partition", choices=["frame", "sequence"], default="frame",
                   help="seeded partition by frame (default, the thesis's) or by whole sequences")
    p.add_argument("--labeled-sequences", type=_entries, metavar="LIST",
                   help=f"labeled frames instead of a seeded partition ({lists}); the other training frames are unlabeled")
    p.add_argument("--val-sequences", type=_entries, metavar="LIST", help=f"with --labeled-sequences: val frames ({lists})")
    p.add_argument("--test-sequences", type=_entries, metavar="LIST",
                   help=f"test frames ({lists}); their sequences are kept out of training. Default: a seeded "
                        "--test-fraction of the sequences with GT")
    p.add_argument("--test-fraction", type=float, default=0.2,
                   help="share of the sequences with GT held out as test when --test-sequences is not given "
                        "(default 0.2, at least one when there are two or more; 0 = no test split)")
    p.add_argument("--gt", choices=["auto", "depth", "lidar"], default="auto",
                   help="labels: auto (default) = depth/ PNGs where they exist, else projected lidar/; depth or "
                        "lidar use that source only")
    p.add_argument("--no-val", dest="val", action="store_false", help="do not write the val split")
    p.add_argument("--cameras", choices=["both", "left"], default="both",
                   help="cameras per frame (default both: the right one wherever image_right/ has the frame)")
    p.add_argument("--compression", choices=["zstd", "lz4", "none"], default="zstd", help="Arrow body compression (default zstd)")
    p.add_argument("--compression-level", type=int, metavar="N", help="zstd level, 1-22 (default 1)")
    p.add_argument("--shard-rows", type=int, default=512, help="rows per shard file (default 512)")
    p.add_argument("--workers", type=int, default=default_workers(),
                   help="worker threads (default: available cores, at most 8)")
    p.add_argument("--allow-overlap", action="store_true",
                   help="let training use the test sequences' frames too (test frames may then leak into training)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")


def run(a: argparse.Namespace) -> int:
    from mde.folder.prepare import FolderPrepareConfig, prepare_folder
    from mde.format.splitwriter import summary_line

    cfg = FolderPrepareConfig(
        root=a.root, out=a.out, image_size=a.image_size, labeled_ratio=a.labeled_ratio, seed=a.seed,
        partition=a.partition, labeled_sequences=a.labeled_sequences, val_sequences=a.val_sequences,
        test_sequences=a.test_sequences, test_fraction=a.test_fraction, gt=a.gt, val=a.val,
        sides=("l", "r") if a.cameras == "both" else ("l",), compression=a.compression,
        compression_level=a.compression_level, shard_rows=a.shard_rows, workers=a.workers,
        allow_overlap=a.allow_overlap, progress=a.progress,
    )
    s = prepare_folder(cfg)
    print(summary_line(s))
    for k, v in s["missing_gt"].items():
        print(f"  {k}: {v} test frames have no GT (left out, listed in its manifest as missing_gt_keys)")
    for k, v in s["null_depth"].items():
        print(f"  {k}: {v} images have no GT (stored as null depth, e.g. right images without depth_right/)")
    return EXIT_OK
