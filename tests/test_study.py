"""mde study (issue 12): the seed statistics against hand-computed values, the budget rule, a
2-variant × 2-seed study that shares its teacher, resumes after SIGKILL without recomputing
finished models, and captions that name seeds, budget rule, GT and protocol."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mde.study.stats import paired_difference, summarize, t_quantile_975
from mde.train.budget import TrainRows, epoch_batches, generation_config
from mde.train.config import load_config

ROOT = Path(__file__).resolve().parents[1]


# --- statistics ----------------------------------------------------------------------------------

def test_paired_difference_by_hand():
    # a − b per seed: 0.1−0.3, 0.2−0.25, 0.4−0.5 = −0.2, −0.05, −0.1 → mean −0.11667,
    # sd √(((−0.08333)² + 0.06667² + 0.01667²)/2) = √(0.0116667/2) = 0.0763763,
    # t interval: mean ± 4.303 · sd/√3 = ±0.189737.
    a, b = {0: 0.1, 1: 0.2, 2: 0.4, 7: 9.0}, {0: 0.3, 1: 0.25, 2: 0.5}
    d = paired_difference(a, b)
    assert d.seeds == [0, 1, 2]  # seed 7 has no partner
    assert d.diffs == pytest.approx([-0.2, -0.05, -0.1])
    assert d.mean == pytest.approx(-0.1166667, abs=1e-6)
    assert d.std == pytest.approx(0.0763763, abs=1e-6)
    assert d.low == pytest.approx(-0.1166667 - 0.189737, abs=1e-5)
    assert d.high == pytest.approx(-0.1166667 + 0.189737, abs=1e-5)
    assert not d.excludes_zero  # 3 seeds, this spread: the interval straddles 0
    tight = paired_difference({0: 1.0, 1: 1.1, 2: 1.2}, {0: 0.5, 1: 0.6, 2: 0.7})
    assert tight.std == pytest.approx(0.0, abs=1e-12) and tight.excludes_zero and tight.low == pytest.approx(0.5)
    one = paired_difference({3: 1.0}, {3: 0.25})
    assert one.mean == 0.75 and one.low is None and not one.excludes_zero
    boot = paired_difference(a, b, method="bootstrap", resamples=2000)
    # The percentile bootstrap of 3 values stays inside their range.
    assert -0.2 - 1e-12 <= boot.low <= boot.mean <= boot.high <= -0.05 + 1e-12
    with pytest.raises(ValueError):
        paired_difference({0: 1.0}, {1: 1.0})


def test_summary_and_t_table():
    s = summarize([2.0, 4.0, 9.0])
    assert s.mean == 5.0 and s.std == pytest.approx(math.sqrt(13.0))
    assert summarize([3.0]).std == 0.0
    assert t_quantile_975(1) == 12.706 and t_quantile_975(2) == 4.303 and t_quantile_975(30) == 2.042
    assert abs(t_quantile_975(60) - 2.000) < 0.003 and abs(t_quantile_975(1000) - 1.962) < 0.003


# --- the budget rule --------------------------------------------------------------------------------

def test_budget_rules():
    rows = TrainRows(labeled=24, unlabeled=150)
    cfg = load_config("cpu-study")
    t, tb = generation_config(cfg, 0, rows)
    s1, sb = generation_config(cfg, 1, rows)
    assert (tb.epochs, tb.batches_per_epoch) == (8, 6)  # 24 // 4
    assert (sb.epochs, sb.batches_per_epoch) == (8, 43)  # 174 // 4: the thesis rule, ~7× the steps
    # Equal-budget control: 344 student steps ≈ 57 teacher epochs of 6 (342 steps, within half an
    # epoch); the schedule stretches by 57/8 (decay from epoch 5 → 36, every 1 → 7).
    eq = cfg.replace({"iterate": {"teacher_budget": "student"}})
    e, eb = generation_config(eq, 0, rows)
    assert (eb.epochs, eb.batches_per_epoch, eb.steps) == (57, 6, 342) and abs(eb.steps - sb.steps) <= 3
    assert (e.optim.lr_decay_start, e.optim.lr_decay_every) == (36, 7)
    # exact when the student's steps are a multiple of the teacher's batches
    e2, eb2 = generation_config(eq, 0, TrainRows(labeled=24, unlabeled=144))
    assert eb2.steps == generation_config(cfg, 1, TrainRows(labeled=24, unlabeled=144))[1].steps == 336
    assert e.hash() != t.hash()
    # budget = steps: the student takes the teacher's steps.
    st = cfg.replace({"train": {"budget": "steps"}})
    s2, s2b = generation_config(st, 1, rows)
    assert s2b.steps == tb.steps and s2.train.steps_per_epoch == 6
    assert epoch_batches(10, 4, None) == 2 and epoch_batches(100, 4, 3) == 3
    # New keys at their default leave every existing config's dict (and hash) as it was.
    assert "budget" not in cfg.to_dict()["train"] and "teacher_budget" not in cfg.to_dict()["iterate"]
    assert st.to_dict()["train"]["budget"] == "steps"


def test_equal_budget_needs_unlabeled():
    from mde.errors import InputError

    cfg = load_config("cpu-study", ["iterate.teacher_budget=student"])
    with pytest.raises(InputError, match="unlabeled"):
        generation_config(cfg, 0, TrainRows(labeled=24, unlabeled=0))


# --- a tiny study end to end ------------------------------------------------------------------------

TINY_STUDY_BASE = {
    "data": {"input_size": None, "val_limit": 4},
    "train": {"epochs": 1, "steps_per_epoch": 2, "progress": False, "log_every": 1},
    "pseudo": {"batch_size": 4, "shard_rows": 8},
    "iterate": {"eval_protocols": ["garg"], "student": {"train": {"steps_per_epoch": 2}}},
}


def tiny_spec(data: Path) -> dict:
    # Two variants with the same noisy teacher: "noisy" (teacher + 1 student) and "teacher-only".
    return {
        "base": "tiny", "set": TINY_STUDY_BASE, "generations": 1, "data": {"path": str(data)},
        "variants": {"noisy": {}, "teacher-only": {"generations": 0}},
    }


def env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    e["PYTHONWARNINGS"] = "ignore"
    e.setdefault("OMP_NUM_THREADS", "2")
    return e


def test_study_shares_teachers_reports_and_resumes_after_sigkill(tiny_data: Path, tmp_path: Path, full: bool):
    # Full size: two seeds (different teachers per seed, a paired difference of two); by default
    # one seed, which still shares its teacher between variants, resumes and reports.
    seeds = (0, 1) if full else (0,)
    spec_file = tmp_path / "study.json"
    spec_file.write_text(json.dumps(tiny_spec(tiny_data)))
    out = tmp_path / "study"
    cmd = [sys.executable, "-m", "mde.cli", "study", "--config", str(spec_file), "--seeds", ",".join(map(str, seeds)),
           "--out", str(out), "--no-progress"]
    # Kill the first call once its first model is finished (its done marker exists), then rerun.
    p = subprocess.Popen(cmd, cwd=tmp_path, env=env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         start_new_session=True)
    deadline = time.time() + 300
    killed = False
    while p.poll() is None and time.time() < deadline:
        if any((d / "metrics.json").is_file() for d in (out / "models").glob("*")) if (out / "models").is_dir() else False:
            os.killpg(p.pid, signal.SIGKILL)
            killed = True
            break
        time.sleep(0.2)
    p.wait(timeout=60)
    assert killed, "the study finished before it could be killed (or never wrote a model)"
    finished = {d.name: (d / "checkpoint.safetensors").stat().st_mtime_ns for d in (out / "models").glob("*")
                if (d / "metrics.json").is_file()}
    assert finished
    r = subprocess.run(cmd, cwd=tmp_path, env=env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    # Finished models were not recomputed by the rerun.
    for k, mtime in finished.items():
        assert (out / "models" / k / "checkpoint.safetensors").stat().st_mtime_ns == mtime
    doc = json.loads((out / "study.json").read_text())
    # Per seed (noisy: teacher + student; teacher-only: the same teacher) 2 models, not 3.
    n_models = 2 * len(seeds)
    models = {k for run in doc["runs"] for k in run["models"]}
    assert len(models) == n_models and len(list((out / "models").glob("*"))) == n_models
    runs = {(r["variant"], r["seed"]): r for r in doc["runs"]}
    for s in seeds:
        assert runs[("noisy", s)]["models"][0] == runs[("teacher-only", s)]["models"][0]
    if len(seeds) > 1:
        assert runs[("noisy", 0)]["models"][0] != runs[("noisy", 1)]["models"][0]
    # Trainings over both calls: each model once (counted from the runs' records).
    trainings = 0
    for run in doc["runs"]:
        steps = json.loads((Path(run["run_dir"]) / "run.json").read_text())["steps"]
        trainings += sum(1 for k in steps if k.startswith("train-"))
    assert trainings == n_models
    # A third call trains nothing.
    r3 = subprocess.run(cmd, cwd=tmp_path, env=env(), capture_output=True, text=True, timeout=600)
    assert r3.returncode == 0 and "0 model(s) trained by this call" in r3.stdout
    # The report: captions with seeds, budget rule, GT and protocol; a paired difference per seed.
    md = (out / "summary.md").read_text()
    t = doc["tables"][0]
    want_seeds = "2 seeds (0, 1)" if len(seeds) > 1 else "1 seed (0)"
    assert t["caption"].startswith(want_seeds) and "budget rule `epochs`" in t["caption"]
    assert "GT `annotated`" in t["caption"] and "protocol `garg`" in t["caption"]
    assert t["caption"] in md
    diff = next(d for d in t["differences"] if d["a"] == "noisy/gen1" and d["b"] == "noisy/gen0")
    per_seed = t["per_seed"]
    assert len(diff["metrics"]["abs_rel"]["diffs"]) == len(seeds)
    for i, s in enumerate(seeds):
        want = per_seed["noisy/gen1"][str(s)]["abs_rel"] - per_seed["noisy/gen0"][str(s)]["abs_rel"]
        assert diff["metrics"]["abs_rel"]["diffs"][i] == pytest.approx(want)
    assert (out / "plots" / "metrics_per_generation.png").stat().st_size > 1000


def test_study_spec_errors(tmp_path: Path):
    from mde.errors import ConfigError
    from mde.study.spec import load_study

    with pytest.raises(ConfigError, match="no data"):
        load_study({"base": "tiny", "variants": {"a": {}}})
    with pytest.raises(ConfigError, match="unknown keys"):
        load_study({"base": "tiny", "variants": {"a": {"sett": {}}}, "data": {"path": "x"}})
    with pytest.raises(ConfigError, match="unknown key 'epoch'"):
        load_study({"base": "tiny", "variants": {"a": {"set": {"train": {"epoch": 1}}}}, "data": {"path": "x"}})
    with pytest.raises(ConfigError, match="not a model of the study"):
        load_study({"base": "tiny", "variants": {"a": {}}, "data": {"path": "x"},
                    "comparisons": [{"a": "a/gen5", "b": "a/gen0"}]})
    spec = load_study("cpu-study")
    labels = [c.label for c in spec.resolved_comparisons()]
    assert labels == ["Noisy-Teacher − Teacher", "Student-1 − Noisy-Teacher", "Student-2 − Student-1",
                      "Student-1 − Noisy-Teacher (equal budget)"]
    assert load_study("thesis-study", data=tmp_path).data_path == tmp_path


def test_variants_subset_keeps_its_rows_and_comparisons():
    from mde.errors import ConfigError
    from mde.study.cli import STUDY_PRESET_NAMES
    from mde.study.spec import STUDY_PRESETS, load_study

    assert set(STUDY_PRESET_NAMES) == set(STUDY_PRESETS)  # --help lists every preset
    full = load_study("cpu-hybrid")
    sub = full.select(["lidar", "hybrid"])
    assert [v.name for v in sub.variants] == ["lidar", "hybrid"]
    assert set(sub.rows) == {"lidar/gen0", "lidar/gen1", "hybrid/gen0", "hybrid/gen1"}
    pairs = {(c.a, c.b) for c in sub.resolved_comparisons()}
    assert pairs == {("lidar/gen1", "lidar/gen0"), ("hybrid/gen0", "lidar/gen0"), ("hybrid/gen1", "hybrid/gen0")}
    assert len(full.resolved_comparisons()) > len(pairs)  # the full study is untouched
    with pytest.raises(ConfigError, match="no variant 'nope'"):
        full.select(["lidar", "nope"])


def test_pseudo_label_quality_against_exact_depth(tmp_path: Path):
    """Pseudo-labels 10 % too far everywhere except the top third, 50 % too far there: the
    scores recover both, per band and over the frame; the GT share counts pixels."""
    from mde import _native
    from mde.format import Manifest, ShardEntry, sha256_file
    from mde.study.pseudo_quality import pseudo_label_quality

    h, w = 12, 24
    world = tmp_path / "world"
    exact = np.linspace(5.0, 40.0, h * w, dtype=np.float32).reshape(h, w)
    keys = []
    for f in range(3):
        d = world / "2011_09_26" / "2011_09_26_drive_1001_sync" / "dense_depth" / "image_02"
        d.mkdir(parents=True, exist_ok=True)
        # the exact map at twice the label resolution: nearest sampling at pixel centres
        np.save(d / f"{f:010d}.npy", np.repeat(np.repeat(exact, 2, 0), 2, 1))
        keys.append(f"2011_09_26/2011_09_26_drive_1001_sync {f:010d} l")
    pred = exact * 1.1
    pred[:4] = exact[:4] * 1.5
    pdir = tmp_path / "pseudo"
    pdir.mkdir()
    wr = _native.PseudoWriter(str(pdir / "p.arrow"), h, w, compression="zstd")
    wr.write(keys, np.stack([pred] * 3))
    rows = wr.finish()
    Manifest(rows=rows, complete=True, shards=[ShardEntry(file="p.arrow", rows=rows, sha256=sha256_file(pdir / "p.arrow"),
                                                          bytes=(pdir / "p.arrow").stat().st_size)]).write_atomic(pdir)
    q = pseudo_label_quality(pdir, world)
    assert q["images"] == 3
    assert q["bands"]["top third"]["abs_rel"] == pytest.approx(0.5, abs=0.01)
    assert q["bands"]["middle third"]["abs_rel"] == pytest.approx(0.1, abs=0.01)
    assert q["bands"]["bottom third"]["abs_rel"] == pytest.approx(0.1, abs=0.01)
    assert q["all"]["abs_rel"] == pytest.approx((0.5 + 0.1 + 0.1) / 3, abs=0.01)


def test_lever_variants_share_one_teacher_per_seed(tiny_data: Path):
    """cpu-levers puts every lever in the student overlay: the teachers' keys agree, the
    students' differ (so a study trains one teacher per seed for all of them)."""
    from mde.study.runner import model_keys
    from mde.study.spec import load_study

    spec = load_study("cpu-levers", data=tiny_data, overrides=["data.input_size=null"])
    keys = {v.name: model_keys(v.config(spec.base, 0), tiny_data) for v in spec.variants}
    budget = [n for n in keys if n == "equal-budget" or n.startswith("budget-teacher")]
    levers = [n for n in keys if n not in budget]
    assert len({keys[n][0] for n in levers}) == 1
    assert len({keys[n][0] for n in budget}) == 1  # the converged-teacher chains reuse the control
    students = [n for n in keys if len(keys[n]) > 1]
    assert len({keys[n][1] for n in students}) == len(students)
    assert keys["equal-budget"][0] != keys["thesis"][0]
    assert [c.label for c in spec.resolved_comparisons()][0] == "Student-1 (thesis) − Noisy-Teacher"
