"""The sections of tools/gpu_check.py: each measures one CUDA code path of mde and returns its
figures as a dict (it runs in a worker process; tools/gpu_check_worker.py)."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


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
    ))  # workers: the config's default, mde.cpus.default_workers()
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
