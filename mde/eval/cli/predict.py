"""``mde predict``: its flags and its run (images, folders or videos → depth maps)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from mde.errors import EXIT_OK, InputError, MissingInputError
from mde.eval.cli.stereo_flags import add_stereo_calib

__all__ = ["PREDICT_DESCRIPTION", "add_predict_arguments", "run_predict"]

PREDICT_DESCRIPTION = """\
Predict metric depth for RGB images, folders of images (--folder) or videos (PyAV: pip install
'mde[video]') and write per frame: <stem>.png (input | colour-coded depth [| GT | error map]),
depth16/<stem>.png (uint16 depth*256 at the frame's native size, 0 = no depth; KITTI's convention,
readable by `mde evaluate --predictions`) and, with --ply --intrinsics, ply/<stem>.ply (binary
coloured point cloud in the camera frame). A video's frames are named <video stem>_<frame:06d>.

The model is a training checkpoint or an .onnx file from `mde export` (run with onnxruntime: pip
install 'mde[export]'; its preprocessing is read from the file's metadata). Several --checkpoint
give one sub-folder each plus grid.png (rows = models, columns = images; thesis Figures 4.2-4.4).
The last line gives frames/s (end to end, and inside the models).
"""


def add_predict_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``mde predict`` flags to ``parser`` (and return it)."""
    parser.description = PREDICT_DESCRIPTION
    parser.add_argument("images", nargs="*", type=Path, metavar="IMAGE",
                        help="RGB image files (KITTI raw layout <date>/<drive>/image_0X/data/*.png "
                             "gives key-named outputs) or video files (.mp4, .mov, .avi, .mkv, .webm, .m4v)")
    parser.add_argument("--folder", action="append", type=Path, default=[], metavar="DIR",
                        help="predict every .png/.jpg/.jpeg in DIR, sorted by name; repeatable")
    parser.add_argument("--checkpoint", "--model", dest="checkpoint", action="append", required=True,
                        metavar="MODEL",
                        help="training checkpoint, or an .onnx file written by `mde export` (run with "
                             "onnxruntime); repeat for several generations (one sub-folder each and a "
                             "grid.png with one row per model)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    gt = parser.add_argument_group("ground truth (for the GT panel and --error-map)")
    gt.add_argument("--gt", action="append", type=Path, metavar="PNG",
                    help="GT depth PNG (uint16 depth*256) for the N-th image; repeat in image order")
    gt.add_argument("--gt-root", type=Path, metavar="DIR",
                    help="find annotated GT for raw-layout images under DIR "
                         "(data_depth_annotated, its parent, or train/ or val/)")
    gt.add_argument("--gt-disparity", action="store_true",
                    help="the --gt PNGs are KITTI 2015 disparity*256 (disp_occ_0); converted with "
                         "--focal/--baseline or --stereo-calib")
    add_stereo_calib(gt)
    gt.add_argument("--error-map", action="store_true",
                    help="add a colour-coded error panel per image with GT (thesis Fig. 4.6)")
    gt.add_argument("--error-kind", choices=("abs_rel", "abs"), default="abs_rel",
                    help="abs_rel = |d-d*|/d* (default, scale 0-0.3); abs = |d-d*| in metres "
                         "(the thesis's Fig. 4.6, scale 0-10 m)")
    gt.add_argument("--error-max", type=float, metavar="V",
                    help="error value shown in the top colour (default per --error-kind)")
    parser.add_argument("--flip", action="store_true", help="flip post-processing")
    parser.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    parser.add_argument("--cmap", default="magma",
                        help="matplotlib colormap for inverse depth (default: magma)")
    parser.add_argument("--grid", action=argparse.BooleanOptionalAction, default=None,
                        help="write grid.png (default: only with several checkpoints and no video)")
    parser.add_argument("--every", type=int, default=1, metavar="N",
                        help="videos: predict every N-th frame (default 1: all)")
    cloud = parser.add_argument_group("point clouds")
    cloud.add_argument("--ply", action="store_true",
                       help="also write ply/<stem>.ply: binary PLY, one coloured point (x, y, z metres in the "
                            "camera frame, red, green, blue) per pixel with a depth; needs --intrinsics")
    cloud.add_argument("--intrinsics", metavar="FX,FY,CX,CY|JSON",
                       help="pinhole intrinsics in pixels of the input frames as given: fx,fy,cx,cy, or a "
                            'calib.json holding "K": [[fx,0,cx],[0,fy,cy],[0,0,1]]')
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    return parser


def _need_file(path: Path, what: str) -> None:
    """MissingInputError (exit 3) when ``path`` does not exist, InputError when it is no file."""
    if not path.exists():
        raise MissingInputError(f"{path}: {what} not found")
    if not path.is_file():
        raise InputError(f"{path}: {what} is not a file")


def run_predict(args: argparse.Namespace) -> int:
    """Run ``mde predict``."""
    from mde.eval.frames import is_video
    from mde.eval.predict import predict_run

    if not args.images and not args.folder:
        raise InputError("no input: give image or video files, or --folder DIR")
    for im in args.images:
        if im.is_dir():
            raise InputError(f"{im}: image is not a file (a folder of images goes to --folder DIR)")
        _need_file(im, "video" if is_video(im) else "image")
    if args.gt and args.gt_root:
        raise InputError("give --gt files or --gt-root, not both")
    videos = any(is_video(im) for im in args.images)
    streams = bool(args.folder) or videos
    if args.gt and streams:
        raise InputError("--gt lists one PNG per image file; with --folder or a video use --gt-root")
    if args.every < 1:
        raise InputError(f"--every must be ≥ 1, got {args.every}")
    intrinsics = None
    if args.ply:
        if not args.intrinsics:
            raise InputError("--ply needs --intrinsics fx,fy,cx,cy (or a calib.json) of the input frames")
        from mde.eval.pointcloud import parse_intrinsics

        intrinsics = parse_intrinsics(args.intrinsics)
    elif args.intrinsics:
        raise InputError("--intrinsics is used by --ply only; add --ply")
    gt: Any = args.gt_root
    if args.gt:
        if len(args.gt) != len(args.images):
            raise InputError(f"{len(args.gt)} --gt for {len(args.images)} images")
        for g in args.gt:
            _need_file(g, "GT file")
        gt = args.gt
    gt_disp = None
    if args.gt_disparity:
        if args.stereo_calib is not None:
            from mde.scoring.stereo_depth import read_stereo_calibration

            gt_disp = read_stereo_calibration(args.stereo_calib)
        elif args.focal is not None and args.baseline is not None:
            gt_disp = (args.focal, args.baseline)
        else:
            raise InputError("--gt-disparity needs --focal and --baseline or --stereo-calib")
    r = predict_run(args.checkpoint, args.images, args.out, folders=args.folder, error_map=args.error_map, gt=gt,
                    gt_disparity=gt_disp, error_kind=args.error_kind, error_vmax=args.error_max,
                    flip=args.flip, device=args.device, cmap=args.cmap, grid=args.grid, intrinsics=intrinsics,
                    every=args.every, progress=args.progress)
    if not streams:  # a line per output for a few files; a folder or a video gets the summary only
        for o in r.outputs:
            print(f"{o.model}: {o.image} -> {o.composite} ({o.depth16.name} in {o.depth16.parent})")
    if args.grid or (args.grid is None and len(args.checkpoint) > 1 and not videos):
        print(f"grid: {args.out / 'grid.png'}")
    kinds = "composites, depth16/" + (", ply/" if intrinsics else "")
    print(f"predicted {r.frames} frame(s) with {r.models} model(s) in {r.seconds:.1f} s: {r.frames_per_s:.2f} "
          f"frames/s ({r.model_frames_per_s:.2f} frames/s in the model{'s' if r.models > 1 else ''}); "
          f"{kinds} under {args.out}")
    return EXIT_OK
