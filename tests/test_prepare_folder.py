"""``mde prepare-folder``: the generic folder layout → the same shards as prepare-kitti.

The equivalence test rewrites the real KITTI sample frames into the layout (mde.folder.from_kitti)
and holds every stored row of prepare-folder to prepare-kitti's: image bytes, camera-z lidar
depth, intrinsics, sizes. The rest: the synthetic world in the folder layout, splits and the leak
guard, bad input naming its file with nothing written, resume, stereo baselines, JPEG frames.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from folder_world import H, W, calib, make_world

from mde import _native
from mde.cli import main
from mde.errors import InputError, MdeError, MissingInputError
from mde.folder.from_kitti import kitti_drive_to_folder
from mde.folder.prepare import FolderPrepareConfig, prepare_folder
from mde.format import Manifest, iter_rows

DRIVES = {"2011_09_26/2011_09_26_drive_0001_sync": [5],
          "2011_09_26/2011_09_26_drive_0009_sync": [0, 1, 2, 3, 4, 15, 16, 17]}
COLUMNS = ("frame", "side", "height", "width", "native_height", "native_width", "fx", "fy", "cx", "cy")


def cfg(root: Path, out: Path, **kw) -> FolderPrepareConfig:
    kw.setdefault("image_size", (8, 16))
    return FolderPrepareConfig(root=root, out=out, progress=False, workers=2, shard_rows=kw.pop("shard_rows", 4), **kw)


def no_temp_files(d: Path) -> bool:
    return not [p for p in d.rglob("*") if ".tmp" in p.name]


@pytest.mark.parametrize("size", ["native", "64x208"])
def test_same_rows_as_prepare_kitti_on_real_frames(kitti_raw, tmp_path, size):
    """Every image of the sample (both cameras, 18) stored byte for byte and depth value for
    depth value as prepare-kitti stores it (camera-z lidar, --train-gt raw)."""
    for drive, frames in DRIVES.items():
        kitti_drive_to_folder(kitti_raw, drive, tmp_path / "folder", frames)
    lines = [f"{d} {f} l" for d, fr in DRIVES.items() for f in fr]
    (tmp_path / "train.txt").write_text("\n".join(lines) + "\n")
    (tmp_path / "test.txt").write_text(lines[0] + "\n")
    (tmp_path / "drives.txt").write_text("\n".join(DRIVES) + "\n")
    common = ["--image-size", size, "--no-val", "--no-progress", "--workers", "2"]
    assert main(["prepare-kitti", "--raw", str(kitti_raw), "--out", str(tmp_path / "k"), "--train-split",
                 str(tmp_path / "train.txt"), "--test-split", str(tmp_path / "test.txt"), "--allow-overlap",
                 "--labeled-drives", str(tmp_path / "drives.txt"), "--train-gt", "raw", *common]) == 0
    seqs = ",".join(d.split("/")[1] for d in DRIVES)
    assert main(["prepare-folder", "--root", str(tmp_path / "folder"), "--out", str(tmp_path / "f"),
                 "--labeled-sequences", seqs, "--test-fraction", "0", "--gt", "lidar", *common]) == 0
    kitti = {r["key"].split("/", 1)[1]: r for r in iter_rows(tmp_path / "k" / "labeled")}
    folder = {r["key"]: r for r in iter_rows(tmp_path / "f" / "labeled")}
    assert len(kitti) == 18 and sorted(kitti) == sorted(folder)
    assert {k.rsplit(" ", 1)[1] for k in folder} == {"l", "r"}
    valid = 0
    for key, a in kitti.items():
        b = folder[key]
        assert a["image"].tobytes() == b["image"].tobytes(), key
        assert np.array_equal(a["depth"], b["depth"]), (key, int((a["depth"] != b["depth"]).sum()))
        assert [a[c] for c in COLUMNS] == [b[c] for c in COLUMNS], key
        assert b["drive"] == key.split(" ")[0]
        valid += int((b["depth"] > 0).sum())
    assert valid > (100_000 if size == "native" else 50_000)  # a real comparison, not of empty maps
    man = Manifest.read(tmp_path / "f" / "labeled")
    assert man.depth_source == "lidar" and man.meta["layout"] == "folder-v1"
    # the stereo objectives' baseline: the date's (P_rect_02[0,3] - P_rect_03[0,3]) / fx for KITTI,
    # the sequence's calib.json for the folder; the same number
    from mde.scoring.stereo_depth import split_baselines

    want = split_baselines(tmp_path / "k" / "labeled", [f"2011_09_26/{k}" for k in kitti])
    got = split_baselines(tmp_path / "f" / "labeled", list(folder))
    assert set(got) == {d.split("/")[1] for d in DRIVES} and 0.53 < want["2011_09_26"] < 0.54
    assert all(b == pytest.approx(want["2011_09_26"], rel=1e-12) for b in got.values())


@pytest.fixture(scope="module")
def folder_world(tmp_path_factory) -> Path:
    return make_world(tmp_path_factory.mktemp("fw") / "root")


def test_splits_sides_and_depth_sources(folder_world, tmp_path):
    s = prepare_folder(cfg(folder_world, tmp_path / "out", test_sequences=["seq_c"], labeled_ratio="1:1"))
    out = tmp_path / "out"
    keys = {n: (out / "lists" / f"{n}.txt").read_text().splitlines() for n in s["counts"]}
    # Inner frames (1, 2) have depth; the outer ones lidar only: with --gt auto all 4 are labelable.
    assert sum(s["counts"][n] for n in ("labeled", "unlabeled", "val")) == 2 * 4 * 2  # seq_a, seq_b x 4 x l, r
    assert not any(k.startswith("seq_c") for n in ("labeled", "unlabeled", "val") for k in keys[n])
    assert keys["test"] == [f"seq_c {f:010d} l" for f in range(4)]
    test = Manifest.read(out / "test")
    assert test.depth_source == "depth_png+lidar" and test.meta["depth_rows"] == {"depth_png": 2, "lidar": 2}
    assert test.stored_size is None and {r["height"] for r in iter_rows(out / "test")} == {H}
    rows = {r["key"]: r for r in iter_rows(out / "test")}
    png = _native.read_depth_png(folder_world / "seq_c" / "depth" / "0001.png")
    assert np.array_equal((rows["seq_c 0000000001 l"]["depth"] * 256).round().astype(np.uint16), png)
    for r in iter_rows(out / "labeled"):
        assert r["image"].shape == (8, 16, 3) and r["fx"] == pytest.approx(10 * 16 / W)
    assert json.loads((out / "prepare.json").read_text())["test_sequences"] == ["seq_c"]
    assert (out / "lists" / "frames.tsv").read_text().splitlines()[1] == "seq_a\t0\t0000"
    assert main(["inspect", str(out)]) == 0
    # --gt lidar: the same frames, every row projected; --gt depth: outer frames only unlabeled.
    s2 = prepare_folder(cfg(folder_world, tmp_path / "depth", test_sequences=["seq_c"], gt="depth",
                            partition="sequence", labeled_ratio="1:1", val=False))
    assert Manifest.read(tmp_path / "depth" / "test").meta["missing_gt_keys"] == ["seq_c 0000000000 l",
                                                                                   "seq_c 0000000003 l"]
    lab = (tmp_path / "depth" / "lists" / "labeled.txt").read_text().splitlines()
    assert len(lab) == 4 and len({k.split(" ")[0] for k in lab}) == 1  # one whole sequence, inner frames
    # the labeled sequence's outer frames; the other sequence is the val share, not written (--no-val)
    assert s2["counts"]["unlabeled"] == 2 * 2


def test_leak_guard_and_unknown_entries(folder_world, tmp_path):
    with pytest.raises(InputError, match="seq_c is both a test sequence"):
        prepare_folder(cfg(folder_world, tmp_path / "o", test_sequences=["seq_c"], labeled_sequences=["seq_c"]))
    s = prepare_folder(cfg(folder_world, tmp_path / "o", test_sequences=["seq_c"], labeled_sequences=["seq_c"],
                           allow_overlap=True))
    assert s["counts"]["labeled"] == 8
    with pytest.raises(InputError, match=r"--labeled-sequences: frame 'seq_a/0009' does not exist.*seq_a/image/0009"):
        prepare_folder(cfg(folder_world, tmp_path / "p", labeled_sequences=["seq_a/0009"]))
    with pytest.raises(InputError, match="sequence 'nope' does not exist"):
        prepare_folder(cfg(folder_world, tmp_path / "p", test_sequences=["nope"]))
    assert not (tmp_path / "p").exists() or not list((tmp_path / "p").rglob("*.arrow"))


def _bad(root: Path, case: str) -> tuple[Path, str]:
    """Break ``root`` (a copy of the tiny world) one way; (the file the error must name, words)."""
    d = root / "seq_b"
    if case == "missing_calib":
        (d / "calib.json").unlink()
        return d / "calib.json", "missing"
    if case == "calib_not_json":
        (d / "calib.json").write_text("{K: 1")
        return d / "calib.json", "not valid JSON"
    if case == "calib_missing_key":
        (d / "calib.json").write_text(json.dumps(calib(K=None)))
        return d / "calib.json", "missing key K"
    if case == "calib_bad_matrix":
        (d / "calib.json").write_text(json.dumps(calib(T_cam_lidar=[[1, 0, 0], [0, 1, 0]])))
        return d / "calib.json", "key T_cam_lidar: expected a 4x4 matrix"
    if case == "image_size":
        _native.write_png(d / "image" / "0002.png", np.zeros((H, W + 2, 3), np.uint8))
        return d / "image" / "0002.png", "every image of a sequence"
    if case == "right_size":
        _native.write_png(d / "image_right" / "0001.png", np.zeros((H + 1, W, 3), np.uint8))
        return d / "image_right" / "0001.png", "right ones too"
    if case == "depth_8bit":
        _native.write_png(d / "depth" / "0001.png", np.zeros((H, W, 3), np.uint8))
        return d / "depth" / "0001.png", "16-bit greyscale PNG"
    if case == "odd_bin":
        p = d / "lidar" / "0003.bin"
        p.write_bytes(p.read_bytes()[:-5])
        return p, "not a multiple of 16"
    if case == "symlink_out":
        outside = root.parent / "outside.png"
        shutil.copyfile(d / "image" / "0000.png", outside)
        (d / "image" / "0000.png").unlink()
        os.symlink(outside, d / "image" / "0000.png")
        return d / "image" / "0000.png", "leads out of"
    if case == "dir_symlink_out":
        shutil.move(d / "lidar", root.parent / "lidar_elsewhere")
        os.symlink(root.parent / "lidar_elsewhere", d / "lidar")
        return d / "lidar", "leads out of"
    if case == "fifo":
        (d / "depth" / "0001.png").unlink()
        os.mkfifo(d / "depth" / "0001.png")
        return d / "depth" / "0001.png", "not a regular file"
    if case == "two_files":
        shutil.copyfile(d / "image" / "0001.png", d / "image" / "0001.jpg")
        return d / "image" / "0001.png", "has two files (0001.jpg and 0001.png)"
    if case == "space_in_name":
        shutil.copytree(d, root / "seq b")
        return root / "seq b", "a sequence name must be"
    raise AssertionError(case)


BAD_CASES = ["missing_calib", "calib_not_json", "calib_missing_key", "calib_bad_matrix", "image_size", "right_size",
             "depth_8bit", "odd_bin", "symlink_out", "dir_symlink_out", "fifo", "two_files", "space_in_name"]


@pytest.mark.parametrize("case", BAD_CASES)
def test_bad_input_names_the_file_and_writes_nothing(folder_world, tmp_path, case):
    root = tmp_path / "root"
    shutil.copytree(folder_world, root, symlinks=True)
    culprit, words = _bad(root, case)
    with pytest.raises(MdeError) as e:
        prepare_folder(cfg(root, tmp_path / "out", test_sequences=["seq_c"], labeled_sequences=["seq_a", "seq_b"]))
    assert str(culprit) in str(e.value) and words in str(e.value), str(e.value)
    assert isinstance(e.value, MissingInputError if case == "missing_calib" else InputError)
    out = tmp_path / "out"
    assert not out.exists() or not [p for p in out.rglob("*") if p.is_file() and p.name != ".mde.lock"], \
        "something was written before the input was checked"


@pytest.mark.parametrize("case, code", [("calib_missing_key", 2), ("odd_bin", 2), ("missing_calib", 3)])
def test_cli_exit_codes(folder_world, tmp_path, capsys, case, code):
    root = tmp_path / "root"
    shutil.copytree(folder_world, root)
    culprit, _ = _bad(root, case)
    rc = main(["prepare-folder", "--root", str(root), "--out", str(tmp_path / "out"), "--image-size", "8x16",
               "--no-progress", "--test-sequences", "seq_c", "--labeled-sequences", "seq_a,seq_b"])
    err = capsys.readouterr().err
    assert rc == code and str(culprit) in err and "Traceback" not in err, err


def test_resume_after_a_partial_run(folder_world, tmp_path):
    """A frame whose PNG header is fine but whose data is corrupt stops the run in its shard;
    the shards before it are finished and kept, and the rerun (file fixed) builds only the rest,
    to the bytes of an uninterrupted run."""
    root = tmp_path / "root"
    shutil.copytree(folder_world, root)
    kw = dict(test_sequences=["seq_c"], labeled_sequences=["seq_a"], shard_rows=2)
    ref = prepare_folder(cfg(folder_world, tmp_path / "ref", **kw))
    victim = root / "seq_b" / "image" / "0003.png"
    good = victim.read_bytes()
    victim.write_bytes(good[:40] + bytes(len(good) - 40))  # the IHDR survives, the image data does not
    out = tmp_path / "out"
    with pytest.raises(InputError, match=str(victim)):
        prepare_folder(cfg(root, out, **kw))
    man = Manifest.read(out / "unlabeled")
    assert not man.complete and 0 < len(man.shards) < 4 and no_temp_files(out)
    victim.write_bytes(good)
    s = prepare_folder(cfg(root, out, **kw))
    assert s["reused_shards"] >= len(man.shards) + 1 and s["built_images"] < sum(ref["counts"].values())
    for split in ref["counts"]:
        a, b = Manifest.read(tmp_path / "ref" / split), Manifest.read(out / split)
        assert b.complete and [e.sha256 for e in a.shards] == [e.sha256 for e in b.shards], split
    # a changed calibration changes the rows: their shards are rebuilt, the others kept
    (root / "seq_a" / "calib.json").write_text(json.dumps(calib(baseline=0.25)))
    s = prepare_folder(cfg(root, out, **kw))
    assert 0 < s["built_images"] < sum(ref["counts"].values())
    assert Manifest.read(out / "labeled").meta["baselines"] == {"seq_a": 0.25}
    with pytest.raises(InputError, match="different options"):
        prepare_folder(cfg(root, out, **{**kw, "seed": 3}))


def test_stereo_baseline_reaches_the_objectives(folder_world, tmp_path):
    from mde.scoring.stereo_depth import row_date, split_baselines
    from mde.train.objectives.hybrid import PairGeometry
    from mde.train.data import SourceSpec

    root = tmp_path / "root"
    shutil.copytree(folder_world, root)
    (root / "seq_b" / "calib.json").write_text(json.dumps(calib(baseline=0.75)))
    prepare_folder(cfg(root, tmp_path / "out", test_sequences=["seq_c"], labeled_sequences=["seq_a", "seq_b"]))
    lab = tmp_path / "out" / "labeled"
    keys = (tmp_path / "out" / "lists" / "labeled.txt").read_text().splitlines()
    assert row_date("seq_b 0000000001 r") == "seq_b"
    assert row_date("2011_09_26/2011_09_26_drive_0001_sync 0000000005 l") == "2011_09_26"
    assert split_baselines(lab, keys) == {"seq_a": 0.5, "seq_b": 0.75}
    geo = PairGeometry([SourceSpec(lab)])
    fx_w, b = geo(["seq_b 0000000001 l", "seq_a 0000000002 r"], "cpu")
    assert b.tolist() == [0.75, 0.5] and fx_w.tolist() == pytest.approx([10 / W] * 2)


def test_jpeg_frames_and_names_that_are_not_numbers(tmp_path):
    from PIL import Image

    root = make_world(tmp_path / "root", sequences=("cam",), frames=3)
    d = root / "cam"
    for sub in ("image_right", "depth_right"):
        shutil.rmtree(d / sub)
    (d / "calib.json").write_text(json.dumps(calib(baseline=None)))
    names = {"0000": "morning", "0001": "noon", "0002": "evening"}
    pixels = {}
    for old, new in names.items():
        img = _native.read_rgb_png(d / "image" / f"{old}.png")
        (d / "image" / f"{old}.png").unlink()
        Image.fromarray(img).save(d / "image" / f"{new}.jpg", quality=95)
        pixels[new] = np.asarray(Image.open(d / "image" / f"{new}.jpg").convert("RGB"))
        for sub, ext in (("depth", "png"), ("lidar", "bin")):
            if (d / sub / f"{old}.{ext}").exists():
                (d / sub / f"{old}.{ext}").rename(d / sub / f"{new}.{ext}")
    s = prepare_folder(cfg(root, tmp_path / "out", image_size=None, test_fraction=0, gt="depth", labeled_ratio="1:0",
                           val=False))
    assert s["counts"] == {"labeled": 1, "unlabeled": 2}  # only the middle frame has a depth PNG
    tsv = (tmp_path / "out" / "lists" / "frames.tsv").read_text().splitlines()[1:]
    assert tsv == ["cam\t0\tevening", "cam\t1\tmorning", "cam\t2\tnoon"]  # sorted names, ids their order
    stem = {f"cam {int(i):010d} l": n for _, i, n in (t.split("\t") for t in tsv)}
    for split in ("labeled", "unlabeled"):
        for r in iter_rows(tmp_path / "out" / split):
            diff = np.abs(r["image"].astype(int) - pixels[stem[r["key"]]].astype(int))
            # two JPEG decoders agree up to rounding of the chroma upsampling (noise images: ~0.5 on
            # average; a different frame would be ~85 off)
            assert r["image"].shape == (H, W, 3) and diff.mean() < 1.5, (r["key"], diff.mean())
