"""Tests of the synthetic KITTI-format world (mde.synthetic).

The geometry checks project the velodyne scans with an independent numpy implementation of
SPEC §2.3, reading only the written calibration text files, and compare with the dense depth.
"""

from __future__ import annotations

import argparse
import datetime as dt
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mde.cli import main as mde_main
from mde.errors import InputError
from mde.synthetic import HELP, SyntheticInfo, add_arguments, make_synthetic, run

DATE = "2011_09_26"
DRIVES, FRAMES = 2, 3
W, H = 1242, 375

CAM_KEYS = ["calib_time", "corner_dist"] + [
    f"{k}_{c:02d}" for c in range(4)
    for k in ("S", "K", "D", "R", "T", "S_rect", "R_rect", "P_rect")]
VELO_KEYS = ["calib_time", "R", "T", "delta_f", "delta_c"]
SIZES = {"S": 2, "K": 9, "D": 5, "R": 9, "T": 3, "S_rect": 2, "R_rect": 9, "P_rect": 12}


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> SyntheticInfo:
    out = tmp_path_factory.mktemp("syn") / "world"
    return make_synthetic(out, drives=DRIVES, frames=FRAMES, seed=0, progress=False)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def read_calib(path: Path) -> dict[str, object]:
    out: dict[str, object] = {}
    for line in path.read_text().splitlines():
        key, _, value = line.partition(":")
        try:
            out[key] = np.array([float(v) for v in value.split()])
        except ValueError:
            out[key] = value.strip()
    return out


def project_velo(points: np.ndarray, cam_calib: dict, velo_calib: dict, cam: int) -> np.ndarray:
    """SPEC §2.3: camera-z depth map (H, W) of a scan, independent of the generator's code."""
    P = cam_calib[f"P_rect_{cam:02d}"].reshape(3, 4)
    R_rect = np.eye(4)
    R_rect[:3, :3] = cam_calib["R_rect_00"].reshape(3, 3)
    Rt = np.eye(4)
    Rt[:3, :3] = velo_calib["R"].reshape(3, 3)
    Rt[:3, 3] = velo_calib["T"]
    M = P @ R_rect @ Rt
    width, height = cam_calib["S_rect_02"].astype(int)
    pts = points[points[:, 0] >= 0]
    uvw = np.c_[pts[:, :3].astype(np.float64), np.ones(len(pts))] @ M.T
    w = uvw[:, 2]
    u = np.round(uvw[:, 0] / w) - 1  # numpy rounds half to even
    v = np.round(uvw[:, 1] / w) - 1
    ok = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    depth = np.full((height, width), np.inf)
    np.minimum.at(depth, (v[ok].astype(int), u[ok].astype(int)), w[ok])
    depth[~np.isfinite(depth)] = 0.0
    depth[depth < 0] = 0.0
    return depth


# --- layout and formats -------------------------------------------------------------------------

def test_tree_layout_and_formats(world: SyntheticInfo):
    root = world.root
    assert world.drives == [f"{DATE}_drive_{1001 + k:04d}_sync" for k in range(DRIVES)]
    for drive in world.drives:
        ddir = root / DATE / drive
        assert world.frames[drive] == list(range(FRAMES))
        for f in range(FRAMES):
            fn = f"{f:010d}"
            for c in (2, 3):
                img = np.array(Image.open(ddir / f"image_0{c}" / "data" / f"{fn}.png"))
                assert img.shape == (H, W, 3) and img.dtype == np.uint8
                dense = np.load(ddir / "dense_depth" / f"image_0{c}" / f"{fn}.npy")
                assert dense.shape == (H, W) and dense.dtype == np.float32
            raw = (ddir / "velodyne_points" / "data" / f"{fn}.bin").read_bytes()
            assert len(raw) % 16 == 0 and len(raw) > 16 * 50_000
            oxts = (ddir / "oxts" / "data" / f"{fn}.txt").read_text().split()
            assert len(oxts) == 30 and all(np.isfinite(float(x)) for x in oxts)
        for rel in ("image_02/timestamps.txt", "image_03/timestamps.txt",
                    "velodyne_points/timestamps.txt", "velodyne_points/timestamps_start.txt",
                    "velodyne_points/timestamps_end.txt", "oxts/timestamps.txt"):
            lines = (ddir / rel).read_text().splitlines()
            assert len(lines) == FRAMES
            stamps = [dt.datetime.strptime(s[:26], "%Y-%m-%d %H:%M:%S.%f") for s in lines]
            assert all(re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d{9}", s) for s in lines)
            assert all(0.05 < (b - a).total_seconds() < 0.15 for a, b in zip(stamps, stamps[1:]))
    # no stray temp files
    assert not [p for p in root.rglob("*") if ".tmp-" in p.name]


def test_calibration_files(world: SyntheticInfo):
    cdir = world.root / DATE
    cam = read_calib(cdir / "calib_cam_to_cam.txt")
    velo = read_calib(cdir / "calib_velo_to_cam.txt")
    imu = read_calib(cdir / "calib_imu_to_velo.txt")
    assert set(CAM_KEYS) <= set(cam)
    assert set(VELO_KEYS) <= set(velo)
    assert {"R", "T"} <= set(imu)
    assert isinstance(cam["calib_time"], str) and isinstance(velo["calib_time"], str)
    for key in CAM_KEYS[2:]:
        assert cam[key].shape == (SIZES[key.rsplit("_", 1)[0]],), key
    assert velo["R"].shape == (9,) and velo["T"].shape == (3,)
    assert velo["delta_f"].shape == (2,) and velo["delta_c"].shape == (2,)
    np.testing.assert_array_equal(cam["S_rect_02"], [1242.0, 375.0])
    np.testing.assert_allclose(cam["P_rect_02"], [721.5377, 0, 609.5593, 44.85728, 0, 721.5377,
                                                  172.854, 0.2163791, 0, 0, 1, 0.002745884])
    np.testing.assert_allclose(cam["P_rect_03"][3], -339.5242)
    np.testing.assert_allclose(velo["T"], [-4.069766e-03, -7.631618e-02, -2.717806e-01])
    # KITTI's %e formatting, e.g. "P_rect_02: 7.215377e+02 0.000000e+00 ..."
    text = (cdir / "calib_cam_to_cam.txt").read_text()
    assert re.search(r"^P_rect_02: 7\.215377e\+02 0\.000000e\+00 6\.095593e\+02 4\.485728e\+01 ",
                     text, re.M)
    # rotations are (nearly) orthonormal
    for Rm in (cam["R_rect_00"], velo["R"]):
        Rm = Rm.reshape(3, 3)
        np.testing.assert_allclose(Rm @ Rm.T, np.eye(3), atol=1e-4)


def test_annotated_gt(world: SyntheticInfo):
    for drive in world.drives:
        gt_dir = world.root / "data_depth_annotated" / "train" / drive / "proj_depth" / "groundtruth"
        assert world.annotated_frames[drive] == list(range(1, FRAMES - 1))
        for c in (2, 3):
            present = sorted(p.stem for p in (gt_dir / f"image_0{c}").glob("*.png"))
            assert present == [f"{f:010d}" for f in range(1, FRAMES - 1)]  # no first/last frame
            for stem in present:
                gt = np.array(Image.open(gt_dir / f"image_0{c}" / f"{stem}.png")).astype(np.int64)
                assert gt.shape == (H, W)
                dense = np.load(world.root / DATE / drive / "dense_depth" / f"image_0{c}" /
                                f"{stem}.npy")
                valid = gt > 0
                assert 0.12 < valid.mean() < 0.28  # "~20 % of pixels", like KITTI's improved GT
                assert not valid[: int(0.4 * H) - 1].any()  # only the lower ~60 %
                d = gt[valid] / 256.0
                assert d.max() < 80.0
                np.testing.assert_allclose(d, dense[valid], atol=0.5 / 256 + 1e-6)


# --- geometry -----------------------------------------------------------------------------------

@pytest.mark.parametrize("cam", [2, 3])
def test_velodyne_projection_matches_dense_depth(world: SyntheticInfo, cam: int):
    cdir = world.root / DATE
    cam_calib = read_calib(cdir / "calib_cam_to_cam.txt")
    velo_calib = read_calib(cdir / "calib_velo_to_cam.txt")
    for drive in world.drives:
        for f in range(FRAMES):
            pts = np.fromfile(cdir / drive / "velodyne_points" / "data" / f"{f:010d}.bin",
                              dtype="<f4").reshape(-1, 4)
            proj = project_velo(pts, cam_calib, velo_calib, cam)
            dense = np.load(cdir / drive / "dense_depth" / f"image_0{cam}" / f"{f:010d}.npy")
            hit = proj > 0
            assert hit.sum() > 8000, "too few lidar points in the image"
            on = dense[hit] > 0
            assert on.mean() >= 0.99, f"{drive} {f}: lidar hits on sky pixels"
            p, d = proj[hit][on], dense[hit][on]
            rel = np.abs(p - d) / d
            assert np.mean(rel < 0.02) >= 0.95, f"{drive} {f} cam {cam}: {np.mean(rel < 0.02):.3f}"
            # Lidar points *behind* the visible surface are parallax occlusions (the lidar sees
            # round a near car that the camera, 0.06 / 0.47 m away, does not): SPEC §2.4's raw
            # LiDAR error. A point clearly *in front of* it can only come from an edge pixel.
            assert np.mean((p - d) / d < -0.02) < 0.015
            # a one-pixel shift of the convention gives a median around 0.5 %
            assert np.median(rel) < 0.003


def test_lidar_scan_is_physical(world: SyntheticInfo):
    pts = np.fromfile(world.root / DATE / world.drives[0] / "velodyne_points" / "data" /
                      "0000000001.bin", dtype="<f4").reshape(-1, 4)
    rng = np.linalg.norm(pts[:, :3], axis=1)
    assert rng.max() < 120.1 and rng.min() > 1.0
    assert (pts[:, 0] < 0).mean() > 0.2  # a 360° scan: points behind the car are kept
    assert pts[:, 2].min() > -1.73 - 0.06  # nothing below the road
    road = np.abs(pts[:, 2] + 1.73) < 0.05
    assert road.mean() > 0.2
    assert 0.0 <= pts[:, 3].min() and pts[:, 3].max() <= 1.0 and pts[:, 3].std() > 0.03
    # elevation fan: −24.8° … +2°, 64 beams
    el = np.degrees(np.arcsin(pts[:, 2] / rng))
    assert el.min() > -25.2 and el.max() < 2.4


def test_images_are_textured_with_sky_on_top(world: SyntheticInfo):
    ddir = world.root / DATE / world.drives[0]
    for c in (2, 3):
        img = np.array(Image.open(ddir / f"image_0{c}" / "data" / "0000000001.png")).astype(float)
        dense = np.load(ddir / "dense_depth" / f"image_0{c}" / "0000000001.npy")
        assert img.std() > 20
        assert np.abs(np.diff(img, axis=1)).mean() > 2  # local texture, not flat colour fields
        sky = dense == 0
        assert 0.005 < sky.mean() < 0.5
        rows = np.nonzero(sky)[0]
        assert rows.max() < 0.55 * H  # above the horizon (rows ≈ 176-186: camera pitch and roll)
        assert img[sky][:, 2].mean() > img[sky][:, 0].mean()  # bluish
        # near road pixels at the bottom: depth grows upwards (perspective)
        col = dense[:, W // 2]
        assert col[-1] < col[-60] < col[-120]
    i2 = np.array(Image.open(ddir / "image_02" / "data" / "0000000001.png"))
    i3 = np.array(Image.open(ddir / "image_03" / "data" / "0000000001.png"))
    assert np.abs(i2.astype(int) - i3.astype(int)).mean() > 5  # a stereo pair, not one view twice


# --- splits -------------------------------------------------------------------------------------

def test_split_files(world: SyntheticInfo):
    sf = world.split_files
    line_re = re.compile(rf"{DATE}/({DATE}_drive_\d{{4}}_sync) (\d{{10}}) l")

    def parse(path: Path) -> list[tuple[str, int]]:
        out = []
        for line in path.read_text().splitlines():
            m = line_re.fullmatch(line)
            assert m, line
            out.append((m.group(1), int(m.group(2))))
        return out

    train, test = parse(sf["train"]), parse(sf["test"])
    train_d, test_d = {d for d, _ in train}, {d for d, _ in test}
    assert train_d and test_d and not train_d & test_d
    assert train_d | test_d == set(world.drives)
    assert sorted(test_d) == world.drives[-len(test_d):]  # the last drives are held out
    lab_d = {line.split("/", 1)[1] for line in sf["labeled_drives"].read_text().splitlines()}
    assert lab_d and lab_d <= train_d
    assert lab_d == set(world.labeled_drives)
    labeled, unlabeled = parse(sf["labeled"]), parse(sf["unlabeled"])
    assert {d for d, _ in labeled} == lab_d and not {d for d, _ in unlabeled} & lab_d
    for drive, f in train + test:
        for c in (2, 3):
            assert (world.root / DATE / drive / f"image_0{c}" / "data" / f"{f:010d}.png").exists()
    for drive, f in labeled:  # labeled frames all have annotated GT
        assert (world.root / "data_depth_annotated" / "train" / drive / "proj_depth" /
                "groundtruth" / "image_02" / f"{f:010d}.png").exists()


def test_split_proportions_for_default_world():
    from mde.synthetic.generate import choose_splits, drive_name

    train, test, labeled = choose_splits([drive_name(k) for k in range(8)])
    assert (len(train), len(test), len(labeled)) == (6, 2, 2)
    assert set(labeled) <= set(train)


# --- determinism and resume ----------------------------------------------------------------------

def test_deterministic_same_seed_in_any_number_of_processes(world: SyntheticInfo, tmp_path: Path):
    """The module's world rendered in this process; again with its drives in 2 processes."""
    again = make_synthetic(tmp_path / "again", drives=DRIVES, frames=FRAMES, seed=0, progress=False, workers=2)
    a, b = _files(world.root), _files(again.root)
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    assert (again.files_written, again.frames_rendered) == (world.files_written, world.frames_rendered)


def test_frames_do_not_depend_on_world_size(world: SyntheticInfo, tmp_path: Path):
    small = make_synthetic(tmp_path / "small", drives=1, frames=2, seed=0, progress=False)
    ddir_a, ddir_b = world.root / DATE / world.drives[0], small.root / DATE / small.drives[0]
    files = [p.relative_to(ddir_b) for p in ddir_b.rglob("*") if p.is_file()
             and "timestamps" not in p.name]
    assert len(files) == 2 * 6
    for rel in files:
        assert (ddir_a / rel).read_bytes() == (ddir_b / rel).read_bytes(), rel


def test_different_seed_differs(world: SyntheticInfo, tmp_path: Path):
    other = make_synthetic(tmp_path / "other", drives=1, frames=1, seed=1, annotated=False,
                           progress=False)
    rel = Path(DATE) / world.drives[0] / "image_02" / "data" / "0000000000.png"
    assert (world.root / rel).read_bytes() != (other.root / rel).read_bytes()
    vel = Path(DATE) / world.drives[0] / "velodyne_points" / "data" / "0000000000.bin"
    assert (world.root / vel).read_bytes() != (other.root / vel).read_bytes()
    assert not (other.root / "data_depth_annotated").exists()


def test_resume_recreates_missing_files(world: SyntheticInfo, tmp_path: Path):
    root = tmp_path / "copy"
    shutil.copytree(world.root, root)
    ddir = root / DATE / world.drives[1]
    img = ddir / "image_03" / "data" / "0000000001.png"
    gt = (root / "data_depth_annotated" / "train" / world.drives[1] / "proj_depth" /
          "groundtruth" / "image_02" / "0000000001.png")
    velo = ddir / "velodyne_points" / "data" / "0000000002.bin"
    kept = ddir / "image_02" / "data" / "0000000001.png"
    originals = {p: p.read_bytes() for p in (img, gt, velo)}
    for p in originals:
        p.unlink()
    # what a run killed mid-write leaves behind: a half-written hidden temp file
    leftover = img.with_name(f".{img.name}.tmp-424242")
    leftover.write_bytes(b"\x89PNG truncated")
    kept_mtime = kept.stat().st_mtime_ns

    info = make_synthetic(root, drives=DRIVES, frames=FRAMES, seed=0, progress=False)
    assert info.frames_rendered == 2  # frame 1 (image + GT) and frame 2 (scan) only
    for p, data in originals.items():
        assert p.read_bytes() == data, p
    assert kept.stat().st_mtime_ns == kept_mtime  # existing files are not rewritten
    assert not leftover.exists()
    assert _files(root) == _files(world.root)


def test_refuses_to_mix_seeds(world: SyntheticInfo, tmp_path: Path):
    root = tmp_path / "copy"
    shutil.copytree(world.root, root)
    with pytest.raises(InputError, match="seed"):
        make_synthetic(root, drives=1, frames=1, seed=5, progress=False)


# --- CLI ----------------------------------------------------------------------------------------

def test_cli(world: SyntheticInfo, tmp_path: Path, capsys):
    parser = argparse.ArgumentParser(prog="mde make-synthetic")
    add_arguments(parser)
    help_text = parser.format_help()
    for word in ("--out", "--drives", "--frames", "--seed", "--no-annotated", "dense_depth",
                 "velodyne_points", "splits"):
        assert word in help_text
    assert "synthetic" in HELP
    root = tmp_path / "copy"
    shutil.copytree(world.root, root)  # everything already there: the run only checks/skips
    args = parser.parse_args(["--out", str(root), "--drives", "1", "--frames", "1",
                              "--no-progress"])
    assert args.annotated and args.seed == 0
    assert run(args) == 0
    assert "0 frames rendered" in capsys.readouterr().out
    # A mismatched seed is a clean error (exit 2, one line on stderr), not a traceback.
    assert mde_main(["make-synthetic", "--out", str(root), "--seed", "3", "--no-progress"]) == 2
    assert "mde make-synthetic: error:" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parser.parse_args([])  # --out is required
