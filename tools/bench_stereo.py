#!/usr/bin/env python
"""Training throughput of the Modified Monodepth models (thesis Table 4.5) against mde's depth model.

For each of ``monodepth-effnet-bN`` (Monodepth's decoder) and ``monodepth-effnet-bN-wasp`` (mde's
WASP decoder): samples/s of one full training step (ImageNet-normalised left view → 4 disparity
scales → Monodepth's stereo loss of the pair → backward → Adam step), and in the same run the
baseline: the same encoder's depth model ``effnet-bN-wasp`` with the SILog loss, same batch and
size. ``*_vs_depth`` = stereo samples/s ÷ depth samples/s: what the stereo objective costs over
supervised training on the same network (4 heads, the warps, SSIM at 4 scales, both views).

On CUDA: bf16 autocast + channels_last (as ``mde train`` runs there; the loss is fp32 either way),
batch 4 (the thesis's) and 8 (Monodepth's) at 256×512, B7. Without CUDA it runs the same steps at
toy sizes (``--cpu-dry-run``, B0 at 64×128) to check the script. Batches are in memory, so this
is the model's speed, not the loader's (tools/bench_loader.py measures that).

The last stdout line is one JSON object with all figures; progress goes to stderr.

    PYTHONPATH=. .venv/bin/python tools/bench_stereo.py               # on the GPU machine (~2 min)
    PYTHONPATH=. .venv/bin/python tools/bench_stereo.py --cpu-dry-run # anywhere, ~1 min
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable

import torch

from mde.model import create, silog_loss
from mde.stereo import stereo_loss


def _log(msg: str) -> None:
    print(f"[bench_stereo] {msg}", file=sys.stderr, flush=True)


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize()


def _step_fn(name: str, batch: int, hw: tuple[int, int], dev: torch.device, bf16: bool,
             channels_last: bool) -> Callable[[], None]:
    torch.manual_seed(0)
    model = create(name).to(dev).train()
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    h, w = hw
    left = torch.rand(batch, 3, h, w, device=dev)
    right = torch.roll(left, shifts=-max(1, w // 64), dims=3)  # a shifted view: a plausible pair
    depth = torch.rand(batch, 1, h, w, device=dev) * 79 + 1
    mean = torch.tensor([0.485, 0.456, 0.406], device=dev).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225], device=dev).view(1, 3, 1, 1)
    stereo = name.startswith("monodepth-")

    def step() -> None:
        x = (left - mean) / std
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
            out = model(x)
        loss = stereo_loss(out, left, right).total if stereo else silog_loss(out.float(), depth)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def samples_per_s(name: str, batch: int, hw: tuple[int, int], dev: torch.device, bf16: bool,
                  channels_last: bool, warmup: int, iters: int) -> float | None:
    """Samples/s over ``iters`` steps after ``warmup``; None when it does not fit in memory."""
    try:
        step = _step_fn(name, batch, hw, dev, bf16, channels_last)
        for _ in range(warmup):
            step()
        _sync(dev)
        t = time.perf_counter()
        for _ in range(iters):
            step()
        _sync(dev)
        return batch * iters / (time.perf_counter() - t)
    except torch.cuda.OutOfMemoryError:
        _log(f"{name} batch {batch}: out of memory")
        return None
    finally:
        if dev.type == "cuda":
            torch.cuda.empty_cache()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variant", default=None, help="b0..b7 (default b7 on CUDA, b0 on CPU)")
    p.add_argument("--batches", default=None, help="comma list (default 4,8 on CUDA, 2 on CPU)")
    p.add_argument("--size", default=None, help="HxW (default 256x512 on CUDA, 64x128 on CPU)")
    p.add_argument("--warmup", type=int, default=None, help="untimed steps (default 5 on CUDA, 1 on CPU)")
    p.add_argument("--iters", type=int, default=None, help="timed steps (default 20 on CUDA, 2 on CPU)")
    p.add_argument("--cpu-dry-run", action="store_true", help="run on the CPU at the toy defaults")
    a = p.parse_args(argv)
    cuda = torch.cuda.is_available() and not a.cpu_dry_run
    dev = torch.device("cuda" if cuda else "cpu")
    variant = a.variant or ("b7" if cuda else "b0")
    batches = [int(b) for b in (a.batches or ("4,8" if cuda else "2")).split(",")]
    h, w = (int(v) for v in (a.size or ("256x512" if cuda else "64x128")).lower().split("x"))
    hw = (h, w)
    warmup = a.warmup if a.warmup is not None else (5 if cuda else 1)
    iters = a.iters if a.iters is not None else (20 if cuda else 2)
    bf16 = channels_last = cuda
    if cuda:
        torch.backends.cudnn.benchmark = True
    device = torch.cuda.get_device_name() if cuda else "cpu"
    _log(f"{device}: {variant} at {hw[0]}x{hw[1]}, batches {batches}, bf16 {bf16}")
    names = {"depth": f"effnet-{variant}-wasp", "monodepth": f"monodepth-effnet-{variant}",
             "monodepth_wasp": f"monodepth-effnet-{variant}-wasp"}
    figures: dict[str, float | None] = {}
    rows = []
    for batch in batches:
        res = {}
        for key, name in names.items():
            _log(f"{name} batch {batch}")
            res[key] = samples_per_s(name, batch, hw, dev, bf16, channels_last, warmup, iters)
            figures[f"{key}_b{batch}_samples_per_s"] = res[key]
        for key in ("monodepth", "monodepth_wasp"):
            num, den = res[key], res["depth"]
            r = None if num is None or den is None else num / den
            figures[f"{key}_b{batch}_vs_depth"] = r
        rows.append((batch, res))

    def fmt(v: float | None) -> str:
        return "OOM" if v is None else f"{v:.2f}"

    print(f"train step samples/s, {device}, {variant}, {hw[0]}x{hw[1]}, bf16+channels_last {bf16}")
    print(f"{'batch':>5}  {names['depth']:>22}  {names['monodepth']:>22}  {names['monodepth_wasp']:>26}")
    for batch, res in rows:
        print(f"{batch:>5}  {fmt(res['depth']):>22}  {fmt(res['monodepth']):>22}  {fmt(res['monodepth_wasp']):>26}")
    print(json.dumps({"bench": "stereo", "device": device, "variant": variant, "size": list(hw),
                      "bf16": bf16, "channels_last": channels_last, "iters": iters, **figures}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
