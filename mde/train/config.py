"""Training configuration: typed sections → canonical JSON → config hash.

A config is a YAML or TOML file (or a preset name) with the sections below, plus ``--set
section.key=value`` overrides. Unknown keys are an error that lists the valid ones, so a typo can
never silently train with a default. Paths are *not* part of a config (they are run arguments),
so the same config trained in two directories hashes, and checkpoints, identically.

    model:  the ``mde.model.ModelConfig`` fields (name, noise, max_depth, dropout, drop_path_rate,
            wasp_rates, activation, dropout_at); a stereo disparity model's name with the stereo
            objective
    data:   input_size, augment, threads, prefetch, val_split, val_limit, pseudo_weight,
            unlabeled_ratio, stereo_splits
    optim:  lr, betas, eps, weight_decay, lr_decay_start, lr_decay_every, lr_decay_factor
    loss:   form, lam, alpha, min_depth, balance, pseudo_weight, pseudo_coverage, pseudo_top,
            confidence, confidence_threshold, confidence_keep, pseudo_drop_top, smoothness_axes,
            photometric_weight, smoothness_weight
    train:  epochs, batch_size, steps_per_epoch, seed, checkpoint_every, keep_epochs, device,
            amp, channels_last, deterministic, threads, sync_bn, log_every, progress, budget,
            objective (supervised | stereo | hybrid)
    pseudo: batch_size, shard_rows, confidence, mc_passes, compression
    iterate: generations, teacher_noise, student_noise, eval_split, eval_protocols, student

The defaults are the thesis schedule (SPEC §1.5): Adam (0.9, 0.999), ε 1e-8, no weight decay,
lr 1e-4 halved every 10 epochs from epoch 30 (0-based), 50 epochs, global batch 4.

The sections are pydantic v2 dataclasses. pydantic rather than OmegaConf because what mde needs
from a config library is validation, not composition: typed fields with strict scalars (``3.0``
is no epoch count, ``1`` no switch), every error with its location (``train.epochs``), unknown
keys refused, frozen sections, a JSON schema for free (``config_schema()``), and plain
dataclasses whose ``asdict`` is the dict that is hashed. OmegaConf's strengths (interpolation,
merging of YAML layers) are what mde does not want in a hashed config, and it coerces
``"3"`` into an int field where mde wants an error. pydantic is not pulled in by torch or timm;
it is declared in the ``train`` extra.

What stays mde's own: canonical JSON and the hash (``OPERATIONAL`` keys left out, newer keys
at their default omitted), the per-generation configs, the cross-field checks
(``Config.validate``), YAML/TOML reading and ``--set`` parsing, here; the presets in
mde.train.presets; the did-you-mean message for unknown keys in mde.train.config_errors.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import re
from dataclasses import field
from pathlib import Path
from typing import Any, Literal

from pydantic import StrictBool, StrictInt, StrictStr, TypeAdapter, ValidationError, field_validator
from pydantic.dataclasses import dataclass

from mde.data.augment import PRESETS as AUGMENT_PRESETS
from mde.errors import ConfigError, InputError
from mde.model.config import STRICT, VARIANTS, ModelConfig, Number, Variant, stereo_variant
from mde.train.presets import PRESETS

__all__ = [
    "ConfigError",
    "ModelSection",
    "DataSection",
    "OptimSection",
    "LossSection",
    "TrainSection",
    "PseudoSection",
    "IterateSection",
    "Config",
    "PRESETS",
    "load_config",
    "parse_overrides",
    "canonical_json",
    "config_hash",
    "config_schema",
    "lr_factor",
]


AUGMENT_CHOICES = ("auto", *AUGMENT_PRESETS)
AutoBool = Literal["auto"] | StrictBool
Compression = Literal["zstd", "lz4", "none"]


@dataclass(frozen=True, config=STRICT)
class ModelSection(ModelConfig):
    """The model's own config, as given: it may carry noise rates while ``noise`` is off (a
    student overlay or ``for_generation`` turns noise on); ``model_config()`` drops them.

    ``name`` may also be a disparity model of the stereo objective (``monodepth-effnet-bN``,
    ``monodepth-effnet-bN-wasp``; ``train.objective = stereo``): the encoder and noise keys mean
    the same there, ``max_depth`` and ``dropout_at`` do not apply and must stay at their defaults.
    """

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
    input_size: list[StrictInt] | None = None  # [H, W]; None = the stored size of the training split
    # auto = "default" when model.noise (input noise), else "none"; or a preset name, or a mapping
    # of the loader's augmentation keys (mde.data.augment), stored canonically for the hash.
    augment: StrictStr | dict[str, Any] = "auto"
    threads: StrictInt | None = None  # loader threads (None = available cores, at most 8)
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
    stereo_splits: list[StrictStr] | None = None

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
    pseudo_weight: Number | Literal["auto"] = "auto"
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
    smoothness_axes: Literal["xy", "x"] = "xy"
    # Loss-based filtering (Depth Anything V2): per pseudo-labelled image, the pseudo_drop_top
    # fraction of its valid pixels with the largest per-pixel loss is left out (GT never).
    pseudo_drop_top: Number = 0.0
    # train.objective = hybrid: SILog + photometric_weight · photometric + smoothness_weight ·
    # smoothness (mde.stereo.photometric; the stereo objective keeps Monodepth's own weights).
    photometric_weight: Number = 1.0
    smoothness_weight: Number = 0.1


@dataclass(frozen=True, config=STRICT)
class TrainSection:
    epochs: StrictInt = 50
    batch_size: StrictInt = 4  # global: split over DDP ranks
    steps_per_epoch: StrictInt | None = None  # cap batches per epoch (smoke runs, demo); None = all
    seed: StrictInt = 0
    checkpoint_every: StrictInt = 0  # also checkpoint every N steps (0 = per epoch and on SIGTERM only)
    keep_epochs: list[StrictInt] = field(default_factory=list)  # keep epoch-NNN.pt after these epochs
    device: StrictStr = "auto"  # auto = cuda:LOCAL_RANK if available, else cpu
    amp: Literal["auto", "bf16", "off"] = "auto"  # auto = bf16 autocast on CUDA, off on CPU
    channels_last: AutoBool = "auto"  # auto = on CUDA
    deterministic: AutoBool = "auto"  # deterministic kernels; auto = on CPU yes, on CUDA no (speed)
    threads: StrictInt | None = None  # torch intra-op threads (None = torch default)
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
    objective: Literal["supervised", "stereo", "hybrid"] = "supervised"


@dataclass(frozen=True, config=STRICT)
class PseudoSection:
    batch_size: StrictInt = 8
    shard_rows: StrictInt = 512
    # The per-pixel confidence column: false (none), true or "flip" (flip consistency),
    # "mc_dropout" (agreement of mc_passes passes with the teacher's dropout on).
    confidence: StrictBool | Literal["flip", "mc_dropout"] = False
    mc_passes: StrictInt = 8
    compression: Compression = "zstd"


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


# Keys that change how a run is executed, not what it computes: left out of the hash, so they
# may differ between a run and its resume.
OPERATIONAL = {
    ("data", "threads"),
    ("data", "prefetch"),
    ("train", "progress"),
    ("train", "log_every"),
    ("train", "checkpoint_every"),
    ("train", "keep_epochs"),
    ("train", "device"),
    ("pseudo", "batch_size"),
}


# Keys added after configs were first hashed: left out of ``to_dict`` (and so of every hash,
# checkpoint and run.json) while they hold their default, so configs that predate them keep
# their hashes and resume.
OMIT_AT_DEFAULT: dict[tuple[str, str], Any] = {
    ("train", "budget"): "epochs",
    ("iterate", "teacher_budget"): "own",
    ("data", "unlabeled_ratio"): 0,
    ("loss", "balance"): "pooled",
    ("loss", "pseudo_coverage"): "full",
    ("loss", "pseudo_top"): 0.0,
    ("model", "dropout_at"): "wasp",
    ("loss", "confidence"): "off",
    ("loss", "confidence_threshold"): 0.5,
    ("loss", "confidence_keep"): 0.8,
    ("pseudo", "mc_passes"): 8,
    ("train", "objective"): "supervised",
    ("loss", "smoothness_axes"): "xy",
    ("loss", "pseudo_drop_top"): 0.0,
    ("loss", "photometric_weight"): 1.0,
    ("loss", "smoothness_weight"): 0.1,
    ("data", "stereo_splits"): None,
}


@dataclass(frozen=True, config=STRICT)
class Config:
    model: ModelSection = field(default_factory=ModelSection)
    data: DataSection = field(default_factory=DataSection)
    optim: OptimSection = field(default_factory=OptimSection)
    loss: LossSection = field(default_factory=LossSection)
    train: TrainSection = field(default_factory=TrainSection)
    pseudo: PseudoSection = field(default_factory=PseudoSection)
    iterate: IterateSection = field(default_factory=IterateSection)

    # -- conversion ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = json.loads(json.dumps(dataclasses.asdict(self)))
        for (sec, key), default in OMIT_AT_DEFAULT.items():
            if d[sec].get(key, default) == default:
                d[sec].pop(key, None)
        # loss.pseudo_weight was 1.0 by default before "auto": where auto means 1 the two are one
        # config (omitted, so older hashes hold); under separate batches auto means r, and both
        # spellings are kept, so no such config hashes like an older weight-1 run.
        if d["loss"]["pseudo_weight"] in ("auto", 1.0) and not self._separate_batches():
            d["loss"].pop("pseudo_weight")
        return d

    def _separate_batches(self) -> bool:
        return self.loss.balance == "source" and self.data.unlabeled_ratio > 0

    def pseudo_weight(self) -> float:
        """loss.pseudo_weight with "auto" resolved: data.unlabeled_ratio r under separate batches
        (Noisy Student weighs the unlabeled loss by r), else 1."""
        w = self.loss.pseudo_weight
        if w == "auto":
            return float(self.data.unlabeled_ratio) if self._separate_batches() else 1.0
        return float(w)

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, where: str = "config") -> Config:
        cfg = build(d, where=where)
        cfg.validate(where)
        return cfg

    def replace(self, overlay: dict[str, Any], *, where: str = "overlay") -> Config:
        return Config.from_dict(deep_merge(self.to_dict(), overlay), where=where)

    # -- hashing ---------------------------------------------------------------------------
    def hashed_dict(self, sections: tuple[str, ...] | None = None) -> dict[str, Any]:
        d = self.to_dict()
        for s, k in OPERATIONAL:
            d[s].pop(k, None)
        if sections is not None:
            d = {s: d[s] for s in sections}
        return d

    def training_dict(self) -> dict[str, Any]:
        """What determines a trained model (the iterate/pseudo sections do not)."""
        return self.hashed_dict(("model", "data", "optim", "loss", "train"))

    def hash(self) -> str:
        return config_hash(self.training_dict())

    # -- derived configs -------------------------------------------------------------------
    def for_generation(self, generation: int) -> Config:
        """Generation 0 = the teacher (``iterate.teacher_noise``); g ≥ 1 = a student: the
        ``iterate.student`` overlay, noise ``iterate.student_noise``, fresh init (SPEC §1.9)."""
        it = self.iterate
        if generation == 0:
            return self.replace({"model": {"noise": it.teacher_noise}}, where="teacher config")
        # A fresh init for every student (not the teacher's weights, and not even its initial
        # draw): the seed moves with the generation unless the overlay sets one.
        overlay = deep_merge({"train": {"seed": self.train.seed + generation}}, it.student)
        overlay = deep_merge(overlay, {"model": {"noise": it.student_noise}})
        return self.replace(overlay, where="iterate.student")

    # -- checks ----------------------------------------------------------------------------
    def validate(self, where: str = "config") -> None:
        """The checks a field's type cannot express (ranges, shapes, choices known at runtime)."""

        def bad(msg: str) -> ConfigError:
            return ConfigError(f"{where}: {msg}")

        d, o, t, p, it = self.data, self.optim, self.train, self.pseudo, self.iterate
        if d.input_size is not None:
            if (len(d.input_size) != 2 or any(int(s) < 32 or int(s) % 32 for s in d.input_size)
                    or d.input_size[0] * d.input_size[1] > 4096 * 4096):
                # the bound is the predictor's MAX_INPUT_PIXELS: what a checkpoint may declare
                raise bad(f"data.input_size must be [H, W], multiples of 32, at most 4096x4096 pixels in all, "
                          f"got {d.input_size}")
        if isinstance(d.augment, str) and d.augment not in AUGMENT_CHOICES:
            raise bad(f"data.augment must be one of {AUGMENT_CHOICES} or a mapping, got {d.augment!r}")
        if d.val_limit is not None and d.val_limit < 1:
            raise bad("data.val_limit must be ≥ 1 or null")
        if not d.pseudo_weight > 0:
            raise bad("data.pseudo_weight must be > 0")
        lo = self.loss
        if d.unlabeled_ratio < 0:
            raise bad("data.unlabeled_ratio must be ≥ 0 (0 = uniform mixing)")
        if d.unlabeled_ratio > 0 and lo.balance != "source":
            raise bad("data.unlabeled_ratio > 0 (separate labeled and pseudo-labelled batches) takes its loss "
                      "per source: set loss.balance = source (L_gt + loss.pseudo_weight · L_pseudo)")
        if lo.pseudo_weight != "auto" and not lo.pseudo_weight >= 0:
            raise bad("loss.pseudo_weight must be ≥ 0 or auto")
        if not 0 <= lo.pseudo_drop_top < 1:
            raise bad(f"loss.pseudo_drop_top must be in [0, 1), got {lo.pseudo_drop_top}")
        if not (lo.photometric_weight >= 0 and lo.smoothness_weight >= 0):
            raise bad("loss.photometric_weight and loss.smoothness_weight must be ≥ 0")
        if not 0 <= lo.pseudo_top < 1 or (lo.pseudo_coverage == "top") != (lo.pseudo_top > 0):
            raise bad("loss.pseudo_top must be in (0, 1) with loss.pseudo_coverage = top, and 0 otherwise")
        if not 0 <= lo.confidence_threshold <= 1:
            raise bad(f"loss.confidence_threshold must be in [0, 1], got {lo.confidence_threshold}")
        if not 0 < lo.confidence_keep <= 1:
            raise bad(f"loss.confidence_keep must be in (0, 1], got {lo.confidence_keep}")
        if p.mc_passes < 2:
            raise bad(f"pseudo.mc_passes must be ≥ 2 (an ensemble), got {p.mc_passes}")
        if not (o.lr > 0 and o.eps > 0 and o.weight_decay >= 0):
            raise bad("optim.lr and optim.eps must be > 0, optim.weight_decay ≥ 0")
        if len(o.betas) != 2 or not all(0 <= b < 1 for b in o.betas):
            raise bad(f"optim.betas must be two numbers in [0, 1), got {o.betas}")
        if o.lr_decay_every < 1 or not (0 < o.lr_decay_factor <= 1):
            raise bad("optim.lr_decay_every must be ≥ 1 and optim.lr_decay_factor in (0, 1]")
        if t.epochs < 1 or t.batch_size < 1:
            raise bad("train.epochs and train.batch_size must be ≥ 1")
        if t.steps_per_epoch is not None and t.steps_per_epoch < 1:
            raise bad("train.steps_per_epoch must be ≥ 1 or null")
        if t.checkpoint_every < 0 or t.log_every < 1:
            raise bad("train.checkpoint_every must be ≥ 0 and train.log_every ≥ 1")
        for key, n in (("data.threads", d.threads), ("train.threads", t.threads)):
            if n is not None and not 1 <= n <= MAX_THREADS:
                raise bad(f"{key} must be 1 … {MAX_THREADS} or null (the default), got {n}")
        if not 0 <= d.prefetch <= 64:
            raise bad(f"data.prefetch must be 0 … 64 batches, got {d.prefetch}")
        if not 0 <= t.seed < 2**32:
            raise bad(f"train.seed must be in [0, 2^32), got {t.seed}")
        if not re.fullmatch(r"auto|cpu|cuda(:\d{1,3})?|mps", t.device):
            raise bad(f"train.device must be auto, cpu, cuda, cuda:N or mps, got {t.device[:40]!r}")
        self._validate_objective(bad)
        if p.batch_size < 1 or p.shard_rows < 1:
            raise bad("pseudo.batch_size and pseudo.shard_rows must be ≥ 1")
        if it.generations < 0:
            raise bad("iterate.generations must be ≥ 0")
        from mde.scoring.crops import PROTOCOLS

        for pr in it.eval_protocols:
            if pr not in PROTOCOLS:
                raise bad(f"iterate.eval_protocols: unknown protocol {pr!r}; choose from {PROTOCOLS}")
        if it.student:
            # Validate the overlay now (a typo in it should fail before the teacher trains).
            student = build(deep_merge(self.to_dict(), it.student), where=f"{where}: iterate.student")
            student = dataclasses.replace(student, iterate=dataclasses.replace(student.iterate, student={}))
            student.validate(f"{where}: iterate.student")
            if student.loss.confidence != "off" and not self.pseudo.confidence:
                raise bad(f"iterate.student: loss.confidence = {student.loss.confidence} reads the pseudo-labels' "
                          "confidence: set pseudo.confidence = flip or mc_dropout")


    def _validate_objective(self, bad: Any) -> None:
        """The model must predict what the objective trains, and a key of another objective's loss
        is an error rather than silently ignored."""
        m, lo, d, obj = self.model, self.loss, self.data, self.train.objective
        hybrid_only = {"loss.photometric_weight": (lo.photometric_weight, 1.0),
                       "loss.smoothness_weight": (lo.smoothness_weight, 0.1),
                       "data.stereo_splits": (d.stereo_splits, None)}
        if obj != "hybrid":
            set_ = [k for k, (v, default) in hybrid_only.items() if v != default]
            if set_:
                raise bad(f"{', '.join(set_)}: options of train.objective = hybrid (got {obj})")
        if obj in ("supervised", "hybrid"):
            if m.is_stereo:
                raise bad(f"model.name {m.name} predicts disparity: set train.objective = stereo, or choose a "
                          "depth model (effnet-bN-wasp)")
            if obj == "supervised" and lo.smoothness_axes != "xy":
                raise bad("loss.smoothness_axes belongs to the stereo losses: it has no meaning with "
                          "train.objective = supervised")
            if obj == "hybrid" and lo.confidence != "off":
                raise bad("loss.confidence: the hybrid objective's stereo pairs carry no confidence maps; "
                          "leave it off (loss.pseudo_drop_top filters pseudo-label pixels by their loss)")
            return
        if not m.is_stereo:
            raise bad(f"train.objective = stereo trains a disparity model: set model.name to monodepth-effnet-bN "
                      f"or monodepth-effnet-bN-wasp (got {m.name}), or use --config modified-monodepth-aspp "
                      "(thesis Table 4.5)")
        supervised = {"loss.balance": (lo.balance, "pooled"), "loss.pseudo_coverage": (lo.pseudo_coverage, "full"),
                      "loss.confidence": (lo.confidence, "off"), "data.unlabeled_ratio": (d.unlabeled_ratio, 0),
                      "loss.pseudo_drop_top": (lo.pseudo_drop_top, 0.0)}
        set_ = [k for k, (v, default) in supervised.items() if v != default]
        if set_:
            raise bad(f"{', '.join(set_)}: supervised-loss options have no meaning with train.objective = stereo")


# Each section's default factory is its class.
SECTIONS: dict[str, Any] = {f.name: f.default_factory for f in dataclasses.fields(Config)}
_CONFIG = TypeAdapter(Config)


def config_schema() -> dict[str, Any]:
    """The JSON schema of a config file (for docs and editors)."""
    return _CONFIG.json_schema()


def lr_factor(epoch: int, start: int = 30, every: int = 10, factor: float = 0.5) -> float:
    """Multiplier of the base lr in 0-based ``epoch``: 1 before ``start``, then × ``factor``
    every ``every`` epochs. The defaults give the thesis's 1e-4·0.5^max(0, ⌊(e−20)/10⌋)."""
    if epoch < start:
        return 1.0
    return factor ** ((epoch - start) // every + 1)


# --------------------------------------------------------------------------------------------
# Building a Config from a dict, with errors that name the key and list the valid ones.


def build(d: dict[str, Any], *, where: str = "config") -> Config:
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: the top level must be a mapping of sections")
    # An empty YAML section (``train:``) reads as None: it means "all defaults".
    d = {k: ({} if v is None else v) for k, v in d.items()}
    try:
        return _CONFIG.validate_python(d)
    except ValidationError as e:
        from mde.train.config_errors import config_error

        raise config_error(e, where, SECTIONS) from None


# Keys that spell the same setting two ways: an overlay that uses one spelling replaces the
# base's other one (an iterate.student `cutmix: true` over a resolved `cutmix_p` is no conflict).
SPELLINGS: dict[str, tuple[str, ...]] = {"cutmix": ("cutmix_p", "cutmix_area")}


def deep_merge(base: dict[str, Any], overlay: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for sugar, flat in SPELLINGS.items():
        if sugar in (overlay or {}):
            for k in flat:
                out.pop(k, None)
        elif any(k in (overlay or {}) for k in flat):
            out.pop(sugar, None)
    for k, v in (overlay or {}).items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


# --------------------------------------------------------------------------------------------
# Files, presets and overrides.

MAX_THREADS = 256  # loader or torch threads: more than any machine mde runs on has cores


# A config is a few kB; these bound what a hostile file can make the parser do.
CONFIG_MAX_BYTES = 1 << 20
YAML_MAX_ALIASES = 64


def _yaml_load(text: str, where: Path | str) -> Any:
    """``yaml.safe_load`` after counting aliases: a billion-laughs file (aliases of aliases)
    is refused before anything is built from it."""
    import yaml

    aliases = 0
    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(event, yaml.AliasEvent):
            aliases += 1
            if aliases > YAML_MAX_ALIASES:
                raise ConfigError(f"{where}: more than {YAML_MAX_ALIASES} YAML aliases (*name); a config needs "
                                  "none, write the values out")
    return yaml.safe_load(text)


def read_config_file(path: str | Path) -> dict[str, Any]:
    """A YAML (``.yaml``/``.yml``) or TOML (``.toml``) file, or a JSON file, as a dict."""
    from mde.errors import MissingInputError

    p = Path(path)
    if not p.exists():
        raise MissingInputError(
            f"--config {path}: no such file (or a preset name: {', '.join(PRESETS)})"
        )
    if not p.is_file():
        raise ConfigError(f"--config {path}: not a regular file")
    if p.stat().st_size > CONFIG_MAX_BYTES:
        raise ConfigError(f"{p}: {p.stat().st_size} bytes; a config file is at most {CONFIG_MAX_BYTES} bytes")
    try:
        text = p.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not UTF-8 text (byte {e.start}: {e.reason})") from None
    try:
        if p.suffix == ".toml":
            import sys

            if sys.version_info >= (3, 11):
                import tomllib
            else:  # the same parser, before it joined the standard library
                import tomli as tomllib

            data = tomllib.loads(text)
        elif p.suffix == ".json":
            data = json.loads(text)
        else:
            data = _yaml_load(text, p)
    except ConfigError:
        raise
    except Exception as e:  # yaml/toml/json each raise their own error types
        raise ConfigError(f"{p}: cannot parse ({type(e).__name__}: {e})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: the top level must be a mapping of sections")
    return data


def parse_value(text: str) -> Any:
    """An override's value: a YAML scalar/list (``3``, ``1e-4``, ``true``, ``null``, ``[64, 128]``)."""
    import yaml

    try:
        v = _yaml_load(text, f"--set value {text[:40]!r}")
    except yaml.YAMLError:
        return text
    # YAML 1.1 reads 1e-4 as a string; accept it as a float.
    if isinstance(v, str):
        try:
            return float(v) if any(c in v for c in ".eE") else v
        except ValueError:
            return v
    return v


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """``["train.epochs=3", "model.noise=true"]`` → a nested overlay dict."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected section.key=value, e.g. train.epochs=3")
        path, value = item.split("=", 1)
        parts = [p for p in path.strip().split(".") if p]
        if len(parts) < 2:
            raise ConfigError(
                f"--set {item!r}: expected section.key=value; sections are: {', '.join(SECTIONS)}"
            )
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item!r}: {p} is set to a value and used as a section")
        node[parts[-1]] = parse_value(value)
    return out


def load_config(
    source: str | Path | dict[str, Any] | None = None,
    overrides: list[str] | dict[str, Any] | None = None,
) -> Config:
    """Defaults ⊕ preset/file/dict ⊕ overrides, validated."""
    where = "config"
    if source is None:
        base: dict[str, Any] = {}
    elif isinstance(source, dict):
        base = copy.deepcopy(source)
    elif str(source) in PRESETS and not Path(source).is_file():
        base = copy.deepcopy(PRESETS[str(source)])
        where = f"preset {source!r}"
    else:
        base = read_config_file(source)
        where = str(source)
    ov = parse_overrides(overrides) if isinstance(overrides, list) else (overrides or {})
    merged = deep_merge(base, ov)
    return Config.from_dict(merged, where=where if not ov else f"{where} + --set")


def canonical_json(obj: Any) -> str:
    """Sorted keys, no whitespace, floats in repr form: equal configs give equal bytes."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def config_hash(obj: Any) -> str:
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


def dump_yaml(cfg: Config) -> str:
    """Every key with its value, defaults included (``to_dict`` leaves keys added later out at
    their default to keep hashes; a user looking for a key must still find it)."""
    import yaml

    return yaml.safe_dump(json.loads(json.dumps(dataclasses.asdict(cfg))), sort_keys=False)
