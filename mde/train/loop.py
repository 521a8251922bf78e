"""Training on prepared shards (``mde train``; each generation of ``mde iterate``). What the
model learns from is the objective's (``train.objective``, mde.train.objectives: supervised,
stereo, hybrid); everything else (model, optimiser, loader position, checkpoints, DDP,
history) is the trainer's, the same for every objective.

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
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from mde.errors import InputError, RunInterrupted
from mde.format import checkpoint as ckpt_io
from mde.format import manifest_path, remove_stale_temps, sha256_file, write_json_atomic, write_lines_atomic
from mde.train import ddp
from mde.train.config import lr_factor
from mde.train.data import PairedLoader, SourceSpec, make_loader, training_size
from mde.train.job import TrainJob, TrainResult
from mde.train.objectives import RunContext, build_objective
from mde.train.resume import data_fingerprint, find_resume
from mde.train.runtime import Progress, StopFlag, resolve_device, seed_all, setup_torch
from mde.train.scalars import Scalars
from mde.train.state import RunFacts, RunSpec, TrainState
from mde.train.validation import ValSet, missing_val_split, validate

log = logging.getLogger(__name__)

__all__ = ["TrainJob", "TrainResult", "TrainState", "Trainer", "train", "resolve_device",
           "data_fingerprint", "CHECKPOINT", "HISTORY"]

CHECKPOINT = ckpt_io.FILE_NAME
HISTORY = "history.jsonl"


def train(job: TrainJob) -> TrainResult:
    """Train (or resume, or find complete) the model of ``job``; see the module docstring."""
    return Trainer(job).run()


# --- the run ------------------------------------------------------------------------------------


class Trainer:
    """One training run: :meth:`build` sets it up (or finds it complete), :meth:`run_epoch`
    and :meth:`step` advance :attr:`state`, :meth:`save` checkpoints it. Only rank 0 writes."""

    state: TrainState
    spec: RunSpec

    def __init__(self, job: TrainJob) -> None:
        self.job, self.cfg = job, job.config
        self.resolved = job.resolved or job.config.resolved()
        if self.resolved.config != job.config:
            raise ValueError("TrainJob.resolved is not its config's")
        self.t0 = time.perf_counter()
        self.out = Path(job.out)
        self.ck_path = self.out / CHECKPOINT
        self.stop = StopFlag()
        self.objective = build_objective(self.cfg.train.objective, self.cfg.loss)
        self._terms: dict[str, float] = {}  # the parts of the last step's loss (objective.terms)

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
        self.size = training_size(self.job.sources, self.cfg.data.input_size)
        self.fingerprint, self.chash = data_fingerprint(self.job.sources), self.resolved.hash
        if self.main:  # a run killed mid-write left them (the command holds OUT's lock)
            for f in remove_stale_temps(self.out):
                log.info(f"{self.job.name}: removed {f.name}, the temp file of a killed write")
        resume = find_resume(self.out, self.resolved.training, self.chash, self.fingerprint, resume=self.job.resume,
                             restart_stale=self.job.restart_stale, main=self.main, name=self.job.name)
        if resume is not None and resume.get("complete"):
            return self._already_complete(resume)
        self._build_loader()
        self.objective.setup(RunContext(self.job.sources, self.device, self.main, self.job.name,
                                        isinstance(self.loader, PairedLoader), self.resolved.pseudo_weight,
                                        (int(self.size[0]), int(self.size[1]))))
        self.state = self._build_model(resume)
        self.net = self._wrap_ddp()
        self.val = self._load_val()
        self._write_config()
        self.facts = RunFacts.for_run(self.out, resume is not None, step=self.state.step, device=self.device,
                                     world_size=self.dist.world_size, amp=self.amp, channels_last=self.channels_last)
        self.scalars = Scalars(self.out, self.state.step, self.main)
        self.progress = Progress(self.total_steps, initial=self.state.step, enabled=self.main and t.progress,
                                 desc=self.job.name, unit="step", smoothing=0.1)
        if self.main and resume is not None:
            s = self.state
            self.progress.write(f"{self.job.name}: resuming from step {s.step} (epoch {s.epoch + 1}, "
                                f"batch {s.batch}) of {self.total_steps}")
        return None

    def _already_complete(self, ck: dict[str, Any]) -> TrainResult:
        if self.main:  # a run killed between the final checkpoint and the history file
            self._write_history(ck.get("history", []))
        ddp.barrier()
        return TrainResult(self.ck_path, sha256_file(self.ck_path), int(ck["step"]), int(ck["epoch"]),
                           list(ck.get("history", [])), already_complete=True)

    def _build_loader(self) -> None:
        cfg, world, ob = self.cfg, self.dist.world_size, self.objective
        if cfg.train.batch_size % world:
            raise InputError(f"train.batch_size {cfg.train.batch_size} (global) is not divisible by {world} ranks")
        per_rank = cfg.train.batch_size // world
        ob.check_sources(self.job.sources)
        confidence = ob.wants_confidence(self.job.sources)

        def loader(sources: list[SourceSpec], batch: int, seed: int) -> Any:
            return make_loader(
                sources, batch, augment=cfg.data.resolved_augment(cfg.model.noise, cfg.train.objective), seed=seed,
                rank=self.dist.rank, world_size=world, shuffle=True, drop_last=True, threads=cfg.data.threads,
                prefetch=cfg.data.prefetch, output_size=self.size if cfg.data.input_size else None,
                confidence=confidence, pairs=ob.pairs, normalize=ob.normalize,
            )

        pseudo = [s for s in self.job.sources if s.depth_from is not None]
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
        self.spec = RunSpec(model_cfg.to_dict(), self.size, j.name, j.generation, j.train_data, self.resolved.training,
                            self.chash, self.fingerprint, self.n_batches, self.dist.world_size)
        if resume is not None:
            return TrainState.from_checkpoint(resume, model, opt, sched, self.dist.rank,
                                              where=self.out / CHECKPOINT)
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

    def _load_val(self) -> ValSet | None:
        d = self.cfg.data
        if self.job.val_data is None or not d.val_split:
            return None
        if not manifest_path(Path(self.job.val_data) / d.val_split).is_file():
            missing_val_split(Path(self.job.val_data), d.val_split, self.main, self.job.name)
            return None
        if not self.main:
            return None
        val = ValSet(Path(self.job.val_data), d.val_split, d.val_limit)
        self.objective.prepare_val(val, self.job.val_data)
        return val

    def _write_config(self) -> None:
        job = self.job
        if self.main:
            self.out.mkdir(parents=True, exist_ok=True)
            write_json_atomic(self.out / "config.json", {
                "config": self.resolved.as_dict, "config_hash": self.chash, "data_fingerprint": self.fingerprint,
                "sources": [{"path": str(s.path), "depth_from": str(s.depth_from) if s.depth_from else None,
                             "weight": s.weight} for s in job.sources],
                "name": job.name, "generation": job.generation, "input_size": list(self.size),
            })
        ddp.barrier()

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
        loss, self._terms = self.objective.loss(b, x, self._forward)
        self.state.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        return float(loss.detach())

    def _forward(self, x: Any) -> Any:
        import torch

        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.autocast(device_type=self.device.split(":")[0], dtype=torch.bfloat16, enabled=self.amp):
            return self.net(x)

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
        terms = self.objective.terms
        if terms:  # the loss's parts, each an epoch mean like the loss (every rank calls the reduce)
            parts = ddp.all_reduce_sum([s.term_sums.get(k, 0.0) for k in terms])
            rec.update({k: v / tot[1] if tot[1] else float("nan") for k, v in zip(terms, parts)})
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
        msg += self.objective.describe(rec)
        if "val_abs_rel" in rec:
            msg += (f" | val AbsRel {rec['val_abs_rel']:.3f} RMSE {rec['val_rmse']:.3f} "
                    f"δ1 {rec['val_a1']:.3f} ({rec['val_n']} img)")
        self.progress.write(msg + f" [{self.facts.epoch_seconds[-1]:.1f} s]")

    def validate(self) -> dict[str, float]:
        """Scores on the in-memory val rows (rank 0): no crop, no median scaling."""
        assert self.val is not None
        return validate(self.state.model, self.val, self.objective, device=self.device, size=self.size,
                        amp=self.amp, batch=max(1, self.cfg.pseudo.batch_size))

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
