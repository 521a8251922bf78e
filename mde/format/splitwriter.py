"""Writing a prepared dataset from planned splits: the part ``mde prepare-kitti`` and ``mde
prepare-folder`` share (resume check, shard boundaries, manifests, progress).

The caller plans the splits (which keys, which depth source, which size) and opens the Rust
writer of one shard; this module does the rest the same way for both commands. Each shard is
finished under a temporary name and renamed; the split's manifest is rewritten atomically after
every shard, so a killed run resumes at the first shard not in the manifest, and finished shards
are kept only while their size and sha256 still match (a truncated one is rebuilt).
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from mde import __version__
from mde.errors import InputError, ShardError
from mde.format.atomic import remove_stale_temps, sha256_file, write_json_atomic, write_lines_atomic
from mde.format.manifest import Manifest, ShardEntry, manifest_path
from mde.format.naming import MANIFEST, part_name
from mde.format.provenance import ManifestMeta, Plan
from mde.format.shard_meta import ShardMeta

__all__ = ["PlannedSplit", "ShardSink", "keys_hash", "check_resume", "write_splits", "new_manifest"]


@dataclass
class PlannedSplit:
    """One split to write: its keys in stored order, the depth source every shard's metadata
    names (``none``: no depth column) and the stored (H, W) (None: native)."""

    name: str
    keys: list[str]
    depth: str
    size: tuple[int, int] | None
    null_ok: bool = False
    gt_kind: str | None = None  # test splits: which test GT they hold
    missing_gt: list[str] = field(default_factory=list)  # test frames left out: no GT of this kind
    # What else the rows depend on (e.g. a hash of the calibrations): a change rebuilds the shards.
    inputs_sha256: str | None = None


class ShardSink(Protocol):
    """The Rust writer of one shard (``mde._native.PrepareWriter`` or its folder twin)."""

    def add(self, keys: list[str]) -> list[str]: ...
    def finish(self) -> int: ...
    def abort(self) -> None: ...


def keys_hash(keys: list[str]) -> str:
    return hashlib.sha256("\n".join(keys).encode()).hexdigest()


def read_state(state_path: Path) -> dict[str, Any] | None:
    """``OUT/prepare.json`` of an earlier run, or None; corrupt is a ShardError naming it."""
    if not state_path.is_file():
        return None
    try:
        old = json.loads(state_path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise ShardError(f"{state_path}: corrupt ({type(e).__name__}); remove it to start over") from None
    if not isinstance(old, dict):
        raise ShardError(f"{state_path}: corrupt (not a JSON object); remove it to start over")
    return old


# One row per record batch: a shuffled read decompresses one row, not its 16 neighbours
# (docs/shards.md, "Record batches"; measured by tools/bench_loader.py).
DEFAULT_BATCH_ROWS = 1


def frames_per_call(batch_rows: int, workers: int) -> int:
    """Frames handed to the Rust writer per call: enough for its workers to share, whatever the
    file's record batches hold."""
    return max(batch_rows, 16, workers)


def check_resume(out: Path, state_path: Path, opts: dict[str, Any],
                 allowed: Callable[[list[str], dict[str, Any], dict[str, Any]], bool] | None = None) -> None:
    """Refuse to resume ``out`` with options that change its bytes (``allowed(changed, old, new)``
    may accept a change the caller knows how to add, e.g. a further test GT)."""
    old = read_state(state_path)
    if old is None:
        return
    old_opts = old.get("options", {})
    if old_opts == opts:
        return
    changed = sorted(k for k in set(opts) | set(old_opts) if opts.get(k) != old_opts.get(k))
    if allowed is not None and allowed(changed, old_opts, opts):
        return
    raise InputError(
        f"{out} was prepared with different options ({', '.join(changed)}); "
        "rerun with the same options to resume, or use a new --out"
    )


def new_manifest(p: PlannedSplit, n_shards: int, source: ManifestMeta) -> Manifest:
    """An empty manifest of ``p`` with the writer's provenance ``source`` (its input, options, ...)."""
    plan = Plan(rows=len(p.keys), n_shards=n_shards, keys_sha256=keys_hash(p.keys), inputs_sha256=p.inputs_sha256)
    meta = source.prepared_split(split=p.name, depth_source=p.depth, stored_size=p.size, plan=plan,
                                 gt_kind=p.gt_kind, missing_gt_keys=p.missing_gt)
    return Manifest(rows=0, complete=False, shards=[], null_depth_keys=[], meta=meta.to_dict())


def _progress(total: int, enabled: bool, desc: str) -> Any:
    if enabled:
        from tqdm import tqdm

        return tqdm(total=total, unit="img", desc=desc, dynamic_ncols=True, file=sys.stderr)

    class _Null:
        def update(self, n: int) -> None: ...
        def set_postfix_str(self, s: str) -> None: ...
        def close(self) -> None: ...

    return _Null()


def write_splits(
    out: Path,
    plans: Sequence[PlannedSplit],
    *,
    state: dict[str, Any],
    manifest_meta: Callable[[PlannedSplit], ManifestMeta],
    open_shard: Callable[[PlannedSplit, Path, dict[str, str]], ShardSink],
    compression: str,
    shard_rows: int,
    step: int,
    progress: bool,
    desc: str,
    extra_lists: dict[str, list[str]] | None = None,
) -> dict[str, Any]:
    """Write (or resume) every split of ``plans`` under ``out``.

    ``state`` becomes ``OUT/prepare.json`` (with ``mde_version`` and ``created``); ``extra_lists``
    are further ``OUT/<name>`` line files; ``open_shard(plan, path, metadata)`` opens the writer
    of one shard, which is fed ``step`` keys at a time. Returns counts and timings."""
    out.mkdir(parents=True, exist_ok=True)
    for d in (out, out / "lists"):  # temp files of writes a killed run left (the caller holds OUT's lock)
        remove_stale_temps(d)
    write_json_atomic(out / "prepare.json", {"mde_version": __version__, **state, "created": time.time()})
    for name, lines in (extra_lists or {}).items():
        write_lines_atomic(out / name, lines)
    for p in plans:
        write_lines_atomic(out / "lists" / f"{p.name}.txt", p.keys)

    # Work out which shards need (re)building before starting the bar, so ETA is honest.
    todo: list[tuple[PlannedSplit, int, list[str]]] = []
    manifests: dict[str, Manifest] = {}
    for p in plans:
        d = out / p.name
        d.mkdir(parents=True, exist_ok=True)
        chunks = [p.keys[i : i + shard_rows] for i in range(0, len(p.keys), shard_rows)]
        old = Manifest.read(d) if manifest_path(d).is_file() else None
        man = new_manifest(p, len(chunks), manifest_meta(p))
        old_entries = {e.index: e for e in old.shards} if old and old.plan == man.plan else {}
        for i, keys in enumerate(chunks):
            e = old_entries.get(i)
            if e is not None and e.keys_sha256 == keys_hash(keys) and e.check(d).ok:
                man.shards.append(e)
                man.null_depth_keys = (man.null_depth_keys or []) + (e.null_depth_keys or [])
            else:
                todo.append((p, i, keys))
        manifests[p.name] = man
        _clean_stale(d, {part_name(i) for i in range(len(chunks))})

    total = sum(len(k) for _, _, k in todo)
    reused = sum(len(m.shards) for m in manifests.values())
    bar = _progress(total, progress, desc)
    t0 = time.perf_counter()
    try:
        for p, i, keys in todo:
            d = out / p.name
            name = part_name(i)
            meta = ShardMeta.prepared(split=p.name, depth_source=p.depth, compression=compression, shard_index=i)
            w = open_shard(p, d / name, meta.to_metadata())
            nulls: list[str] = []
            try:
                for j in range(0, len(keys), step):
                    nulls += w.add(keys[j : j + step])
                    bar.update(len(keys[j : j + step]))
                rows = w.finish()
            except BaseException:
                w.abort()
                raise
            entry = ShardEntry(index=i, file=name, rows=rows, bytes=(d / name).stat().st_size,
                               sha256=sha256_file(d / name), keys_sha256=keys_hash(keys), first_key=keys[0],
                               null_depth_keys=nulls)
            man = manifests[p.name]
            man.shards = sorted([e for e in man.shards if e.index != i] + [entry], key=lambda e: e.index or 0)
            man.null_depth_keys = (man.null_depth_keys or []) + nulls
            _finalise(man)
            man.write_atomic(d)
    finally:
        bar.close()
    for p in plans:
        man = manifests[p.name]
        _finalise(man)
        man.write_atomic(out / p.name)
    dt = time.perf_counter() - t0
    return {
        "out": str(out),
        "counts": {p.name: len(p.keys) for p in plans},
        "built_images": total,
        "reused_shards": reused,
        "seconds": dt,
        "images_per_s": total / dt if dt > 0 and total else None,
        "null_depth": {n: len(m.null_depth_keys) for n, m in manifests.items() if m.null_depth_keys},
        "missing_gt": {p.name: len(p.missing_gt) for p in plans if p.missing_gt},
    }


def _finalise(man: Manifest) -> None:
    plan = man.plan or {}
    man.rows = man.total_rows()
    man.complete = len(man.shards) == plan["n_shards"] and man.rows == plan["rows"]


def _clean_stale(d: Path, keep: set[str]) -> None:
    """Remove temp files of killed runs and shards that are not part of the current plan."""
    for f in d.iterdir():
        if f.name == MANIFEST:
            continue
        if ".tmp" in f.name or (f.suffix == ".arrow" and f.name not in keep):
            f.unlink(missing_ok=True)


def summary_line(s: dict[str, Any]) -> str:
    """The one-line account of a :func:`write_splits` summary that both prepare commands print."""
    counts = ", ".join(f"{k} {v}" for k, v in s["counts"].items())
    rate = f" at {s['images_per_s']:.1f} images/s" if s["images_per_s"] else ""
    return f"prepared {s['out']}: {counts} images; built {s['built_images']}{rate}, reused {s['reused_shards']} shards"
