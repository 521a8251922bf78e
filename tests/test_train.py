"""Tests of mde.train: configs, schedule, training loop (checkpoints, resume, SIGTERM),
pseudo-labelling (read-back, provenance, per-shard resume) and the CLI errors.

Everything runs on CPU with a B0 at 32×64 on a tiny synthetic world, a few steps per model.
"""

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

torch = pytest.importorskip("torch")

pytestmark = pytest.mark.filterwarnings("ignore::mde.model.wasp.WaspRateWarning")

from mde.cli import main as mde_main  # noqa: E402
from mde.train.config import ConfigError, Config, load_config, lr_factor, parse_overrides  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

# Tiny settings shared by the training tests: B0 at the stored 32x64, 2 epochs x 3 steps.
TINY = ["data.input_size=null", "train.epochs=2", "train.steps_per_epoch=3", "data.val_limit=4",
        "pseudo.batch_size=4", "pseudo.shard_rows=8", "train.progress=false", "train.log_every=1"]


def tiny_cfg(*extra: str) -> Config:
    return load_config("tiny", TINY + list(extra))


# --- configs ------------------------------------------------------------------------------------


def test_lr_schedule_is_the_thesis_formula():
    o = Config().optim
    for e in range(50):
        want = 0.5 ** max(0, (e - 20) // 10)
        assert lr_factor(e, o.lr_decay_start, o.lr_decay_every, o.lr_decay_factor) == want, e
    assert [1e-4 * lr_factor(e) for e in (0, 29, 30, 39, 40, 49)] == [1e-4, 1e-4, 5e-5, 5e-5, 2.5e-5, 2.5e-5]


def test_defaults_are_the_thesis_setup():
    c = Config()
    assert (c.optim.lr, c.optim.betas, c.optim.eps, c.optim.weight_decay) == (1e-4, [0.9, 0.999], 1e-8, 0.0)
    assert (c.train.epochs, c.train.batch_size, c.model.name) == (50, 4, "effnet-b7-wasp")
    assert c.iterate.teacher_noise and c.iterate.student_noise and c.iterate.generations == 2


def test_config_typo_lists_valid_keys(tmp_path, capsys):
    with pytest.raises(ConfigError) as e:
        load_config("tiny", ["train.epoch=3"])
    msg = str(e.value)
    assert "unknown key 'epoch'" in msg and "did you mean 'epochs'" in msg and "valid keys are:" in msg
    assert "batch_size" in msg and "steps_per_epoch" in msg
    with pytest.raises(ConfigError, match="unknown section 'trian'.*valid sections are: model, data"):
        load_config(None, ["trian.epochs=3"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  nam: effnet-b0-wasp\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: model: unknown key 'nam'.*valid keys are: name, noise"):
        load_config(bad)
    with pytest.raises(ConfigError, match="train.epochs: expected an integer"):
        load_config(None, ["train.epochs=three"])
    with pytest.raises(ConfigError, match="unknown key 'epoch'"):  # inside the student overlay too
        load_config(None, ["iterate.student.train.epoch=3"])
    # Through the CLI: exit code 2, the message on stderr, before any data is touched.
    rc = mde_main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--set", "train.epoch=3"])
    err = capsys.readouterr().err
    assert rc == 2 and "valid keys are:" in err and "epochs" in err
    rc = mde_main(["iterate", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--config", str(bad)])
    assert rc == 2 and "unknown key 'nam'" in capsys.readouterr().err


def test_missing_data_dir_is_named(tmp_path, capsys):
    missing = tmp_path / "no-such-data"
    for argv in (["train", "--config", "tiny"], ["iterate", "--config", "tiny"]):
        rc = mde_main(argv + ["--data", str(missing), "--out", str(tmp_path / "o")])
        assert rc == 3 and str(missing) in capsys.readouterr().err
    (tmp_path / "data").mkdir()
    rc = mde_main(["iterate", "--config", "tiny", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "o")])
    assert rc == 3 and str(tmp_path / "data" / "labeled") in capsys.readouterr().err


def test_yaml_toml_and_overrides_hash_alike(tmp_path):
    (tmp_path / "c.yaml").write_text("model:\n  name: effnet-b0-wasp\ntrain:\n  epochs: 3\noptim:\n  lr: 1e-3\n")
    (tmp_path / "c.toml").write_text('[model]\nname = "effnet-b0-wasp"\n[train]\nepochs = 3\n[optim]\nlr = 0.001\n')
    a, b = load_config(tmp_path / "c.yaml"), load_config(tmp_path / "c.toml")
    c = load_config(None, ["model.name=effnet-b0-wasp", "train.epochs=3", "optim.lr=1e-3"])
    assert a.hash() == b.hash() == c.hash()
    assert a.optim.lr == 1e-3 and isinstance(a.optim.lr, float)
    # Operational keys do not change the hash; a real one does.
    assert a.replace({"train": {"progress": False, "log_every": 1}}).hash() == a.hash()
    assert a.replace({"train": {"seed": 1}}).hash() != a.hash()
    assert parse_overrides(["data.input_size=[64, 128]", "data.val_limit=null", "model.noise=true"]) == {
        "data": {"input_size": [64, 128], "val_limit": None}, "model": {"noise": True}}


def test_generation_configs():
    cfg = load_config("tiny", ["iterate.teacher_noise=false"])
    t, s1, s2 = (cfg.for_generation(g) for g in (0, 1, 2))
    assert not t.model.noise and s1.model.noise and s2.model.noise
    assert t.data.resolved_augment(t.model.noise) == "none" and s1.data.resolved_augment(True) == "default"
    assert s1.train.epochs == 12 and t.train.epochs == 14  # the preset's student overlay
    assert len({t.train.seed, s1.train.seed, s2.train.seed}) == 3  # fresh init per generation
    assert len({t.hash(), s1.hash(), s2.hash()}) == 3
    assert load_config("thesis").for_generation(0).model.noise  # the thesis's best run: noisy teacher


# --- training -----------------------------------------------------------------------------------


def _train(cfg, data, out, **kw):
    from mde.train.data import SourceSpec
    from mde.train.loop import TrainJob, train

    return train(TrainJob(config=cfg, sources=[SourceSpec(data / "labeled")], out=out, val_data=data, **kw))


def test_train_checkpoint_contract_history_and_bitwise_resume(tiny_data, tmp_path):
    from mde.eval.plots import load_training_history
    from mde.predictor import load_predictor

    cfg = tiny_cfg("train.checkpoint_every=2", "model.noise=true", "train.keep_epochs=[1]")
    a = _train(cfg, tiny_data, tmp_path / "a", name="Noisy-Teacher")
    assert a.steps == 6 and a.epochs == 2 and not a.resumed_from

    # Stop after step 5 without a final save (as a kill would); the step-4 checkpoint is the resume point.
    def boom(step, loss):
        if step == 5:
            raise SystemExit("simulated kill")

    with pytest.raises(SystemExit):
        _train(cfg, tiny_data, tmp_path / "b", name="Noisy-Teacher", on_step=boom)
    prog = json.loads((tmp_path / "b" / "progress.json").read_text())
    assert prog["step"] == 4 and not prog["complete"]
    # A SIGKILL mid-checkpoint leaves the atomic writer's temp file (tools/chaos.py found one, the
    # checkpoint's size): the resumed run removes it.
    stale = tmp_path / "b" / ".checkpoint.safetensors.k1ll3d00.tmp"
    stale.write_bytes(b"half a checkpoint")
    b = _train(cfg, tiny_data, tmp_path / "b", name="Noisy-Teacher")
    assert b.resumed_from == [4] and b.steps == 6
    assert not stale.exists()
    assert a.sha256 == b.sha256, "a resumed CPU run must reproduce the uninterrupted checkpoint bit for bit"
    assert (tmp_path / "a" / "history.jsonl").read_text() == (tmp_path / "b" / "history.jsonl").read_text()

    # The checkpoint is a model file for mde.eval (predictor contract) and keeps the resume state.
    from mde.format.checkpoint import load as load_checkpoint

    ck = load_checkpoint(tmp_path / "a" / "checkpoint.safetensors")
    for k in ("model_config", "model", "input_size", "name", "generation", "optimizer", "scheduler", "rng",
              "step", "epoch", "batch", "config_hash", "data_fingerprint", "history"):
        assert k in ck, k
    assert ck["input_size"] == [32, 64] and ck["name"] == "Noisy-Teacher" and ck["complete"]
    p = load_predictor(tmp_path / "a" / "checkpoint.safetensors")
    assert p.name == "Noisy-Teacher" and p.generation == 0 and p.input_size == (32, 64)
    d = p.predict(np.zeros((375, 1242, 3), np.uint8))
    assert d.shape == (32, 64) and np.all((d > 0) & (d < 80))
    assert (tmp_path / "a" / "epoch-001.safetensors").is_file()

    hist = load_training_history(tmp_path / "a")
    assert list(hist) == ["Noisy-Teacher"] and hist["Noisy-Teacher"][0] == [1.0, 2.0]
    recs = [json.loads(x) for x in (tmp_path / "a" / "history.jsonl").read_text().splitlines()]
    assert {"val_abs_rel", "val_rmse", "val_a1", "lr", "loss"} <= set(recs[0])
    assert np.isfinite(recs[-1]["loss"]) and recs[-1]["val_n"] == 4
    csv_lines = (tmp_path / "b" / "scalars.csv").read_text().splitlines()
    assert csv_lines[0] == "step,epoch,loss,lr,elapsed_s"
    assert [int(x.split(",")[0]) for x in csv_lines[1:]] == list(range(1, 7))  # truncated at the resume step

    # Complete: rerunning is a no-op; another config is refused; no --resume refuses to overwrite.
    assert _train(cfg, tiny_data, tmp_path / "a").already_complete
    from mde.errors import InputError

    with pytest.raises(InputError, match="different config .*train.seed"):
        _train(tiny_cfg("train.checkpoint_every=2", "model.noise=true", "train.seed=5"), tiny_data, tmp_path / "a")
    with pytest.raises(InputError, match="--resume"):
        _train(cfg, tiny_data, tmp_path / "a", resume=False)


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["SOURCE_DATE_EPOCH"] = "1700000000"
    env["PYTHONWARNINGS"] = "ignore"
    env.update(extra)
    return env


# A wrapper that paces training (a sleep per step, through the CLI's callbacks) so a test can
# signal it mid-run.
PACED = """\
import sys, time
from mde.cli import main
from mde.train.runtime import Callbacks
step_s, shard_s = float(sys.argv[1]), float(sys.argv[2])
sys.exit(main(sys.argv[3:], callbacks=Callbacks(on_step=lambda step, loss: time.sleep(step_s),
                                                on_shard_written=lambda path, rank: time.sleep(shard_s))))
"""


def paced_cmd(tmp_path: Path, step_s: float, shard_s: float, args: list[str]) -> list[str]:
    script = tmp_path / "paced.py"
    script.write_text(PACED)
    return [sys.executable, str(script), str(step_s), str(shard_s), *args]


def wait_for(pred, proc, timeout=120.0, what="marker"):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if pred():
            return
        if proc.poll() is not None:
            raise AssertionError(f"process ended (rc {proc.returncode}) before {what}")
        time.sleep(0.02)
    proc.kill()
    raise AssertionError(f"timed out waiting for {what}")


def read_json(p: Path) -> dict:
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return {}


def test_sigterm_finishes_the_step_checkpoints_and_resumes(tiny_data, tmp_path):
    out = tmp_path / "t"
    args = ["train", "--data", str(tiny_data), "--out", str(out), "--config", "tiny", *sum((["--set", s] for s in TINY), []),
            "--set", "train.epochs=3"]
    proc = subprocess.Popen(paced_cmd(tmp_path, 0.3, 0, args), env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    wait_for(lambda: (out / "scalars.csv").is_file() and len((out / "scalars.csv").read_text().splitlines()) >= 3,
             proc, what="two logged steps")
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "rerun the command with --resume to continue" in err  # the same command (no --resume) would refuse
    prog = read_json(out / "progress.json")
    assert 2 <= prog["step"] < 9 and not prog["complete"]
    from mde.format.checkpoint import load as load_checkpoint

    ck = load_checkpoint(out / "checkpoint.safetensors")
    assert ck["step"] == prog["step"] and not ck["complete"]
    # Resume (in process) and finish: the run continues from the saved step.
    from mde.train.runtime import Callbacks

    steps: list[int] = []
    rc = mde_main(args + ["--resume"], callbacks=Callbacks(on_step=lambda step, loss: steps.append(step)))
    assert rc == 0
    assert steps == list(range(prog["step"] + 1, 10))  # the CLI hands its callbacks to the job
    info = read_json(out / "train.json")
    assert info["resumed_from"] == [prog["step"]]
    assert read_json(out / "progress.json")["step"] == 9


# --- pseudo-labelling ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def teacher(tiny_data, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("teacher")
    return _train(tiny_cfg(), tiny_data, out, name="Teacher").checkpoint


def _pseudo(teacher, data, out, **kw):
    from mde.pseudo.label import PseudoJob, pseudo_label

    kw.setdefault("batch_size", 4)
    kw.setdefault("shard_rows", 8)
    return pseudo_label(PseudoJob(teacher=teacher, data=data, out=out, progress=False, **kw))


def test_pseudo_labels_read_back_equal_teacher_predictions(teacher, tiny_data, tmp_path, monkeypatch):
    from mde.predictor import load_predictor
    from mde.format import iter_rows, sha256_file
    from mde.format.pseudo import read_pseudo, read_shard_metadata

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    out = tmp_path / "gen1"
    res = _pseudo(teacher, tiny_data, out, confidence=True)
    rows = list(iter_rows(tiny_data / "unlabeled"))
    labels = read_pseudo(out, confidence=True)
    assert res.rows == len(rows) == len(labels) == 24 and res.generation == 1
    pred = load_predictor(teacher)
    want = pred.predict_batch([r["image"] for r in rows])
    for r, w in zip(rows, want):
        d, c = labels[r["key"]]
        assert d.shape == (32, 64) == w.shape
        # uint16·256 quantisation: within half a step (1/512 m) plus float noise (the predictor
        # batches and normalises differently), and every pixel valid.
        err = np.abs(d - w)
        assert err.max() <= 1 / 512 + 1e-3 and np.mean(err <= 1 / 512 + 1e-5) > 0.95
        assert d.min() > 0 and 0 <= c.min() and c.max() <= 1

    man = json.loads((out / "manifest.json").read_text())
    assert man["complete"] and man["rows"] == 24 and len(man["shards"]) == 3
    for e in man["shards"]:  # the prepared-split manifest format, verified
        assert {"file", "rows", "bytes", "sha256"} <= set(e)
        assert sha256_file(out / e["file"]) == e["sha256"] and (out / e["file"]).stat().st_size == e["bytes"]
        assert e["file"].startswith("pseudo-00000-of-00001-")
    meta = read_shard_metadata(out / man["shards"][0]["file"])
    for k in ("format_version", "generation", "model", "checkpoint_sha256", "config_hash", "fingerprint", "time",
              "rank", "world_size", "depth_scale", "height", "width"):
        assert k in meta, k
    assert meta["checkpoint_sha256"] == sha256_file(teacher) and meta["depth_scale"] == 256
    assert meta["time"] == 1700000000 and (meta["height"], meta["width"]) == (32, 64)
    assert meta["fingerprint"] == man["fingerprint"] == res.fingerprint
    assert mde_main(["inspect", str(out)]) == 0
    again = _pseudo(teacher, tiny_data, out, confidence=True)
    assert again.already_complete and again.fingerprint == res.fingerprint
    # A different labelling config is a different generation: refused without --overwrite.
    from mde.errors import InputError

    with pytest.raises(InputError, match="another teacher or labelling config"):
        _pseudo(teacher, tiny_data, out, confidence=False)


def test_pseudo_resumes_per_shard(teacher, tiny_data, tmp_path, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    _pseudo(teacher, tiny_data, tmp_path / "ref")
    ref_man = json.loads((tmp_path / "ref" / "manifest.json").read_text())
    written = []

    def die_after_two(path, rank):
        written.append(path)
        if len(written) == 2:
            raise SystemExit("killed")

    with pytest.raises(SystemExit):
        _pseudo(teacher, tiny_data, tmp_path / "g", on_shard_written=die_after_two)
    assert not (tmp_path / "g" / "manifest.json").exists()
    # Leftovers of a kill: a stray temp file, and a corrupted finished shard, both handled.
    (tmp_path / "g" / ".pseudo-00000-of-00001-00002.arrow.tmp").write_bytes(b"partial")
    inode0 = (tmp_path / "g" / written[0].name).stat().st_ino
    with open(written[1], "r+b") as f:
        f.write(b"XX")
    seen = []
    res = _pseudo(teacher, tiny_data, tmp_path / "g", on_shard_written=lambda path, rank: seen.append(path.name))
    assert not res.already_complete and res.labeled_here == 16  # shards 2 (corrupt) and 3 redone
    assert seen == [written[1].name, "pseudo-00000-of-00001-00002.arrow"]
    assert (tmp_path / "g" / written[0].name).stat().st_ino == inode0  # kept, not rewritten
    man = json.loads((tmp_path / "g" / "manifest.json").read_text())
    assert [e["sha256"] for e in man["shards"]] == [e["sha256"] for e in ref_man["shards"]]
    assert sorted(p.name for p in (tmp_path / "g").iterdir()) == ["manifest.json"] + sorted(e["file"] for e in man["shards"])
    # Killed after the manifest, before .progress/ went: the rerun finds the generation complete and tidies up.
    (tmp_path / "g" / ".progress").mkdir()
    (tmp_path / "g" / ".progress" / "rank-00000-of-00001.json").write_text("{}")
    assert _pseudo(teacher, tiny_data, tmp_path / "g").already_complete
    assert not (tmp_path / "g" / ".progress").exists()


def test_pseudo_writer_matches_rust_quantisation(tmp_path):
    from mde import _native
    from pseudo_reference import PyPseudoWriter, quantize_depth

    from mde.format.pseudo import read_pseudo

    d = np.array([[0.0, -1.0, np.nan, np.inf, 1e-6, 1 / 512, 3 / 512, 80.0, 300.0]], np.float32)
    assert quantize_depth(d).tolist() == [[0, 0, 0, 0, 1, 1, 2, 20480, 65535]]
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 80, (3, 8, 16)).astype(np.float32)
    depth[0, 0, :4] = [0.0, np.nan, 1 / 512, 300.0]
    conf = rng.uniform(-0.2, 1.2, (3, 8, 16)).astype(np.float32)
    for name, cls in (("py", PyPseudoWriter), ("rs", _native.PseudoWriter)):
        g = tmp_path / name
        g.mkdir()
        w = cls(str(g / "s.arrow"), 8, 16, compression="zstd", metadata={"mde": "{}"})
        w.write(["a", "b", "c"], depth, conf)
        w.finish()
        (g / "manifest.json").write_text(json.dumps({"shards": [{"file": "s.arrow"}]}))
    a, b = read_pseudo(tmp_path / "py", confidence=True), read_pseudo(tmp_path / "rs", confidence=True)
    for k in "abc":
        assert np.array_equal(a[k][0], b[k][0]) and np.array_equal(a[k][1], b[k][1]), k


@pytest.mark.parametrize("extra", [["loss.balance=image", "loss.pseudo_weight=0.5", "loss.pseudo_coverage=gt_rows"],
                                   ["loss.balance=source", "loss.pseudo_coverage=top", "loss.pseudo_top=0.25"],
                                   ["data.unlabeled_ratio=2", "loss.balance=source", "loss.pseudo_weight=0.5"]])
def test_student_trains_with_balanced_loss_and_coverage(teacher, tiny_data, tmp_path, extra):
    """The loss levers of issue 13 reach the trainer: a student on GT + pseudo-labels trains with
    them (finite, falling loss), and its loss differs from the thesis loss of the same run."""
    from mde.train.data import SourceSpec

    pdir = tmp_path / "gen1"
    _pseudo(teacher, tiny_data, pdir)
    sources = [SourceSpec(tiny_data / "labeled"), SourceSpec(tiny_data / "unlabeled", depth_from=pdir)]
    losses: dict[str, list[float]] = {}
    for name, cfg in (("thesis", tiny_cfg("model.noise=true")), ("lever", tiny_cfg("model.noise=true", *extra))):
        from mde.train.loop import TrainJob, train

        seen: list[float] = []
        train(TrainJob(config=cfg, sources=sources, out=tmp_path / name, val_data=tiny_data, name=name,
                       generation=1, on_step=lambda step, loss, seen=seen: seen.append(loss)))
        losses[name] = seen
    # 2 epochs × 3 steps (steps_per_epoch caps the paired loader's 24 // 8 = 3 batches too)
    assert len(losses["lever"]) == 6 and all(math.isfinite(x) for x in losses["lever"])
    assert losses["lever"] != losses["thesis"]


def test_paired_batches_compose_cycle_resume_and_stay_disjoint_across_ranks(tiny_data):
    """Separate batches (data.unlabeled_ratio): B labeled + r·B second-source rows per step,
    marked source 0/1; the labeled loader cycles; a resume mid-epoch continues the same
    sequence; two ranks never share a row within a step's draws of an epoch."""
    from mde.train.data import PairedLoader, SourceSpec, make_loader

    def paired(rank: int = 0, world: int = 1):
        kw = dict(augment="none", rank=rank, world_size=world, threads=1)
        return PairedLoader(make_loader([SourceSpec(tiny_data / "labeled")], 2, seed=0, **kw),
                            make_loader([SourceSpec(tiny_data / "unlabeled")], 6, seed=1, **kw))

    p = paired()
    assert len(p) == 24 // 6
    batches = [b for e in range(3) for b in p.epoch(e)]
    assert len(batches) == 12
    for b in batches:
        assert b["image"].shape[0] == b["depth"].shape[0] == 8 == len(b["keys"])
        assert b["source"].tolist() == [0, 0] + [1] * 6
    lab_keys = [k for b in batches for k in b["keys"][:2]]
    assert len(lab_keys) == 24 and len(set(lab_keys[:16])) == 16  # 16 labeled rows: one epoch, then again
    assert set(lab_keys[16:]) <= set(lab_keys[:16])
    unl = {k for b in batches[:4] for k in b["keys"][2:]}
    assert len(unl) == 24 and not unl & set(lab_keys)
    # resume at epoch 1, batch 2: the same batches as the uninterrupted run
    again = list(paired().epoch(1, 2))
    for x, y in zip(again, batches[6:8], strict=True):
        assert x["keys"] == y["keys"] and np.array_equal(x["image"], y["image"])
    # two ranks: disjoint labeled and second-source rows in every epoch
    r0, r1 = paired(0, 2), paired(1, 2)
    for e in range(2):
        k0 = [k for b in r0.epoch(e) for k in b["keys"]]
        k1 = [k for b in r1.epoch(e) for k in b["keys"]]
        assert k0 and k1 and not set(k0) & set(k1)
