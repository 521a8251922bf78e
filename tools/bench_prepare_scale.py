"""``tools/bench_prepare.py --scale N``: the full-size cost of prepare-kitti and of one
pseudo-label generation, measured at KITTI's native size and extrapolated to the thesis's data.

* A synthetic world (mde.synthetic: KITTI's raw layout, 1242×375 PNGs for both cameras, velodyne
  scans, the real 2011_09_26 calibration) is rendered once, ``--scale-rendered`` frames, and fed
  as symlinked drive copies (as the end-to-end run does) until the train list holds ≥ N frames.
  The inputs of the copies are the same files, so they are read from the page cache: the
  figures are prepare's own work, not the disk's (the input bytes per frame are reported).
* prepare-kitti with its defaults (zstd-1, 1-row record batches, 256×512, both cameras, labeled
  : unlabeled : val = 1 : 6 : 1 by frame, raw-lidar GT) over the train list, then over a test list
  at native size (raw velo_x GT), each timed whole: images/s and bytes per image per split.
* One pseudo-label generation's own work, per map: reading the unlabeled images (mde.format's
  SplitRows, as ``mde pseudo-label`` does), encoding and writing the maps (PseudoWriter: zstd
  per cell), and one B7 forward pass on CPU (the teacher), at 256×512.
* The extrapolation: the thesis's 46,316 train images (5,790 + 34,736 + 5,790), the Eigen test
  split (697 raw + 652 improved-GT images, the latter costed as the raw ones) and 34,736 maps, in
  minutes on N cores (measured rate per worker × N: linear scaling assumed) and GB on disk,
  with the bytes per image of both the synthetic and the real sample frames.
"""

from __future__ import annotations

import math
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_prepare import DATE, replicate

THESIS_IMAGES = {"labeled": 5790, "unlabeled": 34736, "val": 5790, "test": 697, "test-annotated": 652}
PSEUDO_MAPS = 34736
CORES = (2, 8, 16)
TEST_FRAMES = 300  # native test images timed (the Eigen split has 697 + 652)


def _lists(raw: Path, tmp: Path, train_drives: list[str], test_drives: list[str], test_frames: int) -> tuple[Path, Path]:
    def frames(drives: list[str]) -> list[str]:
        return [f"{DATE}/{d} {f.stem}" for d in drives
                for f in sorted((raw / DATE / d / "velodyne_points" / "data").glob("*.bin"))]

    train, test = tmp / "train.txt", tmp / "test.txt"
    train.write_text("".join(f"{k} l\n" for k in frames(train_drives)))
    test.write_text("".join(f"{k} l\n" for k in frames(test_drives)[:test_frames]))
    return train, test


def _prepare(raw: Path, out: Path, train: Path, test: Path, workers: int) -> dict:
    from mde.kitti.prepare import PrepareConfig, prepare

    cfg = PrepareConfig(raw=raw, out=out, train_split=str(train), test_split=str(test), workers=workers,
                        progress=False, train_gt="raw", test_gt="raw")
    t = time.perf_counter()
    info = prepare(cfg)
    info["wall_s"] = time.perf_counter() - t
    info["bytes_per_image"] = {s: sum(f.stat().st_size for f in (out / s).glob("*.arrow")) / n
                               for s, n in info["counts"].items() if n}
    info["batch_rows"] = cfg.batch_rows
    return info


def _drives(raw: Path) -> list[str]:
    return sorted(d.name for d in (raw / DATE).glob("*_sync"))


def real_bytes(sample: Path, tmp: Path, workers: int) -> dict[str, float]:
    """Bytes per image of each split on the real sample frames (4 symlinked copies)."""
    raw = replicate(sample, tmp / "real-raw", 4)
    drives = _drives(raw)
    (tmp / "real-lists").mkdir()
    train, test = _lists(raw, tmp / "real-lists", drives, drives, 10**9)
    from mde.kitti.prepare import PrepareConfig, prepare

    out = tmp / "real-out"
    cfg = PrepareConfig(raw=raw, out=out, train_split=str(train), test_split=str(test), workers=workers,
                        progress=False, train_gt="raw", test_gt="raw", allow_overlap=True)
    info = prepare(cfg)
    return {s: sum(f.stat().st_size for f in (out / s).glob("*.arrow")) / n for s, n in info["counts"].items() if n}


def bench_pseudo(split: Path, world: Path, tmp: Path, maps: int) -> dict[str, float]:
    """Per map: SplitRows image reads, PseudoWriter encode + write (zstd cells), a B7 forward."""
    import torch

    from mde import _native
    from mde.format.rows import SplitRows
    from mde.format.shard_meta import ShardMeta
    from mde.model import create

    rows = SplitRows(split)
    n = min(maps, len(rows))
    t = time.perf_counter()
    for g in range(n):
        rows.image(g).sum()  # touch the pixels, as normalising them does
    read_s = (time.perf_counter() - t) / n
    # Realistic maps: the world's exact dense depth (camera z, smooth with occlusion edges),
    # nearest-resized to 256×512; sky (0) as the teacher's far range.
    dense = sorted(world.rglob("dense_depth/image_02/*.npy"))
    yy = (np.arange(256) * 375 // 256)[:, None]
    xx = (np.arange(512) * 1242 // 512)[None, :]
    depth = np.stack([np.load(dense[i % len(dense)])[yy, xx] for i in range(n)]).astype(np.float32)
    depth[depth <= 0] = 80.0
    keys = [f"k{i:06d}" for i in range(n)]
    meta = ShardMeta.synthetic_pseudo(height=256, width=512).to_metadata()
    p = tmp / "pseudo-00000-of-00001-00000.arrow"
    t = time.perf_counter()
    w = _native.PseudoWriter(str(p), 256, 512, compression="zstd", metadata=meta)
    for b in range(0, n, 8):  # mde pseudo-label writes one record batch per inference batch
        w.write(keys[b:b + 8], np.ascontiguousarray(depth[b:b + 8]))
    w.finish()
    write_s = (time.perf_counter() - t) / n
    model = create("effnet-b7-wasp").eval()
    x = torch.randn(2, 3, 256, 512)
    with torch.inference_mode():
        model(x)  # warm-up
        t = time.perf_counter()
        model(x)
        model_s = (time.perf_counter() - t) / 2
    return {"maps": n, "read_ms": 1e3 * read_s, "write_ms": 1e3 * write_s, "b7_forward_cpu_ms": 1e3 * model_s,
            "bytes_per_map": p.stat().st_size / n, "torch_threads": torch.get_num_threads()}


def bench_scale(frames: int, rendered: int, workers: int, sample: Path, pseudo_maps: int) -> dict:
    from mde.synthetic import make_synthetic

    tmp = Path(tempfile.mkdtemp(prefix="mde-bench-scale-"))
    try:
        drives, per_drive = 4, max(2, math.ceil(rendered / 4))
        t = time.perf_counter()
        info = make_synthetic(tmp / "world", drives=drives, frames=per_drive, annotated=False, progress=True)
        render_s = time.perf_counter() - t
        world_drives = info.drives
        train_per_copy = 3 * per_drive  # 3 train drives, 1 test drive
        copies = math.ceil(frames / train_per_copy)
        test_copies = max(1, math.ceil(TEST_FRAMES / per_drive))
        raw = replicate(tmp / "world", tmp / "raw", max(copies, test_copies))
        all_drives = _drives(raw)
        # A copy's drive number is the world's + 100·k: the last world drive's copies are the test drives.
        last = int(world_drives[-1].split("_drive_")[1][:4]) % 100
        is_test = [int(d.split("_drive_")[1][:4]) % 100 == last for d in all_drives]
        train_d = [d for d, t_ in zip(all_drives, is_test) if not t_][: 3 * copies]
        test_d = [d for d, t_ in zip(all_drives, is_test) if t_][:test_copies]
        per_frame_in = sum(f.stat().st_size for f in (tmp / "world").rglob("*")
                           if f.is_file() and "dense_depth" not in f.parts) / (drives * per_drive)
        (tmp / "la").mkdir()
        train, one_test = _lists(raw, tmp / "la", train_d, test_d, 1)
        a = _prepare(raw, tmp / "out-train", train, one_test, workers)
        (tmp / "lb").mkdir()
        one_train, test = _lists(raw, tmp / "lb", train_d[:1], test_d, 10**9)
        one_train.write_text(one_train.read_text().splitlines()[0] + "\n")
        b = _prepare(raw, tmp / "out-test", one_train, test, workers)
        ps = bench_pseudo(tmp / "out-train" / "unlabeled", tmp / "world", tmp, pseudo_maps)
        real = real_bytes(sample, tmp, workers)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    train_images = sum(v for k, v in a["counts"].items() if k not in ("test", "test-annotated"))
    train_rate = a["built_images"] / a["wall_s"]
    test_rate = b["built_images"] / b["wall_s"]
    syn_bytes = {**a["bytes_per_image"], "test": b["bytes_per_image"]["test"]}
    syn_bytes["test-annotated"] = syn_bytes["test"]
    real["test-annotated"] = real.get("test", float("nan"))
    n_train = sum(THESIS_IMAGES[k] for k in ("labeled", "unlabeled", "val"))
    n_test = THESIS_IMAGES["test"] + THESIS_IMAGES["test-annotated"]
    res = {
        "scale_frames": train_images // 2,
        "scale_rendered_frames": drives * per_drive, "scale_copies": copies, "render_s": round(render_s, 1),
        "input_bytes_per_frame": round(per_frame_in), "workers": workers, "batch_rows": a["batch_rows"],
        "train_images": train_images, "train_counts": a["counts"], "train_wall_s": round(a["wall_s"], 1),
        "train_images_s": round(train_rate, 2), "test_images": b["counts"].get("test", 0),
        "test_wall_s": round(b["wall_s"], 1), "test_images_s": round(test_rate, 2),
        "bytes_per_image_synthetic": {k: round(v) for k, v in syn_bytes.items()},
        "bytes_per_image_real_sample": {k: round(v) for k, v in real.items()},
        "pseudo": {k: round(v, 3) for k, v in ps.items()},
    }
    ext = {}
    for n in CORES:
        ext[f"thesis_train_minutes_{n}_cores"] = round(n_train / (train_rate / workers * n) / 60, 1)
        ext[f"eigen_test_minutes_{n}_cores"] = round(n_test / (test_rate / workers * n) / 60, 1)
    for tag, bpi in (("synthetic", syn_bytes), ("real", real)):
        ext[f"thesis_train_gb_{tag}"] = round(sum(THESIS_IMAGES[k] * bpi[k] for k in ("labeled", "unlabeled", "val")) / 1e9, 2)
        ext[f"eigen_test_gb_{tag}"] = round(sum(THESIS_IMAGES[k] * bpi[k] for k in ("test", "test-annotated")) / 1e9, 2)
    per_map_io_s = (ps["read_ms"] + ps["write_ms"]) / 1e3
    ext["pseudo_read_write_minutes"] = round(PSEUDO_MAPS * per_map_io_s / 60, 1)
    ext["pseudo_b7_cpu_minutes"] = round(PSEUDO_MAPS * ps["b7_forward_cpu_ms"] / 1e3 / 60, 1)
    ext["pseudo_gb"] = round(PSEUDO_MAPS * ps["bytes_per_map"] / 1e9, 2)
    res["extrapolation"] = ext
    return res
