#!/usr/bin/env python
"""Benchmarks of the iteration's moving parts.

1. **Pseudo-labelling throughput** on CPU: frames/s of ``mde.pseudo.label.pseudo_label`` with a
   (randomly initialised) teacher over a synthetic unlabeled split (zstd shards, as prepare-kitti
   writes them), and the share of the time spent in the model vs reading/normalising inputs vs
   quantising/writing shards; against, in the same run, a plain torch loop over the same frames
   as RGB PNG files (PIL decode → tensor → ImageNet normalisation → the same teacher under
   ``torch.inference_mode`` in fp32, same batch size and threads → one 16-bit PNG per map), timed
   from loading the checkpoint to the last file (``pseudo_label_speedup``; best wall of
   ``--rounds`` alternating rounds, CPU time beside it). Both give the same labels to within a
   quantisation step (checked). The model is the same work on both sides, so on CPU the ratio is
   near 1; ``non_model_speedup`` compares the time outside the model.
2. **Pseudo-label storage** per 256×512 map: write time, read time and bytes of Arrow shards
   (``mde._native.PseudoWriter``, zstd and lz4) vs one 16-bit PNG file per map (PIL, and
   ``mde._native.write_png``), in the same run, both sides handed the same uint16 maps (the
   write from float metres is reported beside it). Wall time is the figure (mde encodes and
   decodes maps in parallel on all cores, PIL in one thread); CPU time over all threads is
   reported too. Maps: the synthetic world's exact dense depth resized to 256×512 (sky filled
   with 80 m), the smooth case a trained teacher approaches, and the same plus 2 cm Gaussian
   noise (an undertrained teacher's low bits).
3. ``--demo``: end-to-end wall time of ``mde demo`` (minutes).
4. On CUDA only: training samples/s of ``--gpu-model`` at 256×512 (bf16 autocast, channels_last),
   fed by the Rust loader vs by one in-memory batch.

The last stdout line is one JSON object with every figure; the lines above are a readable
summary. Progress goes to stderr.

    PYTHONPATH=. .venv/bin/python tools/bench_iterate.py
    PYTHONPATH=. .venv/bin/python tools/bench_iterate.py --frames 64 --demo
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# numpy's OpenBLAS pool would otherwise spin idle threads against mde's writer threads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def save_random_teacher(model: str, size: tuple[int, int], path: Path) -> Path:
    import torch

    from mde.format.checkpoint import save_atomic
    from mde.model import create

    torch.manual_seed(0)
    m = create(model)
    save_atomic({"model_config": m.config.to_dict(), "model": m.state_dict(), "input_size": list(size),
                 "name": "Teacher", "generation": 0, "data_fingerprint": "bench"}, path)
    return path


def plain_pseudo_label(teacher: Path, pngs: list[Path], out: Path, batch: int) -> dict:
    """The baseline: what a plain torch script does to pseudo-label PNG frames with the teacher."""
    import torch
    from PIL import Image

    from mde.format.checkpoint import load
    from mde.model import create_from_config

    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    ck = load(teacher, resume_state=False)
    model = create_from_config(ck["model_config"])
    model.load_state_dict(ck["model"])
    model.eval()
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    t = {"read": 0.0, "model": 0.0, "write": 0.0}
    with torch.inference_mode():
        for i in range(0, len(pngs), batch):
            ta = time.perf_counter()
            imgs = np.stack([np.asarray(Image.open(p).convert("RGB")) for p in pngs[i : i + batch]])
            x = torch.from_numpy(imgs).permute(0, 3, 1, 2).contiguous().float().div_(255.0)  # ToTensor
            x = (x - mean) / std
            tb = time.perf_counter()
            d = model(x)[:, 0]
            tc = time.perf_counter()
            q = torch.clamp(torch.round(d * 256.0), 1, 65535).to(torch.int32).numpy().astype(np.uint16)
            for p, m in zip(pngs[i : i + batch], q, strict=True):
                Image.fromarray(m).save(out / p.name)  # mode I;16, zlib level 6
            td = time.perf_counter()
            t["read"] += tb - ta
            t["model"] += tc - tb
            t["write"] += td - tc
    return {"wall": time.perf_counter() - t0, **t}


def bench_pseudo(tmp: Path, frames: int, model: str, size: tuple[int, int], batch: int, rounds: int = 2) -> dict:
    import torch
    from PIL import Image

    from mde.data.synth import key_of, synth_frame, write_split
    from mde.format.pseudo import read_pseudo
    from mde.pseudo.label import PseudoJob, pseudo_label

    h, w = size
    data = tmp / "data"
    fr = [synth_frame(i, h, w) for i in range(frames)]  # write_split's own frames, kept for the PNGs
    keys = write_split(data / "unlabeled", frames, h, w, depth=False, shard_rows=64, compression="zstd", frames=fr)
    png_dir = tmp / "png-unlabeled"
    png_dir.mkdir()
    pngs = [png_dir / f"{i:06d}.png" for i in range(frames)]
    for p, (img, _) in zip(pngs, fr, strict=True):
        Image.fromarray(img).save(p)
    assert keys == [key_of(i) for i in range(frames)]
    teacher = save_random_teacher(model, size, tmp / "teacher.safetensors")
    # Warm-up of each side (first-call allocations, page cache), then the measured runs.
    pseudo_label(PseudoJob(teacher=teacher, data=data, out=tmp / "warm", batch_size=batch, progress=False,
                           shard_rows=512))
    plain_pseudo_label(teacher, pngs, tmp / "warm-plain", batch)
    # Alternating rounds, best wall of each side (on a shared machine the least disturbed round);
    # CPU seconds over all threads of the process beside it.
    runs: list[tuple[float, float, dict]] = []
    bases: list[tuple[float, float, dict]] = []
    for r in range(rounds):
        t0, c0 = time.perf_counter(), time.process_time()
        res = pseudo_label(PseudoJob(teacher=teacher, data=data, out=tmp / f"gen1-{r}", batch_size=batch,
                                     progress=False, shard_rows=512))
        runs.append((time.perf_counter() - t0, time.process_time() - c0, res.timings))
        c0 = time.process_time()
        b = plain_pseudo_label(teacher, pngs, tmp / f"gen1-plain-{r}", batch)
        bases.append((b["wall"], time.process_time() - c0, b))
    wall, cpu, t = min(runs, key=lambda x: x[0])
    bw, bcpu, base = min(bases, key=lambda x: x[0])
    # Both did the same work: the same maps, to within a quantisation step (ToTensor's /255 vs
    # mde's ·(1/255), round-half-even vs half-away).
    labels = read_pseudo(tmp / "gen1-0")
    diff = np.stack([np.abs(np.round(labels[k] * 256).astype(np.int64)
                            - np.asarray(Image.open(tmp / "gen1-plain-0" / p.name), np.int64))
                     for k, p in zip(keys, pngs, strict=True)])
    assert diff.max() <= 2, f"the plain loop's labels differ from mde's by {diff.max()} steps"
    return {
        "model": model, "size": f"{h}x{w}", "frames": frames, "batch": batch, "threads": torch.get_num_threads(),
        "rounds": rounds, "frames_per_s": frames / wall, "wall_s": wall, "cpu_s": cpu,
        "share_model": t["model"] / wall, "share_read": t["read"] / wall, "share_write": t["write"] / wall,
        "share_other": 1 - (t["model"] + t["read"] + t["write"]) / wall,
        "baseline": "plain torch loop: PIL-decoded RGB PNGs, same teacher, 16-bit PNG per map",
        "baseline_frames_per_s": frames / bw, "baseline_wall_s": bw, "baseline_cpu_s": bcpu,
        "baseline_share_model": base["model"] / bw, "baseline_share_read": base["read"] / bw,
        "baseline_share_write": base["write"] / bw,
        "labels_equal_fraction": float((diff == 0).mean()),
        "pseudo_label_speedup": bw / wall,
        "pseudo_label_cpu_speedup": bcpu / cpu,
        # The model's share is the same work on both sides; the rest is what mde changes.
        "non_model_speedup": (bw - base["model"]) / max(wall - t["model"], 1e-9),
    }


def depth_maps(tmp: Path, n_frames: int) -> np.ndarray:
    """Dense synthetic depth resized to 256x512 (sky → 80 m), float32 metres, (N, 256, 512)."""
    import torch
    import torch.nn.functional as F

    from mde.synthetic import make_synthetic

    world = tmp / "world"
    info = make_synthetic(world, drives=2, frames=max(2, n_frames // 4), seed=0, annotated=False, progress=False)
    maps = []
    for d in info.drives:
        for p in sorted((world / info.date / d / "dense_depth").glob("image_0*/*.npy")):
            z = np.load(p).astype(np.float32)
            z[z <= 0] = 80.0
            z = np.minimum(z, 80.0)
            t = F.interpolate(torch.from_numpy(z)[None, None], size=(256, 512), mode="bilinear", align_corners=False,
                              antialias=True)
            maps.append(t[0, 0].numpy())
    return np.stack(maps[:n_frames]).astype(np.float32)


def quantized(tmp: Path, maps: np.ndarray) -> np.ndarray:
    """The maps in KITTI units as the Rust writer quantises them (mde has one codec, in Rust)."""
    from mde import _native

    path = tmp / "quantize.arrow"
    w = _native.PseudoWriter(str(path), maps.shape[1], maps.shape[2], compression="none")
    w.write([str(i) for i in range(len(maps))], maps)
    w.finish()
    q = np.stack([a for _, a in _native.read_pseudo(str(path))])
    path.unlink()
    return q


def bench_storage(tmp: Path, maps: np.ndarray, label: str, repeats: int = 3) -> dict:
    from PIL import Image

    from mde import _native
    from mde.format import Manifest, ShardEntry
    from mde.format.pseudo import read_pseudo

    n = len(maps)
    keys = [f"2011_09_26/2011_09_26_drive_9001_sync {i:010d} l" for i in range(n)]
    q = quantized(tmp, maps)
    out: dict = {"maps": n, "raw_bytes_per_map": 256 * 512 * 2}

    def best(fn):
        """(best wall seconds, CPU seconds of that round over all threads)."""
        ts = []
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            ts.append((time.perf_counter() - t0, time.process_time() - c0))
        return min(ts)

    for comp in ("zstd", "lz4", "none"):
        d = tmp / f"arrow-{label}-{comp}"
        d.mkdir(parents=True, exist_ok=True)
        path = d / "pseudo-00000-of-00001-00000.arrow"

        def write(src):
            w = _native.PseudoWriter(str(path), 256, 512, compression=comp, metadata={"mde": "{}"})
            for i in range(0, n, 16):
                w.write(keys[i : i + 16], src[i : i + 16])
            w.finish()

        # Like for like with PIL, which is handed the uint16 maps: write the same uint16 maps.
        # From float metres (what pseudo-labelling passes; quantised in Rust) beside it.
        tm, _ = best(lambda: write(maps))
        tw, cw = best(lambda: write(q))
        Manifest(shards=[ShardEntry(file=path.name)]).write_atomic(d)  # the one manifest writer
        # Like for like with PIL's uint16 arrays: the native reader returns the uint16 maps.
        # `read_pseudo` (a dict of float32 metres: manifest check, Rust decode, numpy division) beside it.
        tr, cr = best(lambda: _native.read_pseudo(str(path)))
        trp, _ = best(lambda: read_pseudo(d))
        back = read_pseudo(d)
        assert all(np.array_equal(back[k], q[i].astype(np.float32) / np.float32(256)) for i, k in enumerate(keys))
        assert all(np.array_equal(a, q[i]) for i, (_, a) in enumerate(_native.read_pseudo(str(path))))
        out[f"arrow_{comp}"] = {"write_ms": 1e3 * tw / n, "write_cpu_ms": 1e3 * cw / n, "write_metres_ms": 1e3 * tm / n,
                                "read_ms": 1e3 * tr / n, "read_cpu_ms": 1e3 * cr / n,
                                "read_py_metres_ms": 1e3 * trp / n, "bytes": path.stat().st_size / n}

    pd = tmp / f"png-{label}"
    pd.mkdir(exist_ok=True)

    def write_pil():
        for i in range(n):
            Image.fromarray(q[i]).save(pd / f"{i:05d}.png")  # PIL picks I;16, zlib level 6

    def read_pil():
        for i in range(n):
            np.asarray(Image.open(pd / f"{i:05d}.png"), dtype=np.uint16)

    tw, cw = best(write_pil)
    tr, cr = best(read_pil)
    size = sum((pd / f"{i:05d}.png").stat().st_size for i in range(n)) / n
    assert np.array_equal(np.asarray(Image.open(pd / "00000.png"), dtype=np.uint16), q[0])
    out["png_pil"] = {"write_ms": 1e3 * tw / n, "write_cpu_ms": 1e3 * cw / n, "read_ms": 1e3 * tr / n,
                      "read_cpu_ms": 1e3 * cr / n, "bytes": size}
    if hasattr(_native, "write_png"):
        nd = tmp / f"pngn-{label}"
        nd.mkdir(exist_ok=True)
        def write_all() -> None:
            for i in range(n):
                _native.write_png(str(nd / f"{i:05d}.png"), q[i])

        tw, _ = best(write_all)
        tr, _ = best(lambda: [_native.read_depth_png(str(nd / f"{i:05d}.png")) for i in range(n)])
        size = sum((nd / f"{i:05d}.png").stat().st_size for i in range(n)) / n
        out["png_native"] = {"write_ms": 1e3 * tw / n, "read_ms": 1e3 * tr / n, "bytes": size}
    a, p = out["arrow_zstd"], out["png_pil"]
    out["zstd_vs_png_pil"] = {"write_speedup": p["write_ms"] / a["write_ms"], "read_speedup": p["read_ms"] / a["read_ms"],
                              "size_ratio": a["bytes"] / p["bytes"],
                              # CPU time over all threads: mde encodes and decodes maps in parallel.
                              "write_cpu_speedup": p["write_cpu_ms"] / a["write_cpu_ms"],
                              "read_cpu_speedup": p["read_cpu_ms"] / a["read_cpu_ms"]}
    return out


def bench_demo(tmp: Path) -> dict:
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "mde.cli", "demo", "--out", str(tmp / "demo"), "--no-progress"],
                       capture_output=True, text=True, env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})
    wall = time.perf_counter() - t0
    if p.returncode:
        log(p.stderr[-3000:])
    rows = json.loads((tmp / "demo" / "run" / "results.json").read_text())["tables"][0]["rows"] if not p.returncode else []
    return {"rc": p.returncode, "wall_s": wall, "rows": [{"model": r["model"], **{k: r["metrics"][k] for k in ("abs_rel", "rmse", "a1")}} for r in rows]}


def bench_gpu_training(tmp: Path, model: str, batch: int, steps: int) -> dict | None:
    import torch

    if not torch.cuda.is_available():
        return None
    from mde.data import ShardLoader
    from mde.data.synth import write_split
    from mde.model import create, silog_loss

    write_split(tmp / "gpu" / "labeled", max(256, batch * (steps + 10)), 256, 512, shard_rows=128)
    dev = "cuda"
    torch.backends.cudnn.benchmark = True
    m = create(model, noise=True).to(dev).to(memory_format=torch.channels_last).train()
    opt = torch.optim.Adam(m.parameters(), 1e-4)

    def step(x, y):
        with torch.autocast("cuda", dtype=torch.bfloat16):
            p = m(x)
        loss = silog_loss(p.float(), y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    x0 = torch.randn(batch, 3, 256, 512, device=dev).contiguous(memory_format=torch.channels_last)
    y0 = torch.rand(batch, 1, 256, 512, device=dev) * 80
    for _ in range(5):
        step(x0, y0)
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        step(x0, y0)
    torch.cuda.synchronize()
    mem = batch * steps / (time.perf_counter() - t0)
    loader = ShardLoader([str(tmp / "gpu" / "labeled")], batch, augment="default", seed=0)
    it = iter(loader)
    for _ in range(3):
        b = next(it)
        step(torch.from_numpy(b["image"]).to(dev, non_blocking=True).contiguous(memory_format=torch.channels_last),
             torch.from_numpy(b["depth"]).to(dev, non_blocking=True))
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        b = next(it)
        step(torch.from_numpy(b["image"]).to(dev, non_blocking=True).contiguous(memory_format=torch.channels_last),
             torch.from_numpy(b["depth"]).to(dev, non_blocking=True))
    torch.cuda.synchronize()
    ld = batch * steps / (time.perf_counter() - t0)
    return {"model": model, "batch": batch, "samples_per_s_in_memory": mem, "samples_per_s_loader": ld,
            "loader_efficiency": ld / mem, "device": torch.cuda.get_device_name()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=32, help="frames for the pseudo-labelling and storage runs")
    ap.add_argument("--model", default="effnet-b0-wasp", help="teacher for the pseudo-labelling run")
    ap.add_argument("--size", default="256x512", help="pseudo-labelling input size HxW")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=2, help="measured pseudo-labelling rounds per side (best wall)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--skip-storage", action="store_true", help="only the pseudo-labelling run")
    ap.add_argument("--quick", action="store_true", help="a short run: 8 frames at 128x256, 1 round")
    ap.add_argument("--demo", action="store_true", help="also time `mde demo` end to end (minutes)")
    ap.add_argument("--gpu-model", default="effnet-b7-wasp")
    ap.add_argument("--gpu-batch", type=int, default=4)
    ap.add_argument("--gpu-steps", type=int, default=30)
    a = ap.parse_args()
    if a.quick:
        a.frames, a.size, a.rounds = min(a.frames, 8), "128x256", 1
    import warnings

    warnings.filterwarnings("ignore")
    import torch

    torch.set_flush_denormal(True)
    if a.threads:
        torch.set_num_threads(a.threads)
    h, w = (int(v) for v in a.size.split("x"))
    res: dict = {"torch": torch.__version__, "cpu_threads": torch.get_num_threads()}
    with tempfile.TemporaryDirectory(prefix="mde-bench-") as td:
        tmp = Path(td)
        log(f"pseudo-labelling {a.frames} frames at {h}x{w} with {a.model} ...")
        res["pseudo_label"] = bench_pseudo(tmp, a.frames, a.model, (h, w), a.batch, a.rounds)
        if not a.skip_storage:
            log("storage: Arrow shards vs 16-bit PNG ...")
            maps = depth_maps(tmp, a.frames)
            res["storage_smooth"] = bench_storage(tmp, maps, "smooth")
            noisy = maps + np.random.default_rng(0).normal(0, 0.02, maps.shape).astype(np.float32)
            res["storage_noisy2cm"] = bench_storage(tmp, np.clip(noisy, 0.01, 80), "noisy")
        if a.demo:
            log("mde demo ...")
            res["demo"] = bench_demo(tmp)
        gpu = bench_gpu_training(tmp, a.gpu_model, a.gpu_batch, a.gpu_steps)
        res["gpu_training"] = gpu

    p = res["pseudo_label"]
    print(f"pseudo-labelling ({p['model']}, {p['size']}, {p['frames']} frames, batch {p['batch']}, "
          f"CPU {p['threads']} threads):")
    print(f"  mde pseudo-label (zstd shards in, shards out): {p['frames_per_s']:6.2f} frames/s; "
          f"model {100 * p['share_model']:.0f}%, read {100 * p['share_read']:.0f}%, write {100 * p['share_write']:.0f}%, "
          f"other {100 * p['share_other']:.0f}%")
    print(f"  plain torch loop (PNG in, 16-bit PNG out):     {p['baseline_frames_per_s']:6.2f} frames/s; "
          f"model {100 * p['baseline_share_model']:.0f}%, read {100 * p['baseline_share_read']:.0f}%, "
          f"write {100 * p['baseline_share_write']:.0f}%")
    print(f"  pseudo_label_speedup {p['pseudo_label_speedup']:.2f}x (CPU time {p['pseudo_label_cpu_speedup']:.2f}x; "
          f"outside the model {p['non_model_speedup']:.1f}x; best of {p['rounds']}); "
          f"labels equal in {100 * p['labels_equal_fraction']:.2f}% of pixels, else within 2 steps of 1/256 m")
    for label in ("storage_smooth", "storage_noisy2cm"):
        if label not in res:
            continue
        s = res[label]
        print(f"{label} (per 256x512 map; raw {s['raw_bytes_per_map']} B):")
        for k in ("arrow_zstd", "arrow_lz4", "arrow_none", "png_pil", "png_native"):
            if k in s:
                v = s[k]
                cpu = (f"  CPU write {v['write_cpu_ms']:5.2f} read {v['read_cpu_ms']:5.2f} ms" if "write_cpu_ms" in v
                       else "")
                extra = (f"  (from metres: write {v['write_metres_ms']:.2f} ms; read_pseudo to metres: "
                         f"{v['read_py_metres_ms']:.2f} ms)" if "read_py_metres_ms" in v else "")
                print(f"  {k:<11} write {v['write_ms']:7.2f} ms  read {v['read_ms']:6.2f} ms  {v['bytes'] / 1024:7.1f} KiB"
                      f"{cpu}{extra}")
        r = s["zstd_vs_png_pil"]
        print(f"  zstd vs PIL PNG: write {r['write_speedup']:.1f}x faster, read {r['read_speedup']:.1f}x faster, "
              f"size {r['size_ratio']:.2f}x; CPU time: write {r['write_cpu_speedup']:.1f}x, read {r['read_cpu_speedup']:.1f}x")
    if "demo" in res:
        print(f"mde demo: {res['demo']['wall_s']:.0f} s (rc {res['demo']['rc']})")
    if gpu:
        print(f"GPU {gpu['device']}: {gpu['model']} b{gpu['batch']} 256x512: {gpu['samples_per_s_in_memory']:.1f} samples/s "
              f"in memory, {gpu['samples_per_s_loader']:.1f} with the loader ({100 * gpu['loader_efficiency']:.0f}%)")
    else:
        print("GPU: none available (training samples/s not measured)")
    print(json.dumps(res, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
