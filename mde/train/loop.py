"""Training on prepared shards (``mde train``; each generation of ``mde iterate``): supervised
on depth GT and pseudo-labels (the thesis), or with ``train.objective = stereo`` self-supervised
on stereo pairs with Monodepth's loss (thesis Table 4.5; the loss parts join the history).

One call of :func:`train` trains one model into an output directory::

    OUT/config.json     the resolved config (+ hash, sources, fingerprint)
    OUT/checkpoint.safetensors  latest state; the final model once training is complete
    OUT/epoch-NNN.safetensors   copies kept after the epochs in ``train.keep_epochs``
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

import itertools
import json
import logging
import math
import shutil
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mde.errors import InputError, RunInterrupted
from mde.format import (
    Manifest,
    manifest_path,
    read_json_or_empty,
    remove_stale_temps,
    sha256_file,
    write_json_atomic,
    write_lines_atomic,
)
from mde.train import checkpoint as ckpt_io
from mde.train import ddp
from mde.train.config import Config, config_hash, lr_factor
from mde.train.data import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    PairedLoader,
    SourceSpec,
    make_loader,
    normalize_images,
    split_size,
)
from mde.train.runtime import Progress, StopFlag, resolve_device, seed_all, setup_torch
from mde.train.scalars import Scalars
from mde.train.state import RunFacts, RunSpec, TrainState

log = logging.getLogger(__name__)

__all__ = ["TrainJob", "TrainResult", "TrainState", "Trainer", "train", "resolve_device",
           "data_fingerprint", "CHECKPOINT", "HISTORY"]

CHECKPOINT = ckpt_io.FILE_NAME
HISTORY = "history.jsonl"
# The stereo objective's loss parts recorded per epoch (mde.stereo.StereoLossTerms, unweighted)
STEREO_TERMS = ("appearance", "smoothness", "lr_consistency")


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
    # Called on rank 0 after every optimiser step with (step, loss); see mde.train.runtime.Callbacks.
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


def train(job: TrainJob) -> TrainResult:
    """Train (or resume, or find complete) the model of ``job``; see the module docstring."""
    return Trainer(job).run()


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


def _changed_keys(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _changed_keys(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}")
    return out


# --- the run ------------------------------------------------------------------------------------


class Trainer:
    """One training run: :meth:`build` sets it up (or finds it complete), :meth:`run_epoch`
    and :meth:`step` advance :attr:`state`, :meth:`save` checkpoints it. Only rank 0 writes."""

    state: TrainState
    spec: RunSpec

    def __init__(self, job: TrainJob) -> None:
        self.job, self.cfg = job, job.config
        self.t0 = time.perf_counter()
        self.out = Path(job.out)
        self.ck_path = self.out / CHECKPOINT
        self.stop = StopFlag()
        # train.objective = stereo: Monodepth's self-supervision from stereo pairs (issue 14)
        self.stereo = self.cfg.train.objective == "stereo"
        self.stereo_config = _stereo_loss_config(self.cfg) if self.stereo else None
        self._terms: dict[str, float] = {}  # the parts of the last step's loss (stereo)
        self._imagenet: tuple[Any, Any] | None = None  # (mean, std) on the device (stereo)

    def run(self) -> TrainResult:
        done = self.build()
        if done is not None:
            return done
        try:
            with self.stop:
                while self.state.epoch < self.cfg.train.epochs:
                    self.run_epoch()
        finally:
            self.progress.close()
            self.scalars.close()
        ddp.barrier()
        s = self.state
        return TrainResult(self.ck_path, sha256_file(self.ck_path), s.step, s.epoch, s.history,
                           self.facts.resumed_from, time.perf_counter() - self.t0)

    # --- setup --------------------------------------------------------------------------------

    def build(self) -> TrainResult | None:
        """Everything before the first step; the result instead when the run is already complete.
        The order matters for the RNG streams: seed, then init the model, then restore."""
        t = self.cfg.train
        self.dist = ddp.setup(t.device)
        self.main = self.dist.main
        self.device = resolve_device(t.device, self.dist.local_rank)
        setup_torch(self.device, threads=t.threads, deterministic=t.deterministic)
        self.size = self._input_size()
        self.fingerprint, self.chash = data_fingerprint(self.job.sources), self.cfg.hash()
        if self.main:  # a run killed mid-write left them (the command holds OUT's lock)
            for f in remove_stale_temps(self.out):
                log.info(f"{self.job.name}: removed {f.name}, the temp file of a killed write")
        resume = self._resume_checkpoint()
        if resume is not None and resume.get("complete"):
            return self._already_complete(resume)
        self._build_loader()
        self.top_fraction = self._pseudo_top_fraction()
        self.state = self._build_model(resume)
        self.net = self._wrap_ddp()
        self.val = self._load_val()
        self._write_config()
        self.facts = self._run_facts(resume is not None)
        self.scalars = Scalars(self.out, self.state.step, self.main)
        self.progress = Progress(self.total_steps, initial=self.state.step, enabled=self.main and t.progress,
                                 desc=self.job.name, unit="step", smoothing=0.1)
        if self.main and resume is not None:
            s = self.state
            self.progress.write(f"{self.job.name}: resuming from step {s.step} (epoch {s.epoch + 1}, "
                                f"batch {s.batch}) of {self.total_steps}")
        return None

    def _input_size(self) -> tuple[int, int]:
        job, d = self.job, self.cfg.data
        for s in job.sources:
            if not manifest_path(s.path).is_file():
                raise InputError(f"{s.path}: not a prepared split (no manifest.json); run `mde prepare-kitti` first")
        size = (int(d.input_size[0]), int(d.input_size[1])) if d.input_size else split_size(job.sources[0].path)
        if size[0] % 32 or size[1] % 32:
            raise InputError(
                f"the training size {size[0]}x{size[1]} (the stored size of {job.sources[0].path}) is not a multiple "
                "of 32; set data.input_size or prepare with such an --image-size (e.g. 256x512)"
            )
        return size

    def _resume_checkpoint(self) -> dict[str, Any] | None:
        """The checkpoint to continue, if any; refuses one of another config or other data
        (unless the job restarts stale ones)."""
        ck_path, job = self.ck_path, self.job
        if not ck_path.is_file():
            if (self.out / ckpt_io.LEGACY_FILE_NAME).is_file():  # never start afresh beside it unasked
                raise ckpt_io.LegacyCheckpointError(ckpt_io.legacy_message(self.out / ckpt_io.LEGACY_FILE_NAME))
            return None
        if not job.resume:
            raise InputError(f"{self.out} already holds {CHECKPOINT}; pass --resume to continue it, or use a new --out")
        ck = ckpt_io.load(ck_path)
        stale = ck.get("config_hash") != self.chash or ck.get("data_fingerprint") != self.fingerprint
        if stale and job.restart_stale:
            if self.main:
                log.warning(f"{job.name}: {ck_path} belongs to another config or other data; starting afresh")
            return None
        if ck.get("config_hash") != self.chash:
            changed = _changed_keys(ck.get("config", {}), self.cfg.training_dict())
            raise InputError(
                f"{ck_path} was trained with a different config (changed: {', '.join(changed) or 'unknown'}); "
                "rerun with the same config to resume, or use a new --out"
            )
        if ck.get("data_fingerprint") != self.fingerprint:
            raise InputError(
                f"{ck_path} was trained on different data (fingerprint {str(ck.get('data_fingerprint'))[:12]} "
                f"!= {self.fingerprint[:12]}); use a new --out"
            )
        return ck

    def _already_complete(self, ck: dict[str, Any]) -> TrainResult:
        if self.main:  # a run killed between the final checkpoint and the history file
            self._write_history(ck.get("history", []))
        ddp.barrier()
        return TrainResult(self.ck_path, sha256_file(self.ck_path), int(ck["step"]), int(ck["epoch"]),
                           list(ck.get("history", [])), already_complete=True)

    def _build_loader(self) -> None:
        cfg, world = self.cfg, self.dist.world_size
        if cfg.train.batch_size % world:
            raise InputError(f"train.batch_size {cfg.train.batch_size} (global) is not divisible by {world} ranks")
        per_rank = cfg.train.batch_size // world

        def loader(sources: list[SourceSpec], batch: int, seed: int) -> Any:
            return make_loader(
                sources, batch, augment=cfg.data.resolved_augment(cfg.model.noise, cfg.train.objective), seed=seed,
                rank=self.dist.rank, world_size=world, shuffle=True, drop_last=True, threads=cfg.data.threads,
                prefetch=cfg.data.prefetch, output_size=self.size if cfg.data.input_size else None,
                confidence=self.wants_confidence,
                # stereo: both views of a frame per sample, RGB in [0, 1] for the photometric loss
                pairs=self.stereo, normalize="none" if self.stereo else "imagenet",
            )

        pseudo = [s for s in self.job.sources if s.depth_from is not None]
        if self.stereo and pseudo:
            raise InputError(f"train.objective = stereo learns from stereo pairs, not depth: drop the pseudo-label "
                             f"source {pseudo[0].depth_from}")
        # The loader delivers confidence maps only when the loss reads them (and there are
        # pseudo-labels to have them): the thesis's batches stay as they were.
        self.wants_confidence = cfg.loss.confidence != "off" and bool(pseudo)
        if cfg.data.unlabeled_ratio > 0 and pseudo:
            labeled = [s for s in self.job.sources if s.depth_from is None]
            if not labeled:
                raise InputError("data.unlabeled_ratio > 0 needs a labeled source besides the pseudo-labelled one")
            # Its own augmentation stream: sample i of either loader must not share draws.
            self.loader = PairedLoader(loader(labeled, per_rank, cfg.train.seed),
                                       loader(pseudo, per_rank * cfg.data.unlabeled_ratio, cfg.train.seed + 7919))
        else:
            self.loader = loader(self.job.sources, per_rank, cfg.train.seed)
        n = len(self.loader)
        self.n_batches = min(n, cfg.train.steps_per_epoch) if cfg.train.steps_per_epoch else n
        if self.n_batches < 1:
            raise InputError(f"the training data is smaller than one batch of {per_rank} per rank")
        self.total_steps = cfg.train.epochs * self.n_batches

    def _pseudo_top_fraction(self) -> float:
        """Rows of a pseudo-label left out of the loss (``loss.pseudo_coverage``), as a fraction."""
        lo = self.cfg.loss
        self.pseudo_sources = [i for i, s in enumerate(self.job.sources) if s.depth_from is not None]
        if isinstance(self.loader, PairedLoader):
            self.pseudo_sources = [1]  # the paired batch marks its pseudo-labelled rows source 1
        # source id → pseudo-labelled?, built once rather than per step
        self.pseudo_lut = np.zeros(max(len(self.job.sources), 2), dtype=bool)
        self.pseudo_lut[self.pseudo_sources] = True
        if lo.pseudo_coverage == "top":
            return float(lo.pseudo_top)
        if lo.pseudo_coverage == "gt_rows" and self.pseudo_sources:
            from mde.train.objective import gt_top_row_fraction

            labeled = [s for s in self.job.sources if s.depth_from is None]
            if not labeled:
                raise InputError("loss.pseudo_coverage = gt_rows needs a labeled source (its GT rows decide)")
            frac = gt_top_row_fraction(labeled[0].path)
            if self.main:
                log.info(f"{self.job.name}: pseudo-labels above row {frac:.3f}·H are left out "
                         f"(the labeled set's GT starts there)")
            return frac
        return 0.0

    def _build_model(self, resume: dict[str, Any] | None) -> TrainState:
        import torch

        from mde.model import create_from_config

        cfg, o, t = self.cfg, self.cfg.optim, self.cfg.train
        model_cfg = cfg.model.model_config()
        seed_all(t.seed)
        model = create_from_config(model_cfg)
        self.cuda = self.device.startswith("cuda")
        self.channels_last = t.channels_last if t.channels_last != "auto" else self.cuda
        model.to(self.device)
        if self.channels_last:
            model.to(memory_format=torch.channels_last)
        opt = torch.optim.Adam(model.parameters(), lr=o.lr, betas=(o.betas[0], o.betas[1]), eps=o.eps,
                               weight_decay=o.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda e: lr_factor(e, o.lr_decay_start, o.lr_decay_every, o.lr_decay_factor))
        self.amp = t.amp == "bf16" or (t.amp == "auto" and self.cuda)
        j = self.job
        self.spec = RunSpec(model_cfg.to_dict(), self.size, j.name, j.generation, j.train_data, cfg.training_dict(),
                            self.chash, self.fingerprint, self.n_batches, self.dist.world_size)
        if resume is not None:
            return TrainState.from_checkpoint(resume, model, opt, sched, self.dist.rank)
        if self.dist.rank:
            torch.manual_seed(t.seed + 1000 * self.dist.rank)  # own noise streams per rank
        return TrainState(model, opt, sched)

    def _wrap_ddp(self) -> Any:
        """The module the steps call: the model, or its DDP wrapper (with SyncBN if asked)."""
        import torch

        net: Any = self.state.model
        if self.dist.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP

            sync_bn = self.cfg.train.sync_bn if self.cfg.train.sync_bn != "auto" else self.cuda
            if sync_bn:
                net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(net)
            net = DDP(net, device_ids=[self.dist.local_rank] if self.cuda else None)
            self.state.model = net.module
        self.state.model.train()
        return net

    def _load_val(self) -> _ValSet | None:
        d = self.cfg.data
        if self.main and self.job.val_data is not None and d.val_split:
            if manifest_path(Path(self.job.val_data) / d.val_split).is_file():
                val = _ValSet(Path(self.job.val_data), d.val_split, d.val_limit)
                if self.stereo and len(val):
                    from mde.eval.stereo_depth import split_baselines

                    try:
                        val.baselines = split_baselines(Path(self.job.val_data) / d.val_split, val.keys)
                    except InputError as e:
                        raise InputError(f"validating a disparity model: {e}; or train without validation "
                                         "(--set \"data.val_split=''\")") from None
                return val
        return None

    def _write_config(self) -> None:
        job = self.job
        if self.main:
            self.out.mkdir(parents=True, exist_ok=True)
            write_json_atomic(self.out / "config.json", {
                "config": self.cfg.to_dict(), "config_hash": self.chash, "data_fingerprint": self.fingerprint,
                "sources": [{"path": str(s.path), "depth_from": str(s.depth_from) if s.depth_from else None,
                             "weight": s.weight} for s in job.sources],
                "name": job.name, "generation": job.generation, "input_size": list(self.size),
            })
        ddp.barrier()

    def _run_facts(self, resumed: bool) -> RunFacts:
        import torch

        prev = read_json_or_empty(self.out / "train.json") if resumed else {}
        return RunFacts(
            device=self.device, world_size=self.dist.world_size, amp_bf16=self.amp,
            channels_last=bool(self.channels_last), loader="mde.data.ShardLoader",
            torch_threads=torch.get_num_threads(),
            resumed_from=list(prev.get("resumed_from", [])) + [self.state.step] if resumed else [],
            epoch_seconds=prev.get("epoch_seconds", []) if resumed else [],
            seconds_before=float(prev.get("seconds", 0.0)),
        )

    # --- training -----------------------------------------------------------------------------

    def run_epoch(self) -> None:
        """The rest of the current epoch (all of it unless resumed mid-epoch), then its record."""
        s, te = self.state, time.perf_counter()
        lr = s.optimizer.param_groups[0]["lr"]
        it = self.loader.epoch(s.epoch, s.batch) if s.batch < self.n_batches else iter(())
        for b in itertools.islice(it, max(0, self.n_batches - s.batch)):
            self.step(b, lr)
        if hasattr(it, "close"):
            it.close()
        self._end_epoch(lr, te)

    def step(self, batch: dict[str, Any], lr: float) -> None:
        """One optimiser step (skipped on every rank if any rank's loss is not finite), then the
        step's logging and checkpoints. A stop signal on any rank ends the run here."""
        s = self.state
        lv = self._forward_backward(batch)
        flags = ddp.all_reduce_sum([0.0 if math.isfinite(lv) else 1.0, 1.0 if self.stop.set else 0.0])
        if flags[0] == 0:
            s.optimizer.step()
            s.loss_sum += lv
            s.loss_n += 1
            for k, v in self._terms.items():
                s.term_sums[k] = s.term_sums.get(k, 0.0) + v
        else:
            s.skipped += 1
        s.batch += 1
        s.step += 1
        if self.main:
            self._log_step(lv, lr)
        if flags[1] > 0:
            self.save()
            # `mde train` without --resume refuses the checkpoint it just wrote: say what resumes.
            how = "rerun the same command to resume" if self.job.resume else "rerun the command with --resume to continue"
            raise RunInterrupted(f"stopped by signal at step {s.step}; {how}")
        every = self.cfg.train.checkpoint_every
        if every and s.step % every == 0 and s.batch < self.n_batches:
            self.save()

    def _forward_backward(self, b: dict[str, Any]) -> float:
        import torch

        x = torch.from_numpy(np.asarray(b["image"])).to(self.device, non_blocking=True)
        if tuple(x.shape[-2:]) != tuple(self.size):
            raise InputError(f"loader produced {tuple(x.shape[-2:])} batches, expected {self.size}")
        loss = self._stereo_loss(b, x) if self.stereo else self._supervised_loss(b, x)
        self.state.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        return float(loss.detach())

    def _forward(self, x: Any) -> Any:
        import torch

        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.autocast(device_type=self.device.split(":")[0], dtype=torch.bfloat16, enabled=self.amp):
            return self.net(x)

    def _supervised_loss(self, b: dict[str, Any], x: Any) -> Any:
        import torch

        from mde.model import silog_loss

        dev, lo = self.device, self.cfg.loss
        y = torch.from_numpy(np.asarray(b["depth"])).to(dev, non_blocking=True)
        pred = self._forward(x)
        if lo.balance == "pooled" and self.top_fraction == 0 and not self.wants_confidence:
            # the thesis's loss, exactly as before
            return silog_loss(pred.float(), y, form=lo.form, lam=lo.lam, alpha=lo.alpha, min_depth=lo.min_depth)
        from mde.train.objective import batch_loss

        is_pseudo = torch.from_numpy(self.pseudo_lut[np.asarray(b["source"])]).to(dev)
        conf = b.get("confidence")
        c = None if conf is None else torch.from_numpy(np.asarray(conf)).to(dev, non_blocking=True)
        return batch_loss(pred.float(), y, is_pseudo, lo, self.top_fraction, c)

    def _stereo_loss(self, b: dict[str, Any], left: Any) -> Any:
        """Monodepth's loss of the pair (``left`` and ``image_right`` in [0, 1]); the network
        sees the left view ImageNet-normalised, as the predictor feeds it."""
        import torch

        from mde.stereo import stereo_loss

        right = torch.from_numpy(np.asarray(b["image_right"])).to(self.device, non_blocking=True)
        if self._imagenet is None:  # on the device once, not per step
            self._imagenet = (torch.tensor(IMAGENET_MEAN, device=left.device).view(1, 3, 1, 1),
                              torch.tensor(IMAGENET_STD, device=left.device).view(1, 3, 1, 1))
        mean, std = self._imagenet
        terms = stereo_loss(self._forward((left - mean) / std), left, right, self.stereo_config)
        parts = torch.stack([terms.appearance, terms.smoothness, terms.lr]).detach().tolist()  # one copy
        self._terms = dict(zip(STEREO_TERMS, parts))
        return terms.total

    def _log_step(self, loss: float, lr: float) -> None:
        s, t = self.state, self.cfg.train
        if self.job.on_step is not None:
            self.job.on_step(s.step, loss)
        if s.step % t.log_every == 0:
            self.scalars.add(s.step, s.epoch + 1, loss, lr, time.perf_counter() - self.t0)
        self.progress.update(1, postfix=f"ep {s.epoch + 1}/{t.epochs} loss {loss:.3f}")

    def _end_epoch(self, lr: float, started: float) -> None:
        s, job = self.state, self.job
        tot = ddp.all_reduce_sum([s.loss_sum, float(s.loss_n)])
        rec: dict[str, Any] = {
            "generation": job.generation, "name": job.name, "epoch": s.epoch + 1,
            "loss": tot[0] / tot[1] if tot[1] else float("nan"), "lr": lr, "steps": s.step, "skipped": s.skipped,
        }
        if self.stereo:  # the loss's parts, each an epoch mean like the loss (every rank calls the reduce)
            parts = ddp.all_reduce_sum([s.term_sums.get(k, 0.0) for k in STEREO_TERMS])
            rec.update({k: v / tot[1] if tot[1] else float("nan") for k, v in zip(STEREO_TERMS, parts)})
        if self.val is not None and len(self.val):
            rec.update({f"val_{k}": v for k, v in self.validate().items()})
        self.facts.epoch_seconds.append(round(time.perf_counter() - started, 3))
        s.finish_epoch(rec)
        with warnings.catch_warnings():  # an epoch resumed at its end has no optimiser step
            warnings.filterwarnings("ignore", message=".*lr_scheduler.step.*")
            s.scheduler.step()
        self.save(complete=s.epoch >= self.cfg.train.epochs)
        if self.main:
            self._epoch_outputs(rec, lr)

    def _epoch_outputs(self, rec: dict[str, Any], lr: float) -> None:
        epoch, epochs = self.state.epoch, self.cfg.train.epochs
        self._write_history(self.state.history)
        self.scalars.add_epoch(self.state.step, rec)
        if epoch in self.cfg.train.keep_epochs:
            shutil.copyfile(self.ck_path, self.out / f"epoch-{epoch:03d}.safetensors")
        msg = f"{self.job.name}: epoch {epoch}/{epochs} loss {rec['loss']:.4f} lr {lr:.3g}"
        if "appearance" in rec:
            msg += f" (photometric {rec['appearance']:.4f})"
        if "val_abs_rel" in rec:
            msg += (f" | val AbsRel {rec['val_abs_rel']:.3f} RMSE {rec['val_rmse']:.3f} "
                    f"δ1 {rec['val_a1']:.3f} ({rec['val_n']} img)")
        self.progress.write(msg + f" [{self.facts.epoch_seconds[-1]:.1f} s]")

    def validate(self) -> dict[str, float]:
        """Scores on the in-memory val rows (rank 0): no crop, no median scaling."""
        import torch
        import torch.nn.functional as F

        from mde.eval.evaluate import score_frames

        model, val, dev = self.state.model, self.val, self.device
        assert val is not None
        batch = max(1, self.cfg.pseudo.batch_size)
        was_training = model.training
        model.eval()
        frames = []
        with torch.inference_mode():
            for i in range(0, len(val), batch):
                x = torch.from_numpy(normalize_images(np.stack(val.images[i : i + batch]))).to(dev)
                if tuple(x.shape[-2:]) != self.size:
                    x = F.interpolate(x, size=self.size, mode="bilinear", align_corners=False, antialias=True)
                with torch.autocast(device_type=dev.split(":")[0], dtype=torch.bfloat16, enabled=self.amp):
                    out = model(x)
                if self.stereo:  # the left disparity → depth (fx/W)·B/d on the GT grid
                    from mde.eval.stereo_depth import disparity_to_depth, row_date

                    disp = out[0][:, 0].float().cpu().numpy()
                    y = [disparity_to_depth(d, val.fx_over_w[i + j], val.baselines[row_date(val.keys[i + j])],
                                            size=val.depths[i + j].shape) for j, d in enumerate(disp)]
                else:
                    y = list(out.float()[:, 0].cpu().numpy())
                frames += list(zip(val.keys[i : i + batch], y, val.depths[i : i + batch]))
        model.train(was_training)
        res = score_frames(frames, protocols=("none",))["none"]
        return {"abs_rel": res.metrics["abs_rel"], "rmse": res.metrics["rmse"], "a1": res.metrics["a1"],
                "n": res.n_images}

    # --- outputs ------------------------------------------------------------------------------

    def save(self, complete: bool = False) -> None:
        """Checkpoint, progress.json and train.json (rank 0, after gathering every rank's RNGs)."""
        rngs = ddp.all_gather_object(ckpt_io.rng_state())
        if self.main:
            s = self.state
            sha = ckpt_io.save_atomic(s.to_checkpoint(self.spec, complete=complete, rng=rngs), self.ck_path)
            write_json_atomic(self.out / "progress.json", {
                "step": s.step, "epoch": s.epoch, "batch": s.batch, "total_steps": self.total_steps,
                "complete": complete, "sha256": sha})
            self.facts.seconds = self.facts.seconds_before + time.perf_counter() - self.t0
            write_json_atomic(self.out / "train.json", asdict(self.facts))
        ddp.barrier()

    def _write_history(self, history: list[dict[str, Any]]) -> None:
        write_lines_atomic(self.out / HISTORY, [json.dumps(r, sort_keys=True) for r in history])

# --- helpers ------------------------------------------------------------------------------------


def _stereo_loss_config(cfg: Config) -> Any:
    """Monodepth's loss constants, with the config's choice of smoothness axes."""
    from mde.stereo import StereoLossConfig

    return StereoLossConfig(smoothness_axes=cfg.loss.smoothness_axes)


class _ValSet:
    """The first ``val_limit`` rows with GT of the val split, kept in memory."""

    def __init__(self, data_dir: Path, split: str, limit: int | None) -> None:
        from mde.eval.data import iter_test_rows

        self.keys: list[str] = []
        self.images: list[np.ndarray] = []
        self.depths: list[np.ndarray] = []
        self.fx_over_w: list[float] = []  # a disparity model's depth is (fx/W)·B/d
        self.baselines: dict[str, float] = {}  # per date; filled for a disparity model
        for row in iter_test_rows(data_dir, split):
            if row["depth"] is None:
                continue
            self.keys.append(row["key"])
            self.images.append(np.array(row["image"]))
            self.depths.append(np.array(row["depth"]))
            self.fx_over_w.append(float(row["fx"]) / float(row["width"]))
            if limit is not None and len(self.keys) >= limit:
                break

    def __len__(self) -> int:
        return len(self.keys)



