"""The synthetic world in the folder layout (``make-synthetic --layout folder``, the demo's
``make_dataset(layout="folder")``), prepared by prepare-folder, and one generation of
``mde iterate`` on it: the commands downstream of prepare work unchanged on a folder dataset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mde.cli import main
from mde.format import Manifest, iter_rows

pytest.importorskip("torch")

pytestmark = pytest.mark.filterwarnings("ignore::mde.model.wasp.WaspRateWarning")


@pytest.fixture(scope="module")
def demo_data(tmp_path_factory) -> Path:
    """3 drives x 3 frames: drive 1001 labeled, 1002 unlabeled, 1003 test (the world's choice)."""
    from mde.loop.demo import make_dataset

    return make_dataset(tmp_path_factory.mktemp("fdemo") / "demo", drives=3, frames=3, image_size=(32, 64),
                        seed=1, layout="folder")


def test_demo_world_prepared_the_folder_way(demo_data, tmp_path):
    world = demo_data.parent / "world"
    assert json.loads((world / "synthetic.json").read_text())["format"] == "mde-synthetic-folder"
    seq = world / "2011_09_26_drive_1001_sync"
    assert sorted(p.name for p in seq.iterdir()) == ["calib.json", "dense_depth", "depth", "depth_right", "image",
                                                     "image_right", "lidar"]
    lists = {n: (demo_data / "lists" / f"{n}.txt").read_text().splitlines() for n in ("labeled", "unlabeled", "test")}
    # labeled: drive 1001's frame with annotated GT, both cameras; its other frames and drive 1002
    # unlabeled; test: drive 1003's annotated frame (the other two listed as missing GT)
    assert lists["labeled"] == [f"2011_09_26_drive_1001_sync 0000000001 {s}" for s in "lr"]
    assert len(lists["unlabeled"]) == 2 * 2 + 3 * 2
    assert lists["test"] == ["2011_09_26_drive_1003_sync 0000000001 l"]
    test = Manifest.read(demo_data / "test")
    assert test.depth_source == "depth_png" and len(test.meta["missing_gt_keys"]) == 2
    assert Manifest.read(demo_data / "labeled").meta["baselines"]["2011_09_26_drive_1001_sync"] == \
        pytest.approx(0.5327, abs=1e-4)
    # The same world in KITTI's layout (same seed; its first frame) holds the same bytes and
    # prepares to the same rows (lidar, camera z).
    kitti = tmp_path / "kitti"
    assert main(["make-synthetic", "--out", str(kitti), "--drives", "1", "--frames", "1", "--seed", "1",
                 "--no-progress"]) == 0
    raw = kitti / "2011_09_26" / "2011_09_26_drive_1001_sync"
    for a, b in (("image_02/data/0000000000.png", "image/0000000000.png"),
                 ("image_03/data/0000000000.png", "image_right/0000000000.png"),
                 ("velodyne_points/data/0000000000.bin", "lidar/0000000000.bin")):
        assert (raw / a).read_bytes() == (seq / b).read_bytes(), a
    (tmp_path / "one.txt").write_text("2011_09_26/2011_09_26_drive_1001_sync 0 l\n")
    (tmp_path / "drive.txt").write_text("2011_09_26/2011_09_26_drive_1001_sync\n")
    assert main(["prepare-kitti", "--raw", str(kitti), "--out", str(tmp_path / "k"), "--train-split",
                 str(tmp_path / "one.txt"), "--test-split", str(tmp_path / "one.txt"), "--allow-overlap",
                 "--labeled-drives", str(tmp_path / "drive.txt"), "--train-gt", "raw", "--image-size", "native",
                 "--no-val", "--no-progress"]) == 0
    assert main(["prepare-folder", "--root", str(world), "--out", str(tmp_path / "f"), "--labeled-sequences",
                 "2011_09_26_drive_1001_sync/0000000000", "--test-fraction", "0", "--gt", "lidar",
                 "--image-size", "native", "--no-val", "--no-progress"]) == 0
    k = {r["key"].split("/", 1)[1]: r for r in iter_rows(tmp_path / "k" / "labeled")}
    f = {r["key"]: r for r in iter_rows(tmp_path / "f" / "labeled")}
    assert sorted(k) == sorted(f) and len(f) == 2
    for key in k:
        assert k[key]["image"].tobytes() == f[key]["image"].tobytes()
        assert np.array_equal(k[key]["depth"], f[key]["depth"]) and (f[key]["depth"] > 0).sum() > 1000


def test_one_generation_of_iterate_on_a_folder_dataset(demo_data, tmp_path, capsys):
    """test_iterate's tiny run (its overrides; in process, as torch is loaded already), one
    generation, batches of 2 (the labeled split has one frame, both cameras)."""
    from test_iterate import SETS

    run = tmp_path / "run"
    rc = main(["iterate", "--data", str(demo_data), "--out", str(run), "--config", "tiny", "--generations", "1",
               "--no-progress"] + sum((["--set", s] for s in [*SETS, "train.batch_size=2"]), []))
    assert rc == 0, capsys.readouterr().err[-4000:]
    for g in (0, 1):
        assert (run / f"gen{g}" / "checkpoint.safetensors").is_file()
    pseudo = json.loads((run / "gen1" / "pseudo" / "manifest.json").read_text())
    assert pseudo["complete"] and pseudo["rows"] == len((demo_data / "lists" / "unlabeled.txt").read_text().splitlines())
    doc = json.loads((run / "results.json").read_text())
    assert [t["gt_variant"] for t in doc["tables"]] == ["depth_png"]
    for row in doc["tables"][0]["rows"]:
        assert np.isfinite(row["metrics"]["abs_rel"]) and 0 <= row["metrics"]["a1"] <= 1
    assert "GT `depth_png`" in (run / "results.md").read_text()


def test_hybrid_stereo_training_reads_the_sequences_baselines(demo_data, tmp_path):
    """The stereo terms need each frame's baseline: on a folder dataset they come from the
    sequences' calib.json, through the split manifests (no KITTI calibration anywhere)."""
    out = tmp_path / "h"
    sets = ["train.objective=hybrid", "data.input_size=null", "model.wasp_rates=[1,1,1]", "train.progress=false",
            "data.val_limit=2", "train.log_every=1", "train.epochs=1", "train.steps_per_epoch=2",
            "train.batch_size=1"]
    assert main(["train", "--data", str(demo_data), "--out", str(out), "--config", "tiny",
                 *[x for kv in sets for x in ("--set", kv)]]) == 0
    hist = [json.loads(line) for line in (out / "history.jsonl").read_text().splitlines()]
    assert hist and all(0 < r["photometric"] < 1 and np.isfinite(r["smoothness"]) for r in hist)
