"""The strict scalar types and the dataclass settings every config section shares (training's,
prepare-kitti's, prepare-folder's, evaluate's), in the bottom layer so the lowest config
(prepare's) has them."""

from __future__ import annotations

import argparse
from typing import Annotated, Any

from pydantic import BeforeValidator, ConfigDict, Strict, StrictInt, StrictStr

from mde.argtypes import image_size
from mde.cpus import default_workers

__all__ = ["ImageSize", "Number", "Ratio", "STRICT", "Workers"]


def _yaml_number(value: Any) -> Any:
    # YAML 1.1 (PyYAML) reads 1e-4, without a dot, as a string.
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def _size(value: Any) -> Any:
    """``HxW`` or ``native`` (the flag's and a ``--set``'s spelling) as the stored value."""
    if isinstance(value, str):
        try:
            size = image_size(value)
        except argparse.ArgumentTypeError as e:
            raise ValueError(str(e)) from None
        return None if size is None else list(size)
    return value


def _ratio(value: Any) -> Any:
    # YAML reads an unquoted 1:6 as a base-60 integer (66): say so rather than "expected a string".
    if isinstance(value, int) and not isinstance(value, bool):
        raise ValueError(f"expected a ratio like '1:6', got {value} (quote it: YAML reads an unquoted a:b "
                         "as a base-60 number)")
    return value


def _workers(value: Any) -> Any:
    # null (the default) = the machine's count, resolved once, so --print-config shows what a run uses.
    return default_workers() if value is None else value


# A finite float; ints are accepted (stored as floats), bools and other strings are not. Strict
# ints/bools/strs keep `3.0`, `1` or "yes" from silently becoming an epoch count or a switch.
Number = Annotated[float, Strict(), BeforeValidator(_yaml_number)]
# A stored image size [H, W], or None for the source's own; ``HxW`` and ``native`` are read too.
ImageSize = Annotated[tuple[StrictInt, StrictInt] | None, BeforeValidator(_size)]
# ``a:b`` (labeled : unlabeled), checked where it is parsed (mde.kitti.splits.parse_ratio).
Ratio = Annotated[StrictStr, BeforeValidator(_ratio)]
# Worker threads: an int after validation. Give the field ``Field(default=None,
# validate_default=True)`` so the default (null in the key table) is resolved at construction.
Workers = Annotated[StrictInt, BeforeValidator(_workers)]
# Unknown keys are errors; lists and tuples stay interchangeable (lax containers).
STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)
