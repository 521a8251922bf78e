"""Pseudo-labelling (``mde pseudo-label``): a teacher's depth for every unlabeled frame.

The teacher runs in eval mode (no dropout, no stochastic depth, BN running stats), on
un-augmented frames at their stored size, under ``torch.inference_mode`` in fp32 (bf16 would
quantise 40 m to 0.25 m steps, coarser than the 1/256 m of the stored labels). Depth goes into
a new generation directory::

    OUT/pseudo-{rank:05d}-of-{world:05d}-{part:05d}.arrow   rows: key, height, width, depth[, confidence]
    OUT/manifest.json                                        shards (file, rows, bytes, sha256), fingerprint

Under ``torchrun`` rank r labels every world-th batch of the frame order (``batches[r::world]``,
no padding, so no frame is written twice; batch-wise rather than frame-wise striding keeps each
frame's batch, hence its bits, independent of the world size) into its own shards; after a barrier rank 0 checks that the shards hold every key exactly once
and writes ``manifest.json``. A killed run resumes per shard: each rank records its finished
shards in ``OUT/.progress/`` and, on the rerun, keeps those whose size and sha256 still match and
labels the rest. A manifest is written only when the generation is complete; it is the done
marker.

Provenance: every shard's schema metadata (``"mde"``, :meth:`mde.format.shard_meta.ShardMeta.pseudo`)
holds format_version, generation, model, checkpoint_sha256, config_hash, fingerprint, time, rank,
world_size, depth_scale, height, width, part and the source split, compression and confidence formula.
``fingerprint`` = sha256 of (the teacher's training-data fingerprint, the checkpoint's sha256,
the canonical labelling config), so generations chain like dataset fingerprints. ``time`` is
``$SOURCE_DATE_EPOCH`` when set (reproducible files), else the current time.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mde.errors import InputError, MissingInputError, RunInterrupted
from mde.format import (
    Manifest,
    ShardEntry,
    SplitRows,
    find_split_dir,
    manifest_path,
    pseudo_name,
    pseudo_prefix,
    pseudo_world_tag,
    sha256_file,
    write_json_atomic,
)
from mde.format.atomic import storage_error
from mde.format.provenance import DEPTH_SCALE, ManifestMeta, Plan
from mde.format.shard_meta import ShardMeta
from mde.pseudo.confidence import (
    CONFIDENCE_FORMULA,
    confidence_formula,
    confidence_kind,
    is_stochastic,
    label_confidence,
)
from mde.pseudo.generation import check_complete, refuse_overlap, verify_generation
from mde.pseudo.job import PseudoJob, PseudoResult
from mde.train import ddp
from mde.train.config import canonical_json, config_hash
from mde.train.data import normalize_images
from mde.train.runtime import Progress, StopFlag, resolve_device, setup_torch

__all__ = ["PseudoJob", "PseudoResult", "PseudoLabeler", "pseudo_label", "CONFIDENCE_FORMULA", "verify_generation"]

PROGRESS = ".progress"


def _split_dir(data: Path, split: str) -> Path:
    if not Path(data).is_dir():
        raise MissingInputError(f"--data {data}: no such directory")
    return find_split_dir(data, split)


def open_writer(path: Path, height: int, width: int, *, compression: Literal["zstd", "lz4", "none"],
                metadata: dict[str, str]) -> Any:
    """The writer of one shard (Rust: quantises, encodes and writes; temp file, fsync, rename)."""
    from mde import _native

    return _native.PseudoWriter(str(path), height, width, compression=compression, metadata=metadata)


def _source_epoch() -> int:
    v = os.environ.get("SOURCE_DATE_EPOCH")
    return int(v) if v and v.isdigit() else int(time.time())


def pseudo_label(job: PseudoJob) -> PseudoResult:
    """Label (or resume, or find complete) the generation of ``job``; see the module docstring."""
    return PseudoLabeler(job).run()


class PseudoLabeler:
    """One pseudo-labelling run: :meth:`build` loads the teacher and plans this rank's shards
    (or finds the generation complete), :meth:`label_shard` writes one shard, :meth:`finish`
    writes the manifest (rank 0)."""

    def __init__(self, job: PseudoJob) -> None:
        self.job = job
        self.t0 = time.perf_counter()
        self.out = Path(job.out)
        self.stop = StopFlag()
        self.timings = {"read": 0.0, "model": 0.0, "write": 0.0}

    def run(self) -> PseudoResult:
        done = self.build()
        if done is not None:
            return done
        with Progress(self.total_here, desc=f"pseudo-label gen {self.generation}", unit="img",
                      enabled=self.job.progress and self.rank == 0) as bar, self.stop:
            for p in self.todo:
                self.label_shard(p, bar)
        return self.finish()

    # --- setup --------------------------------------------------------------------------------

    def build(self) -> PseudoResult | None:
        job = self.job
        info = ddp.setup(job.device)
        self.rank, self.world = info.rank, info.world_size
        self.device = resolve_device(job.device, info.local_rank)
        # The training numerics on CPU; on CUDA none of training's speed-ups (TF32, autotuning).
        setup_torch(self.device, threads=job.threads, cuda_speedups=False)
        if not Path(job.teacher).exists():
            raise MissingInputError(f"--teacher {job.teacher}: no such checkpoint")
        if not Path(job.teacher).is_file():
            raise InputError(f"--teacher {job.teacher}: not a checkpoint file")
        self.split_dir = _split_dir(job.data, job.split)
        refuse_overlap(self.out, self.split_dir)
        ck = self._read_teacher()
        self._read_source(ck)
        done = self._existing_generation()
        if done is not None:
            return done
        self._prepare_out()
        self._plan()
        self._load_model(ck)
        return None

    def _read_teacher(self) -> dict[str, Any]:
        from mde.predictor import load_checkpoint

        job = self.job
        ck = load_checkpoint(job.teacher)
        self.ck_sha = sha256_file(job.teacher)
        self.teacher_gen = int(ck.get("generation") or 0)
        self.generation = self.teacher_gen + 1 if job.generation is None else int(job.generation)
        self.in_size = tuple(int(s) for s in ck["input_size"])
        return ck

    def _read_source(self, ck: dict[str, Any]) -> None:
        """The rows to label, and the fingerprint of labelling them with this teacher."""
        job = self.job
        self.rows = rows = SplitRows(self.split_dir, Manifest.read(self.split_dir).require_complete(self.split_dir))
        if len(rows) == 0:
            raise InputError(f"{self.split_dir}: holds no rows")
        self.stored = tuple(rows.manifest.stored_size or rows.image(0).shape[:2])
        self.keys_hash = config_hash(rows.keys)
        self.label_cfg = {"split_keys_sha256": self.keys_hash, "input_size": list(self.in_size),
                          "stored_size": list(self.stored), "confidence": label_confidence(job), "depth_scale": DEPTH_SCALE,
                          "precision": "bf16" if job.amp else "fp32"}
        self.fingerprint = config_hash([ck.get("data_fingerprint", ""), self.ck_sha, canonical_json(self.label_cfg)])

    def _existing_generation(self) -> PseudoResult | None:
        man = verify_generation(self.out)
        if man is not None:
            if man.fingerprint == self.fingerprint:
                if self.rank == 0:  # a run killed after writing the manifest, before tidying up
                    shutil.rmtree(self.out / PROGRESS, ignore_errors=True)
                ddp.barrier()
                return PseudoResult(self.out, int(man.rows or 0), len(man.shards), self.fingerprint, self.generation,
                                    already_complete=True, seconds=time.perf_counter() - self.t0)
            if not self.job.overwrite:
                raise InputError(
                    f"{self.out} holds a pseudo-label generation of another teacher or labelling config "
                    f"(fingerprint {str(man.fingerprint)[:12]}, now {self.fingerprint[:12]}); "
                    "use a new --out or --overwrite"
                )
        ddp.barrier()
        return None

    def _prepare_out(self) -> None:
        """Rank 0 removes a stale manifest, temp files and the shards of another world size."""
        out, world, job = self.out, self.world, self.job
        self.plan = {"fingerprint": self.fingerprint, "world_size": world, "shard_rows": job.shard_rows,
                     "batch_size": job.batch_size, "compression": job.compression, "rows": len(self.rows)}
        self.plan_id = config_hash(self.plan)
        self.prog = out / PROGRESS
        if self.rank == 0:
            out.mkdir(parents=True, exist_ok=True)
            self.prog.mkdir(exist_ok=True)
            if manifest_path(out).is_file():
                manifest_path(out).unlink()  # a stale generation (overwrite) or an unreadable manifest
            suffix = pseudo_world_tag(world)
            for f in out.iterdir():
                if f.is_file() and (".tmp" in f.name or (f.name.startswith("pseudo-") and suffix not in f.name)):
                    f.unlink()
            for f in self.prog.iterdir():
                if not f.name.endswith(f"-of-{world:05d}.json"):
                    f.unlink()
        ddp.barrier()

    def _plan(self) -> None:
        """This rank's shards, and which of them a previous run finished (kept if intact)."""
        # Rank r takes every W-th *batch* of the global order (batches[r::W]): each frame is in the
        # same batch whatever the world size, so 1 and W processes give bit-identical labels.
        B, n, rank, world, out = self.job.batch_size, len(self.rows), self.rank, self.world, self.out
        mine = np.concatenate([np.arange(b, min(b + B, n)) for b in range(rank * B, n, world * B)] or
                              [np.zeros(0, np.int64)]).astype(np.int64)
        rows_per_shard = max(B, (self.job.shard_rows // B) * B)  # whole batches per shard
        self.parts = [mine[i : i + rows_per_shard] for i in range(0, len(mine), rows_per_shard)]
        self.state_path = self.prog / f"rank-{rank:05d}-of-{world:05d}.json"
        done: dict[int, dict[str, Any]] = {}
        try:
            st = json.loads(self.state_path.read_text())
        except (OSError, ValueError):
            st = {}
        if st.get("plan_id") == self.plan_id:
            for e in st.get("shards", []):
                if ShardEntry.from_dict(e).check(out, deep=True).ok:
                    done[int(e["part"])] = e
        prefix = pseudo_prefix(rank, world)
        keep = {e["file"] for e in done.values()}
        for f in out.iterdir():
            if f.name.startswith(prefix) and f.name not in keep:
                f.unlink()
        self.state: dict[str, Any] = {"plan_id": self.plan_id, "plan": self.plan,
                                      "shards": [done[p] for p in sorted(done)]}
        write_json_atomic(self.state_path, self.state)
        self.todo = [p for p in range(len(self.parts)) if p not in done]
        self.total_here = int(sum(len(self.parts[p]) for p in self.todo))

    def _load_model(self, ck: dict[str, Any]) -> None:
        from mde.predictor import model_from_checkpoint

        job = self.job
        model = model_from_checkpoint(ck, f"--teacher {job.teacher}")
        self.model = model.to(self.device).eval()
        self.shard_meta = ShardMeta.pseudo(
            source_split=job.split, compression=job.compression, generation=self.generation,
            model=ck_name(job.teacher, model), teacher_generation=self.teacher_gen, checkpoint_sha256=self.ck_sha,
            config_hash=str(ck.get("config_hash", "")), fingerprint=self.fingerprint, time=_source_epoch(),
            rank=self.rank, world_size=self.world, height=int(self.stored[0]), width=int(self.stored[1]),
            confidence=confidence_formula(job), part=0,
        )

    # --- labelling ----------------------------------------------------------------------------

    def label_shard(self, part: int, bar: Progress) -> None:
        """Write shard ``part`` of this rank and record it as finished; a stop signal ends the
        run between batches (the shard in flight is dropped)."""
        job, idx = self.job, self.parts[part]
        name = pseudo_name(self.rank, self.world, part)
        w = open_writer(self.out / name, int(self.stored[0]), int(self.stored[1]), compression=job.compression,
                        metadata=self.shard_meta.for_part(part).to_metadata())
        try:
            for i in range(0, len(idx), job.batch_size):
                if self.stop.set:
                    raise RunInterrupted("pseudo-labelling stopped by signal; rerun the same command to resume")
                self._label_batch(w, idx[i : i + job.batch_size])
                bar.update(len(idx[i : i + job.batch_size]))
            tw = time.perf_counter()
            nrows = w.finish()
            self.timings["write"] += time.perf_counter() - tw
        except BaseException as e:
            w.abort()
            full = storage_error(e, self.out / name)  # a full disk names the shard, exit 5
            if full is not None and full is not e:
                raise full from e
            raise
        self._record_shard(part, name, int(nrows))

    def _label_batch(self, w: Any, sel: np.ndarray) -> None:
        import torch

        rows, timings = self.rows, self.timings
        ta = time.perf_counter()
        x = torch.from_numpy(normalize_images(np.stack([rows.image(int(g)) for g in sel]))).to(self.device)
        tb = time.perf_counter()
        with torch.inference_mode():
            d = self._predict(x)
            conf = None
            kind = confidence_kind(self.job.confidence)
            if kind == "flip":
                d2 = torch.flip(self._predict(torch.flip(x, dims=[3])), dims=[2])
                conf = (1.0 - 4.0 * (d - d2).abs() / d.clamp_min(1e-3)).clamp(0.0, 1.0)
            elif kind == "mc_dropout":
                conf = self._mc_confidence(x, int(sel[0]))
            d_np = d.cpu().numpy()
            c_np = None if conf is None else conf.cpu().numpy()
        tc = time.perf_counter()
        w.write([rows.keys[int(g)] for g in sel], np.ascontiguousarray(d_np, np.float32),
                None if c_np is None else np.ascontiguousarray(c_np, np.float32))
        td = time.perf_counter()
        timings["read"] += tb - ta
        timings["model"] += tc - tb
        timings["write"] += td - tc

    def _mc_confidence(self, x: Any, first_row: int) -> Any:
        """Agreement of ``mc_passes`` passes with the teacher's stochastic layers (dropout,
        stochastic depth) switched on and batch norm left in eval mode. The label itself stays
        the deterministic pass; the passes draw from a generator seeded by the batch's first
        row, so a resumed or re-run labelling writes the same confidences."""
        import torch

        stochastic = [m for m in self.model.modules() if is_stochastic(m)]
        if not stochastic:
            raise InputError(f"{self.job.teacher}: pseudo.confidence = mc_dropout needs a teacher with dropout or "
                             "stochastic depth (a noisy teacher: iterate.teacher_noise = true, model.dropout > 0)")
        cuda = [torch.device(self.device).index or 0] if self.device.startswith("cuda") else []
        with torch.random.fork_rng(devices=cuda):
            torch.manual_seed(1_000_003 * (first_row + 1))
            try:
                for m in stochastic:
                    m.train()
                ys = torch.stack([self._predict(x) for _ in range(int(self.job.mc_passes))])
            finally:
                for m in stochastic:
                    m.eval()
        mean, std = ys.mean(0), ys.std(0)
        return (1.0 - 4.0 * std / mean.clamp_min(1e-3)).clamp(0.0, 1.0)

    def _predict(self, x: Any) -> Any:
        """Depth at the stored size: the teacher runs at its training size."""
        import torch
        import torch.nn.functional as F

        if tuple(x.shape[-2:]) != self.in_size:
            x = F.interpolate(x, size=self.in_size, mode="bilinear", align_corners=False, antialias=True)
        amp = self.job.amp and self.device.startswith("cuda")
        with torch.autocast(device_type=self.device.split(":")[0], dtype=torch.bfloat16, enabled=amp):
            y = self.model(x).float()
        if tuple(y.shape[-2:]) != self.stored:
            y = F.interpolate(y, size=self.stored, mode="bilinear", align_corners=False)
        return y[:, 0]

    def _record_shard(self, part: int, name: str, nrows: int) -> None:
        f, idx, keys = self.out / name, self.parts[part], self.rows.keys
        entry = {"file": name, "rank": self.rank, "part": part, "rows": nrows, "bytes": f.stat().st_size,
                 "sha256": sha256_file(f), "keys_sha256": config_hash([keys[int(g)] for g in idx]),
                 "first_key": keys[int(idx[0])]}
        self.state["shards"].append(entry)
        write_json_atomic(self.state_path, self.state)
        if self.job.on_shard_written is not None:
            self.job.on_shard_written(f, self.rank)

    # --- the manifest ---------------------------------------------------------------------------

    def finish(self) -> PseudoResult:
        """After every rank is done, rank 0 checks the shards and writes the manifest."""
        ddp.barrier()
        if self.rank == 0:
            self._write_manifest()
        ddp.barrier()
        return PseudoResult(self.out, len(self.rows), -1, self.fingerprint, self.generation,
                            labeled_here=self.total_here, seconds=time.perf_counter() - self.t0,
                            timings=self.timings)

    def _write_manifest(self) -> None:
        job, out, world = self.job, self.out, self.world
        entries = []
        for r in range(world):
            sp = self.prog / f"rank-{r:05d}-of-{world:05d}.json"
            s = json.loads(sp.read_text())
            if s.get("plan_id") != self.plan_id:
                raise InputError(f"{sp}: rank {r} labelled under another plan; rerun to finish the generation")
            entries += s["shards"]
        entries.sort(key=lambda e: e["file"])
        check_complete(out, entries, self.rows.keys)
        provenance = ManifestMeta.pseudo_generation(
            generation=self.generation, source_split=job.split, source_dir=str(self.split_dir),
            source_manifest_sha256=sha256_file(manifest_path(self.split_dir)),
            teacher=str(job.teacher), checkpoint_sha256=self.ck_sha, teacher_generation=self.teacher_gen,
            config_hash=str(self.shard_meta.config_hash), fingerprint=self.fingerprint, labeling=self.label_cfg,
            stored_size=self.stored,
            options={"compression": job.compression, "shard_rows": job.shard_rows, "world_size": world},
            confidence=confidence_formula(job),
            plan=Plan(rows=len(self.rows), n_shards=len(entries), keys_sha256=self.keys_hash),
        )
        Manifest(shards=[ShardEntry.from_dict(e) for e in entries], rows=sum(e["rows"] for e in entries),
                 complete=True, null_depth_keys=[], meta=provenance.to_dict()).write_atomic(out)
        shutil.rmtree(self.prog, ignore_errors=True)


def ck_name(path: Path, model: Any) -> str:
    name = getattr(getattr(model, "config", None), "name", "model")
    return f"{name} ({Path(path).name})"


