"""The training budget of each generation: how many steps a teacher and its students take.

The thesis gives every model 50 epochs over its own training set, so a student, whose set is
the labeled frames plus six times as many pseudo-labeled ones, takes about 7× the teacher's
optimiser steps. That confounds "pseudo-labels help" with "more steps help"; two settings take
the confound apart (issue 12):

- ``train.budget = "steps"``: every student takes exactly the teacher's steps (its epochs and
  batches per epoch), whatever the size of its set.
- ``iterate.teacher_budget = "student"``: the teacher takes as many steps as generation 1's
  student, on the labeled frames only (the equal-budget control): its epochs stretch until the
  steps match (to within one of its epochs) and its lr schedule stretches with them, so the
  schedule has the student's shape in steps.

A student with separate batches (``data.unlabeled_ratio`` r > 0: every step a labeled batch and
a pseudo-labelled batch r times as large) takes the steps a uniformly mixed student of the same
rule would, its epochs stretched the same way (Noisy Student trains the same steps either way).
A pair objective (stereo, hybrid) draws a frame's two camera rows as one sample, and a hybrid
teacher's own set includes the unlabeled frames it learns from by their stereo terms
(``data.stereo_splits``), so under the thesis's rule it takes about a student's steps.

Step counts use the single-process batch count (``rows // batch_size`` with drop_last, capped by
``train.steps_per_epoch``); under DDP each rank's count is the same up to rounding.

:func:`plan_run` resolves an iterate run once, here where the per-generation rule is applied:
each generation's config, its hashes and dicts, its resolved pseudo weight, its sources (the
hybrid objective's stereo splits included), its table label and its budget, and the rule's
caption, as a :class:`RunPlan`. The steps that follow read its fields, so the config flows one
way: loaded, planned, trained (issue 23).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mde.errors import InputError
from mde.train.config import Config, ResolvedConfig, config_hash
from mde.train.data import SourceSpec

__all__ = ["Budget", "TrainRows", "GenerationPlan", "RunPlan", "epoch_batches", "generation_config",
           "generation_configs", "describe_rule", "plan_run", "run_hash", "split_rows", "train_data_label", "with_stereo_sources"]


@dataclass(frozen=True)
class TrainRows:
    labeled: int
    unlabeled: int


@dataclass(frozen=True)
class Budget:
    epochs: int
    batches_per_epoch: int

    @property
    def steps(self) -> int:
        return self.epochs * self.batches_per_epoch


def split_rows(data: Path) -> TrainRows:
    """Rows of the labeled and unlabeled splits of a prepared dataset (0 where absent)."""
    from mde.format import Manifest, manifest_path

    def rows(name: str) -> int:
        d = Path(data) / name
        return Manifest.read(d).total_rows() if manifest_path(d).is_file() else 0

    return TrainRows(rows("labeled"), rows("unlabeled"))


def epoch_batches(rows: int, batch_size: int, cap: int | None) -> int:
    n = rows // batch_size
    return min(n, cap) if cap else n


def _pairs(gcfg: Config) -> bool:
    """The objective's samples are stereo pairs: one per frame of both cameras."""
    return gcfg.train.objective in ("stereo", "hybrid")


def _samples(gcfg: Config, rows: int) -> int:
    # A prepared frame is an l and an r row; a pair objective draws the two as one sample.
    return rows // 2 if _pairs(gcfg) else rows


def _teacher_rows(gcfg: Config, rows: TrainRows) -> int:
    """A teacher's rows: the labeled split, plus the unlabeled frames a hybrid teacher learns
    from by their stereo terms alone (``data.stereo_splits``)."""
    n = rows.labeled
    if gcfg.train.objective == "hybrid":
        splits = gcfg.data.stereo_splits
        if (splits is None and rows.unlabeled > 0) or (splits is not None and "unlabeled" in splits):
            n += rows.unlabeled
    return n


def _own_budget(gcfg: Config, rows: int, unlabeled: int = 0) -> Budget:
    """A student with separate batches (``data.unlabeled_ratio`` r > 0) steps through its
    pseudo-labelled rows ``r × batch_size`` at a time; otherwise a model steps through its rows."""
    t, r = gcfg.train, gcfg.data.unlabeled_ratio
    if r > 0 and unlabeled > 0:
        return Budget(t.epochs, epoch_batches(_samples(gcfg, unlabeled), t.batch_size * r, t.steps_per_epoch))
    return Budget(t.epochs, epoch_batches(_samples(gcfg, rows), t.batch_size, t.steps_per_epoch))


def _stretch(gcfg: Config, target_steps: int, own: Budget, where: str) -> tuple[Config, Budget]:
    """``gcfg`` with its epochs (and lr schedule, by the same factor) stretched so that it takes
    ``target_steps`` to within one of its epochs."""
    if own.batches_per_epoch < 1:
        raise InputError(f"{where}: the training set is smaller than one batch")
    epochs = max(1, round(target_steps / own.batches_per_epoch))
    if epochs == own.epochs:
        return gcfg, own
    f = epochs / own.epochs
    o = gcfg.optim
    gcfg = gcfg.replace({"train": {"epochs": epochs},
                         "optim": {"lr_decay_start": round(o.lr_decay_start * f),
                                   "lr_decay_every": max(1, round(o.lr_decay_every * f))}}, where=where)
    return gcfg, Budget(epochs, own.batches_per_epoch)


def generation_configs(cfg: Config, rows: TrainRows, last: int) -> list[tuple[Config, Budget]]:
    """Generations 0 … ``last``: each one's training config (``Config.for_generation``, then the
    budget rule) and its budget. The one place the per-generation rule is applied: each
    generation's config is made once, and the teacher's own budget (the students' target under
    ``train.budget = steps``) and Student-1's (the teacher's under ``iterate.teacher_budget =
    student``) once each."""
    equal = cfg.iterate.teacher_budget == "student"
    if equal and rows.unlabeled < 1:
        raise InputError("iterate.teacher_budget = student needs the unlabeled split "
                         "(the student's set decides the budget)")
    base = [cfg.for_generation(g) for g in range(max(last, 1 if equal else 0) + 1)]
    teacher = _own_budget(base[0], _teacher_rows(base[0], rows))
    students = [_student(s, rows, teacher) for s in base[1:]]
    if equal:
        if teacher.batches_per_epoch < 1:
            raise InputError(f"the labeled split ({rows.labeled} rows) is smaller than one batch")
        first = _stretch(base[0], students[0][1].steps, teacher, "iterate.teacher_budget = student")
    else:
        first = (base[0], teacher)
    return [first, *students][: last + 1]


def generation_config(cfg: Config, generation: int, rows: TrainRows) -> tuple[Config, Budget]:
    """Generation ``generation``'s training config with the budget rule applied, and its budget."""
    return generation_configs(cfg, rows, generation)[generation]


def _student(gcfg: Config, rows: TrainRows, teacher: Budget) -> tuple[Config, Budget]:
    """A student's config (``gcfg``: its ``for_generation``) under the budget rule; ``teacher``
    is the teacher's own budget."""
    train_rows = rows.labeled + rows.unlabeled
    if gcfg.train.budget == "steps":
        gcfg = gcfg.replace({"train": {"epochs": teacher.epochs, "steps_per_epoch": teacher.batches_per_epoch}},
                            where="train.budget = steps")
        target = teacher.steps
    else:
        t = gcfg.train  # a uniformly mixed student's steps
        target = t.epochs * epoch_batches(_samples(gcfg, train_rows), t.batch_size, t.steps_per_epoch)
    own = _own_budget(gcfg, train_rows, rows.unlabeled)
    if gcfg.data.unlabeled_ratio > 0 and rows.unlabeled > 0:
        # Separate batches step through the pseudo-labelled rows r × batch at a time; they take
        # the steps a uniformly mixed student of the same rule takes (Noisy Student trains the same
        # steps), so the lever is not measured on a fraction of the others' budget.
        return _stretch(gcfg, target, own, "data.unlabeled_ratio (separate batches, the same steps)")
    return gcfg, own


def describe_rule(cfg: Config) -> str:
    """The caption's sentence for the budget rule of a run."""
    if cfg.train.budget == "steps":
        rule = "budget rule `steps`: every student takes the teacher's number of steps"
    else:
        rule = ("budget rule `epochs` (the thesis): every model trains the same number of epochs over its "
                "own training set")
    if cfg.iterate.teacher_budget == "student":
        rule += "; the teacher takes Student-1's number of steps on the labeled frames only (equal-budget control)"
    return rule


# --- the run's plan ------------------------------------------------------------------------------


@dataclass(frozen=True)
class GenerationPlan:
    """What generation ``generation`` of an iterate run trains with and on."""

    generation: int
    config: Config
    resolved: ResolvedConfig
    budget: Budget
    sources: tuple[SourceSpec, ...]  # labeled, the pseudo-labelled unlabeled (g ≥ 1), stereo splits
    train_data: str  # the tables' "train data" cell


@dataclass(frozen=True)
class RunPlan:
    """An iterate run resolved once: its own config (run.json) and each generation's plan."""

    config: Config
    resolved: ResolvedConfig
    run_hash: str  # run.json's: the hashed config without iterate.generations, which may grow
    generations: tuple[GenerationPlan, ...]
    rule: str  # describe_rule: the caption's sentence for the budget rule


def plan_run(cfg: Config, data: Path, run: Path, last: int) -> RunPlan:
    """Generations 0 … ``last`` of an iterate run of ``cfg`` on ``data`` into ``run``."""
    gens = generation_configs(cfg, split_rows(data), last)
    own, *per_gen = [c.resolved() for c in (cfg, *(g for g, _ in gens))]
    plans = []
    for g, ((gcfg, budget), res) in enumerate(zip(gens, per_gen)):
        sources = [SourceSpec(Path(data) / "labeled")]
        if g >= 1:
            sources.append(SourceSpec(Path(data) / "unlabeled", depth_from=Path(run) / f"gen{g}" / "pseudo",
                                      weight=gcfg.data.pseudo_weight))
        plans.append(GenerationPlan(g, gcfg, res, budget, tuple(with_stereo_sources(gcfg, data, sources)),
                                    train_data_label(gcfg, g)))
    return RunPlan(cfg, own, run_hash(own), tuple(plans), describe_rule(cfg))


def run_hash(resolved: ResolvedConfig) -> str:
    """run.json's hash of a run's config: its hashed dict without ``iterate.generations``, so that
    raising the generations continues a run."""
    h = resolved.hashed
    return config_hash(dict(h, iterate={k: v for k, v in h["iterate"].items() if k != "generations"}))


def with_stereo_sources(cfg: Config, data: Path, sources: list[SourceSpec]) -> list[SourceSpec]:
    """``sources`` plus the splits of ``data.stereo_splits`` that are not a source already (a
    student's pseudo-labelled unlabeled split stays one source), as sources without depth. Only
    the hybrid objective has stereo splits; ``None`` means ``unlabeled`` where prepared (as in
    :func:`_teacher_rows`)."""
    if cfg.train.objective != "hybrid":
        return sources
    names = cfg.data.stereo_splits
    if names is None:
        names = ["unlabeled"] if (Path(data) / "unlabeled" / "manifest.json").is_file() else []
    have = {Path(s.path).resolve() for s in sources}
    out = list(sources)
    for name in names:
        p = Path(data) / name
        if not (p / "manifest.json").is_file():
            raise InputError(f"data.stereo_splits: {p} is not a prepared split (no manifest.json)")
        if p.resolve() not in have:
            out.append(SourceSpec(p))
            have.add(p.resolve())
    return out


def train_data_label(cfg: Config, generation: int) -> str:
    """The tables' "train data" cell of a generation."""
    label = "GT" if generation == 0 else "unl. + GT"
    return label + " + stereo" if cfg.train.objective == "hybrid" else label
