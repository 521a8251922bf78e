"""Training configuration: typed dataclasses → canonical JSON → config hash.

A config is a YAML or TOML file (or a preset name) with the sections below, plus ``--set
section.key=value`` overrides. Unknown keys are an error that lists the valid ones, so a typo can
never silently train with a default. Paths are *not* part of a config (they are run arguments),
so the same config trained in two directories hashes, and checkpoints, identically.

    model:  name, noise, max_depth, dropout, drop_path_rate, wasp_rates, activation
    data:   input_size, augment, threads, prefetch, val_split, val_limit, pseudo_weight
    optim:  lr, betas, eps, weight_decay, lr_decay_start, lr_decay_every, lr_decay_factor
    loss:   form, lam, alpha, min_depth
    train:  epochs, batch_size, steps_per_epoch, seed, checkpoint_every, keep_epochs, device,
            amp, channels_last, deterministic, threads, sync_bn, log_every, progress
    pseudo: batch_size, shard_rows, confidence, compression
    iterate: generations, teacher_noise, student_noise, eval_split, eval_protocols, student

The defaults are the thesis schedule (SPEC §1.5): Adam (0.9, 0.999), ε 1e-8, no weight decay,
lr 1e-4 halved every 10 epochs from epoch 30 (0-based), 50 epochs, global batch 4.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, get_type_hints

from mde.errors import ConfigError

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
    "lr_factor",
]


AUGMENT_CHOICES = ("auto", "none", "default", "student")
AMP_CHOICES = ("auto", "bf16", "off")
AUTO_BOOL = ("auto", True, False)


@dataclass
class ModelSection:
    name: str = "effnet-b7-wasp"
    noise: bool = False  # dropout after WASP + stochastic depth (SPEC §1.6)
    max_depth: float = 80.0
    dropout: float | None = None  # None = the Noisy Student rate of the size
    drop_path_rate: float | None = None  # None = 0.2
    wasp_rates: str | list[int] = "auto"
    activation: str = "elu"

    def model_config(self) -> Any:
        """The ``mde.model.ModelConfig`` this section describes (validates it too)."""
        from mde.model import ModelConfig

        d = dataclasses.asdict(self)
        if not self.noise:
            # A plain model carries no noise rates; keep configs that set them for students valid.
            d["dropout"] = None
            d["drop_path_rate"] = None
        return ModelConfig.from_dict(d)


@dataclass
class DataSection:
    input_size: list[int] | None = None  # [H, W]; None = the stored size of the training split
    augment: str = "auto"  # auto = "default" when model.noise (input noise), else "none"
    threads: int | None = None  # loader threads (None = available cores, at most 8)
    prefetch: int = 2
    val_split: str = "val"  # "" = no validation
    val_limit: int | None = 200  # validate on the first N val rows (None = all)
    pseudo_weight: float = 1.0  # sampling weight of the pseudo-labeled source

    def resolved_augment(self, noise: bool) -> str:
        if self.augment == "auto":
            return "default" if noise else "none"
        return self.augment


@dataclass
class OptimSection:
    lr: float = 1e-4
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    eps: float = 1e-8
    weight_decay: float = 0.0
    lr_decay_start: int = 30  # first (0-based) epoch at the reduced rate
    lr_decay_every: int = 10
    lr_decay_factor: float = 0.5


@dataclass
class LossSection:
    form: str = "bts"  # "bts" (α·√(…), BTS code) | "thesis" (eq. 3.4)
    lam: float = 0.85
    alpha: float = 10.0
    min_depth: float = 0.0  # GT > min_depth is valid (BTS uses 1.0 on KITTI)


@dataclass
class TrainSection:
    epochs: int = 50
    batch_size: int = 4  # global: split over DDP ranks
    steps_per_epoch: int | None = None  # cap batches per epoch (smoke runs, demo); None = all
    seed: int = 0
    checkpoint_every: int = 0  # also checkpoint every N steps (0 = per epoch and on SIGTERM only)
    keep_epochs: list[int] = field(default_factory=list)  # keep epoch-NNN.pt after these epochs
    device: str = "auto"  # auto = cuda:LOCAL_RANK if available, else cpu
    amp: str = "auto"  # auto = bf16 autocast on CUDA, off on CPU
    channels_last: str | bool = "auto"  # auto = on CUDA
    deterministic: str | bool = "auto"  # deterministic kernels; auto = on CPU yes, on CUDA no (speed)
    threads: int | None = None  # torch intra-op threads (None = torch default)
    sync_bn: str | bool = "auto"  # auto = SyncBatchNorm under DDP on CUDA
    log_every: int = 10  # steps between scalars.csv rows
    progress: bool = True


@dataclass
class PseudoSection:
    batch_size: int = 8
    shard_rows: int = 512
    confidence: bool = False  # per-pixel flip-consistency confidence column
    compression: str = "zstd"


@dataclass
class IterateSection:
    generations: int = 2
    teacher_noise: bool = True  # the thesis's best run used a noisy teacher (Table 4.12)
    student_noise: bool = True
    eval_split: str = "test"
    eval_protocols: list[str] = field(default_factory=lambda: ["garg", "eigen"])
    student: dict[str, Any] = field(default_factory=dict)  # partial config overlay for students


SECTIONS: dict[str, type] = {
    "model": ModelSection,
    "data": DataSection,
    "optim": OptimSection,
    "loss": LossSection,
    "train": TrainSection,
    "pseudo": PseudoSection,
    "iterate": IterateSection,
}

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


@dataclass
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
        return json.loads(json.dumps(dataclasses.asdict(self)))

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
        def bad(msg: str) -> ConfigError:
            return ConfigError(f"{where}: {msg}")

        try:
            self.model.model_config()
        except (ValueError, TypeError) as e:
            raise bad(f"model: {e}") from None
        d, o, lo, t, p, it = self.data, self.optim, self.loss, self.train, self.pseudo, self.iterate
        if d.input_size is not None:
            if len(d.input_size) != 2 or any(int(s) < 32 or int(s) % 32 for s in d.input_size):
                raise bad(f"data.input_size must be [H, W], multiples of 32, got {d.input_size}")
        if d.augment not in AUGMENT_CHOICES:
            raise bad(f"data.augment must be one of {AUGMENT_CHOICES}, got {d.augment!r}")
        if d.val_limit is not None and d.val_limit < 1:
            raise bad("data.val_limit must be ≥ 1 or null")
        if not d.pseudo_weight > 0:
            raise bad("data.pseudo_weight must be > 0")
        if not (o.lr > 0 and o.eps > 0 and o.weight_decay >= 0):
            raise bad("optim.lr and optim.eps must be > 0, optim.weight_decay ≥ 0")
        if len(o.betas) != 2 or not all(0 <= b < 1 for b in o.betas):
            raise bad(f"optim.betas must be two numbers in [0, 1), got {o.betas}")
        if o.lr_decay_every < 1 or not (0 < o.lr_decay_factor <= 1):
            raise bad("optim.lr_decay_every must be ≥ 1 and optim.lr_decay_factor in (0, 1]")
        if lo.form not in ("bts", "thesis"):
            raise bad(f"loss.form must be 'bts' or 'thesis', got {lo.form!r}")
        if t.epochs < 1 or t.batch_size < 1:
            raise bad("train.epochs and train.batch_size must be ≥ 1")
        if t.steps_per_epoch is not None and t.steps_per_epoch < 1:
            raise bad("train.steps_per_epoch must be ≥ 1 or null")
        if t.checkpoint_every < 0 or t.log_every < 1:
            raise bad("train.checkpoint_every must be ≥ 0 and train.log_every ≥ 1")
        if t.amp not in AMP_CHOICES:
            raise bad(f"train.amp must be one of {AMP_CHOICES}, got {t.amp!r}")
        for k in ("channels_last", "sync_bn", "deterministic"):
            if getattr(t, k) not in AUTO_BOOL:
                raise bad(f"train.{k} must be auto, true or false, got {getattr(t, k)!r}")
        if p.batch_size < 1 or p.shard_rows < 1:
            raise bad("pseudo.batch_size and pseudo.shard_rows must be ≥ 1")
        if p.compression not in ("zstd", "lz4", "none"):
            raise bad(f"pseudo.compression must be zstd, lz4 or none, got {p.compression!r}")
        if it.generations < 0:
            raise bad("iterate.generations must be ≥ 0")
        from mde.eval.crops import PROTOCOLS

        for pr in it.eval_protocols:
            if pr not in PROTOCOLS:
                raise bad(f"iterate.eval_protocols: unknown protocol {pr!r}; choose from {PROTOCOLS}")
        if it.student:
            # Validate the overlay now (a typo in it should fail before the teacher trains).
            student = build(deep_merge(self.to_dict(), it.student), where=f"{where}: iterate.student")
            student.iterate.student = {}
            student.validate(f"{where}: iterate.student")


def lr_factor(epoch: int, start: int = 30, every: int = 10, factor: float = 0.5) -> float:
    """Multiplier of the base lr in 0-based ``epoch``: 1 before ``start``, then × ``factor``
    every ``every`` epochs. The defaults give the thesis's 1e-4·0.5^max(0, ⌊(e−20)/10⌋)."""
    if epoch < start:
        return 1.0
    return factor ** ((epoch - start) // every + 1)


# --------------------------------------------------------------------------------------------
# Building dataclasses from dicts, with errors that list the valid keys.


def _valid_keys(cls: type) -> list[str]:
    return [f.name for f in fields(cls)]


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp`` (a small subset of typing)."""
    import types
    import typing

    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{where}: {value!r} fits none of {' | '.join(_tname(a) for a in args)}")
    if origin is list:
        if isinstance(value, tuple):
            value = list(value)
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        (item,) = args or (Any,)
        return [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return copy.deepcopy(value)
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads 1e-4 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                raise ConfigError(f"{where}: expected a number, got {value!r}") from None
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    raise ConfigError(f"{where}: unsupported type {tp!r}")


def _tname(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _build_section(cls: type, d: Any, where: str) -> Any:
    if d is None:
        d = {}
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: expected a mapping of keys, got {d!r}")
    valid = _valid_keys(cls)
    unknown = [k for k in d if k not in valid]
    if unknown:
        hint = _suggest(unknown[0], valid)
        raise ConfigError(
            f"{where}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}"
            f"{hint}; valid keys are: {', '.join(valid)}"
        )
    hints = get_type_hints(cls)
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in d.items()}
    return cls(**kwargs)


def _suggest(key: str, valid: list[str]) -> str:
    import difflib

    close = difflib.get_close_matches(key, valid, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def build(d: dict[str, Any], *, where: str = "config") -> Config:
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: the top level must be a mapping of sections")
    unknown = [k for k in d if k not in SECTIONS]
    if unknown:
        raise ConfigError(
            f"{where}: unknown section{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}"
            f"{_suggest(unknown[0], list(SECTIONS))}; valid sections are: {', '.join(SECTIONS)}"
        )
    return Config(**{name: _build_section(cls, d.get(name), f"{where}: {name}") for name, cls in SECTIONS.items()})


def deep_merge(base: dict[str, Any], overlay: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in (overlay or {}).items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


# --------------------------------------------------------------------------------------------
# Files, presets and overrides.

# Named configs usable wherever a config file is accepted (``--config tiny``).
PRESETS: dict[str, dict[str, Any]] = {
    # The thesis's main pipeline (Table 4.12, lower half): B7, noisy teacher, 2 noisy students.
    "thesis": {},
    # Table 4.12, upper half: the plain teacher ("without injecting any noise").
    "thesis-plain-teacher": {"iterate": {"teacher_noise": False}},
    # The demo presets: B0 at low resolution, a few hundred CPU steps in all. The schedule keeps
    # the thesis's shape (constant, then halved) compressed into the short run. One torch thread:
    # on a busy 2-core machine two OpenMP threads wait on each other (measured 0.3 s/step with
    # one thread vs 0.7-15 s with two at load 2.5; 0.21 s with two on an idle machine).
    "tiny": {
        "model": {"name": "effnet-b0-wasp"},
        "data": {"input_size": [64, 128], "val_limit": 16, "threads": 1},
        "optim": {"lr": 1e-3, "lr_decay_start": 10, "lr_decay_every": 3},
        "train": {"epochs": 14, "batch_size": 4, "steps_per_epoch": 8, "log_every": 4, "threads": 1},
        "pseudo": {"batch_size": 16, "shard_rows": 64},
        "iterate": {"student": {"train": {"epochs": 12, "steps_per_epoch": 10},
                                "optim": {"lr_decay_start": 8, "lr_decay_every": 3}}},
    },
    "small": {
        "model": {"name": "effnet-b0-wasp"},
        "data": {"input_size": [128, 256], "val_limit": 32},
        "optim": {"lr": 5e-4, "lr_decay_start": 20, "lr_decay_every": 5},
        "train": {"epochs": 30, "batch_size": 4, "steps_per_epoch": 16, "log_every": 8},
        "pseudo": {"batch_size": 16, "shard_rows": 128},
        "iterate": {"student": {"train": {"epochs": 30, "steps_per_epoch": 24}}},
    },
}


def read_config_file(path: str | Path) -> dict[str, Any]:
    """A YAML (``.yaml``/``.yml``) or TOML (``.toml``) file, or a JSON file, as a dict."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(
            f"--config {path}: no such file (or a preset name: {', '.join(PRESETS)})"
        )
    text = p.read_text()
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
            import yaml

            data = yaml.safe_load(text)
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
        v = yaml.safe_load(text)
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
    import yaml

    return yaml.safe_dump(cfg.to_dict(), sort_keys=False)


def default_threads() -> int:
    return min(len(os.sched_getaffinity(0)), 8)
