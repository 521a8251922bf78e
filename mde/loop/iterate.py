"""The iterative teacher-student procedure (``mde iterate``; thesis §3.2, SPEC §1.8).

Generation 0 is the teacher, trained on the labeled split (noisy or not: ``iterate.teacher_noise``).
For g = 1 … G: the model of generation g−1 pseudo-labels the unlabeled split into
``RUN/gen{g}/pseudo/``, then a student is trained **from scratch** (fresh init, fresh optimiser,
full schedule; SPEC §1.9) with noise on labeled ∪ pseudo-labeled frames, and becomes the next
teacher. Generation g's labels replace g−1's: student g trains on ``gen{g}/pseudo`` only.

The run directory keeps everything::

    RUN/run.json                     config, hash, data, steps done and their times
    RUN/gen0/                        checkpoint.safetensors, history.jsonl, scalars.csv, config.json,
                                     done.json (train done marker), metrics.json (test scores, one
                                     result per test GT variant: test-annotated, test)
    RUN/gen1/pseudo/                 pseudo-label shards + manifest.json + done.json
    RUN/gen1/ …                      the student, as gen0
    RUN/results.md, results.json     the Table 4.12-style tables (teacher and every student), one
                                     per test GT variant × protocol
    RUN/plots/training_loss.png      loss per epoch per generation (thesis Fig. 4.5)
    RUN/plots/metrics_per_generation.png

The run is a sequence of steps (mde.loop.steps): per generation its pseudo-labels (g ≥ 1), its
training and its evaluation, each made from the markers the steps before it left, with the
run resolved once up front (mde.train.budget.plan_run: each generation's config, hashes,
sources and budget); the steps read the plan's fields and do not call back into the config.

Rerunning the same command resumes: a step is finished when its output and its done marker
(mde.format.ledger), holding the hashes of its inputs and outputs, exist and agree; finished
steps are never recomputed, an unfinished training resumes from its last checkpoint, an unfinished
pseudo-labelling from its last shard. A changed config is refused (use a new RUN), except
``iterate.generations``: raising it continues a finished run.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mde import __version__
from mde.errors import ConfigError, InputError, MissingInputError
from mde.format import MANIFEST, manifest_path, remove_stale_temps, sha256_file, write_json_atomic
from mde.format.ledger import (
    DONE,
    METRICS,
    RUN_FILE,
    EvalDone,
    PseudoDone,
    RunRecord,
    TrainDone,
    parse_record,
    read_record,
    write_record,
)
from mde.loop.steps import Ledger, Step, run_step
from mde.pseudo.label import PseudoJob, PseudoResult, pseudo_label, verify_generation
from mde.train import ddp
from mde.train.budget import GenerationPlan, RunPlan, plan_run
from mde.train.config import Config
from mde.train.data import SourceSpec
from mde.train.loop import CHECKPOINT, TrainJob, TrainResult, data_fingerprint, train
from mde.train.runtime import Callbacks, resolve_device

__all__ = ["IterateJob", "iterate", "model_name", "load_eval_result", "RUN_FILE"]


@dataclass
class IterateJob:
    config: Config
    data: Path
    out: Path
    generations: int | None = None  # overrides config.iterate.generations
    device: str | None = None  # overrides config.train.device
    progress: bool | None = None  # overrides config.train.progress
    note: str | None = None  # extra paragraph for results.md (the demo's caveat)
    callbacks: Callbacks = Callbacks()  # passed to every training and pseudo-labelling step


def model_name(generation: int, teacher_noise: bool, teacher_budget: str = "own") -> str:
    if generation == 0:
        name = "Noisy-Teacher" if teacher_noise else "Teacher"
        return name + " (equal budget)" if teacher_budget == "student" else name
    return f"Student-{generation}"


def load_eval_result(d: dict[str, Any]) -> Any:
    """Rebuild an ``EvalResult`` from ``EvalResult.to_dict()`` (for tables across reruns)."""
    from mde.eval.evaluate import EvalResult
    from mde.scoring.score import ProtocolResult

    d = dict(d)
    d.pop("n_excluded_null", None)
    protocols = {}
    for k, v in d.pop("protocols").items():
        v = dict(v)
        v.pop("n_excluded_empty", None)
        protocols[k] = ProtocolResult(**v)
    return EvalResult(protocols=protocols, **d)


def _job_config(job: IterateJob) -> Config:
    """The job's config with its device and progress overrides."""
    ov: dict[str, Any] = {}
    if job.device is not None:
        ov["device"] = job.device
    if job.progress is not None:
        ov["progress"] = job.progress
    return job.config.replace({"train": ov}, where="iterate options") if ov else job.config


def _check_data(data: Path, cfg: Config, G: int) -> None:
    if not data.is_dir():
        raise MissingInputError(f"--data {data}: no such directory")
    need = ["labeled", cfg.iterate.eval_split]
    if G >= 1 or cfg.iterate.teacher_budget == "student":
        need.append("unlabeled")
    for s in need:
        if not manifest_path(data / s).is_file():
            raise MissingInputError(f"{data / s}: missing (no {s}/{MANIFEST}); prepare the dataset with "
                                    "`mde prepare-kitti` first")


def _open_ledger(run: Path, plan: RunPlan, data: Path, G: int, main: bool) -> Ledger:
    """run.json: a changed config is refused; rank 0 records what was asked (and removes the
    temp files of writes a killed run left: run.json, done.json, metrics.json, ...)."""
    rhash = plan.run_hash
    before = read_record(run / RUN_FILE, RunRecord)
    if before is not None and before.run_hash != rhash:
        from mde.train.resume import changed_keys

        try:
            old = Config.from_dict(before.config).hashed_dict()
        except InputError:
            old = before.config
        changed = changed_keys(old, plan.resolved.hashed)
        raise InputError(
            f"{run} was started with a different config (changed: {', '.join(changed) or 'unknown'}); "
            "rerun with the same config to resume, or use a new --out"
        )
    record = RunRecord(
        format="mde-run", version=1, mde_version=__version__, config=plan.resolved.as_dict, run_hash=rhash,
        data=str(data), generations=max(G, before.generations if before else 0), steps=before.steps if before else {},
        created=before.created if before else time.time(),
    )
    if main:
        for d in [run, *sorted(run.glob("gen*")), *sorted(run.glob("gen*/pseudo"))]:
            remove_stale_temps(d)
        write_record(run / RUN_FILE, record)
    ddp.barrier()
    return Ledger(run / RUN_FILE, record, main)


def _checkpoint_sha(gdir: Path) -> str | None:
    """The checkpoint sha256 that generation ``gdir``'s training marker holds."""
    rec = read_record(gdir / DONE, TrainDone)
    return rec.checkpoint_sha256 if rec else None


@dataclass
class _Run:
    """What every step of one iterate run reads."""

    job: IterateJob
    cfg: Config
    data: Path
    run: Path
    plan: RunPlan
    device: Any


def _pseudo_step(r: _Run, g: int, gcfg: Config) -> Step[PseudoDone, PseudoResult]:
    """Generation ``g``'s pseudo-labels, by the model of g − 1; input the teacher's checkpoint hash."""
    pdir = r.run / f"gen{g}" / "pseudo"
    teacher = r.run / f"gen{g - 1}" / CHECKPOINT
    teacher_sha = _checkpoint_sha(r.run / f"gen{g - 1}")
    cfg, p = r.cfg, r.cfg.pseudo

    def outputs() -> dict[str, Any] | None:
        return None if verify_generation(pdir) is None else {"manifest_sha256": sha256_file(manifest_path(pdir))}

    def run() -> PseudoResult:
        return pseudo_label(PseudoJob(
            teacher=teacher, data=r.data, out=pdir, split="unlabeled", generation=g,
            batch_size=p.batch_size, shard_rows=p.shard_rows, confidence=p.confidence, mc_passes=p.mc_passes,
            compression=p.compression, amp=p.bf16, device=cfg.train.device, threads=gcfg.train.threads,
            progress=cfg.train.progress, overwrite=True, on_shard_written=r.job.callbacks.on_shard_written,
        ))

    def record(res: PseudoResult) -> tuple[PseudoDone, dict[str, Any]]:
        done = PseudoDone(step="pseudo", generation=g, teacher=str(teacher), teacher_sha256=teacher_sha,
                          fingerprint=res.fingerprint, manifest_sha256=sha256_file(manifest_path(pdir)))
        return done, {"rows": res.rows}

    return Step(f"pseudo-{g}", pdir / DONE, PseudoDone, {"teacher_sha256": teacher_sha}, outputs, run, record,
                kept=f"gen {g}: pseudo-labels by {model_name(g - 1, cfg.iterate.teacher_noise)} done, kept",
                doing=f"gen {g}: pseudo-labelling {r.data / 'unlabeled'} with {teacher}")


def _train_step(r: _Run, p: GenerationPlan, name: str) -> Step[TrainDone, TrainResult]:
    """Generation ``g``'s training from scratch; inputs its config's hash and its data's fingerprint."""
    g, budget, sources = p.generation, p.budget, list(p.sources)
    gdir = r.run / f"gen{g}"
    inputs = {"config_hash": p.resolved.hash, "data_fingerprint": data_fingerprint(sources)}
    ck = gdir / CHECKPOINT

    def outputs() -> dict[str, Any] | None:
        return {"checkpoint_sha256": sha256_file(ck)} if ck.is_file() else None

    def run() -> TrainResult:
        return train(TrainJob(config=p.config, sources=sources, out=gdir, val_data=r.data, name=name, generation=g,
                              train_data=p.train_data, resume=True, restart_stale=True,
                              on_step=r.job.callbacks.on_step, resolved=p.resolved))

    def record(tr: TrainResult) -> tuple[TrainDone, dict[str, Any]]:
        return TrainDone(step="train", generation=g, name=name, **inputs, checkpoint_sha256=tr.sha256,
                         steps=tr.steps), {"steps": tr.steps, "resumed_from": tr.resumed_from}

    return Step(f"train-{g}", gdir / DONE, TrainDone, inputs, outputs, run, record,
                kept=f"gen {g}: {name} trained, kept ({ck})",
                doing=f"gen {g}: training {name} from scratch on {' + '.join(_describe(s) for s in sources)} "
                      f"({budget.epochs} epochs × {budget.batches_per_epoch} batches = {budget.steps} steps)")


def _eval_step(r: _Run, g: int, name: str) -> Step[EvalDone, list[Any]]:
    """Generation ``g``'s scores on every test GT variant (rank 0); inputs its checkpoint's hash,
    the protocols and the splits scored."""
    gdir = r.run / f"gen{g}"
    it = r.cfg.iterate
    ck_sha, protocols, splits = _checkpoint_sha(gdir), list(it.eval_protocols), _eval_splits(r.data, it.eval_split)

    def run() -> list[Any]:
        from mde.eval import evaluate, load_predictor

        pred = load_predictor(gdir / CHECKPOINT, device=r.device)
        return [evaluate(pred, r.data, protocols=it.eval_protocols, split=s, batch_size=max(1, r.cfg.pseudo.batch_size),
                         progress=False) for s in splits]

    def record(evs: list[Any]) -> tuple[EvalDone, dict[str, Any]]:
        return EvalDone(checkpoint_sha256=ck_sha, protocols=protocols, splits=splits,
                        results=[ev.to_dict() for ev in evs]), {}

    inputs = {"checkpoint_sha256": ck_sha, "protocols": protocols, "splits": splits}
    return Step(f"eval-{g}", gdir / METRICS, EvalDone, inputs, lambda: {}, run, record,
                kept=f"gen {g}: test metrics kept",
                doing=f"gen {g}: evaluating {name} on {', '.join(str(r.data / s) for s in splits)}",
                every_rank=False)


def _steps(r: _Run) -> Iterator[Step[Any, Any]]:
    """The run's steps in order: per generation its pseudo-labels (g ≥ 1), training, evaluation.
    A step is made when it is next, from the markers the steps before it left."""
    it = r.cfg.iterate
    for p in r.plan.generations:
        g = p.generation
        name = model_name(g, it.teacher_noise, it.teacher_budget)
        if g >= 1:
            yield _pseudo_step(r, g, p.config)
        yield _train_step(r, p, name)
        yield _eval_step(r, g, name)


def iterate(job: IterateJob) -> dict[str, Any]:
    cfg = _job_config(job)
    G = cfg.iterate.generations if job.generations is None else int(job.generations)
    if G < 0:
        raise InputError("--generations must be ≥ 0")
    data, run = Path(job.data), Path(job.out)
    _check_data(data, cfg, G)
    plan = plan_run(cfg, data, run, G)
    if any(p.config.train.objective == "stereo" for p in plan.generations):
        raise ConfigError("train.objective = stereo: mde iterate trains depth models on GT and pseudo-labels; "
                          "train a stereo model with `mde train` (e.g. --config modified-monodepth)")
    info = ddp.setup(cfg.train.device)
    t_start = time.perf_counter()
    ledger = _open_ledger(run, plan, data, G, info.main)
    r = _Run(job, cfg, data, run, plan, resolve_device(cfg.train.device, info.local_rank))
    for step in _steps(r):
        run_step(step, ledger)
    summary: dict[str, Any] = {}
    if info.main:
        summary = write_results(run, G, plan, note=job.note)
        summary["seconds"] = time.perf_counter() - t_start
    ddp.barrier()
    return summary


def _eval_splits(data: Path, split: str) -> list[str]:
    """The test GT variants scored: ``split`` and its improved-GT copy ``<split>-annotated``
    (mde.scoring.testset.gt_variant_splits), those that exist."""
    from mde.scoring.testset import gt_variant_splits

    return [i.split_dir.name for i in gt_variant_splits(data, split)]


def _metric_splits(m: dict[str, Any]) -> list[str]:
    """The splits a ``metrics.json`` scored (one ``result`` of an earlier mde: its split)."""
    return parse_record(m, EvalDone, METRICS).splits


def _metric_results(m: dict[str, Any]) -> list[Any]:
    """The ``EvalResult`` of every GT variant in a ``metrics.json`` (old files: one ``result``)."""
    return [load_eval_result(r) for r in parse_record(m, EvalDone, METRICS).results]


def _metric_results_at(path: Path) -> list[Any]:
    rec = read_record(path, EvalDone)
    if rec is None:
        raise MissingInputError(f"{path}: missing (the generation was not evaluated)")
    return [load_eval_result(r) for r in rec.results]


def _describe(s: SourceSpec) -> str:
    return f"{s.path.name} (pseudo: {s.depth_from})" if s.depth_from else s.path.name


def write_results(run: Path, G: int, plan: RunPlan, note: str | None = None) -> dict[str, Any]:
    """RUN/results.md + results.json + plots from the generations' metrics.json files."""
    cfg = plan.config
    from mde.eval.plots import plot_metrics_per_generation, plot_training_curves
    from mde.eval.tables import build_tables, format_markdown, tables_to_json

    per_gen = [_metric_results_at(run / f"gen{g}" / METRICS) for g in range(G + 1)]
    results = [r for rs in per_gen for r in rs]
    tables = build_tables(results)
    gens = []
    for g in range(G + 1):
        hist = [json.loads(x) for x in (run / f"gen{g}" / "history.jsonl").read_text().splitlines() if x.strip()]
        last = hist[-1] if hist else {}
        gens.append({
            "generation": g, "name": per_gen[g][0].model, "epochs": last.get("epoch"), "steps": last.get("steps"),
            "final_loss": last.get("loss"), "val": {k[4:]: v for k, v in last.items() if k.startswith("val_")},
            "checkpoint": str(run / f"gen{g}" / CHECKPOINT),
        })
    md = format_markdown(tables)
    lines = [
        "# mde iterate: results", "",
        f"Teacher {'with' if cfg.iterate.teacher_noise else 'without'} noise, {G} student generation(s); "
        f"every model `{cfg.model.name}` trained from scratch; {plan.rule}. "
        f"One seed (`train.seed` {cfg.train.seed}). Test split `{cfg.iterate.eval_split}`, "
        "scored with mde.eval: prediction at the input size, bilinear resize to the GT grid, no median "
        "scaling, no flip, cap 80 m, mean over images; each caption states the crop and the GT.", "",
    ]
    if note:
        lines += [note, ""]
    lines += [_gt_paragraph(results), ""]
    lines += [md, "", "| generation | model | epochs | steps | final train loss | val AbsRel | val RMSE | val δ1 |",
              "|---:|---|---:|---:|---:|---:|---:|---:|"]
    for gi in gens:
        v = gi["val"]
        fmt = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
        lines.append(f"| {gi['generation']} | {gi['name']} | {gi['epochs']} | {gi['steps']} | {fmt(gi['final_loss'])} | "
                     f"{fmt(v.get('abs_rel'))} | {fmt(v.get('rmse'))} | {fmt(v.get('a1'))} |")
    plots = run / "plots"
    plots.mkdir(exist_ok=True)
    p1 = plot_training_curves(run, plots / "training_loss.png", title="Epoch vs. training loss per generation")
    p2 = plot_metrics_per_generation(tables[0], plots / "metrics_per_generation.png")
    lines += ["", f"Plots: `{p1}`, `{p2}`."]
    text = "\n".join(lines) + "\n"
    (run / "results.md").write_text(text)
    doc = tables_to_json(tables, results, extra={"generations": gens, "note": note,
                                                   "plots": [str(p1), str(p2)]})
    write_json_atomic(run / "results.json", doc)
    return {"markdown": md, "results_md": str(run / "results.md"), "tables": tables, "generations": gens,
            "plots": [str(p1), str(p2)]}


def _gt_paragraph(results: list[Any]) -> str:
    """One line on which test GT variants the tables score (one table per variant × protocol)."""
    from mde.scoring.testset import gt_description

    seen: dict[tuple[str, str], int] = {}
    for r in results:
        seen.setdefault((r.split, r.gt_variant), r.n_rows - len(r.excluded_null))
    parts = [f"`{s}`: GT `{v}` ({gt_description(v)}), {n} frames with GT" for (s, v), n in seen.items()]
    return "Test GT variants, one table per variant and protocol: " + "; ".join(parts) + "."
