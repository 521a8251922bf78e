#!/usr/bin/env python
"""GPU check: mde's CUDA code paths in one run of at most ~8 minutes on one H100.

Sections run one after another in a worker process, each under its own timeout; a section that
fails, hangs or crashes ends its worker (a hang is killed), and a fresh worker takes over the rest,
so one failure (a poisoned CUDA context included) still leaves the others to report:

``data``            a synthetic KITTI-format world (mde.synthetic; ``--world`` reuses one) prepared
                    by ``mde prepare-kitti`` at 256×512: labeled : unlabeled 1:2 plus val (raw lidar
                    GT, both cameras), test and test-annotated at native size.
``train_synthetic`` B7 training samples/s at 256×512 on one in-memory batch kept on the device
                    (bf16 autocast + channels_last, Adam, SILog: the steps of mde.train.loop).
``train_loader``    the same steps fed by the Rust loader (mde.train.data.make_loader, training
                    augmentation) from the prepared 256×512 labeled and val shards.
``pseudo_label``    mde.pseudo.label.pseudo_label frames/s over the unlabeled split with a random B7
                    teacher (fp32, as ``mde iterate`` labels; and with bf16 autocast).
``iterate_smoke``   ``mde iterate`` (the CLI, in the worker) for 2 generations on the GPU (B0, a few
                    steps per model), checked for a complete run with finite figures on both test GT
                    variants; the teacher's train.json says whether bf16 and channels_last were on.
``train_stereo``    the stereo objective's training samples/s (thesis Table 4.5; tools/bench_stereo.py):
                    monodepth-effnet-B7-wasp and monodepth-effnet-B7 at 256×512 on an in-memory
                    pair (bf16 + channels_last, Monodepth's loss, Adam).
``train_compile``   ``train_synthetic`` with ``torch.compile`` (compile time reported apart); run
                    last, so the time budget cuts it first.

Not covered: NCCL and SyncBatchNorm (DDP needs two GPUs; NCCL refuses two ranks on one device).

The last stdout line is one JSON object: ``train_loader_samples_s``, ``train_synthetic_samples_s``,
``train_compile_samples_s``, ``train_compile_warmup_s``, ``pseudo_label_frames_s``,
``train_stereo_samples_s`` (the -wasp model), ``train_stereo_monodepth_samples_s``,
``pseudo_label_bf16_frames_s``, ``iterate_smoke_ok``, ``device``, ``torch_version``, ``errors``
(section → message, empty when all ran) and ``sections`` (every section's details).

    tools/gpu_check.sh                      # on the GPU machine (see there for the setup)
    python tools/gpu_check.py --cpu-dry-run # the same sections on CPU at toy sizes (tests)
    python tools/gpu_check.py --cpu-dry-run --world DIR   # ... on an existing synthetic world
"""

# Four jobs, one module each (kept out of the docstring, which is --help): this one (settings,
# flags, the last line's JSON), the sections (gpu_check_sections.py), the worker process
# (gpu_check_worker.py) and the parent that runs workers under timeouts (gpu_check_parent.py).

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))  # the other gpu_check_* modules, also when imported from elsewhere

from gpu_check_parent import NEEDS_DATA, run_sections, summary_line  # noqa: E402
from gpu_check_worker import environment, run_worker  # noqa: E402

# train_compile last: its compile time is the least predictable, so the time budget cuts it first.
SECTIONS = ("data", "train_synthetic", "train_loader", "pseudo_label", "iterate_smoke", "train_stereo",
            "train_compile")


# --- settings ----------------------------------------------------------------------------------


def settings(a: argparse.Namespace) -> dict[str, Any]:
    """Sizes of the run: the real check, or toy sizes on CPU (--cpu-dry-run)."""
    s: dict[str, Any]
    if a.cpu_dry_run:
        s = {"device": "cpu", "model": "effnet-b0-wasp", "size": [64, 128], "batch": 2, "steps": 3,
             "warmup": 1, "drives": 4, "frames": 3, "pseudo_batch": 4, "pseudo_min_s": 0, "smoke_model": "effnet-b0-wasp",
             "smoke_steps": 1, "smoke_epochs": 1, "smoke_batch": 2, "compile_backend": "eager", "threads": 1,
             "timeouts": {"data": 150, "train_synthetic": 60, "train_loader": 60, "train_compile": 90,
                          "pseudo_label": 60, "iterate_smoke": 180, "train_stereo": 90}}
    else:
        s = {"device": "cuda", "model": a.model, "size": [256, 512], "batch": a.batch, "steps": 30,
             "warmup": 5, "drives": 8, "frames": 12, "pseudo_batch": 8, "pseudo_min_s": 5, "smoke_model": "effnet-b0-wasp",
             "smoke_steps": 4, "smoke_epochs": 2, "smoke_batch": 4, "compile_backend": "inductor", "threads": None,
             "timeouts": {"data": 120, "train_synthetic": 90, "train_loader": 90, "train_compile": 210,
                          "pseudo_label": 90, "iterate_smoke": 180, "train_stereo": 120}}
    if a.steps:
        s["steps"] = a.steps
    s["world"] = str(a.world) if a.world else None
    for item in a.section_timeout:
        name, _, secs = item.partition("=")
        if name not in s["timeouts"]:
            raise SystemExit(f"--section-timeout {item}: no section {name!r} ({', '.join(SECTIONS)})")
        s["timeouts"][name] = float(secs)
    return s


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cpu-dry-run", action="store_true",
                    help="every section on CPU at toy sizes (B0, 64x128, a few steps): tests the script")
    ap.add_argument("--model", default="effnet-b7-wasp", help="model of the training and labelling figures")
    ap.add_argument("--batch", type=int, default=4, help="training batch (default 4, the thesis's)")
    ap.add_argument("--steps", type=int, default=None,
                    help="measured training steps per figure (default 30; 3 with --cpu-dry-run)")
    ap.add_argument("--budget-s", type=float, default=460.0,
                    help="stop starting sections after this many seconds (default 460: the whole run stays "
                         "under 8 minutes)")
    ap.add_argument("--only", action="append", choices=SECTIONS, help="run only these sections (repeatable; "
                    "the loader, pseudo_label and iterate_smoke sections need data)")
    ap.add_argument("--work", type=Path, default=None, help="work directory (default: a temporary one)")
    ap.add_argument("--world", type=Path, default=None,
                    help="an existing synthetic world (mde make-synthetic, with annotated GT) instead of a new one")
    ap.add_argument("--worker", help=argparse.SUPPRESS)  # worker mode: comma-separated sections
    ap.add_argument("--settings", help=argparse.SUPPRESS)
    ap.add_argument("--report-env", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--section-timeout", action="append", default=[], metavar="NAME=S",
                    help="override one section's timeout in seconds (repeatable)")
    a = ap.parse_args(argv)
    if a.worker:
        return run_worker(a.worker.split(","), json.loads(a.settings), a.work, a.report_env)

    t_start = time.perf_counter()
    s = settings(a)
    wanted = [x for x in SECTIONS if x in (a.only or SECTIONS)]
    if any(x in wanted for x in NEEDS_DATA) and "data" not in wanted:
        wanted = ["data", *wanted]
    with tempfile.TemporaryDirectory(prefix="mde-gpu-check-") as td:
        work = a.work or Path(td)
        work.mkdir(parents=True, exist_ok=True)
        sections, env = run_sections(wanted, s, work, a.budget_s, t_start,
                                     on_result=lambda name, r: print(summary_line(name, r), flush=True))
    if not env:  # no worker got as far as reporting (e.g. torch does not import)
        env = environment()
    res: dict[str, Any] = {"check": "mde gpu_check", "dry_run": bool(a.cpu_dry_run), "device": env.get("device"),
                           "torch_version": env.get("torch_version"), "environment": env}

    def get(sec: str, key: str) -> Any:
        r = sections.get(sec, {})
        return r.get(key) if r.get("ok") else None

    res.update({
        "train_synthetic_samples_s": get("train_synthetic", "samples_s"),
        "train_loader_samples_s": get("train_loader", "samples_s"),
        "train_compile_samples_s": get("train_compile", "samples_s"),
        "train_compile_warmup_s": get("train_compile", "warmup_s"),
        "pseudo_label_frames_s": get("pseudo_label", "frames_s"),
        "train_stereo_samples_s": get("train_stereo", "samples_s"),
        "train_stereo_monodepth_samples_s": get("train_stereo", "monodepth_samples_s"),
        "pseudo_label_bf16_frames_s": get("pseudo_label", "bf16_frames_s"),
        "iterate_smoke_ok": bool(get("iterate_smoke", "ok")),
        "loader_efficiency": None,
        "errors": {k: v.get("error") for k, v in sections.items() if not v.get("ok")},
        "sections": sections,
        "settings": {k: v for k, v in s.items() if k != "timeouts"},
        "total_s": time.perf_counter() - t_start,
    })
    if res["train_loader_samples_s"] and res["train_synthetic_samples_s"]:
        res["loader_efficiency"] = res["train_loader_samples_s"] / res["train_synthetic_samples_s"]
    print(json.dumps(res, default=str), flush=True)
    return 0 if not res["errors"] else 1


if __name__ == "__main__":
    sys.exit(main())
