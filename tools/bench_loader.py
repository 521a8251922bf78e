#!/usr/bin/env python
"""Benchmark the Rust shard loader against the common torch practice, on the same frames.

* ``mde.data.ShardLoader`` (augment="student": crop-rescale, rotation, flip, gamma, brightness,
  gain, saturation, ImageNet normalisation) with 1 and 2 threads, reading shards in the format
  ``mde prepare-kitti`` writes by default (zstd level 1 Arrow body compression, 16-row record
  batches), and uncompressed shards as a secondary figure;
* a ``torch.utils.data.DataLoader`` with ``num_workers`` = threads whose Dataset decodes the RGB
  PNG and the 16-bit depth PNG (PIL's default zlib level 6, the format KITTI ships) with PIL and
  does the same augmentation with PIL + numpy;
* the peak RSS of a fresh process streaming datasets of 1×, 2× and 4× the uncompressed shards
  (it must stay flat: the loader never holds more than the prefetched batches; compressed shards
  add a decoded-column cache bounded by ``cache_mb``).

The headline ``threads_N_speedup``, ``per_core_speedup`` and ``cpu_per_sample_speedup`` are the
zstd (default-format) shards against the PNG DataLoader, with a decoded-column cache smaller than
the data (a KITTI split is far larger than the default 256 MB cache, so nearly every sample
decompresses its record batch); ``zstd_cached_*_speedup`` are the same ratios when the bench's
small dataset sits in the default cache, ``uncompressed_*_speedup`` on uncompressed shards. Prints a table; the LAST line is one JSON object with the
figures. Default size: a few hundred 256×512 frames, a few minutes on 2 cores; ``--quick`` is
a smaller run (about a minute).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# numpy's OpenBLAS pool would otherwise spin idle threads in every process (both sides alike).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

# rust/mde-core/src/prepare.rs PREPARE_ZSTD_LEVEL: the level of `mde prepare-kitti`'s default zstd.
ZSTD_LEVEL = 1
MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)


# --- the torch baseline ---------------------------------------------------------------------------


class PngDataset:
    """KITTI-style files: RGB PNG + 16-bit depth PNG (metres·256), augmented like "student"."""

    def __init__(self, files: list[tuple[str, str]], seed: int = 0) -> None:
        self.files = files
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int):
        import torch
        from PIL import Image, ImageEnhance

        rng = random.Random((self.seed, self.epoch, i).__hash__())
        im = Image.open(self.files[i][0])
        im.load()
        d = Image.open(self.files[i][1])
        d.load()
        w, h = im.size
        if rng.random() < 0.5:  # crop-rescale, scale U(0.8, 1)
            s = rng.uniform(0.8, 1.0)
            cw, ch = round(s * w), round(s * h)
            left, top = rng.randrange(w - cw + 1), rng.randrange(h - ch + 1)
            box = (left, top, left + cw, top + ch)
            im = im.resize((w, h), Image.BILINEAR, box=box)
            d = d.resize((w, h), Image.NEAREST, box=box)
        angle = rng.uniform(-2.5, 2.5)
        im = im.rotate(angle, resample=Image.BILINEAR)
        d = d.rotate(angle, resample=Image.NEAREST)
        if rng.random() < 0.5:
            im = im.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
            d = d.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
        if rng.random() < 0.5:  # the colour block
            im = ImageEnhance.Color(im).enhance(rng.uniform(0.8, 1.2))
            x = np.asarray(im, np.float32) / 255.0
            x = x ** rng.uniform(0.9, 1.1)
            x = x * rng.uniform(0.8, 1.2)
            x = x * np.array([rng.uniform(0.8, 1.2) for _ in range(3)], np.float32)
            x = np.clip(x, 0.0, 1.0)
        else:
            x = np.asarray(im, np.float32) / 255.0
        x = ((x - MEAN) / STD).transpose(2, 0, 1)
        depth = np.asarray(d, np.float32)[None] / 256.0
        return {"image": torch.from_numpy(np.ascontiguousarray(x)), "depth": torch.from_numpy(depth.copy())}


def _worker_init(_: int) -> None:
    import torch

    torch.set_num_threads(1)


def _proc_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def bench_dataloader(files, workers: int, batch: int, epochs: int) -> tuple[float, float]:
    """(samples/s, CPU ms per sample over the main process and the workers)."""
    import torch
    from torch.utils.data import DataLoader

    torch.set_num_threads(1)
    ds = PngDataset(files)
    dl = DataLoader(ds, batch_size=batch, shuffle=True, num_workers=workers, drop_last=True,
                    persistent_workers=workers > 0, prefetch_factor=2 if workers else None,
                    worker_init_fn=_worker_init)
    for _ in dl:  # warm-up: starts the workers, fills the page cache
        pass
    pids = [w.pid for w in dl._iterator._workers] if workers else []
    c0 = time.process_time() + sum(_proc_cpu_s(p) for p in pids)
    n, t = 0, time.perf_counter()
    for _ in range(epochs):
        for b in dl:
            n += b["image"].shape[0]
    dt = time.perf_counter() - t
    cpu = time.process_time() + sum(_proc_cpu_s(p) for p in pids) - c0
    del dl
    return n / dt, 1000 * cpu / n


# --- the Rust loader ------------------------------------------------------------------------------


def bench_loader(split: Path, threads: int, batch: int, epochs: int, augment: str = "student",
                 cache_mb: int = 256) -> tuple[float, float]:
    """(samples/s, CPU ms per sample over all threads of this process)."""
    from mde.data import ShardLoader

    loader = ShardLoader(split, batch, augment=augment, threads=threads, prefetch=4, cache_mb=cache_mb)
    for _ in loader:  # warm-up (page cache, pool)
        pass
    n, t, c = 0, time.perf_counter(), time.process_time()
    for e in range(epochs):
        loader.set_epoch(e + 1)
        for b in loader:
            n += len(b["keys"])
    return n / (time.perf_counter() - t), 1000 * (time.process_time() - c) / n


RSS_CHILD = r"""
import json, sys


def status(field):
    # VmHWM/VmRSS of this process (ru_maxrss would include the parent's peak, inherited at exec).
    for line in open("/proc/self/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise KeyError(field)


from mde.data import ShardLoader

base = status("VmRSS")
loader = ShardLoader(sys.argv[1], 4, augment="student", threads=int(sys.argv[2]), prefetch=2)
opened = status("VmRSS")
n = 0
for b in loader:
    n += len(b["keys"])
print(json.dumps({"rows": n, "base_mb": base, "opened_mb": opened, "peak_mb": status("VmHWM")}))
"""


def peak_rss(split: Path, threads: int) -> dict:
    out = subprocess.run([sys.executable, "-c", RSS_CHILD, str(split), str(threads)], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


# --- data -----------------------------------------------------------------------------------------


def make_data(root: Path, n: int, h: int, w: int, shard_rows: int):
    from PIL import Image

    from mde.data.synth import synth_frame, write_split

    frames = [synth_frame(i, h, w, density=0.2) for i in range(n)]
    # prepare-kitti's default: zstd at level 1 (PREPARE_ZSTD_LEVEL, pyarrow's default level too),
    # 16-row record batches.
    write_split(root / "shards_zstd", n, h, w, shard_rows=shard_rows, batch_rows=16, frames=frames,
                compression="zstd")
    write_split(root / "shards", n, h, w, shard_rows=shard_rows, batch_rows=16, frames=frames)
    files = []
    (root / "png").mkdir()
    for i, (img, dep) in enumerate(frames):
        a, b = root / "png" / f"{i:06d}.png", root / "png" / f"{i:06d}_depth.png"
        Image.fromarray(img).save(a)
        Image.fromarray(dep).save(b)  # mode I;16: KITTI's 16-bit depth PNG
        files.append((str(a), str(b)))
    return frames, files


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--epochs", type=int, default=2, help="measured epochs per configuration")
    ap.add_argument("--shard-rows", type=int, default=64)
    ap.add_argument("--rss-scales", type=int, nargs="+", default=[1, 2, 4],
                    help="datasets of k × (frames / shard_rows) shards for the RSS check")
    ap.add_argument("--zstd-cache-mb", type=int, default=1,
                    help="decoded-column cache of the headline zstd run: smaller than the data, as for KITTI")
    ap.add_argument("--quick", action="store_true",
                    help="a short run: 96 frames, 1 measured epoch, RSS at 1× and 2×")
    ap.add_argument("--no-torch", action="store_true", help="skip the DataLoader baseline")
    ap.add_argument("--keep", type=Path, default=None, help="write the data here instead of a temp dir")
    args = ap.parse_args(argv)
    if args.quick:
        args.frames, args.epochs, args.rss_scales = min(args.frames, 96), 1, [1, 2]
        args.shard_rows = min(args.shard_rows, 32)

    import pyarrow as pa

    from mde import _native
    from mde.data.synth import write_split

    # write_split's zstd is pyarrow's default level; prepare-kitti writes PREPARE_ZSTD_LEVEL = 1.
    assert pa.Codec.default_compression_level("zstd") == ZSTD_LEVEL, "pyarrow's zstd level is not prepare's"
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="mde-bench-loader-") as tmp:
        root = args.keep or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        frames, files = make_data(root, args.frames, args.height, args.width, args.shard_rows)
        res: dict = {
            "frames": args.frames,
            "size": [args.height, args.width],
            "batch": args.batch,
            "augment": "student",
            "headline_shards": f"zstd level {ZSTD_LEVEL} (prepare-kitti's default)",
            "headline_cache_mb": args.zstd_cache_mb,
            "baseline_files": "PNG (RGB + 16-bit depth, PIL zlib level 6)",
            "build_profile": _native.build_profile,
            "cores": len(os.sched_getaffinity(0)),
            "load_avg_1m_at_start": round(os.getloadavg()[0], 2),
        }
        res["bytes_per_frame"] = {
            "zstd_shards": sum(f.stat().st_size for f in (root / "shards_zstd").glob("*.arrow")) / args.frames,
            "uncompressed_shards": sum(f.stat().st_size for f in (root / "shards").glob("*.arrow")) / args.frames,
            "png_files": sum(Path(p).stat().st_size for pair in files for p in pair) / args.frames,
        }
        rows: list[tuple[str, float, float | None]] = []
        t1 = args.threads[0]
        # zstd shards are read through an LRU cache of decoded record-batch columns (cache_mb,
        # default 256 MB). A KITTI training split (tens of GB decoded) is far larger than it, so a
        # shuffled epoch decompresses a whole record batch (16 rows) for nearly every sample: the
        # headline runs with a cache too small to hold any batch (--zstd-cache-mb, default 1).
        # The bench's own data would fit the default cache, which then decompresses each batch
        # once and serves the measured epochs from memory: reported as zstd_cached.
        configs = [("", "shards_zstd", args.zstd_cache_mb,
                    f"zstd-1 shards (prepare default), {args.zstd_cache_mb} MB cache"),
                   ("_zstd_cached", "shards_zstd", 256, "zstd-1 shards, all in the 256 MB cache"),
                   ("_uncompressed", "shards", 256, "uncompressed shards")]
        for sfx, d, cache, label in configs:
            for t in args.threads:
                r, cpu = bench_loader(root / d, t, args.batch, args.epochs, cache_mb=cache)
                res[f"loader_{t}t{sfx}_samples_s"], res[f"loader_{t}t{sfx}_cpu_ms_per_sample"] = r, cpu
                rows.append((f"ShardLoader, {t} thread(s), {label}", r, cpu))
        if not args.no_torch:
            for t in args.threads:
                r, cpu = bench_dataloader(files, t, args.batch, args.epochs)
                res[f"dataloader_{t}w_samples_s"], res[f"dataloader_{t}w_cpu_ms_per_sample"] = r, cpu
                rows.append((f"torch DataLoader, {t} worker(s), PIL + numpy from PNG files", r, cpu))
            for tag, sfx in (("", ""), ("zstd_cached_", "_zstd_cached"), ("uncompressed_", "_uncompressed")):
                for t in args.threads:
                    res[f"{tag}threads_{t}_speedup"] = (res[f"loader_{t}t{sfx}_samples_s"]
                                                        / res[f"dataloader_{t}w_samples_s"])
                # Per core: 1 loader thread against 1 DataLoader worker (wall), and CPU time per sample.
                res[f"{tag}per_core_speedup"] = (res[f"loader_{t1}t{sfx}_samples_s"]
                                                 / res[f"dataloader_{t1}w_samples_s"] / t1)
                res[f"{tag}cpu_per_sample_speedup"] = (res[f"dataloader_{t1}w_cpu_ms_per_sample"]
                                                       / res[f"loader_{t1}t{sfx}_cpu_ms_per_sample"])
        # Peak RSS streaming 1×, 2×, 4× the data (frames reused; new keys) in fresh processes, on
        # uncompressed shards: compressed ones add the LRU cache of decoded columns, which grows to
        # its cache_mb bound (256 MB) before it stays flat.
        per = args.frames // args.shard_rows
        res["peak_rss_mb"] = {}
        for k in args.rss_scales:
            d = root / f"rss_{k}x"
            n = args.frames * k
            write_split(d, n, args.height, args.width, shard_rows=args.shard_rows, batch_rows=16,
                        frames=[frames[i % len(frames)] for i in range(n)])
            m = peak_rss(d, args.threads[0])
            gb = sum(f.stat().st_size for f in d.glob("*.arrow")) / 2**30
            res["peak_rss_mb"][f"{k}x"] = {"shards": per * k, "rows": n, "dataset_gb": round(gb, 3),
                                           "peak_mb": round(m["peak_mb"], 1), "after_import_mb": round(m["base_mb"], 1),
                                           "after_open_mb": round(m["opened_mb"], 1)}
            rows.append((f"peak RSS streaming {per * k} uncompressed shards ({gb:.2f} GB)", m["peak_mb"], None))
        peaks = [v["peak_mb"] for v in res["peak_rss_mb"].values()]
        res["rss_growth_mb"] = round(max(peaks) - min(peaks), 1)
        res["load_avg_1m_at_end"] = round(os.getloadavg()[0], 2)
        res["seconds"] = round(time.perf_counter() - t0, 1)

    print(f"\nloader benchmark: {args.frames} frames {args.height}x{args.width}, batch {args.batch}, "
          f"augment=student, {res['cores']} cores (load {res['load_avg_1m_at_start']} → {res['load_avg_1m_at_end']}), "
          f"native build {res['build_profile']}")
    bpf = res["bytes_per_frame"]
    print(f"mde reads {res['headline_shards']} shards ({bpf['zstd_shards'] / 1024:.0f} KiB/frame; uncompressed "
          f"{bpf['uncompressed_shards'] / 1024:.0f} KiB/frame); the DataLoader reads {res['baseline_files']} "
          f"({bpf['png_files'] / 1024:.0f} KiB/frame). Headline speed-ups: zstd shards, cache smaller than the "
          f"data ({res['headline_cache_mb']} MB, as for a KITTI-sized split), vs PNG.")
    print(f"{'configuration':<64} {'value':>16} {'CPU/sample':>12}")
    for name, v, cpu in rows:
        unit = "MB" if name.startswith("peak") else "samples/s"
        print(f"{name:<64} {v:>9.1f} {unit:<9} {'' if cpu is None else f'{cpu:7.2f} ms':>10}")
    for k in [k for k in res if k.endswith("_speedup")]:
        print(f"{k:<64} {res[k]:>9.2f} x")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
