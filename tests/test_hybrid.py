"""Tests of issue 21's levers: the hybrid objective (SILog + the stereo photometric terms of a
depth model), loss-based pixel filtering (``loss.pseudo_drop_top``), the separate-batches
budget and weight, the objective protocol, and the synthetic world's frame partition.

The photometric term is checked against a hand-made stereo pair (a random texture shifted by
the disparity of a known depth, written with numpy's own interpolation, not the warp under
test); training runs on CPU with a B0 on the tiny synthetic world (32×64, both cameras).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

pytestmark = pytest.mark.filterwarnings("ignore::mde.model.wasp.WaspRateWarning")

from mde.cli import main as mde_main  # noqa: E402
from mde.errors import ConfigError  # noqa: E402
from mde.train.config import Config, load_config  # noqa: E402

HYBRID = ["train.objective=hybrid", "data.input_size=null", "model.wasp_rates=[1,1,1]", "train.progress=false",
          "data.val_limit=4", "train.log_every=1"]
FX_OVER_W, BASELINE = 0.58, 0.54  # KITTI's fx/W and baseline, about


# --- the photometric term -----------------------------------------------------------------------


def _pair(depth: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) N×3×H×W in [0, 1]: a random right view and the left view it implies for
    ``depth`` (N×1×H×W), ``left(x) = right(x − d(x))`` with d = fx·B/Z pixels, linear along x."""
    n, _, h, w = depth.shape
    rng = np.random.default_rng(seed)
    right = rng.random((n, 3, h, w)).astype(np.float32)
    # a smooth texture: SSIM of noise is fragile, a blurred one is what images look like
    right = (right + np.roll(right, 1, axis=3) + np.roll(right, 1, axis=2)) / 3
    left = np.empty_like(right)
    disp_px = FX_OVER_W * BASELINE / depth[:, 0] * w
    xs = np.arange(w, dtype=np.float64)
    for i in range(n):
        for y in range(h):
            for c in range(3):
                left[i, c, y] = np.interp(xs - disp_px[i, y], xs, right[i, c, y])
    return left, right


def _photometric(depth: np.ndarray, left: np.ndarray, right: np.ndarray):
    from mde.stereo.photometric import depth_photometric

    n = depth.shape[0]
    return depth_photometric(torch.from_numpy(depth), torch.from_numpy(left), torch.from_numpy(right),
                             torch.full((n,), FX_OVER_W), torch.full((n,), BASELINE))


def test_exact_depth_reaches_the_photometric_floor_and_a_wrong_scale_does_not():
    h, w = 24, 64
    rows = np.linspace(8.0, 30.0, h, dtype=np.float32)[:, None]  # a ground-plane-like ramp
    depth = np.broadcast_to(rows, (h, w)).copy()[None, None].repeat(2, axis=0)
    depth[1, 0, :, 40:] = 12.0  # an object
    left, right = _pair(depth)
    exact = _photometric(depth, left, right)
    assert float(exact.photometric) < 0.01, float(exact.photometric)
    for scale in (0.5, 0.8, 1.25, 2.0):
        wrong = _photometric(depth * scale, left, right)
        assert float(wrong.photometric) > float(exact.photometric) + 0.02, (scale, float(wrong.photometric))
    # infinite depth (zero disparity) compares the unshifted views: also worse
    assert float(_photometric(depth * 1e4, left, right).photometric) > 0.02


def test_photometric_scales_widen_the_capture_range():
    """``loss.photometric_scales``: the exact depth still scores best, and at 1.5× the exact
    depth (a disparity 4 px short of 13) the coarse scales' gradient points back to it where
    the full size alone points away (this texture's 3-tap blur gives it a basin of ~1 px)."""
    from mde.stereo.photometric import depth_photometric

    h, w = 32, 128
    depth = np.full((2, 1, h, w), 3.0, np.float32)  # d = 0.58·0.54/3·128 ≈ 13 px
    left, right = _pair(depth)

    def at(factor: float, scales: int) -> tuple[float, float]:
        z = torch.tensor(float(np.log(factor)), requires_grad=True)
        ph = depth_photometric(torch.from_numpy(depth) * torch.exp(z), torch.from_numpy(left),
                               torch.from_numpy(right), torch.full((2,), FX_OVER_W), torch.full((2,), BASELINE),
                               scales=scales)
        ph.photometric.backward()
        assert z.grad is not None
        return float(ph.photometric.detach()), float(z.grad)

    floor4 = at(1.0, 4)[0]
    assert floor4 < 0.1  # downsampled views are not exactly a pair: a floor above 0, not far
    for f in (0.9, 1.1, 1.5, 2.0):
        assert at(f, 4)[0] > floor4 + 0.1, f
    # d(loss)/d(log depth) > 0 at 1.5×: lowering the depth lowers the loss
    assert at(1.5, 4)[1] > 0 > at(1.5, 1)[1]
    assert at(0.9, 4)[1] < 0 < at(1.1, 4)[1]
    with pytest.raises(ValueError, match="3×3"):
        at(1.0, 6)  # 32 rows / 2^5 = 1


def test_photometric_scales_is_a_hybrid_key():
    cfg = load_config(None, ["train.objective=hybrid", "loss.photometric_scales=4"])
    assert cfg.loss.photometric_scales == 4
    with pytest.raises(ConfigError, match="photometric_scales"):
        load_config(None, ["loss.photometric_scales=2"])  # supervised
    with pytest.raises(ConfigError, match="photometric_scales"):
        load_config(None, ["train.objective=hybrid", "loss.photometric_scales=0"])
    # at its default it is not part of the config hash: existing models keep their keys
    assert Config().hash() == load_config(None, ["loss.photometric_scales=1"]).hash()


def test_pixels_sampling_outside_the_partner_are_left_out():
    from mde.stereo.photometric import depth_to_disparity

    h, w = 8, 32
    depth = np.full((1, 1, h, w), 2.0, np.float32)  # d = 0.58·0.54/2·32 ≈ 5.0 px
    left, right = _pair(depth)
    out = _photometric(depth, left, right)
    d_px = float(depth_to_disparity(torch.from_numpy(depth), torch.tensor([FX_OVER_W]),
                                    torch.tensor([BASELINE]))[0, 0, 0, 0]) * w
    # x − d ≥ 0 holds for x ≥ d: the first ⌈d⌉ columns sample beyond the left border
    inside_cols = w - int(np.ceil(d_px))
    assert float(out.inside) == pytest.approx(inside_cols / w)
    # those columns are garbage in the hand-made left view (np.interp repeats the border):
    # were they counted, the exact depth would not reach the floor
    assert float(out.photometric) < 0.01


def test_smoothness_ignores_the_depth_scale_and_sees_edges():
    h, w = 16, 32
    depth = np.full((1, 1, h, w), 10.0, np.float32)
    depth[..., :, 16:] = 20.0
    left, right = _pair(depth)
    a, b = _photometric(depth, left, right), _photometric(depth * 3, left, right)
    assert float(a.smoothness) == pytest.approx(float(b.smoothness), rel=1e-5)
    flat = _photometric(np.full_like(depth, 10.0), left, right)
    assert float(flat.smoothness) == pytest.approx(0.0, abs=1e-7) and float(a.smoothness) > 1e-3


# --- loss-based filtering -----------------------------------------------------------------------


def test_pseudo_drop_top_keeps_exactly_the_smallest_errors_of_pseudo_images():
    from mde.train.objective import kept_count, loss_filter_mask

    assert [kept_count(10, 0.1), kept_count(10, 0.15), kept_count(7, 0.5), kept_count(0, 0.3)] == [9, 9, 4, 0]
    gt = torch.ones(3, 1, 2, 5) * 10
    gt[0, 0, 0, 0] = 0  # invalid pixel: never counted
    pred = torch.full_like(gt, 10.0)
    err = torch.tensor([[0.1, 3.0, 0.2, 0.0, 1.0], [2.0, 0.05, 0.5, 0.0, 0.3]])
    pred[0, 0] = 10 * torch.exp(err)
    pred[1, 0] = 10 * torch.exp(-err)  # the error is |log|: the sign does not matter
    pred[2, 0] = 10 * torch.exp(err)  # a GT image: untouched
    valid = gt > 0
    is_pseudo = torch.tensor([True, True, False])
    kept = loss_filter_mask(pred, gt, valid, is_pseudo, 0.3)
    # image 0: 9 valid pixels → ⌈0.7·9⌉ = 7 kept; the two largest errors (3.0, 2.0) dropped
    assert int(kept[0].sum()) == 7 and not kept[0, 0, 0, 1] and not kept[0, 0, 1, 0] and not kept[0, 0, 0, 0]
    # image 1: 10 valid → 7 kept; 3.0, 2.0, 1.0 dropped
    assert int(kept[1].sum()) == 7 and not (kept[1, 0, 0, 1] or kept[1, 0, 1, 0] or kept[1, 0, 0, 4])
    assert torch.equal(kept[2], valid[2])


def test_pseudo_drop_top_in_the_batch_loss():
    from types import SimpleNamespace

    from mde.model import silog_loss
    from mde.train.objective import batch_loss

    g = torch.Generator().manual_seed(0)
    gt = torch.rand(2, 1, 4, 8, generator=g) * 20 + 1
    pred = gt * torch.exp(torch.randn(2, 1, 4, 8, generator=g) * 0.2)
    pred[1, 0, 0, :3] = gt[1, 0, 0, :3] * 8  # three gross pseudo-label errors
    lo = SimpleNamespace(form="bts", lam=0.85, alpha=10.0, min_depth=0.0, balance="pooled", pseudo_weight="auto",
                         confidence="off", pseudo_drop_top=0.1)
    got = batch_loss(pred, gt, torch.tensor([False, True]), lo)
    # by hand: image 1 keeps ⌈0.9·32⌉ = 29 pixels, the three gross errors out; image 0 all 32
    mask = torch.ones_like(gt, dtype=torch.bool)
    mask[1, 0, 0, :3] = False
    assert float(got) == pytest.approx(float(silog_loss(pred, gt, mask=mask)), rel=1e-6)


# --- config -------------------------------------------------------------------------------------


def test_hybrid_config_rules_and_defaults():
    cfg = load_config("tiny", ["train.objective=hybrid"])
    assert cfg.data.resolved_augment(cfg.model.noise, "hybrid") == "monodepth"
    assert (cfg.loss.photometric_weight, cfg.loss.smoothness_weight, cfg.data.stereo_splits) == (20.0, 0.1, None)
    with pytest.raises(ConfigError, match="predicts disparity"):
        load_config("tiny", ["train.objective=hybrid", "model.name=monodepth-effnet-b0"])
    with pytest.raises(ConfigError, match="no confidence maps"):
        load_config("tiny", ["train.objective=hybrid", "loss.confidence=weight"])
    for key in ("loss.photometric_weight=2", "loss.smoothness_weight=0.2", "data.stereo_splits=[unlabeled]"):
        with pytest.raises(ConfigError, match="options of train.objective = hybrid"):
            load_config("tiny", [key])
    with pytest.raises(ConfigError, match="no meaning with train.objective = stereo"):
        load_config("tiny", ["model.name=monodepth-effnet-b0", "train.objective=stereo", "loss.pseudo_drop_top=0.1"])
    with pytest.raises(ConfigError, match="pseudo_drop_top must be in"):
        load_config("tiny", ["loss.pseudo_drop_top=1.0"])
    # keys at their defaults stay out of the hashed dict: older configs keep their hashes
    d = Config().to_dict()
    for sec, key in (("loss", "pseudo_drop_top"), ("loss", "photometric_weight"), ("loss", "pseudo_weight"),
                     ("data", "stereo_splits")):
        assert key not in d[sec]


def test_pseudo_weight_auto_is_the_unlabeled_ratio_under_separate_batches():
    sep = ["data.unlabeled_ratio=3", "loss.balance=source"]
    assert load_config("tiny").pseudo_weight() == 1.0
    assert load_config("tiny", sep).pseudo_weight() == 3.0
    assert load_config("tiny", [*sep, "loss.pseudo_weight=1.0"]).pseudo_weight() == 1.0
    assert load_config("tiny", ["loss.balance=image", "loss.pseudo_weight=2.5"]).pseudo_weight() == 2.5
    # An explicit 1.0 where auto means 1 is the same config (the older default, same hash);
    # under separate batches auto (= r) and 1.0 are two configs, neither hashing like the
    # older weight-1 default (which omitted the key)
    assert load_config("tiny", ["loss.pseudo_weight=1.0"]).hash() == load_config("tiny").hash()
    a, b = load_config("tiny", sep), load_config("tiny", [*sep, "loss.pseudo_weight=1.0"])
    assert a.to_dict()["loss"]["pseudo_weight"] == "auto" and b.to_dict()["loss"]["pseudo_weight"] == 1.0
    assert len({a.hash(), b.hash()}) == 2
    # the dict round-trips (for_generation and the study rebuild configs from it)
    for c in (a, b):
        assert Config.from_dict(c.to_dict()).pseudo_weight() == c.pseudo_weight()


def test_print_config_lists_every_key_at_its_default(capsys):
    assert mde_main(["train", "--data", ".", "--out", "x", "--config", "tiny", "--print-config"]) == 0
    out = capsys.readouterr().out
    for key in ("pseudo_drop_top:", "photometric_weight:", "smoothness_weight:", "stereo_splits:",
                "pseudo_weight: auto", "objective: supervised", "unlabeled_ratio:", "balance:", "smoothness_axes:"):
        assert key in out, key


# --- budget -------------------------------------------------------------------------------------


def test_separate_batches_take_the_uniform_students_steps_and_hybrid_counts_pairs():
    from mde.train.budget import TrainRows, generation_config

    rows = TrainRows(labeled=32, unlabeled=200)
    base = load_config("cpu-study")  # 8 epochs, batch 4
    uniform = generation_config(base, 1, rows)[1]
    assert uniform.steps == 8 * (232 // 4)
    sep = base.replace({"iterate": {"student": {"data": {"unlabeled_ratio": 3}, "loss": {"balance": "source"}}}})
    gcfg, b = generation_config(sep, 1, rows)
    # r × batch = 12 pseudo-labelled rows a step: 16 batches an epoch, stretched to 29 epochs
    assert b.batches_per_epoch == 200 // 12 and abs(b.steps - uniform.steps) <= b.batches_per_epoch
    assert gcfg.train.epochs == round(uniform.steps / (200 // 12)) and gcfg.pseudo_weight() == 3.0
    assert gcfg.optim.lr_decay_start == round(5 * gcfg.train.epochs / 8)  # the schedule stretches along
    # the hybrid objective draws pairs (both cameras of a frame) and its teacher's own set holds
    # the unlabeled frames it learns from by their stereo terms
    hyb = base.replace({"train": {"objective": "hybrid"}})
    assert generation_config(hyb, 0, rows)[1].steps == 8 * ((32 + 200) // 2 // 4)
    assert generation_config(hyb.replace({"data": {"stereo_splits": []}}), 0, rows)[1].steps == 8 * (16 // 4)
    assert generation_config(hyb, 1, rows)[1].steps == 8 * (116 // 4)


# --- the world's frame partition ------------------------------------------------------------------


def _keys(path: Path) -> list[str]:
    import pyarrow.ipc as ipc

    with ipc.open_file(str(path)) as f:
        return [str(k) for i in range(f.num_record_batches) for k in f.get_batch(i).column("key").to_pylist()]


# --- training -----------------------------------------------------------------------------------


def _history(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "history.jsonl").read_text().splitlines()]


def test_hybrid_trains_from_the_cli_logs_its_terms_and_resumes_bitwise(tiny_data, tmp_path):
    out = tmp_path / "h"
    args = ["train", "--data", str(tiny_data), "--out", str(out), "--config", "tiny", "--objective", "hybrid",
            *[x for kv in [*HYBRID, "train.epochs=3", "train.steps_per_epoch=4"] for x in ("--set", kv)]]
    assert mde_main(args) == 0
    hist = _history(out)
    cfg = json.loads((out / "config.json").read_text())
    # the teacher's sources: the labeled split and the unlabeled one for the stereo terms only
    assert [Path(s["path"]).name for s in cfg["sources"]] == ["labeled", "unlabeled"]
    for rec in hist:
        assert {"silog", "photometric", "smoothness", "val_abs_rel"} <= set(rec)
        # every step's loss is SILog + 1 · photometric + 0.1 · smoothness, so the epoch means are too
        assert rec["loss"] == pytest.approx(rec["silog"] + 20 * rec["photometric"] + 0.1 * rec["smoothness"], rel=1e-5)
        assert 0 < rec["photometric"] < 1 and rec["silog"] > 0
    assert hist[-1]["steps"] == 12

    # a resume after a kill mid-epoch writes the same history and checkpoint
    from mde.train.loop import TrainJob, train
    from mde.train.budget import with_stereo_sources

    class Stop(Exception):
        pass

    def stop_at(step: int, loss: float) -> None:
        if step == 6:
            raise Stop

    full = load_config("tiny", [*HYBRID, "train.epochs=3", "train.steps_per_epoch=4", "train.checkpoint_every=1"])
    from mde.train.data import SourceSpec

    sources = with_stereo_sources(full, tiny_data, [SourceSpec(tiny_data / "labeled")])
    b = tmp_path / "b"
    with pytest.raises(Stop):
        train(TrainJob(config=full, sources=sources, out=b, val_data=tiny_data, on_step=stop_at))
    train(TrainJob(config=full, sources=sources, out=b, val_data=tiny_data))
    ref = tmp_path / "ref"
    train(TrainJob(config=full, sources=sources, out=ref, val_data=tiny_data))
    assert (b / "history.jsonl").read_bytes() == (ref / "history.jsonl").read_bytes()
    from mde.format import checkpoint as ckpt_io

    sa, sr = ckpt_io.load(b / "checkpoint.safetensors")["model"], ckpt_io.load(ref / "checkpoint.safetensors")["model"]
    assert all(torch.equal(sa[k], sr[k]) for k in sr)


def test_hybrid_iterate_one_generation_with_filtering(tiny_data, tmp_path):
    from mde.loop.iterate import IterateJob, iterate

    cfg = load_config("tiny", [*HYBRID, "train.epochs=1", "train.steps_per_epoch=3",
                               "iterate.student={train: {epochs: 1, steps_per_epoch: 3}, loss: {pseudo_drop_top: 0.1}}",
                               "iterate.eval_protocols=[garg]"])
    summary = iterate(IterateJob(config=cfg, data=tiny_data, out=tmp_path / "run", generations=1, progress=False))
    assert summary is not None
    run = tmp_path / "run"
    s_cfg = json.loads((run / "gen1" / "config.json").read_text())
    assert s_cfg["config"]["train"]["objective"] == "hybrid" and s_cfg["config"]["loss"]["pseudo_drop_top"] == 0.1
    # the student's unlabeled split is its pseudo-labelled source, not added again for stereo
    assert [(Path(s["path"]).name, s["depth_from"] is not None) for s in s_cfg["sources"]] == [
        ("labeled", False), ("unlabeled", True)]
    for g in (0, 1):
        rec = _history(run / f"gen{g}")[-1]
        assert {"silog", "photometric", "smoothness"} <= set(rec) and rec["steps"] == 3


def test_too_many_photometric_scales_for_the_training_size_is_a_config_error(tiny_data, tmp_path, capfd):
    # tiny_data is 32×64: 4 scales leave 4×8, 5 leave 2×4 (less than the 3×3 SSIM window)
    rc = mde_main(["train", "--data", str(tiny_data), "--out", str(tmp_path / "r"), "--config", "tiny",
                   "--set", "train.epochs=1", "--set", "train.steps_per_epoch=1", "--set", "loss.photometric_scales=5",
                   *sum((["--set", s] for s in HYBRID), [])])
    err = capfd.readouterr().err
    assert rc == ConfigError.exit_code and "photometric_scales = 5" in err and "3×3" in err and "Traceback" not in err
