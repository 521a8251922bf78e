"""The worker process of tools/gpu_check.py: runs sections in order and prints one tagged line
per section started and finished, which the parent (tools/gpu_check_parent.py) reads."""

from __future__ import annotations

import json
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import gpu_check_sections

RESULT_TAG = "GPU_CHECK_SECTION "  # the worker's result line of a section starts with this
START_TAG = "GPU_CHECK_START "  # ... and the line saying it starts one
ENV_TAG = "GPU_CHECK_ENV "  # ... and the line describing its torch and device


FAULTS_ENV = "MDE_GPU_CHECK_FAULTS"  # tests: "section:raise|hang|crash,..." makes those sections fail


def _inject_fault(name: str) -> None:
    for item in filter(None, os.environ.get(FAULTS_ENV, "").split(",")):
        sec, _, how = item.partition(":")
        if sec != name:
            continue
        if how == "hang":
            time.sleep(3600)
        if how == "crash":
            os._exit(139)
        raise RuntimeError(f"injected fault in {name}")


def run_worker(names: list[str], s: dict[str, Any], work: Path, report_env: bool) -> int:
    """Worker process: run ``names`` in order, one tagged result line each; stop at the first
    failure (exit 3) so that the parent goes on in a fresh process."""
    import warnings

    warnings.filterwarnings("ignore")
    if report_env:
        print(ENV_TAG + json.dumps(environment(), default=str), flush=True)
    for name in names:
        print(START_TAG + name, flush=True)
        t0 = time.perf_counter()
        try:
            _inject_fault(name)
            res = {"ok": True, **getattr(gpu_check_sections, f"section_{name}")(s, work)}
        except BaseException as e:  # noqa: BLE001 - report everything, the parent goes on
            traceback.print_exc()
            res = {"ok": False, "error": f"{type(e).__name__}: {e}"[-1500:]}
        res["seconds"] = time.perf_counter() - t0
        print(RESULT_TAG + json.dumps({"section": name, **res}, default=str), flush=True)
        if not res["ok"]:
            return 3
        _free(s)
    return 0


def _free(s: dict[str, Any]) -> None:
    import gc

    gc.collect()
    if s["device"] == "cuda":
        import torch

        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()


def environment() -> dict[str, Any]:
    env: dict[str, Any] = {"python": sys.version.split()[0]}
    try:
        import torch

        env["torch_version"] = torch.__version__
        env["cuda_available"] = torch.cuda.is_available()
        env["cuda_version"] = torch.version.cuda
        env["device"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"
        env["gpus"] = torch.cuda.device_count()
        if torch.cuda.is_available():
            env["bf16_supported"] = torch.cuda.is_bf16_supported()
    except Exception as e:  # noqa: BLE001
        env["torch_error"] = f"{type(e).__name__}: {e}"
        env.setdefault("torch_version", None)
        env.setdefault("device", None)
    try:
        from mde import _native

        env["mde_native"] = {"version": _native.__version__, "profile": _native.build_profile}
    except Exception as e:  # noqa: BLE001
        env["mde_native_error"] = f"{type(e).__name__}: {e}"
    return env
