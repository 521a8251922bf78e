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

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# train_compile last: its compile time is the least predictable, so the time budget cuts it first.
SECTIONS = ("data", "train_synthetic", "train_loader", "pseudo_label", "iterate_smoke", "train_stereo",
            "train_compile")
RESULT_TAG = "GPU_CHECK_SECTION "  # the worker's result line of a section starts with this
START_TAG = "GPU_CHECK_START "  # ... and the line saying it starts one
ENV_TAG = "GPU_CHECK_ENV "  # ... and the line describing its torch and device
NEEDS_DATA = ("train_loader", "pseudo_label", "iterate_smoke")
WORKER_START_S = 180.0  # a fresh worker's imports (torch, timm; slow on a busy machine)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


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


# --- sections (each runs in a child process) ------------------------------------------------------


def _setup(s: dict[str, Any]) -> str:
    import torch

    from mde.train.runtime import setup_torch

    dev = s["device"]
    if dev == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("torch.cuda.is_available() is False (no GPU, or a CPU-only torch)")
        dev = "cuda:0"
    # One CPU thread in the dry run: on a busy 2-core box two OpenMP threads stall each other.
    setup_torch(dev, threads=s.get("threads"), deterministic=False)
    torch.manual_seed(0)
    return dev


def section_data(s: dict[str, Any], work: Path) -> dict[str, Any]:
    from mde.format import Manifest
    from mde.kitti.prepare import PrepareConfig, prepare
    from mde.synthetic import make_synthetic

    t0 = time.perf_counter()
    if s.get("world"):
        world = Path(s["world"])
    else:
        world = work / "world"
        make_synthetic(world, drives=s["drives"], frames=s["frames"], seed=0, annotated=True, progress=False)
    t1 = time.perf_counter()
    size = (int(s["size"][0]), int(s["size"][1]))
    summary = prepare(PrepareConfig(
        raw=world, out=work / "data", annotated=world / "data_depth_annotated",
        train_split=str(world / "splits" / "train_files.txt"), test_split=str(world / "splits" / "test_files.txt"),
        image_size=size, labeled_ratio="1:2", train_gt="raw", test_gt="both", shard_rows=64, progress=False,
        workers=min(8, len(os.sched_getaffinity(0))),
    ))
    rows = {d.name: Manifest.read(d).rows for d in sorted((work / "data").iterdir()) if (d / "manifest.json").is_file()}
    return {"data": str(work / "data"), "world": str(world), "rows": rows, "world_s": t1 - t0,
            "prepare_s": time.perf_counter() - t1, "prepare_images_s": summary.get("images_per_s")}


def _train_steps(s: dict[str, Any], dev: str, compile_model: bool = False) -> tuple[Any, Any, bool, bool]:
    """(model or compiled model, step function, bf16, channels_last) as mde.train.loop uses them."""
    import torch

    from mde.model import create, silog_loss

    cuda = dev.startswith("cuda")
    model = create(s["model"], noise=True).to(dev)
    channels_last = amp = cuda  # the trainer's auto: bf16 autocast and channels_last on CUDA, off on CPU
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    model.train()
    net = torch.compile(model, backend=s["compile_backend"]) if compile_model else model
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)

    def step(x: Any, y: Any) -> float:
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.autocast(device_type=dev.split(":")[0], dtype=torch.bfloat16, enabled=amp):
            pred = net(x)
        loss = silog_loss(pred.float(), y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return float(loss.detach())

    return net, step, amp, channels_last


def _sync(dev: str) -> None:
    import torch

    if dev.startswith("cuda"):
        torch.cuda.synchronize()


def _mem(dev: str) -> dict[str, Any]:
    import torch

    if not dev.startswith("cuda"):
        return {}
    return {"peak_memory_gib": torch.cuda.max_memory_allocated() / 2**30}


def _synthetic_batch(s: dict[str, Any], dev: str) -> tuple[Any, Any]:
    import torch

    g = torch.Generator().manual_seed(0)
    h, w = s["size"]
    x = torch.randn(s["batch"], 3, h, w, generator=g).to(dev)
    y = (torch.rand(s["batch"], 1, h, w, generator=g) * 79 + 1) * (torch.rand(s["batch"], 1, h, w, generator=g) < 0.3)
    return x, y.to(dev)


def _timed_steps(step: Any, batches: Any, dev: str, warmup: int, steps: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    losses = []
    for _ in range(warmup):
        losses.append(step(*next(batches)))
    _sync(dev)
    t1 = time.perf_counter()
    n = 0
    for _ in range(steps):
        x, y = next(batches)
        n += int(x.shape[0])
        losses.append(step(x, y))
    _sync(dev)
    t2 = time.perf_counter()
    if not all(math.isfinite(v) for v in losses):
        raise RuntimeError(f"non-finite training loss: {losses}")
    return {"samples_s": n / (t2 - t1), "warmup_s": t1 - t0, "measured_s": t2 - t1, "steps": steps,
            "last_loss": losses[-1]}


def section_train_synthetic(s: dict[str, Any], work: Path, compile_model: bool = False) -> dict[str, Any]:
    import itertools

    dev = _setup(s)
    _, step, amp, cl = _train_steps(s, dev, compile_model)
    x, y = _synthetic_batch(s, dev)
    r = _timed_steps(step, itertools.repeat((x, y)), dev, s["warmup"], s["steps"])
    return {**r, "model": s["model"], "batch": s["batch"], "size": s["size"], "bf16": amp, "channels_last": cl,
            "compile": s["compile_backend"] if compile_model else None, "device": dev, **_mem(dev)}


def section_train_stereo(s: dict[str, Any], work: Path) -> dict[str, Any]:
    sys.path.insert(0, str(ROOT / "tools"))
    import bench_stereo

    dev = _setup(s)
    cuda = dev.startswith("cuda")
    variant = s["model"].split("-")[1]  # effnet-b7-wasp → b7
    hw = (int(s["size"][0]), int(s["size"][1]))
    out: dict[str, Any] = {"batch": s["batch"], "size": s["size"], "bf16": cuda, "channels_last": cuda, "device": dev}
    for key, name in (("samples_s", f"monodepth-effnet-{variant}-wasp"),
                      ("monodepth_samples_s", f"monodepth-effnet-{variant}")):
        out[key] = bench_stereo.samples_per_s(name, s["batch"], hw, __import__("torch").device(dev), cuda, cuda,
                                              s["warmup"], s["steps"])
        out[key.replace("samples_s", "model")] = name
    return {**out, **_mem(dev)}


def section_train_compile(s: dict[str, Any], work: Path) -> dict[str, Any]:
    return section_train_synthetic(s, work, compile_model=True)


def section_train_loader(s: dict[str, Any], work: Path) -> dict[str, Any]:
    import torch

    from mde.train.data import SourceSpec, make_loader

    dev = _setup(s)
    _, step, amp, cl = _train_steps(s, dev)
    data = work / "data"
    loader = make_loader([SourceSpec(data / "labeled"), SourceSpec(data / "val")], s["batch"], augment="default",
                         seed=0, threads=s.get("threads"), prefetch=2)

    def batches() -> Any:
        epoch = 0
        while True:
            for b in loader.epoch(epoch):
                yield (torch.from_numpy(b["image"]).to(dev, non_blocking=True),
                       torch.from_numpy(b["depth"]).to(dev, non_blocking=True))
            epoch += 1

    r = _timed_steps(step, batches(), dev, s["warmup"], s["steps"])
    return {**r, "model": s["model"], "batch": s["batch"], "size": s["size"], "bf16": amp, "channels_last": cl,
            "batches_per_epoch": len(loader), "device": dev, **_mem(dev)}


def section_pseudo_label(s: dict[str, Any], work: Path) -> dict[str, Any]:
    import torch

    from mde.format.checkpoint import save_atomic
    from mde.model import create
    from mde.pseudo.label import PseudoJob, pseudo_label

    dev = _setup(s)
    torch.manual_seed(0)
    m = create(s["model"])
    teacher = work / "teacher.safetensors"
    save_atomic({"model_config": m.config.to_dict(), "model": m.state_dict(), "input_size": list(s["size"]),
                 "name": "Teacher", "generation": 0, "data_fingerprint": "gpu-check"}, teacher)
    del m
    out: dict[str, Any] = {"model": s["model"], "batch": s["pseudo_batch"], "device": dev}

    def run(tag: str, amp: bool) -> tuple[int, float]:
        t0 = time.perf_counter()
        res = pseudo_label(PseudoJob(teacher=teacher, data=work / "data", out=work / f"pseudo-{tag}",
                                     split="unlabeled", batch_size=s["pseudo_batch"], device=dev, amp=amp,
                                     progress=False, threads=s.get("threads"), overwrite=True))
        return res.rows, time.perf_counter() - t0

    def measure(tag: str, amp: bool) -> tuple[int, float]:
        """Frames and seconds of up to 3 runs, until ``pseudo_min_s`` are measured."""
        frames, wall = 0, 0.0
        for i in range(3):
            n, t = run(f"{tag}{i}", amp)
            frames, wall = frames + n, wall + t
            if wall >= s["pseudo_min_s"]:
                break
        return frames, wall

    run("warm", False)  # first-call allocations, cudnn autotuning
    out["frames"], out["wall_s"] = measure("fp32", False)  # as `mde iterate` labels: fp32
    out["frames_s"] = out["frames"] / out["wall_s"]
    if dev.startswith("cuda"):
        n, wall = measure("bf16", True)
        out["bf16_frames_s"] = n / wall
    return {**out, **_mem(dev)}


def section_iterate_smoke(s: dict[str, Any], work: Path) -> dict[str, Any]:
    from mde.cli import main as mde_main

    run = work / "iterate-run"
    n, e = s["smoke_steps"], s["smoke_epochs"]
    sets = ["data.input_size=null", f"model.name={s['smoke_model']}", f"train.batch_size={s['smoke_batch']}",
            f"train.epochs={e}", f"train.steps_per_epoch={n}", f"iterate.student.train.epochs={e}",
            f"iterate.student.train.steps_per_epoch={n}", "data.val_limit=4", "iterate.eval_protocols=[garg]",
            "train.log_every=1", f"pseudo.batch_size={s['pseudo_batch']}"]
    if s["device"] == "cuda":
        sets += ["data.threads=8", "train.threads=4"]  # the tiny preset's single threads are for busy CPUs
    argv = ["iterate", "--data", str(work / "data"), "--out", str(run), "--config", "tiny",
            "--generations", "2", "--device", s["device"], "--no-progress"] + sum((["--set", x] for x in sets), [])
    t0 = time.perf_counter()
    rc = mde_main(argv)
    out: dict[str, Any] = {"rc": rc, "wall_s": time.perf_counter() - t0, "ok": False, "argv": argv}
    if rc != 0:
        raise RuntimeError(f"mde iterate exited {rc} (its messages are on stderr)")
    doc = json.loads((run / "results.json").read_text())
    tables = [(t["gt_variant"], t["protocol"], [r["model"] for r in t["rows"]],
               [r["metrics"]["abs_rel"] for r in t["rows"]]) for t in doc["tables"]]
    facts = json.loads((run / "gen0" / "train.json").read_text())
    out.update({
        "tables": [{"gt_variant": g, "protocol": pr, "models": ms, "abs_rel": v} for g, pr, ms, v in tables],
        "train_facts_gen0": {k: facts.get(k) for k in ("device", "amp_bf16", "channels_last", "loader", "world_size")},
    })
    problems = []
    if {g for g, *_ in tables} != {"annotated", "velo_x"}:
        problems.append(f"expected tables for both test GT variants, got {[g for g, *_ in tables]}")
    for g, pr, ms, v in tables:
        if len(ms) != 3 or not all(math.isfinite(x) for x in v):
            problems.append(f"table {g}/{pr}: models {ms}, abs_rel {v}")
    if s["device"] == "cuda" and not (str(facts.get("device", "")).startswith("cuda") and facts.get("amp_bf16")
                                      and facts.get("channels_last")):
        problems.append(f"gen0 did not train on CUDA with bf16 + channels_last: {out['train_facts_gen0']}")
    if problems:
        raise RuntimeError("; ".join(problems))
    out["ok"] = True
    return out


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
            res = {"ok": True, **globals()[f"section_{name}"](s, work)}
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


# --- the parent ----------------------------------------------------------------------------------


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


class Worker:
    """A worker process running a list of sections; its stdout lines are read by a thread."""

    def __init__(self, names: list[str], s: dict[str, Any], work: Path, report_env: bool) -> None:
        import queue
        import threading

        self.err = tempfile.TemporaryFile(mode="w+")
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", ",".join(names), "--work", str(work),
               "--settings", json.dumps(s)] + (["--report-env"] if report_env else [])
        env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.err, text=True, env=env, cwd=ROOT,
                                     start_new_session=True)
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.env: dict[str, Any] | None = None
        self.ended = False
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def next_tagged(self, timeout: float) -> tuple[str, str] | None:
        """The next START/RESULT line as (tag, rest); None on timeout or when the worker ended."""
        import queue

        deadline = time.perf_counter() + timeout
        while True:
            left = deadline - time.perf_counter()
            if left <= 0:
                return None
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                return None
            if line is None:  # the worker closed its stdout: it ended
                self.ended = True
                return None
            if line.startswith(ENV_TAG):
                self.env = json.loads(line[len(ENV_TAG):])
                continue
            for tag in (START_TAG, RESULT_TAG):
                if line.startswith(tag):
                    return tag, line[len(tag):]
            print(line, file=sys.stderr, flush=True)  # anything else a section printed

    def stderr_tail(self, n: int = 1500) -> str:
        self.err.flush()
        self.err.seek(0)
        return self.err.read()[-n:]

    def stop(self) -> None:
        if self.proc.poll() is None:
            import signal

            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.proc.wait()


def run_sections(wanted: list[str], s: dict[str, Any], work: Path, budget_s: float, t_start: float,
                 on_result: Any = None) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """Run ``wanted`` in order in workers (a fresh one after each failure); every section gets a
    result: its own, or why it failed, timed out or was skipped. Also returns the environment the
    first worker reported (torch, device)."""
    results: dict[str, dict[str, Any]] = {}
    env: dict[str, Any] = {}

    def record(name: str, r: dict[str, Any]) -> None:
        results[name] = r
        if on_result is not None:
            on_result(name, r)

    pending = list(wanted)
    while pending:
        if "data" in results and not results["data"].get("ok"):
            for name in [x for x in pending if x in NEEDS_DATA]:
                record(name, {"ok": False, "error": "skipped: the data section failed", "seconds": 0.0})
            pending = [x for x in pending if x not in NEEDS_DATA]
            if not pending:
                break
        left = budget_s - (time.perf_counter() - t_start)
        if left < 10:
            for name in pending:
                record(name, {"ok": False, "error": f"skipped: time budget {budget_s:.0f} s spent", "seconds": 0.0})
            break
        w = Worker(pending, s, work, report_env=not env)
        log(f"[gpu_check] worker {w.proc.pid}: {', '.join(pending)}")
        try:
            started = w.next_tagged(min(WORKER_START_S, left))
            while started is not None and started[0] == START_TAG:
                name = started[1]
                t0 = time.perf_counter()
                left = budget_s - (t0 - t_start)
                if left < 10:
                    break  # the outer loop marks this and the rest as skipped
                limit = min(float(s["timeouts"][name]), left)
                log(f"[gpu_check] {name} (timeout {limit:.0f} s) ...")
                got = w.next_tagged(limit)
                pending.remove(name)
                if got is None:
                    if w.ended:
                        try:
                            code: int | None = w.proc.wait(timeout=10)
                        except subprocess.TimeoutExpired:
                            code = None
                        why = f"worker crashed (exit {code})"
                    else:
                        why = f"timed out after {limit:.0f} s"
                    w.stop()
                    record(name, {"ok": False, "error": why, "seconds": time.perf_counter() - t0,
                                  "stderr_tail": w.stderr_tail()})
                    break
                r = json.loads(got[1])
                r.pop("section", None)
                if not r.get("ok"):
                    r["stderr_tail"] = w.stderr_tail()
                record(name, r)
                if not r.get("ok"):
                    break
                started = w.next_tagged(30.0) if pending else None
            else:
                if pending and started is None:  # the worker never started the next section
                    name = pending.pop(0)
                    w.stop()
                    record(name, {"ok": False, "error": f"worker did not start it (exit {w.proc.poll()})",
                                  "seconds": 0.0, "stderr_tail": w.stderr_tail()})
        finally:
            w.stop()
            env = env or w.env or {}
    return results, env


def summary_line(name: str, r: dict[str, Any]) -> str:
    if not r.get("ok"):
        return f"{name:<16} FAILED ({r.get('seconds', 0):.0f} s): {r.get('error')}"
    if name == "data":
        return f"{name:<16} ok ({r['seconds']:.0f} s): {r['rows']}"
    if name == "train_stereo":
        def f(v: float | None) -> str:
            return "OOM" if v is None else f"{v:.1f}"
        return (f"{name:<16} {f(r['samples_s'])} samples/s {r['model']}, {f(r['monodepth_samples_s'])} "
                f"{r['monodepth_model']} (b{r['batch']} {r['size'][0]}x{r['size'][1]}, bf16 {'on' if r['bf16'] else 'off'})")
    if name.startswith("train_"):
        extra = f", warm-up (incl. compile) {r['warmup_s']:.0f} s" if r.get("compile") else ""
        mem = f", peak {r['peak_memory_gib']:.1f} GiB" if "peak_memory_gib" in r else ""
        return (f"{name:<16} {r['samples_s']:.1f} samples/s ({r['model']} b{r['batch']} {r['size'][0]}x{r['size'][1]}, "
                f"bf16 {'on' if r['bf16'] else 'off'}, channels_last {'on' if r['channels_last'] else 'off'}"
                f"{', compile ' + r['compile'] if r.get('compile') else ''}{extra}{mem})")
    if name == "pseudo_label":
        bf = f", bf16 {r['bf16_frames_s']:.1f}" if "bf16_frames_s" in r else ""
        return f"{name:<16} {r['frames_s']:.1f} frames/s fp32{bf} ({r['model']} b{r['batch']}, {r['frames']} frames)"
    if name == "iterate_smoke":
        return f"{name:<16} ok in {r['wall_s']:.0f} s; gen0 {r['train_facts_gen0']}; tables {r['tables']}"
    return f"{name:<16} ok"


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
