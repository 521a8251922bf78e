"""Writes the synthetic world: raw tree, dense depth, annotated GT, split lists, in KITTI's layout
or in mde's generic folder layout (docs/datasets.md: one sequence per drive, with calib.json)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from concurrent.futures import as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mde.errors import InputError
from mde.processes import process_pool

from . import calib
from .fileio import npy_bytes, write_atomic, write_if_changed, write_png
from .raycast import CameraRays, LidarRays
from .scene import DriveScene, FrameScene, _seq
from .shading import reflectance, shade_camera

GENERATOR_VERSION = 1
WORLD_FILE = "synthetic.json"  # which generator version and seed made this world (not a shard manifest)
FIRST_DRIVE = 1001
CAMERAS = (2, 3)

# annotated GT ("improved" KITTI-like): lower 60 % of the image, < 80 m, ~1/3 of those pixels kept
GT_TOP_FRACTION = 0.4
GT_MAX_DEPTH = 80.0
GT_KEEP = 1.0 / 3.0
LIDAR_RANGE_NOISE = 0.01  # metres (1 σ)
FRAME_DT_NS = 103_600_000  # KITTI's ~9.65 Hz camera trigger
LAYOUTS = ("kitti", "folder")


def drive_name(k: int) -> str:
    return f"{calib.DATE}_drive_{FIRST_DRIVE + k:04d}_sync"


@dataclass
class SyntheticInfo:
    """What :func:`make_synthetic` produced."""

    root: Path
    date: str
    drives: list[str]  # e.g. "2011_09_26_drive_1001_sync"
    frames: dict[str, list[int]]  # drive → frame indices (0 .. frames-1)
    train_drives: list[str]
    test_drives: list[str]
    labeled_drives: list[str]
    split_files: dict[str, Path]  # train, test, labeled_drives, labeled, unlabeled
    annotated: bool
    seed: int
    files_written: int = 0
    files_skipped: int = 0
    frames_rendered: int = 0
    seconds: float = 0.0
    annotated_frames: dict[str, list[int]] = field(default_factory=dict)
    layout: str = "kitti"

    def drive_dir(self, drive: str) -> Path:
        """The drive's folder: ``<date>/<drive>`` (KITTI) or the sequence ``<drive>`` (folder)."""
        return self.root / drive if self.layout == "folder" else self.root / self.date / drive


class _Renderer:
    """Caches the constant ray grids (built once per process)."""

    _cams: dict[int, CameraRays] = {}
    _lidar: LidarRays | None = None

    @classmethod
    def camera(cls, cam: int) -> CameraRays:
        if cam not in cls._cams:
            cls._cams[cam] = CameraRays.build(cam)
        return cls._cams[cam]

    @classmethod
    def lidar(cls) -> LidarRays:
        if cls._lidar is None:
            cls._lidar = LidarRays.build()
        return cls._lidar


def render_camera(scene: FrameScene, cam: int, seed: int, drive_index: int, frame: int,
                  with_image: bool = True) -> tuple[np.ndarray | None, np.ndarray]:
    """(RGB uint8 (H, W, 3) or None, dense camera-z depth float32 (H, W), 0 = no hit)."""
    rays = _Renderer.camera(cam)
    t, obj = rays.cast(scene)
    img = None
    if with_image:
        img = shade_camera(scene, rays, t, obj, _seq(seed, drive_index, 2, frame, cam))
    depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32)
    return img, depth


def render_lidar(scene: FrameScene, seed: int, drive_index: int, frame: int) -> np.ndarray:
    """(N, 4) float32 x, y, z, reflectance of the hits, velodyne frame."""
    lidar = _Renderer.lidar()
    rng = _seq(seed, drive_index, 5, frame)
    phase = float(rng.uniform(0.0, lidar.step))
    t, obj, d = lidar.cast(scene, phase)
    hit = np.isfinite(t)
    th, oh, dh = t[hit], obj[hit], d[hit]
    p_true = th[:, None] * dh
    refl = reflectance(scene, p_true, oh, rng)
    noisy = th + rng.normal(0.0, LIDAR_RANGE_NOISE, len(th))
    pts = np.empty((len(th), 4), dtype="<f4")
    pts[:, :3] = noisy[:, None] * dh
    pts[:, 3] = refl
    return pts


def annotated_gt(depth: np.ndarray, seed: int, drive_index: int, frame: int, cam: int) -> np.ndarray:
    H, _ = depth.shape
    rng = _seq(seed, drive_index, 4, frame, cam)
    keep = rng.random(depth.shape) < GT_KEEP
    keep[: int(round(GT_TOP_FRACTION * H))] = False
    keep &= (depth > 0) & (depth < GT_MAX_DEPTH)
    return np.where(keep, np.round(depth * 256.0), 0).astype(np.uint16)


def _timestamp(ns: int) -> str:
    day_s, frac = divmod(ns, 1_000_000_000)
    h, rem = divmod(day_s, 3600)
    m, s = divmod(rem, 60)
    return f"2011-09-26 {h:02d}:{m:02d}:{s:02d}.{frac:09d}"


def _oxts_line(drive: DriveScene, frame: int, geo: tuple[float, float, float]) -> str:
    lat0, lon0, yaw = geo
    x = drive.x_ego(frame)
    east, north = x * np.cos(yaw), x * np.sin(yaw)
    r = 6378137.0
    lat = lat0 + np.degrees(north / r)
    lon = lon0 + np.degrees(east / (r * np.cos(np.radians(lat0))))
    v = drive.speed * 1e9 / FRAME_DT_NS
    vals = [lat, lon, 116.4, 0.0, 0.0, yaw, v * np.sin(yaw), v * np.cos(yaw), v, 0.0, 0.0,
            0.0, 0.0, 9.81, 0.0, 0.0, 9.81, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.25, 0.05]
    ints = [4, 10, 5, 5, 6]
    return " ".join([f"{float(a):.13g}" for a in vals] + [str(i) for i in ints]) + "\n"


def _split_lines(drives: list[str], frames: dict[str, list[int]]) -> bytes:
    return "".join(f"{calib.DATE}/{d} {f:010d} l\n" for d in drives for f in frames[d]).encode()


def choose_splits(drives: list[str]) -> tuple[list[str], list[str], list[str]]:
    """(train, test, labeled): the last ~25 % of drives test, ~1/3 of the train drives labeled."""
    n = len(drives)
    n_test = n // 4 if n >= 4 else (1 if n >= 2 else 0)
    train, test = drives[: n - n_test], drives[n - n_test:]
    n_lab = max(1, int(round(len(train) / 3)))
    if len(train) >= 2:
        n_lab = min(n_lab, len(train) - 1)
    return train, test, train[:n_lab]


def _check_world_file(out: Path, seed: int, layout: str) -> None:
    path = out / WORLD_FILE
    want = {"format": f"mde-synthetic-{layout}", "version": GENERATOR_VERSION, "seed": int(seed)}
    if path.exists():
        have = json.loads(path.read_text())
        if have.get("format", "mde-synthetic-kitti") != want["format"]:
            raise InputError(f"{out} already holds a synthetic world in another layout ({have.get('format')}); "
                             f"refusing to mix it with --layout {layout}. Use another --out or delete it.")
        if have.get("version") != want["version"] or have.get("seed") != want["seed"]:
            raise InputError(
                f"{out} already holds a synthetic world with seed {have.get('seed')} "
                f"(generator v{have.get('version')}); refusing to mix it with seed {seed} "
                f"(v{GENERATOR_VERSION}). Use another --out or delete it.")
    write_if_changed(path, (json.dumps(want, indent=1) + "\n").encode())


def _frame_paths(layout: str, out: Path, ddir: Path, name: str, fn: str, want_gt: bool) -> dict[str, Path]:
    """Where each file of one frame goes (keys velo, oxts, img2/3, dense2/3, gt2/3)."""
    if layout == "folder":
        paths = {"velo": ddir / "lidar" / f"{fn}.bin"}
        for c, img, gt in ((2, "image", "depth"), (3, "image_right", "depth_right")):
            paths[f"img{c}"] = ddir / img / f"{fn}.png"
            paths[f"dense{c}"] = ddir / "dense_depth" / f"image_0{c}" / f"{fn}.npy"
            if want_gt:
                paths[f"gt{c}"] = ddir / gt / f"{fn}.png"
        return paths
    gt_root = out / "data_depth_annotated" / "train" / name / "proj_depth" / "groundtruth"
    paths = {"velo": ddir / "velodyne_points" / "data" / f"{fn}.bin", "oxts": ddir / "oxts" / "data" / f"{fn}.txt"}
    for c in CAMERAS:
        paths[f"img{c}"] = ddir / f"image_0{c}" / "data" / f"{fn}.png"
        paths[f"dense{c}"] = ddir / "dense_depth" / f"image_0{c}" / f"{fn}.npy"
        if want_gt:
            paths[f"gt{c}"] = gt_root / f"image_0{c}" / f"{fn}.png"
    return paths


def _folder_calib_json() -> bytes:
    from mde.folder.from_kitti import folder_calib

    def c(values: tuple[float, ...]) -> list[float]:  # the numbers a loader reads from KITTI's text (and renders)
        return [float(x) for x in calib._parsed(values)]

    doc = folder_calib(c(calib.P_RECT[2]), c(calib.P_RECT[3]), c(calib.R_RECT[0]), c(calib.VELO_R),
                       c(calib.VELO_T), (calib.HEIGHT, calib.WIDTH))
    return (json.dumps(doc, indent=1) + "\n").encode()


def _write_drive(out: Path, layout: str, seed: int, k: int, name: str, frames: int, annotated: bool,
                 on_frame: Callable[[int], object] | None = None) -> tuple[int, int, int]:
    """Render and write drive ``k``'s files that are missing: (written, skipped, rendered)."""
    folder = layout == "folder"
    date_dir = out / calib.DATE
    written = skipped = rendered = 0
    ddir = out / name if folder else date_dir / name
    if folder:
        written += write_if_changed(ddir / "calib.json", _folder_calib_json())
    scene_gen = DriveScene(seed, k)
    meta = _seq(seed, k, 6)
    t0 = (13 * 3600 + 5 * 60 * k) * 1_000_000_000 + int(meta.integers(0, 10**9))
    geo = (49.0 + float(meta.uniform(0.0, 0.03)), 8.4 + float(meta.uniform(0.0, 0.05)),
           float(meta.uniform(-np.pi, np.pi)))
    # per-frame trigger jitter, each frame from its own stream (independent of `frames`)
    jitter = np.array([_seq(seed, k, 7, f).integers(-200_000, 200_000, 3)
                       for f in range(frames)]).reshape(frames, 3)
    stamps = [t0 + f * FRAME_DT_NS for f in range(frames)]
    ts = {
        "image_02/timestamps.txt": [s + int(j) for s, j in zip(stamps, jitter[:, 0])],
        "image_03/timestamps.txt": [s + int(j) for s, j in zip(stamps, jitter[:, 1])],
        "velodyne_points/timestamps.txt": [s + int(j) for s, j in zip(stamps, jitter[:, 2])],
        "velodyne_points/timestamps_start.txt": [s - 51_000_000 for s in stamps],
        "velodyne_points/timestamps_end.txt": [s + 52_000_000 for s in stamps],
        "oxts/timestamps.txt": [s - 3_000_000 for s in stamps],
    }
    for rel, values in ts.items() if not folder else ():
        written += write_if_changed(ddir / rel, "".join(_timestamp(v) + "\n"
                                                        for v in values).encode())
    for f in range(frames):
        fn = f"{f:010d}"
        want_gt = annotated and 0 < f < frames - 1
        paths = _frame_paths(layout, out, ddir, name, fn, want_gt)
        missing = {key for key, p in paths.items() if not p.exists()}
        skipped += len(paths) - len(missing)
        if missing:
            rendered += 1
            scene = scene_gen.frame_scene(f)
            for c in CAMERAS:
                if not missing & {f"img{c}", f"dense{c}", f"gt{c}"}:
                    continue
                img, depth = render_camera(scene, c, seed, k, f, with_image=f"img{c}" in missing)
                if img is not None:
                    write_png(paths[f"img{c}"], img)
                    written += 1
                if f"dense{c}" in missing:
                    write_atomic(paths[f"dense{c}"], npy_bytes(depth))
                    written += 1
                if f"gt{c}" in missing:
                    write_png(paths[f"gt{c}"], annotated_gt(depth, seed, k, f, c))
                    written += 1
            if "velo" in missing:
                write_atomic(paths["velo"], render_lidar(scene, seed, k, f).tobytes())
                written += 1
            if "oxts" in missing and "oxts" in paths:
                write_atomic(paths["oxts"], _oxts_line(scene_gen, f, geo).encode())
                written += 1
        if on_frame is not None:
            on_frame(1)
    return written, skipped, rendered


def make_synthetic(out: Path, *, drives: int = 8, frames: int = 12, seed: int = 0,
                   annotated: bool = True, progress: bool = True, layout: str = "kitti",
                   workers: int = 1) -> SyntheticInfo:
    """Generate (or complete) a synthetic world under ``out``, in KITTI's raw layout or (``layout
    = "folder"``) in the generic folder layout of ``mde prepare-folder``: the same images, scans
    and GT (docs/synthetic.md).

    Deterministic in ``seed`` (and the same for any ``workers``: drives render in that many
    processes); files that already exist are kept (resume), every file is written atomically.
    See docs/synthetic.md for the layout.
    """
    if drives < 1 or frames < 1:
        raise InputError("drives and frames must be >= 1")
    if layout not in LAYOUTS:
        raise InputError(f"layout must be kitti or folder, got {layout!r}")
    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_world_file(out, seed, layout)
    folder = layout == "folder"
    date_dir = out / calib.DATE
    written = skipped = rendered = 0

    if not folder:
        for name, text in (("calib_cam_to_cam.txt", calib.cam_to_cam_text()),
                           ("calib_velo_to_cam.txt", calib.velo_to_cam_text()),
                           ("calib_imu_to_velo.txt", calib.imu_to_velo_text())):
            written += write_if_changed(date_dir / name, text.encode())

    names = [drive_name(k) for k in range(drives)]
    frame_lists = {d: list(range(frames)) for d in names}
    gt_frames = {d: (list(range(1, frames - 1)) if annotated else []) for d in names}

    try:
        from tqdm import tqdm
        bar = tqdm(total=drives * frames, disable=not progress, desc="make-synthetic", unit="frame")
    except ImportError:  # pragma: no cover - tqdm is a dependency
        bar = None

    n_workers = max(1, min(int(workers), drives))
    args = [(out, layout, seed, k, name, frames, annotated) for k, name in enumerate(names)]
    if n_workers == 1:
        for a in args:
            w, sk, r = _write_drive(*a, on_frame=bar.update if bar is not None else None)
            written, skipped, rendered = written + w, skipped + sk, rendered + r
    else:
        # Drives are independent (every file is drawn from the (seed, drive, frame) streams), so
        # each renders in its own process and the world is the same file for file. The first
        # failure (a full disk, Ctrl-C) stops the drives begun and not yet begun (mde.processes).
        with process_pool(n_workers, "make-synthetic") as pool:
            futures = [pool.submit(_write_drive, *a) for a in args]
            for fut in as_completed(futures):
                w, sk, r = fut.result()
                written, skipped, rendered = written + w, skipped + sk, rendered + r
                if bar is not None:
                    bar.update(frames)
    if bar is not None:
        bar.close()

    train, test, labeled = choose_splits(names)
    sdir = out / "splits"
    if folder:  # sequence lists for `mde prepare-folder --test-sequences @FILE` (KITTI lines do not apply)
        split_files = {"train_sequences": sdir / "train_sequences.txt", "test_sequences": sdir / "test_sequences.txt",
                       "labeled_sequences": sdir / "labeled_sequences.txt"}
        for path, seqs in zip(split_files.values(), (train, test, labeled)):
            written += write_if_changed(path, "".join(f"{d}\n" for d in seqs).encode())
    else:
        written += _write_kitti_splits(sdir, train, test, labeled, frame_lists, gt_frames if annotated else frame_lists)
        split_files = _kitti_split_files(sdir)

    return SyntheticInfo(
        root=out, date=calib.DATE, drives=names, frames=frame_lists, train_drives=train,
        test_drives=test, labeled_drives=labeled, split_files=split_files, annotated=annotated,
        seed=int(seed), files_written=int(written), files_skipped=int(skipped),
        frames_rendered=rendered, seconds=time.perf_counter() - t_start,
        annotated_frames=gt_frames, layout=layout)


def _kitti_split_files(sdir: Path) -> dict[str, Path]:
    return {
        "train": sdir / "train_files.txt",
        "test": sdir / "test_files.txt",
        "labeled_drives": sdir / "labeled_drives.txt",
        "labeled": sdir / "labeled_files.txt",
        "unlabeled": sdir / "unlabeled_files.txt",
    }


def _write_kitti_splits(sdir: Path, train: list[str], test: list[str], labeled: list[str],
                        frame_lists: dict[str, list[int]], lab_frames: dict[str, list[int]]) -> int:
    split_files = _kitti_split_files(sdir)
    contents = {
        "train": _split_lines(train, frame_lists),
        "test": _split_lines(test, frame_lists),
        "labeled_drives": "".join(f"{calib.DATE}/{d}\n" for d in labeled).encode(),
        "labeled": _split_lines(labeled, lab_frames),
        "unlabeled": _split_lines([d for d in train if d not in labeled], frame_lists),
    }
    return sum(write_if_changed(path, contents[key]) for key, path in split_files.items())
