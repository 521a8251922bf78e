"""The ledger of an iterate run: ``run.json`` and the done markers of its steps, typed.

::

    RUN/run.json                 what was asked (config, its hash, data) and each finished step's facts
    RUN/gen<G>/done.json         the training step's marker
    RUN/gen<G>/pseudo/done.json  the pseudo-labelling step's marker
    RUN/gen<G>/metrics.json      the evaluation step's scores, its own marker

A marker holds the hashes of what its step ran on (its inputs) and of what it made (its
outputs); :func:`current` is the one done check: the marker exists, its inputs are the ones the
step would run on now, and its outputs hash as the files on disk do. iterate (mde.loop) and study
(mde.study) both ask it.

Records are written as mde has always written them (:func:`~mde.format.atomic.json_text`, the
fields in the order declared here, values as given), so a run started by an earlier mde resumes.
A file that is not such a record (not JSON, not an object, a field missing or of the wrong type:
edited, or written by something else) is an :class:`~mde.errors.InputError` naming the file and
the field, never read as "not done": redoing the step would overwrite whatever it is.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt, StrictStr, ValidationError, model_validator

from mde.errors import InputError
from mde.format.atomic import write_json_atomic
from mde.format.checkpoint_meta import shown

__all__ = ["RUN_FILE", "DONE", "METRICS", "RunRecord", "TrainDone", "PseudoDone", "EvalDone", "parse_record", "read_record",
           "write_record", "current"]

RUN_FILE = "run.json"
DONE = "done.json"
METRICS = "metrics.json"

Count = Annotated[StrictInt, Field(ge=0, lt=2 ** 53)]
# ints stay ints and floats floats, so a record rewritten is the bytes it was read as
Number = StrictInt | StrictFloat

# other keys are dropped (run.json is rewritten from its fields, as it always was)
_RECORD = ConfigDict(extra="ignore", protected_namespaces=())


class RunRecord(BaseModel):
    """``run.json``: the config a run was started with (a changed one is refused), the data it
    reads, the generations asked for so far, and per finished step its facts (seconds, rows,
    steps, resumed_from)."""

    model_config = _RECORD
    format: Literal["mde-run"]
    version: Annotated[StrictInt, Field(ge=1, le=1)]
    mde_version: StrictStr
    config: dict[str, Any]
    run_hash: StrictStr
    data: StrictStr
    generations: Count
    steps: dict[str, dict[str, Any]]
    created: Number


class TrainDone(BaseModel):
    """``gen<G>/done.json``: inputs ``config_hash``, ``data_fingerprint``; output
    ``checkpoint_sha256``."""

    model_config = _RECORD
    step: Literal["train"]
    generation: Count
    name: StrictStr
    config_hash: StrictStr
    data_fingerprint: StrictStr
    checkpoint_sha256: StrictStr
    steps: Count


class PseudoDone(BaseModel):
    """``gen<G>/pseudo/done.json``: input ``teacher_sha256``; output ``manifest_sha256``."""

    model_config = _RECORD
    step: Literal["pseudo"]
    generation: Count
    teacher: StrictStr
    teacher_sha256: StrictStr | None
    fingerprint: StrictStr
    manifest_sha256: StrictStr


class EvalDone(BaseModel):
    """``gen<G>/metrics.json``: inputs ``checkpoint_sha256``, ``protocols``, ``splits``; the
    scores, one ``EvalResult.to_dict()`` per test GT variant. A file of an earlier mde holds one
    ``result`` and no ``splits``: it reads as the one split that result scored."""

    model_config = _RECORD
    checkpoint_sha256: StrictStr | None
    protocols: list[StrictStr]
    splits: list[StrictStr]
    results: list[dict[str, Any]]

    @model_validator(mode="before")
    @classmethod
    def _one_result(cls, d: Any) -> Any:
        if isinstance(d, dict) and "results" not in d and isinstance(d.get("result"), dict):
            r = d["result"]
            d = {**d, "results": [r], "splits": d.get("splits", [Path(str(r.get("data_dir", ""))).name])}
        return d


R = TypeVar("R", bound=BaseModel)

_HINT: dict[type[BaseModel], str] = {RunRecord: "restore it, or delete it (the steps' done markers keep the finished work)"}
_REDO = "restore it, or delete it to redo the step"


def _bad(path: Path, schema: type[BaseModel], what: str) -> InputError:
    return InputError(f"{path}: {what}; it is no {schema.__name__} mde wrote: {_HINT.get(schema, _REDO)}")


def parse_record(d: Any, schema: type[R], path: str | Path) -> R:
    """``d`` (a loaded JSON value) as a ``schema`` record; InputError naming ``path`` and the field."""
    path = Path(path)
    if not isinstance(d, dict):
        raise _bad(path, schema, f"a JSON {type(d).__name__}, not an object")
    try:
        return schema.model_validate(d)
    except ValidationError as err:
        e = err.errors()[0]
        loc = e["loc"]
        field = ".".join(str(p) for p in loc) or "?"
        if e["type"] == "missing":
            raise _bad(path, schema, f"field '{field}' is missing") from None
        got = d.get(str(loc[0])) if loc else d
        raise _bad(path, schema, f"field '{field}': {e['msg'][:80]} (got {shown(got)})") from None
    except RecursionError:
        raise _bad(path, schema, "it nests too deeply") from None


def read_record(path: str | Path, schema: type[R]) -> R | None:
    """The ``schema`` record at ``path``, or None when there is none (the step has not run)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as e:
        raise InputError(f"{path}: cannot be read ({e.strerror or e})") from None
    try:
        d = json.loads(raw)
    except (ValueError, RecursionError) as e:
        raise _bad(path, schema, f"not JSON ({str(e)[:80]})") from None
    return parse_record(d, schema, path)


def write_record(path: str | Path, record: BaseModel) -> None:
    """``record`` written atomically, its fields in order (those given when it was made)."""
    write_json_atomic(path, record.model_dump(exclude_unset=True))


def current(path: str | Path, schema: type[R], inputs: Mapping[str, Any],
            outputs: Callable[[], Mapping[str, Any] | None]) -> R | None:
    """The marker at ``path`` if its step is done: it holds ``inputs`` (what the step would run
    on now) and ``outputs()`` (the hashes of the step's outputs as they are on disk; None when an
    output is missing or incomplete, called only once the inputs agree). Else None."""
    rec = read_record(path, schema)
    if rec is None or any(getattr(rec, k) != v for k, v in inputs.items()):
        return None
    out = outputs()
    if out is None or any(getattr(rec, k) != v for k, v in out.items()):
        return None
    return rec
