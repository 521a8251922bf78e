#!/usr/bin/env python3
"""Benchmark: the Rust data core vs a plain PIL + numpy implementation, in the same run.

1. Per-frame lidar projection, one thread: mde's Rust core vs a vectorised numpy version.
2. End-to-end `prepare-kitti` images/s vs a plain PIL + numpy script doing the same work
   (decode the PNG, read and project the scan, resize image and sparse depth, write the image
   and a 16-bit PNG depth map per image), both on the same cores. The 9 sample frames are
   fed in several symlinked copies (--copies) so a run measures throughput, not start-up.
   Output bytes of both sides are reported: mde writes Arrow shards with prepare-kitti's
   default compression (zstd level 1, PREPARE_ZSTD_LEVEL in rust/mde-core/src/prepare.rs,
   on every column: images and depth alike), the baseline PNGs at PIL's default zlib level 6
   (``prepare_speedup``, ``size_ratio`` = mde bytes / baseline bytes). The two are not the same
   size, so the baseline is also timed at the fastest zlib level whose output is no larger than
   mde's (found by re-encoding its level-6 output; ``prepare_speedup_at_comparable_size``), and
   at level 0 (stored, larger than mde's output; ``prepare_speedup_vs_png_stored``): the two
   bracket mde's size.

Uses the real KITTI sample frames in ../shared/data (or --raw). Prints a table; the last line
is one JSON object with the figures. ``--quick``: one round over 2 copies.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
DATE = "2011_09_26"
MDE_ZSTD_LEVEL = 1  # PREPARE_ZSTD_LEVEL: what prepare-kitti writes without --compression-level
PIL_ZLIB_LEVEL = 6  # PIL's default PNG compress_level


def calib(raw: Path) -> dict[str, np.ndarray]:
    out = {}
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        for line in (raw / DATE / name).read_text().splitlines():
            k, v = line.split(":", 1)
            try:
                out[k] = np.array([float(x) for x in v.split()])
            except ValueError:
                pass
    return out


def np_matrix(c: dict[str, np.ndarray], cam: int) -> tuple[np.ndarray, int, int]:
    rt = np.eye(4)
    rt[:3, :3] = c["R"].reshape(3, 3)
    rt[:3, 3] = c["T"]
    rr = np.eye(4)
    rr[:3, :3] = c["R_rect_00"].reshape(3, 3)
    m = c[f"P_rect_0{cam}"].reshape(3, 4) @ rr @ rt
    w, h = c["S_rect_02"].astype(int)
    return m, int(w), int(h)


def np_project(pts: np.ndarray, m: np.ndarray, w: int, h: int, velo_x: bool = False) -> np.ndarray:
    """The usual vectorised numpy projection (closest point wins via a depth-sorted write)."""
    pts = pts[pts[:, 0] >= 0]
    im = pts[:, :3].astype(np.float64) @ m[:, :3].T + m[:, 3]
    u = np.round(im[:, 0] / im[:, 2]) - 1
    v = np.round(im[:, 1] / im[:, 2]) - 1
    d = pts[:, 0].astype(np.float64) if velo_x else im[:, 2]
    k = (u >= 0) & (v >= 0) & (u < w) & (v < h)
    u, v, d = u[k].astype(np.intp), v[k].astype(np.intp), d[k]
    order = np.argsort(-d, kind="stable")  # later writes win: write far → near
    out = np.zeros((h, w), np.float32)
    out[v[order], u[order]] = d[order]
    out[out < 0] = 0
    return out


def frames(raw: Path) -> list[tuple[str, str]]:
    return [
        (d.name, f.stem)
        for d in sorted((raw / DATE).glob("*_sync"))
        for f in sorted((d / "velodyne_points" / "data").glob("*.bin"))
    ]


def bench_projection(raw: Path, reps: int) -> dict[str, float]:
    from mde import _native

    c = calib(raw)
    m, w, h = np_matrix(c, 2)
    scans = [
        np.fromfile(raw / DATE / d / "velodyne_points" / "data" / f"{f}.bin", "<f4").reshape(-1, 4)
        for d, f in frames(raw)
    ]
    mat = _native.load_stereo_calib(raw / DATE, 2)["velo_to_image"]
    for s in scans:  # warm up, and check both agree
        a = _native.project_points(s, mat, w, h, "camera_z")
        b = np_project(s, m, w, h)
        assert np.array_equal(a > 0, b > 0) and np.allclose(a, b, rtol=1e-6), "implementations disagree"
    # Best round per implementation (as timeit advises: on a shared machine the minimum is the
    # least disturbed figure). Each side runs its rounds back to back, so neither inherits the
    # other's cache and heap state.
    def best_round(fn) -> float:
        best = float("inf")
        for _ in range(reps):
            t = time.perf_counter()
            for s in scans:
                fn(s)
            best = min(best, (time.perf_counter() - t) / len(scans))
        return best

    rust = best_round(lambda s: _native.project_points(s, mat, w, h, "camera_z"))
    ref = best_round(lambda s: np_project(s, m, w, h))
    return {"rust_ms": rust * 1e3, "numpy_ms": ref * 1e3, "points": float(np.mean([len(s) for s in scans]))}


# ---- the plain PIL + numpy pipeline --------------------------------------------------------

_C: dict = {}


def _baseline_one(job: tuple[str, str, str, str, bool, int]) -> None:
    raw, out, drive, frame_side, native, level = job
    raw_p, out_p = Path(raw), Path(out)
    frame, side = frame_side.split()
    cam = 2 if side == "l" else 3
    if cam not in _C:
        _C[cam] = np_matrix(calib(raw_p), cam)
    m, w, h = _C[cam]
    img = np.asarray(Image.open(raw_p / drive / f"image_0{cam}" / "data" / f"{frame}.png").convert("RGB"))
    pts = np.fromfile(raw_p / drive / "velodyne_points" / "data" / f"{frame}.bin", "<f4").reshape(-1, 4)
    depth = np_project(pts, m, w, h, velo_x=native)
    q = np.clip(np.round(depth * 256), 0, 65535).astype(np.uint16)
    if not native:
        img = np.asarray(Image.fromarray(img).resize((512, 256), Image.Resampling.BILINEAR))
        q = np.asarray(Image.fromarray(q).resize((512, 256), Image.Resampling.NEAREST))
    stem = f"{drive.replace('/', '_')}_{frame}_{side}"
    Image.fromarray(img).save(out_p / f"{stem}.png", compress_level=level)
    Image.fromarray(q).save(out_p / f"{stem}_depth.png", compress_level=level)


def replicate(raw: Path, out: Path, copies: int) -> Path:
    """A raw tree holding `copies` symlinked copies of each sample drive (drive numbers offset
    by 100 per copy): the same real frames, enough of them that throughput, not start-up,
    is measured."""
    date = out / DATE
    date.mkdir(parents=True)
    for f in (raw / DATE).glob("calib_*.txt"):
        (date / f.name).symlink_to(f.resolve())
    for d in sorted((raw / DATE).glob("*_sync")):
        n = int(d.name.split("_drive_")[1][:4])
        for k in range(copies):
            (date / f"{DATE}_drive_{n + 100 * k:04d}_sync").symlink_to(d.resolve())
    return out


def tree_bytes(d: Path) -> int:
    return sum(f.stat().st_size for f in d.rglob("*") if f.is_file())


def comparable_level(pngs: list[Path], target: float) -> tuple[int, float]:
    """The fastest zlib level (1 upward) whose re-encoding of ``pngs`` (the baseline's level-6
    output: decoding gives exactly the arrays it wrote) is at most ``target`` bytes, and those
    bytes; 9 (the smallest) if none is. Level 0 stores without compressing: never smaller."""
    import io

    ims = []
    for p in pngs:
        im = Image.open(p)
        im.load()
        ims.append(im)
    size = 0.0
    for level in range(1, 10):
        size = 0.0
        for im in ims:
            buf = io.BytesIO()
            im.save(buf, format="PNG", compress_level=level)
            size += buf.tell()
        if size <= target:
            return level, size
    return 9, size


def bench_end_to_end(raw: Path, workers: int, reps: int, copies: int, other_rows: int | None = None) -> dict[str, float]:
    from mde.kitti.prepare import PrepareConfig, prepare

    tmp = Path(tempfile.mkdtemp(prefix="mde-bench-"))
    sample_drives = sorted(d.name for d in (raw / DATE).glob("*_sync"))
    raw = replicate(raw, tmp / "raw", copies)
    fr = frames(raw)
    try:
        train = tmp / "train.txt"
        train.write_text("".join(f"{DATE}/{d} {f} l\n" for d, f in fr))
        test = tmp / "test.txt"
        test.write_text("".join(f"{DATE}/{d} {f} l\n" for d, f in fr))
        drives = tmp / "drives.txt"
        drives.write_text("".join(sorted({f"{DATE}/{d}\n" for d, _ in fr})))
        n_images = 2 * len(fr) + len(fr)  # labeled (both cameras) + test (left, native)

        def run_mde(out: Path, batch_rows: int | None = None) -> float:
            cfg = PrepareConfig(raw=raw, out=out, train_split=str(train), test_split=str(test),
                                labeled_drives=[line for line in drives.read_text().split()],
                                allow_overlap=True, workers=workers, progress=False, train_gt="raw")
            assert cfg.compression == "zstd" and cfg.compression_level is None  # the defaults: zstd level 1
            if batch_rows is not None:
                cfg = dataclasses.replace(cfg, batch_rows=batch_rows)  # the config is frozen
            t = time.perf_counter()
            prepare(cfg)
            return time.perf_counter() - t

        def run_base(out: Path, level: int) -> float:
            out.mkdir()
            jobs = [(str(raw), str(out), f"{DATE}/{d}", f"{f} {s}", False, level) for d, f in fr for s in "lr"]
            jobs += [(str(raw), str(out), f"{DATE}/{d}", f"{f} l", True, level) for d, f in fr]
            t = time.perf_counter()
            with mp.get_context("fork").Pool(workers) as pool:
                pool.map(_baseline_one, jobs, chunksize=1)
            return time.perf_counter() - t

        mde_times: list[float] = []
        base_times: list[float] = []
        cmp_times: list[float] = []
        stored_times: list[float] = []
        other_times: list[float] = []
        mde_bytes = base_bytes = stored_bytes = other_bytes = 0
        level, level_bytes = PIL_ZLIB_LEVEL, 0.0
        for r in range(reps):
            out, bout = tmp / f"mde-{r}", tmp / f"base-{r}"
            if other_rows is not None:  # the same prepare with other record batches, interleaved
                oout = tmp / f"other-{r}"
                other_times.append(run_mde(oout, other_rows))
                other_bytes = tree_bytes(oout)
                shutil.rmtree(oout)
            mde_times.append(run_mde(out))
            base_times.append(run_base(bout, PIL_ZLIB_LEVEL))
            if r == 0:
                mde_bytes, base_bytes = tree_bytes(out), tree_bytes(bout)
                # The copies are the same frames: probe on the files of the first copy (the
                # original drive numbers), against 1/copies of mde's bytes.
                probe = [p for p in sorted(bout.iterdir()) if any(f"_{d}_" in p.name for d in sample_drives)]
                assert len(probe) * copies == len(list(bout.iterdir())), "probe is not one copy"
                level, _ = comparable_level(probe, mde_bytes / copies)
            shutil.rmtree(out)
            shutil.rmtree(bout)
            cout, sout = tmp / f"cmp-{r}", tmp / f"stored-{r}"
            cmp_times.append(run_base(cout, level))
            stored_times.append(run_base(sout, 0))
            if r == 0:
                level_bytes, stored_bytes = tree_bytes(cout), tree_bytes(sout)
            shutil.rmtree(cout)
            shutil.rmtree(sout)
        return {
            "images": n_images,
            "mde_images_s": n_images / min(mde_times),
            "baseline_images_s": n_images / min(base_times),
            "mde_bytes": mde_bytes,
            "baseline_bytes": base_bytes,
            "comparable_level": level,
            "comparable_images_s": n_images / min(cmp_times),
            "comparable_bytes": level_bytes,
            "stored_images_s": n_images / min(stored_times),
            "stored_bytes": stored_bytes,
            **({"other_images_s": n_images / min(other_times), "other_bytes": other_bytes} if other_times else {}),
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _default_batch_rows() -> int:
    from mde.kitti.prepare import PrepareConfig

    return next(int(f.default) for f in dataclasses.fields(PrepareConfig) if f.name == "batch_rows")  # type: ignore[arg-type]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--raw", type=Path, default=ROOT.parent / "shared" / "data" / "kitti_raw_sample")
    ap.add_argument("--workers", type=int, default=min(len(os.sched_getaffinity(0)), 2))
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--copies", type=int, default=6,
                    help="symlinked copies of each sample drive for the end-to-end run (default 6: 162 images)")
    ap.add_argument("--quick", action="store_true", help="a short run: 1 round, 2 copies (54 images)")
    ap.add_argument("--compare-batch-rows", type=int, default=None, metavar="R",
                    help="also time mde with R-row record batches (interleaved), against the default layout")
    ap.add_argument("--scale", type=int, default=None, metavar="N",
                    help="instead: the full-size cost, a synthetic world at KITTI's native size fed as >= N train "
                         "frames (both cameras) and a native test list, extrapolated to the thesis's data "
                         "(tools/bench_prepare_scale.py)")
    ap.add_argument("--scale-rendered", type=int, default=96,
                    help="frames rendered for --scale (4 drives; symlinked copies make up N)")
    ap.add_argument("--pseudo-maps", type=int, default=256, help="maps of the pseudo-label part of --scale")
    a = ap.parse_args()
    if a.quick:
        a.reps, a.copies = 1, 2
    if not (a.raw / DATE).is_dir():
        print(f"no KITTI sample at {a.raw}", file=sys.stderr)
        return 2
    if a.scale is not None:
        return main_scale(a)
    p = bench_projection(a.raw, reps=10 * a.reps)
    e = bench_end_to_end(a.raw, a.workers, a.reps, a.copies, a.compare_batch_rows)
    proj_x = p["numpy_ms"] / p["rust_ms"]
    e2e_x = e["mde_images_s"] / e["baseline_images_s"]
    cmp_x = e["mde_images_s"] / e["comparable_images_s"]
    size_x = e["mde_bytes"] / e["baseline_bytes"]
    cmp_size_x = e["mde_bytes"] / e["comparable_bytes"]
    stored_x = e["mde_images_s"] / e["stored_images_s"]
    stored_size_x = e["mde_bytes"] / e["stored_bytes"]
    lv = e["comparable_level"]
    mb = 1e6
    print(f"{'measure':<58}{'mde':>10}{'baseline':>10}{'speed-up':>10}")
    print(f"{'projection per frame, 1 thread (ms)':<58}{p['rust_ms']:>10.2f}{p['numpy_ms']:>10.2f}{proj_x:>9.1f}x")
    print(f"{f'prepare-kitti end to end, {a.workers} workers (img/s), PNG zlib {PIL_ZLIB_LEVEL}':<58}"
          f"{e['mde_images_s']:>10.1f}{e['baseline_images_s']:>10.1f}{e2e_x:>9.1f}x")
    print(f"{f'  same, baseline PNG zlib {lv} (comparable size)':<58}"
          f"{e['mde_images_s']:>10.1f}{e['comparable_images_s']:>10.1f}{cmp_x:>9.1f}x")
    print(f"{'  same, baseline PNG zlib 0 (stored, larger than mde)':<58}"
          f"{e['mde_images_s']:>10.1f}{e['stored_images_s']:>10.1f}{stored_x:>9.1f}x")
    print(f"{'output MB per run, PNG zlib %d' % PIL_ZLIB_LEVEL:<58}{e['mde_bytes'] / mb:>10.1f}"
          f"{e['baseline_bytes'] / mb:>10.1f}{size_x:>9.2f}x size")
    print(f"{f'output MB per run, PNG zlib {lv}':<58}{e['mde_bytes'] / mb:>10.1f}"
          f"{e['comparable_bytes'] / mb:>10.1f}{cmp_size_x:>9.2f}x size")
    print(f"{'output MB per run, PNG zlib 0':<58}{e['mde_bytes'] / mb:>10.1f}"
          f"{e['stored_bytes'] / mb:>10.1f}{stored_size_x:>9.2f}x size")
    print(f"(mde: Arrow shards at prepare-kitti's default zstd level {MDE_ZSTD_LEVEL}, images and depth alike; "
          f"baseline: RGB + 16-bit depth PNGs; zlib {lv} is the fastest level whose output is no larger than mde's. "
          f"{e['images']} images per run: both cameras at 256x512 + native test GT, the {len(frames(a.raw))} sample "
          f"frames in {a.copies} symlinked copies; best of {a.reps}; {p['points']:.0f} points per scan)")
    print(json.dumps({
        "projection_rust_ms": round(p["rust_ms"], 3), "projection_numpy_ms": round(p["numpy_ms"], 3),
        "projection_speedup": round(proj_x, 2), "prepare_mde_images_s": round(e["mde_images_s"], 2),
        "prepare_baseline_images_s": round(e["baseline_images_s"], 2), "prepare_speedup": round(e2e_x, 2),
        "mde_zstd_level": MDE_ZSTD_LEVEL, "baseline_zlib_level": PIL_ZLIB_LEVEL,
        "prepare_mde_bytes": e["mde_bytes"], "prepare_baseline_bytes": e["baseline_bytes"],
        "size_ratio": round(size_x, 3),
        "comparable_zlib_level": lv, "prepare_baseline_comparable_images_s": round(e["comparable_images_s"], 2),
        "prepare_baseline_comparable_bytes": int(e["comparable_bytes"]), "comparable_size_ratio": round(cmp_size_x, 3),
        "prepare_speedup_at_comparable_size": round(cmp_x, 2),
        "prepare_baseline_stored_images_s": round(e["stored_images_s"], 2),
        "prepare_baseline_stored_bytes": e["stored_bytes"], "stored_size_ratio": round(stored_size_x, 3),
        "prepare_speedup_vs_png_stored": round(stored_x, 2),
        **({f"prepare_mde_batch_rows_{a.compare_batch_rows}_images_s": round(e["other_images_s"], 2),
            f"prepare_mde_batch_rows_{a.compare_batch_rows}_bytes": e["other_bytes"],
            f"prepare_default_layout_vs_batch_rows_{a.compare_batch_rows}_speedup":
                round(e["mde_images_s"] / e["other_images_s"], 3)} if "other_images_s" in e else {}),
        "batch_rows": _default_batch_rows(),
        "workers": a.workers, "images_per_run": e["images"], "copies": a.copies,
        "load_avg_1m_at_end": round(os.getloadavg()[0], 2),
    }))
    return 0


def main_scale(a: argparse.Namespace) -> int:
    from bench_prepare_scale import bench_scale

    r = bench_scale(a.scale, a.scale_rendered, a.workers, a.raw, a.pseudo_maps)
    e = r["extrapolation"]
    print(f"prepare-kitti at native size: {r['scale_frames']} train frames ({r['train_images']} images, "
          f"{r['scale_rendered_frames']} rendered in {r['scale_copies']} copies), {r['test_images']} native test images; "
          f"{a.workers} workers, batch_rows {r['batch_rows']}")
    print(f"  train: {r['train_images_s']} images/s ({r['train_wall_s']} s); test: {r['test_images_s']} images/s "
          f"({r['test_wall_s']} s); input {r['input_bytes_per_frame'] / 1e6:.2f} MB per frame")
    print(f"  bytes per image, synthetic: {r['bytes_per_image_synthetic']}; real sample: {r['bytes_per_image_real_sample']}")
    print(f"  pseudo-labels per map: {r['pseudo']}")
    for k, v in e.items():
        print(f"  {k:<40} {v}")
    print(json.dumps(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
