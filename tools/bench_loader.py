#!/usr/bin/env python
"""Benchmark the Rust shard loader against the common torch practice, on the same frames.

* ``mde.data.ShardLoader`` (augment="student": crop-rescale, rotation, flip, gamma, brightness,
  gain, saturation, ImageNet normalisation) with 1 and 2 threads, reading shards in the format
  ``mde prepare-kitti`` writes by default (zstd level 1 Arrow body compression, record batches
  of ``PrepareConfig.batch_rows`` rows), and the candidate random-access layouts (below);
* a ``torch.utils.data.DataLoader`` with ``num_workers`` = threads whose Dataset decodes the RGB
  PNG and the 16-bit depth PNG (PIL's default zlib level 6, the format KITTI ships) with PIL and
  does the same augmentation with PIL + numpy;
* the peak RSS of a fresh process streaming datasets of 1×, 2× and 4× the uncompressed shards
  (it must stay flat: the loader never holds more than the prefetched batches; compressed shards
  add a decoded-column cache bounded by ``cache_mb``).

Every loader figure reads with a decoded-column cache smaller than the data (``--cache-mb``,
default 1), as for a KITTI split, which is far larger than the default 256 MB cache. Each is
measured twice: with the files in the page cache, and ``out_of_page_cache_*``, with every
shard and PNG file evicted (``posix_fadvise(DONTNEED)``) before each measured epoch.

The candidates (issue 24), at one thread, with bytes on disk beside them: ``zstd16`` (zstd-1
over 16-row record batches: a random row decompresses its whole batch), ``zstd1`` (1-row record
batches, Arrow-transparent), ``lz4_1`` (the same in lz4: faster to decode, larger), ``cell``
(each image and depth cell one zstd-1 frame in an uncompressed file: a per-cell prototype only
the Rust loader reads), ``quasi`` (``zstd16`` read in the quasi-random order, ``quasi_window``
record batches at a time, with a cache holding that window) and ``uncompressed``. The headline ``threads_N_speedup``, ``per_core_speedup``,
``cpu_per_sample_speedup`` and ``out_of_page_cache_*`` are prepare-kitti's default format
against the PNG DataLoader; ``zstd_cached_*_speedup`` the same format with the bench's small
data held in the default 256 MB cache. Prints a table; the LAST line is one JSON object.
Default size: a few hundred 256×512 frames, a few minutes on 2 shared cores; ``--quick`` is
a smaller run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# numpy's OpenBLAS pool would otherwise spin idle threads in every process (both sides alike).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_loader_baseline import bench_dataloader, make_pngs  # noqa: E402

# rust/mde-core/src/prepare.rs PREPARE_ZSTD_LEVEL: the level of `mde prepare-kitti`'s default zstd.
ZSTD_LEVEL = 1
QUASI_BLOCK_ROWS = 16  # the quasi-random candidate reads zstd16 shards


def evict(paths: list[Path]) -> None:
    """Drop the files' pages from the page cache (they are clean: written and synced)."""
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def resident_fraction(paths: list[Path]) -> float | None:
    """Share of the files' bytes in the page cache (util-linux ``fincore``), None without it."""
    if shutil.which("fincore") is None:
        return None
    out = subprocess.run(["fincore", "--bytes", "--noheadings", "--raw", "-o", "RES,SIZE", *map(str, paths)],
                         capture_output=True, text=True, check=True).stdout.split()
    res, size = sum(int(x) for x in out[0::2]), sum(int(x) for x in out[1::2])
    return res / size if size else None


# --- the Rust loader ------------------------------------------------------------------------------


def bench_loader(split: Path, threads: int, batch: int, epochs: int, cache_mb: int,
                 evict_each_epoch: bool = False, quasi_window: int = 0) -> tuple[float, float]:
    """(samples/s, CPU ms per sample over all threads of this process)."""
    from mde.data import ShardLoader

    files = sorted(split.glob("*.arrow"))
    loader = ShardLoader(split, batch, augment="student", threads=threads, prefetch=4, cache_mb=cache_mb,
                         quasi_window=quasi_window)
    for _ in loader:  # warm-up (pool, the once-per-process sha256 pass)
        pass
    n, dt, cpu = 0, 0.0, 0.0
    for e in range(epochs):
        loader.set_epoch(e + 1)
        if evict_each_epoch:
            evict(files)
        t, c = time.perf_counter(), time.process_time()
        for b in loader:
            n += len(b["keys"])
        dt, cpu = dt + time.perf_counter() - t, cpu + time.process_time() - c
    return n / dt, 1000 * cpu / n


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


def prepare_default_batch_rows() -> int:
    from mde.kitti.prepare import PrepareConfig

    return next(f.default for f in dataclasses.fields(PrepareConfig) if f.name == "batch_rows")  # type: ignore[return-value]


def formats(default_rows: int) -> dict[str, tuple[str, dict]]:
    """name → (label, write_split options)."""
    out = {f"zstd{r}": (f"zstd-{ZSTD_LEVEL}, {r}-row record batches", {"compression": "zstd", "batch_rows": r})
           for r in sorted({16, 1, default_rows}, reverse=True)}
    out["lz4_1"] = ("lz4, 1-row record batches", {"compression": "lz4", "batch_rows": 1})
    out["cell"] = ("per-cell zstd-1 frames, uncompressed Arrow (prototype)", {"cell_zstd": True, "batch_rows": 16})
    out["uncompressed"] = ("uncompressed, 16-row record batches", {"batch_rows": 16})
    return out


# (key suffix, files evicted from the page cache before every measured epoch)
CONDITIONS = (("", False), ("_out_of_page_cache", True))


def quasi_cache_mb(args: argparse.Namespace) -> int:
    """The quasi candidate's cache: its window of 16-row batches' decoded image + depth columns,
    plus one batch per thread being decoded."""
    block_mb = QUASI_BLOCK_ROWS * args.height * args.width * 5 / 2**20
    return int((args.quasi_window + max(args.threads)) * block_mb) + 1


def plan_runs(head: str, args: argparse.Namespace, quasi_cache: int) -> list[tuple[str, str, int, int, list[int]]]:
    """(candidate, data set, cache MB, quasi window, thread counts): every candidate at one
    thread, the default format (the headline), cached and uncompressed at every count."""
    t1 = args.threads[:1]
    runs = [("zstd16", "zstd16", args.cache_mb, 0, t1), ("zstd1", "zstd1", args.cache_mb, 0, t1),
            ("lz4_1", "lz4_1", args.cache_mb, 0, t1), ("cell", "cell", args.cache_mb, 0, t1),
            ("quasi", "zstd16", quasi_cache, args.quasi_window, t1)]
    if head not in [r[0] for r in runs]:
        runs.insert(0, (head, head, args.cache_mb, 0, t1))
    runs = [(*r[:4], args.threads) if r[0] == head else r for r in runs]
    return runs + [("zstd_cached", head, 256, 0, args.threads),
                   ("uncompressed", "uncompressed", args.cache_mb, 0, args.threads)]


def speedups(res: dict, runs: list, head: str, t1: int) -> dict[str, float]:
    """Loader against DataLoader, per condition: ``threads_N``, ``per_core`` (1 loader thread vs
    1 worker, wall) and ``cpu_per_sample``; the headline format untagged, the others prefixed."""
    out = {}
    for cand, _, _, _, threads in runs:
        for sfx, _ in CONDITIONS:
            if f"loader_{t1}t_{cand}{sfx}_samples_s" not in res:
                continue
            pre = ("" if cand == head else f"{cand}_") + (f"{sfx[1:]}_" if sfx else "")
            for t in threads:
                out[f"{pre}threads_{t}_speedup"] = res[f"loader_{t}t_{cand}{sfx}_samples_s"] / res[f"dataloader_{t}w{sfx}_samples_s"]
            out[f"{pre}per_core_speedup"] = (res[f"loader_{t1}t_{cand}{sfx}_samples_s"]
                                             / res[f"dataloader_{t1}w{sfx}_samples_s"] / t1)
            out[f"{pre}cpu_per_sample_speedup"] = (res[f"dataloader_{t1}w{sfx}_cpu_ms_per_sample"]
                                                   / res[f"loader_{t1}t_{cand}{sfx}_cpu_ms_per_sample"])
    return out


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
    ap.add_argument("--cache-mb", "--zstd-cache-mb", dest="cache_mb", type=int, default=1,
                    help="decoded-column cache of every loader run: smaller than the data, as for KITTI")
    ap.add_argument("--quasi-window", type=int, default=4, help="record batches per window of the quasi candidate")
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
    from mde.data.synth import synth_frame, write_split

    # write_split's zstd is pyarrow's default level; prepare-kitti writes PREPARE_ZSTD_LEVEL = 1.
    assert pa.Codec.default_compression_level("zstd") == ZSTD_LEVEL, "pyarrow's zstd level is not prepare's"
    default_rows = prepare_default_batch_rows()
    head = f"zstd{default_rows}"
    fmts = formats(default_rows)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="mde-bench-loader-") as tmp:
        root = args.keep or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        frames = [synth_frame(i, args.height, args.width, density=0.2) for i in range(args.frames)]
        twrite: dict[str, float] = {}
        for name, (_, kw) in fmts.items():
            t = time.perf_counter()
            write_split(root / name, args.frames, args.height, args.width, shard_rows=args.shard_rows,
                        frames=frames, **kw)
            twrite[name] = time.perf_counter() - t
        pngs = make_pngs(root / "png", frames)
        png_paths = [Path(p) for pair in pngs for p in pair]
        os.sync()  # clean pages, so that eviction drops them
        files = {name: sorted((root / name).glob("*.arrow")) for name in fmts}
        n = args.frames
        bpf = {name: sum(f.stat().st_size for f in fs) / n for name, fs in files.items()}
        bpf["png_files"] = sum(p.stat().st_size for p in png_paths) / n
        res: dict = {
            "frames": n, "size": [args.height, args.width], "batch": args.batch, "augment": "student",
            "headline_format": head,
            "headline_shards": f"{fmts[head][0]} (prepare-kitti's default)",
            "cache_mb": args.cache_mb,
            "baseline_files": "PNG (RGB + 16-bit depth, PIL zlib level 6)",
            "build_profile": _native.build_profile,
            "cores": len(os.sched_getaffinity(0)),
            "load_avg_1m_at_start": round(os.getloadavg()[0], 2),
            "bytes_per_frame": bpf,
            "bytes_vs_zstd16": {k: round(v / bpf["zstd16"], 4) for k, v in bpf.items()},
            "pyarrow_write_s": {k: round(v, 2) for k, v in twrite.items()},
        }
        evict(png_paths)
        res["page_cache_resident_after_evict"] = resident_fraction(png_paths)
        rows: list[tuple[str, float, float | None]] = []
        t1 = args.threads[0]
        quasi_cache = quasi_cache_mb(args)
        res["quasi_window"], res["quasi_cache_mb"] = args.quasi_window, quasi_cache
        res["decoded_mb"] = round(n * args.height * args.width * 5 / 2**20, 1)  # image + depth columns
        runs = plan_runs(head, args, quasi_cache)
        for cand, d, cache, q, threads in runs:
            for sfx, cold in CONDITIONS:
                if cand == "zstd_cached" and cold:
                    continue  # eviction empties no decoded-column cache: the same as warm
                for t in threads:
                    r, cpu = bench_loader(root / d, t, args.batch, args.epochs, cache, cold, q)
                    res[f"loader_{t}t_{cand}{sfx}_samples_s"], res[f"loader_{t}t_{cand}{sfx}_cpu_ms_per_sample"] = r, cpu
                    rows.append((f"ShardLoader {t}t, {cand}{f' (window {q})' if q else ''}, "
                                 f"{cache} MB cache{', evicted' if cold else ''}", r, cpu))
        if not args.no_torch:
            for sfx, cold in CONDITIONS:
                for t in args.threads:
                    r, cpu = bench_dataloader(pngs, t, args.batch, args.epochs, (lambda: evict(png_paths)) if cold else None)
                    res[f"dataloader_{t}w{sfx}_samples_s"], res[f"dataloader_{t}w{sfx}_cpu_ms_per_sample"] = r, cpu
                    rows.append((f"torch DataLoader, {t} worker(s), PNG{', evicted' if cold else ''}", r, cpu))
            res.update(speedups(res, runs, head, t1))
        # Peak RSS streaming 1×, 2×, 4× the data (frames reused; new keys) in fresh processes, on
        # uncompressed shards: compressed ones add the LRU cache of decoded columns, bounded by
        # cache_mb (256 MB by default), before they stay flat.
        per = n // args.shard_rows
        res["peak_rss_mb"] = {}
        for k in args.rss_scales:
            rss_dir = root / f"rss_{k}x"
            write_split(rss_dir, n * k, args.height, args.width, shard_rows=args.shard_rows, batch_rows=16,
                        frames=[frames[i % n] for i in range(n * k)])
            m = peak_rss(rss_dir, t1)
            gb = sum(f.stat().st_size for f in rss_dir.glob("*.arrow")) / 2**30
            res["peak_rss_mb"][f"{k}x"] = {"shards": per * k, "rows": n * k, "dataset_gb": round(gb, 3),
                                           "peak_mb": round(m["peak_mb"], 1), "after_import_mb": round(m["base_mb"], 1),
                                           "after_open_mb": round(m["opened_mb"], 1)}
            rows.append((f"peak RSS streaming {per * k} uncompressed shards ({gb:.2f} GB)", m["peak_mb"], None))
            shutil.rmtree(rss_dir)
        peaks = [v["peak_mb"] for v in res["peak_rss_mb"].values()]
        res["rss_growth_mb"] = round(max(peaks) - min(peaks), 1)
        res["load_avg_1m_at_end"] = round(os.getloadavg()[0], 2)
        res["seconds"] = round(time.perf_counter() - t0, 1)

    print(f"\nloader benchmark: {n} frames {args.height}x{args.width}, batch {args.batch}, augment=student, "
          f"{res['cores']} cores (load {res['load_avg_1m_at_start']} → {res['load_avg_1m_at_end']}), "
          f"native build {res['build_profile']}; headline format {head}: {res['headline_shards']}; "
          f"decoded-column cache {args.cache_mb} MB (quasi: {quasi_cache} MB, window {args.quasi_window}); "
          f"the data decode to {res['decoded_mb']} MB")
    print("bytes per frame: " + ", ".join(f"{k} {v / 1024:.0f} KiB" for k, v in bpf.items()))
    print(f"{'configuration':<72} {'value':>16} {'CPU/sample':>12}")
    for label, value, cpu_ms in rows:
        unit = "MB" if label.startswith("peak") else "samples/s"
        print(f"{label:<72} {value:>9.1f} {unit:<9} {'' if cpu_ms is None else f'{cpu_ms:7.2f} ms':>10}")
    for k in [k for k in res if k.endswith("_speedup")]:
        print(f"{k:<72} {res[k]:>9.2f} x")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
