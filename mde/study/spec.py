"""What a study is: a base config, named variants (each an ``iterate`` configuration), seeds,
where the data comes from, and the paired comparisons to report.

A study file (YAML, TOML or JSON) or a preset name::

    base: cpu-study            # a config preset or file, or a mapping (the base of every variant)
    set: {train: {threads: 1}} # overlay on the base (optional)
    generations: 2             # default student generations of a variant
    data:                      # either a prepared dataset ...
      path: /data/kitti-prepared
    # ... or a synthetic world the study builds once (shared by every run):
    #  world: {drives: 25, frames: 10, labeled_drives: 3, val_drives: 1, image_size: [64, 128], seed: 0,
    #          sides: [l]}
    variants:
      plain: {generations: 0, set: {iterate: {teacher_noise: false}}}
      noisy: {}
      equal-budget: {generations: 0, set: {iterate: {teacher_budget: student}}}
    rows: {plain/gen0: Teacher, noisy/gen0: Noisy-Teacher}      # optional display names
    comparisons:                                                   # optional; derived if absent
      - {a: noisy/gen1, b: noisy/gen0, label: Student-1 − Noisy-Teacher}

A model is named ``VARIANT/genG``. Without ``comparisons`` the study reports the thesis's
questions for the variants it has: Noisy-Teacher − Teacher, Student-g − its teacher, Student-1
− the equal-budget teacher of the same noise, Student-2 − Student-1.

The file's keys are the pydantic models below (``StudyFile`` and its parts; docs/study.md's key
table is rendered from them), so a typo or a wrong type is a ConfigError naming where it is; the
runner reads the :class:`StudySpec` built from them. The presets are mde.study.presets.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, StrictInt, StrictStr, TypeAdapter, ValidationError, field_validator
from pydantic.dataclasses import dataclass as pydantic_dataclass

from mde.config.errors import expected, short_repr
from mde.config.types import STRICT
from mde.errors import ConfigError
from mde.study.presets import STUDY_PRESETS
from mde.train.config import Config, load_config, read_config_file

__all__ = ["StudySpec", "StudyFile", "Variant", "Comparison", "WorldSpec", "STUDY_PRESETS", "load_study", "dump_study"]


# -- the file's schema: what a study file may hold, validated by pydantic ----------------------
# The descriptions are the notes of docs/study.md's key table (mde.config.keys, tools/key_tables.py).


@pydantic_dataclass(frozen=True, config=STRICT)
class WorldSpec:
    """A synthetic world laid out as the thesis's data: labeled : unlabeled = 1 : 6 by frames,
    unlabeled frames from drives the labeled set does not contain, val and test drives seen by
    neither (see mde.loop.demo.make_dataset)."""

    drives: StrictInt
    frames: StrictInt
    labeled_drives: StrictInt
    image_size: tuple[StrictInt, StrictInt]
    val_drives: StrictInt = 1
    seed: Annotated[StrictInt, Field(description="of the world and its partition")] = 0
    sides: Annotated[tuple[Literal["l", "r"], ...], Field(description="the train splits' cameras")] = ("l", "r")
    # "drive": labeled, val and unlabeled frames from different drives; "frame": the thesis's
    # layout (prepare-kitti's default), a seeded 1 : 1 : 6 partition of the train drives' frames
    partition: Annotated[Literal["drive", "frame"], Field(description="or frame: the thesis's layout")] = "drive"

    @classmethod
    def from_dict(cls, d: Any, where: str = "study") -> WorldSpec:
        return _validate(cls, d, where, ("data", "world"))


@pydantic_dataclass(frozen=True, config=STRICT)
class VariantEntry:
    """One variant: its student generations (default: the study's) and its overlay on the base."""

    generations: Annotated[StrictInt | None, Field(description="= the study's `generations`")] = None
    set: Annotated[dict[str, Any] | None, Field(description="a partial config over the base")] = None


@pydantic_dataclass(frozen=True, config=STRICT)
class DataEntry:
    path: Annotated[Path | None, Field(description="a prepared dataset; `--data` replaces it")] = None
    # A synthetic world: a WorldSpec, validated where it is used (--data or a path leaves it unread).
    world: Annotated[dict[str, Any] | None, Field(description="the keys of `data.world`, built once")] = None


@pydantic_dataclass(frozen=True, config=STRICT)
class ComparisonEntry:
    a: StrictStr
    b: StrictStr
    label: Annotated[StrictStr | None, Field(description="= A − B")] = None


@pydantic_dataclass(frozen=True, config=STRICT)
class StudyFile:
    """A study file's keys (the module docstring shows one). Empty YAML values read as None."""

    # No union type for base: its errors would name the union's members.
    base: Annotated[Any, Field(description="a config preset or file, or a mapping: null = the defaults")] = None
    set: Annotated[dict[str, Any] | None, Field(description="a partial config over the base; `--set` too")] = None
    generations: Annotated[StrictInt | None, Field(description="= the base's `iterate.generations`")] = None
    data: Annotated[DataEntry | None, Field(description="`data.path` or `data.world`, or `--data`")] = None
    variants: Annotated[dict[StrictStr, VariantEntry | None] | None, Field(
        description="required: name → `{generations, set}`")] = None
    rows: Annotated[dict[StrictStr, StrictStr] | None, Field(description="model → display name")] = None
    comparisons: Annotated[list[ComparisonEntry] | None, Field(
        description="`{a, b, label}` pairs; null = derived")] = None

    @field_validator("base")
    @classmethod
    def _base(cls, v: Any) -> Any:
        if v is not None and not isinstance(v, (str, dict)):
            raise ValueError("expected a config preset name, a config file or a mapping of sections")
        return v


def _validate(cls: type[Any], d: Any, where: str, at: tuple[str, ...] = ()) -> Any:
    """``d`` as a ``cls``, found at ``at`` in the study file (for the messages)."""
    try:
        return TypeAdapter(cls).validate_python(d)
    except ValidationError as e:
        raise _spec_error(e, cls, where, at) from None


def _valid_keys(cls: type[Any]) -> list[str]:
    return sorted(f.name for f in dataclasses.fields(cls))


def _spec_error(err: ValidationError, cls: type[Any], where: str, at: tuple[str, ...]) -> ConfigError:
    """pydantic's errors as the study's messages: unknown keys first (all of one mapping, with
    the valid ones), then the first other error, located as ``variants.NAME.generations``."""
    errors: list[dict[str, Any]] = [{**e, "loc": (*at, *e["loc"])} for e in err.errors()]
    unknown = [e for e in errors if e["type"] == "unexpected_keyword_argument"]
    if unknown:
        parent = tuple(unknown[0]["loc"][:-1])
        keys = sorted(str(e["loc"][-1]) for e in unknown if tuple(e["loc"][:-1]) == parent)
        if parent[:1] == ("variants",) and len(parent) == 2:
            return ConfigError(f"{where}: variant {parent[1]!r}: unknown keys {keys}; valid keys are generations, set")
        owner = cls if parent == at else DataEntry if parent[0] == "data" else ComparisonEntry  # comparisons[i]
        valid = _valid_keys(owner)
        return ConfigError(f"{where}{_path(parent, ': ')}: unknown keys {keys}; valid keys are {valid}")
    e = errors[0]
    loc = tuple(e["loc"])
    if cls is StudyFile and loc[:1] == ("variants",) and len(loc) == 1:
        return ConfigError(f"{where}: variants must be a non-empty mapping of name → {{generations, set}}")
    missing = sorted(str(x["loc"][-1]) for x in errors if x["type"] in ("missing", "missing_argument"))
    if cls is WorldSpec and missing:
        return ConfigError(f"{where}: data.world: needs drives, frames, labeled_drives, image_size [H, W] "
                           f"(missing {missing})")
    if missing:
        return ConfigError(f"{where}{_path(loc[:-1], ': ')}: needs {', '.join(missing)}")
    if e["type"] == "value_error":  # a field's own check
        return ConfigError(f"{where}{_path(loc, ': ')}: {str(e['msg']).removeprefix('Value error, ')}, got "
                           f"{short_repr(e['input'])}")
    return ConfigError(f"{where}{_path(loc, ': ')}: expected {expected(e)}, got {short_repr(e['input'])}")


def _path(loc: tuple[Any, ...], prefix: str) -> str:
    if not loc:
        return ""
    text = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in loc).lstrip(".")
    return prefix + text


# -- the study, as the runner reads it ----------------------------------------------------------


@dataclass(frozen=True)
class Variant:
    name: str
    overlay: dict[str, Any]
    generations: int

    def config(self, base: Config, seed: int) -> Config:
        return base.replace({**copy.deepcopy(self.overlay), "train": {**self.overlay.get("train", {}), "seed": seed},
                             "iterate": {**self.overlay.get("iterate", {}), "generations": self.generations}},
                            where=f"study variant {self.name!r}")


@dataclass(frozen=True)
class Comparison:
    a: str
    b: str
    label: str


@dataclass
class StudySpec:
    base: Config
    variants: list[Variant]
    data_path: Path | None = None
    world: WorldSpec | None = None
    rows: dict[str, str] = field(default_factory=dict)
    comparisons: list[Comparison] = field(default_factory=list)
    source: dict[str, Any] = field(default_factory=dict)  # the spec as given (for study.json)

    def variant(self, name: str) -> Variant:
        for v in self.variants:
            if v.name == name:
                return v
        raise ConfigError(f"study: no variant {name!r}; variants are {[v.name for v in self.variants]}")

    def models(self) -> list[str]:
        return [f"{v.name}/gen{g}" for v in self.variants for g in range(v.generations + 1)]

    def row_name(self, model: str) -> str:
        if model in self.rows:
            return self.rows[model]
        from mde.loop.iterate import model_name

        vname, g = split_model(model)
        it = self.variant(vname).config(self.base, 0).iterate
        return f"{vname}: {model_name(g, it.teacher_noise, it.teacher_budget)}"

    def resolved_comparisons(self) -> list[Comparison]:
        return self.comparisons or derive_comparisons(self)

    def select(self, names: list[str]) -> StudySpec:
        """The study restricted to the variants ``names`` (``--variants``): their rows, and the
        comparisons whose both models remain. Models are keyed by content, so a later call with
        more variants on the same directory reuses what this one trained."""
        for n in names:
            self.variant(n)  # unknown name: a ConfigError listing the variants
        keep = [v for v in self.variants if v.name in names]
        models = {f"{v.name}/gen{g}" for v in keep for g in range(v.generations + 1)}
        comps = [c for c in self.resolved_comparisons() if c.a in models and c.b in models]
        return dataclasses.replace(self, variants=keep, rows={k: r for k, r in self.rows.items() if k in models},
                                   comparisons=comps, source={**self.source, "selected_variants": list(names)})


def split_model(model: str) -> tuple[str, int]:
    v, _, g = model.rpartition("/gen")
    if not v or not g.isdigit():
        raise ConfigError(f"study: a model is VARIANT/genG, got {model!r}")
    return v, int(g)


def derive_comparisons(spec: StudySpec) -> list[Comparison]:
    info = {v.name: (v, v.config(spec.base, 0).iterate) for v in spec.variants}
    out: list[Comparison] = []
    own = [(n, v, it) for n, (v, it) in info.items() if it.teacher_budget == "own"]
    plain = [n for n, _, it in own if not it.teacher_noise]
    noisy = [n for n, _, it in own if it.teacher_noise]
    if plain and noisy:
        out.append(Comparison(f"{noisy[0]}/gen0", f"{plain[0]}/gen0", "Noisy-Teacher − Teacher"))
    for n, v, it in own:
        for g in range(1, v.generations + 1):
            teacher = spec.row_name(f"{n}/gen{g - 1}")
            out.append(Comparison(f"{n}/gen{g}", f"{n}/gen{g - 1}", f"{spec.row_name(f'{n}/gen{g}')} − {teacher}"))
        if v.generations >= 1:
            for m, (_, it2) in info.items():
                if it2.teacher_budget == "student" and it2.teacher_noise == it.teacher_noise:
                    out.append(Comparison(f"{n}/gen1", f"{m}/gen0",
                                          f"{spec.row_name(f'{n}/gen1')} − {spec.row_name(f'{m}/gen0')}"))
    return out


def load_study(source: str | Path | dict[str, Any], *, data: Path | None = None,
               overrides: list[str] | None = None) -> StudySpec:
    """A study from a preset name, a file or a mapping; ``data`` (``--data``) replaces its data
    section; ``overrides`` (``--set``) apply to the base of every variant."""
    if isinstance(source, dict):
        d, where = copy.deepcopy(source), "study"
    elif str(source) in STUDY_PRESETS and not Path(source).is_file():
        d, where = copy.deepcopy(STUDY_PRESETS[str(source)]), f"study preset {source!r}"
    else:
        d, where = read_config_file(source), str(source)
    f: StudyFile = _validate(StudyFile, d, where)
    base = load_config(f.base, None)
    base = base.replace(f.set or {}, where=f"{where}: set")
    if overrides:
        base = load_config(base.to_dict(), overrides)
    gens = f.generations if f.generations is not None else base.iterate.generations
    if not f.variants:
        raise ConfigError(f"{where}: variants must be a non-empty mapping of name → {{generations, set}}")
    variants = []
    for name, vd in f.variants.items():
        vd = vd or VariantEntry()
        if "/" in name or not name:
            raise ConfigError(f"{where}: variant name {name!r} must be non-empty and contain no '/'")
        v = Variant(name, copy.deepcopy(vd.set or {}), vd.generations if vd.generations is not None else gens)
        v.config(base, 0)  # a bad overlay fails now, not after hours of training
        variants.append(v)
    dd = f.data or DataEntry()
    data_path = Path(data) if data is not None else dd.path
    world = WorldSpec.from_dict(dd.world, where) if data_path is None and dd.world is not None else None
    if data_path is None and world is None:
        raise ConfigError(f"{where}: no data: give --data DIR (a prepared dataset) or data.world in the study")
    comps = [Comparison(c.a, c.b, c.label or f"{c.a} − {c.b}") for c in f.comparisons or []]
    spec = StudySpec(base=base, variants=variants, data_path=data_path, world=world, rows=dict(f.rows or {}),
                     comparisons=comps, source=json.loads(json.dumps(d, default=str)))
    for c in spec.resolved_comparisons():
        for m in (c.a, c.b):
            if m not in spec.models():
                raise ConfigError(f"{where}: comparison {c.label!r} names {m!r}, not a model of the study "
                                  f"({', '.join(spec.models())})")
    return spec


def dump_study(spec: StudySpec) -> str:
    """The study as resolved (``--print-config``): the base config with every key, each variant's
    generations and overlay, the data, every model's row name and the comparisons reported."""
    import yaml

    world = None if spec.world is None else json.loads(json.dumps(dataclasses.asdict(spec.world)))
    d = {"base": json.loads(json.dumps(dataclasses.asdict(spec.base))),
         "variants": {v.name: {"generations": v.generations, "set": v.overlay} for v in spec.variants},
         "data": {"path": None if spec.data_path is None else str(spec.data_path), "world": world},
         "rows": {m: spec.row_name(m) for m in spec.models()},
         "comparisons": [{"a": c.a, "b": c.b, "label": c.label} for c in spec.resolved_comparisons()]}
    return yaml.safe_dump(d, sort_keys=False, allow_unicode=True)
