"""The sections of a training config, as pydantic dataclasses: the keys, their types and
defaults. What a key *means* across sections (ranges, objectives) is checked in
mde.train.config_checks; the whole config is mde.train.config.Config."""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import field
from typing import Annotated, Any, Literal

from pydantic import Field, StrictBool, StrictInt, StrictStr, field_validator
from pydantic.dataclasses import dataclass

from mde.data.augment import PRESETS as AUGMENT_PRESETS
from mde.errors import InputError
from mde.model.config import STRICT, VARIANTS, ModelConfig, Number, Variant, stereo_variant

__all__ = ["AUGMENT_CHOICES", "ModelSection", "DataSection", "OptimSection", "LossSection", "TrainSection",
           "PseudoSection", "IterateSection"]


AUGMENT_CHOICES = ("auto", *AUGMENT_PRESETS)
AutoBool = Literal["auto"] | StrictBool
Compression = Literal["zstd", "lz4", "none"]

# A key's ``Field(description=...)`` is its note in the docs' key table (docs/training.md, rendered
# by mde.config.keys): what a reader of the table needs, in a few words; the comments say why.


@dataclass(frozen=True, config=STRICT)
class ModelSection(ModelConfig):
    """The model's own config, as given: it may carry noise rates while ``noise`` is off (a
    student overlay or ``for_generation`` turns noise on); ``model_config()`` drops them.

    ``name`` may also be a disparity model of the stereo objective (``monodepth-effnet-bN``,
    ``monodepth-effnet-bN-wasp``; ``train.objective = stereo``): the encoder and noise keys mean
    the same there, ``max_depth`` and ``dropout_at`` do not apply and must stay at their defaults.
    """

    # Redeclared for its note only (a field keeps its place when a subclass redeclares it).
    name: Annotated[StrictStr, Field(description="or, with `train.objective` stereo, `monodepth-effnet-bN[-wasp]`")] = (
        "effnet-b7-wasp")

    def __post_init__(self) -> None:
        self._check_values()

    def _check_name(self) -> None:
        if not self.is_stereo:
            if self.name not in VARIANTS:
                raise ValueError(f"unknown model {self.name!r}; choose a depth model {sorted(VARIANTS)} or, "
                                 "with train.objective = stereo, monodepth-effnet-b0 … b7 (optionally -wasp)")
            return
        if self.max_depth != 80.0 or self.dropout_at != "wasp":
            raise ValueError(f"{self.name} predicts disparity: model.max_depth and model.dropout_at do not apply "
                             "(leave them at 80.0 and wasp)")

    @property
    def is_stereo(self) -> bool:
        """A disparity model of the stereo objective."""
        return stereo_variant(self.name) is not None

    @property
    def variant(self) -> Variant:
        parsed = stereo_variant(self.name)
        return VARIANTS[self.name] if parsed is None else parsed[0]

    def model_config(self) -> Any:  # ModelConfig | mde.model.stereo.StereoModelConfig
        """The ``mde.model`` config this section describes (a ``StereoModelConfig`` for a
        disparity model; imported then, as it needs torch)."""
        d = dataclasses.asdict(self)
        if not self.noise:
            # A plain model carries no noise rates; keep configs that set them for students valid.
            d["dropout"] = None
            d["drop_path_rate"] = None
        if self.is_stereo:
            from mde.model.stereo import StereoModelConfig

            del d["max_depth"], d["dropout_at"]
            return StereoModelConfig(**d)
        return ModelConfig(**d)


@dataclass(frozen=True, config=STRICT)
class DataSection:
    # [H, W]; None = the stored size of the training split
    input_size: Annotated[list[StrictInt] | None, Field(description="= the stored size")] = None
    # auto = "default" when model.noise (input noise), else "none"; or a preset name, or a mapping
    # of the loader's augmentation keys (mde.data.augment), stored canonically for the hash.
    augment: Annotated[StrictStr | dict[str, Any], Field(description=(
        "default when `model.noise`, else none; monodepth with the stereo and hybrid objectives; or a preset name, "
        "or a mapping"))] = "auto"
    # loader threads
    threads: Annotated[StrictInt | None, Field(description="= the available cores, at most 8")] = None
    prefetch: StrictInt = 2
    val_split: StrictStr = "val"  # "" = no validation
    val_limit: StrictInt | None = 200  # validate on the first N val rows (None = all)
    pseudo_weight: Number = 1.0  # sampling weight of the pseudo-labeled source
    # Batch composition of a student (issue 13): 0 = uniform draws from labeled ∪ pseudo-labelled
    # (the thesis); r ≥ 1 = every step a labeled batch of train.batch_size and a pseudo-labelled
    # batch r times as large (Noisy Student), loss L_gt + loss.pseudo_weight · L_pseudo.
    unlabeled_ratio: StrictInt = 0
    # train.objective = hybrid: splits of the dataset added as sources without depth, so their
    # frames add only the stereo terms (a teacher's unlabeled frames). None = ["unlabeled"]
    # where it is prepared; a split that is already a source (a student's pseudo-labelled
    # unlabeled split) is not added twice.
    stereo_splits: Annotated[list[StrictStr] | None, Field(description="hybrid only: = [unlabeled] where prepared")] = (
        None)

    @field_validator("augment")
    @classmethod
    def _canonical_augment(cls, v: str | dict[str, Any]) -> str | dict[str, Any]:
        if isinstance(v, str):
            return v  # names are checked in Config.validate
        from mde.data.augment import canonical

        try:
            return canonical(v)
        except InputError as e:  # the loader's parser; pydantic reports ValueErrors with the location
            raise ValueError(str(e)) from None

    def resolved_augment(self, noise: bool, objective: str = "supervised") -> str | dict[str, Any]:
        if self.augment == "auto":
            if objective in ("stereo", "hybrid"):  # pairs: flip-swap and Monodepth's colour block
                return "monodepth"
            return "default" if noise else "none"
        return self.augment


@dataclass(frozen=True, config=STRICT)
class OptimSection:
    lr: Number = 1e-4
    betas: list[Number] = field(default_factory=lambda: [0.9, 0.999])
    eps: Number = 1e-8
    weight_decay: Number = 0.0
    lr_decay_start: StrictInt = 30  # first (0-based) epoch at the reduced rate
    lr_decay_every: StrictInt = 10
    lr_decay_factor: Number = 0.5


@dataclass(frozen=True, config=STRICT)
class LossSection:
    form: Literal["bts", "thesis"] = "bts"  # "bts" (α·√(…), BTS code) | "thesis" (eq. 3.4)
    lam: Number = 0.85
    alpha: Number = 10.0
    min_depth: Number = 0.0  # GT > min_depth is valid (BTS uses 1.0 on KITTI)
    # GT vs pseudo-labelled pixels in the loss (mde.train.objective; issue 13). The defaults are
    # the thesis: one SILog pooled over the batch, every pseudo-label pixel counted.
    balance: Literal["pooled", "image", "source"] = "pooled"
    # Weight of pseudo-labelled images (image) or of L_pseudo (source). "auto" = data.unlabeled_ratio
    # under balance = source with separate batches (Noisy Student: L_lab + r·L_unl), else 1.
    pseudo_weight: Annotated[Number | Literal["auto"], Field(
        description="= `data.unlabeled_ratio` under separate batches, else 1")] = "auto"
    pseudo_coverage: Literal["full", "gt_rows", "top"] = "full"
    pseudo_top: Number = 0.0  # coverage "top": fraction of rows left out of pseudo-labels
    # What a pseudo-label's stored confidence does (issue 13 item 1; needs pseudo.confidence):
    # "off" (thesis), "threshold" (drop pixels below confidence_threshold), "keep" (keep the
    # confidence_keep most confident valid pixels of each image), "weight" (weight each pixel).
    confidence: Literal["off", "threshold", "keep", "weight"] = "off"
    confidence_threshold: Number = 0.5
    confidence_keep: Number = 0.8
    # The stereo objective's edge-aware smoothness: "xy" = Monodepth's paper (both gradients),
    # "x" = Monodepth's released code, which only ever used the x term (mde.stereo.loss).
    smoothness_axes: Annotated[Literal["xy", "x"], Field(description="stereo and hybrid objectives")] = "xy"
    # Loss-based filtering (Depth Anything V2): per pseudo-labelled image, the pseudo_drop_top
    # fraction of its valid pixels with the largest per-pixel loss is left out (GT never).
    pseudo_drop_top: Number = 0.0
    # train.objective = hybrid: SILog + photometric_weight · photometric + smoothness_weight ·
    # smoothness (mde.stereo.photometric; the stereo objective keeps Monodepth's own weights).
    # 20 makes the two terms of one size (SILog ≈ 1.2-2, photometric ≈ 0.07 per pixel); at 1
    # the photometric term was 4 % of the loss and the top of the frame stayed unlearned
    # (docs/results/cpu-hybrid.md: the weight probe and the 5-seed study).
    photometric_weight: Number = 20.0
    smoothness_weight: Number = 0.1
    # Scales of the hybrid photometric term: 1 = the full size only; n = also the images and the
    # depth's disparity area-downsampled by 2, 4, … 2^(n−1), the appearance averaged over scales
    # (a wider capture range where a pixel's disparity is a pixel or less; the head has one output).
    photometric_scales: Annotated[StrictInt, Field(description="hybrid only")] = 1


@dataclass(frozen=True, config=STRICT)
class TrainSection:
    epochs: StrictInt = 50
    batch_size: Annotated[StrictInt, Field(description="global")] = 4  # split over DDP ranks
    steps_per_epoch: StrictInt | None = None  # cap batches per epoch (smoke runs, demo); None = all
    seed: StrictInt = 0
    checkpoint_every: StrictInt = 0  # also checkpoint every N steps (0 = per epoch and on SIGTERM only)
    keep_epochs: list[StrictInt] = field(default_factory=list)  # keep epoch-NNN.pt after these epochs
    device: StrictStr = "auto"  # auto = cuda:LOCAL_RANK if available, else cpu
    amp: Literal["auto", "bf16", "off"] = "auto"  # auto = bf16 autocast on CUDA, off on CPU
    channels_last: AutoBool = "auto"  # auto = on CUDA
    deterministic: AutoBool = "auto"  # deterministic kernels; auto = on CPU yes, on CUDA no (speed)
    threads: Annotated[StrictInt | None, Field(description="torch's intra-op threads; null = torch's default")] = None
    sync_bn: AutoBool = "auto"  # auto = SyncBatchNorm under DDP on CUDA
    log_every: StrictInt = 10  # steps between scalars.csv rows
    progress: StrictBool = True
    # The budget rule across generations (issue 12): "epochs" = every model trains train.epochs
    # over its own training set (the thesis: a student over 7× the frames takes ~7× the steps);
    # "steps" = every student takes the teacher's number of steps.
    budget: Literal["epochs", "steps"] = "epochs"
    # What the model learns from (issue 14): "supervised" = depth GT / pseudo-labels with the
    # SILog loss (the thesis's pipeline); "stereo" = Monodepth's self-supervision from stereo
    # pairs (mde.stereo.stereo_loss; a monodepth-effnet-* model; no depth is read).
    # "hybrid" = a depth model on SILog plus the stereo photometric terms of its depth (issue 21).
    objective: Annotated[Literal["supervised", "stereo", "hybrid"], Field(description="or stereo, hybrid")] = (
        "supervised")


@dataclass(frozen=True, config=STRICT)
class PseudoSection:
    batch_size: StrictInt = 8
    shard_rows: StrictInt = 512
    # The per-pixel confidence column: false (none), true or "flip" (flip consistency),
    # "mc_dropout" (agreement of mc_passes passes with the teacher's dropout on).
    confidence: Annotated[StrictBool | Literal["flip", "mc_dropout"], Field(description="true = flip, or mc_dropout")] = (
        False)
    mc_passes: StrictInt = 8
    compression: Compression = "zstd"
    # Labels are stored at 1/256 m, finer than bf16 resolves at depth: off unless asked for.
    bf16: Annotated[StrictBool, Field(description="bf16 autocast on CUDA; labels coarser than 1/256 m")] = False


@dataclass(frozen=True, config=STRICT)
class IterateSection:
    generations: StrictInt = 2
    teacher_noise: StrictBool = True  # the thesis's best run used a noisy teacher (Table 4.12)
    student_noise: StrictBool = True
    eval_split: StrictStr = "test"
    eval_protocols: list[StrictStr] = field(default_factory=lambda: ["garg", "eigen"])
    student: dict[str, Any] = field(default_factory=dict)  # partial config overlay for students
    # "student": the teacher trains as many steps as generation 1's student takes, on the labeled
    # frames only (the equal-budget control); its epochs and lr schedule stretch by the same factor.
    teacher_budget: Literal["own", "student"] = "own"

    @field_validator("student")
    @classmethod
    def _own_copy(cls, v: dict[str, Any]) -> dict[str, Any]:
        return copy.deepcopy(v)  # the overlay is nested: share nothing with the caller's dict
