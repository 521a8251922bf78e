"""Run a study: every variant × seed as an ``iterate`` run, models shared where identical.

Layout under the study directory::

    STUDY/study.json                the spec, the seeds, every run and model, the summary figures
    STUDY/summary.md, plots/        the report (mde.study.report)
    STUDY/world/, data/             the synthetic world and its prepared shards (data.world only)
    STUDY/models/<key>/             one trained generation: checkpoint, history, metrics, and for a
                                    student its pseudo-labels (pseudo/); <key> hashes everything
                                    that decides its content
    STUDY/runs/<variant>/seed<S>-<hash>/   the variant's iterate run; its gen<G> entries are
                                    links to models/<key>

A generation's key chains the keys of the generations before it (a student depends on its
teacher), so two variants whose teachers are configured identically link the same teacher and
it is trained once per seed. Resuming is iterate's: a finished model (its done marker and
checkpoint agree) is kept, an unfinished one resumes from its last checkpoint, and a changed
variant config hashes to a new run and new models.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mde.format import read_json_or_empty, sha256_file, write_json_atomic
from mde.format.atomic import replace_symlink_atomic
from mde.format.ledger import DONE, METRICS, EvalDone, TrainDone, current, read_record
from mde.study.runs import StudyRun
from mde.study.spec import StudySpec
from mde.train.budget import Budget, TrainRows, generation_configs, split_rows
from mde.train.config import Config, config_hash
from mde.train.data import SourceSpec
from mde.train.loop import CHECKPOINT, data_fingerprint
from mde.train.runtime import Callbacks

log = logging.getLogger(__name__)

__all__ = ["StudyJob", "StudyRun", "run_study", "model_keys", "STUDY_FILE"]

STUDY_FILE = "study.json"


@dataclass
class StudyJob:
    spec: StudySpec
    seeds: list[int]
    out: Path
    device: str | None = None
    progress: bool | None = None
    callbacks: Callbacks = field(default_factory=Callbacks)
    command: str | None = None  # the command line, for the report's header
    jobs: int = 1  # seeds run at once, each in its own process


def prepare_data(spec: StudySpec, out: Path, progress: bool) -> Path:
    if spec.data_path is not None:
        return spec.data_path
    from mde.loop.demo import make_dataset

    w = spec.world
    assert w is not None
    return make_dataset(out, drives=w.drives, frames=w.frames, image_size=w.image_size, seed=w.seed,
                        progress=progress, labeled_drives=w.labeled_drives, val_drives=w.val_drives,
                        sides=w.sides, partition=w.partition)


def model_keys(cfg: Config, data: Path) -> list[str]:
    """The content key of each generation of an iterate run of ``cfg`` on ``data``."""
    rows = split_rows(data)
    return _model_keys(cfg, data, rows, generation_configs(cfg, rows, cfg.iterate.generations))


def _model_keys(cfg: Config, data: Path, rows: TrainRows, plan: list[tuple[Config, Budget]]) -> list[str]:
    from mde.loop.iterate import model_name

    it = cfg.iterate
    evals = {k: v for k, v in cfg.to_dict()["iterate"].items() if k.startswith("eval")}
    fp_lab = data_fingerprint([SourceSpec(data / "labeled")])
    fp_unl = data_fingerprint([SourceSpec(data / "unlabeled")]) if rows.unlabeled else None
    keys: list[str] = []
    for g, (gcfg, _) in enumerate(plan):
        item: dict[str, Any] = {"generation": g, "train": gcfg.hash(), "labeled": fp_lab, "eval": evals,
                                "name": model_name(g, it.teacher_noise, it.teacher_budget)}
        if g == 0 and gcfg.train.objective == "hybrid":  # its stereo terms read the unlabeled frames too
            item["unlabeled"] = fp_unl
        if g >= 1:
            item.update(parent=keys[-1], unlabeled=fp_unl, pseudo=cfg.hashed_dict(("pseudo",))["pseudo"],
                        pseudo_weight=gcfg.data.pseudo_weight)
        keys.append(config_hash(item)[:16])
    return keys


def _link(link: Path, target: Path) -> None:
    rel = os.path.relpath(target, link.parent)
    if link.is_symlink():
        if os.readlink(link) == rel:
            return
    elif link.exists():
        raise FileExistsError(f"{link}: expected a link to {target}, found a real file or directory")
    replace_symlink_atomic(link, rel)  # a kill leaves the old link or the new one


def _is_done(gdir: Path, train_hash: str) -> bool:
    """A trained and scored model: iterate's done check of its training (the config's hash and
    the checkpoint's) and its scores of that checkpoint."""
    ck = gdir / CHECKPOINT
    done = current(gdir / DONE, TrainDone, {"config_hash": train_hash},
                   lambda: {"checkpoint_sha256": sha256_file(ck)} if ck.is_file() else None)
    scores = read_record(gdir / METRICS, EvalDone) if done else None
    return bool(done and scores and scores.checkpoint_sha256 == done.checkpoint_sha256)


def _run_one(job: StudyJob, data: Path, v: Any, seed: int, label: str) -> StudyRun:
    from mde.loop.iterate import IterateJob, iterate

    out = Path(job.out)
    cfg = v.config(job.spec.base, seed)
    rows = split_rows(data)
    plan = generation_configs(cfg, rows, cfg.iterate.generations)
    keys = _model_keys(cfg, data, rows, plan)
    run_dir = out / "runs" / v.name / f"seed{seed}-{config_hash(cfg.hashed_dict())[:8]}"
    run_dir.mkdir(parents=True, exist_ok=True)
    done_before = []
    for g, k in enumerate(keys):
        target = out / "models" / k
        target.mkdir(parents=True, exist_ok=True)
        _link(run_dir / f"gen{g}", target)
        done_before.append(_is_done(target, plan[g][0].hash()))
    r = StudyRun(v.name, seed, run_dir, keys)
    if all(done_before) and (run_dir / "results.json").is_file():
        log.info(f"[study] {label} {v.name} seed {seed}: done, kept")
        r.trained = [False] * len(keys)
        return r
    shared = [g for g, d in enumerate(done_before) if d]
    log.info(f"[study] {label} {v.name} seed {seed}: iterate, {v.generations} generation(s)"
             + (f" (generations {shared} already trained, shared or resumed)" if shared else ""))
    iterate(IterateJob(config=cfg, data=data, out=run_dir, device=job.device, progress=job.progress,
                       callbacks=job.callbacks))
    r.trained = [not d for d in done_before]
    return r


def _run_seed(job: StudyJob, data: Path, seed: int, first: int, total: int) -> list[StudyRun]:
    """Every variant of one seed, in order (its variants share that seed's teacher)."""
    return [_run_one(job, data, v, seed, f"{first + i}/{total}") for i, v in enumerate(job.spec.variants)]


def _run_seed_in_child(job: StudyJob, data: Path, seed: int, first: int, total: int,
                       level: int) -> list[StudyRun]:
    from mde.log import setup_logging

    setup_logging().setLevel(level)  # a spawned child starts with no handler: the parent's level
    return _run_seed(job, data, seed, first, total)


def run_study(job: StudyJob) -> dict[str, Any]:
    """Run (or resume) every variant × seed, then write the report. With ``jobs > 1`` the seeds
    run in that many child processes at once (seeds share no model, so they never write the
    same directory); each child's training then uses its config's thread count."""
    from mde.study.report import write_report

    spec, out = job.spec, Path(job.out)
    jobs = min(max(1, job.jobs), len(job.seeds))
    if jobs > 1 and (job.callbacks.on_step is not None or job.callbacks.on_shard_written is not None):
        raise ValueError("study: callbacks observe one process; run with jobs=1 to use them")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    progress = True if job.progress is None else job.progress
    data = prepare_data(spec, out, progress)
    n_var = len(spec.variants)
    n_runs = n_var * len(job.seeds)
    firsts = {s: 1 + i * n_var for i, s in enumerate(job.seeds)}
    by_seed: dict[int, list[StudyRun]] = {}
    if jobs == 1:
        for s in job.seeds:
            by_seed[s] = _run_seed(job, data, s, firsts[s], n_runs)
    else:
        from mde.processes import process_pool, results

        # Progress bars of parallel children would interleave; each logs its runs instead.
        child = StudyJob(spec=spec, seeds=job.seeds, out=out, device=job.device, progress=False,
                         command=job.command)
        level = logging.getLogger("mde").getEffectiveLevel()
        # Ctrl-C or SIGTERM stops every seed's run at its step (mde.processes), not after it.
        with process_pool(jobs, "mde study") as ex:
            futs = [ex.submit(_run_seed_in_child, child, data, s, firsts[s], n_runs, level) for s in job.seeds]
            by_seed.update(zip(job.seeds, results(futs)))
    runs = [r for s in job.seeds for r in by_seed[s]]
    seconds = time.perf_counter() - t0
    trained_now = sum(sum(r.trained) for r in runs)
    before = read_json_or_empty(out / STUDY_FILE)
    # Wall time over every call that trained something (a call that only reports adds nothing).
    total = float(before.get("seconds_total", before.get("seconds_last_call", 0.0))) + (seconds if trained_now else 0.0)
    summary = write_report(spec, job.seeds, runs, out, data, command=job.command, seconds_total=total)
    summary["seconds"] = seconds
    summary["trained_now"] = trained_now
    doc = read_json_or_empty(out / STUDY_FILE)
    doc.update(seconds_last_call=round(seconds, 1), trained_by_last_call=trained_now, seconds_total=round(total, 1))
    write_json_atomic(out / STUDY_FILE, doc)
    return summary
