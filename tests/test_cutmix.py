"""CutMix between the pseudo-labelled samples of a loader batch (docs/loader.md, "CutMix").

Every batch with CutMix is held to the same batch decoded without it: inside each recorded box
the donor's values, everywhere else the sample's own, bit for bit.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from mde.data import ShardLoader, Source, preset
from mde.data.augment import PRESETS, canonical, config, resolve
from mde.data.synth import write_pseudo_split, write_split
from mde.errors import InputError

H, W = 24, 40
NO_BOX = [-1, 0, 0, 0, 0]
AREA = [0.02, 0.4]


def _pseudo(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Pseudo depth (n, H, W) float32 metres and confidence (n, H, W) uint8, both per pixel."""
    rng = np.random.default_rng(seed)
    depth = (1.0 + rng.random((n, H, W)) * 70).astype(np.float32)
    return depth, rng.integers(0, 256, (n, H, W), dtype=np.uint8)


@pytest.fixture(scope="module")
def mixed(tmp_path_factory) -> list[Source]:
    """Source 0: 12 GT rows; source 1: 20 pseudo-labelled rows (depth and confidence)."""
    d = tmp_path_factory.mktemp("cutmix")
    write_split(d / "labeled", 12, H, W, shard_rows=8, null_depth_every=5)
    ukeys = write_split(d / "unlabeled", 20, H, W, shard_rows=8, depth=False, first=100, side="r")
    depth, conf = _pseudo(20, 0)
    write_pseudo_split(d / "gen", ukeys, depth, confidence=conf, shard_rows=7, batch_rows=3)
    return [Source(d / "labeled"), Source(d / "unlabeled", depth_from=d / "gen")]


def with_cutmix(p: float, area: list[float] = AREA, base: str = "student") -> dict:
    return {"preset": base, "cutmix_p": p, "cutmix_area": area}


def side_bounds(n: int, area: list[float]) -> tuple[int, int]:
    """The shortest and longest side a box of the area range can have on a side of n pixels."""
    return max(1, math.floor(n * math.sqrt(area[0]))), min(n, math.ceil(n * math.sqrt(area[1])))


def check_against(b: dict, r: dict, area: list[float], *, all_boxed: bool, pseudo_source: int = 1) -> int:
    """``b`` against ``r``, the same batch without CutMix; returns the number of boxes."""
    n = len(b["keys"])
    assert b["keys"] == r["keys"] and np.array_equal(b["seed_index"], r["seed_index"])
    cm = b["cutmix"]
    assert cm.dtype == np.int32 and cm.shape == (n, 5)
    assert r["cutmix"].shape == (n, 5) and (r["cutmix"] == NO_BOX).all()
    pseudo = set(np.flatnonzero(b["source"] == pseudo_source).tolist())
    (hlo, hhi), (wlo, whi) = side_bounds(H, area), side_bounds(W, area)
    fields = [k for k in ("image", "depth", "confidence", "image_right", "depth_right") if k in r]
    assert fields == [k for k in ("image", "depth", "confidence", "image_right", "depth_right") if k in b]
    boxes = 0
    for i in range(n):
        donor, top, left, bh, bw = (int(v) for v in cm[i])
        want = {k: r[k][i].copy() for k in fields}
        if donor < 0:
            assert cm[i].tolist() == NO_BOX
            assert not (all_boxed and i in pseudo and len(pseudo) >= 2), f"sample {i} got no box"
        else:
            boxes += 1
            assert i in pseudo and donor in pseudo and donor != i, (i, cm[i])
            assert 0 <= top and top + bh <= H and 0 <= left and left + bw <= W
            assert hlo <= bh <= hhi and wlo <= bw <= whi, cm[i]
            for k in fields:
                want[k][:, top:top + bh, left:left + bw] = r[k][donor][:, top:top + bh, left:left + bw]
        for k in fields:
            assert np.array_equal(b[k][i].view(np.uint32), want[k].view(np.uint32)), (k, i, cm[i])
    return boxes


# --- configuration ----------------------------------------------------------------------------------


def test_cutmix_sugar_expands_to_flat_keys():
    assert resolve({"preset": "student", "cutmix": True}) == {"preset": "student", "cutmix_p": 0.5,
                                                              "cutmix_area": [0.02, 0.4]}
    assert resolve({"cutmix": False}) == {"cutmix_p": 0.0}
    assert resolve({"cutmix": {"p": 0.3}}) == {"cutmix_p": 0.3, "cutmix_area": [0.02, 0.4]}
    assert resolve({"cutmix": {"area": (0.1, 0.2)}}) == {"cutmix_p": 0.5, "cutmix_area": [0.1, 0.2]}
    full = config({"preset": "student", "cutmix": {"p": 1, "area": [0.1, 0.3]}})
    assert (full["cutmix_p"], full["cutmix_area"]) == (1.0, [0.1, 0.3])
    # canonical() stores the flat keys, and only those that differ from the base.
    assert canonical({"preset": "student", "cutmix": True}) == {"preset": "student", "cutmix_p": 0.5}
    assert canonical({"cutmix": {"p": 0.25, "area": [0.1, 0.2]}, "preset": "default"}) == \
        {"preset": "default", "cutmix_p": 0.25, "cutmix_area": [0.1, 0.2]}
    assert canonical({"preset": "student", "cutmix": False}) == "student"
    assert canonical({"preset": "student", "cutmix": {"p": 0, "area": [0.5, 0.6]}}) == \
        {"preset": "student", "cutmix_area": [0.5, 0.6]}
    for bad, match in [
        ({"cutmix": "yes"}, "cutmix must be true, false or a mapping"),
        ({"cutmix": 1}, "cutmix must be true, false or a mapping"),
        ({"cutmix": {"prob": 0.5}}, r"cutmix: unknown key\(s\) \['prob'\]"),
        ({"cutmix": True, "cutmix_p": 0.1}, "cutmix and cutmix_p both given"),
        ({"cutmix": {"p": 1.5}}, r"cutmix_p = 1\.5 must be in \[0, 1\]"),
        ({"cutmix": {"area": [0.5, 0.1]}}, "cutmix_area = .* must satisfy 0 < lo <= hi <= 1"),
        ({"cutmix_area": [0.0, 0.4]}, "cutmix_area"),
        ({"cutmix_p": "high"}, "cutmix_p: "),
    ]:
        with pytest.raises(InputError, match=match):
            canonical(bad)


def test_presets_and_their_hashes_are_unchanged():
    for name in PRESETS:
        p = preset(name)
        assert (p["cutmix_p"], p["cutmix_area"]) == (0.0, [0.02, 0.4]), name
        assert canonical(name) == name
        # Restating the new keys at their defaults changes no spelling, hence no hash.
        assert canonical({"preset": name, "cutmix_p": 0, "cutmix_area": (0.02, 0.4)}) == name
        assert canonical({"preset": name, "cutmix": False}) == name
    assert canonical({"preset": "student", "randaugment_n": 2, "randaugment_m": 9}) == \
        {"preset": "student", "randaugment_n": 2, "randaugment_m": 9.0}
    from mde.train.config import DataSection, config_hash

    assert DataSection(augment={"preset": "student", "cutmix": True}).augment == \
        {"preset": "student", "cutmix_p": 0.5}
    assert config_hash(DataSection(augment={"preset": "student", "cutmix_p": 0.0}).augment) == \
        config_hash(DataSection(augment="student").augment)


# --- the loader ----------------------------------------------------------------------------------


def epoch(loader: ShardLoader, e: int) -> list[dict]:
    loader.set_epoch(e)
    return list(loader)


def test_cutmix_off_is_bit_identical(mixed):
    kw = dict(seed=2, normalize="none", confidence=True)
    plain = ShardLoader(mixed, 8, augment="student", **kw)
    off = ShardLoader(mixed, 8, augment=with_cutmix(0.0, [0.1, 0.2]), **kw)
    for e in range(2):
        for a, b in zip(epoch(plain, e), epoch(off, e), strict=True):
            assert a["keys"] == b["keys"]
            for k in ("image", "depth", "confidence"):
                assert np.array_equal(a[k].view(np.uint32), b[k].view(np.uint32)), k
            for c in (a["cutmix"], b["cutmix"]):
                assert c.dtype == np.int32 and c.shape == (len(a["keys"]), 5) and (c == NO_BOX).all()


def test_cutmix_pastes_pre_cutmix_donor_boxes_between_pseudo_labelled_samples(mixed):
    area = [0.05, 0.5]
    kw = dict(seed=5, normalize="imagenet", confidence=True, drop_last=False)
    on = ShardLoader(mixed, 8, augment={"preset": "student", "cutmix": {"p": 1.0, "area": area}}, **kw)
    ref = ShardLoader(mixed, 8, augment="student", **kw)
    assert (on.augment["cutmix_p"], on.augment["cutmix_area"]) == (1.0, area)
    boxes, mixed_batches = 0, 0
    for e in range(3):
        got = epoch(on, e)
        assert len(got) == 4
        for b, r in zip(got, epoch(ref, e), strict=True):
            boxes += check_against(b, r, area, all_boxed=True)
            src = b["source"]
            gt = np.flatnonzero(src == 0)
            assert (b["cutmix"][gt] == NO_BOX).all() and not np.isin(b["cutmix"][:, 0], gt).any()
            mixed_batches += int(len(gt) > 0 and (src == 1).sum() >= 2)
            # random access gives the same batch as iteration
            lb = on.load_batch(b["batch"], epoch=e)
            assert np.array_equal(lb["cutmix"], b["cutmix"]) and np.array_equal(lb["image"], b["image"])
    assert boxes >= 3 * 17 and mixed_batches >= 4, (boxes, mixed_batches)
    # into caller buffers, the record comes with the metadata
    bufs = [(np.zeros((8, 3, H, W), np.float32), np.zeros((8, 1, H, W), np.float32))]
    want = epoch(on, 0)
    on.set_epoch(0)
    for b, r in zip(on.iter(buffers=bufs), want, strict=True):  # one buffer pair: compare as they come
        assert np.array_equal(b["cutmix"], r["cutmix"])
        assert np.array_equal(b["image"], r["image"]) and np.array_equal(b["depth"], r["depth"])


def test_cutmix_is_reproducible_and_seeded(mixed):
    cfg = with_cutmix(0.5, base="default")
    a = ShardLoader(mixed, 8, augment=cfg, seed=7, threads=2, prefetch=3)
    b = ShardLoader(mixed, 8, augment=cfg, seed=7, threads=1, prefetch=0)
    ref = ShardLoader(mixed, 8, augment="default", seed=7)
    other = ShardLoader(mixed, 8, augment=cfg, seed=8)
    boxed = unboxed = 0
    for e in range(2):
        xs = epoch(a, e)
        for x, y, r in zip(xs, epoch(b, e), epoch(ref, e), strict=True):
            assert np.array_equal(x["cutmix"], y["cutmix"]) and np.array_equal(x["image"], y["image"])
            assert np.array_equal(x["depth"], y["depth"])
            boxed += check_against(x, r, AREA, all_boxed=False)
            unboxed += int(((x["source"] == 1) & (x["cutmix"][:, 0] < 0)).sum())
        records = [x["cutmix"].tolist() for x in xs]
        assert records != [x["cutmix"].tolist() for x in epoch(other, e)]
        assert records != [x["cutmix"].tolist() for x in epoch(a, 1 - e)]
    assert boxed > 0 and unboxed > 0, (boxed, unboxed)


@pytest.fixture(scope="module")
def pseudo_pairs(tmp_path_factory) -> list[Source]:
    """Source 0: 6 GT stereo pairs; source 1: 10 pseudo-labelled pairs (both views labelled)."""
    d = tmp_path_factory.mktemp("cutmix-pairs")

    def pair_split(out: Path, n: int, first: int, depth: bool) -> list[str]:
        out.mkdir()
        keys, shards = [], []
        for side, seed in (("l", 0), ("r", 1)):
            tmp = d / f"{out.name}-{side}"
            keys += write_split(tmp, n, H, W, first=first, side=side, seed=seed, depth=depth)
            for e in json.loads((tmp / "manifest.json").read_text())["shards"]:
                name = f"part-{len(shards):05d}.arrow"
                shutil.copy(tmp / e["file"], out / name)
                shards.append({"file": name, "rows": e["rows"], "bytes": e["bytes"]})
            shutil.rmtree(tmp)
        (out / "manifest.json").write_text(json.dumps({"shards": shards, "complete": True}))
        return keys

    pair_split(d / "labeled", 6, 0, True)
    ukeys = pair_split(d / "unlabeled", 10, 100, False)
    depth, _ = _pseudo(len(ukeys), 1)
    write_pseudo_split(d / "gen", ukeys, depth)
    return [Source(d / "labeled"), Source(d / "unlabeled", depth_from=d / "gen")]


def test_cutmix_in_pair_mode_pastes_one_box_into_both_views(pseudo_pairs):
    area = [0.1, 0.4]
    kw = dict(seed=3, pairs=True, drop_last=False)
    on = ShardLoader(pseudo_pairs, 6, augment={"preset": "monodepth", "cutmix": {"p": 1, "area": area}}, **kw)
    ref = ShardLoader(pseudo_pairs, 6, augment="monodepth", **kw)
    assert on.num_pairs == 16
    boxes = 0
    for e in range(2):
        for b, r in zip(epoch(on, e), epoch(ref, e), strict=True):
            assert "image_right" in b and "depth_right" in b
            boxes += check_against(b, r, area, all_boxed=True)
    assert boxes >= 2 * 8, boxes


def test_paired_loader_offsets_cutmix_donors():
    from mde.train.data import _concat

    def batch(n: int, cutmix: list[list[int]], number: int) -> dict:
        return {"image": np.zeros((n, 3, 2, 2), np.float32), "depth": np.zeros((n, 1, 2, 2), np.float32),
                "index": np.arange(n), "seed_index": np.arange(n), "keys": [f"k{i}" for i in range(n)],
                "source": np.zeros(n, np.int32), "cutmix": np.array(cutmix, np.int32).reshape(n, 5), "batch": number}

    a = batch(2, [NO_BOX, NO_BOX], 5)
    u = batch(3, [[1, 0, 1, 2, 3], [0, 1, 0, 1, 1], NO_BOX], 9)
    out = _concat(a, u)
    assert out["cutmix"].dtype == np.int32
    assert out["cutmix"].tolist() == [NO_BOX, NO_BOX, [3, 0, 1, 2, 3], [2, 1, 0, 1, 1], NO_BOX]
    assert out["source"].tolist() == [0, 0, 1, 1, 1] and out["batch"] == 9
    assert u["cutmix"][0, 0] == 1  # the pseudo batch's own record is left as it was


def test_cutmix_sugar_in_a_student_overlay_resolves_through_the_generations():
    """The cpu-hybrid study's CutMix student: `cutmix: true` in iterate.student over a base whose
    augment is already resolved (validation applies the overlay to the student config too) used
    to fail as "cutmix and cutmix_p both given"."""
    from mde.study.spec import load_study
    from mde.train.config import deep_merge

    spec = load_study("cpu-hybrid")
    cfg = spec.variant("hybrid-cutmix").config(spec.base, 0)
    student = cfg.for_generation(1)
    assert student.data.augment["cutmix_p"] == 0.5
    assert cfg.for_generation(0).data.augment == spec.base.data.augment  # the teacher has none
    # either spelling in an overlay replaces the base's other spelling
    assert deep_merge({"cutmix_p": 0.3, "cutmix_area": [0.1, 0.2]}, {"cutmix": True}) == {"cutmix": True}
    assert deep_merge({"cutmix": True, "x": 1}, {"cutmix_p": 0.1}) == {"x": 1, "cutmix_p": 0.1}
