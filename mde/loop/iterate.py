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

Rerunning the same command resumes: a step is finished when its output and its done marker,
holding the hashes of its inputs and outputs, exist and agree; finished steps are never
recomputed, an unfinished training resumes from its last checkpoint, an unfinished
pseudo-labelling from its last shard. A changed config is refused (use a new RUN), except
``iterate.generations``: raising it continues a finished run.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mde import __version__
from mde.errors import ConfigError, InputError, MissingInputError
from mde.format import MANIFEST, manifest_path, read_json_or_empty, remove_stale_temps, sha256_file, write_json_atomic
from mde.pseudo.label import PseudoJob, pseudo_label, verify_generation
from mde.train import ddp
from mde.train.budget import describe_rule, generation_config, split_rows
from mde.train.config import Config, config_hash
from mde.train.data import SourceSpec
from mde.train.loop import CHECKPOINT, TrainJob, data_fingerprint, train
from mde.train.objectives.hybrid import train_data_label, with_stereo_sources
from mde.train.runtime import Callbacks, resolve_device

log = logging.getLogger(__name__)

__all__ = ["IterateJob", "iterate", "model_name", "load_eval_result", "RUN_FILE"]

RUN_FILE = "run.json"
DONE = "done.json"
METRICS = "metrics.json"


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


def _say(msg: str) -> None:
    if ddp.is_main():
        log.info(f"[iterate] {msg}")


def _run_hash(cfg: Config) -> str:
    d = cfg.hashed_dict()
    d["iterate"].pop("generations", None)
    return config_hash(d)


def _decide(fn: Any) -> Any:
    """Evaluate ``fn`` on rank 0 and share its answer (file checks must agree across ranks)."""
    return ddp.broadcast_object(fn() if ddp.is_main() else None)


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


def iterate(job: IterateJob) -> dict[str, Any]:
    cfg = job.config
    if job.device is not None or job.progress is not None:
        ov: dict[str, Any] = {"train": {}}
        if job.device is not None:
            ov["train"]["device"] = job.device
        if job.progress is not None:
            ov["train"]["progress"] = job.progress
        cfg = cfg.replace(ov, where="iterate options")
    student_objective = (cfg.iterate.student.get("train") or {}).get("objective", cfg.train.objective)
    if "stereo" in (cfg.train.objective, student_objective):
        raise ConfigError("train.objective = stereo: mde iterate trains depth models on GT and pseudo-labels; "
                          "train a stereo model with `mde train` (e.g. --config modified-monodepth)")
    G = cfg.iterate.generations if job.generations is None else int(job.generations)
    if G < 0:
        raise InputError("--generations must be ≥ 0")
    data, run = Path(job.data), Path(job.out)
    if not data.is_dir():
        raise MissingInputError(f"--data {data}: no such directory")
    need = ["labeled", cfg.iterate.eval_split]
    if G >= 1 or cfg.iterate.teacher_budget == "student":
        need.append("unlabeled")
    for s in need:
        if not manifest_path(data / s).is_file():
            raise MissingInputError(f"{data / s}: missing (no {s}/{MANIFEST}); prepare the dataset with "
                                    "`mde prepare-kitti` first")
    info = ddp.setup(cfg.train.device)
    t_start = time.perf_counter()

    # --- run.json: refuse a changed config; remember what was asked ---------------------------
    rhash = _run_hash(cfg)
    run_info = read_json_or_empty(run / RUN_FILE)
    if run_info and run_info.get("run_hash") != rhash:
        from mde.train.resume import changed_keys as _changed_keys

        try:
            old = Config.from_dict(run_info.get("config", {})).hashed_dict()
        except InputError:
            old = run_info.get("config", {})
        changed = _changed_keys(old, cfg.hashed_dict())
        raise InputError(
            f"{run} was started with a different config (changed: {', '.join(changed) or 'unknown'}); "
            "rerun with the same config to resume, or use a new --out"
        )
    if info.main:  # temp files of writes a killed run left (run.json, done.json, metrics.json, ...)
        for d in [run, *sorted(run.glob("gen*")), *sorted(run.glob("gen*/pseudo"))]:
            remove_stale_temps(d)
        run_info = {
            "format": "mde-run", "version": 1, "mde_version": __version__,
            "config": cfg.to_dict(), "run_hash": rhash, "data": str(data),
            "generations": max(G, int(run_info.get("generations", 0))),
            "steps": run_info.get("steps", {}), "created": run_info.get("created", time.time()),
        }
        write_json_atomic(run / RUN_FILE, run_info)
    ddp.barrier()

    def record(step: str, **kw: Any) -> None:
        if info.main:
            run_info["steps"][step] = {**run_info["steps"].get(step, {}), **kw}
            write_json_atomic(run / RUN_FILE, run_info)

    labeled = SourceSpec(data / "labeled")
    device = resolve_device(cfg.train.device, info.local_rank)
    rows = split_rows(data)
    results = []
    for g in range(G + 1):
        gcfg, budget = generation_config(cfg, g, rows)
        gdir = run / f"gen{g}"
        name = model_name(g, cfg.iterate.teacher_noise, cfg.iterate.teacher_budget)
        sources = [labeled]
        # --- pseudo-labels of generation g (by the model of g−1) ---------------------------
        if g >= 1:
            pdir = gdir / "pseudo"
            teacher = run / f"gen{g - 1}" / CHECKPOINT
            teacher_sha = read_json_or_empty(run / f"gen{g - 1}" / DONE).get("checkpoint_sha256")

            def pseudo_done() -> bool:
                d = read_json_or_empty(pdir / DONE)
                man = verify_generation(pdir)
                return bool(man and d.get("teacher_sha256") == teacher_sha
                            and d.get("manifest_sha256") == sha256_file(manifest_path(pdir)))

            if _decide(pseudo_done):
                _say(f"gen {g}: pseudo-labels by {model_name(g - 1, cfg.iterate.teacher_noise)} done, kept")
            else:
                _say(f"gen {g}: pseudo-labelling {data / 'unlabeled'} with {teacher}")
                t = time.perf_counter()
                p = cfg.pseudo
                res = pseudo_label(PseudoJob(
                    teacher=teacher, data=data, out=pdir, split="unlabeled", generation=g,
                    batch_size=p.batch_size, shard_rows=p.shard_rows, confidence=p.confidence, mc_passes=p.mc_passes,
                    compression=p.compression, device=cfg.train.device, threads=gcfg.train.threads,
                    progress=cfg.train.progress,
                    overwrite=True, on_shard_written=job.callbacks.on_shard_written,
                ))
                if info.main:
                    write_json_atomic(pdir / DONE, {
                        "step": "pseudo", "generation": g, "teacher": str(teacher), "teacher_sha256": teacher_sha,
                        "fingerprint": res.fingerprint, "manifest_sha256": sha256_file(manifest_path(pdir)),
                    })
                record(f"pseudo-{g}", seconds=round(time.perf_counter() - t, 2), rows=res.rows)
                ddp.barrier()
            sources = [labeled, SourceSpec(data / "unlabeled", depth_from=pdir, weight=gcfg.data.pseudo_weight)]

        # --- training of generation g ----------------------------------------------------
        sources = with_stereo_sources(gcfg, data, sources)
        fp = data_fingerprint(sources)

        def train_done() -> bool:
            d = read_json_or_empty(gdir / DONE)
            ck = gdir / CHECKPOINT
            return bool(d and ck.is_file() and d.get("config_hash") == gcfg.hash()
                        and d.get("data_fingerprint") == fp and d.get("checkpoint_sha256") == sha256_file(ck))

        if _decide(train_done):
            _say(f"gen {g}: {name} trained, kept ({gdir / CHECKPOINT})")
        else:
            _say(f"gen {g}: training {name} from scratch on {' + '.join(_describe(s) for s in sources)} "
                 f"({budget.epochs} epochs × {budget.batches_per_epoch} batches = {budget.steps} steps)")
            t = time.perf_counter()
            tr = train(TrainJob(config=gcfg, sources=sources, out=gdir, val_data=data, name=name, generation=g,
                                train_data=train_data_label(gcfg, g), resume=True,
                                restart_stale=True, on_step=job.callbacks.on_step))
            if info.main:
                write_json_atomic(gdir / DONE, {
                    "step": "train", "generation": g, "name": name, "config_hash": gcfg.hash(),
                    "data_fingerprint": fp, "checkpoint_sha256": tr.sha256, "steps": tr.steps,
                })
            record(f"train-{g}", seconds=round(time.perf_counter() - t, 2), steps=tr.steps,
                   resumed_from=tr.resumed_from)
            ddp.barrier()

        # --- evaluation of generation g on the test split (rank 0) ---------------------------
        ck_sha = read_json_or_empty(gdir / DONE).get("checkpoint_sha256")
        eval_splits = _eval_splits(data, cfg.iterate.eval_split)

        def eval_done() -> bool:
            m = read_json_or_empty(gdir / METRICS)
            return bool(m and m.get("checkpoint_sha256") == ck_sha and
                        m.get("protocols") == list(cfg.iterate.eval_protocols) and
                        _metric_splits(m) == eval_splits)

        if _decide(eval_done):
            _say(f"gen {g}: test metrics kept")
        elif info.main:
            from mde.eval import evaluate, load_predictor

            t = time.perf_counter()
            _say(f"gen {g}: evaluating {name} on {', '.join(str(data / s) for s in eval_splits)}")
            pred = load_predictor(gdir / CHECKPOINT, device=device)
            evs = [evaluate(pred, data, protocols=cfg.iterate.eval_protocols, split=s,
                            batch_size=max(1, cfg.pseudo.batch_size), progress=False) for s in eval_splits]
            write_json_atomic(gdir / METRICS, {"checkpoint_sha256": ck_sha,
                                               "protocols": list(cfg.iterate.eval_protocols),
                                               "splits": eval_splits,
                                               "results": [ev.to_dict() for ev in evs]})
            record(f"eval-{g}", seconds=round(time.perf_counter() - t, 2))
        ddp.barrier()
        results.append(gdir)

    summary: dict[str, Any] = {}
    if info.main:
        summary = write_results(run, G, cfg, note=job.note)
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
    if "splits" in m:
        return list(m["splits"])
    return [Path(m.get("result", {}).get("data_dir", "")).name]


def _metric_results(m: dict[str, Any]) -> list[Any]:
    """The ``EvalResult`` of every GT variant in a ``metrics.json`` (old files: one ``result``)."""
    return [load_eval_result(r) for r in (m["results"] if "results" in m else [m["result"]])]


def _describe(s: SourceSpec) -> str:
    return f"{s.path.name} (pseudo: {s.depth_from})" if s.depth_from else s.path.name


def write_results(run: Path, G: int, cfg: Config, note: str | None = None) -> dict[str, Any]:
    """RUN/results.md + results.json + plots from the generations' metrics.json files."""
    from mde.eval.plots import plot_metrics_per_generation, plot_training_curves
    from mde.eval.tables import build_tables, format_markdown, tables_to_json

    per_gen = [_metric_results(read_json_or_empty(run / f"gen{g}" / METRICS)) for g in range(G + 1)]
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
        f"every model `{cfg.model.name}` trained from scratch; {describe_rule(cfg)}. "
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
