"""Checkpoints: atomic, deterministic ``torch.save`` files that double as model files.

Every checkpoint satisfies the predictor contract (``mde.eval.predictor``: ``model_config``,
``model``, ``input_size``, ``name``, ``generation``, ``train_data``), so ``mde evaluate
--checkpoint`` reads a training checkpoint directly, and adds the resume state: optimiser,
scheduler, RNG states (python, numpy, torch, CUDA; one set per DDP rank), loader position,
step, per-epoch history and the config. Wall-clock times are kept out of it, so two runs of
the same config on the same data produce byte-identical checkpoints (pseudo-label metadata
records the checkpoint's sha256).

Files are serialised in memory (``torch.save`` to a buffer: the zip's internal name no longer
depends on the file name), written to a temporary file in the same directory, fsynced and
renamed: a reader, or a run killed mid-write, sees the old or the new file, never a mix.
"""

from __future__ import annotations

import hashlib
import io
import random
import sys
from pathlib import Path
from typing import Any

import numpy as np

from mde.format.atomic import write_bytes_atomic

__all__ = ["FORMAT", "VERSION", "save_atomic", "load", "rng_state", "set_rng_state"]

FORMAT = "mde-train-checkpoint"
VERSION = 1


def canonical(obj: Any) -> Any:
    """A copy of the container structure with every string interned.

    Pickle memoises by object identity, so equal content can pickle to different bytes when
    one run's strings are shared objects and a resumed run's were loaded separately; interning
    makes equal strings one object in both. Tensors and arrays are not copied.
    """
    if isinstance(obj, str):
        return sys.intern(obj)
    if isinstance(obj, dict):
        return {canonical(k): canonical(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [canonical(v) for v in obj]
    if isinstance(obj, tuple) and type(obj) is tuple:
        return tuple(canonical(v) for v in obj)
    return obj


def save_atomic(obj: dict[str, Any], path: str | Path) -> str:
    """Write ``obj`` with torch.save, atomically; returns the file's sha256."""
    import torch

    buf = io.BytesIO()
    torch.save(canonical(obj), buf)
    data = buf.getvalue()
    write_bytes_atomic(path, data)
    return hashlib.sha256(data).hexdigest()


def load(path: str | Path) -> dict[str, Any]:
    import torch

    from mde.errors import InputError, MissingInputError

    path = Path(path)
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError as e:
        raise MissingInputError(str(e)) from e
    except Exception as e:  # a truncated or foreign file
        raise InputError(f"{path}: cannot load checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ck, dict) or "model" not in ck or "model_config" not in ck:
        raise InputError(f"{path}: not an mde checkpoint (no model / model_config)")
    return ck


def rng_state() -> dict[str, Any]:
    import torch

    st: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def set_rng_state(st: dict[str, Any]) -> None:
    import torch

    random.setstate(st["python"])
    np.random.set_state(st["numpy"])
    torch.set_rng_state(st["torch"])
    if "cuda" in st and torch.cuda.is_available():
        try:
            torch.cuda.set_rng_state_all(st["cuda"])
        except (RuntimeError, IndexError):
            pass  # resumed on fewer GPUs: the CUDA streams restart from the seed
