"""End-to-end tests of ``mde iterate`` (two generations on a tiny synthetic world), its crash
recovery (SIGKILL mid-training and mid-pseudo-labelling, then rerun), and 2-process DDP
(torchrun, gloo on CPU) for pseudo-labelling and training.

The runs are subprocesses of the real CLI. A wrapper paces them (a sleep per step / per shard,
passed as ``mde.cli.main(argv, callbacks=...)``) so the kill lands mid-step reliably on a slow machine.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

pytestmark = pytest.mark.filterwarnings("ignore::mde.model.wasp.WaspRateWarning")

ROOT = Path(__file__).resolve().parents[1]

SETS = ["data.input_size=null", "train.epochs=2", "train.steps_per_epoch=3", "data.val_limit=4",
        "train.checkpoint_every=1", "train.log_every=1",
        "iterate.student.train.epochs=2", "iterate.student.train.steps_per_epoch=3",
        "pseudo.batch_size=4", "pseudo.shard_rows=8", "iterate.eval_protocols=[garg]"]

PACED = """\
import sys, time
from mde.cli import main
from mde.train.runtime import Callbacks
step_s, shard_s = float(sys.argv[1]), float(sys.argv[2])
sys.exit(main(sys.argv[3:], callbacks=Callbacks(on_step=lambda step, loss: time.sleep(step_s),
                                                on_shard_written=lambda path, rank: time.sleep(shard_s))))
"""


def env(**extra: str) -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    e["SOURCE_DATE_EPOCH"] = "1700000000"  # reproducible shard metadata
    e["PYTHONWARNINGS"] = "ignore"
    e.setdefault("OMP_NUM_THREADS", "2")
    e.update(extra)
    return e


def iterate_cmd(tmp: Path, data: Path, run: Path, step_s: float = 0.0, shard_s: float = 0.0) -> list[str]:
    script = tmp / "paced.py"
    script.write_text(PACED)
    args = ["iterate", "--data", str(data), "--out", str(run), "--config", "tiny", "--generations", "2",
            "--no-progress"] + sum((["--set", s] for s in SETS), [])
    return [sys.executable, str(script), str(step_s), str(shard_s), *args]


def read_json(p: Path) -> dict:
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return {}


def wait_for(pred, proc, what: str, timeout: float = 240.0) -> None:
    t0 = time.time()
    while time.time() - t0 < timeout:
        if pred():
            return
        if proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"run ended (rc {proc.returncode}) before {what}:\n{err[-3000:]}")
        time.sleep(0.01)
    proc.kill()
    raise AssertionError(f"timed out waiting for {what}")


def shard_hashes(gen: Path) -> list[tuple[str, str]]:
    man = json.loads((gen / "manifest.json").read_text())
    return [(e["file"], e["sha256"]) for e in man["shards"]]


@pytest.fixture(scope="module")
def reference_run(tiny_data, tmp_path_factory) -> Path:
    """An uninterrupted two-generation run."""
    tmp = tmp_path_factory.mktemp("ref")
    run = tmp / "run"
    p = subprocess.run(iterate_cmd(tmp, tiny_data, run), env=env(), capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-4000:]
    (tmp / "stdout.txt").write_text(p.stdout)
    return run


def test_two_generations_complete(reference_run):
    run = reference_run
    for g in (0, 1, 2):
        gd = run / f"gen{g}"
        for f in ("checkpoint.safetensors", "history.jsonl", "metrics.json", "config.json", "done.json", "scalars.csv"):
            assert (gd / f).is_file(), gd / f
    for g in (1, 2):
        man = read_json(run / f"gen{g}" / "pseudo" / "manifest.json")
        assert man["complete"] and man["rows"] == 24 and man["generation"] == g
        assert (run / f"gen{g}" / "pseudo" / "done.json").is_file()
    # Student g trained on labeled + gen g's pseudo-labels (which replace g-1's).
    cfg1 = read_json(run / "gen1" / "config.json")
    assert [s["depth_from"] for s in cfg1["sources"]] == [None, str(run / "gen1" / "pseudo")]
    assert read_json(run / "gen2" / "config.json")["sources"][1]["depth_from"] == str(run / "gen2" / "pseudo")
    # Students from scratch, with noise; gen 2's labels come from student 1.
    assert read_json(run / "gen1" / "config.json")["config"]["model"]["noise"] is True
    assert read_json(run / "gen2" / "pseudo" / "done.json")["teacher"] == str(run / "gen1" / "checkpoint.safetensors")
    # Results: the Table 4.12 layout with protocol captions, JSON, plots.
    md = (run / "results.md").read_text()
    assert "| model | train data | AbsRel | SqRel | RMSE | RMSElog | δ1 | δ2 | δ3 |" in md
    for name in ("Noisy-Teacher", "Student-1", "Student-2"):
        assert f"| {name} |" in md
    assert "protocol `garg`" in md and "median scaling off" in md
    # Both test GT variants, one captioned table each: improved GT (test-annotated), raw lidar (test).
    assert "GT `annotated` (improved/annotated GT (KITTI depth completion)) in `test-annotated`" in md
    assert "GT `velo_x` (raw LiDAR, depth = x_velo (monodepth2 eigen export)) in `test`" in md
    assert read_json(run / "gen0" / "metrics.json")["splits"] == ["test-annotated", "test"]
    doc = read_json(run / "results.json")
    assert [(t["gt_variant"], t["protocol"]) for t in doc["tables"]] == [("annotated", "garg"), ("velo_x", "garg")]
    ann, raw = doc["tables"]
    assert 0 < ann["n_images"] < raw["n_images"]  # frames with improved GT ⊂ frames with raw lidar
    for table in doc["tables"]:
        rows = table["rows"]
        assert [r["model"] for r in rows] == ["Noisy-Teacher", "Student-1", "Student-2"]
        assert all(np.isfinite(r["metrics"]["abs_rel"]) and 0 <= r["metrics"]["a1"] <= 1 for r in rows)
    assert (run / "plots" / "training_loss.png").stat().st_size > 1000
    assert (run / "plots" / "metrics_per_generation.png").stat().st_size > 1000
    assert "Student-2" in (reference_run.parent / "stdout.txt").read_text()
    info = read_json(run / "run.json")
    assert {"train-0", "pseudo-1", "train-1", "eval-2"} <= set(info["steps"])


def test_rerun_recomputes_nothing_and_refuses_a_changed_config(reference_run, tiny_data, tmp_path):
    run = reference_run
    files = [run / "gen0" / "checkpoint.safetensors", run / "gen1" / "pseudo" / "manifest.json", run / "gen2" / "metrics.json"]
    before = [f.stat().st_mtime_ns for f in files]
    p = subprocess.run(iterate_cmd(tmp_path, tiny_data, run), env=env(), capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert [f.stat().st_mtime_ns for f in files] == before
    assert p.stderr.count("kept") >= 8 and "training" not in p.stderr.replace("trained", "")
    cmd = iterate_cmd(tmp_path, tiny_data, run) + ["--set", "train.seed=7"]
    p = subprocess.run(cmd, env=env(), capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "different config" in p.stderr and "train.seed" in p.stderr


def test_a_malformed_marker_or_run_json_is_refused_naming_file_and_field(reference_run, tiny_data, tmp_path):
    """A done marker or run.json that is no record mde wrote (edited, say) stops the rerun with
    exit 2 naming the file and the field; it is not read as "not done" and overwritten."""
    run = tmp_path / "run"
    shutil.copytree(reference_run, run, symlinks=True)
    marker = run / "gen1" / "done.json"
    marker.write_text(json.dumps({**read_json(marker), "checkpoint_sha256": 5}))
    ck = run / "gen0" / "checkpoint.safetensors"
    before = ck.stat().st_mtime_ns
    p = subprocess.run(iterate_cmd(tmp_path, tiny_data, run), env=env(), capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and f"{marker}: field 'checkpoint_sha256'" in p.stderr, p.stderr[-3000:]
    assert "Traceback" not in p.stderr and ck.stat().st_mtime_ns == before
    assert read_json(marker)["checkpoint_sha256"] == 5  # left as it was
    (run / "run.json").write_text("[1, 2]")
    p = subprocess.run(iterate_cmd(tmp_path, tiny_data, run), env=env(), capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and f"{run / 'run.json'}: a JSON list" in p.stderr and "Traceback" not in p.stderr


def test_sigkill_mid_training_and_mid_pseudo_then_rerun_matches(reference_run, tiny_data, tmp_path):
    run = tmp_path / "run"
    # 1) SIGKILL in the middle of the teacher's training (after a few checkpointed steps).
    proc = subprocess.Popen(iterate_cmd(tmp_path, tiny_data, run, step_s=0.4), env=env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: read_json(run / "gen0" / "progress.json").get("step", 0) >= 2, proc, "teacher step 2")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = read_json(run / "gen0" / "progress.json")
    assert 2 <= killed_at["step"] < 6 and not killed_at["complete"]

    # 2) Rerun; SIGKILL in the middle of generation 1's pseudo-labelling (one shard finished).
    prog = run / "gen1" / "pseudo" / ".progress" / "rank-00000-of-00001.json"
    proc = subprocess.Popen(iterate_cmd(tmp_path, tiny_data, run, shard_s=2.0), env=env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: len(read_json(prog).get("shards", [])) >= 1, proc, "the first pseudo-label shard")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (run / "gen1" / "pseudo" / "manifest.json").exists()
    kept_shard = run / "gen1" / "pseudo" / read_json(prog)["shards"][0]["file"]
    inode = kept_shard.stat().st_ino

    # 3) Rerun to the end (with the temp files of writes a kill interrupted, which it removes).
    stale = [run / ".run.json.k1ll3d00.tmp", run / "gen0" / ".metrics.json.k1ll3d00.tmp",
             run / "gen1" / "pseudo" / ".done.json.k1ll3d00.tmp"]
    for f in stale:
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_bytes(b"{")
    p = subprocess.run(iterate_cmd(tmp_path, tiny_data, run), env=env(), capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-4000:]
    assert kept_shard.stat().st_ino == inode, "a finished shard was rewritten"
    assert not [f for f in stale if f.exists()] and not list(run.rglob(".*.tmp"))

    # Training resumed from the saved step, not from scratch.
    t0 = read_json(run / "gen0" / "train.json")
    assert t0["resumed_from"] and t0["resumed_from"][0] >= killed_at["step"] >= 2
    # Same artefacts as the uninterrupted run: checkpoints and pseudo-label shards bit for bit.
    ref = reference_run
    for g in (0, 1, 2):
        assert read_json(run / f"gen{g}" / "done.json")["checkpoint_sha256"] == \
            read_json(ref / f"gen{g}" / "done.json")["checkpoint_sha256"], g
    for g in (1, 2):
        assert shard_hashes(run / f"gen{g}" / "pseudo") == shard_hashes(ref / f"gen{g}" / "pseudo"), g
    a = read_json(run / "results.json")["tables"][0]["rows"]
    b = read_json(ref / "results.json")["tables"][0]["rows"]
    assert a == b


def torchrun(nproc: int, args: list[str], **env_extra: str) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("torchrun")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "torch.distributed.run"]
    cmd += ["--nnodes=1", f"--nproc-per-node={nproc}", "--rdzv-backend=c10d", "--rdzv-endpoint=localhost:0",
            "-m", "mde.cli", *args]
    return subprocess.run(cmd, env=env(OMP_NUM_THREADS="1", **env_extra), capture_output=True, text=True,
                          timeout=600)


def test_ddp_two_processes_pseudo_labels_equal_one_process(reference_run, tiny_data, tmp_path):
    from mde.format.pseudo import read_pseudo

    teacher = reference_run / "gen0" / "checkpoint.safetensors"
    args = ["pseudo-label", "--teacher", str(teacher), "--data", str(tiny_data), "--batch-size", "4",
            "--shard-rows", "8", "--no-progress", "--confidence"]
    p2 = torchrun(2, args + ["--out", str(tmp_path / "w2")])
    assert p2.returncode == 0, p2.stderr[-4000:]
    p1 = subprocess.run([sys.executable, "-m", "mde.cli", *args, "--out", str(tmp_path / "w1")],
                        env=env(OMP_NUM_THREADS="1"), capture_output=True, text=True, timeout=300)
    assert p1.returncode == 0, p1.stderr[-4000:]
    man2 = read_json(tmp_path / "w2" / "manifest.json")
    assert man2["complete"] and man2["rows"] == 24
    files = sorted(e["file"] for e in man2["shards"])
    assert {f.split("-of-")[0] for f in files} == {"pseudo-00000", "pseudo-00001"}
    assert all("-of-00002-" in f for f in files)
    assert sum(e["rows"] for e in man2["shards"] if e["rank"] == 0) == 12  # no padding: 24 = 12 + 12
    a = read_pseudo(tmp_path / "w1", confidence=True)
    b = read_pseudo(tmp_path / "w2", confidence=True)
    assert sorted(a) == sorted(b) and len(a) == 24
    for k in a:
        assert np.array_equal(a[k][0], b[k][0]) and np.array_equal(a[k][1], b[k][1]), k
    assert man2["fingerprint"] == read_json(tmp_path / "w1" / "manifest.json")["fingerprint"]


@pytest.mark.parametrize("objective", ["supervised", "stereo", "hybrid"])
def test_ddp_training_two_processes(tiny_data, tmp_path, objective):
    out = tmp_path / "ddp"
    args = ["train", "--data", str(tiny_data), "--out", str(out), "--config", "tiny", "--no-progress",
            "--set", "data.input_size=null", "--set", "train.epochs=1", "--set", "train.steps_per_epoch=2",
            "--set", "data.val_limit=2"]
    if objective == "stereo":  # every parameter of the disparity model gets a gradient (DDP checks)
        args += ["--set", "train.objective=stereo", "--set", "model.name=monodepth-effnet-b0-wasp"]
    if objective == "hybrid":
        args += ["--objective", "hybrid"]
    p = torchrun(2, args)
    assert p.returncode == 0, p.stderr[-4000:]
    info = read_json(out / "train.json")
    assert info["world_size"] == 2
    hist = [json.loads(x) for x in (out / "history.jsonl").read_text().splitlines()]
    assert len(hist) == 1 and hist[0]["steps"] == 2 and np.isfinite(hist[0]["loss"])
    if objective == "stereo":  # the parts are reduced over the ranks like the loss
        assert hist[0]["loss"] == pytest.approx(hist[0]["appearance"] + 0.1 * hist[0]["smoothness"]
                                                + hist[0]["lr_consistency"], rel=1e-4)
    if objective == "hybrid":
        assert hist[0]["loss"] == pytest.approx(hist[0]["silog"] + 20 * hist[0]["photometric"] + 0.1 * hist[0]["smoothness"],
                                                rel=1e-4)
    from mde.predictor import load_predictor

    assert load_predictor(out / "checkpoint.safetensors").input_size == (32, 64)
    shutil.rmtree(out)


def test_metrics_json_of_an_earlier_mde_still_reads(reference_run):
    """A metrics.json from before both test GTs were scored holds one ``result``: it still makes
    the tables, and counts as done for a dataset with one test GT."""
    from mde.loop.iterate import _metric_results, _metric_splits

    new = read_json(reference_run / "gen0" / "metrics.json")
    old = {"checkpoint_sha256": new["checkpoint_sha256"], "protocols": new["protocols"],
           "result": new["results"][1]}
    assert _metric_splits(old) == ["test"] and _metric_splits(new) == ["test-annotated", "test"]
    (r,) = _metric_results(old)
    assert r.split == "test" and r.gt_variant == "velo_x" and r.model == "Noisy-Teacher"
