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
"""

from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mde.errors import ConfigError
from mde.train.config import Config, load_config, read_config_file

__all__ = ["StudySpec", "Variant", "Comparison", "WorldSpec", "STUDY_PRESETS", "load_study"]


@dataclass(frozen=True)
class WorldSpec:
    """A synthetic world laid out as the thesis's data: labeled : unlabeled = 1 : 6 by frames,
    unlabeled frames from drives the labeled set does not contain, val and test drives seen by
    neither (see mde.loop.demo.make_dataset)."""

    drives: int
    frames: int
    labeled_drives: int
    image_size: tuple[int, int]
    val_drives: int = 1
    seed: int = 0
    sides: tuple[str, ...] = ("l", "r")
    # "drive": labeled, val and unlabeled frames from different drives; "frame": the thesis's
    # layout (prepare-kitti's default), a seeded 1 : 1 : 6 partition of the train drives' frames
    partition: str = "drive"

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> WorldSpec:
        known = {"drives", "frames", "labeled_drives", "image_size", "val_drives", "seed", "sides", "partition"}
        bad = sorted(set(d) - known)
        if bad:
            raise ConfigError(f"study data.world: unknown keys {bad}; valid keys are {sorted(known)}")
        try:
            return cls(drives=int(d["drives"]), frames=int(d["frames"]), labeled_drives=int(d["labeled_drives"]),
                       image_size=(int(d["image_size"][0]), int(d["image_size"][1])),
                       val_drives=int(d.get("val_drives", 1)), seed=int(d.get("seed", 0)),
                       sides=tuple(str(x) for x in d.get("sides", ("l", "r"))),
                       partition=str(d.get("partition", "drive")))
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise ConfigError(f"study data.world: needs drives, frames, labeled_drives, image_size [H, W] ({e})") from None

    def __post_init__(self) -> None:
        if self.partition not in ("drive", "frame"):
            raise ConfigError(f"study data.world.partition must be drive or frame, got {self.partition!r}")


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


# --------------------------------------------------------------------------------------------

# The demo's world (mde.loop.demo): 2 labeled drives (16 left-camera frames with GT), 1 val,
# 10 unlabeled (100 frames, 1 : 6.25), 4 unseen test drives.
CPU_WORLD: dict[str, Any] = {"drives": 17, "frames": 10, "labeled_drives": 2, "val_drives": 1,
                             "image_size": [64, 128], "seed": 0, "sides": ["l"]}

STUDY_PRESETS: dict[str, dict[str, Any]] = {
    # The thesis's comparison (Tables 4.10-4.12) at full size, for a GPU: a plain chain and a
    # noisy chain of 2 students each, and the equal-budget noisy teacher. Needs --data.
    "thesis-study": {
        "base": "thesis",
        "generations": 2,
        "variants": {
            "plain": {"set": {"iterate": {"teacher_noise": False}}},
            "noisy": {},
            "noisy-equal-budget": {"generations": 0, "set": {"iterate": {"teacher_budget": "student"}}},
        },
        "rows": {"plain/gen0": "Teacher", "plain/gen1": "Student-1 (plain chain)",
                 "plain/gen2": "Student-2 (plain chain)", "noisy/gen0": "Noisy-Teacher",
                 "noisy/gen1": "Student-1", "noisy/gen2": "Student-2",
                 "noisy-equal-budget/gen0": "Noisy-Teacher (equal budget)"},
    },
    # The same comparison at a size that fits a 2-core CPU (issue 12): B0 at 64×128 on a
    # synthetic world laid out as the thesis's data (1 : 6 labeled : unlabeled frames).
    "cpu-study": {
        "base": "cpu-study",
        "generations": 2,
        "data": {"world": CPU_WORLD},
        "variants": {
            "plain": {"generations": 0, "set": {"iterate": {"teacher_noise": False}}},
            "noisy": {},
            "noisy-equal-budget": {"generations": 0, "set": {"iterate": {"teacher_budget": "student"}}},
        },
        "rows": {"plain/gen0": "Teacher", "noisy/gen0": "Noisy-Teacher", "noisy/gen1": "Student-1",
                 "noisy/gen2": "Student-2", "noisy-equal-budget/gen0": "Noisy-Teacher (equal budget)"},
    },
    # The levers of issue 13 against the thesis's setting, one student generation each: every
    # lever is a student overlay, so all variants share one teacher per seed.
    "cpu-levers": {
        "base": "cpu-study",
        "generations": 1,
        "data": {"world": CPU_WORLD},
        "variants": {
            "thesis": {},
            "image-balance": {"set": {"iterate": {"student": {"loss": {"balance": "image"}}}}},
            "gt-rows": {"set": {"iterate": {"student": {"loss": {"pseudo_coverage": "gt_rows"}}}}},
            "separate-batches": {"set": {"iterate": {"student": {
                "data": {"unlabeled_ratio": 3}, "loss": {"balance": "source", "pseudo_weight": 1.0}}}}},
            "strong-noise": {"set": {"iterate": {"student": {"data": {"augment": "student-strong"}}}}},
            # Confidence (item 1): the teacher's labels carry a per-pixel confidence; the student
            # keeps the most confident 80 % of each label (Cho et al.) or weights pixels by it.
            "conf-keep": {"set": {"pseudo": {"confidence": "flip"},
                                  "iterate": {"student": {"loss": {"confidence": "keep", "confidence_keep": 0.8}}}}},
            "conf-weight": {"set": {"pseudo": {"confidence": "flip"},
                                    "iterate": {"student": {"loss": {"confidence": "weight"}}}}},
            "mc-keep": {"set": {"pseudo": {"confidence": "mc_dropout"},
                                "iterate": {"student": {"loss": {"confidence": "keep", "confidence_keep": 0.8}}}}},
            "equal-budget": {"generations": 0, "set": {"iterate": {"teacher_budget": "student"}}},
            # A converged teacher: the equal-budget teacher (shared with the variant above) labels
            # for a student, so the student learns from labels as good as the control's own
            # predictions. The thesis's teacher trained 50 epochs to convergence; at 32 steps the
            # CPU world's teacher is far from it, and its labels show it.
            "budget-teacher": {"set": {"iterate": {"teacher_budget": "student"}}},
            "budget-teacher-plus": {"set": {"iterate": {"teacher_budget": "student", "student": {
                "loss": {"pseudo_coverage": "gt_rows", "balance": "image"}}}}},
        },
        "rows": {"thesis/gen0": "Noisy-Teacher", "thesis/gen1": "Student-1 (thesis)",
                 "image-balance/gen1": "Student-1 (per-image loss)", "gt-rows/gen1": "Student-1 (GT rows only)",
                 "separate-batches/gen1": "Student-1 (separate batches, r = 3)",
                 "strong-noise/gen1": "Student-1 (student-strong noise)",
                 "conf-keep/gen1": "Student-1 (flip confidence, keep 80 %)",
                 "conf-weight/gen1": "Student-1 (flip confidence, weighted)",
                 "mc-keep/gen1": "Student-1 (MC-dropout confidence, keep 80 %)",
                 "equal-budget/gen0": "Noisy-Teacher (equal budget)",
                 "budget-teacher/gen1": "Student-1 of the equal-budget teacher",
                 "budget-teacher-plus/gen1": "Student-1 of the equal-budget teacher (GT rows, per-image loss)"},
        "comparisons": [
            {"a": "thesis/gen1", "b": "thesis/gen0", "label": "Student-1 (thesis) − Noisy-Teacher"},
            {"a": "thesis/gen1", "b": "equal-budget/gen0", "label": "Student-1 (thesis) − equal-budget teacher"},
            {"a": "image-balance/gen1", "b": "thesis/gen1", "label": "per-image loss − thesis"},
            {"a": "gt-rows/gen1", "b": "thesis/gen1", "label": "GT rows only − thesis"},
            {"a": "separate-batches/gen1", "b": "thesis/gen1", "label": "separate batches − thesis"},
            {"a": "strong-noise/gen1", "b": "thesis/gen1", "label": "student-strong noise − thesis"},
            {"a": "conf-keep/gen1", "b": "thesis/gen1", "label": "flip confidence, keep 80 % − thesis"},
            {"a": "conf-weight/gen1", "b": "thesis/gen1", "label": "flip confidence, weighted − thesis"},
            {"a": "mc-keep/gen1", "b": "thesis/gen1", "label": "MC-dropout confidence, keep 80 % − thesis"},
            {"a": "image-balance/gen1", "b": "equal-budget/gen0", "label": "per-image loss − equal-budget teacher"},
            {"a": "separate-batches/gen1", "b": "equal-budget/gen0",
             "label": "separate batches − equal-budget teacher"},
            {"a": "budget-teacher/gen1", "b": "equal-budget/gen0",
             "label": "Student-1 of the equal-budget teacher − that teacher"},
            {"a": "budget-teacher-plus/gen1", "b": "equal-budget/gen0",
             "label": "Student-1 of the equal-budget teacher (GT rows, per-image) − that teacher"},
            {"a": "budget-teacher-plus/gen1", "b": "budget-teacher/gen1",
             "label": "GT rows + per-image loss, from the equal-budget teacher"},
        ],
    },
}


# Issue 21: stereo-hybrid teachers and students against every equal-budget control, on a world
# with both cameras (the stereo terms need the right view; the lidar models see both cameras'
# rows too, as on KITTI). Under the thesis's budget rule a pair objective draws a frame's two
# rows as one sample, so a hybrid teacher (labeled + unlabeled frames) and its students take
# 232 steps, the lidar student 464 and the lidar teacher 64: every student is compared with a
# control of its own step count (the `-eb` variants), and the hybrid teacher is its students'
# equal-budget control by construction.
HYBRID_WORLD: dict[str, Any] = {**CPU_WORLD, "sides": ["l", "r"]}
_HYB = {"train": {"objective": "hybrid"}}


def _hybrid_study(world: dict[str, Any], levers: bool) -> dict[str, Any]:
    variants: dict[str, Any] = {
        "lidar": {},
        "lidar-eb": {"generations": 0, "set": {"iterate": {"teacher_budget": "student"}}},
        "hybrid": {"set": _HYB},
        # the single-model controls: a hybrid model with the lidar student's steps, and a lidar
        # teacher with a hybrid student's steps (teacher_budget reads the student overlay's budget)
        "hybrid-single": {"generations": 0, "set": {**_HYB, "iterate": {
            "teacher_budget": "student", "student": {"train": {"objective": "supervised"}}}}},
        "lidar-eb-hybrid": {"generations": 0, "set": {"iterate": {
            "teacher_budget": "student", "student": _HYB}}},
    }
    rows = {"lidar/gen0": "Noisy-Teacher (lidar)", "lidar/gen1": "Student-1 (lidar)",
            "lidar-eb/gen0": "Noisy-Teacher (lidar, Student-1's steps)",
            "hybrid/gen0": "Noisy-Teacher (hybrid)", "hybrid/gen1": "Student-1 (hybrid)",
            "hybrid-single/gen0": "Hybrid single model (lidar Student-1's steps)",
            "lidar-eb-hybrid/gen0": "Noisy-Teacher (lidar, hybrid Student-1's steps)"}
    comps = [("lidar/gen1", "lidar/gen0"), ("lidar/gen1", "lidar-eb/gen0"), ("lidar/gen1", "hybrid-single/gen0"),
             ("hybrid/gen0", "lidar/gen0"), ("hybrid/gen1", "hybrid/gen0"), ("hybrid/gen1", "lidar-eb-hybrid/gen0"),
             ("hybrid-single/gen0", "lidar-eb/gen0")]
    if levers:
        variants.update({
            "hybrid-drop": {"set": {**_HYB, "iterate": {"student": {"loss": {"pseudo_drop_top": 0.1}}}}},
            "hybrid-cutmix": {"set": {**_HYB, "iterate": {"student": {
                "data": {"augment": {"preset": "monodepth", "cutmix": True}}}}}},
            "hybrid-sep": {"set": {**_HYB, "iterate": {"student": {
                "data": {"unlabeled_ratio": 3}, "loss": {"balance": "source"}}}}},
        })
        rows.update({"hybrid-drop/gen1": "Student-1 (hybrid, drop top 10 % loss)",
                     "hybrid-cutmix/gen1": "Student-1 (hybrid, CutMix)",
                     "hybrid-sep/gen1": "Student-1 (hybrid, separate batches r = 3, weight 3)"})
        for v in ("hybrid-drop", "hybrid-cutmix", "hybrid-sep"):
            comps += [(f"{v}/gen1", "hybrid/gen0"), (f"{v}/gen1", "lidar-eb-hybrid/gen0"),
                      (f"{v}/gen1", "hybrid/gen1")]
    return {"base": "cpu-study", "generations": 1, "data": {"world": world}, "variants": variants, "rows": rows,
            "comparisons": [{"a": a, "b": b, "label": f"{rows[a]} − {rows[b]}"} for a, b in comps]}


STUDY_PRESETS["cpu-hybrid"] = _hybrid_study(HYBRID_WORLD, levers=True)
STUDY_PRESETS["cpu-hybrid-frame"] = _hybrid_study({**HYBRID_WORLD, "partition": "frame"}, levers=False)


def _weights_probe() -> dict[str, Any]:
    """The one-seed probe that chose loss.photometric_weight's default: hybrid teachers at
    photometric weights 1-100 (and 4 photometric scales, and 3× the steps at weight 5), each with a
    one-epoch student, which exists only so that the study pseudo-labels the unlabeled frames and
    scores the teacher's labels by row band against the exact depth."""
    def variant(weight: float, scales: int = 1, long: bool = False) -> dict[str, Any]:
        s: dict[str, Any] = {"train": {"objective": "hybrid"}, "loss": {"photometric_weight": weight},
                             "iterate": {"student": {"train": {"epochs": 1}}}}
        if scales > 1:
            s["loss"]["photometric_scales"] = scales
        if long:  # 24 epochs, the lr schedule stretched 3× (the crude probe's 672 steps, about)
            s["train"]["epochs"] = 24
            s["optim"] = {"lr_decay_start": 15, "lr_decay_every": 3}
        return {"set": s}

    variants = {"w1": variant(1), "w5": variant(5), "w20": variant(20), "w50": variant(50), "w100": variant(100),
                "w20-s4": variant(20, scales=4), "w50-s4": variant(50, scales=4), "w5-long": variant(5, long=True)}
    rows = {f"{v}/gen0": f"Noisy-Teacher (hybrid, {v})" for v in variants}
    rows.update({f"{v}/gen1": f"Student-1 (hybrid, {v}, 1 epoch: labels only)" for v in variants})
    return {"base": "cpu-study", "generations": 1, "data": {"world": HYBRID_WORLD}, "variants": variants,
            "rows": rows, "comparisons": [{"a": f"{v}/gen0", "b": "w1/gen0", "label": f"{rows[v + '/gen0']} − weight 1"}
                                          for v in variants if v != "w1"]}


STUDY_PRESETS["cpu-hybrid-weights"] = _weights_probe()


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
    known = {"base", "set", "generations", "data", "variants", "rows", "comparisons"}
    bad = sorted(set(d) - known)
    if bad:
        raise ConfigError(f"{where}: unknown keys {bad}; valid keys are {sorted(known)}")
    base = load_config(d.get("base"), None)
    base = base.replace(d.get("set") or {}, where=f"{where}: set")
    if overrides:
        base = load_config(base.to_dict(), overrides)
    gens = int(d.get("generations", base.iterate.generations))
    variants_d = d.get("variants") or {}
    if not isinstance(variants_d, dict) or not variants_d:
        raise ConfigError(f"{where}: variants must be a non-empty mapping of name → {{generations, set}}")
    variants = []
    for name, vd in variants_d.items():
        vd = vd or {}
        if "/" in name or not name:
            raise ConfigError(f"{where}: variant name {name!r} must be non-empty and contain no '/'")
        extra = sorted(set(vd) - {"generations", "set"})
        if extra:
            raise ConfigError(f"{where}: variant {name!r}: unknown keys {extra}; valid keys are generations, set")
        v = Variant(name, copy.deepcopy(vd.get("set") or {}), int(vd.get("generations", gens)))
        v.config(base, 0)  # a bad overlay fails now, not after hours of training
        variants.append(v)
    dd = d.get("data") or {}
    data_path = Path(data) if data is not None else (Path(dd["path"]) if "path" in dd else None)
    world = WorldSpec.from_dict(dd["world"]) if data_path is None and "world" in dd else None
    if data_path is None and world is None:
        raise ConfigError(f"{where}: no data: give --data DIR (a prepared dataset) or data.world in the study")
    comps = [Comparison(str(c["a"]), str(c["b"]), str(c.get("label") or f"{c['a']} − {c['b']}"))
             for c in d.get("comparisons") or []]
    spec = StudySpec(base=base, variants=variants, data_path=data_path, world=world,
                     rows={str(k): str(v) for k, v in (d.get("rows") or {}).items()}, comparisons=comps,
                     source=json.loads(json.dumps(d, default=str)))
    for c in spec.resolved_comparisons():
        for m in (c.a, c.b):
            if m not in spec.models():
                raise ConfigError(f"{where}: comparison {c.label!r} names {m!r}, not a model of the study "
                                  f"({', '.join(spec.models())})")
    return spec
