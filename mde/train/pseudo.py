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

Provenance: every shard's schema metadata (``"mde"``) holds format_version, generation, model,
checkpoint_sha256, config_hash, fingerprint, time, rank, world_size, depth_scale, height, width.
``fingerprint`` = sha256 of (the teacher's training-data fingerprint, the checkpoint's sha256,
the canonical labelling config), so generations chain like dataset fingerprints. ``time`` is
``$SOURCE_DATE_EPOCH`` when set (reproducible files), else the current time.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mde import __version__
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
from mde.format.rows import shard_keys
from mde.train import ddp
from mde.train.config import canonical_json, config_hash
from mde.train.data import normalize_images
from mde.train.loop import resolve_device
from mde.train.pseudo_io import open_writer

__all__ = ["PseudoJob", "PseudoResult", "pseudo_label", "CONFIDENCE_FORMULA", "shard_name", "verify_generation"]

PROGRESS = ".progress"
DEPTH_SCALE = 256
CONFIDENCE_FORMULA = "clip(1 - 4*|d - flip(f(flip(x)))| / d, 0, 1)"


def _on_shard_written(path: Path, rank: int) -> None:
    """Hook called after each finished shard (no-op; tests patch it to pace or kill a run)."""


@dataclass
class PseudoJob:
    teacher: Path
    data: Path  # a prepared dataset directory (holding ``split``), or the split directory itself
    out: Path
    split: str = "unlabeled"
    generation: int | None = None  # default: the teacher's generation + 1
    batch_size: int = 8
    shard_rows: int = 512
    confidence: bool = False
    compression: str = "zstd"
    device: str = "auto"
    amp: bool = False
    threads: int | None = None  # torch intra-op threads (labels' last bits depend on it on CPU)
    progress: bool = True
    overwrite: bool = False


@dataclass
class PseudoResult:
    out: Path
    rows: int
    shards: int
    fingerprint: str
    generation: int
    already_complete: bool = False
    labeled_here: int = 0
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)  # read, model, write seconds (this rank)


shard_name = pseudo_name


def _split_dir(data: Path, split: str) -> Path:
    if not Path(data).is_dir():
        raise MissingInputError(f"--data {data}: no such directory")
    return find_split_dir(data, split)


def _source_epoch() -> int:
    v = os.environ.get("SOURCE_DATE_EPOCH")
    return int(v) if v and v.isdigit() else int(time.time())


def verify_generation(out: Path, *, deep: bool = False) -> Manifest | None:
    """The manifest of a complete generation whose shards are all present (and, with ``deep``,
    match their sha256), else None."""
    if not manifest_path(out).is_file():
        return None
    try:
        man = Manifest.read(out)
    except InputError:
        return None
    if not man.complete or not all(c.ok for c in man.verify(out, deep=deep)):
        return None
    return man


def pseudo_label(job: PseudoJob) -> PseudoResult:
    import torch
    import torch.nn.functional as F

    from mde.eval.predictor import load_checkpoint
    from mde.model import create_from_config

    t0 = time.perf_counter()
    info = ddp.setup(job.device)
    rank, world = info.rank, info.world_size
    device = resolve_device(job.device, info.local_rank)
    if device == "cpu":  # the same numerics settings as training (mde.train.loop._setup_torch)
        torch.set_flush_denormal(True)
        torch.use_deterministic_algorithms(True, warn_only=True)
    if job.threads:
        torch.set_num_threads(int(job.threads))
    if not Path(job.teacher).is_file():
        raise MissingInputError(f"--teacher {job.teacher}: no such checkpoint")
    split_dir = _split_dir(job.data, job.split)
    out = Path(job.out)

    ck = load_checkpoint(job.teacher)
    ck_sha = sha256_file(job.teacher)
    teacher_gen = int(ck.get("generation") or 0)
    generation = teacher_gen + 1 if job.generation is None else int(job.generation)
    in_size = tuple(int(s) for s in ck["input_size"])
    rows = SplitRows(split_dir, Manifest.read(split_dir).require_complete(split_dir))
    n = len(rows)
    if n == 0:
        raise InputError(f"{split_dir}: holds no rows")
    stored = tuple(rows.manifest.stored_size or rows.image(0).shape[:2])
    keys_hash = config_hash(rows.keys)
    label_cfg = {"split_keys_sha256": keys_hash, "input_size": list(in_size), "stored_size": list(stored),
                 "confidence": job.confidence, "depth_scale": DEPTH_SCALE, "precision": "bf16" if job.amp else "fp32"}
    fingerprint = config_hash([ck.get("data_fingerprint", ""), ck_sha, canonical_json(label_cfg)])

    # --- already done? ----------------------------------------------------------------------
    man = verify_generation(out)
    if man is not None:
        if man.fingerprint == fingerprint:
            ddp.barrier()
            return PseudoResult(out, int(man.rows or 0), len(man.shards), fingerprint, generation,
                                already_complete=True, seconds=time.perf_counter() - t0)
        if not job.overwrite:
            raise InputError(
                f"{out} holds a pseudo-label generation of another teacher or labelling config "
                f"(fingerprint {str(man.fingerprint)[:12]}, now {fingerprint[:12]}); use a new --out or --overwrite"
            )
    ddp.barrier()
    plan = {"fingerprint": fingerprint, "world_size": world, "shard_rows": job.shard_rows,
            "batch_size": job.batch_size, "compression": job.compression, "rows": n}
    plan_id = config_hash(plan)
    prog = out / PROGRESS
    state_path = prog / f"rank-{rank:05d}-of-{world:05d}.json"
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        prog.mkdir(exist_ok=True)
        if manifest_path(out).is_file():
            manifest_path(out).unlink()  # a stale generation (overwrite) or an unreadable manifest
        suffix = pseudo_world_tag(world)
        for f in out.iterdir():
            if f.is_file() and (".tmp" in f.name or (f.name.startswith("pseudo-") and suffix not in f.name)):
                f.unlink()
        for f in prog.iterdir():
            if not f.name.endswith(f"-of-{world:05d}.json"):
                f.unlink()
    ddp.barrier()

    # --- this rank's plan and what is already done -------------------------------------------
    # Rank r takes every W-th *batch* of the global order (batches[r::W]): each frame is in the
    # same batch whatever the world size, so 1 and W processes give bit-identical labels.
    B = job.batch_size
    mine = np.concatenate([np.arange(b, min(b + B, n)) for b in range(rank * B, n, world * B)] or
                          [np.zeros(0, np.int64)]).astype(np.int64)
    rows_per_shard = max(B, (job.shard_rows // B) * B)  # whole batches per shard
    parts = [mine[i : i + rows_per_shard] for i in range(0, len(mine), rows_per_shard)]
    done: dict[int, dict[str, Any]] = {}
    try:
        st = json.loads(state_path.read_text())
    except (OSError, ValueError):
        st = {}
    if st.get("plan_id") == plan_id:
        for e in st.get("shards", []):
            if ShardEntry.from_dict(e).check(out, deep=True).ok:
                done[int(e["part"])] = e
    prefix = pseudo_prefix(rank, world)
    keep = {e["file"] for e in done.values()}
    for f in out.iterdir():
        if f.name.startswith(prefix) and f.name not in keep:
            f.unlink()
    state: dict[str, Any] = {"plan_id": plan_id, "plan": plan, "shards": [done[p] for p in sorted(done)]}
    write_json_atomic(state_path, state)

    # --- teacher --------------------------------------------------------------------------
    model = create_from_config(ck["model_config"])
    sd = ck["model"]
    if sd and all(str(k).startswith("module.") for k in sd):
        sd = {k[len("module."):]: v for k, v in sd.items()}
    model.load_state_dict(sd)
    model.to(device).eval()
    teacher_chash = str(ck.get("config_hash", ""))
    del ck, sd

    meta_base = {
        "format_version": 1, "kind": "pseudo-labels", "split": "pseudo", "source_split": job.split,
        "depth_source": "pseudo", "compression": job.compression,
        "generation": generation, "model": ck_name(job.teacher, model), "teacher_generation": teacher_gen,
        "checkpoint_sha256": ck_sha, "config_hash": teacher_chash, "fingerprint": fingerprint,
        "time": _source_epoch(), "rank": rank, "world_size": world, "depth_scale": DEPTH_SCALE,
        "height": int(stored[0]), "width": int(stored[1]), "mde_version": __version__,
        "confidence": CONFIDENCE_FORMULA if job.confidence else None,
    }
    todo = [p for p in range(len(parts)) if p not in done]
    total_here = int(sum(len(parts[p]) for p in todo))
    bar = None
    if job.progress and rank == 0:
        from tqdm import tqdm

        bar = tqdm(total=total_here, desc=f"pseudo-label gen {generation}", unit="img", dynamic_ncols=True,
                   file=sys.stderr)
    timings = {"read": 0.0, "model": 0.0, "write": 0.0}
    stop = {"flag": False}

    def handler(signum: int, frame: Any) -> None:
        stop["flag"] = True

    old = {}
    import threading

    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGTERM, signal.SIGINT):
            old[s] = signal.signal(s, handler)
    cuda = device.startswith("cuda")

    def predict(x: Any) -> Any:
        if tuple(x.shape[-2:]) != in_size:
            x = F.interpolate(x, size=in_size, mode="bilinear", align_corners=False, antialias=True)
        with torch.autocast(device_type=device.split(":")[0], dtype=torch.bfloat16, enabled=job.amp and cuda):
            y = model(x).float()
        if tuple(y.shape[-2:]) != stored:
            y = F.interpolate(y, size=stored, mode="bilinear", align_corners=False)
        return y[:, 0]

    try:
        for p in todo:
            idx = parts[p]
            name = shard_name(rank, world, p)
            meta = dict(meta_base, part=p)
            w = open_writer(out / name, int(stored[0]), int(stored[1]), compression=job.compression,
                            metadata={"mde": json.dumps(meta, sort_keys=True)})
            try:
                for i in range(0, len(idx), job.batch_size):
                    if stop["flag"]:
                        raise RunInterrupted("pseudo-labelling stopped by signal; rerun the same command to resume")
                    sel = idx[i : i + job.batch_size]
                    ta = time.perf_counter()
                    imgs = np.stack([rows.image(int(g)) for g in sel])
                    x = torch.from_numpy(normalize_images(imgs)).to(device)
                    tb = time.perf_counter()
                    with torch.inference_mode():
                        d = predict(x)
                        conf = None
                        if job.confidence:
                            d2 = torch.flip(predict(torch.flip(x, dims=[3])), dims=[2])
                            conf = (1.0 - 4.0 * (d - d2).abs() / d.clamp_min(1e-3)).clamp(0.0, 1.0)
                        d_np = d.cpu().numpy()
                        c_np = None if conf is None else conf.cpu().numpy()
                    tc = time.perf_counter()
                    w.write([rows.keys[int(g)] for g in sel], np.ascontiguousarray(d_np, np.float32),
                            None if c_np is None else np.ascontiguousarray(c_np, np.float32))
                    td = time.perf_counter()
                    timings["read"] += tb - ta
                    timings["model"] += tc - tb
                    timings["write"] += td - tc
                    if bar is not None:
                        bar.update(len(sel))
                tw = time.perf_counter()
                nrows = w.finish()
                timings["write"] += time.perf_counter() - tw
            except BaseException:
                w.abort()
                raise
            f = out / name
            entry = {"file": name, "rank": rank, "part": p, "rows": int(nrows), "bytes": f.stat().st_size,
                     "sha256": sha256_file(f), "keys_sha256": config_hash([rows.keys[int(g)] for g in idx]),
                     "first_key": rows.keys[int(idx[0])]}
            state["shards"].append(entry)
            write_json_atomic(state_path, state)
            _on_shard_written(f, rank)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if bar is not None:
            bar.close()

    # --- assemble the manifest (rank 0) -----------------------------------------------------
    ddp.barrier()
    result_rows = n
    if rank == 0:
        entries = []
        for r in range(world):
            sp = prog / f"rank-{r:05d}-of-{world:05d}.json"
            s = json.loads(sp.read_text())
            if s.get("plan_id") != plan_id:
                raise InputError(f"{sp}: rank {r} labelled under another plan; rerun to finish the generation")
            entries += s["shards"]
        entries.sort(key=lambda e: e["file"])
        _check_complete(out, entries, rows.keys)
        provenance = {
            "schema_version": 1, "mde_version": __version__, "split": "pseudo", "kind": "pseudo-labels",
            "generation": generation, "source_split": job.split, "source_dir": str(split_dir),
            "source_manifest_sha256": sha256_file(manifest_path(split_dir)),
            "teacher": str(job.teacher), "checkpoint_sha256": ck_sha, "teacher_generation": teacher_gen,
            "config_hash": meta_base["config_hash"], "fingerprint": fingerprint, "labeling": label_cfg,
            "depth_source": "pseudo", "depth_scale": DEPTH_SCALE, "stored_size": list(stored),
            "options": {"compression": job.compression, "shard_rows": job.shard_rows, "world_size": world},
            "confidence": CONFIDENCE_FORMULA if job.confidence else None,
            "plan": {"rows": n, "n_shards": len(entries), "keys_sha256": keys_hash},
        }
        Manifest(shards=[ShardEntry.from_dict(e) for e in entries], rows=sum(e["rows"] for e in entries),
                 complete=True, null_depth_keys=[], meta=provenance).write_atomic(out)
        shutil.rmtree(prog, ignore_errors=True)
    ddp.barrier()
    return PseudoResult(out, result_rows, -1, fingerprint, generation, labeled_here=total_here,
                        seconds=time.perf_counter() - t0, timings=timings)


def _check_complete(out: Path, entries: list[dict[str, Any]], keys: list[str]) -> None:
    """Every key of the source split exactly once across the shards (read back from the files)."""
    seen: list[str] = []
    for e in entries:
        seen += shard_keys(out / e["file"])
    if len(seen) != len(set(seen)):
        raise InputError(f"{out}: a key was written twice across the shards")
    if set(seen) != set(keys):
        missing = sorted(set(keys) - set(seen))
        raise InputError(f"{out}: {len(missing)} source rows have no pseudo-label (e.g. {missing[:1]}); rerun")


def ck_name(path: Path, model: Any) -> str:
    name = getattr(getattr(model, "config", None), "name", "model")
    return f"{name} ({Path(path).name})"


