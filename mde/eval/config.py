"""``mde evaluate``'s config: one section, ``evaluate``, a pydantic dataclass holding every option.
The CLI builds it from ``--config FILE`` ⊕ ``--set evaluate.KEY=VALUE`` ⊕ its flags (each flag
is sugar for one key; mde.eval.cli.evaluate), so the defaults live here only, and the checks
across keys are this class's validators: a config file is held to the same rules as the flags.
The docs' key table is rendered from it (docs/evaluation.md, tools/key_tables.py).

The cross-key checks raise :class:`~mde.errors.InputError` with the flags' own messages (pydantic
passes an mde error through unchanged), so a message and its exit code (2) are those the flags
had; a key's type or choice error is a ConfigError naming the key.
"""

from __future__ import annotations

from dataclasses import field
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, StrictBool, StrictInt, StrictStr, field_validator, model_validator
from pydantic.dataclasses import dataclass

from mde.config.types import STRICT, Number
from mde.errors import InputError
from mde.scoring.crops import PROTOCOLS

__all__ = ["EvaluateConfig", "Source", "SECTION"]

SECTION = "evaluate"


@dataclass(frozen=True, config=STRICT)
class Source:
    """One table row's model: a checkpoint or a predictions file (exactly one)."""

    checkpoint: StrictStr | None = None
    predictions: StrictStr | None = None

    @model_validator(mode="after")
    def _one(self) -> Source:
        if (self.checkpoint is None) == (self.predictions is None):
            raise InputError("each evaluate.sources entry names one of checkpoint: PATH or predictions: PATH")
        return self

    @property
    def kind(self) -> str:
        return "checkpoint" if self.checkpoint is not None else "predictions"

    @property
    def value(self) -> str:
        return self.checkpoint if self.checkpoint is not None else self.predictions  # type: ignore[return-value]


def _crops(v: list[str]) -> list[str]:
    from mde.scoring.score import expand_protocols

    expand_protocols(v)  # its ValueError names the unknown one; pydantic reports it at the key
    return v


@dataclass(frozen=True, config=STRICT)
class EvaluateConfig:
    # The descriptions are the notes of the key table (docs/evaluation.md); each names its flag.
    sources: Annotated[list[Source], Field(description=(
        "`--checkpoint CKPT`, `--predictions PATH` in command-line order: entries `{checkpoint: PATH}` or "
        "`{predictions: PATH}`, one table row each"))] = field(default_factory=list)
    names: Annotated[list[StrictStr], Field(description="`--name`: the N-th source's row label")] = field(
        default_factory=list)
    train_data: Annotated[list[StrictStr], Field(description="`--train-data`: the N-th source's train data column")] = (
        field(default_factory=list))
    data: Annotated[Path | None, Field(description="`--data DIR`: the prepared dataset")] = None
    split: Annotated[StrictStr, Field(description="`--split`; its <split>-annotated copy is scored too")] = "test"
    gt: Annotated[Literal["all", "raw", "annotated"], Field(description="`--gt`")] = "all"
    protocols: Annotated[list[StrictStr], Field(min_length=1, description=(
        f"`--protocol`: {', '.join(PROTOCOLS)} or all"))] = field(default_factory=lambda: ["garg"])
    median_scaling: Annotated[StrictBool, Field(description="`--median-scaling`")] = False
    flip: Annotated[StrictBool, Field(description="`--flip`: checkpoints only")] = False
    max_depth: Annotated[Number, Field(description="`--max-depth`")] = 80.0
    min_depth: Annotated[Number, Field(description="`--min-depth`")] = 1e-3
    micro: Annotated[StrictBool, Field(description="`--micro`: also the micro average")] = False
    limit: Annotated[StrictInt | None, Field(description="`--limit N`: the first N frames with GT")] = None
    stereo2015: Annotated[Path | None, Field(description="`--stereo2015 DIR`: KITTI 2015's training folder")] = None
    stereo_protocols: Annotated[list[StrictStr], Field(min_length=1, description=(
        "`--stereo-protocol`: monodepth, noc, occ or all"))] = field(default_factory=lambda: ["monodepth"])
    focal: Annotated[Number | None, Field(description="`--focal F`")] = None
    baseline: Annotated[Number | None, Field(description="`--baseline B`")] = None
    stereo_calib: Annotated[Path | None, Field(description="`--stereo-calib PATH`")] = None
    stereo_crops: Annotated[list[StrictStr], Field(min_length=1, description="`--stereo-crop`: for noc and occ")] = (
        field(default_factory=lambda: ["none"]))
    disparity_predictions: Annotated[StrictBool, Field(description="`--disparity-predictions`")] = False
    table45: Annotated[StrictBool, Field(description="`--table45`")] = False
    json: Annotated[Path | None, Field(description="`--json PATH`")] = None
    csv: Annotated[Path | None, Field(description="`--csv PATH`; - = stdout")] = None
    markdown: Annotated[Path | None, Field(description="`--markdown PATH`")] = None
    per_image: Annotated[StrictBool, Field(description="`--per-image`: in the JSON")] = False
    plot_metrics: Annotated[Path | None, Field(description="`--plot-metrics PNG`")] = None
    quiet: Annotated[StrictBool, Field(description="`--quiet`: nothing on stdout")] = False
    progress: Annotated[StrictBool, Field(description="`--progress`")] = False
    device: Annotated[StrictStr, Field(description="`--device`: for checkpoints")] = "cpu"
    batch_size: Annotated[StrictInt, Field(description="`--batch-size`: frames per forward pass")] = 4

    _check_protocols = field_validator("protocols", "stereo_crops")(_crops)

    @field_validator("stereo_protocols")
    @classmethod
    def _stereo(cls, v: list[str]) -> list[str]:
        from mde.eval.stereo2015 import STEREO_PROTOCOLS

        for name in v:
            if name in PROTOCOLS:
                raise ValueError(f"{name!r} is a crop; crops of the stereo frames are --stereo-crop "
                                 f"(evaluate.stereo_crops; the stereo protocols are {', '.join(STEREO_PROTOCOLS)}, all)")
            if name not in STEREO_PROTOCOLS + ("all",):
                raise ValueError(f"choose from {', '.join(STEREO_PROTOCOLS)}, all; got {name!r}")
        return v

    # -- the checks across keys (the flags' messages) ----------------------------------------
    @model_validator(mode="after")
    def _across(self) -> EvaluateConfig:
        if not self.sources:
            raise InputError("give at least one --checkpoint or --predictions")
        if self.data is None and self.stereo2015 is None:
            raise InputError("give --data DIR (prepared test split) and/or --stereo2015 DIR")
        if len(self.names) > len(self.sources) or len(self.train_data) > len(self.sources):
            raise InputError("more --name/--train-data than --checkpoint/--predictions")
        if not self.max_depth > self.min_depth > 0:
            raise InputError(f"need 0 < --min-depth < --max-depth, got {self.min_depth}, {self.max_depth}")
        calib_given = self.focal is not None or self.baseline is not None or self.stereo_calib is not None
        if self.stereo2015 is not None and calib_given and not set(self.expanded_stereo_protocols()) & {"noc", "occ"}:
            raise InputError("--focal/--baseline/--stereo-calib apply to --stereo-protocol noc/occ; the "
                             "monodepth protocol fixes F by image width and B = 0.54 m")
        if self.stereo2015 is None and (self.disparity_predictions or self.table45 or self.stereo_crops != ["none"]):
            raise InputError("--disparity-predictions, --table45 and --stereo-crop need --stereo2015")
        if self.disparity_predictions and self.data is not None:
            raise InputError("--disparity-predictions: the Eigen split (--data) scores depth only")
        if self.table45 and "monodepth" not in self.expanded_stereo_protocols():
            raise InputError("--table45 shows the monodepth protocol; add --stereo-protocol monodepth")
        if self.flip:
            first = next((s.predictions for s in self.sources if s.predictions is not None), None)
            if first is not None:
                raise InputError(f"{first}: --flip applies to checkpoints, not to --predictions")
        return self

    # -- what the run reads --------------------------------------------------------------------
    def expanded_protocols(self) -> tuple[str, ...]:
        from mde.scoring.score import expand_protocols

        return expand_protocols(self.protocols)

    def expanded_stereo_protocols(self) -> tuple[str, ...]:
        from mde.eval.stereo2015 import expand_stereo_protocols

        return expand_stereo_protocols(self.stereo_protocols)

    def expanded_stereo_crops(self) -> tuple[str, ...]:
        from mde.scoring.score import expand_protocols

        return expand_protocols(self.stereo_crops)

    @property
    def averaging(self) -> tuple[str, ...]:
        return ("macro", "micro") if self.micro else ("macro",)
