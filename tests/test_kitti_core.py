"""The Rust data core against independent numpy implementations, on the real KITTI frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mde import _native

DATE = "2011_09_26"


def real_frames(raw: Path) -> list[tuple[str, str]]:
    out = []
    for drive in sorted((raw / DATE).glob("*_sync")):
        for f in sorted((drive / "velodyne_points" / "data").glob("*.bin")):
            out.append((drive.name, f.stem))
    return out


# ---- an independent numpy reference, written from SPEC §2.3 -------------------------------

def np_calib(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        k, v = line.split(":", 1)
        try:
            out[k] = np.array([float(x) for x in v.split()])
        except ValueError:
            pass
    return out


def np_project(raw: Path, drive: str, frame: str, cam: int, mode: str) -> np.ndarray:
    c2c = np_calib(raw / DATE / "calib_cam_to_cam.txt")
    v2c = np_calib(raw / DATE / "calib_velo_to_cam.txt")
    rt = np.eye(4)
    rt[:3, :3] = v2c["R"].reshape(3, 3)
    rt[:3, 3] = v2c["T"]
    rr = np.eye(4)
    rr[:3, :3] = c2c["R_rect_00"].reshape(3, 3)
    p = c2c[f"P_rect_0{cam}"].reshape(3, 4)
    w, h = c2c["S_rect_02"].astype(int)
    m = (p @ rr) @ rt
    pts = np.fromfile(raw / DATE / drive / "velodyne_points" / "data" / f"{frame}.bin", "<f4").reshape(-1, 4)
    pts = pts[pts[:, 0] >= 0].astype(np.float64)
    hom = np.c_[pts[:, :3], np.ones(len(pts))]
    im = hom @ m.T
    u = np.round(im[:, 0] / im[:, 2]) - 1
    v = np.round(im[:, 1] / im[:, 2]) - 1
    d = im[:, 2] if mode == "camera_z" else pts[:, 0]
    keep = (u >= 0) & (v >= 0) & (u < w) & (v < h)
    u, v, d = u[keep].astype(int), v[keep].astype(int), d[keep]
    out = np.full((h, w), np.inf)
    np.minimum.at(out, (v, u), d)
    out[np.isinf(out)] = 0
    out[out < 0] = 0
    return out


@pytest.mark.parametrize("cam", [2, 3])
@pytest.mark.parametrize("mode", ["camera_z", "velo_x"])
def test_projection_equals_numpy_on_every_real_frame(kitti_raw, cam, mode):
    frames = real_frames(kitti_raw)
    assert len(frames) >= 9
    for drive, frame in frames:
        pts = _native.read_velodyne(kitti_raw / DATE / drive / "velodyne_points" / "data" / f"{frame}.bin")
        ours = _native.project_velodyne(pts, kitti_raw / DATE, cam, mode)
        ref = np_project(kitti_raw, drive, frame, cam, mode)
        assert ours.shape == ref.shape == (375, 1242)
        np.testing.assert_array_equal(ours > 0, ref > 0, err_msg=f"{drive} {frame} cam {cam} {mode}: pixel sets differ")
        np.testing.assert_allclose(ours, ref, rtol=1e-6, atol=1e-6)


def test_sample_frame_point_count(kitti_raw):
    pts = _native.read_velodyne(kitti_raw / DATE / "2011_09_26_drive_0001_sync/velodyne_points/data/0000000005.bin")
    assert pts.shape[1] == 4 and pts.dtype == np.float32
    n = int((_native.project_velodyne(pts, kitti_raw / DATE, 2, "camera_z") > 0).sum())
    assert 18_800 < n < 19_500  # SPEC §2.3: ≈ 19.1k in-image points


def test_calibration_keys(kitti_raw):
    c = _native.read_calib(kitti_raw / DATE / "calib_cam_to_cam.txt")
    assert isinstance(c["calib_time"], str)
    for x in range(4):
        for k in ("S", "K", "D", "R", "T", "S_rect", "R_rect", "P_rect"):
            assert f"{k}_0{x}" in c
    assert c["P_rect_02"][0] == pytest.approx(721.5377)
    s = _native.load_stereo_calib(kitti_raw / DATE, 3)
    assert (s["width"], s["height"]) == (1242, 375)
    # camera 3 sits ≈ 0.54 m right of camera 2
    s2 = _native.load_stereo_calib(kitti_raw / DATE, 2)
    assert s["baseline_to_cam0"] - s2["baseline_to_cam0"] == pytest.approx(0.537, abs=0.01)


def test_png_decoding_matches_pil(kitti_raw, kitti_annotated):
    img_p = kitti_raw / DATE / "2011_09_26_drive_0001_sync/image_02/data/0000000005.png"
    np.testing.assert_array_equal(_native.read_rgb_png(img_p), np.asarray(Image.open(img_p).convert("RGB")))
    gt = kitti_annotated / "data_depth_annotated/train/2011_09_26_drive_0001_sync/proj_depth/groundtruth"
    for cam, valid in (("image_02", 90_839), ("image_03", 85_989)):
        d = _native.read_depth_png(gt / cam / "0000000005.png")
        assert d.dtype == np.uint16 and d.shape == (375, 1242)
        np.testing.assert_array_equal(d, np.asarray(Image.open(gt / cam / "0000000005.png")).astype(np.uint16))
        assert int((d > 0).sum()) == valid
        assert d.max() / 256 == pytest.approx(84.9, abs=0.1)  # both cameras: 84.89 m


def np_sparse_nearest(src: np.ndarray, h: int, w: int) -> np.ndarray:
    sh, sw = src.shape
    out = np.zeros((h, w), src.dtype)
    for i in range(h):
        r0, r1 = int(np.floor(i * sh / h)), int(np.ceil((i + 1) * sh / h))
        r0 = min(r0, sh - 1); r1 = min(max(r1, r0 + 1), sh)
        for j in range(w):
            c0, c1 = int(np.floor(j * sw / w)), int(np.ceil((j + 1) * sw / w))
            c0 = min(c0, sw - 1); c1 = min(max(c1, c0 + 1), sw)
            block = src[r0:r1, c0:c1]
            rr, cc = np.nonzero(block > 0)
            if len(rr) == 0:
                continue
            cy, cx = (i + 0.5) * sh / h, (j + 0.5) * sw / w
            d2 = (rr + r0 + 0.5 - cy) ** 2 + (cc + c0 + 0.5 - cx) ** 2
            k = int(np.argmin(d2))  # first minimum in row-major order
            out[i, j] = block[rr[k], cc[k]]
    return out


def test_sparse_resize_equals_numpy_and_never_blends(kitti_annotated):
    gt = kitti_annotated / "data_depth_annotated/train/2011_09_26_drive_0001_sync/proj_depth/groundtruth/image_02/0000000005.png"
    d = _native.read_depth_png(gt)
    crop = d[150:310, 300:620]  # keep the pure-Python reference quick
    ours = _native.resize_depth(crop, 64, 128, "nearest")
    np.testing.assert_array_equal(ours, np_sparse_nearest(crop, 64, 128))
    full = _native.resize_depth(d, 256, 512, "nearest")
    assert set(np.unique(full)) <= set(np.unique(d))
    mn = _native.resize_depth(d.astype(np.float32) / 256, 128, 256, "min")
    assert set(np.unique(mn)) <= set(np.unique(d.astype(np.float32) / 256))


def test_image_resize_close_to_pil(kitti_raw):
    p = kitti_raw / DATE / "2011_09_26_drive_0001_sync/image_02/data/0000000005.png"
    img = _native.read_rgb_png(p)
    ours = _native.resize_image(img, 256, 512, "bilinear").astype(int)
    ref = np.asarray(Image.fromarray(img).resize((512, 256), Image.Resampling.BILINEAR)).astype(int)
    assert ours.shape == (256, 512, 3)
    assert np.abs(ours - ref).max() <= 2
    area = _native.resize_image(img, 125, 414, "area").astype(float)
    ref_area = img[:375, :1242].reshape(125, 3, 414, 3, 3).mean(axis=(1, 3))
    assert np.abs(area - ref_area).max() <= 1.0


def test_crop_boxes_all_dates():
    table = {
        (375, 1242): ((153, 371, 44, 1197), (124, 342), (23, 13)),
        (370, 1224): ((151, 366, 43, 1180), (122, 337), (18, 4)),
        (374, 1238): ((152, 370, 44, 1193), (124, 341), (22, 11)),
        (370, 1226): ((151, 366, 44, 1181), (122, 337), (18, 5)),
        (376, 1241): ((153, 372, 44, 1196), (124, 343), (24, 12)),
    }
    for (h, w), (g, e, kb) in table.items():
        assert _native.crop_box("garg", h, w) == g
        assert _native.crop_box("eigen", h, w)[:2] == e
        t, b, l, r = _native.crop_box("kb", h, w)
        assert (t, l, b - t, r - l) == (*kb, 352, 1216)


def test_synthetic_projection_matches_exact_depth(synthetic_world):
    """Rust projection of the ray-cast scan vs the scene's exact depth at each hit pixel."""
    date = synthetic_world / DATE
    checked = 0
    for drive in sorted(date.glob("*_sync")):
        for binf in sorted((drive / "velodyne_points" / "data").glob("*.bin"))[:2]:
            pts = _native.read_velodyne(binf)
            for cam in (2, 3):
                proj = _native.project_velodyne(pts, date, cam, "camera_z")
                dense = np.load(drive / "dense_depth" / f"image_0{cam}" / f"{binf.stem}.npy")
                hit = proj > 0
                assert hit.sum() > 5_000
                assert (dense[hit] > 0).mean() > 0.99
                rel = np.abs(proj[hit] - dense[hit]) / np.maximum(dense[hit], 1e-6)
                assert np.median(rel) < 0.005
                assert (rel < 0.02).mean() > 0.93
                checked += 1
    assert checked >= 8
