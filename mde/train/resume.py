"""Whether a run continues a checkpoint: the data it trained on (its fingerprint), the config it
trained with (its hash), and the refusals when either changed."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from mde.errors import InputError
from mde.format import Manifest
from mde.format import checkpoint as ckpt_io
from mde.format.checkpoint_meta import check_resume_meta, check_run_identity
from mde.train.config import config_hash
from mde.train.data import SourceSpec

log = logging.getLogger(__name__)

__all__ = ["data_fingerprint", "changed_keys", "find_resume"]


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


def changed_keys(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += changed_keys(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}")
    return out



def find_resume(out: Path, training: dict[str, Any], chash: str, fingerprint: str, *, resume: bool,
                restart_stale: bool, main: bool, name: str) -> dict[str, Any] | None:
    """The checkpoint in ``out`` to continue, if any; refuses one of another config or other data
    (unless ``restart_stale``: then it is discarded). ``training`` is the run's
    ``Config.training_dict`` and ``chash`` its hash (the refusal names the keys that changed)."""
    ck_path = Path(out) / ckpt_io.FILE_NAME
    if not ck_path.is_file():
        if (Path(out) / ckpt_io.LEGACY_FILE_NAME).is_file():  # never start afresh beside it unasked
            raise ckpt_io.LegacyCheckpointError(ckpt_io.legacy_message(Path(out) / ckpt_io.LEGACY_FILE_NAME))
        return None
    if not resume:
        raise InputError(f"{out} already holds {ckpt_io.FILE_NAME}; pass --resume to continue it, or use a new --out")
    ck = ckpt_io.load(ck_path)
    check_run_identity(ck, ck_path)
    stale = ck.get("config_hash") != chash or ck.get("data_fingerprint") != fingerprint
    if stale and restart_stale:
        if main:
            log.warning(f"{name}: {ck_path} belongs to another config or other data; starting afresh")
        return None
    if ck.get("config_hash") != chash:
        changed = changed_keys(ck.get("config", {}), training)
        raise InputError(
            f"{ck_path} was trained with a different config (changed: {', '.join(changed) or 'unknown'}); "
            "rerun with the same config to resume, or use a new --out"
        )
    if ck.get("data_fingerprint") != fingerprint:
        raise InputError(
            f"{ck_path} was trained on different data (fingerprint {str(ck.get('data_fingerprint'))[:12]} "
            f"!= {fingerprint[:12]}); use a new --out"
        )
    check_resume_meta(ck, ck_path)
    return ck
