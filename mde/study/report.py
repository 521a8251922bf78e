"""The study's report: per-seed tables, mean ± sd per model, paired differences with 95 %
intervals, a plot per metric across generations with the seed spread, and ``study.json``.

Every table is one (GT variant × protocol) of the runs' evaluation; its caption names the seed
count, the budget rule, the GT and the protocol.
"""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
from typing import Any

from mde.format import write_json_atomic, write_text_atomic
from mde.study.runs import StudyRun
from mde.study.spec import StudySpec, split_model
from mde.study.stats import paired_difference, summarize
from mde.train.budget import describe_rule, generation_configs, split_rows

__all__ = ["collect", "write_report", "SHOWN", "LOWER_IS_BETTER"]

SHOWN = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
HEAD = {"abs_rel": "AbsRel", "sq_rel": "SqRel", "rmse": "RMSE", "rmse_log": "RMSElog",
        "a1": "δ1", "a2": "δ2", "a3": "δ3"}
LOWER_IS_BETTER = {"abs_rel", "sq_rel", "rmse", "rmse_log"}
DIFF_SHOWN = ("abs_rel", "rmse", "a1")


def collect(runs: list[StudyRun]) -> dict[str, dict[str, Any]]:
    """{table id: {"caption", "protocol", "gt_variant", "models": {model: {seed: {metric: value}}}}}
    from every run's results.json."""
    tables: dict[str, dict[str, Any]] = {}
    for r in runs:
        doc = json.loads((r.run_dir / "results.json").read_text())
        for t in doc["tables"]:
            tid = f"{t['gt_variant']}|{t['protocol']}|{t['averaging']}"
            entry = tables.setdefault(tid, {"protocol": t["protocol"], "gt_variant": t["gt_variant"],
                                            "averaging": t["averaging"], "caption": t["caption"], "models": {},
                                            "n_images": t.get("n_images")})
            for g, row in enumerate(t["rows"]):
                entry["models"].setdefault(f"{r.variant}/gen{g}", {})[r.seed] = dict(row["metrics"])
    return tables


def model_steps(runs: list[StudyRun]) -> dict[str, dict[int, int]]:
    """The optimiser steps each model took (its history's last record), per seed."""
    out: dict[str, dict[int, int]] = {}
    for r in runs:
        for g in range(len(r.keys)):
            h = r.run_dir / f"gen{g}" / "history.jsonl"
            if h.is_file():
                lines = h.read_text().splitlines()
                if lines:
                    out.setdefault(f"{r.variant}/gen{g}", {})[r.seed] = int(json.loads(lines[-1])["steps"])
    return out


def _steps_cell(per_seed: dict[int, int]) -> str:
    v = sorted(set(per_seed.values()))
    return "-" if not v else str(v[0]) if len(v) == 1 else f"{v[0]}–{v[-1]}"


def _distinct(models: list[str], runs: list[StudyRun]) -> list[str]:
    """``models`` without those whose content keys (one per seed) repeat an earlier model's."""
    keys: dict[str, dict[int, str]] = {}
    for r in runs:
        for g, k in enumerate(r.keys):
            keys.setdefault(f"{r.variant}/gen{g}", {})[r.seed] = k
    seen: set[tuple[tuple[int, str], ...]] = set()
    out = []
    for m in models:
        sig = tuple(sorted(keys.get(m, {}).items()))
        if sig and sig in seen:
            continue
        seen.add(sig)
        out.append(m)
    return out


def _fmt(x: float | None, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _caption(spec: StudySpec, seeds: list[int], t: dict[str, Any]) -> str:
    eval_caption = t["caption"].split(" · ", 2)
    gt_protocol = " · ".join(eval_caption[:2])
    rest = eval_caption[2] if len(eval_caption) > 2 else ""
    rest = rest.split(" · ", 1)[1] if rest.split(" · ", 1)[0].endswith(("image", "images")) else rest
    return (f"{len(seeds)} seed{'s' if len(seeds) != 1 else ''} ({', '.join(map(str, seeds))}) · "
            f"{describe_rule(spec.base)} · {gt_protocol} · {rest}")


def write_report(spec: StudySpec, seeds: list[int], runs: list[StudyRun], out: Path, data: Path, *,
                 command: str | None = None, seconds_total: float | None = None) -> dict[str, Any]:
    from mde.study.plots import plot_study

    tables = collect(runs)
    if spec.world is not None:
        from mde.study.exact import collect_exact

        exact = collect_exact(runs, data, out / "world")
        if exact is not None:
            tables["exact|full frame|per-image"] = exact
    steps = model_steps(runs)
    comps = spec.resolved_comparisons()
    models = spec.models()
    shown = _distinct(models, runs)
    machine = {"platform": platform.platform(), "python": platform.python_version(),
               "cpus": len(os.sched_getaffinity(0)), "processor": platform.processor() or platform.machine()}
    try:
        import torch

        machine["torch"] = torch.__version__
        machine["device"] = "cuda: " + torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"
    except ImportError:
        pass
    lines = ["# mde study", ""]
    if command:
        lines += ["Regenerate with:", "", "```bash", command, "```", ""]
    lines += [f"Machine: {machine['cpus']} CPU core(s), {machine.get('device', 'cpu')}, {machine['platform']}, "
              f"torch {machine.get('torch', '-')}."
              + (f" Wall time of the calls that trained: {seconds_total / 60:.1f} min." if seconds_total else ""), ""]
    lines += [
             f"Variants: {', '.join(f'`{v.name}` ({v.generations} student generation(s))' for v in spec.variants)}; "
             f"seeds {', '.join(map(str, seeds))}; base model `{spec.base.model.name}`; data `{data}`. "
             "Differences are paired by seed (A − B of the same seed); the interval is the 95 % t interval of "
             "their mean over seeds. For AbsRel, SqRel, RMSE and RMSElog a negative difference means A is better; "
             "for δ1-δ3 a positive one."
             + (" A model that several variants share (the same content key for every seed, e.g. one teacher) is "
                "listed once." if len(shown) < len(models) else ""), ""]
    doc_tables = []
    for tid, t in tables.items():
        cap = _caption(spec, seeds, t)
        lines += [f"## GT `{t['gt_variant']}`, protocol `{t['protocol']}` ({t['averaging']})", "", f"*{cap}*", "",
                  "Mean ± standard deviation over seeds; *steps*: the optimiser steps the model took:", "",
                  "| model | n | steps | " + " | ".join(HEAD[m] for m in SHOWN) + " |",
                  "|---|---:|---:|" + "---:|" * len(SHOWN)]
        summ: dict[str, dict[str, Any]] = {}
        for m in shown:
            per_seed = t["models"].get(m, {})
            if not per_seed:
                continue
            s = {k: summarize([per_seed[sd][k] for sd in sorted(per_seed)]) for k in SHOWN}
            summ[m] = {k: v.to_dict() for k, v in s.items()}
            lines.append(f"| {spec.row_name(m)} | {len(per_seed)} | {_steps_cell(steps.get(m, {}))} | "
                         + " | ".join(f"{s[k].mean:.3f} ± {s[k].std:.3f}" for k in SHOWN) + " |")
        lines += ["", "Per seed (AbsRel / RMSE / δ1):", "",
                  "| model | " + " | ".join(f"seed {sd}" for sd in seeds) + " |", "|---|" + "---:|" * len(seeds)]
        for m in shown:
            per_seed = t["models"].get(m, {})
            if per_seed:
                cells = [" / ".join(_fmt(per_seed[sd].get(k)) for k in ("abs_rel", "rmse", "a1")) if sd in per_seed
                         else "-" for sd in seeds]
                lines.append(f"| {spec.row_name(m)} | " + " | ".join(cells) + " |")
        diffs = []
        if comps:
            lines += ["", "Paired differences (A − B), mean [95 % interval]; * = the interval excludes 0:", "",
                      "| comparison | " + " | ".join(HEAD[m] for m in DIFF_SHOWN) + " | per-seed AbsRel |",
                      "|---|" + "---:|" * len(DIFF_SHOWN) + "---|"]
            for c in comps:
                a, b = t["models"].get(c.a, {}), t["models"].get(c.b, {})
                if not (set(a) & set(b)):
                    continue
                per_metric = {k: paired_difference({s: v[k] for s, v in a.items()}, {s: v[k] for s, v in b.items()})
                              for k in SHOWN}
                diffs.append({"a": c.a, "b": c.b, "label": c.label,
                              "metrics": {k: d.to_dict() for k, d in per_metric.items()}})
                cells = []
                for k in DIFF_SHOWN:
                    d = per_metric[k]
                    ci = f" [{d.low:+.3f}, {d.high:+.3f}]" if d.low is not None and d.high is not None else ""
                    cells.append(f"{d.mean:+.3f}{ci}{' *' if d.excludes_zero else ''}")
                seeds_txt = ", ".join(f"{x:+.3f}" for x in per_metric["abs_rel"].diffs)
                lines.append(f"| {c.label} | " + " | ".join(cells) + f" | {seeds_txt} |")
        doc_tables.append({"id": tid, "gt_variant": t["gt_variant"], "protocol": t["protocol"],
                           "averaging": t["averaging"], "caption": cap, "eval_caption": t["caption"],
                           "per_seed": {m: {str(s): v for s, v in t["models"].get(m, {}).items()} for m in models},
                           "summary": summ, "differences": diffs})
        lines.append("")
    quality: list[dict[str, Any]] = []
    if spec.world is not None:
        lines_q, quality = _pseudo_section(spec, runs, out, data)
        lines += lines_q
    plots = out / "plots"
    plots.mkdir(exist_ok=True)
    plot_paths = []
    if doc_tables:
        first = tables[doc_tables[0]["id"]]
        plot_paths.append(str(plot_study(spec, first, plots / "metrics_per_generation.png",
                                         title=f"{doc_tables[0]['gt_variant']} · {doc_tables[0]['protocol']} · "
                                               f"{len(seeds)} seeds")))
        lines += [f"Plot: `{plot_paths[0]}` (mean per generation, error bar = ±1 sd over seeds, dots = seeds).", ""]
    md = "\n".join(lines) + "\n"
    write_text_atomic(out / "summary.md", md)
    doc = {
        "format": "mde-study", "version": 1, "spec": spec.source, "base_config": spec.base.to_dict(),
        "seeds": seeds, "budget_rule": describe_rule(spec.base), "data": str(data),
        "machine": machine, "command": command, "seconds_total": seconds_total,
        "runs": [{"variant": r.variant, "seed": r.seed, "run_dir": str(r.run_dir), "models": r.keys,
                  "trained": r.trained} for r in runs],
        "rows": {m: spec.row_name(m) for m in models}, "steps": {m: steps.get(m, {}) for m in models},
        "tables": doc_tables, "plots": plot_paths, "pseudo_labels": quality,
    }
    write_json_atomic(out / "study.json", doc)
    return {"markdown": md, "summary_md": str(out / "summary.md"), "study_json": str(out / "study.json"),
            "tables": doc_tables, "plots": plot_paths}


def _pseudo_section(spec: StudySpec, runs: list[StudyRun], out: Path, data: Path
                    ) -> tuple[list[str], list[dict[str, Any]]]:
    """Pseudo-label error against the synthetic world's exact depth per generation, by row
    band, and the GT share of a student's loss pixels."""
    from mde.study.pseudo_quality import BANDS, loss_pixel_shares, pseudo_label_quality

    rows: list[dict[str, Any]] = []
    train_rows = split_rows(data)
    for r in runs:
        for g in range(1, len(r.keys)):
            pdir = r.run_dir / f"gen{g}" / "pseudo"
            # one label set per teacher (students of one teacher read the same labels)
            if (pdir / "manifest.json").is_file() and not any(x["teacher"] == r.keys[g - 1] for x in rows):
                cfg = spec.variant(r.variant).config(spec.base, r.seed)
                gl = generation_configs(cfg, train_rows, g)[g][0].loss
                select = None if gl.confidence == "off" else (gl.confidence, float(gl.confidence_threshold),
                                                              float(gl.confidence_keep))
                q = pseudo_label_quality(pdir, out / "world", select)
                q.update(variant=r.variant, seed=r.seed, generation=g, model=r.keys[g], teacher=r.keys[g - 1],
                         shares=loss_pixel_shares(data, pdir))
                rows.append(q)
    if not rows:
        return [], rows
    lines = ["## Pseudo-labels against the exact depth", "",
             "AbsRel of each generation's pseudo-labels (made by generation g − 1) against the synthetic "
             "world's exact depth (0 < d ≤ 80 m), over the frame and by row band; the GT share is that of "
             "a student's pooled loss pixels per epoch (labeled images × GT pixels against unlabeled "
             "images × pseudo-label pixels). *kept*: over the pixels the student's loss.confidence keeps "
             "(threshold, keep; weighted by the confidence for weight), with their share of the valid pixels.", "",
             "| variant | seed | gen | all | " + " | ".join(b for b, _, _ in BANDS)
             + " | kept (share) | GT share of loss pixels |",
             "|---|---:|---:|---:|" + "---:|" * len(BANDS) + "---:|---:|"]
    for q in sorted(rows, key=lambda x: (x["variant"], x["generation"], x["seed"])):
        bands = " | ".join(_fmt(q["bands"][b]["abs_rel"]) for b, _, _ in BANDS)
        k = q.get("kept")
        kept = "—" if not k or k["abs_rel"] is None else f"{_fmt(k['abs_rel'])} ({100 * k['share']:.0f} %)"
        lines.append(f"| {q['variant']} | {q['seed']} | {q['generation']} | {_fmt(q['all']['abs_rel'])} | {bands} | "
                     f"{kept} | {100 * q['shares']['gt_share_of_loss_pixels']:.1f} % |")
    lines += _pseudo_summary(spec, rows)
    sh = rows[0]["shares"]
    lines += ["", f"Per epoch a student sees {sh['labeled_images']} labeled images with "
                  f"{sh['gt_pixels_per_image']:.0f} GT pixels each and {sh['unlabeled_images']} pseudo-labelled "
                  f"images with {sh['pseudo_pixels_per_image']:.0f} pixels each: GT images are "
                  f"{100 * sh['gt_share_of_images']:.1f} % of the images but "
                  f"{100 * sh['gt_share_of_loss_pixels']:.1f} % of the loss pixels.", ""]
    return lines, rows


def _pseudo_summary(spec: StudySpec, rows: list[dict[str, Any]]) -> list[str]:
    """Each label set's AbsRel per band over seeds (mean [95 % interval]) and its paired
    difference from the first label set (the study's first variant's teacher)."""
    from mde.study.pseudo_quality import BANDS

    cols = ["all", *(b for b, _, _ in BANDS)]
    sets: dict[tuple[str, int], dict[str, dict[int, float]]] = {}
    for q in rows:
        per = sets.setdefault((q["variant"], q["generation"]), {c: {} for c in cols})
        for c in cols:
            v = (q["all"] if c == "all" else q["bands"][c])["abs_rel"]
            if v is not None:
                per[c][q["seed"]] = v
    if not sets:
        return []

    def cell(d: Any) -> str:
        ci = f" [{d.low:+.3f}, {d.high:+.3f}]" if d.low is not None else ""
        return f"{d.mean:+.3f}{ci}{' *' if d.excludes_zero else ''}"

    def name(v: str, g: int) -> str:
        return f"labels of {spec.row_name(f'{v}/gen{g - 1}')}"

    out = ["", "Pseudo-label AbsRel per label set, mean [95 % interval] over seeds; differences from the first "
               "set paired by seed (* = the interval excludes 0):", "",
           "| labels | seeds | " + " | ".join(cols) + " |", "|---|---:|" + "---:|" * len(cols)]
    for (v, g), per in sets.items():
        cells = []
        for c in cols:
            vals = list(per[c].values())
            sm = summarize(vals) if vals else None
            half = paired_difference(per[c], {k: 0.0 for k in per[c]}) if len(vals) > 1 else None
            cells.append("-" if sm is None else f"{sm.mean:.3f}" + (
                f" [{half.low:.3f}, {half.high:.3f}]" if half is not None and half.low is not None else ""))
        out.append(f"| {name(v, g)} | {len(per['all'])} | " + " | ".join(cells) + " |")
    (v0, g0), ref = next(iter(sets.items()))
    for (v, g), per in list(sets.items())[1:]:
        diffs = [cell(paired_difference(per[c], ref[c])) if set(per[c]) & set(ref[c]) else "-" for c in cols]
        out.append(f"| {name(v, g)} − {name(v0, g0)} | | " + " | ".join(diffs) + " |")
    return out


def chains(spec: StudySpec) -> dict[str, list[str]]:
    """Models grouped by variant, in generation order (for the per-generation plot)."""
    out: dict[str, list[str]] = {}
    for m in spec.models():
        v, _ = split_model(m)
        out.setdefault(v, []).append(m)
    return out
