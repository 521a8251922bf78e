"""The torch baseline of tools/bench_loader.py: KITTI-style PNG files read by a DataLoader.

An RGB PNG and a 16-bit depth PNG (metres·256, PIL's default zlib level 6, the format KITTI
ships) per frame, decoded with PIL and augmented like the loader's "student" preset with PIL
and numpy, in ``torch.utils.data.DataLoader`` workers.
"""

from __future__ import annotations

import os
import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)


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
        im: Image.Image = Image.open(self.files[i][0])
        im.load()
        d: Image.Image = Image.open(self.files[i][1])
        d.load()
        w, h = im.size
        if rng.random() < 0.5:  # crop-rescale, scale U(0.8, 1)
            s = rng.uniform(0.8, 1.0)
            cw, ch = round(s * w), round(s * h)
            left, top = rng.randrange(w - cw + 1), rng.randrange(h - ch + 1)
            box = (left, top, left + cw, top + ch)
            im = im.resize((w, h), Image.Resampling.BILINEAR, box=box)
            d = d.resize((w, h), Image.Resampling.NEAREST, box=box)
        angle = rng.uniform(-2.5, 2.5)
        im = im.rotate(angle, resample=Image.Resampling.BILINEAR)
        d = d.rotate(angle, resample=Image.Resampling.NEAREST)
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


def bench_dataloader(files: list[tuple[str, str]], workers: int, batch: int, epochs: int,
                     before_epoch: Callable[[], None] | None = None) -> tuple[float, float]:
    """(samples/s, CPU ms per sample over the main process and the workers); ``before_epoch``
    runs, untimed, before each measured epoch (the page-cache eviction)."""
    import torch
    from torch.utils.data import DataLoader

    torch.set_num_threads(1)
    ds: Any = PngDataset(files)  # a map-style Dataset (torch is imported only here)
    dl: DataLoader = DataLoader(ds, batch_size=batch, shuffle=True, num_workers=workers, drop_last=True,
                    persistent_workers=workers > 0, prefetch_factor=2 if workers else None,
                    worker_init_fn=_worker_init)
    for _ in dl:  # warm-up: starts the workers, fills the page cache
        pass
    pids = [w.pid for w in getattr(dl._iterator, "_workers")] if workers else []  # private: the worker pids

    def cpu_s() -> float:
        return time.process_time() + sum(_proc_cpu_s(p) for p in pids)

    n, dt, cpu = 0, 0.0, 0.0
    for _ in range(epochs):
        if before_epoch is not None:
            before_epoch()  # persistent workers fetch nothing between epochs: iter() starts them
        t, c = time.perf_counter(), cpu_s()
        for b in dl:
            n += b["image"].shape[0]
        dt, cpu = dt + time.perf_counter() - t, cpu + cpu_s() - c
    del dl
    return n / dt, 1000 * cpu / n


def make_pngs(out: Path, frames) -> list[tuple[str, str]]:
    """The frames as ``NNNNNN.png`` (RGB) and ``NNNNNN_depth.png`` (mode I;16, KITTI's depth PNG)."""
    from PIL import Image

    out.mkdir(parents=True, exist_ok=True)
    files = []
    for i, (img, dep) in enumerate(frames):
        a, b = out / f"{i:06d}.png", out / f"{i:06d}_depth.png"
        Image.fromarray(img).save(a)
        Image.fromarray(dep).save(b)
        files.append((str(a), str(b)))
    return files
