"""The strict scalar types and the dataclass settings every config section shares (training's,
prepare-kitti's, evaluate's), in the bottom layer so the lowest config (prepare's) has them."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BeforeValidator, ConfigDict, Strict

__all__ = ["Number", "STRICT"]


def _yaml_number(value: Any) -> Any:
    # YAML 1.1 (PyYAML) reads 1e-4, without a dot, as a string.
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


# A finite float; ints are accepted (stored as floats), bools and other strings are not. Strict
# ints/bools/strs keep `3.0`, `1` or "yes" from silently becoming an epoch count or a switch.
Number = Annotated[float, Strict(), BeforeValidator(_yaml_number)]
# Unknown keys are errors; lists and tuples stay interchangeable (lax containers).
STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)
