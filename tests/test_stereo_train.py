"""Tests of the stereo objective of ``mde train`` (issue 14 item 2): the config rules, the
training loop on stereo pairs (loss going down, depth ordered like the exact depth, bitwise
resume), depth from a disparity model (mde.scoring.stereo_depth) and its refusals.

Everything runs on CPU with a B0 on the tiny synthetic world (32×64, both cameras prepared).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

pytestmark = pytest.mark.filterwarnings("ignore::mde.model.wasp.WaspRateWarning")

from mde.cli import main as mde_main  # noqa: E402
from mde.errors import ConfigError, InputError, MissingInputError  # noqa: E402
from mde.train.config import Config, load_config  # noqa: E402

STEREO = ["model.name=monodepth-effnet-b0-wasp", "train.objective=stereo", "data.input_size=null",
          "model.wasp_rates=[1,1,1]", "train.progress=false", "data.val_limit=4", "train.log_every=1"]


def _world(data: Path) -> Path:
    return data.parent / "world"


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra = np.argsort(np.argsort(a, kind="stable"), kind="stable")
    rb = np.argsort(np.argsort(b, kind="stable"), kind="stable")
    return float(np.corrcoef(ra, rb)[0, 1])


# --- config -------------------------------------------------------------------------------------


def test_objective_and_model_must_agree():
    with pytest.raises(ConfigError, match="set train.objective = stereo"):
        load_config("tiny", ["model.name=monodepth-effnet-b0"])
    with pytest.raises(ConfigError, match="trains a disparity model"):
        load_config("tiny", ["train.objective=stereo"])
    with pytest.raises(ConfigError, match="unknown model"):
        load_config("tiny", ["model.name=monodepth-effnet-b9", "train.objective=stereo"])
    with pytest.raises(ConfigError, match="max_depth and model.dropout_at do not apply"):
        load_config("tiny", ["model.name=monodepth-effnet-b0", "train.objective=stereo", "model.max_depth=50"])
    for lever in ("loss.balance=image", "loss.confidence=weight", "data.unlabeled_ratio=2"):
        with pytest.raises(ConfigError, match="no meaning with train.objective = stereo"):
            load_config("tiny", ["model.name=monodepth-effnet-b0", "train.objective=stereo", lever,
                                 "loss.balance=source" if "ratio" in lever else "train.seed=0"])


def test_stereo_config_builds_the_disparity_model_and_monodepth_augmentation():
    from mde.model.stereo import StereoModelConfig

    cfg = load_config("tiny", ["model.name=monodepth-effnet-b0", "train.objective=stereo", "model.noise=true",
                               "model.dropout=0.1"])
    mc = cfg.model.model_config()
    assert isinstance(mc, StereoModelConfig) and mc.name == "monodepth-effnet-b0" and mc.dropout == 0.1
    assert cfg.data.resolved_augment(cfg.model.noise, cfg.train.objective) == "monodepth"
    assert cfg.data.resolved_augment(True) == "default"  # the supervised rule is unchanged
    # configs that predate the key keep their dict and hash: the default objective is omitted
    assert "objective" not in Config().to_dict()["train"]
    assert cfg.to_dict()["train"]["objective"] == "stereo"


def test_table45_presets_are_the_thesis_schedule_with_the_stereo_objective():
    base = load_config("thesis").to_dict()
    for preset, name in (("modified-monodepth", "monodepth-effnet-b7"),
                         ("modified-monodepth-aspp", "monodepth-effnet-b7-wasp")):
        d = load_config(preset).to_dict()
        assert d["model"]["name"] == name and d["train"]["objective"] == "stereo"
        d["model"]["name"], base_train = base["model"]["name"], dict(d["train"])
        del base_train["objective"]
        d["train"] = base_train
        assert d == base, f"{preset} differs from the thesis in more than the model and the objective"
        t, o = load_config(preset).train, load_config(preset).optim
        # Monodepth's schedule: Adam 1e-4, halved after epochs 30 and 40, 50 epochs; the thesis's batch 4
        assert (t.epochs, t.batch_size, o.lr, o.lr_decay_start, o.lr_decay_every) == (50, 4, 1e-4, 30, 10)


def test_iterate_refuses_the_stereo_objective(tiny_data, tmp_path):
    from mde.loop.iterate import IterateJob, iterate

    cfg = load_config("tiny", STEREO)
    with pytest.raises(ConfigError, match="mde train"):
        iterate(IterateJob(config=cfg, data=tiny_data, out=tmp_path / "run"))


# --- depth from disparity -----------------------------------------------------------------------


def test_disparity_to_depth_by_hand_and_baselines_from_the_raw_calibration(tiny_data):
    from mde.scoring.stereo_depth import disparity_to_depth, split_baselines
    from mde.synthetic import calib

    d = np.array([[0.1, 0.05], [0.2, 0.0]], np.float32)
    z = disparity_to_depth(d, 721.5377 / 1242, 0.54)
    assert z[0, 0] == pytest.approx(721.5377 * 0.54 / (0.1 * 1242), rel=1e-6)
    assert z[1, 0] == pytest.approx(721.5377 * 0.54 / (0.2 * 1242), rel=1e-6)
    assert np.isfinite(z[1, 1]) and z[1, 1] > 1e5  # d = 0: far beyond any cap, not inf
    # resized to the GT grid first (as disparity), then converted
    z2 = disparity_to_depth(np.full((2, 4), 0.1, np.float32), 0.5, 0.5, size=(4, 8))
    assert z2.shape == (4, 8) and np.allclose(z2, 2.5)

    # the synthetic world's P_rect_02 / P_rect_03 (the 2011_09_26 values), by hand
    p2, p3 = np.array(calib.P_RECT[2]).reshape(3, 4), np.array(calib.P_RECT[3]).reshape(3, 4)
    expect = (p2[0, 3] - p3[0, 3]) / p2[0, 0]
    got = split_baselines(tiny_data / "val", ["2011_09_26/2011_09_26_drive_1001_sync 0000000001 l"])
    assert got == {"2011_09_26": pytest.approx(expect, rel=1e-6)} and 0.53 < expect < 0.54
    assert split_baselines(tiny_data / "val", ["2011_09_26/x 1 l"], baseline=0.54) == {"2011_09_26": 0.54}


def test_missing_calibration_names_the_file(tiny_data, tmp_path):
    import shutil

    from mde.scoring.stereo_depth import split_baselines

    data = tmp_path / "data"
    shutil.copytree(tiny_data / "val", data / "val")
    man = json.loads((data / "val" / "manifest.json").read_text())
    man["source_root"] = str(tmp_path / "gone")
    (data / "val" / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(MissingInputError, match=r"gone/2011_09_26/calib_cam_to_cam.txt.*--baseline"):
        split_baselines(data / "val", ["2011_09_26/d 1 l"])

    # training stops before its first step, and says how to go on without validation
    from mde.train.data import SourceSpec
    from mde.train.loop import TrainJob, train

    shutil.copytree(tiny_data / "labeled", data / "labeled")
    cfg = load_config("tiny", STEREO + ["train.epochs=1", "train.steps_per_epoch=1"])
    with pytest.raises(InputError, match=r"validating a disparity model: .*calib_cam_to_cam.txt.*data.val_split=''"):
        train(TrainJob(config=cfg, sources=[SourceSpec(data / "labeled")], out=tmp_path / "run", val_data=data))
    assert not (tmp_path / "run" / "checkpoint.safetensors").exists()


# --- training -----------------------------------------------------------------------------------


def test_stereo_run_lowers_the_photometric_loss_and_orders_depth_like_the_exact_depth(tiny_data, tmp_path):
    """A tiny stereo run through the CLI: both train splits as pairs, the photometric loss falls,
    and the left disparity's depth ranks val pixels like the renderer's exact depth; the
    checkpoint scores on the Eigen-style test split as depth."""
    from mde.scoring.testset import iter_test_rows
    from mde.eval.evaluate import evaluate
    from mde.predictor import load_predictor
    from mde.scoring.stereo_depth import disparity_to_depth, split_baselines
    from mde.study.pseudo_quality import exact_depth

    out = tmp_path / "stereo"
    sets = STEREO + ["train.epochs=12", "train.steps_per_epoch=8", "optim.lr=1e-3", "optim.lr_decay_start=100"]
    args = ["train", "--data", str(tiny_data), "--out", str(out), "--config", "tiny"]
    for s in sets:
        args += ["--set", s]
    assert mde_main(args) == 0
    config = json.loads((out / "config.json").read_text())
    assert [Path(s["path"]).name for s in config["sources"]] == ["labeled", "unlabeled"]
    hist = [json.loads(x) for x in (out / "history.jsonl").read_text().splitlines()]
    assert len(hist) == 12 and all({"appearance", "smoothness", "lr_consistency", "val_abs_rel"} <= set(h)
                                   for h in hist)
    first, last = hist[0]["appearance"], hist[-1]["appearance"]
    assert last < 0.7 * first, f"photometric loss {first:.3f} → {last:.3f}"
    for h in hist:  # the total is the weighted sum of its parts (Monodepth's weights 0.1 and 1.0)
        assert h["loss"] == pytest.approx(h["appearance"] + 0.1 * h["smoothness"] + h["lr_consistency"], rel=1e-4)

    pred = load_predictor(out / "checkpoint.safetensors")
    assert pred.kind == "disparity" and pred.train_data == "stereo pairs"
    rows = [r for r in iter_test_rows(tiny_data, "val")]
    base = split_baselines(tiny_data / "val", [r["key"] for r in rows])["2011_09_26"]
    ranks, untrained = [], []
    from mde.model import create

    torch.manual_seed(0)
    init = create("monodepth-effnet-b0-wasp", wasp_rates=(1, 1, 1)).eval()
    for r in rows:
        ex = exact_depth(_world(tiny_data), r["key"], (r["height"], r["width"]))
        ok = np.isfinite(ex) & (ex > 1e-3) & (ex < 80)
        z = disparity_to_depth(pred.predict(r["image"]), r["fx"] / r["width"], base)
        ranks.append(_spearman(z[ok], ex[ok]))
        with torch.inference_mode():
            x = pred._prepare([r["image"]])
            d0 = init(x)[0][0, 0].numpy()
        untrained.append(_spearman(disparity_to_depth(d0, r["fx"] / r["width"], base)[ok], ex[ok]))
    print(f"[metric] stereo_spearman_val={np.mean(ranks):.3f} untrained={np.mean(untrained):.3f}")
    assert np.mean(ranks) > 0.6, ranks
    assert np.mean(ranks) > np.mean(untrained) + 0.3

    # scored on the test split as depth, the baseline read from the raw calibration
    res = evaluate(pred, tiny_data, split="test", protocols=("garg",))
    m = res.protocols["garg"].metrics
    assert np.isfinite(m["abs_rel"]) and m["abs_rel"] < 1.0 and res.protocols["garg"].n_images > 0
    # a given baseline scales the depth: AbsRel moves, δ-thresholds with it
    res2 = evaluate(pred, tiny_data, split="test", protocols=("garg",), baseline=2 * base)
    assert res2.protocols["garg"].metrics["abs_rel"] != pytest.approx(m["abs_rel"])


def test_stereo_resume_reproduces_the_uninterrupted_run_bit_for_bit(tiny_data, tmp_path):
    from mde.train.data import SourceSpec
    from mde.train.loop import TrainJob, train

    cfg = load_config("tiny", STEREO + ["train.epochs=2", "train.steps_per_epoch=3", "train.checkpoint_every=2",
                                        "model.noise=true"])
    srcs = [SourceSpec(tiny_data / "labeled"), SourceSpec(tiny_data / "unlabeled")]

    def job(out, on_step=None):
        return TrainJob(config=cfg, sources=srcs, out=out, val_data=tiny_data, name="st", on_step=on_step)

    a = train(job(tmp_path / "a"))

    def boom(step, loss):
        if step == 5:
            raise SystemExit("simulated kill")

    with pytest.raises(SystemExit):
        train(job(tmp_path / "b", boom))
    b = train(job(tmp_path / "b"))
    assert b.resumed_from == [4] and b.steps == a.steps == 6
    assert a.sha256 == b.sha256
    # the epoch's term means survive the mid-epoch resume (kept in the checkpoint)
    assert (tmp_path / "a" / "history.jsonl").read_text() == (tmp_path / "b" / "history.jsonl").read_text()


def test_stereo_refuses_pseudo_labels_and_pair_breaking_augmentation(tiny_data, tmp_path):
    from mde.train.data import SourceSpec
    from mde.train.loop import TrainJob, train

    cfg = load_config("tiny", STEREO + ["train.epochs=1", "train.steps_per_epoch=1"])
    pseudo = SourceSpec(tiny_data / "unlabeled", depth_from=tiny_data / "labeled")
    with pytest.raises(InputError, match="drop the pseudo-label source"):
        train(TrainJob(config=cfg, sources=[SourceSpec(tiny_data / "labeled"), pseudo], out=tmp_path / "p"))
    crop = load_config("tiny", STEREO + ["train.epochs=1", "train.steps_per_epoch=1", "data.augment=student"])
    with pytest.raises(InputError, match="stereo pairs .* allow only the photometric block"):
        train(TrainJob(config=crop, sources=[SourceSpec(tiny_data / "labeled")], out=tmp_path / "c"))


def test_evaluate_cli_scores_a_disparity_checkpoint_on_the_eigen_style_split(tiny_data, tmp_path, capsys):
    out = tmp_path / "st"
    args = ["train", "--data", str(tiny_data), "--out", str(out), "--config", "tiny", "--split", "labeled",
            "--objective", "stereo"]  # the flag stands for --set train.objective=stereo
    for s in STEREO + ["train.epochs=1", "train.steps_per_epoch=2"]:
        if s != "train.objective=stereo":
            args += ["--set", s]
    assert mde_main(args) == 0
    assert json.loads((out / "config.json").read_text())["config"]["train"]["objective"] == "stereo"
    assert [Path(s["path"]).name for s in json.loads((out / "config.json").read_text())["sources"]] == ["labeled"]
    capsys.readouterr()
    assert mde_main(["evaluate", "--checkpoint", str(out / "checkpoint.safetensors"), "--data", str(tiny_data),
                     "--baseline", "0.54", "--gt", "raw"]) == 0
    text = capsys.readouterr().out
    assert "Stereo monodepth-effnet-b0-wasp" in text and "stereo pairs" in text


def test_flip_of_a_disparity_model_is_monodepths_edge_blended_post_processing():
    """Left 5 % of the width from the mirrored image's disparity, right 5 % from the plain one,
    their mean in the middle, linear in between: checked by hand on a model whose output is
    known for an image and its mirror."""
    from mde.predictor import Predictor, monodepth_post_process

    w = 100

    class Fake(torch.nn.Module):
        prediction_kind = "disparity"

        def forward(self, x):  # disparity 0.1 for a plain image, 0.2 for a mirrored one
            mirrored = (x[:, 0, 0, 0] > x[:, 0, 0, -1]).to(x.dtype)
            c = 2 if self.prediction_kind == "disparity" else 1
            d = (0.1 + 0.1 * mirrored).view(-1, 1, 1, 1).expand(x.shape[0], c, x.shape[2], x.shape[3])
            return [d.clone()]

    img = np.zeros((32, w, 3), np.uint8)
    img[:, :, 0] = np.linspace(0, 255, w).astype(np.uint8)  # brighter to the right, so a mirror is told apart
    pred = Predictor(Fake(), (32, w), flip=True)
    out = pred.predict(img)
    u = np.linspace(0, 1, w)
    w_left = 1 - np.clip(20 * (u - 0.05), 0, 1)
    w_right = w_left[::-1]
    want = w_left * 0.2 + w_right * 0.1 + (1 - w_left - w_right) * 0.15
    assert np.allclose(out[0], want, atol=1e-6)
    assert np.allclose(out[0, :5], 0.2) and np.allclose(out[0, -5:], 0.1) and np.allclose(out[0, 40:60], 0.15)
    # two equal predictions stay what they are
    t = torch.rand(2, 8, w)
    assert torch.allclose(monodepth_post_process(t, t), t, atol=1e-6)
    # a depth model's flip is still the plain mean (unchanged)
    Fake.prediction_kind = "depth"
    depth = Predictor(Fake(), (32, w), flip=True)
    assert np.allclose(depth.predict(img), 0.5 * (0.1 + 0.2), atol=1e-6)


def test_smoothness_axes_reach_the_loss_and_belong_to_the_stereo_objective(tiny_data, tmp_path, monkeypatch):
    import mde.stereo
    from mde.train.data import SourceSpec
    from mde.train.loop import TrainJob, train

    with pytest.raises(ConfigError, match="smoothness_axes belongs to the stereo loss"):
        load_config("tiny", ["loss.smoothness_axes=x"])
    assert "smoothness_axes" not in load_config("tiny", STEREO).to_dict()["loss"]  # omitted at its default
    seen = []
    real = mde.stereo.stereo_loss

    def spy(disps, left, right, config=None):
        seen.append(config.smoothness_axes)
        return real(disps, left, right, config)

    monkeypatch.setattr(mde.stereo, "stereo_loss", spy)
    cfg = load_config("tiny", STEREO + ["train.epochs=1", "train.steps_per_epoch=1", "loss.smoothness_axes=x",
                                        "data.val_split=''"])
    train(TrainJob(config=cfg, sources=[SourceSpec(tiny_data / "labeled")], out=tmp_path / "x"))
    assert seen == ["x"]  # Monodepth's released code: the x gradient only
