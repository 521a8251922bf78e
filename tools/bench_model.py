#!/usr/bin/env python
"""Benchmark forward+backward of the mde depth models.

CPU: seconds per sample (fwd + SILog loss + bwd, train mode) for each ``--models`` entry.
GPU (if CUDA is available): samples/s of ``--gpu-model`` at each ``--gpu-batches`` size, for the
baseline (fp32, contiguous) and for bf16 autocast + channels_last (and + torch.compile with
``--compile``). Out-of-memory configurations are reported as null.

Train step vs a plain torch loop (CPU, same run, same frames): mde's training step
(``mde.train.loop.Trainer.step``: ShardLoader batches from zstd shards as prepare-kitti writes
them, read with a decoded-column cache smaller than the data as a KITTI split is,
``augment="student"``, one loader thread) against a plain loop (a torch ``DataLoader``
with one worker decoding the same frames from PNG files with PIL and augmenting them alike with
PIL + numpy, see tools/bench_loader.py → the same model, built from the same seed → the same
SILog loss → backward → Adam step). ``train_step_speedup`` = plain s/step ÷ mde s/step; the
time each side waits for its next batch is reported beside it. The model is the same work on
both sides, so where it dominates (CPU) the ratio is near 1.

The last stdout line is one JSON object with all figures, for scripts; everything above it is a
human-readable table. Progress goes to stderr.

    PYTHONPATH=. .venv/bin/python tools/bench_model.py                  # b0, b5, b7 on CPU
    PYTHONPATH=. .venv/bin/python tools/bench_model.py --models b0 --iters 5 --compile
    PYTHONPATH=. .venv/bin/python tools/bench_model.py --quick          # b0 only, small, a few minutes
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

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


def bench_train_step(short: str, batch: int, hw: tuple[int, int], warmup: int, iters: int,
                     noise: bool, threads: int | None) -> dict[str, object]:
    """mde's Trainer.step on ShardLoader batches vs a plain DataLoader(PIL) + torch loop, CPU."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_loader  # prepare-kitti's default record-batch size
    import bench_loader_baseline  # the PNG Dataset with the "student" augmentation in PIL + numpy
    from torch.utils.data import DataLoader

    from mde.data import ShardLoader
    from mde.model import create_from_config
    from mde.train.config import load_config
    from mde.train.data import SourceSpec, _NativeAdapter
    from mde.train.loop import Trainer, TrainJob
    from mde.train.runtime import seed_all

    name = _model_name(short)
    steps = warmup + iters
    n = batch * steps  # one epoch of exactly the timed steps on each side
    cfg = load_config(None, {
        "model": {"name": name, "noise": noise},
        "data": {"augment": "student", "threads": 1, "val_split": ""},
        "train": {"device": "cpu", "batch_size": batch, "epochs": 1, "progress": False, "log_every": 10_000,
                  "threads": threads},
    })

    def timed(next_batch: Callable[[], Any], step: Callable[[Any], None]) -> tuple[float, float]:
        """(s per step, s per step waiting for the batch) over the steps after ``warmup``."""
        wait, t0 = 0.0, 0.0
        for i in range(steps):
            if i == warmup:
                wait, t0 = 0.0, time.perf_counter()
            ta = time.perf_counter()
            b = next_batch()
            wait += time.perf_counter() - ta
            step(b)
        return (time.perf_counter() - t0) / iters, wait / iters

    with tempfile.TemporaryDirectory(prefix="mde-bench-step-") as td:
        root = Path(td)
        # root/shards_zstd: zstd level 1 over prepare-kitti's default record batches; root/png:
        # the same frames as RGB + 16-bit depth PNG files.
        from mde.data.synth import synth_frame, write_split

        frames = [synth_frame(i, hw[0], hw[1], density=0.2) for i in range(n)]
        write_split(root / "shards_zstd", n, hw[0], hw[1], shard_rows=64, frames=frames, compression="zstd",
                    batch_rows=bench_loader.prepare_default_batch_rows())
        files = bench_loader_baseline.make_pngs(root / "png", frames)
        _log(f"train step {name}: mde Trainer.step, {warmup} warm-up + {iters} timed steps, batch {batch}")
        tr = Trainer(TrainJob(config=cfg, sources=[SourceSpec(root / "shards_zstd")], out=root / "run"))
        assert tr.build() is None
        # The Trainer's loader as built, but with a decoded-column cache smaller than the data:
        # these few frames would sit in the default 256 MB cache, a KITTI split does not
        # (see tools/bench_loader.py).
        tr.loader = cast(Any, _NativeAdapter(ShardLoader(
            [str(root / "shards_zstd")], batch, augment="student", seed=cfg.train.seed, shuffle=True,
            drop_last=True, threads=cfg.data.threads, prefetch=cfg.data.prefetch, normalize="imagenet", cache_mb=1)))
        lr = tr.state.optimizer.param_groups[0]["lr"]
        it = tr.loader.epoch(0)
        mde_s, mde_wait = timed(lambda: next(it), lambda b: tr.step(b, lr))
        cast(Any, it).close()  # a generator: stops the loader's producer thread
        tr.progress.close()
        tr.scalars.close()

        _log(f"train step {name}: plain DataLoader(PIL) + torch loop")
        seed_all(cfg.train.seed)  # as the Trainer does before building its model
        model = create_from_config(cfg.model.model_config()).train()
        o, lo = cfg.optim, cfg.loss
        opt = torch.optim.Adam(model.parameters(), lr=o.lr, betas=(o.betas[0], o.betas[1]), eps=o.eps,
                               weight_decay=o.weight_decay)
        ds: Any = bench_loader_baseline.PngDataset(files)
        dl: DataLoader = DataLoader(ds, batch_size=batch, shuffle=True, num_workers=1,
                        drop_last=True, prefetch_factor=2, worker_init_fn=bench_loader_baseline._worker_init)
        dit = iter(dl)

        def plain_step(b: dict[str, torch.Tensor]) -> None:
            loss = silog_loss(model(b["image"]), b["depth"], form=lo.form, lam=lo.lam, alpha=lo.alpha,
                              min_depth=lo.min_depth)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            float(loss.detach())  # the Trainer reads the loss every step too

        base_s, base_wait = timed(lambda: next(dit), plain_step)
    return {
        "model": name, "batch": batch, "input_hw": list(hw), "augment": "student", "noise": noise,
        "steps_timed": iters, "mde_s_per_step": mde_s, "mde_batch_wait_s_per_step": mde_wait,
        "baseline": "torch DataLoader (1 worker, PIL + numpy from PNG) + the same model, loss and Adam",
        "baseline_s_per_step": base_s, "baseline_batch_wait_s_per_step": base_wait,
        "train_step_speedup": base_s / mde_s,
    }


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
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default torch's choice; 1 is steadier on a busy machine)")
    p.add_argument("--step-model", default="b0", help="model of the train-step comparison")
    p.add_argument("--step-iters", type=int, default=4, help="timed steps per side in the train-step comparison")
    p.add_argument("--no-step", action="store_true", help="skip the train-step comparison")
    p.add_argument("--quick", action="store_true",
                   help="a short run: b0 only, 128x256, 1 warm-up + 1 timed iteration, 3 timed train steps")
    args = p.parse_args(argv)
    if args.quick:
        args.models, args.size, args.warmup, args.iters, args.step_iters = "b0", (128, 256), 1, 1, 3

    if args.threads:
        torch.set_num_threads(args.threads)
    # As mde train and pseudo-label do on CPU (mde.train.runtime.setup_torch): a randomly
    # initialised net's tiny activations are denormals, which make CPU convolutions 10-60x slower.
    torch.set_flush_denormal(True)
    hw = args.size
    figures: dict[str, object] = {
        "flush_denormal": True,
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

    if not args.no_step:
        st = bench_train_step(args.step_model, args.batch, hw, args.warmup, args.step_iters, args.noise,
                              args.threads)
        figures["train_step"] = st
        print(f"\nCPU train step, {st['model']}, {hw[0]}x{hw[1]}, batch {args.batch}, augment=student, "
              f"{st['steps_timed']} timed steps per side, {torch.get_num_threads()} torch threads")
        print(f"{'side':<72}{'s/step':>9}{'batch wait':>12}")
        print(f"{'mde: Trainer.step on ShardLoader (zstd shards, 1 MB cache, 1 thread)':<72}{st['mde_s_per_step']:>9.3f}"
              f"{st['mde_batch_wait_s_per_step']:>12.3f}")
        print(f"{'plain: DataLoader (1 worker, PIL from PNG) + torch step':<72}{st['baseline_s_per_step']:>9.3f}"
              f"{st['baseline_batch_wait_s_per_step']:>12.3f}")
        print(f"{'train_step_speedup':<72}{st['train_step_speedup']:>9.2f}x")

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
