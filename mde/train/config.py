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
``"3"`` into an int field where mde wants an error. pydantic (like pyyaml) is a base dependency:
every command builds its config with it (mde.config), prepare-kitti too.

What stays mde's own, in modules named for each part: the sections (mde.train.config_sections),
canonical JSON and the hash (mde.train.config_hashing: ``OPERATIONAL`` keys left out, newer keys
at their default omitted), the cross-field checks (mde.train.config_checks), the two-way
spellings of a merge (mde.train.config_merge); the presets in mde.train.presets. What every
command's config shares is mde.config's: reading files and ``--set`` values (mde.config.files,
mde.config.overlay) and the did-you-mean message for unknown keys (mde.config.errors). This
module holds the whole config, the per-generation configs and loading, and re-exports the
parts' public names.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import field
from pathlib import Path
from typing import Any

from pydantic import TypeAdapter, ValidationError
from pydantic.dataclasses import dataclass

from mde.config.files import CONFIG_MAX_BYTES, YAML_MAX_ALIASES, parse_value
from mde.config.files import read_config_file as _read_config_file
from mde.config.overlay import parse_overrides as _parse_overrides
from mde.errors import ConfigError
from mde.model.config import STRICT
from mde.train.config_checks import MAX_THREADS, check_config
from mde.train.config_hashing import OMIT_AT_DEFAULT, OPERATIONAL, canonical_json, config_hash
from mde.train.config_merge import SPELLINGS, deep_merge
from mde.train.config_sections import (
    AUGMENT_CHOICES,
    DataSection,
    IterateSection,
    LossSection,
    ModelSection,
    OptimSection,
    PseudoSection,
    TrainSection,
)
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
    "ResolvedConfig",
    "PRESETS",
    "load_config",
    "parse_overrides",
    "canonical_json",
    "config_hash",
    "config_schema",
    "lr_factor",
    # the parts', re-exported: importers keep their paths
    "AUGMENT_CHOICES",
    "CONFIG_MAX_BYTES",
    "MAX_THREADS",
    "OMIT_AT_DEFAULT",
    "OPERATIONAL",
    "SPELLINGS",
    "YAML_MAX_ALIASES",
    "deep_merge",
    "dump_yaml",
    "parse_value",
    "read_config_file",
]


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

    def resolved(self) -> ResolvedConfig:
        """Everything a run derives from its config, made once, so that the steps that follow
        (iterate's plan, the trainer) read fields instead of calling back into the config."""
        training = self.training_dict()
        return ResolvedConfig(config=self, as_dict=self.to_dict(), hashed=self.hashed_dict(), training=training,
                              hash=config_hash(training), pseudo_weight=self.pseudo_weight())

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
        """The checks a field's type cannot express (mde.train.config_checks), and those of the
        iterate.student overlay."""
        check_config(self, where)
        it = self.iterate
        if it.student:
            # Validate the overlay now (a typo in it should fail before the teacher trains).
            student = build(deep_merge(self.to_dict(), it.student), where=f"{where}: iterate.student")
            student = dataclasses.replace(student, iterate=dataclasses.replace(student.iterate, student={}))
            student.validate(f"{where}: iterate.student")
            if student.loss.confidence != "off" and not self.pseudo.confidence:
                raise ConfigError(f"{where}: iterate.student: loss.confidence = {student.loss.confidence} reads the "
                                  "pseudo-labels' confidence: set pseudo.confidence = flip or mc_dropout")


@dataclasses.dataclass(frozen=True)
class ResolvedConfig:
    """A config with what is derived from it (``Config.resolved``). The dicts are shared by every
    reader: never mutate them."""

    config: Config
    as_dict: dict[str, Any]  # Config.to_dict: run.json's and config.json's record
    hashed: dict[str, Any]  # Config.hashed_dict
    training: dict[str, Any]  # Config.training_dict: what determines a trained model
    hash: str  # Config.hash: the training dict's hash
    pseudo_weight: float  # Config.pseudo_weight: loss.pseudo_weight with "auto" resolved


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
        from mde.config.errors import config_error

        raise config_error(e, where, SECTIONS) from None


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """``["train.epochs=3", "model.noise=true"]`` → a nested overlay dict."""
    return _parse_overrides(items, SECTIONS)


def read_config_file(path: str | Path) -> dict[str, Any]:
    """A config file as a dict (mde.config.files); a missing one's message names the presets."""
    return _read_config_file(path, list(PRESETS))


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


def dump_yaml(cfg: Config) -> str:
    """Every key with its value, defaults included (``to_dict`` leaves keys added later out at
    their default to keep hashes; a user looking for a key must still find it)."""
    import yaml

    return yaml.safe_dump(json.loads(json.dumps(dataclasses.asdict(cfg))), sort_keys=False)
