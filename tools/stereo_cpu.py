#!/usr/bin/env python
"""Stereo self-supervision against lidar supervision on the synthetic world, on CPU (issue 14).

One world, one prepared dataset: every train drive but one is the training split (both
cameras, raw lidar GT = camera z), one drive is val, four unseen drives are test. Per seed
three models train the same steps at the same batch size on the same frames:

* ``Mod. Monodepth Eff. (B0)``        monodepth-effnet-b0,      train.objective = stereo (pairs)
* ``Mod. Monodepth Eff.&ASPP (B0)``   monodepth-effnet-b0-wasp, train.objective = stereo (pairs)
* ``Supervised on lidar (B0)``        effnet-b0-wasp, SILog on the lidar depth of the same rows

The stereo models read no depth; their depth is f·B/disparity with the baseline of the world's
calibration (mde.scoring.stereo_depth). Scored on the test drives' left frames at native size
against the **exact depth** the renderer used (full frame, every pixel with 1e-3 < Z < 80 m,
no median scaling), and with ``mde evaluate``'s Garg crop against the annotated and the raw
lidar GT. Also the Spearman rank correlation with the exact depth (mean over frames).

Writes OUT/results.json and a markdown report (``--md``, default OUT/stereo-cpu.md) whose
first line is the command that regenerates it. The last stdout line is one JSON object.

    PYTHONPATH=. .venv/bin/python tools/stereo_cpu.py --out /tmp/stereo-cpu \\
        --md docs/results/stereo-cpu.md                  # 3 seeds, ~25 min on 2 cores
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import shlex
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

MODELS = {
    "stereo-monodepth": ("Mod. Monodepth Eff. (B0)", "monodepth-effnet-b0", "stereo"),
    "stereo-wasp": ("Mod. Monodepth Eff.&ASPP (B0)", "monodepth-effnet-b0-wasp", "stereo"),
    "lidar": ("Supervised on lidar (B0)", "effnet-b0-wasp", "supervised"),
}
METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1")


def _log(msg: str) -> None:
    print(f"[stereo_cpu] {msg}", file=sys.stderr, flush=True)


def make_data(out: Path, size: tuple[int, int], drives: int, frames: int) -> Path:
    """The world and its dataset (resumable: both steps skip what exists)."""
    from mde.kitti.prepare import PrepareConfig, prepare
    from mde.synthetic import make_synthetic

    world = out / "world"
    info = make_synthetic(world, drives=drives, frames=frames, seed=0, annotated=True, progress=False)
    train = [f"{info.date}/{d}" for d in info.train_drives]
    prepare(PrepareConfig(
        raw=world, out=out / "data", annotated=world / "data_depth_annotated",
        train_split=str(info.split_files["train"]), test_split=str(info.split_files["test"]),
        image_size=size, labeled_drives=train[:-1], val_drives=train[-1:], train_gt="raw", test_gt="both",
        shard_rows=64, progress=False, workers=2, sides=("l", "r"),
    ))
    return out / "data"


def config(key: str, seed: int, size: tuple[int, int], epochs: int, steps: int) -> dict[str, Any]:
    _, name, objective = MODELS[key]
    return {
        "model": {"name": name, "wasp_rates": [1, 1, 1]},  # the /32 map is 2×4 at 64×128 (see the demo preset)
        "data": {"input_size": list(size), "val_limit": 16, "threads": 1},
        "optim": {"lr": 1e-3, "lr_decay_start": int(epochs * 0.6), "lr_decay_every": max(1, epochs // 5)},
        "train": {"epochs": epochs, "steps_per_epoch": steps, "batch_size": 4, "seed": seed, "threads": 1,
                  "progress": False, "objective": objective, "log_every": 10},
    }


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra = np.argsort(np.argsort(a, kind="stable"), kind="stable").astype(np.float64)
    rb = np.argsort(np.argsort(b, kind="stable"), kind="stable").astype(np.float64)
    return float(np.corrcoef(ra, rb)[0, 1])


def score_exact(ckpt: Path, data: Path, world: Path) -> dict[str, float]:
    """Metrics against the exact depth on the test split's left frames, full frame."""
    from mde.predictor import load_predictor
    from mde.scoring.metrics import compute_metrics
    from mde.scoring.resize import resize_bilinear
    from mde.scoring.stereo_depth import depth_predictor
    from mde.scoring.testset import iter_test_rows
    from mde.study.pseudo_quality import exact_depth

    pred = load_predictor(ckpt)
    to_depth = depth_predictor(pred, data / "test") if pred.kind == "disparity" else None
    rows, ranks = [], []
    for row in iter_test_rows(data, "test"):
        if not row["key"].endswith(" l"):
            continue
        shape = (int(row["height"]), int(row["width"]))
        ex = exact_depth(world, row["key"], shape)
        assert ex is not None, row["key"]
        # the test GT is stored at the native size, so the GT grid is the exact depth's
        z = to_depth([row])[0] if to_depth is not None else resize_bilinear(pred.predict(row["image"]), shape)
        m = compute_metrics(z, np.nan_to_num(ex, nan=0.0, posinf=0.0))
        assert m is not None
        rows.append(m)
        ok = np.isfinite(ex) & (ex > 1e-3) & (ex < 80)
        ranks.append(spearman(z[ok], ex[ok]))
    means = {k: float(np.mean([r[k] for r in rows])) for k in METRICS}
    means["spearman"] = float(np.mean(ranks))
    means["n"] = len(rows)
    return means


def run_one(key: str, seed: int, out: Path, data: Path, size: tuple[int, int], epochs: int,
            steps: int) -> dict[str, Any]:
    """Train (or resume) one model, then score it (in a worker process)."""
    import warnings

    from mde.eval.evaluate import evaluate
    from mde.predictor import load_predictor
    from mde.train.config import Config
    from mde.train.data import SourceSpec
    from mde.train.loop import TrainJob, train

    warnings.filterwarnings("ignore", message=".*WASP rates.*")
    label = MODELS[key][0]
    cfg = Config.from_dict(config(key, seed, size, epochs, steps))
    run = out / "runs" / f"{key}-s{seed}"
    t = time.perf_counter()
    res = train(TrainJob(config=cfg, sources=[SourceSpec(data / "labeled")], out=run, val_data=data, name=label,
                         train_data="stereo pairs" if MODELS[key][2] == "stereo" else "lidar"))
    seconds = time.perf_counter() - t
    scores: dict[str, Any] = {"exact": score_exact(res.checkpoint, data, out / "world")}
    pred = load_predictor(res.checkpoint)
    for split, gt in (("test-annotated", "annotated"), ("test", "raw")):
        r = evaluate(pred, data, split=split, protocols=("garg",))
        scores[gt] = {k: float(r.protocols["garg"].metrics[k]) for k in METRICS} | {"n": r.protocols["garg"].n_images}
    curve = [h.get("appearance") for h in res.history]
    _log(f"{label} seed {seed}: {res.steps} steps in {seconds:.0f} s, exact AbsRel {scores['exact']['abs_rel']:.3f}")
    return {"model": key, "seed": seed, "steps": res.steps, "train_seconds": seconds, "scores": scores,
            "photometric": curve, "loss": [h["loss"] for h in res.history]}


def _interval(vals: list[float]) -> tuple[float, float]:
    from mde.study.stats import summarize, t_quantile_975

    s = summarize(vals)
    half = t_quantile_975(s.n - 1) * s.std / np.sqrt(s.n) if s.n > 1 else float("nan")
    return s.mean, half


def report(results: list[dict[str, Any]], seeds: list[int], epochs: int, steps: int, cmd: str,
           size: tuple[int, int], counts: dict[str, int], wall: float) -> tuple[str, dict[str, Any]]:
    from mde.study.stats import paired_difference

    by = {(r["model"], r["seed"]): r for r in results}

    def vals(key: str, gt: str, metric: str) -> dict[int, float]:
        return {s: by[(key, s)]["scores"][gt][metric] for s in seeds}

    def cell(key: str, gt: str, metric: str) -> str:
        m, h = _interval(list(vals(key, gt, metric).values()))
        return f"{m:.3f} ± {h:.3f}" if np.isfinite(h) else f"{m:.3f}"

    n_exact = by[(next(iter(MODELS)), seeds[0])]["scores"]["exact"]["n"]
    n_ann = by[(next(iter(MODELS)), seeds[0])]["scores"]["annotated"]["n"]
    n_raw = by[(next(iter(MODELS)), seeds[0])]["scores"]["raw"]["n"]
    lines = [
        f"<!-- regenerate: {cmd} -->",
        "# Stereo self-supervision vs lidar supervision on the synthetic world (CPU)",
        "",
        f"Command: `{cmd}`",
        "",
        f"**Setup.** {len(seeds)} seeds ({', '.join(map(str, seeds))}); budget rule: equal epochs, {epochs} "
        f"of at most {steps} steps of batch 4 (an epoch ends early when the data runs out: "
        + ", ".join(f"{MODELS[k][0]} {sorted({r['steps'] for r in results if r['model'] == k})[0]} steps"
                    for k in MODELS)
        + f"); B0 at {size[0]}×{size[1]}; the same training frames "
        f"for all ({counts.get('labeled', 0)} rows, {counts.get('labeled', 0) // 2} stereo pairs, from every "
        "train drive of the world but one, which is val). Stereo models read no "
        "depth; their depth is f·B/disparity with the world's calibrated baseline (no median scaling). "
        "Every model trains at lr 1e-3 (the demo's, not the thesis's 1e-4), halved from 60 % of the epochs; "
        "the stereo models with Monodepth's augmentation (flip-swap, colour block), the lidar model without "
        "augmentation (a plain model's `auto`) and without noise. "
        "Test: the 4 unseen drives. Each cell is the mean over seeds ± the half-width of its 95 % t interval. "
        f"Wall time {wall / 60:.1f} min on 2 cores (two models at a time, one torch thread each).",
        "",
        "| model | train data | exact AbsRel | exact RMSE | exact δ1 | Spearman | annotated AbsRel | "
        "annotated RMSE | raw AbsRel | raw RMSE |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, (label, _, obj) in MODELS.items():
        lines.append(f"| {label} | {'stereo pairs' if obj == 'stereo' else 'lidar GT'} | "
                     f"{cell(key, 'exact', 'abs_rel')} | {cell(key, 'exact', 'rmse')} | {cell(key, 'exact', 'a1')} | "
                     f"{cell(key, 'exact', 'spearman')} | {cell(key, 'annotated', 'abs_rel')} | "
                     f"{cell(key, 'annotated', 'rmse')} | {cell(key, 'raw', 'abs_rel')} | {cell(key, 'raw', 'rmse')} |")
    lines += [
        "",
        f"GT and protocol: *exact* = the renderer's depth, {n_exact} left test frames at 375×1242, full frame, "
        "every pixel with 1e-3 < Z < 80 m, metrics per image then averaged; *annotated* / *raw* = `mde evaluate` "
        f"with the Garg crop, cap 80 m, on the annotated GT ({n_ann} frames) and the raw lidar GT "
        f"({n_raw} frames), no median scaling.",
        "",
        "**Paired differences** (stereo − supervised on lidar, per seed; mean [95 % t interval]):",
        "",
        "| model | exact AbsRel | exact RMSE | annotated AbsRel | raw AbsRel |",
        "|---|---|---|---|---|",
    ]
    diffs: dict[str, Any] = {}
    for key in ("stereo-monodepth", "stereo-wasp"):
        row = [MODELS[key][0]]
        for gt, metric in (("exact", "abs_rel"), ("exact", "rmse"), ("annotated", "abs_rel"), ("raw", "abs_rel")):
            d = paired_difference(vals(key, gt, metric), vals("lidar", gt, metric))
            diffs[f"{key}-lidar/{gt}/{metric}"] = d.to_dict()
            row.append(f"{d.mean:+.3f} [{d.low:+.3f}, {d.high:+.3f}]" if d.low is not None else f"{d.mean:+.3f}")
        lines.append("| " + " | ".join(row) + " |")
    # the photometric loss curve (Σ over 4 scales × 2 views of α·DSSIM + (1−α)·L1), mean over seeds
    n_ep = len(by[("stereo-wasp", seeds[0])]["photometric"])
    marks = sorted({e for e in (1, 2, n_ep // 4, n_ep // 2, 3 * n_ep // 4, n_ep) if 1 <= e <= n_ep})
    lines += [
        "",
        "**Photometric loss** per epoch (the appearance term summed over 4 scales × 2 views, mean over the "
        "epoch's steps and over seeds):",
        "",
        "| model | " + " | ".join(f"epoch {e}" for e in marks) + " |",
        "|---|" + "---|" * len(marks),
    ]
    curves = {}
    for key in ("stereo-monodepth", "stereo-wasp"):
        c = np.mean([by[(key, s)]["photometric"] for s in seeds], axis=0)
        curves[key] = [float(x) for x in c]
        lines.append(f"| {MODELS[key][0]} | " + " | ".join(f"{c[e - 1]:.3f}" for e in marks) + " |")
    return "\n".join(lines) + "\n", {"diffs": diffs, "photometric_curves": curves}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="work directory (resumable)")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--size", default="64x128")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--steps-per-epoch", type=int, default=30)
    p.add_argument("--drives", type=int, default=17)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--jobs", type=int, default=2, help="models trained at once (one torch thread each)")
    p.add_argument("--md", type=Path, default=None, help="markdown report (default OUT/stereo-cpu.md)")
    p.add_argument("--report-only", action="store_true", help="rewrite the report from OUT/results.json")
    a = p.parse_args(argv)
    args = [x for x in (argv if argv is not None else sys.argv[1:]) if x != "--report-only"]
    cmd = "PYTHONPATH=. .venv/bin/python tools/stereo_cpu.py " + " ".join(shlex.quote(x) for x in args)
    seeds = [int(s) for s in a.seeds.split(",")]
    h, w = (int(v) for v in a.size.lower().split("x"))
    size = (h, w)
    t0 = time.perf_counter()
    if a.report_only:
        prev = json.loads((a.out / "results.json").read_text())
        results, wall = prev["results"], float(prev["wall_s"])
        counts = json.loads((a.out / "data" / "prepare.json").read_text())["counts"]
    else:
        data = make_data(a.out, size, a.drives, a.frames)  # type: ignore[arg-type]
        counts = json.loads((data / "prepare.json").read_text())["counts"]
        _log(f"data ready in {time.perf_counter() - t0:.0f} s: {counts}")
        jobs = [(k, s) for s in seeds for k in MODELS]
        with ProcessPoolExecutor(max_workers=a.jobs, mp_context=mp.get_context("spawn")) as ex:
            futs = [ex.submit(run_one, k, s, a.out, data, size, a.epochs, a.steps_per_epoch) for k, s in jobs]
            results = [f.result() for f in futs]
        wall = time.perf_counter() - t0
    md, extra = report(results, seeds, a.epochs, a.steps_per_epoch, cmd, size, counts, wall)  # type: ignore[arg-type]
    md_path = a.md or a.out / "stereo-cpu.md"
    md_path.parent.mkdir(parents=True, exist_ok=True)
    md_path.write_text(md)
    summary = {"bench": "stereo_cpu", "seeds": seeds, "epochs": a.epochs, "steps_per_epoch": a.steps_per_epoch,
               "size": list(size),
               "wall_s": round(wall, 1), "results": results, **extra}
    (a.out / "results.json").write_text(json.dumps(summary, indent=1))
    print(md)
    print(json.dumps({k: v for k, v in summary.items() if k != "results"}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
