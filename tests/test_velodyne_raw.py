"""An outside reference for the projection (issue 15 item 6): KITTI's own projected scan
(`velodyne_raw` of the depth-completion data) against mde's single-scan projection.

KITTI built its scans differently from a plain single-scan projection (SPEC §2.3: 67 % of its
pixels have a projected point of ours within 1 px and 0.1 m, 77 % within 0.3 m, 7 % coincide
exactly), so this cannot pin the convention; it records the agreement, and a change of
convention or of calibration handling moves it far outside the band.
"""

from __future__ import annotations

import numpy as np
import pytest

DRIVE = "2011_09_26_drive_0001_sync"


def _agreement(ours: np.ndarray, kitti: np.ndarray, tol_m: float) -> float:
    """Share of KITTI's valid pixels with a point of ours in their 3×3 neighbourhood within tol_m."""
    h, w = kitti.shape
    pad = np.pad(ours, 1)
    ys, xs = np.nonzero(kitti > 0)
    ok = np.zeros(len(ys), bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            cand = pad[ys + 1 + dy, xs + 1 + dx]
            ok |= (cand > 0) & (np.abs(cand - kitti[ys, xs]) <= tol_m)
    return float(ok.mean())


@pytest.mark.parametrize("camera", [2, 3])
def test_projection_agrees_with_kittis_velodyne_raw(kitti_raw, kitti_annotated, camera):
    from mde import _native

    date = kitti_raw / "2011_09_26"
    scan = _native.read_velodyne(date / DRIVE / "velodyne_points" / "data" / "0000000005.bin")
    ours = _native.project_velodyne(scan, date, camera, mode="camera_z")
    png = (kitti_annotated / "data_depth_velodyne" / "train" / DRIVE / "proj_depth" / "velodyne_raw"
           / f"image_0{camera}" / "0000000005.png")
    kitti = _native.read_depth_png(png).astype(np.float32) / 256.0
    assert ours.shape == kitti.shape
    n_kitti, n_ours = int((kitti > 0).sum()), int((ours > 0).sum())
    # similar densities: the same scan, the same image
    assert 0.8 < n_ours / n_kitti < 1.25, (n_ours, n_kitti)
    near = _agreement(ours, kitti, 0.1)
    loose = _agreement(ours, kitti, 0.3)
    exact = float(((ours > 0) & (kitti > 0) & (np.abs(ours - kitti) <= 1 / 256)).sum() / n_kitti)
    # SPEC §2.3 measured 67 % / 77 % / 7 % on image_02; a flipped axis, the other camera's
    # calibration or velo_x instead of camera z would drop the first far below 0.5.
    assert 0.55 < near < 0.8, near
    assert loose > near and 0.65 < loose < 0.9, loose
    assert exact < 0.2, exact
    # The wrong camera's calibration breaks the agreement: the check can fail.
    other = _native.project_velodyne(scan, date, 5 - camera, mode="camera_z")
    assert _agreement(other, kitti, 0.1) < 0.5 * near
    # ... and so does lidar-forward x in place of camera z (the raw Eigen test GT's convention).
    velo_x = _native.project_velodyne(scan, date, camera, mode="velo_x")
    assert _agreement(velo_x, kitti, 0.1) < 0.2
