#!/usr/bin/env python
"""Inference speed on this CPU: torch eager vs onnxruntime on the same exported network.

For each ``--models`` entry (default b0 and b5, the ``effnet-bN-wasp`` depth models, randomly
initialised: nothing is downloaded), at ``--size`` (default 256x512, the thesis input), batch 1:
a checkpoint is written to a temporary folder and exported with ``mde export``'s code path
(``mde.deploy.export.export_onnx``, one check sample), then the same normalised random input is run
``--frames`` times (after ``--warmup`` untimed runs) by the torch model in eval mode under
``inference_mode`` and by an onnxruntime CPU session; both get ``--threads`` threads (torch
``set_num_threads``, onnxruntime ``intra_op_num_threads``). Frames/s = frames / wall-clock of the
timed runs; ``<model>_onnx_speedup`` = onnx frames/s ÷ torch frames/s. The model only: reading,
resizing and writing frames are not part of it (``mde predict``'s summary line reports those end to
end).

The last stdout line is one JSON object with all figures; above it a table. Progress goes to
stderr. On a shared machine the figures are noisy: run it when nothing else does, or compare
ratios within one run. torch's OpenMP threads lose more than onnxruntime's pool when the cores are
busy (measured with load average ~9 on 2 cores: B0 at 256x512 took 3.5 s a frame in torch at 2
threads, 1.3 s at 1), so on a loaded machine the speed-up is inflated.

    PYTHONPATH=. .venv/bin/python tools/bench_predict.py                  # b0, b5 at 256x512, 10 frames
    PYTHONPATH=. .venv/bin/python tools/bench_predict.py --frames 5 --threads 2
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from mde.deploy.export import export_onnx
from mde.format.checkpoint import save_atomic
from mde.model import create, list_models


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _hw(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 256x512, got {text!r}") from None
    return h, w


def _fps(run, x, warmup: int, frames: int) -> float:  # noqa: ANN001
    for _ in range(warmup):
        run(x)
    t0 = time.perf_counter()
    for _ in range(frames):
        run(x)
    return frames / (time.perf_counter() - t0)


def bench(short: str, hw: tuple[int, int], frames: int, warmup: int, threads: int, tmp: Path) -> dict[str, float]:
    name = f"effnet-{short}-wasp"
    if name not in list_models():
        raise SystemExit(f"unknown model {short!r}; use b0..b7")
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = create(name).eval()
    ckpt, onnx_path = tmp / f"{short}.safetensors", tmp / f"{short}.onnx"
    save_atomic({"model_config": model.config.to_dict(), "model": model.state_dict(), "input_size": list(hw)}, ckpt)
    _log(f"{name}: exporting at {hw[0]}x{hw[1]}")
    report = export_onnx(ckpt, onnx_path, samples=1)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    session = ort.InferenceSession(str(onnx_path), sess_options=opts, providers=["CPUExecutionProvider"])
    x = torch.randn(1, 3, *hw, generator=torch.Generator().manual_seed(1))
    xn = x.numpy()

    def run_torch(t: torch.Tensor) -> None:
        with torch.inference_mode():
            model(t)

    def run_onnx(a: np.ndarray) -> None:
        session.run(["depth"], {"image": a})

    _log(f"{name}: torch eager, {warmup} warm-up + {frames} timed frames")
    torch_fps = _fps(run_torch, x, warmup, frames)
    _log(f"{name}: onnxruntime, {warmup} warm-up + {frames} timed frames")
    onnx_fps = _fps(run_onnx, xn, warmup, frames)
    return {f"{short}_torch_fps": torch_fps, f"{short}_onnx_fps": onnx_fps, f"{short}_onnx_speedup": onnx_fps / torch_fps,
            f"{short}_export_max_rel_diff": report.max_rel_diff, f"{short}_onnx_mb": report.bytes / 1e6}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", default="b0,b5", help="comma-separated b0..b7 (default b0,b5)")
    ap.add_argument("--size", type=_hw, default=(256, 512), help="HxW, multiples of 32 (default 256x512)")
    ap.add_argument("--frames", type=int, default=10, help="timed frames per model and runtime (default 10)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed frames first (default 2)")
    ap.add_argument("--threads", type=int, default=2, help="threads for torch and onnxruntime (default 2)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    figures: dict[str, object] = {
        "size": list(a.size), "frames": a.frames, "threads": a.threads, "torch": torch.__version__,
        "onnxruntime": ort.__version__, "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(), "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    shorts = [s.strip() for s in a.models.split(",") if s.strip()]
    with tempfile.TemporaryDirectory(prefix="mde-bench-predict-") as td:
        for short in shorts:
            figures.update(bench(short, a.size, a.frames, a.warmup, a.threads, Path(td)))
    h, w = a.size
    print(f"inference at {h}x{w}, batch 1, {a.threads} threads, {a.frames} frames (load average "
          f"{figures['load_avg_1min']} at start)")
    print(f"{'model':<16}{'torch fr/s':>12}{'onnx fr/s':>12}{'speed-up':>10}{'max rel diff':>14}")
    for short in shorts:
        print(f"{'effnet-' + short + '-wasp':<16}{figures[f'{short}_torch_fps']:>12.2f}"
              f"{figures[f'{short}_onnx_fps']:>12.2f}{figures[f'{short}_onnx_speedup']:>9.2f}x"
              f"{figures[f'{short}_export_max_rel_diff']:>14.1e}")
    print(json.dumps({k: float(f"{v:.4g}") if isinstance(v, float) else v for k, v in figures.items()}))


if __name__ == "__main__":
    main()
