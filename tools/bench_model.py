#!/usr/bin/env python
"""Benchmark forward+backward of the mde depth models.

CPU: seconds per sample (fwd + SILog loss + bwd, train mode) for each ``--models`` entry.
GPU (if CUDA is available): samples/s of ``--gpu-model`` at each ``--gpu-batches`` size, for the
baseline (fp32, contiguous) and for bf16 autocast + channels_last (and + torch.compile with
``--compile``). Out-of-memory configurations are reported as null.

The last stdout line is one JSON object with all figures, for scripts; everything above it is a
human-readable table. Progress goes to stderr.

    PYTHONPATH=. .venv/bin/python tools/bench_model.py                  # b0, b5, b7 on CPU
    PYTHONPATH=. .venv/bin/python tools/bench_model.py --models b0 --iters 5 --compile
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections.abc import Callable
from typing import cast

import torch

from mde.model import create, list_models, silog_loss


def _model_name(short: str) -> str:
    name = short if short.startswith("effnet-") else f"effnet-{short}-wasp"
    if name not in list_models():
        raise SystemExit(f"unknown model {short!r}; use b0..b7 or one of {list_models()}")
    return name


def _parse_hw(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 256x512, got {text!r}") from None
    return h, w


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _time_steps(
    step: Callable[[], None], warmup: int, iters: int, sync: Callable[[], None]
) -> float:
    """Mean seconds per call of ``step`` after ``warmup`` untimed calls."""
    for _ in range(warmup):
        step()
    sync()
    start = time.perf_counter()
    for _ in range(iters):
        step()
    sync()
    return (time.perf_counter() - start) / iters


def _make_step(model: torch.nn.Module, run: Callable[[torch.Tensor], torch.Tensor],
               x: torch.Tensor, gt: torch.Tensor, bf16: bool) -> Callable[[], None]:
    def step() -> None:
        ctx = (torch.autocast(x.device.type, dtype=torch.bfloat16) if bf16
               else contextlib.nullcontext())
        with ctx:
            pred = run(x)
        # silog_loss runs in fp32 on its own, inside or outside autocast.
        silog_loss(pred, gt).backward()
        model.zero_grad(set_to_none=True)

    return step


def bench_cpu(names: list[str], batch: int, hw: tuple[int, int], warmup: int, iters: int,
              noise: bool) -> dict[str, float]:
    out: dict[str, float] = {}
    for name in names:
        torch.manual_seed(0)
        model = create(name, noise=noise).train()
        x = torch.rand(batch, 3, *hw)
        gt = 1.0 + 79.0 * torch.rand(batch, 1, *hw)
        _log(f"cpu {name}: {warmup} warm-up + {iters} timed iterations, batch {batch}")
        sec = _time_steps(_make_step(model, model, x, gt, False), warmup, iters, lambda: None)
        out[name.split("-")[1]] = sec / batch
        del model
    return out


def bench_gpu(name: str, batches: list[int], hw: tuple[int, int], warmup: int, iters: int,
              compile_: bool, noise: bool) -> dict[str, object]:
    device = torch.device("cuda")
    torch.backends.cudnn.benchmark = True
    modes = ["fp32", "bf16_cl"] + (["bf16_cl_compile"] if compile_ else [])
    result: dict[str, object] = {"device": torch.cuda.get_device_name(device), "model": name}
    for mode in modes:
        per_batch: dict[str, float | None] = {}
        for batch in batches:
            torch.manual_seed(0)
            model = create(name, noise=noise).to(device).train()
            x = torch.rand(batch, 3, *hw, device=device)
            gt = 1.0 + 79.0 * torch.rand(batch, 1, *hw, device=device)
            bf16 = mode != "fp32"
            if bf16:
                model = model.to(memory_format=torch.channels_last)
                x = x.contiguous(memory_format=torch.channels_last)
            run: Callable[[torch.Tensor], torch.Tensor] = model
            if mode.endswith("compile"):
                run = torch.compile(model)
            # Compilation happens in the first calls; give it extra untimed iterations.
            n_warm = warmup + (3 if mode.endswith("compile") else 0)
            _log(f"gpu {name} {mode} batch {batch}")
            try:
                sec = _time_steps(_make_step(model, run, x, gt, bf16), n_warm, iters,
                                  torch.cuda.synchronize)
                per_batch[str(batch)] = batch / sec
            except torch.cuda.OutOfMemoryError:
                _log(f"  out of memory at batch {batch}")
                per_batch[str(batch)] = None
            del model, run, x, gt
            torch.cuda.empty_cache()
        result[f"{mode}_samples_per_s"] = per_batch
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", default="b0,b5,b7", help="comma list for the CPU run (b0..b7)")
    p.add_argument("--batch", type=int, default=2, help="CPU batch size")
    p.add_argument("--iters", type=int, default=2, help="timed iterations per configuration")
    p.add_argument("--warmup", type=int, default=2, help="untimed iterations first")
    p.add_argument("--size", type=_parse_hw, default=(256, 512), help="input HxW")
    p.add_argument("--gpu-model", default="b7")
    p.add_argument("--gpu-batches", default="4,16,32")
    p.add_argument("--compile", action="store_true", help="also time torch.compile on GPU")
    p.add_argument("--noise", action="store_true", help="train with dropout + stochastic depth")
    p.add_argument("--no-cpu", action="store_true", help="skip the CPU run")
    args = p.parse_args(argv)

    hw = args.size
    figures: dict[str, object] = {
        "input_hw": list(hw),
        "noise": args.noise,
        "torch": torch.__version__,
        "cpu_threads": torch.get_num_threads(),
    }
    if not args.no_cpu:
        names = [_model_name(m.strip()) for m in args.models.split(",") if m.strip()]
        cpu = bench_cpu(names, args.batch, hw, args.warmup, args.iters, args.noise)
        figures["cpu_batch"] = args.batch
        figures["cpu_fwd_bwd_s_per_sample"] = cpu
        print(f"CPU fwd+bwd, {hw[0]}x{hw[1]}, batch {args.batch}, "
              f"{torch.get_num_threads()} threads")
        print(f"{'model':<8}{'s/sample':>10}{'samples/s':>11}")
        for key, sec in cpu.items():
            print(f"{key:<8}{sec:>10.3f}{1.0 / sec:>11.3f}")

    if torch.cuda.is_available():
        batches = [int(b) for b in args.gpu_batches.split(",")]
        gpu = bench_gpu(_model_name(args.gpu_model), batches, hw, args.warmup, args.iters,
                        args.compile, args.noise)
        figures["gpu"] = gpu
        print(f"\nGPU fwd+bwd samples/s, {gpu['model']}, {hw[0]}x{hw[1]}, {gpu['device']}")
        modes = [k for k in gpu if k.endswith("_samples_per_s")]
        print(f"{'batch':<7}" + "".join(f"{m.removesuffix('_samples_per_s'):>17}" for m in modes))
        for b in batches:
            cells = []
            for m in modes:
                v = cast(dict[str, float | None], gpu[m])[str(b)]
                cells.append(f"{'OOM' if v is None else f'{v:.1f}':>17}")
            print(f"{b:<7}" + "".join(cells))
    else:
        figures["gpu"] = None
        print("\nGPU: CUDA not available, skipped")

    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
