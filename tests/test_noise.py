"""Stronger noise (issue 13 item 5): augmentation configs as mappings, crop-and-stretch with
metric depth, RandAugment, the ``student-strong`` preset and the dropout placement — and the
proof that the thesis's paths did not move (golden values recorded before the change)."""

from __future__ import annotations

import dataclasses
import hashlib
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from mde import _native
from mde.data import ShardLoader, augment_sample, preset
from mde.data.augment import PRESETS, canonical, config
from mde.data.synth import synth_frame, write_split
from mde.errors import ConfigError, InputError
from mde.train.config import Config, load_config

# --- golden values: recorded with the code before this change (commit 3efeb5f) ----------------

GOLDEN = {
    "loader/none": "7391b7ba7d471210c7a167c229d0865ed444c9d9f8cd6d07e0f5ed53a94ac9e0",
    "loader/none/32x64": "272e85eb0f7d1c17031582ac6fa15a14a59f5cd578f9750961226f6959325c15",
    "loader/default": "c382b1f4af5f99bb4dd91b8b452cd414113651e7af3c834331d6a68a7119d91c",
    "loader/default/32x64": "2115ff828ee03e4f0520ec79020eabb582e843ae62f06dcd8dd9299dba3dfdc1",
    "loader/student": "cdbe525963aafaf80b7afe4ceeccf7cf520cd7f9fa2d3280168a16fe823d36e2",
    "loader/student/32x64": "2eaaa0b89283c77dfa12c8b97844c77597b9143baf3a23474775d52eef0f6dbc",
    "sample/default": "5a34a3b4f07c374591a85a22acb10637585d4c1e0d2510c4af4914ae515433da",
    "sample/student": "5f743836120d22e2c5e251bd8601235e38b213cf0aa5c705a67d49517b44176e",
    "thesis/gen0/batches": "953d86a4ae30d4a959cb75116625be9474fa29004c988b4453a010037e5cb46a",
    "thesis/gen0/loss": ["0x1.c09e1a0000000p+2", "0x1.c5c0d40000000p+2", "0x1.a302020000000p+2",
                         "0x1.a19c0c0000000p+2", "0x1.bbb6b80000000p+2", "0x1.bd69bc0000000p+2"],
    "thesis/gen1/batches": "5c2952a9c3c4f59ea7bfc61f78a051bba4ca2d5e6bd2598b42ad96b2c7960863",
    "thesis/gen1/loss": ["0x1.aba0620000000p+2", "0x1.c8ce500000000p+2", "0x1.9c840c0000000p+2",
                         "0x1.c03e020000000p+2", "0x1.ab1f180000000p+2", "0x1.c76ea20000000p+2"],
    # B0 (noise on, rates [1, 1, 1]) at 64×128, one thread: a train-mode forward and the state dict.
    # The module tree (name, class, dropout / drop-path rate; parameterless Identity left out).
    # No forward-output golden: CPU conv numerics change between torch releases (2.15 → 2.16
    # did), so such a digest tests torch, not mde. The old and new code's train-mode forward
    # were compared under one torch (2.16) when this test was changed: identical.
    "model/modules": "b4da0496029248dd65661183b78b14de47dadf2dcfc647bfaab9e3db1c717046",
    # Parameter and buffer names, shapes and dtypes (their initial values depend on torch's
    # init kernels, which also changed in 2.16).
    "model/state_dict": "2e493c51046391331f535d9a1053257ea6d5b18f992df49b490745eec96e87eb",
}


@pytest.fixture(scope="module")
def split(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("noise") / "labeled"
    write_split(d, 24, 48, 96, shard_rows=8, batch_rows=4, null_depth_every=7)
    return d


def batches(split: Path, augment, seed: int, epoch: int, output_size=None) -> tuple[str, list[dict]]:
    ld = ShardLoader(split, 4, augment=augment, seed=seed, normalize="imagenet", threads=1, output_size=output_size)
    ld.set_epoch(epoch)
    bs = list(ld)
    h = hashlib.sha256()
    for b in bs:
        h.update(b["image"].tobytes())
        h.update(b["depth"].tobytes())
    return h.hexdigest(), bs


def test_older_presets_batches_are_byte_identical(split):
    for aug in ("none", "default", "student"):
        assert batches(split, aug, 3, 1)[0] == GOLDEN[f"loader/{aug}"], aug
        assert batches(split, aug, 3, 1, (32, 64))[0] == GOLDEN[f"loader/{aug}/32x64"], aug
    img, dep = synth_frame(5, 48, 96)
    for aug in ("default", "student"):
        h = hashlib.sha256()
        for i in range(16):
            x, y, p = augment_sample(img, dep / 256.0, aug, 7, 2, i)
            h.update(x.tobytes())
            h.update(y.tobytes())
            assert p["depth_scale"] == 1.0 and p["randaugment"] == []
        assert h.hexdigest() == GOLDEN[f"sample/{aug}"], aug


def test_thesis_preset_batches_and_loss_are_byte_identical(split):
    from mde.model import silog_loss

    for g in (0, 1):  # the noisy teacher and a student
        cfg = load_config("thesis").for_generation(g)
        aug = cfg.data.resolved_augment(cfg.model.noise)
        assert aug == "default"
        digest, bs = batches(split, aug, cfg.train.seed, 2)
        assert digest == GOLDEN[f"thesis/gen{g}/batches"]
        lo = cfg.loss
        losses = []
        for b in bs:
            pred = 1.0 + 70.0 * torch.sigmoid(torch.from_numpy(b["image"]).mean(1, keepdim=True))
            loss = silog_loss(pred, torch.from_numpy(b["depth"]), form=lo.form, lam=lo.lam, alpha=lo.alpha,
                              min_depth=lo.min_depth)
            losses.append(float(loss).hex())
        assert losses == GOLDEN[f"thesis/gen{g}/loss"]


def test_default_dropout_placement_is_byte_identical():
    from mde.model import create

    torch.manual_seed(0)
    m = create("effnet-b0-wasp", noise=True, wasp_rates=[1, 1, 1])
    tree = hashlib.sha256()
    for name, mod in m.named_modules():
        if not isinstance(mod, torch.nn.Identity):
            tree.update(f"{name}:{type(mod).__name__}:{getattr(mod, 'p', '')}:{getattr(mod, 'drop_prob', '')};".encode())
    assert tree.hexdigest() == GOLDEN["model/modules"]
    sd = hashlib.sha256()
    for k, v in m.state_dict().items():
        sd.update(f"{k}:{tuple(v.shape)}:{v.dtype};".encode())
    assert sd.hexdigest() == GOLDEN["model/state_dict"]
    assert "dropout_at" not in m.config.to_dict()  # checkpoints written before the key stay identical


# --- crop-and-stretch keeps metric depth -------------------------------------------------------


def square_scene(h: int, w: int, side: int, z: float) -> tuple[np.ndarray, np.ndarray]:
    """A fronto-parallel bright square of ``side`` px at depth ``z`` m, centred, on a dark plane
    at 3·z: (H, W, 3) uint8 and (H, W) float32 metres."""
    img = np.full((h, w, 3), 30, np.uint8)
    depth = np.full((h, w), 3.0 * z, np.float32)
    t, left = (h - side) // 2, (w - side) // 2
    img[t : t + side, left : left + side] = 220
    depth[t : t + side, left : left + side] = z
    return img, depth


def apparent(img: np.ndarray, depth: np.ndarray) -> tuple[float, float]:
    """(apparent side = √ bright area in output pixels, the median depth over it)."""
    mask = img[0] > 0.5
    return math.sqrt(mask.sum()), float(np.median(depth[mask]))


@pytest.mark.parametrize("output_size", [None, (100, 240)])
def test_crop_and_stretch_keeps_depth_consistent_with_the_image_geometry(output_size):
    """Pinhole: an object of size S at depth Z appears a = f·S/Z, so a·Z is fixed for a given
    camera. A crop of side scale s stretched to the output raises the apparent focal length by
    1/s. With ``crop_depth: scale`` the target depth becomes s·Z and a·Z stays what it was
    without the crop; with ``keep`` it grows by 1/s."""
    h, w, side, z = 200, 400, 60, 20.0
    img, dep = square_scene(h, w, side, z)
    x0, d0, _ = augment_sample(img, dep, None, 0, 0, 0, output_size=output_size)
    a0, z0 = apparent(x0, d0)
    ref = a0 * z0
    for s in (0.6, 0.75, 0.9):
        for mode in ("scale", "keep"):
            cfg = {"crop_p": 1.0, "crop_scale": [s, s], "crop_depth": mode}
            for i in range(4):
                x, d, p = augment_sample(img, dep, cfg, 1, 0, i, output_size=output_size)
                a, zc = apparent(x, d)
                assert p["crop"] and abs(a / a0 - 1 / s) < 0.02 * (1 / s)  # it does look 1/s larger
                if mode == "scale":
                    assert p["depth_scale"] == pytest.approx(s, abs=0.005)
                    assert abs(a * zc / ref - 1) < 0.02, (s, a, zc, ref)
                    # Every valid depth is a stored one times the factor (never blended).
                    assert np.allclose(np.unique(d[d > 0]), np.unique(dep) * np.float32(p["depth_scale"]))
                else:
                    assert p["depth_scale"] == 1.0 and zc == z
                    assert abs(a * zc / ref - 1 / s) < 0.02 / s, (s, a, zc, ref)


def test_loader_scales_depth_as_augment_sample_does(split):
    from tests.test_loader import read_split

    src = read_split(split)
    ld = ShardLoader(split, 6, augment="student-strong", seed=4, normalize="none", threads=1)
    keep = ShardLoader(split, 6, augment={"preset": "student-strong", "crop_depth": "keep"}, seed=4,
                       normalize="none", threads=1)
    n_scaled = 0
    for b, k in zip(ld, keep, strict=True):
        for j, key in enumerate(b["keys"]):
            img, dep = src[key]
            if dep is None:
                continue
            x, d, p = augment_sample(img, dep.astype(np.float32) / 256.0, "student-strong", 4, 0,
                                     int(b["seed_index"][j]))
            assert np.array_equal(b["image"][j], x) and np.array_equal(b["depth"][j, 0], d)
            assert np.array_equal(k["image"][j], x)  # the crop's depth rule leaves the image alone
            assert np.array_equal(b["depth"][j, 0], k["depth"][j, 0] * np.float32(p["depth_scale"]))
            n_scaled += p["depth_scale"] != 1.0
    assert n_scaled >= 3


# --- RandAugment ------------------------------------------------------------------------------


def test_randaugment_off_is_identical_on_changes_only_the_image():
    img, dep = synth_frame(3, 48, 96)
    depth = dep / 256.0
    on = {"preset": "student", "randaugment_n": 2, "randaugment_m": 27}
    zero = {"preset": "student", "randaugment_n": 0, "randaugment_m": 27}  # N = 0 is off, whatever M
    changed = 0
    for i in range(24):
        a = augment_sample(img, depth, "student", 2, 1, i)
        z = augment_sample(img, depth, zero, 2, 1, i)
        b = augment_sample(img, depth, on, 2, 1, i)
        assert np.array_equal(a[0], z[0]) and np.array_equal(a[1], z[1])
        assert np.array_equal(a[1], b[1]), "depth is untouched"
        assert a[2]["randaugment"] == [] and {**b[2], "randaugment": []} == a[2]  # no other draw moved
        assert len(b[2]["randaugment"]) == 2
        assert all(op in {"autocontrast", "equalize", "brightness", "color", "contrast", "sharpness",
                          "posterize", "solarize"} for op, _ in b[2]["randaugment"])
        changed += not np.array_equal(a[0], b[0])
        again = augment_sample(img, depth, on, 2, 1, i)
        assert np.array_equal(again[0], b[0]) and again[2] == b[2]  # deterministic in (seed, epoch, index)
    assert changed >= 22
    other = augment_sample(img, depth, on, 2, 2, 0)
    assert not np.array_equal(other[0], augment_sample(img, depth, on, 2, 1, 0)[0])


def test_randaugment_magnitude_scale():
    img, _ = synth_frame(1, 32, 64)
    for m, enhance in ((0, 1.0), (15, 1.45), (30, 1.9)):
        for i in range(12):
            _, _, p = augment_sample(img, None, {"randaugment_n": 3, "randaugment_m": m}, 0, 0, i)
            for op, arg in p["randaugment"]:
                if op in ("brightness", "color", "contrast", "sharpness"):
                    assert arg == pytest.approx(enhance) or arg == pytest.approx(2 - enhance)
                elif op == "posterize":
                    assert arg == 8 - round(4 * m / 30)
                elif op == "solarize":
                    assert arg == pytest.approx(255 * (1 - m / 30))
    with pytest.raises(InputError, match="randaugment_m"):
        config({"randaugment_m": 31})


# --- presets and config mappings --------------------------------------------------------------


def test_student_strong_preset():
    assert "student-strong" in PRESETS
    s, ss = preset("student"), preset("student-strong")
    assert {k: v for k, v in ss.items() if k not in ("crop_depth", "randaugment_n", "randaugment_m")} == \
        {k: v for k, v in s.items() if k not in ("crop_depth", "randaugment_n", "randaugment_m")}
    assert (ss["crop_depth"], ss["randaugment_n"], ss["randaugment_m"]) == ("scale", 2, 27.0)
    for name in ("none", "default", "student"):
        p = preset(name)
        assert (p["crop_depth"], p["randaugment_n"], p["randaugment_m"]) == ("keep", 0, 0.0), name
    assert ss["saturation"] != [1.0, 1.0] and ss["crop_p"] > 0 and ss["rotate_p"] > 0


def test_augment_mapping_in_the_training_config(split):
    def cfg(aug) -> Config:
        return load_config({"data": {"augment": aug}})

    a = cfg({"preset": "student", "randaugment_n": 2, "randaugment_m": 9, "rotate_deg": 2.5})
    assert a.data.augment == {"preset": "student", "randaugment_n": 2, "randaugment_m": 9.0}  # canonical
    b = cfg({"randaugment_m": 9.0, "randaugment_n": 2, "preset": "student"})
    assert a.hash() == b.hash() and a.to_dict() == b.to_dict()
    c = cfg({"crop_scale": (0.5, 1), "crop_p": 1})  # tuples and ints: the loader's types
    assert c.data.augment == {"preset": "none", "crop_p": 1.0, "crop_scale": [0.5, 1.0]}
    assert cfg({"preset": "default", "hflip_p": 0.5}).data.augment == "default"
    assert cfg({"preset": "default"}).hash() == cfg("default").hash()
    assert Config().hash() == cfg("auto").hash()
    # --set builds the same mapping.
    s = load_config(None, ["data.augment.preset=student", "data.augment.randaugment_n=2",
                           "data.augment.randaugment_m=9"])
    assert s.hash() == a.hash()
    assert a.data.resolved_augment(False) == a.data.augment  # explicit beats auto
    # The loader takes the resolved mapping as it is.
    ld = ShardLoader(split, 4, augment=a.data.resolved_augment(True), seed=0)
    assert ld.augment == config(a.data.augment) and ld.augment["randaugment_n"] == 2
    assert canonical("student") == "student"
    assert _native.augment_config("default") == preset("default") == config("default")
    # Errors are found when the config is read, and name the key.
    for bad, msg in [
        ({"hflip": 0.5}, r"data\.augment: .*unknown key \"hflip\""),
        ({"randaugment_m": 40}, r"data\.augment: .*randaugment_m = 40 must be in \[0, 30\]"),
        ({"crop_depth": "stretch"}, r"data\.augment: .*crop_depth: unknown variant `stretch`"),
        ({"randaugment_n": 1.5}, r"data\.augment: .*randaugment_n: "),
        ({"preset": "wild"}, r"data\.augment: .*preset must be one of"),
        ({"crop_scale": [0.9, 0.5]}, r"data\.augment: .*crop_scale"),
    ]:
        with pytest.raises(ConfigError, match=msg):
            cfg(bad)
    with pytest.raises(ConfigError, match="data.augment must be one of .*student-strong.* or a mapping"):
        cfg("wild")


# --- dropout placement ------------------------------------------------------------------------


def _model(at: str):
    from mde.model import create

    torch.manual_seed(0)
    return create("effnet-b0-wasp", noise=True, dropout=0.5, drop_path_rate=0.0, wasp_rates=[1, 1, 1],
                  dropout_at=at)


def test_dropout_placement_which_paths_bypass_it():
    """Zero the tensor the dropout acts on (what dropout does to a dropped channel): with the
    dropout on the WASP output, or after the s32 fusion, the depth still depends on the image
    through the skips; on the last decoder features nothing gets past it."""
    x1 = torch.randn(1, 3, 64, 128, generator=torch.Generator().manual_seed(1))
    x2 = torch.randn(1, 3, 64, 128, generator=torch.Generator().manual_seed(2))
    spread = {}
    for at in ("wasp", "s32", "output"):
        m = _model(at).eval()
        target = m.decoder.wasp.fuse[-1] if at == "wasp" else m.decoder.drop
        assert isinstance(target, torch.nn.Dropout)
        handle = target.register_forward_hook(lambda mod, inp, out: torch.zeros_like(out))
        with torch.no_grad():
            spread[at] = float((m(x1) - m(x2)).abs().max())
        handle.remove()
    assert spread["wasp"] > 1e-3 and spread["s32"] > 1e-3, spread  # bypassed by the skips
    assert spread["output"] == 0.0, spread  # on every path


def test_dropout_placement_acts_in_train_mode_only():
    x = torch.randn(2, 3, 64, 128, generator=torch.Generator().manual_seed(3))
    for at in ("wasp", "s32", "output"):
        m = _model(at)
        calls = []
        target = m.decoder.wasp.fuse[-1] if at == "wasp" else m.decoder.drop
        target.register_forward_hook(lambda mod, inp, out: calls.append(not torch.equal(inp[0], out)))
        m.train()
        with torch.no_grad():
            torch.manual_seed(10)
            a = m(x)
            torch.manual_seed(11)
            b = m(x)
        assert calls == [True, True], at  # the dropout at that place ran and dropped something
        assert not torch.equal(a, b), at
        m.eval()
        with torch.no_grad():
            assert torch.equal(m(x), m(x)), at
        # Only one place drops: the others are p = 0 or identities.
        if at != "wasp":
            assert m.decoder.wasp.fuse[-1].p == 0.0
        assert sum(isinstance(mod, torch.nn.Dropout) and mod.p > 0 for mod in m.decoder.modules()) == 1


def test_dropout_at_config():
    from mde.model import ModelConfig, create_from_config

    base = load_config("thesis")
    moved = load_config("thesis", ["model.dropout_at=output"])
    assert "dropout_at" not in base.to_dict()["model"] and base.hash() == load_config(None).hash()
    assert moved.hash() != base.hash() and moved.to_dict()["model"]["dropout_at"] == "output"
    mc = moved.for_generation(1).model.model_config()
    assert mc.to_dict()["dropout_at"] == "output"
    assert ModelConfig.from_dict(mc.to_dict()).to_dict() == mc.to_dict()
    assert create_from_config(mc.to_dict()).decoder.dropout_at == "output"
    with pytest.raises(ConfigError, match="dropout_at must be one of"):
        load_config(None, ["model.dropout_at=head"])
    assert dataclasses.asdict(ModelConfig())["dropout_at"] == "wasp"
