"""Supervised training on prepared shards (``mde train``; each generation of ``mde iterate``).

One call of :func:`train` trains one model into an output directory::

    OUT/config.json     the resolved config (+ hash, sources, fingerprint)
    OUT/checkpoint.pt   latest state; the final model once training is complete
    OUT/epoch-NNN.pt    copies kept after the epochs in ``train.keep_epochs``
    OUT/history.jsonl   one record per epoch: generation, name, epoch, loss, lr, steps, val_*
    OUT/scalars.csv     step, epoch, loss, lr, elapsed seconds (every ``train.log_every`` steps)
    OUT/progress.json   where the last checkpoint stands (step, epoch, batch, complete)
    OUT/train.json      run facts that are not part of the model: device, timings, resumes
    OUT/tb/             TensorBoard scalars, when tensorboard is installed

Checkpoints are written after every epoch, every ``train.checkpoint_every`` steps, and when
SIGTERM/SIGINT arrives (the step in flight finishes first). Rerunning resumes from the saved
step: model, optimiser, scheduler, RNG states and loader position are restored, so a resumed
CPU run reproduces the uninterrupted one bit for bit.
"""

from __future__ import annotations

import contextlib
import csv
import itertools
import json
import logging
import math
import os
import signal
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mde import __version__
from mde.errors import InputError, RunInterrupted
from mde.format import Manifest, manifest_path, sha256_file, write_json_atomic, write_lines_atomic
from mde.train import checkpoint as ckpt_io
from mde.train import ddp
from mde.train.config import Config, config_hash, lr_factor
from mde.train.data import SourceSpec, make_loader, normalize_images, split_size

log = logging.getLogger(__name__)

__all__ = ["TrainJob", "TrainResult", "train", "resolve_device", "data_fingerprint",
           "CHECKPOINT", "HISTORY"]

CHECKPOINT = "checkpoint.pt"
HISTORY = "history.jsonl"


def _on_step(out: Path, step: int) -> None:
    """Hook called on rank 0 after every optimiser step (no-op; tests patch it to pace a run)."""


@dataclass
class TrainJob:
    config: Config
    sources: list[SourceSpec]
    out: Path
    val_data: Path | None = None  # a prepared dataset dir holding config.data.val_split
    name: str = "model"
    generation: int = 0
    train_data: str = "GT"
    resume: bool = True
    # A checkpoint of another config or other data is discarded (iterate, after an upstream
    # step was redone) instead of refused.
    restart_stale: bool = False
    # Called on rank 0 after every optimiser step with (step, loss); tests use it.
    on_step: Callable[[int, float], None] | None = None


@dataclass
class TrainResult:
    checkpoint: Path
    sha256: str
    steps: int
    epochs: int
    history: list[dict[str, Any]]
    resumed_from: list[int] = field(default_factory=list)
    seconds: float = 0.0
    already_complete: bool = False


def resolve_device(device: str, local_rank: int = 0) -> str:
    import torch

    if device == "auto":
        return f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        return f"cuda:{local_rank}"
    return device


def data_fingerprint(sources: list[SourceSpec]) -> str:
    """Content hash of the training data: each source's shard sha256s and, for pseudo-labeled
    sources, the pseudo-label generation's fingerprint (which chains to its teacher)."""
    parts = []
    for s in sources:
        man = Manifest.read(s.path)
        item: dict[str, Any] = {
            "split": man.split,
            "shards": [e.sha256 for e in man.shards],
            "weight": s.weight,
        }
        if s.depth_from is not None:
            pm = Manifest.read(s.depth_from)
            item["pseudo_fingerprint"] = pm.fingerprint or [e.sha256 for e in pm.shards]
        parts.append(item)
    return config_hash(parts)


# ---------------------------------------------------------------------------------------------


class _StopFlag:
    """SIGTERM/SIGINT set a flag; the loop checkpoints at the next step boundary and stops.
    A second signal restores the previous handler's behaviour (e.g. Ctrl-C twice kills)."""

    def __init__(self) -> None:
        self.set = False
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def _handler(self, signum: int, frame: Any) -> None:
        if self.set:
            old = self._old.get(signum)
            if callable(old):
                old(signum, frame)
            else:
                raise KeyboardInterrupt
            return
        self.set = True
        self.signum = signum

    @contextlib.contextmanager
    def installed(self) -> Iterator[_StopFlag]:
        import threading

        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._old[sig] = signal.signal(sig, self._handler)
        try:
            yield self
        finally:
            for num, h in self._old.items():
                signal.signal(num, h)


def _setup_torch(cfg: Config, device: str) -> None:
    import torch

    t = cfg.train
    if t.threads:
        torch.set_num_threads(int(t.threads))
    if device == "cpu":
        # Tiny feature maps of a randomly initialised net produce denormals; on x86 CPUs they
        # make convolutions 10-60x slower. Flushing them changes nothing measurable.
        torch.set_flush_denormal(True)
    det = t.deterministic if t.deterministic != "auto" else device == "cpu"
    if det:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False
    elif device.startswith("cuda"):
        torch.backends.cudnn.benchmark = True
    if device.startswith("cuda"):
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True


def _seed_all(seed: int) -> None:
    import random

    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _changed_keys(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _changed_keys(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}")
    return out


class _ValSet:
    """The first ``val_limit`` rows with GT of the val split, kept in memory."""

    def __init__(self, data_dir: Path, split: str, limit: int | None) -> None:
        from mde.eval.data import iter_test_rows

        self.keys: list[str] = []
        self.images: list[np.ndarray] = []
        self.depths: list[np.ndarray] = []
        for row in iter_test_rows(data_dir, split):
            if row["depth"] is None:
                continue
            self.keys.append(row["key"])
            self.images.append(np.array(row["image"]))
            self.depths.append(np.array(row["depth"]))
            if limit is not None and len(self.keys) >= limit:
                break

    def __len__(self) -> int:
        return len(self.keys)


def _validate(model: Any, val: _ValSet, size: tuple[int, int], device: str, amp: bool, batch: int) -> dict[str, float]:
    import torch
    import torch.nn.functional as F

    from mde.eval.evaluate import score_frames

    was_training = model.training
    model.eval()
    frames = []
    with torch.inference_mode():
        for i in range(0, len(val), batch):
            imgs = np.stack(val.images[i : i + batch])
            x = torch.from_numpy(normalize_images(imgs)).to(device)
            if tuple(x.shape[-2:]) != size:
                x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
            with torch.autocast(device_type=device.split(":")[0], dtype=torch.bfloat16, enabled=amp):
                y = model(x).float()[:, 0].cpu().numpy()
            frames += list(zip(val.keys[i : i + batch], y, val.depths[i : i + batch]))
    model.train(was_training)
    res = score_frames(frames, protocols=("none",))["none"]
    return {"abs_rel": res.metrics["abs_rel"], "rmse": res.metrics["rmse"], "a1": res.metrics["a1"],
            "n": res.n_images}


class _Scalars:
    """scalars.csv (+ TensorBoard if installed) on rank 0; truncated to the resume step."""

    FIELDS = ("step", "epoch", "loss", "lr", "elapsed_s")

    def __init__(self, out: Path, resume_step: int, enabled: bool) -> None:
        self.enabled = enabled
        self.path = out / "scalars.csv"
        self.tb = None
        if not enabled:
            return
        rows: list[list[str]] = []
        if self.path.is_file() and resume_step > 0:
            with self.path.open() as f:
                r = csv.reader(f)
                next(r, None)
                rows = [row for row in r if row and int(row[0]) <= resume_step]
        write_lines_atomic(self.path, [",".join(self.FIELDS)] + [",".join(r) for r in rows])
        self.f = self.path.open("a")
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out / "tb"), purge_step=resume_step + 1 if resume_step else None)
        except Exception:  # tensorboard not installed
            self.tb = None

    def add(self, step: int, epoch: int, loss: float, lr: float, elapsed: float) -> None:
        if not self.enabled:
            return
        self.f.write(f"{step},{epoch},{loss:.6g},{lr:.6g},{elapsed:.2f}\n")
        self.f.flush()
        if self.tb is not None:
            self.tb.add_scalar("train/loss", loss, step)
            self.tb.add_scalar("train/lr", lr, step)

    def add_epoch(self, step: int, rec: dict[str, Any]) -> None:
        if self.tb is not None:
            for k, v in rec.items():
                if k.startswith("val_") or k == "loss":
                    self.tb.add_scalar(f"epoch/{k}", v, step)

    def close(self) -> None:
        if self.enabled:
            self.f.close()
            if self.tb is not None:
                self.tb.close()


def _progress(total: int, initial: int, enabled: bool, desc: str) -> Any:
    if enabled:
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, desc=desc, unit="step", dynamic_ncols=True, file=sys.stderr,
                    smoothing=0.1)
    return None


def _log(bar: Any, msg: str) -> None:
    log.info(msg)  # mde.log's handler writes through tqdm.write, so a running bar stays intact


# ---------------------------------------------------------------------------------------------


def train(job: TrainJob) -> TrainResult:
    """Train (or resume, or find complete) the model of ``job``; see the module docstring."""
    import torch

    cfg = job.config
    t0 = time.perf_counter()
    info = ddp.setup(cfg.train.device)
    device = resolve_device(cfg.train.device, info.local_rank)
    _setup_torch(cfg, device)
    out = Path(job.out)
    ck_path = out / CHECKPOINT
    main = info.main

    for s in job.sources:
        if not manifest_path(s.path).is_file():
            raise InputError(f"{s.path}: not a prepared split (no manifest.json); run `mde prepare-kitti` first")
    stored = split_size(job.sources[0].path)
    size: tuple[int, int] = (int(cfg.data.input_size[0]), int(cfg.data.input_size[1])) if cfg.data.input_size \
        else stored
    if size[0] % 32 or size[1] % 32:
        raise InputError(
            f"the training size {size[0]}x{size[1]} (the stored size of {job.sources[0].path}) is not a multiple "
            "of 32; set data.input_size or prepare with such an --image-size (e.g. 256x512)"
        )
    fingerprint = data_fingerprint(job.sources)
    chash = cfg.hash()

    resume_ck: dict[str, Any] | None = None
    if ck_path.is_file():
        if not job.resume:
            raise InputError(f"{out} already holds {CHECKPOINT}; pass --resume to continue it, or use a new --out")
        resume_ck = ckpt_io.load(ck_path)
        stale = resume_ck.get("config_hash") != chash or resume_ck.get("data_fingerprint") != fingerprint
        if stale and job.restart_stale:
            if main:
                log.warning(f"{job.name}: {ck_path} belongs to another config or other data; starting afresh")
            resume_ck = None
    if resume_ck is not None:
        if resume_ck.get("config_hash") != chash:
            changed = _changed_keys(resume_ck.get("config", {}), cfg.training_dict())
            raise InputError(
                f"{ck_path} was trained with a different config (changed: {', '.join(changed) or 'unknown'}); "
                "rerun with the same config to resume, or use a new --out"
            )
        if resume_ck.get("data_fingerprint") != fingerprint:
            raise InputError(
                f"{ck_path} was trained on different data (fingerprint {str(resume_ck.get('data_fingerprint'))[:12]} "
                f"!= {fingerprint[:12]}); use a new --out"
            )
        if resume_ck.get("complete"):
            if main:  # a run killed between the final checkpoint and the history file
                write_lines_atomic(out / HISTORY, [json.dumps(r, sort_keys=True) for r in resume_ck.get("history", [])])
            ddp.barrier()
            return TrainResult(ck_path, sha256_file(ck_path), int(resume_ck["step"]),
                               int(resume_ck["epoch"]), list(resume_ck.get("history", [])),
                               already_complete=True)

    world = info.world_size
    if cfg.train.batch_size % world:
        raise InputError(f"train.batch_size {cfg.train.batch_size} (global) is not divisible by {world} ranks")
    per_rank = cfg.train.batch_size // world
    noise = cfg.model.noise
    loader = make_loader(
        job.sources, per_rank, augment=cfg.data.resolved_augment(noise), seed=cfg.train.seed,
        rank=info.rank, world_size=world, shuffle=True, drop_last=True, threads=cfg.data.threads,
        prefetch=cfg.data.prefetch, output_size=size if cfg.data.input_size else None,
    )
    n_batches = len(loader)
    if cfg.train.steps_per_epoch:
        n_batches = min(n_batches, cfg.train.steps_per_epoch)
    if n_batches < 1:
        raise InputError(f"the training data is smaller than one batch of {per_rank} per rank")
    epochs = cfg.train.epochs
    total_steps = epochs * n_batches

    # --- model, optimiser, schedule --------------------------------------------------------
    from mde.model import create_from_config

    model_cfg = cfg.model.model_config()
    _seed_all(cfg.train.seed)
    model = create_from_config(model_cfg)
    cuda = device.startswith("cuda")
    use_cl = cfg.train.channels_last if cfg.train.channels_last != "auto" else cuda
    model.to(device)
    if use_cl:
        model.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr, betas=(cfg.optim.betas[0], cfg.optim.betas[1]), eps=cfg.optim.eps,
                           weight_decay=cfg.optim.weight_decay)
    o = cfg.optim
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda e: lr_factor(e, o.lr_decay_start, o.lr_decay_every, o.lr_decay_factor))
    amp = cfg.train.amp == "bf16" or (cfg.train.amp == "auto" and cuda)

    epoch, batch, step = 0, 0, 0
    loss_sum, loss_n, skipped = 0.0, 0, 0
    history: list[dict[str, Any]] = []
    resumed_from: list[int] = []
    if resume_ck is not None:
        model.load_state_dict(resume_ck["model"])
        opt.load_state_dict(resume_ck["optimizer"])
        sched.load_state_dict(resume_ck["scheduler"])
        epoch, batch, step = int(resume_ck["epoch"]), int(resume_ck["batch"]), int(resume_ck["step"])
        loss_sum, loss_n, skipped = resume_ck["epoch_loss"]
        history = list(resume_ck.get("history", []))
        rngs = resume_ck["rng"]
        if len(rngs) == world:
            ckpt_io.set_rng_state(rngs[info.rank])
        else:  # resumed on another world size: ranks beyond the saved ones reseed
            ckpt_io.set_rng_state(rngs[info.rank % len(rngs)])
        train_info = _read_json(out / "train.json")
        resumed_from = list(train_info.get("resumed_from", [])) + [step]
    elif info.rank:
        torch.manual_seed(cfg.train.seed + 1000 * info.rank)  # own noise streams per rank

    net: Any = model
    if info.distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        sync_bn = cfg.train.sync_bn if cfg.train.sync_bn != "auto" else cuda
        if sync_bn:
            net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
        net = DDP(net, device_ids=[info.local_rank] if cuda else None)
        model = net.module
    model.train()

    val = None
    if main and job.val_data is not None and cfg.data.val_split:
        vdir = Path(job.val_data) / cfg.data.val_split
        if manifest_path(vdir).is_file():
            val = _ValSet(Path(job.val_data), cfg.data.val_split, cfg.data.val_limit)

    if main:
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "config.json", {
            "config": cfg.to_dict(), "config_hash": chash, "data_fingerprint": fingerprint,
            "sources": [{"path": str(s.path), "depth_from": str(s.depth_from) if s.depth_from else None,
                         "weight": s.weight} for s in job.sources],
            "name": job.name, "generation": job.generation, "input_size": list(size),
        })
    ddp.barrier()

    def state(complete: bool) -> dict[str, Any]:
        return {
            "format": ckpt_io.FORMAT, "version": ckpt_io.VERSION, "mde_version": __version__,
            "model_config": model_cfg.to_dict(), "model": model.state_dict(), "input_size": list(size),
            "name": job.name, "generation": job.generation, "train_data": job.train_data,
            "config": cfg.training_dict(), "config_hash": chash, "data_fingerprint": fingerprint,
            "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
            "epoch": epoch, "batch": batch, "step": step, "epoch_loss": [loss_sum, loss_n, skipped],
            "steps_per_epoch": n_batches, "world_size": world,
            "history": history, "complete": complete,
        }

    run_info: dict[str, Any] = {
        "device": device, "world_size": world, "amp_bf16": amp, "channels_last": bool(use_cl),
        "loader": "mde.data.ShardLoader", "torch_threads": torch.get_num_threads(),
        "resumed_from": resumed_from, "epoch_seconds": _read_json(out / "train.json").get("epoch_seconds", [])
        if resume_ck is not None else [],
    }

    def save(complete: bool = False) -> str | None:
        rngs = ddp.all_gather_object(ckpt_io.rng_state())
        sha = None
        if main:
            st = state(complete)
            st["rng"] = rngs
            sha = ckpt_io.save_atomic(st, ck_path)
            write_json_atomic(out / "progress.json", {"step": step, "epoch": epoch, "batch": batch,
                                                      "total_steps": total_steps, "complete": complete,
                                                      "sha256": sha})
            run_info["seconds"] = run_info.get("seconds_before", 0.0) + time.perf_counter() - t0
            write_json_atomic(out / "train.json", run_info)
        ddp.barrier()
        return sha

    prev = _read_json(out / "train.json") if resume_ck is not None else {}
    run_info["seconds_before"] = float(prev.get("seconds", 0.0))
    scalars = _Scalars(out, step, main)
    bar = _progress(total_steps, step, main and cfg.train.progress, job.name)
    if main and resume_ck is not None:
        _log(bar, f"{job.name}: resuming from step {step} (epoch {epoch + 1}, batch {batch}) of {total_steps}")
    stop = _StopFlag()
    every = cfg.train.checkpoint_every
    lo = cfg.loss
    from mde.model import silog_loss

    try:
        with stop.installed():
            while epoch < epochs:
                te = time.perf_counter()
                lr = opt.param_groups[0]["lr"]
                it = loader.epoch(epoch, batch) if batch < n_batches else iter(())
                for b in itertools.islice(it, max(0, n_batches - batch)):
                    x = torch.from_numpy(np.asarray(b["image"])).to(device, non_blocking=True)
                    y = torch.from_numpy(np.asarray(b["depth"])).to(device, non_blocking=True)
                    if use_cl:
                        x = x.contiguous(memory_format=torch.channels_last)
                    if tuple(x.shape[-2:]) != tuple(size):
                        raise InputError(f"loader produced {tuple(x.shape[-2:])} batches, expected {size}")
                    with torch.autocast(device_type=device.split(":")[0], dtype=torch.bfloat16, enabled=amp):
                        pred = net(x)
                    loss = silog_loss(pred.float(), y, form=lo.form, lam=lo.lam, alpha=lo.alpha,
                                      min_depth=lo.min_depth)
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    lv = float(loss.detach())
                    finite = math.isfinite(lv)
                    flags = ddp.all_reduce_sum([0.0 if finite else 1.0, 1.0 if stop.set else 0.0])
                    if flags[0] == 0:
                        opt.step()
                        loss_sum += lv
                        loss_n += 1
                    else:
                        skipped += 1
                    batch += 1
                    step += 1
                    if main:
                        if job.on_step is not None:
                            job.on_step(step, lv)
                        _on_step(out, step)
                        if step % cfg.train.log_every == 0:
                            scalars.add(step, epoch + 1, lv, lr, time.perf_counter() - t0)
                        if bar is not None:
                            bar.update(1)
                            bar.set_postfix_str(f"ep {epoch + 1}/{epochs} loss {lv:.3f}")
                    if flags[1] > 0:
                        save()
                        raise RunInterrupted(f"stopped by signal at step {step}; rerun the same command to resume")
                    if every and step % every == 0 and batch < n_batches:
                        save()
                if hasattr(it, "close"):
                    it.close()
                # --- end of epoch ---------------------------------------------------------
                tot = ddp.all_reduce_sum([loss_sum, float(loss_n)])
                rec: dict[str, Any] = {
                    "generation": job.generation, "name": job.name, "epoch": epoch + 1,
                    "loss": tot[0] / tot[1] if tot[1] else float("nan"), "lr": lr, "steps": step,
                    "skipped": skipped,
                }
                if val is not None and len(val):
                    vm = _validate(model, val, size, device, amp, max(1, cfg.pseudo.batch_size))
                    rec.update({f"val_{k}": v for k, v in vm.items()})
                history.append(rec)
                run_info["epoch_seconds"].append(round(time.perf_counter() - te, 3))
                epoch += 1
                batch = 0
                loss_sum, loss_n, skipped = 0.0, 0, 0
                with warnings.catch_warnings():  # an epoch resumed at its end has no optimiser step
                    warnings.filterwarnings("ignore", message=".*lr_scheduler.step.*")
                    sched.step()
                done = epoch >= epochs
                save(complete=done)
                if main:
                    write_lines_atomic(out / HISTORY, [json.dumps(r, sort_keys=True) for r in history])
                    scalars.add_epoch(step, rec)
                    if epoch in cfg.train.keep_epochs:
                        import shutil

                        shutil.copyfile(ck_path, out / f"epoch-{epoch:03d}.pt")
                    msg = f"{job.name}: epoch {epoch}/{epochs} loss {rec['loss']:.4f} lr {lr:.3g}"
                    if "val_abs_rel" in rec:
                        msg += (f" | val AbsRel {rec['val_abs_rel']:.3f} RMSE {rec['val_rmse']:.3f} "
                                f"δ1 {rec['val_a1']:.3f} ({rec['val_n']} img)")
                    _log(bar, msg + f" [{run_info['epoch_seconds'][-1]:.1f} s]")
    finally:
        if bar is not None:
            bar.close()
        scalars.close()
    ddp.barrier()
    sha = sha256_file(ck_path)
    return TrainResult(ck_path, sha, step, epoch, history, resumed_from, time.perf_counter() - t0)


def _read_json(p: Path) -> dict[str, Any]:
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return {}
