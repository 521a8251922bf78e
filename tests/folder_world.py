"""A tiny hand-made dataset in mde's generic folder layout (docs/datasets.md), for the
prepare-folder tests: small images, a right camera, depth PNGs on some frames, lidar on all."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mde import _native

H, W = 12, 20
# Lidar x forward, y left, z up -> camera x right, y down, z forward (KITTI's axes).
T_CAM_LIDAR = [[0.0, -1.0, 0.0, 0.05], [0.0, 0.0, -1.0, -0.1], [1.0, 0.0, 0.0, -0.2], [0.0, 0.0, 0.0, 1.0]]


def calib(**over: object) -> dict[str, object]:
    doc: dict[str, object] = {"K": [[10.0, 0.0, 9.5], [0.0, 10.0, 5.5], [0.0, 0.0, 1.0]], "size": [H, W],
                              "baseline": 0.5, "T_cam_lidar": T_CAM_LIDAR}
    doc.update(over)
    return {k: v for k, v in doc.items() if v is not None}


def scan(rng: np.random.Generator, n: int = 300) -> bytes:
    pts = np.empty((n, 4), "<f4")
    pts[:, 0] = rng.uniform(2.0, 30.0, n)
    pts[:, 1] = rng.uniform(-6.0, 6.0, n)
    pts[:, 2] = rng.uniform(-2.0, 1.0, n)
    pts[:, 3] = rng.uniform(0.0, 1.0, n)
    return pts.tobytes()


def make_world(root: Path, sequences: tuple[str, ...] = ("seq_a", "seq_b", "seq_c"), frames: int = 4,
               seed: int = 0) -> Path:
    """``root`` with ``sequences``, each of ``frames`` frames 0000..: image/, image_right/,
    lidar/ on every frame, depth/ and depth_right/ on the inner frames."""
    rng = np.random.default_rng(seed)
    for s in sequences:
        d = root / s
        for sub in ("image", "image_right", "lidar", "depth", "depth_right"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        (d / "calib.json").write_text(json.dumps(calib()))
        for f in range(frames):
            stem = f"{f:04d}"
            for sub in ("image", "image_right"):
                _native.write_png(d / sub / f"{stem}.png", rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
            (d / "lidar" / f"{stem}.bin").write_bytes(scan(rng))
            if 0 < f < frames - 1:
                for sub in ("depth", "depth_right"):
                    depth = np.where(rng.random((H, W)) < 0.3, rng.integers(256, 20000, (H, W)), 0)
                    _native.write_png(d / sub / f"{stem}.png", depth.astype(np.uint16))
    return root
