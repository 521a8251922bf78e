"""``mde make-synthetic``: argument wiring (mde.cli mounts it; ``python -m mde make-synthetic``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from mde.cpus import default_workers

from .generate import make_synthetic

HELP = "write a small synthetic KITTI-format world (images, lidar, calibration, GT, splits)"

DESCRIPTION = """\
Write a procedurally generated street world in exactly KITTI's on-disk layout, for tests,
demos and smoke-training without the 175 GB dataset.

Under --out it writes:
  2011_09_26/calib_{cam_to_cam,velo_to_cam,imu_to_velo}.txt   real 2011_09_26 calibration
  2011_09_26/2011_09_26_drive_<1001+k>_sync/
      image_02/data/*.png, image_03/data/*.png   1242x375 RGB, rendered from P_rect_02/03
      velodyne_points/data/*.bin                 64-beam scan, float32 x y z reflectance
      oxts/data/*.txt, */timestamps*.txt          plausible 10 Hz metadata
      dense_depth/image_0{2,3}/*.npy              exact float32 camera-z per pixel (0 = sky)
  data_depth_annotated/train/<drive>/proj_depth/groundtruth/image_0{2,3}/*.png
                                                  uint16 depth*256 "improved" GT (interior frames)
  splits/train_files.txt, test_files.txt          '2011_09_26/<drive> <frame> l' lines
  splits/labeled_drives.txt, labeled_files.txt, unlabeled_files.txt
  synthetic.json                                  seed and generator version

With --layout folder the same world is written in mde's generic folder layout instead
(docs/datasets.md), ready for `mde prepare-folder`:
  2011_09_26_drive_<1001+k>_sync/calib.json       K, size, baseline, T_cam_lidar, T_right_lidar
      image/*.png, image_right/*.png, lidar/*.bin, depth/*.png, depth_right/*.png,
      dense_depth/image_0{2,3}/*.npy
  splits/train_sequences.txt, test_sequences.txt, labeled_sequences.txt

Output is byte-identical for a given --seed. Rerunning into the same directory only fills in
missing files (resume); every file is written atomically. See docs/synthetic.md."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    if not parser.description:
        parser.description = DESCRIPTION
        parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="output root (created if missing; an existing world is completed)")
    parser.add_argument("--drives", type=int, default=8, metavar="N",
                        help="number of drives, named 2011_09_26_drive_1001_sync, ... (default 8; "
                             "the last ~25%% become the test split)")
    parser.add_argument("--frames", type=int, default=12, metavar="N",
                        help="frames per drive, indices 0..N-1 (default 12; the first and last "
                             "frame get no annotated GT, like KITTI)")
    parser.add_argument("--seed", type=int, default=0, metavar="S",
                        help="world seed; same seed gives byte-identical files (default 0)")
    parser.add_argument("--no-annotated", dest="annotated", action="store_false",
                        help="skip data_depth_annotated/ (labels then come from the raw scans)")
    parser.add_argument("--layout", choices=["kitti", "folder"], default="kitti",
                        help="kitti (default): KITTI raw's tree; folder: the generic layout of "
                             "`mde prepare-folder` (docs/datasets.md)")
    parser.add_argument("--workers", type=int, default=default_workers(), metavar="N",
                        help="drives rendered at once, one process each (default: available cores, at "
                             "most 8); the files do not depend on it")
    parser.add_argument("--no-progress", dest="progress", action="store_false",
                        help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Run ``mde make-synthetic``: the summary on stdout; errors raise mde.errors classes."""
    info = make_synthetic(args.out, drives=args.drives, frames=args.frames, seed=args.seed,
                          annotated=args.annotated, progress=args.progress,
                          layout=getattr(args, "layout", "kitti"), workers=getattr(args, "workers", 1))
    n_frames = sum(len(v) for v in info.frames.values())
    print(f"synthetic world at {info.root}: {len(info.drives)} drives x "
          f"{n_frames // max(1, len(info.drives))} frames "
          f"(train {len(info.train_drives)}, test {len(info.test_drives)}, "
          f"labeled {len(info.labeled_drives)}); {info.frames_rendered} frames rendered, "
          f"{info.files_written} files written, {info.files_skipped} kept, {info.seconds:.1f} s")
    for key, path in info.split_files.items():
        print(f"  {key:>14}: {path}")
    return 0
