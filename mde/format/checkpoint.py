"""Checkpoints as data: one safetensors file, tensors in its table, everything else JSON.

A checkpoint is a file users share, so reading one must never run anything in it. Pickles
(``torch.save``) can; safetensors plus JSON cannot: the reader only parses a JSON header and
copies raw tensor bytes. Layout of ``checkpoint.safetensors``::

    tensors   model/<state_dict key>                 the weights (the predictor contract's "model")
              optimizer/state/<param id>/<name>      Adam's moments and step counts
              rng/<rank>/torch, rng/<rank>/cuda/<i>  the torch (and CUDA) generator states
    __metadata__ {"mde": "<canonical JSON>"}         every other key of the checkpoint dict:
              format, version, model_config, input_size, name, generation, train_data, config,
              config_hash, data_fingerprint, step, epoch, batch, history, scheduler, the
              optimizer's param_groups and non-tensor state, the python/numpy RNG states, ...

One metadata entry, not one per key: safetensors writes ``__metadata__`` from a hash map whose
order differs between processes, and the file's bytes must not (pseudo-label provenance and the
resume test compare sha256). The JSON is written with sorted keys and the tensor table is sorted by
safetensors, so equal content gives equal bytes whatever order the dicts were built in.

Every checkpoint satisfies the predictor contract (``mde.predictor``), so ``mde evaluate
--checkpoint`` reads a training checkpoint directly; the resume state rides in the same file.
Wall-clock times are kept out of it. Writes are atomic (``mde.format.atomic``: temp file in the
same directory, fsync, rename). Pickled checkpoints of earlier versions are recognised and refused
with a pointer to ``mde convert-checkpoint`` (``mde.train.convert``), which reads them without
unpickling anything but tensors and plain data.
"""

from __future__ import annotations

import hashlib
import json
import random
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mde.errors import InputError, MissingInputError
from mde.format.atomic import write_bytes_atomic

__all__ = ["FORMAT", "VERSION", "FILE_NAME", "LEGACY_FILE_NAME", "LegacyCheckpointError", "encode", "save_atomic",
           "load", "is_pickle", "is_safetensors", "rng_state", "set_rng_state"]

FORMAT = "mde-train-checkpoint"
VERSION = 2  # 1 was the torch.save pickle
FILE_NAME = "checkpoint.safetensors"
LEGACY_FILE_NAME = "checkpoint.pt"
_META_KEY = "mde"
_TENSOR_KEYS = ("model", "optimizer", "rng")  # the keys whose tensors go to the table


class LegacyCheckpointError(InputError):
    """A torch pickle where an mde checkpoint was expected (an earlier mde's, or a foreign file)."""


def legacy_message(path: Path) -> str:
    # convert refuses to write over its input, so a pickle already named .safetensors gets a
    # new name in the hint, not a command that fails
    target = path.with_suffix(".safetensors")
    if target == path:
        target = path.with_name(f"{path.stem}.converted.safetensors")
    return (f"{path} is a torch pickle (a checkpoint of an earlier mde, or not written by mde); mde does not "
            "unpickle checkpoints, as loading a pickle can run code. Convert it once with "
            f"`mde convert-checkpoint {path} {target}` (reads tensors and plain data only, "
            "refuses anything else)")


def is_safetensors(head: bytes) -> bool:
    """safetensors: an 8-byte little-endian header length, then the JSON header's ``{``."""
    return len(head) >= 9 and head[8:9] == b"{" and int.from_bytes(head[:8], "little") >= 2


def is_pickle(head: bytes) -> bool:
    """A torch.save zip (``PK``) or a bare pickle (``PROTO`` 0x80 then the protocol, 2-5).

    A safetensors file is never one: its first byte is the low byte of its header length, which
    is 0x80 for one header length in 256 (an early check of only the first byte refused such
    checkpoints as pickles)."""
    if is_safetensors(head):
        return False
    return head.startswith(b"PK\x03\x04") or (head[:1] == b"\x80" and head[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05"))


def safe_torch_pickles() -> bool:
    """Whether this torch's weights-only unpickler holds (it could be escaped before 2.6,
    CVE-2025-32434)."""
    import torch

    major, minor = (int(x) for x in torch.__version__.split(".")[:2])
    return (major, minor) >= (2, 6)


def load_torch_pickle(path: Path, allowed: Sequence[Any] = ()) -> Any:
    """``torch.load`` through torch's weights-only unpickler: tensors, plain containers and the
    ``allowed`` globals; any other global raises ``pickle.UnpicklingError`` and nothing runs.
    Callers check :func:`safe_torch_pickles` first."""
    import torch

    with torch.serialization.safe_globals(list(allowed)):
        with path.open("rb") as f:  # a file object: newer torch picks a loader by file name otherwise
            return torch.load(f, map_location="cpu", weights_only=True)


# --- writing ------------------------------------------------------------------------------------


def _table_tensor(t: Any) -> Any:
    # safetensors stores dense row-major CPU data; channels_last or CUDA weights are copied.
    return t.detach().to("cpu").contiguous()


def _split(ck: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(tensor table, JSON metadata) of a checkpoint dict."""
    import torch

    table: dict[str, Any] = {}
    meta = {k: v for k, v in ck.items() if k not in _TENSOR_KEYS}
    for k, v in ck["model"].items():
        if not isinstance(v, torch.Tensor):
            raise TypeError(f"model state {k!r} is a {type(v).__name__}, not a tensor")
        table[f"model/{k}"] = _table_tensor(v)
    if "optimizer" in ck:
        opt = ck["optimizer"]
        state: dict[str, dict[str, Any]] = {}
        for pid, entries in opt["state"].items():
            state[str(pid)] = {}
            for name, v in entries.items():
                if isinstance(v, torch.Tensor):
                    table[f"optimizer/state/{pid}/{name}"] = _table_tensor(v)
                else:
                    state[str(pid)][name] = v
        meta["optimizer"] = {**{k: v for k, v in opt.items() if k != "state"}, "state": state}
    if "rng" in ck:
        rngs = []
        for rank, st in enumerate(ck["rng"]):
            table[f"rng/{rank}/torch"] = _table_tensor(st["torch"])
            cuda = st.get("cuda", [])
            for i, t in enumerate(cuda):
                table[f"rng/{rank}/cuda/{i}"] = _table_tensor(t)
            rngs.append({"python": st["python"], "numpy": st["numpy"], "cuda_devices": len(cuda)})
        meta["rng"] = rngs
    meta["format"], meta["version"] = FORMAT, VERSION
    return table, meta


def encode(ck: Mapping[str, Any]) -> bytes:
    """The file's bytes: ``ck`` needs ``model`` (a state dict); ``optimizer`` (a torch optimiser
    state dict) and ``rng`` (a list of :func:`rng_state`) are optional; all other values must be
    JSON data (a TypeError names what is not)."""
    from safetensors.torch import save

    table, meta = _split(ck)
    text = json.dumps(meta, sort_keys=True, separators=(",", ":"))
    return save(table, metadata={_META_KEY: text})


def save_atomic(ck: Mapping[str, Any], path: str | Path) -> str:
    """Write ``ck`` atomically (see :func:`encode`); returns the file's sha256."""
    data = encode(ck)
    write_bytes_atomic(path, data)
    return hashlib.sha256(data).hexdigest()


# --- reading ------------------------------------------------------------------------------------


def load(path: str | Path, *, resume_state: bool = True) -> dict[str, Any]:
    """Read a checkpoint (safetensors + JSON only, nothing is executed). ``resume_state=False``
    skips the optimiser and RNG tensors (a model file is all the predictor needs).

    MissingInputError when absent; LegacyCheckpointError for a pickle; InputError otherwise."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    try:
        with path.open("rb") as f:
            head = f.read(16)
    except FileNotFoundError as e:
        raise MissingInputError(f"{path}: checkpoint not found") from e
    except IsADirectoryError as e:
        raise InputError(f"{path}: is a directory, not a checkpoint") from e
    if is_pickle(head):
        raise LegacyCheckpointError(legacy_message(path))
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            text = (f.metadata() or {}).get(_META_KEY)
            if text is None:
                raise InputError(f"{path}: a safetensors file without mde metadata, not an mde checkpoint "
                                 "(encoder weights go to model.create(..., checkpoint=...))")
            meta = json.loads(text)
            names = [n for n in f.keys() if resume_state or n.startswith("model/")]
            table = {n: f.get_tensor(n) for n in names}
    except (SafetensorError, OSError, ValueError, RecursionError) as e:  # bad or too deeply nested JSON
        raise InputError(f"{path}: cannot read checkpoint ({type(e).__name__}: {e})") from e
    try:
        return _join(meta, table, resume_state)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise InputError(f"{path}: malformed mde checkpoint ({type(e).__name__}: {e})") from e


def _join(meta: Any, table: dict[str, Any], resume_state: bool) -> dict[str, Any]:
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ValueError(f"format is {meta.get('format') if isinstance(meta, dict) else meta!r}, not {FORMAT}")
    if not isinstance(meta.get("version"), int) or meta["version"] > VERSION:
        raise ValueError(f"format version {meta.get('version')!r} is newer than this mde reads ({VERSION})")
    if "model_config" not in meta:
        raise ValueError("no model_config")
    ck = dict(meta)
    ck["model"] = {n[len("model/"):]: t for n, t in table.items() if n.startswith("model/")}
    if not resume_state:
        ck.pop("optimizer", None)
        ck.pop("rng", None)
        return ck
    if "optimizer" in ck:
        opt = dict(ck["optimizer"])
        state: dict[int, dict[str, Any]] = {int(pid): dict(v) for pid, v in opt["state"].items()}
        prefix = "optimizer/state/"
        for n, t in table.items():
            if n.startswith(prefix):
                pid, name = n[len(prefix):].split("/", 1)
                state.setdefault(int(pid), {})[name] = t
        opt["state"] = state
        ck["optimizer"] = opt
    if "rng" in ck:
        ck["rng"] = [{"python": st["python"], "numpy": st["numpy"], "torch": table[f"rng/{r}/torch"],
                      **({"cuda": [table[f"rng/{r}/cuda/{i}"] for i in range(int(st["cuda_devices"]))]}
                         if st.get("cuda_devices") else {})}
                     for r, st in enumerate(ck["rng"])]
    return ck


# --- RNG states ---------------------------------------------------------------------------------


def rng_state() -> dict[str, Any]:
    """This process's generators, as JSON data (python, numpy) and uint8 tensors (torch, CUDA)."""
    import torch

    version, internal, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)  # type: ignore[misc]
    st: dict[str, Any] = {
        "python": [version, list(internal), gauss],
        "numpy": [kind, [int(k) for k in keys], int(pos), int(has_gauss), float(cached)],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def set_rng_state(st: Mapping[str, Any]) -> None:
    import torch

    version, internal, gauss = st["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, cached = st["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), int(pos), int(has_gauss), float(cached)))
    torch.set_rng_state(st["torch"])
    if "cuda" in st and torch.cuda.is_available():
        try:
            torch.cuda.set_rng_state_all(st["cuda"])
        except (RuntimeError, IndexError):
            pass  # resumed on fewer GPUs: the CUDA streams restart from the seed
