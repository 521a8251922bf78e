"""The Rust shard loader (mde.data.ShardLoader) and its augmentation.

Datasets are written directly with pyarrow in the prepared-split schema (mde.data.synth), at
small sizes, in tmp_path.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from mde import _native
from mde.data import ShardLoader, Source, augment_sample, preset
from mde.data.synth import key_of, synth_frame, write_pseudo_split, write_split
from mde.errors import InputError

H, W = 32, 64
MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)


def read_split(d: Path) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """key → (image (H, W, 3) uint8, depth (H, W) uint16 or None), with plain pyarrow."""
    man = json.loads((d / "manifest.json").read_text())
    out = {}
    for e in man["shards"]:
        with pa.memory_map(str(d / e["file"])) as src:
            r = pa.ipc.open_file(src)
            for i in range(r.num_record_batches):
                for row in r.get_batch(i).to_pylist():
                    h, w = row["height"], row["width"]
                    img = np.frombuffer(row["image"], np.uint8).reshape(h, w, 3)
                    dep = row.get("depth")
                    out[row["key"]] = (img, None if dep is None else np.frombuffer(dep, "<u2").reshape(h, w))
    return out


@pytest.fixture(scope="module")
def split(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("data") / "labeled"
    write_split(d, 50, H, W, shard_rows=16, batch_rows=5, null_depth_every=9)
    return d


def keys_of(batches) -> list[str]:
    return [k for b in batches for k in b["keys"]]


# --- numpy re-implementation of the augmentation (docs/loader.md) ---------------------------------


def np_color(img: np.ndarray, p: dict) -> np.ndarray:
    """(H, W, 3) uint8 → (3, H, W) float32 in [0, 1], the photometric block."""
    out = np.empty((3,) + img.shape[:2], np.float32)
    for c in range(3):
        lut = np.array(
            [min(max(math.pow(v / 255.0, p["gamma"]) * p["brightness"] * p["gain"][c], 0.0), 1.0) for v in range(256)]
        ).astype(np.float32)
        out[c] = lut[img[..., c]]
    if p["saturation"] != 1.0:
        grey = np.float32(0.299) * out[0] + np.float32(0.587) * out[1] + np.float32(0.114) * out[2]
        out = np.clip(grey + np.float32(p["saturation"]) * (out - grey), 0, 1).astype(np.float32)
    return out


def np_normalize(x: np.ndarray) -> np.ndarray:
    return (x - MEAN[:, None, None]) * (np.float32(1) / STD)[:, None, None]  # the loader multiplies


def np_rotation_source(h: int, w: int, angle: float):
    s, c = math.sin(math.radians(angle)), math.cos(math.radians(angle))
    cx, cy = w / 2.0, h / 2.0
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    dx, dy = xx + 0.5 - cx, yy + 0.5 - cy
    sx = cx + c * dx - s * dy
    sy = cy + s * dx + c * dy
    inside = (sx >= 0) & (sx < w) & (sy >= 0) & (sy < h)
    return sx, sy, inside


def np_rotate_nearest(d: np.ndarray, angle: float) -> np.ndarray:
    h, w = d.shape
    sx, sy, inside = np_rotation_source(h, w, angle)
    ix = np.clip(np.floor(sx).astype(int), 0, w - 1)
    iy = np.clip(np.floor(sy).astype(int), 0, h - 1)
    return np.where(inside, d[iy, ix], 0).astype(d.dtype)


def np_warp(img: np.ndarray, box: tuple[int, int, int, int] | None, angle: float) -> np.ndarray:
    """One bilinear pass: output pixel → rotation about the output centre → crop box scaled onto
    the output → source (edge-clamped taps), black where the rotation leaves the frame."""
    h, w, _ = img.shape
    top, left, ch, cw = box if box is not None else (0, 0, h, w)
    sx, sy, inside = np_rotation_source(h, w, angle)
    u, v = left + sx * (cw / w) - 0.5, top + sy * (ch / h) - 0.5
    x0, y0 = np.floor(u), np.floor(v)
    fx, fy = (u - x0).astype(np.float32)[..., None], (v - y0).astype(np.float32)[..., None]
    xa, xb = np.clip(x0, 0, w - 1).astype(int), np.clip(x0 + 1, 0, w - 1).astype(int)
    ya, yb = np.clip(y0, 0, h - 1).astype(int), np.clip(y0 + 1, 0, h - 1).astype(int)
    f = img.astype(np.float32)
    top_ = f[ya, xa] * (1 - fx) + f[ya, xb] * fx
    bot = f[yb, xa] * (1 - fx) + f[yb, xb] * fx
    val = np.clip(top_ * (1 - fy) + bot * fy + 0.5, 0, 255).astype(np.uint8)
    return np.where(inside[..., None], val, 0).astype(np.uint8)


def np_geometry(img: np.ndarray, depth: np.ndarray, p: dict) -> tuple[np.ndarray, np.ndarray]:
    """Crop-rescale + rotation (one bilinear pass for the image; Rust's sparse nearest then a
    nearest rotation for depth), then the flip — as documented."""
    h, w = depth.shape
    img = np_warp(img, p["crop_box"], p["angle"])
    if p["crop"]:
        top, left, ch, cw = p["crop_box"]
        depth = _native.resize_depth(np.ascontiguousarray(depth[top : top + ch, left : left + cw]), h, w, "nearest")
    if p["angle"] != 0.0:
        depth = np_rotate_nearest(depth, p["angle"])
    if p["flip"]:
        img, depth = img[:, ::-1], depth[:, ::-1]
    return np.ascontiguousarray(img), np.ascontiguousarray(depth)


# --- tests ------------------------------------------------------------------------------------------


def test_shapes_len_and_values(split):
    loader = ShardLoader([Source(split)], 4, normalize="none", threads=2)
    assert len(loader) == 12 and loader.num_samples == 50 and loader.num_rows == 50
    batches = list(loader)
    assert len(batches) == 12
    b = batches[0]
    assert b["image"].shape == (4, 3, H, W) and b["image"].dtype == np.float32
    assert b["depth"].shape == (4, 1, H, W) and b["depth"].dtype == np.float32
    assert b["index"].dtype == np.int64 and len(b["keys"]) == 4
    assert all(0.0 <= bb["image"].min() and bb["image"].max() <= 1.0 for bb in batches)
    src = read_split(split)
    for bb in batches:
        for i, k in enumerate(bb["keys"]):
            img, dep = src[k]
            assert np.array_equal(bb["image"][i], np.transpose(img, (2, 0, 1)).astype(np.float32) / 255)
            want = np.zeros((H, W), np.float32) if dep is None else dep.astype(np.float32) / 256
            assert np.array_equal(bb["depth"][i, 0], want)  # null depth (no GT) → all invalid
            assert loader.key(bb["index"][i]) == k
    assert len(list(ShardLoader(split, 4, drop_last=False))) == 13


def test_same_seed_identical_batches(split):
    a = list(ShardLoader(split, 4, augment="student", seed=5, threads=1, prefetch=0))
    b = list(ShardLoader(split, 4, augment="student", seed=5, threads=2, prefetch=3))
    assert len(a) == 12 and keys_of(a) == keys_of(b)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x["image"], y["image"]) and np.array_equal(x["depth"], y["depth"])
    c = list(ShardLoader(split, 4, augment="student", seed=6))
    assert keys_of(c) != keys_of(a)


def test_recycled_buffers_give_the_same_batches(split):
    # Batches dropped by the consumer hand their memory back for later batches; those must come
    # out exactly as fresh ones, including the all-zero depth of rows without ground truth.
    held = list(ShardLoader(split, 4, augment="student", seed=3, threads=2))
    addresses, n = set(), 0
    for b, want in zip(ShardLoader(split, 4, augment="student", seed=3, threads=2), held, strict=True):
        addresses.add(b["image"].__array_interface__["data"][0])
        assert b["keys"] == want["keys"]
        assert np.array_equal(b["image"], want["image"]) and np.array_equal(b["depth"], want["depth"])
        n += 1
        del b  # the buffers go back to the pool here
    assert len(addresses) < n  # memory was in fact reused
    assert any(not w["depth"][i].any() for w in held for i in range(len(w["keys"])))  # null-depth rows seen


def test_epoch_changes_order_and_augmentation(split):
    loader = ShardLoader(split, 5, augment="default", seed=1)
    e0 = list(loader)
    loader.set_epoch(1)
    assert loader.epoch == 1
    e1 = list(loader)
    assert keys_of(e0) != keys_of(e1) and sorted(keys_of(e0)) == sorted(keys_of(e1))
    loader.set_epoch(0)
    assert keys_of(list(loader)) == keys_of(e0)
    unshuffled = ShardLoader(split, 5, shuffle=False)
    assert keys_of(list(unshuffled)) == [key_of(i) for i in range(50)]


def test_two_ranks_disjoint_and_cover(split):
    whole = ShardLoader(split, 1, seed=3, drop_last=False)
    whole.set_epoch(2)
    perm = whole.epoch_indices()
    for world in (2, 3):
        per_rank = 50 // world
        seen = []
        for rank in range(world):
            l = ShardLoader(split, 4, seed=3, rank=rank, world_size=world, drop_last=False, augment="default")
            l.set_epoch(2)
            assert l.num_samples == per_rank and len(l) == math.ceil(per_rank / 4)
            idx = np.concatenate([b["index"] for b in l])
            assert np.array_equal(idx, perm[rank::world][:per_rank])  # perm[rank::world_size], truncated
            seen.append(set(idx.tolist()))
        assert sum(len(s) for s in seen) == len(set.union(*seen)) == per_rank * world  # disjoint
        assert set.union(*seen) == set(perm[: per_rank * world].tolist())  # only the tail is dropped
    # A sample's augmentation does not depend on the world size.
    l1 = ShardLoader(split, 50, seed=3, augment="student")
    l2 = ShardLoader(split, 25, seed=3, augment="student", rank=1, world_size=2)
    a, b = l1.load_batch(0), l2.load_batch(0)
    pos = {int(i): j for j, i in enumerate(a["index"])}
    for j, i in enumerate(b["index"]):
        assert np.array_equal(b["image"][j], a["image"][pos[int(i)]])


def test_flip_keeps_image_and_depth_aligned(tmp_path):
    # Asymmetric frames: a bright block and the only valid depth in the top-left corner.
    frames = []
    for i in range(8):
        img, _ = synth_frame(i, H, W)
        dep = np.zeros((H, W), np.uint16)
        dep[: H // 2, : W // 6] = 256 * (3 + i)
        frames.append((img, dep))
    write_split(tmp_path / "s", 8, H, W, frames=frames)
    cfg = {"preset": "none", "hflip_p": 1.0}
    for b in ShardLoader(tmp_path / "s", 4, augment=cfg, normalize="none"):
        for j in range(4):
            img, dep = b["image"][j], b["depth"][j, 0]
            i = int(b["index"][j])
            assert np.array_equal(dep, frames[i][1][:, ::-1] / 256)
            assert np.array_equal(img, np.transpose(frames[i][0][:, ::-1], (2, 0, 1)) / np.float32(255))
            assert dep[: H // 2, -(W // 6) :].min() > 0 and dep[:, : W - W // 6].max() == 0
            assert img[2, : H // 2, -(W // 6) :].max() <= 41 / 255  # the yellow block moved right
    # Under the full student noise, valid depth still sits on the block (geometry is shared).
    hits = []
    for b in ShardLoader(tmp_path / "s", 4, augment="student", normalize="none", seed=2):
        for j in range(4):
            valid = b["depth"][j, 0] > 0
            yellow = (b["image"][j, 0] > 0.6) & (b["image"][j, 2] < 0.45)
            hits.append((valid & yellow).sum() / valid.sum())
    assert np.mean(hits) > 0.9, hits


def test_output_depth_values_come_from_source(split):
    src = read_split(split)
    n = 0
    for epoch in range(3):
        l = ShardLoader(split, 5, augment="student", seed=epoch, output_size=(24, 40))
        l.set_epoch(epoch)
        for b in l:
            assert b["image"].shape == (5, 3, 24, 40)
            for j, k in enumerate(b["keys"]):
                dep = src[k][1]
                allowed = {0} if dep is None else set(np.unique(dep).tolist()) | {0}
                got = set(np.unique(np.round(b["depth"][j, 0] * 256).astype(int)).tolist())
                assert got <= allowed
                n += 1
    assert n == 150


def test_parameters_stay_in_range():
    img, dep = synth_frame(0, H, W)
    for name in ("none", "default", "student"):
        cfg = preset(name)
        flips = crops = rots = colors = 0
        for i in range(400):
            _, _, p = augment_sample(img, dep / 256.0, name, 11, 3, i)
            flips += p["flip"]
            colors += p["color"]
            if p["color"]:
                for k in ("gamma", "brightness", "saturation"):
                    assert cfg[k][0] <= p[k] <= cfg[k][1], (name, k, p[k])
                assert all(cfg["gain"][0] <= g <= cfg["gain"][1] for g in p["gain"])
            else:
                assert (p["gamma"], p["brightness"], p["gain"], p["saturation"]) == (1.0, 1.0, [1.0] * 3, 1.0)
            if p["crop"]:
                crops += 1
                top, left, ch, cw = p["crop_box"]
                assert 0 <= top and top + ch <= H and 0 <= left and left + cw <= W
                assert cfg["crop_scale"][0] - 0.05 <= ch / H <= 1 and cfg["crop_scale"][0] - 0.05 <= cw / W <= 1
                assert cfg["crop_scale"][0] <= p["crop_scale"] <= cfg["crop_scale"][1]
            rots += p["rotate"]
            assert abs(p["angle"]) <= cfg["rotate_deg"]
        for count, prob in ((flips, cfg["hflip_p"]), (colors, cfg["color_p"]), (crops, cfg["crop_p"]), (rots, cfg["rotate_p"])):
            assert abs(count / 400 - prob) < 0.1, (name, count, prob)
    # Deterministic in (seed, epoch, index) alone: a fresh process (its own frame, no draws
    # before) and a fresh copy of the frame draw what this process drew after 1200 other draws.
    a = augment_sample(img, None, "student", 1, 2, 3)
    code = ("import json, sys, numpy as np; from mde.data import augment_sample; from mde.data.synth import synth_frame; "
            "img = synth_frame(0, %d, %d)[0]; "
            "x, _, p = augment_sample(img, None, 'student', 1, 2, 3); "
            "print(json.dumps([p, float(x.sum())]))" % (H, W))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                                        os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    p_child, sum_child = json.loads(out.stdout.strip().splitlines()[-1])
    assert p_child == json.loads(json.dumps(a[2])) and sum_child == float(a[0].sum())
    b = augment_sample(img.copy(), None, "student", 1, 2, 3)
    assert np.array_equal(a[0], b[0]) and a[2] == b[2]
    c = augment_sample(img, None, "student", 1, 3, 3)  # and the epoch does change it
    assert a[2] != c[2]
    with pytest.raises(InputError, match="unknown key"):
        augment_sample(img, None, {"hflip": 1.0}, 0, 0, 0)
    with pytest.raises(ValueError, match="augment must be one of"):
        ShardLoader("x", 1, augment="wild")


def test_matches_numpy_reimplementation(split):
    src = read_split(split)
    # Flip + photometric + normalisation: exact.
    cfg = {"preset": "student", "color_p": 0.7, "crop_p": 0.0, "rotate_p": 0.0}
    loader = ShardLoader(split, 10, augment=cfg, seed=9)
    loader.set_epoch(4)
    checked = flips = sat = 0
    for b in loader:
        for j, k in enumerate(b["keys"]):
            img, dep = src[k]
            d = None if dep is None else dep.astype(np.float32) / 256
            _, _, p = augment_sample(img, d, cfg, 9, 4, int(b["seed_index"][j]))
            x = img[:, ::-1] if p["flip"] else img
            assert np.array_equal(b["image"][j], np_normalize(np_color(x, p)))
            want = np.zeros((H, W), np.float32) if dep is None else (dep[:, ::-1] if p["flip"] else dep) / np.float32(256)
            assert np.array_equal(b["depth"][j, 0], want)
            checked += 1
            flips += p["flip"]
            sat += p["saturation"] != 1.0
    assert checked == 50 and 0 < flips < 50 and sat > 0
    # Crop-rescale and rotation: depth exactly (sparse nearest), the image within rounding; and
    # a crop without rotation is what PIL's bilinear resize of the box gives.
    from PIL import Image

    cfg = {"preset": "student", "crop_p": 0.8, "rotate_p": 0.7, "rotate_deg": 5.0}
    loader = ShardLoader(split, 10, augment=cfg, seed=2, normalize="none")
    diffs, agree, pil, crops = [], [], [], 0
    for b in loader:
        for j, k in enumerate(b["keys"]):
            img, dep = src[k]
            if dep is None:
                continue
            _, _, p = augment_sample(img, dep.astype(np.float32), cfg, 2, 0, int(b["seed_index"][j]))
            gi, gd = np_geometry(img, dep, p)
            got_d = b["depth"][j, 0]
            allowed = set(np.unique(dep).tolist()) | {0}
            assert set(np.round(got_d * 256).astype(int).ravel().tolist()) <= allowed
            agree.append(np.mean(np.round(got_d * 256) == gd))
            diffs.append(np.abs(b["image"][j] - np_color(gi, p)))
            crops += p["crop"]
            if p["crop"] and not p["rotate"]:
                top, left, ch, cw = p["crop_box"]
                ref = np.asarray(Image.fromarray(img).resize((W, H), Image.BILINEAR, box=(left, top, left + cw, top + ch)))
                ref = ref[:, ::-1] if p["flip"] else ref
                pil.append(np.abs(b["image"][j] - np_color(np.ascontiguousarray(ref), p)).max())
    assert crops > 5 and pil
    assert min(agree) > 0.995, min(agree)
    diffs = np.stack(diffs)
    # One rounding step of the 11-bit fixed-point weights, amplified by the colour block (<= 1.2·1.2).
    assert diffs.mean() < 0.05 / 255 and diffs.max() <= 2.01 / 255, (diffs.mean() * 255, diffs.max() * 255)
    assert max(pil) <= 2.01 / 255, max(pil) * 255


def test_pseudo_label_join(tmp_path):
    lab, unl, gen = tmp_path / "labeled", tmp_path / "unlabeled", tmp_path / "pseudo"
    write_split(lab, 12, H, W, shard_rows=8)
    ukeys = write_split(unl, 20, H, W, shard_rows=8, depth=False, first=100, side="r")
    rng = np.random.default_rng(0)
    order = rng.permutation(20)  # the generation stores the keys in another order
    pseudo = (1.0 + rng.random((20, H, W)) * 70).astype(np.float32)
    write_pseudo_split(gen, [ukeys[i] for i in order], pseudo[order], shard_rows=7, batch_rows=3)
    lsrc, usrc = read_split(lab), read_split(unl)
    loader = ShardLoader([Source(lab), Source(unl, depth_from=gen)], 4, normalize="none")
    assert loader.num_rows == 32 and loader.source_counts == [12, 20]
    seen = {0: 0, 1: 0}
    for b in loader:
        for j, k in enumerate(b["keys"]):
            s = int(b["source"][j])
            seen[s] += 1
            img, dep = (lsrc if s == 0 else usrc)[k]
            assert np.array_equal(b["image"][j], np.transpose(img, (2, 0, 1)) / np.float32(255))
            if s == 1:
                q = np.clip(np.floor(pseudo[ukeys.index(k)].astype(np.float64) * 256 + 0.5), 1, 65535)  # half away from 0
                assert np.array_equal(b["depth"][j, 0], (q / 256).astype(np.float32))
            else:
                assert np.array_equal(b["depth"][j, 0], dep / np.float32(256))
    assert seen == {0: 12, 1: 20}
    # Without depth_from an unlabeled source yields invalid (zero) depth.
    assert all(b["depth"].max() == 0 for b in ShardLoader(unl, 5))
    # A pseudo-label generation missing a key is refused, naming it.
    partial = tmp_path / "partial"
    write_pseudo_split(partial, [ukeys[i] for i in order[:-1]], pseudo[order[:-1]])
    with pytest.raises(_native.ShardError, match="1 of the 20 keys") as e:
        ShardLoader([Source(unl, depth_from=partial)], 4)
    assert ukeys[order[-1]] in str(e.value)
    # Pseudo-labels at another size are resized (nearest, values preserved).
    half = tmp_path / "half"
    write_pseudo_split(half, ukeys, pseudo[:, ::2, ::2].copy())
    b = ShardLoader([Source(unl, depth_from=half)], 20, shuffle=False, normalize="none").load_batch(0)
    q = np.clip(np.floor(pseudo[0, ::2, ::2].astype(np.float64) * 256 + 0.5), 1, 65535) / 256
    assert set(np.unique(b["depth"][0])) <= set(np.unique(q.astype(np.float32)))


def _conf_of(units: np.ndarray) -> np.ndarray:
    """A confidence that is a function of the stored depth, so a pixel's confidence names its
    source pixel's depth (issue 13 item 1)."""
    return ((units.astype(np.int64) * 7919 + 13) % 256).astype(np.uint8)


@pytest.mark.parametrize("half", [False, True], ids=["stored-size", "resized"])
def test_confidence_follows_depth_pixel_for_pixel(tmp_path, half):
    lab, unl, gen = tmp_path / "labeled", tmp_path / "unlabeled", tmp_path / "pseudo"
    write_split(lab, 8, H, W, shard_rows=8)
    ukeys = write_split(unl, 16, H, W, shard_rows=8, depth=False, first=100, side="r")
    rng = np.random.default_rng(1)
    pseudo = (1.0 + rng.random((16, H, W)) * 70).astype(np.float32)
    pseudo[:, :5] = 0  # invalid top rows, as a coverage-masked label would have
    if half:
        pseudo = pseudo[:, ::2, ::2].copy()
    units = np.where(pseudo > 0, np.clip(np.floor(pseudo.astype(np.float64) * 256 + 0.5), 1, 65535), 0)
    write_pseudo_split(gen, ukeys, pseudo, confidence=_conf_of(units), shard_rows=7, batch_rows=3,
                       compression="none" if half else "zstd")  # raw and zstd confidence cells
    kw = dict(augment="student", seed=3, output_size=(24, 40), normalize="none")
    srcs = [Source(lab), Source(unl, depth_from=gen)]
    plain, withc = ShardLoader(srcs, 4, **kw), ShardLoader(srcs, 4, confidence=True, **kw)
    n_pseudo = 0
    for epoch in range(2):
        plain.set_epoch(epoch)
        withc.set_epoch(epoch)
        for a, b in zip(plain, withc, strict=True):
            # delivering confidences changes nothing else
            assert a["keys"] == b["keys"] and "confidence" not in a
            assert np.array_equal(a["image"], b["image"]) and np.array_equal(a["depth"], b["depth"])
            c = b["confidence"]
            assert c.shape == b["depth"].shape and c.dtype == np.float32
            for j in range(len(b["keys"])):
                if int(b["source"][j]) == 0:
                    assert (c[j] == 1).all()  # GT is trusted everywhere
                    continue
                n_pseudo += 1
                u = np.round(b["depth"][j, 0].astype(np.float64) * 256).astype(np.int64)
                valid = u > 0
                assert valid.any() and (c[j, 0][~valid] == 0).all()
                want = _conf_of(u[valid]).astype(np.float32) / np.float32(255)
                assert np.array_equal(c[j, 0][valid], want)
    assert n_pseudo == 32
    # into caller buffers, the confidence comes along as its own array
    bufs = [(np.zeros((4, 3, 24, 40), np.float32), np.zeros((4, 1, 24, 40), np.float32))]
    withc.set_epoch(0)
    for b, r in zip(withc.iter(buffers=bufs), ShardLoader(srcs, 4, confidence=True, **kw), strict=True):
        assert np.array_equal(b["confidence"], r["confidence"]) and np.array_equal(b["depth"], r["depth"])
    # a generation without confidences is refused when they are asked for, naming its shard
    bare = tmp_path / "bare"
    write_pseudo_split(bare, ukeys, pseudo)
    with pytest.raises(InputError, match="pseudo-00000-of-00001-00000.arrow: .*no confidence column"):
        ShardLoader([Source(unl, depth_from=bare)], 4, confidence=True)


def test_mixing_weights(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    write_split(a, 8, H, W)
    write_split(b, 40, H, W, first=100)
    assert ShardLoader([a, b], 4).source_counts == [8, 40]  # uniform over the union
    l = ShardLoader([a, b], 4, weights=[1, 1], augment="default")
    assert l.source_counts == [24, 24] and l.num_samples == 48
    batches = list(l)
    src = np.concatenate([x["source"] for x in batches])
    assert (src == 0).sum() == 24
    idx = np.concatenate([x["index"] for x in batches])[src == 0]
    assert sorted(np.bincount(idx).tolist()) == [3] * 8  # each labeled row three times
    seeds = np.concatenate([x["seed_index"] for x in batches])[src == 0]
    assert len(set(seeds.tolist())) == 24  # ... each time with a different augmentation
    assert ShardLoader([Source(a, weight=6.0), Source(b)], 4).source_counts == [26, 22]
    with pytest.raises(InputError, match="weights"):
        ShardLoader([a, b], 4, weights=[1])


def test_codecs_give_identical_batches(tmp_path):
    out = []
    # Arrow body compression in 4-row and 1-row record batches, and per-cell zstd frames. 1-row
    # zstd twice: decoded columns cached (1 MB holds these small frames), and with no cache
    # (cache_mb 0), where every cell is decompressed straight into the sample's buffer.
    for c, rows, cells, cache in ((None, 4, False, 1), ("lz4", 4, False, 1), ("zstd", 4, False, 1),
                                  ("zstd", 1, False, 1), ("zstd", 1, False, 0), (None, 4, True, 1)):
        d = tmp_path / f"{c}-{rows}-{cells}"
        if not d.exists():
            write_split(d, 30, H, W, shard_rows=10, batch_rows=rows, compression=c, cell_zstd=cells,
                        null_depth_every=7)
        out.append(list(ShardLoader(d, 6, augment="student", cache_mb=cache)))
    assert len(out[0]) == 5
    for other in out[1:]:
        for x, y in zip(out[0], other, strict=True):
            assert x["keys"] == y["keys"] and np.array_equal(x["image"], y["image"]) and np.array_equal(x["depth"], y["depth"])


def test_quasi_random_order_keeps_the_epoch_and_groups_record_batches(tmp_path):
    d = tmp_path / "q"
    write_split(d, 40, H, W, shard_rows=20, batch_rows=4)  # row r in record batch r // 4
    uniform = ShardLoader(d, 4).epoch_indices(2)
    rows = ShardLoader(d, 4, quasi_window=2).epoch_indices(2)
    assert sorted(rows.tolist()) == list(range(40)) and not np.array_equal(rows, uniform)
    for win in rows.reshape(5, 8):  # each 8 draws: the rows of two whole record batches
        blocks, counts = np.unique(win // 4, return_counts=True)
        assert len(blocks) == 2 and (counts == 4).all()
    halves = [ShardLoader(d, 4, quasi_window=2, rank=r, world_size=2).epoch_indices(2) for r in (0, 1)]
    assert np.array_equal(np.concatenate(halves), rows)  # ranks: contiguous runs of one order
    with pytest.raises(ValueError, match="quasi_window"):
        ShardLoader(d, 4, quasi_window=-1)


def test_state_dict_resume_and_start_batch(split):
    mk = lambda: ShardLoader(split, 4, augment="default", seed=3)  # noqa: E731
    l = mk()
    l.set_epoch(2)
    full = list(l)
    it = iter(l)
    next(it), next(it), next(it)
    st = l.state_dict()
    it.close()
    assert (st["epoch"], st["batches"], st["num_batches"]) == (2, 3, 12)
    l2 = mk()
    l2.load_state_dict(st)
    rest = list(l2)
    assert keys_of(rest) == keys_of(full[3:])
    assert all(np.array_equal(x["image"], y["image"]) for x, y in zip(rest, full[3:]))
    assert l2.state_dict()["batches"] == 12
    assert keys_of(list(l2)) == keys_of(full)  # the resume point is used once
    l3 = mk()
    l3.set_epoch(2)
    assert keys_of(list(l3.iter(start_batch=10))) == keys_of(full[10:])
    with pytest.raises(ValueError, match="seed"):
        ShardLoader(split, 4, seed=4).load_state_dict(st)


def test_fill_into_caller_buffers(split):
    l = ShardLoader(split, 4, augment="default", drop_last=False)
    ref = list(l)
    bufs = [(np.zeros((4, 3, H, W), np.float32), np.zeros((4, 1, H, W), np.float32)) for _ in range(2)]
    got = []
    for k, b in enumerate(l.iter(buffers=bufs)):
        assert np.shares_memory(b["image"], bufs[k % 2][0])
        got.append((b["keys"], b["image"].copy(), b["depth"].copy()))
    assert len(got) == len(ref) and got[-1][1].shape[0] == 2  # the partial last batch
    for (k, im, de), r in zip(got, ref):
        assert k == r["keys"] and np.array_equal(im, r["image"]) and np.array_equal(de, r["depth"])
    with pytest.raises(InputError, match="buffers"):
        next(l.iter(buffers=[(np.zeros((4, 3, H, W + 1), np.float32), np.zeros((4, 1, H, W), np.float32))]))


def test_corrupt_or_truncated_shard_names_the_file(tmp_path):
    # Truncated (the manifest records the size).
    d = tmp_path / "trunc"
    write_split(d, 30, H, W, shard_rows=10, compression="zstd")
    p = d / "part-00001.arrow"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(_native.ShardError, match="part-00001.arrow"):
        ShardLoader(d, 4)
    # Truncated, no manifest: the missing footer is detected.
    (d / "manifest.json").unlink()
    with pytest.raises(_native.ShardError, match="part-00001.arrow.*footer"):
        ShardLoader(d, 4)
    # A corrupt record-batch header (same size, so the manifest check passes).
    d = tmp_path / "corrupt"
    write_split(d, 30, H, W, shard_rows=10, batch_rows=5)
    p = d / "part-00002.arrow"
    raw = bytearray(p.read_bytes())
    marks = [i for i in range(len(raw) - 4) if raw[i : i + 4] == b"\xff\xff\xff\xff"]
    raw[marks[2] + 8 : marks[2] + 40] = b"\x7f" * 32  # the second record batch's flatbuffer
    p.write_bytes(bytes(raw))
    with pytest.raises(_native.ShardError, match="part-00002.arrow"):
        ShardLoader(d, 4)
    # A row whose image does not match its size fails while iterating, naming the shard.
    d = tmp_path / "badrow"
    img, dep = synth_frame(0, H, W)
    frames = [(img, dep)] * 9 + [(img[:, :-1].copy(), dep)]
    write_split(d, 10, H, W, frames=frames)
    l = ShardLoader(d, 5, shuffle=False)
    with pytest.raises(_native.ShardError, match="part-00000.arrow.*image has"):
        list(l)
    with pytest.raises(FileNotFoundError):
        ShardLoader(tmp_path / "nope", 4)


def test_fork_safety(split):
    loader = ShardLoader(split, 5, augment="default", threads=2, seed=1)
    expected = keys_of(list(loader))
    it = iter(loader)
    first = next(it)  # the producer thread and the pool are running now
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        code = 1
        try:
            res = {}
            try:
                next(it)
                res["inherited"] = "yielded"
            except RuntimeError as e:
                res["inherited"] = "refused" if "another process" in str(e) else str(e)
            res["same_loader"] = keys_of(list(loader)) == expected
            res["new_loader"] = keys_of(list(ShardLoader(split, 5, augment="default", threads=2, seed=1))) == expected
            os.write(w, json.dumps(res).encode())
            code = 0
        finally:
            os._exit(code)
    os.close(w)
    rest = keys_of([first] + list(it))  # the parent carries on
    assert rest == expected
    deadline = time.monotonic() + 60
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.kill(pid, 9)
            os.waitpid(pid, 0)
            pytest.fail("forked child hung")
        time.sleep(0.05)
    data = b""
    while chunk := os.read(r, 65536):
        data += chunk
    os.close(r)
    assert os.waitstatus_to_exitcode(status) == 0
    assert json.loads(data) == {"inherited": "refused", "same_loader": True, "new_loader": True}
    assert keys_of(list(loader)) == expected  # and the parent's loader still works



# --- stereo pairs (pairs=True) ----------------------------------------------------------------------


def write_pair_split(d: Path, lefts: range, rights: range, **kw) -> Path:
    """One split holding the left rows of frames ``lefts`` then the right rows of ``rights``
    (the right camera's frames drawn with another seed, so the views differ)."""
    import shutil

    d.mkdir(parents=True)
    shards = []
    for side, frames, seed in (("l", lefts, 0), ("r", rights, 1)):
        tmp = d.parent / f"{d.name}-{side}"
        write_split(tmp, len(frames), H, W, first=frames.start, side=side, seed=seed, **kw)
        for e in json.loads((tmp / "manifest.json").read_text())["shards"]:
            name = f"part-{len(shards):05d}.arrow"
            shutil.copy(tmp / e["file"], d / name)
            shards.append({"file": name, "rows": e["rows"], "bytes": e["bytes"]})
        shutil.rmtree(tmp)
    (d / "manifest.json").write_text(json.dumps({"shards": shards, "complete": True}))
    return d


@pytest.fixture(scope="module")
def pair_split(tmp_path_factory) -> Path:
    # Frames 2..21 have both cameras (20 pairs); left 0, 1 and right 22 have no partner.
    d = tmp_path_factory.mktemp("pairs") / "stereo"
    return write_pair_split(d, range(0, 22), range(2, 23), shard_rows=8, batch_rows=3, null_depth_every=7)


def right_key(k: str) -> str:
    assert k.endswith(" l"), k
    return k[:-1] + "r"


def np_depth(dep: np.ndarray | None, flip: bool) -> np.ndarray:
    if dep is None:
        return np.zeros((H, W), np.float32)
    return (dep[:, ::-1] if flip else dep) / np.float32(256)


@pytest.mark.parametrize("augment", ["none", "monodepth", {"preset": "monodepth", "color_p": 0.8}])
def test_pairs_match_numpy_oracle(pair_split, augment):
    src = read_split(pair_split)
    loader = ShardLoader(pair_split, 6, augment=augment, seed=4, pairs=True, drop_last=False)
    loader.set_epoch(1)
    assert loader.num_pairs == 20 and loader.unpaired == 3 and loader.num_rows == 43
    assert loader.epoch_len == 20 and len(loader) == 4
    seen, flips, colours = [], 0, 0
    for b in loader:
        assert b["image"].shape == b["image_right"].shape == (len(b["keys"]), 3, H, W)
        assert b["depth"].shape == b["depth_right"].shape == (len(b["keys"]), 1, H, W)
        for j, k in enumerate(b["keys"]):
            assert loader.key(int(b["index"][j])) == k and b["source"][j] == 0
            (li, ld), (ri, rd) = src[k], src[right_key(k)]
            # One draw per pair, from the pair's seed_index (and the left row's stored size).
            _, _, p = augment_sample(li, None, augment, 4, 1, int(b["seed_index"][j]))
            assert (p["crop"], p["rotate"], p["saturation"]) == (False, False, 1.0)
            if p["flip"]:  # the flip-swap: left ← flip(right), right ← flip(left)
                (li, ld), (ri, rd) = (ri[:, ::-1], rd), (li[:, ::-1], ld)
            assert np.array_equal(b["image"][j], np_normalize(np_color(np.ascontiguousarray(li), p)))
            assert np.array_equal(b["image_right"][j], np_normalize(np_color(np.ascontiguousarray(ri), p)))
            assert np.array_equal(b["depth"][j, 0], np_depth(ld, p["flip"]))
            assert np.array_equal(b["depth_right"][j, 0], np_depth(rd, p["flip"]))
            seen.append(k)
            flips += p["flip"]
            colours += p["color"]
    assert sorted(seen) == [key_of(i) for i in range(2, 22)]
    if augment == "none":
        assert flips == colours == 0
    else:
        assert 0 < flips < 20 and 0 < colours < 20  # both branches of the flip-swap checked
        # Monodepth's colour: gamma, then brightness, then gain, then clip (one LUT per channel).
        cfg = loader.augment
        assert (cfg["gamma"], cfg["brightness"], cfg["gain"]) == ([0.8, 1.2], [0.5, 2.0], [0.8, 1.2])


def test_pairs_rank_sharding_disjoint_and_covering(pair_split):
    whole = ShardLoader(pair_split, 1, seed=3, pairs=True, drop_last=False, augment="monodepth")
    whole.set_epoch(2)
    perm = whole.epoch_indices()
    assert sorted(perm.tolist()) == list(range(20))
    ref = {int(i): (b["image"][0], b["image_right"][0]) for b in whole for i in b["index"]}
    for world in (2, 3):
        per_rank = 20 // world
        seen = []
        for rank in range(world):
            l = ShardLoader(pair_split, 4, seed=3, rank=rank, world_size=world, drop_last=False, pairs=True,
                            augment="monodepth")
            l.set_epoch(2)
            assert l.num_samples == per_rank
            idx = []
            for b in l:
                for j, i in enumerate(b["index"]):
                    # A pair's augmentation does not depend on the world size.
                    assert np.array_equal(b["image"][j], ref[int(i)][0])
                    assert np.array_equal(b["image_right"][j], ref[int(i)][1])
                    idx.append(int(i))
            assert idx == perm[rank::world][:per_rank].tolist()
            seen.append(set(idx))
        assert sum(len(s) for s in seen) == len(set.union(*seen)) == per_rank * world
        assert set.union(*seen) == set(perm[: per_rank * world].tolist())


def test_pairs_same_seed_identical_batches(pair_split):
    def run(**kw):
        return list(ShardLoader(pair_split, 4, augment="monodepth", seed=5, pairs=True, **kw))

    a, b = run(threads=1, prefetch=0), run(threads=2, prefetch=3)
    assert len(a) == 5 and keys_of(a) == keys_of(b)
    views = ("image", "image_right", "depth", "depth_right")
    for x, y in zip(a, b, strict=True):
        assert all(np.array_equal(x[v], y[v]) for v in views)
    # Resume from a start batch, and caller buffers: the same batches.
    l = ShardLoader(pair_split, 4, augment="monodepth", seed=5, pairs=True)
    for x, y in zip(l.iter(start_batch=2), a[2:], strict=True):
        assert x["keys"] == y["keys"] and all(np.array_equal(x[v], y[v]) for v in views)
    bufs = [(np.zeros((4, 3, H, W), np.float32), np.zeros((4, 1, H, W), np.float32))]
    for x, y in zip(l.iter(0, buffers=bufs), a, strict=True):
        assert x["keys"] == y["keys"] and all(np.array_equal(x[v], y[v]) for v in views)
    c = list(ShardLoader(pair_split, 4, augment="monodepth", seed=6, pairs=True))
    assert keys_of(c) != keys_of(a) and sorted(keys_of(c)) == sorted(keys_of(a))


def test_pairs_unpaired_rows_left_out_or_refused(tmp_path, pair_split):
    # Only the frames with both cameras are samples; the rest is counted.
    l = ShardLoader(pair_split, 4, pairs=True, shuffle=False, drop_last=False)
    assert keys_of(list(l)) == [key_of(i) for i in range(2, 22)] and l.unpaired == 3
    # Row mode over the same split: every row, no right views.
    rows = ShardLoader(pair_split, 43, shuffle=False)
    b = rows.load_batch(0)
    assert len(b["keys"]) == 43 and "image_right" not in b and rows.num_pairs is None and rows.unpaired == 0
    # A split of one camera has no pair at all; next to a stereo split it is refused by name.
    mono = tmp_path / "mono"
    write_split(mono, 5, H, W)
    with pytest.raises(InputError, match=r"no stereo pair in the sources \(5 rows"):
        ShardLoader(mono, 2, pairs=True)
    with pytest.raises(InputError, match=r"mono has 5 rows but no stereo pair"):
        ShardLoader([pair_split, mono], 2, pairs=True)
    # Pairs never join across sources: the left rows here, the right rows there.
    lonly, ronly = tmp_path / "lonly", tmp_path / "ronly"
    write_split(lonly, 4, H, W, side="l")
    write_split(ronly, 4, H, W, side="r")
    with pytest.raises(InputError, match="no stereo pair"):
        ShardLoader([lonly, ronly], 2, pairs=True)


def test_pairs_refuse_crop_rotation_and_confidence(pair_split):
    for aug, key in (("student", "crop_p"), ("default", "rotate_p"), ({"preset": "monodepth", "rotate_p": 0.3}, "rotate_p"),
                     ({"preset": "monodepth", "crop_p": 0.5}, "crop_p")):
        with pytest.raises(InputError, match=f"{key} = .*stereo pairs"):
            ShardLoader(pair_split, 2, pairs=True, augment=aug)
    with pytest.raises(InputError, match="confidence maps are not delivered with stereo pairs"):
        ShardLoader(pair_split, 2, pairs=True, confidence=True)
    # The same configs are fine without pairs.
    ShardLoader(pair_split, 2, augment="student")
