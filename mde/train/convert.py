"""``mde convert-checkpoint OLD.pt NEW``: a one-time conversion of a pickled checkpoint of an earlier
mde (format 1, ``torch.save``) to the safetensors + JSON format (``mde.format.checkpoint``).

The old file is read with ``torch.load(weights_only=True)``: torch's restricted unpickler builds
tensors and plain containers and refuses every other global. Old mde checkpoints hold exactly one
kind of object beyond that: numpy's RNG state (a tuple with a uint32 ``ndarray``), so the numpy
globals that rebuild an array are allowed for this one load, nothing more. A file that needs any
other global (a ``__reduce__`` payload, a foreign training framework's objects) is refused with the
name of what it wanted, and nothing in it runs.
"""

from __future__ import annotations

import argparse
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from mde.errors import DependencyError, InputError, MissingInputError
from mde.format import checkpoint as ckpt_io
from mde.format.atomic import sha256_file

__all__ = ["convert_checkpoint", "add_arguments", "run"]

DESCRIPTION = """\
Convert a checkpoint written by an earlier mde (a torch.save pickle, usually checkpoint.pt) to the
current format: weights and optimiser tensors in safetensors, everything else as JSON. The old file
is read without running anything in it (torch's weights-only loader, plus the numpy array type of
mde's RNG state); anything else in it is refused. The result is a model file for `mde evaluate`,
`mde predict` and `mde pseudo-label`, and a training checkpoint `mde train --resume` continues
(name it OUT/checkpoint.safetensors for that).

Exit codes: 0 converted, 2 not a convertible checkpoint (nothing written), 3 OLD missing.
"""

# The non-tensor globals in mde's old checkpoints (torch.serialization.get_unsafe_globals_in_checkpoint
# on one written by mde 0.x lists the first three; the dtype's class is built while reading it):
# numpy's RNG key array. numpy 2 pickles it under numpy._core, numpy 1 under numpy.core; both names
# map to the same function here.
try:
    from numpy._core.multiarray import _reconstruct
except ImportError:  # numpy 1
    from numpy.core.multiarray import _reconstruct  # type: ignore[no-redef]

_NUMPY_GLOBALS: list[Any] = [
    np.dtype, np.ndarray,
    (_reconstruct, "numpy._core.multiarray._reconstruct"),
    (_reconstruct, "numpy.core.multiarray._reconstruct"),
    type(np.dtype(np.uint32)),
]


def _torch_load_safely(path: Path) -> Any:
    import torch

    if not ckpt_io.safe_torch_pickles():
        raise DependencyError(f"converting {path} safely needs torch>=2.6 (found {torch.__version__})")
    try:
        return ckpt_io.load_torch_pickle(path, _NUMPY_GLOBALS)
    except pickle.UnpicklingError as e:
        lines = [line.strip() for line in str(e).splitlines() if line.strip()] or [type(e).__name__]
        detail = next((line for line in lines if "Unsupported global" in line or "but got" in line), lines[0])
        detail = detail.split(" was not an allowed global")[0]  # torch goes on to suggest allow-listing it
        raise InputError(f"{path}: refused, it holds more than tensors and plain data, so it is no checkpoint mde "
                         f"wrote ({detail}); nothing in it was run and nothing was written") from e
    except Exception as e:  # zip, pickle or storage errors of a truncated or foreign file
        raise InputError(f"{path}: cannot read it as a torch checkpoint ({type(e).__name__}: {e})") from e


def _plain(obj: Any, where: str) -> Any:
    """JSON data for a metadata value of an old checkpoint (tuples become lists)."""
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, Mapping) and all(isinstance(k, str) for k in obj):
        return {k: _plain(v, f"{where}.{k}") for k, v in obj.items()}
    raise InputError(f"{where}: a {type(obj).__name__}, which an mde checkpoint does not hold")


def _rng(st: Any, where: str) -> dict[str, Any]:
    import torch

    if not isinstance(st, Mapping) or not isinstance(st.get("torch"), torch.Tensor):
        raise InputError(f"{where}: not an RNG state of mde")
    version, internal, gauss = st["python"]
    kind, keys, pos, has_gauss, cached = st["numpy"]
    out = {"python": [int(version), [int(x) for x in internal], gauss],
           "numpy": [str(kind), [int(k) for k in np.asarray(keys, dtype=np.uint32)], int(pos), int(has_gauss),
                     float(cached)],
           "torch": st["torch"]}
    if st.get("cuda"):
        out["cuda"] = list(st["cuda"])
    return out


def _tensors(obj: Any, where: str) -> dict[str, Any]:
    import torch

    if not isinstance(obj, Mapping) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                               for k, v in obj.items()):
        raise InputError(f"{where}: not a state dict of tensors")
    return dict(obj)


def convert_checkpoint(old: str | Path, new: str | Path) -> dict[str, Any]:
    """Convert ``old`` (an mde torch pickle) to ``new``; returns a summary (keys, tensors, sha256)."""
    import torch

    old, new = Path(old), Path(new)
    if not old.is_file():
        raise MissingInputError(f"{old}: no such checkpoint")
    if old.resolve() == new.resolve():
        raise InputError(f"{new}: write the converted checkpoint to another file than {old}")
    with old.open("rb") as f:
        if not ckpt_io.is_pickle(f.read(16)):
            raise InputError(f"{old}: not a torch pickle; if it is already a {ckpt_io.FORMAT} file, use it as is")
    ck = _torch_load_safely(old)
    if not isinstance(ck, Mapping) or "model" not in ck or "model_config" not in ck:
        raise InputError(f"{old}: not an mde checkpoint (no model / model_config)")
    out: dict[str, Any] = {}
    for k, v in ck.items():
        where = f"{old}: {k}"
        if k == "model":
            out[k] = _tensors(v, where)
        elif k == "optimizer":
            state = {int(pid): {n: (t if isinstance(t, torch.Tensor) else _plain(t, f"{where}.state"))
                                for n, t in entries.items()} for pid, entries in v["state"].items()}
            out[k] = {**_plain({n: x for n, x in v.items() if n != "state"}, where), "state": state}
        elif k == "rng":
            out[k] = [_rng(st, f"{where}[{i}]") for i, st in enumerate(v)]
        else:
            out[k] = _plain(v, where)
    out["converted_from_sha256"] = sha256_file(old)
    sha = ckpt_io.save_atomic(out, new)
    return {"from": str(old), "to": str(new), "sha256": sha, "tensors": len(out["model"]),
            "resume_state": "optimizer" in out and "rng" in out}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = DESCRIPTION
    p.add_argument("old", type=Path, help="the pickled checkpoint of an earlier mde (e.g. OUT/checkpoint.pt)")
    p.add_argument("new", type=Path, help="where to write the converted file (e.g. OUT/checkpoint.safetensors)")


def run(args: argparse.Namespace) -> int:
    s = convert_checkpoint(args.old, args.new)
    state = "with its resume state" if s["resume_state"] else "model only"
    print(f"converted {s['from']} -> {s['to']} ({s['tensors']} weight tensors, {state}; sha256 {s['sha256'][:12]})")
    return 0
