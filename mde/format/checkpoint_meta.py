"""The schema of a checkpoint's metadata, checked before anything uses it.

A checkpoint is a file users share and edit, so every JSON value mde reads from one goes through
one of the two strict pydantic schemas here first (the training config's rules: strict scalars, so
``"3"``, ``3.0`` or ``true`` is no count; each error names its field):

- :class:`ModelMeta`: the predictor contract (``mde.predictor``) that evaluate, predict,
  pseudo-label and export read: ``model_config``, ``model``, ``input_size`` (within
  :data:`MAX_INPUT_PIXELS`: a forward pass allocates in proportion, so a header must not decide
  it), ``generation``, ``name``, ``train_data``;
- :class:`ResumeMeta`: what ``mde train --resume`` restores (``mde.train.state``): the counters,
  the epoch's loss sums, the history, the optimiser, scheduler and RNG states, and the identity
  of the run (``config``, ``config_hash``, ``data_fingerprint``, ``complete``).

Other keys pass unchecked (a checkpoint may carry more). Validation only checks: callers keep the
dict they loaded, so a good checkpoint is used exactly as read. A failure is an InputError (exit
2) naming the file and the field, with the offending value cut short (a crafted value may be huge).
"""

from __future__ import annotations

import reprlib
from pathlib import Path
from typing import Annotated, Any, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    StrictBool,
    StrictInt,
    StrictStr,
    ValidationError,
)

from mde.errors import InputError

__all__ = ["MAX_INPUT_PIXELS", "ModelMeta", "ResumeMeta", "RunIdentity", "check_model_meta", "check_resume_meta",
           "check_run_identity"]

# The largest network input a checkpoint may declare: 4096×4096, 8× KITTI's 256×512 in each side
# (a forward pass allocates activations in proportion, so a hostile header must not decide it).
MAX_INPUT_PIXELS = 4096 * 4096
SHOWN = 80  # characters of an offending value a message shows

# Whole numbers a JSON reader keeps exact (doubles): what counts steps, epochs, batches.
Count = Annotated[StrictInt, Field(ge=0, lt=2 ** 53)]
Real = Annotated[float, Strict()]  # ints too, not bools or strings; NaN as the writer stored it


def _input_size(size: tuple[int, int]) -> tuple[int, int]:
    h, w = size
    if h < 32 or w < 32 or h % 32 or w % 32 or h * w > MAX_INPUT_PIXELS:
        raise ValueError("out of range")
    return size


# what each field must be, as the message says it
_WANT = {
    "model_config": "a mapping (the model's config)",
    "model": "a state dict (weight name to tensor)",
    "input_size": f"[H, W], integer multiples of 32 with H·W ≤ {MAX_INPUT_PIXELS} (what a trained model runs at)",
    "generation": "a whole number 0..9999 or null",
    "name": "a string",
    "train_data": "a string",
    "epoch": "a whole number >= 0", "batch": "a whole number >= 0", "step": "a whole number >= 0",
    "epoch_loss": "[loss sum, batches, skipped]: a number and two whole numbers",
    "epoch_terms": "a mapping of term name to number",
    "history": "a list of epoch records",
    "optimizer": "a torch optimiser state (state, param_groups)",
    "scheduler": "a mapping (the optimiser / scheduler state)",
    "rng": "a non-empty list of per-rank RNG states",
    "config": "a mapping (the training config)",
    "config_hash": "a string", "data_fingerprint": "a string",
    "complete": "true or false",
}

# other keys of the checkpoint pass; pydantic's own "model_" names are free for the fields
_OPEN = ConfigDict(extra="allow", protected_namespaces=())


class ModelMeta(BaseModel):
    model_config = _OPEN
    config: dict[str, Any] = Field(alias="model_config")
    weights: dict[str, Any] = Field(alias="model")
    input_size: Annotated[tuple[StrictInt, StrictInt], AfterValidator(_input_size)]
    generation: Annotated[StrictInt, Field(ge=0, lt=10_000)] | None = None
    name: StrictStr | None = None
    train_data: StrictStr | None = None


class OptimizerState(BaseModel):
    model_config = _OPEN
    state: dict[Any, Any]
    param_groups: list[dict[str, Any]]


class RunIdentity(BaseModel):
    """What tells whether a checkpoint belongs to this run (read before its counters: a
    checkpoint of another run may be discarded rather than refused)."""

    model_config = _OPEN
    config: dict[str, Any] = {}
    config_hash: StrictStr | None = None
    data_fingerprint: StrictStr | None = None
    complete: StrictBool | None = None


class ResumeMeta(RunIdentity):
    epoch: Count
    batch: Count
    step: Count
    epoch_loss: tuple[Real, Count, Count]
    epoch_terms: dict[str, Real] = {}
    history: list[dict[str, Any]] = []
    optimizer: OptimizerState
    scheduler: dict[str, Any]
    rng: Annotated[list[dict[str, Any]], Field(min_length=1)]


def shown(value: Any, limit: int = SHOWN) -> str:
    """``repr(value)`` cut to ``limit`` characters, built without the whole repr of a huge or
    deeply nested value."""
    r = reprlib.Repr()
    r.maxlevel, r.maxdict, r.maxlist, r.maxtuple, r.maxset = 2, 4, 4, 4, 4
    r.maxstring, r.maxother, r.maxlong = limit, limit, 30
    text = r.repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _error(err: ValidationError, ck: Any, where: str | Path, label: str) -> InputError:
    e = err.errors()[0]
    loc = e["loc"]
    field = str(loc[0]) if loc else "?"
    name = label.format(field=field)
    want = _WANT.get(field, "valid")
    if e["type"] == "missing" and len(loc) == 1:
        return InputError(f"{where}: {name} is missing; it must be {want}")
    inner = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in loc[1:])
    at = f" (at {field}{inner}: {e['msg'][:SHOWN]})" if inner else ""
    return InputError(f"{where}: {name} must be {want}, got {shown(ck.get(field))}{at}")


T = TypeVar("T", bound=BaseModel)


def _check(schema: type[T], ck: Any, where: str | Path, label: str) -> T:
    if not isinstance(ck, dict):
        raise InputError(f"{where}: checkpoint is a {type(ck).__name__}, expected a dict")
    try:
        return schema.model_validate(ck)
    except ValidationError as e:
        raise _error(e, ck, where, label) from None
    except RecursionError:  # an in-memory value nested past Python's stack (JSON's reader refuses it first)
        raise InputError(f"{where}: checkpoint metadata nests too deeply") from None


def check_model_meta(ck: Any, where: str | Path) -> ModelMeta:
    """``ck`` (a loaded checkpoint dict) checked against the predictor contract; InputError
    naming ``where`` and the first bad field."""
    return _check(ModelMeta, ck, where, "{field}")


def check_run_identity(ck: Any, where: str | Path) -> RunIdentity:
    """``ck``'s run identity checked (see :class:`RunIdentity`); InputError naming the field."""
    return _check(RunIdentity, ck, where, "resume field '{field}'")


def check_resume_meta(ck: Any, where: str | Path) -> ResumeMeta:
    """``ck`` checked as a resume state (see the module doc); InputError naming ``where`` and
    the first bad field."""
    return _check(ResumeMeta, ck, where, "resume field '{field}'")
