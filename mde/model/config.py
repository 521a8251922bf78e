"""Model configuration: one frozen dataclass that round-trips through checkpoints.

Everything that changes what a model computes lives here, so a checkpoint that stores
``config.to_dict()`` can rebuild the exact network with ``create_from_config``.

``ModelConfig`` is a pydantic dataclass so that the training config (``mde.train.config``) can
embed it as its ``model`` section and validate it with the same typed, strict rules as every
other section; it still behaves as a dataclass (``dataclasses.fields``/``asdict``, frozen).
The strict scalar types (mde.config.types) are every config's.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Annotated, Any

from pydantic import Field, StrictBool, StrictInt, StrictStr
from pydantic.dataclasses import dataclass as pydantic_dataclass

from mde.config.types import STRICT, Number
from mde.model.rates import resolve_rates

__all__ = ["ModelConfig", "Variant", "VARIANTS", "DEFAULT_DROP_PATH_RATE", "DROPOUT_PLACEMENTS", "Number", "STRICT",
           "STEREO_NAME", "stereo_variant"]


@dataclasses.dataclass(frozen=True)
class Variant:
    """Per-size constants of EfficientNet (Tan & Le, Table 2.1 of the thesis).

    ``dropout`` is the Noisy Student head rate for that size; mde applies it in the decoder
    (SPEC §1.6) because timm's ``drop_rate`` only acts on the classifier, which
    ``features_only`` removes.
    """

    key: str  # "b0" … "b7"
    width: float
    depth: float
    dropout: float

    @property
    def timm_name(self) -> str:
        return f"efficientnet_{self.key}"

    @property
    def model_name(self) -> str:
        return f"effnet-{self.key}-wasp"


VARIANTS: dict[str, Variant] = {
    v.model_name: v
    for v in (
        Variant("b0", 1.0, 1.0, 0.2),
        Variant("b1", 1.0, 1.1, 0.2),
        Variant("b2", 1.1, 1.2, 0.3),
        Variant("b3", 1.2, 1.4, 0.3),
        Variant("b4", 1.4, 1.8, 0.4),
        Variant("b5", 1.6, 2.2, 0.4),
        Variant("b6", 1.8, 2.6, 0.5),
        Variant("b7", 2.0, 3.1, 0.5),
    )
}

# The disparity models of the stereo objective (mde.model.stereo): the name pattern lives here,
# without torch, so the training config can tell a stereo model from a depth model.
STEREO_NAME = re.compile(r"^monodepth-effnet-(b[0-7])(-wasp)?$")


def stereo_variant(name: str) -> tuple[Variant, str] | None:
    """``(encoder variant, decoder "monodepth" | "wasp")`` of a stereo model name, else None."""
    m = STEREO_NAME.match(name)
    if m is None:
        return None
    return VARIANTS[f"effnet-{m.group(1)}-wasp"], "wasp" if m.group(2) else "monodepth"


# Noisy Student's stochastic-depth rate; timm spreads it linearly over the blocks.
DEFAULT_DROP_PATH_RATE = 0.2

_ACTIVATIONS = ("elu", "relu")
# Where the decoder's dropout acts (docs/model.md, "Dropout placement"): "wasp" = on the WASP
# output (the default, SPEC §1.6; the stride-32 skip and every finer skip bypass it), "s32" =
# after the stride-32 fusion of the WASP output with its skip (finer skips still bypass it),
# "output" = on the last decoder features before the output convs (nothing bypasses it, like
# Noisy Student's dropout before the classifier).
DROPOUT_PLACEMENTS = ("wasp", "s32", "output")


def _check_rate(value: float | None, field: str) -> None:
    if value is not None and not (0.0 <= value < 1.0):
        raise ValueError(f"{field} must be in [0, 1), got {value!r}")


@pydantic_dataclass(frozen=True, config=STRICT)
class ModelConfig:
    """What to build.

    ``noise`` is the single switch for model noise (dropout in the decoder, after WASP unless
    ``dropout_at`` says otherwise, + stochastic depth in the encoder). ``dropout`` / ``drop_path_rate`` override the per-size defaults and are only
    meaningful with ``noise=True``; passing them with ``noise=False`` is an error rather than
    silently ignored, so a "plain teacher" config cannot carry hidden noise.
    """

    name: StrictStr = "effnet-b7-wasp"
    noise: StrictBool = False
    max_depth: Number = 80.0
    # The descriptions are the notes of the docs' key tables (mde.config.keys).
    dropout: Annotated[Number | None, Field(description="size default")] = None
    drop_path_rate: Annotated[Number | None, Field(description=str(DEFAULT_DROP_PATH_RATE))] = None
    # Lists (JSON/YAML) become tuples, so the frozen config stays hashable.
    wasp_rates: StrictStr | tuple[StrictInt, ...] = "auto"
    activation: StrictStr = "elu"
    # Added after checkpoints were first written: left out of to_dict() at its default.
    dropout_at: StrictStr = "wasp"

    def __post_init__(self) -> None:
        self._check_values()
        if not self.noise and (self.dropout or self.drop_path_rate):
            raise ValueError(
                "dropout/drop_path_rate were given but noise=False; set noise=True to use them"
            )

    def _check_name(self) -> None:
        if self.name not in VARIANTS:
            raise ValueError(f"unknown model {self.name!r}; choose one of {sorted(VARIANTS)}")

    def _check_values(self) -> None:
        self._check_name()
        if not self.max_depth > 0:
            raise ValueError(f"max_depth must be > 0, got {self.max_depth!r}")
        _check_rate(self.dropout, "dropout")
        _check_rate(self.drop_path_rate, "drop_path_rate")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {_ACTIVATIONS}, got {self.activation!r}")
        if self.dropout_at not in DROPOUT_PLACEMENTS:
            raise ValueError(f"dropout_at must be one of {DROPOUT_PLACEMENTS}, got {self.dropout_at!r}")
        resolve_rates(self.wasp_rates)  # validate now, not at the first forward

    @property
    def variant(self) -> Variant:
        return VARIANTS[self.name]

    @property
    def effective_dropout(self) -> float:
        if not self.noise:
            return 0.0
        return self.variant.dropout if self.dropout is None else float(self.dropout)

    @property
    def effective_drop_path_rate(self) -> float:
        if not self.noise:
            return 0.0
        return DEFAULT_DROP_PATH_RATE if self.drop_path_rate is None else float(self.drop_path_rate)

    @property
    def rates(self) -> tuple[int, ...]:
        return resolve_rates(self.wasp_rates)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict. Preset names are stored resolved, so a checkpoint keeps computing the
        same function even if a preset's meaning changes later."""
        d = dataclasses.asdict(self)
        d["wasp_rates"] = list(self.rates)
        if d["dropout_at"] == "wasp":  # older checkpoints and hashes have no such key
            del d["dropout_at"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        return from_known_keys(cls, d)


def from_known_keys(cls: Any, d: dict[str, Any]) -> Any:
    """``cls(**d)``, refusing keys ``cls`` does not have with a message that lists its keys."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys {unknown}; known keys are {sorted(known)}")
    return cls(**d)
