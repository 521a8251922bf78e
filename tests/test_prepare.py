"""prepare-kitti end to end: shards read back with plain pyarrow, resume after a crash,
clear errors on bad input with nothing half-written left behind."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from mde import _native
from mde.cli import main
from mde.errors import InputError
from mde.kitti.prepare import PrepareConfig, prepare
from mde.kitti.splits import partition_frames, resolve_split
from mde.format import Manifest, iter_rows

DATE = "2011_09_26"


def cfg_for(world: Path, out: Path, **kw) -> PrepareConfig:
    base = dict(
        raw=world, out=out, annotated=world / "data_depth_annotated",
        train_split=str(world / "splits/train_files.txt"), test_split=str(world / "splits/test_files.txt"),
        image_size=(64, 128), shard_rows=4, workers=2, skip_missing=True, progress=False,
    )
    base.update(kw)
    return PrepareConfig(**base)


def no_temp_files(d: Path) -> bool:
    return not [p for p in d.rglob("*") if ".tmp" in p.name]


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_shards_read_back_with_pyarrow_equal_inputs(synthetic_world, tmp_path, compression):
    out = tmp_path / "prep"
    prepare(cfg_for(synthetic_world, out, compression=compression, train_gt="raw", test_gt="raw"))
    rows = list(iter_rows(out / "labeled"))
    assert rows, "labeled split is empty"
    for row in rows[:4]:
        drive, frame, side = row["key"].split(" ")
        cam = 2 if side == "l" else 3
        img = _native.read_rgb_png(synthetic_world / drive / f"image_0{cam}" / "data" / f"{frame}.png")
        np.testing.assert_array_equal(row["image"], _native.resize_image(img, 64, 128, "bilinear"))
        pts = _native.read_velodyne(synthetic_world / drive / "velodyne_points" / "data" / f"{frame}.bin")
        d = _native.project_velodyne(pts, synthetic_world / DATE, cam, "camera_z")
        q = np.where(d > 0, np.clip(np.round(d * 256), 1, 65535), 0).astype(np.uint16)
        exp = _native.resize_depth(q, 64, 128, "nearest").astype(np.float32) / 256
        np.testing.assert_array_equal(row["depth"], exp)
        assert row["width"] == 128 and row["native_width"] == 1242
        assert row["fx"] == pytest.approx(721.5377 * 128 / 1242, rel=1e-6)
    # Test GT stays native and uses lidar x; the schema metadata says so.
    t = next(iter_rows(out / "test"))
    assert t["image"].shape == (375, 1242, 3) and t["depth"].shape == (375, 1242)
    r = pa.ipc.open_file(str(out / "test" / "part-00000.arrow"))
    meta = json.loads(r.schema.metadata[b"mde"])
    assert meta["depth_source"] == "velo_x" and meta["compression"] == compression
    assert "depth" not in pa.ipc.open_file(str(out / "unlabeled" / "part-00000.arrow")).schema.names
    man = Manifest.read(out / "labeled")
    assert man.complete and man.rows == len(rows)
    assert no_temp_files(out)


def _has_annotated(world: Path, key: str) -> bool:
    drive, frame, side = key.split(" ")
    cam = "image_02" if side == "l" else "image_03"
    return (world / "data_depth_annotated" / "train" / drive.split("/")[1] / "proj_depth" / "groundtruth"
            / cam / f"{frame}.png").is_file()


def test_prepare_keeps_both_test_gt_variants(synthetic_world, tmp_path):
    """With --annotated the test frames are kept twice: raw lidar on every test frame in test/,
    the improved GT on the frames that have it in test-annotated/ (a strict subset here, as the
    652 of the 697 Eigen frames); the manifests say which GT each holds."""
    out = tmp_path / "prep"
    s = prepare(cfg_for(synthetic_world, out))  # --annotated given: --test-gt auto = both
    raw, ann = Manifest.read(out / "test"), Manifest.read(out / "test-annotated")
    assert (raw.depth_source, raw.meta["gt_kind"]) == ("velo_x", "raw")
    assert (ann.depth_source, ann.meta["gt_kind"]) == ("annotated", "annotated")
    raw_rows = {r["key"]: r for r in iter_rows(out / "test")}
    ann_rows = {r["key"]: r for r in iter_rows(out / "test-annotated")}
    assert set(ann_rows) < set(raw_rows)  # frames with improved GT ⊂ frames with raw lidar
    assert len(raw_rows) == raw.rows and len(ann_rows) == ann.rows
    assert all(r["depth"] is not None for r in raw_rows.values())
    assert all(r["depth"] is not None for r in ann_rows.values())  # no NULL rows: left out instead
    test_list = [line for line in (synthetic_world / "splits/test_files.txt").read_text().splitlines() if line.strip()]
    assert set(raw_rows) == set(test_list)
    assert set(ann_rows) == {k for k in test_list if _has_annotated(synthetic_world, k)}
    missing = ann.meta["missing_gt_keys"]
    assert sorted(missing) == sorted(set(raw_rows) - set(ann_rows)) and s["missing_gt"] == {"test-annotated": len(missing)}
    assert s["counts"]["test"] == len(raw_rows) and s["counts"]["test-annotated"] == len(ann_rows)
    assert (out / "lists" / "test-annotated.txt").read_text().split("\n")[:len(ann_rows)] == list(ann_rows)
    state = json.loads((out / "prepare.json").read_text())
    assert state["options"]["test_gt"] == "both"
    assert state["test_gt"]["test-annotated"] == {"kind": "annotated", "depth_source": "annotated",
                                                  "rows": len(ann_rows), "missing_gt": len(missing)}
    # Both native resolution, the same image bytes; plain pyarrow reads the shard metadata.
    for k, r in ann_rows.items():
        assert r["depth"].shape == r["image"].shape[:2] == (375, 1242)
        np.testing.assert_array_equal(r["image"], raw_rows[k]["image"])
    meta = json.loads(pa.ipc.open_file(str(out / "test-annotated" / "part-00000.arrow")).schema.metadata[b"mde"])
    assert meta["depth_source"] == "annotated" and meta["split"] == "test-annotated"
    assert main(["inspect", str(out)]) == 0


def test_test_gt_annotated_only_and_upgrade_of_a_raw_dataset(synthetic_world, tmp_path):
    out = tmp_path / "ann"
    s = prepare(cfg_for(synthetic_world, out, test_gt="annotated"))
    assert not (out / "test").exists() and Manifest.read(out / "test-annotated").meta["missing_gt_keys"]
    assert s["missing_gt"]["test-annotated"] and not s["null_depth"].get("test-annotated")
    # A dataset prepared with raw test GT only (as before both were kept) gains test-annotated
    # when rerun with both; everything already there is verified and kept.
    out = tmp_path / "raw"
    prepare(cfg_for(synthetic_world, out, test_gt="raw"))
    assert not (out / "test-annotated").exists()
    s = prepare(cfg_for(synthetic_world, out, test_gt="both"))
    assert s["built_images"] == Manifest.read(out / "test-annotated").rows > 0
    assert json.loads((out / "prepare.json").read_text())["options"]["test_gt"] == "both"
    with pytest.raises(Exception, match="different options.*test_gt"):
        prepare(cfg_for(synthetic_world, out, test_gt="raw"))


def test_crash_truncated_shard_is_detected_and_rebuilt(synthetic_world, tmp_path):
    out = tmp_path / "prep"
    cfg = cfg_for(synthetic_world, out)
    prepare(cfg)
    shards = sorted((out / "unlabeled").glob("part-*.arrow"))
    assert len(shards) >= 2
    good = shards[0].read_bytes()
    victim = shards[1]
    before = victim.read_bytes()
    victim.write_bytes(before[: len(before) // 2])  # a crash mid-copy
    (out / "unlabeled" / "part-00000.arrow.tmp-999").write_bytes(b"junk")  # a killed writer's temp
    (out / ".prepare.json.k1ll3d00.tmp").write_bytes(b"{")  # write_json_atomic's, killed before the rename
    (out / "lists" / ".labeled.txt.k1ll3d00.tmp").write_bytes(b"")
    assert main(["inspect", str(out)]) == 4
    s = prepare(cfg)
    # Only the damaged shard was rebuilt; every other shard was verified and kept.
    assert s["built_images"] == Manifest.read(out / "unlabeled").shards[1].rows
    n_shards = sum(len(Manifest.read(out / d).shards)
                   for d in ("labeled", "unlabeled", "val", "test", "test-annotated") if (out / d).exists())
    assert s["reused_shards"] == n_shards - 1
    assert victim.read_bytes() == before  # rebuilt byte-identical (deterministic)
    assert shards[0].read_bytes() == good
    assert main(["inspect", str(out)]) == 0
    assert no_temp_files(out)
    # A third run has nothing to do.
    assert prepare(cfg)["built_images"] == 0


def test_resume_refuses_changed_options(synthetic_world, tmp_path):
    out = tmp_path / "prep"
    prepare(cfg_for(synthetic_world, out))
    with pytest.raises(Exception, match="different options.*seed"):
        prepare(cfg_for(synthetic_world, out, seed=5))


def test_one_row_record_batches_by_default_and_a_16_row_dataset_resumes_as_it_is(synthetic_world, tmp_path):
    """New datasets store one row per record batch (a shuffled read decompresses one row); one
    prepared with 16-row batches (the default before) resumes with its own, with every shard kept."""
    def batches(d: Path) -> tuple[int, int]:
        rs = [pa.ipc.open_file(str(f)) for f in sorted(d.glob("part-*.arrow"))]
        return sum(r.num_record_batches for r in rs), sum(r.get_batch(i).num_rows for r in rs for i in range(r.num_record_batches))

    new = tmp_path / "new"
    prepare(cfg_for(synthetic_world, new))
    nb, rows = batches(new / "unlabeled")
    assert nb == rows == Manifest.read(new / "unlabeled").rows > 4
    assert json.loads((new / "prepare.json").read_text())["options"]["batch_rows"] == 1
    old = tmp_path / "old"
    prepare(cfg_for(synthetic_world, old, batch_rows=16))
    nb, rows = batches(old / "unlabeled")
    assert nb < rows
    before = {f: f.read_bytes() for f in old.rglob("part-*.arrow")}
    victim = sorted((old / "unlabeled").glob("part-*.arrow"))[1]
    victim.unlink()  # an interrupted run: one shard to build
    s = prepare(cfg_for(synthetic_world, old))  # today's default batch_rows = 1
    assert s["built_images"] == Manifest.read(old / "unlabeled").shards[1].rows
    assert {f: f.read_bytes() for f in old.rglob("part-*.arrow")} == before  # rebuilt in 16-row batches
    assert json.loads((old / "prepare.json").read_text())["options"]["batch_rows"] == 16
    assert main(["inspect", str(old)]) == 0


def test_default_partition_reproduces_thesis_counts():
    s = resolve_split("eigen-bts")
    assert len(s.keys) == 23_158
    p = partition_frames(s.keys, ratio=(1, 6), seed=0)
    assert p.counts() == {"labeled": 5_790, "unlabeled": 34_736, "val": 5_790}
    frames = lambda ks: {k.rsplit(" ", 1)[0] for k in ks}  # noqa: E731
    lab, unl, val = frames(p.labeled), frames(p.unlabeled), frames(p.val)
    assert not (lab & unl) and not (lab & val) and not (unl & val)  # both cameras on one side
    assert p.labeled == partition_frames(s.keys, seed=0).labeled
    assert p.labeled != partition_frames(s.keys, seed=1).labeled


def test_bundled_splits_match_shared_lists(shared_splits):
    assert len(resolve_split("eigen").keys) == 697
    bench = set(resolve_split("eigen-benchmark").keys)
    assert len(bench) == 652
    missing = [k for k in resolve_split("eigen").keys if k not in bench]
    assert len(missing) == 45
    assert "2011_09_26/2011_09_26_drive_0009_sync 0000000000 l" in missing
    ours = resolve_split("eigen-bts").keys
    ref = resolve_split(shared_splits / "bts" / "eigen_train_files_with_gt.txt").keys
    assert ours == ref


def test_monodepth_split_and_seeded_subset(shared_splits):
    """Issue 14: Monodepth's KITTI split (stereo pair lines of JPEG paths) read as frames, and the
    thesis's seeded third of it with both cameras of a frame kept together."""
    from mde.kitti.splits import subset_frames, with_sides

    train, val = resolve_split("monodepth"), resolve_split("monodepth-val")
    assert len(train.keys) == 29_000 and len(val.keys) == 1_159
    assert len(set(train.keys)) == 29_000 and not set(train.keys) & set(val.keys)
    # the bundled lists are the published pair lists, parsed directly (their first path names the frame)
    assert resolve_split(shared_splits / "monodepth" / "kitti_train_files.txt").keys == train.keys
    assert resolve_split(shared_splits / "monodepth" / "kitti_val_files.txt").keys == val.keys
    third = subset_frames(train.keys, 1 / 3, seed=0)
    assert len(third) == 9_667 and set(third) <= set(train.keys)
    assert third == subset_frames(train.keys, 1 / 3, seed=0) and third != subset_frames(train.keys, 1 / 3, seed=1)
    both = with_sides([k.rsplit(" ", 1)[0] for k in train.keys[:50]], ("l", "r"))
    kept = subset_frames(both, 0.5, seed=3)
    frames = {k.rsplit(" ", 1)[0] for k in kept}
    assert len(frames) == 25 and len(kept) == 50  # a frame keeps both cameras
    # the subset is not the labeled/unlabeled permutation of the same seed
    p = partition_frames(train.keys, ratio=(1, 2), seed=0)
    assert {k.rsplit(" ", 1)[0] for k in p.labeled} != {k.rsplit(" ", 1)[0] for k in third}
    with pytest.raises(InputError, match="--subset"):
        subset_frames(train.keys, 0.0)


def test_prepare_monodepth_pairs_with_subset(kitti_raw, tmp_path):
    pairs = tmp_path / "pairs.txt"
    d = "2011_09_26/2011_09_26_drive_0001_sync"
    pairs.write_text("".join(f"{d}/image_02/data/{f:010d}.jpg {d}/image_03/data/{f:010d}.jpg\n" for f in (5, 6)))
    test = tmp_path / "test.txt"
    test.write_text("2011_09_26/2011_09_26_drive_0009_sync 0 l\n")
    out = tmp_path / "prep"
    code = main(["prepare-kitti", "--raw", str(kitti_raw), "--train-split", str(pairs), "--test-split", str(test),
                 "--out", str(out), "--labeled-ratio", "1:0", "--no-val", "--no-progress", "--subset", "0.5",
                 "--image-size", "64x128"])
    assert code == 0
    keys = [r["key"] for r in iter_rows(out / "labeled")]
    assert len(keys) == 2 and {k[-1] for k in keys} == {"l", "r"} and len({k[:-2] for k in keys}) == 1
    man = json.loads((out / "labeled" / "manifest.json").read_text())
    assert man["options"]["subset"] == 0.5
    # without --subset the option is absent, so datasets prepared before it keep their options
    assert "subset" not in PrepareConfig(raw=kitti_raw, out=out).fingerprint_options()


def test_prepare_real_sample(kitti_raw, kitti_annotated, tmp_path):
    """The real frames through the whole pipeline (drive 0009 is an Eigen test drive)."""
    train = tmp_path / "train.txt"
    train.write_text("2011_09_26/2011_09_26_drive_0001_sync 5 l\n")
    test = tmp_path / "test.txt"
    test.write_text("".join(f"2011_09_26/2011_09_26_drive_0009_sync {f} l\n" for f in (0, 1, 2, 15, 16)))
    out = tmp_path / "prep"
    code = main(["prepare-kitti", "--raw", str(kitti_raw), "--annotated", str(kitti_annotated / "data_depth_annotated"),
                 "--train-split", str(train), "--test-split", str(test), "--out", str(out), "--labeled-ratio", "1:0",
                 "--no-val", "--no-progress"])
    assert code == 0
    lab = list(iter_rows(out / "labeled"))
    assert [r["key"][-1] for r in lab] == ["l", "r"]
    assert all(r["image"].shape == (256, 512, 3) for r in lab)
    gt = _native.read_depth_png(kitti_annotated / "data_depth_annotated/train/2011_09_26_drive_0001_sync/proj_depth/groundtruth/image_02/0000000005.png")
    assert set(np.unique((lab[0]["depth"] * 256).astype(np.uint16))) <= set(np.unique(gt))
    test_rows = list(iter_rows(out / "test"))
    assert len(test_rows) == 5 and all(r["depth"].shape == (375, 1242) for r in test_rows)


# ---- bad input: a clear error naming the file, non-zero exit, nothing half-written ----------

def _copy_world(world: Path, tmp: Path) -> Path:
    dst = tmp / "world"
    shutil.copytree(world, dst, ignore=shutil.ignore_patterns("dense_depth"))
    return dst


def _first_train(world: Path) -> tuple[str, str]:
    line = (world / "splits/train_files.txt").read_text().splitlines()[0]
    drive, frame, _ = line.split()
    return drive, frame


def _run(world: Path, out: Path, *extra: str) -> int:
    # Every train drive labeled, so every train frame's scan is read.
    drives = sorted({line.split()[0] for line in (world / "splits/train_files.txt").read_text().splitlines() if line.strip()})
    (world / "all_drives.txt").write_text("\n".join(drives) + "\n")
    return main(["prepare-kitti", "--raw", str(world), "--train-split", str(world / "splits/train_files.txt"),
                 "--test-split", str(world / "splits/test_files.txt"), "--out", str(out), "--image-size", "32x64",
                 "--no-progress", "--train-gt", "raw", "--labeled-drives", str(world / "all_drives.txt"), *extra])


def _assert_clean(out: Path) -> None:
    assert no_temp_files(out)
    for man in out.rglob("manifest.json"):
        m = json.loads(man.read_text())
        for e in m["shards"]:
            assert _native.verify_shard(man.parent / e["file"]) == e["rows"]


@pytest.mark.parametrize("case", ["truncated_bin", "nan_points", "corrupt_png", "missing_key", "malformed_number", "image_size"])
def test_bad_input_names_file(synthetic_world, tmp_path, capsys, case):
    world = _copy_world(synthetic_world, tmp_path)
    drive, frame = _first_train(world)
    bin_p = world / drive / "velodyne_points" / "data" / f"{frame}.bin"
    png_p = world / drive / "image_02" / "data" / f"{frame}.png"
    calib = world / DATE / "calib_cam_to_cam.txt"
    if case == "truncated_bin":
        bin_p.write_bytes(bin_p.read_bytes()[:-7])
        culprit, words = bin_p, "multiple of 16"
    elif case == "nan_points":
        a = np.fromfile(bin_p, "<f4").reshape(-1, 4)
        a[10, 1] = np.nan
        a.tofile(bin_p)
        culprit, words = bin_p, "non-finite"
    elif case == "corrupt_png":
        b = png_p.read_bytes()
        png_p.write_bytes(b[:100] + b"\x00" * 50 + b[150:])
        culprit, words = png_p, "corrupt PNG"
    elif case == "missing_key":
        calib.write_text("\n".join(line for line in calib.read_text().splitlines() if not line.startswith("R_rect_00")))
        culprit, words = calib, "missing calibration key R_rect_00"
    elif case == "malformed_number":
        calib.write_text(calib.read_text().replace("P_rect_02: 7.215377e+02", "P_rect_02: 7.21x5377e+02"))
        culprit, words = calib, "malformed number"
    else:
        calib.write_text(calib.read_text().replace("S_rect_02: 1.242000e+03", "S_rect_02: 1.240000e+03"))
        culprit, words = world / DATE, "but the calibration (S_rect_02"
    out = tmp_path / "out"
    code = _run(world, out)
    err = capsys.readouterr().err
    assert code == 2, err
    assert str(culprit) in err and words in err, err
    if out.exists():
        _assert_clean(out)


def test_split_line_naming_missing_frame(synthetic_world, tmp_path, capsys):
    world = _copy_world(synthetic_world, tmp_path)
    with open(world / "splits/train_files.txt", "a") as f:
        f.write("2011_09_26/2011_09_26_drive_1001_sync 0000000999 l\n")
    out = tmp_path / "out"
    assert _run(world, out) == 3
    err = capsys.readouterr().err
    assert "0000000999.png" in err and "--skip-missing" in err
    assert _run(world, out, "--skip-missing") == 0
    assert "0000000999" in (out / "missing.txt").read_text()
    _assert_clean(out)


def test_malformed_split_line(synthetic_world, tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("2011_09_26/2011_09_26_drive_1001_sync 0000000000 l\n2011_09_26/x 12 q\n")
    code = main(["prepare-kitti", "--raw", str(synthetic_world), "--train-split", str(bad), "--test-split",
                 str(synthetic_world / "splits/test_files.txt"), "--out", str(tmp_path / "o"), "--no-progress"])
    assert code == 2
    err = capsys.readouterr().err
    assert "bad.txt" in err and "line 2" in err
