"""Tests of mde.eval: crops, metrics, shard reading, protocols, predictions, stereo 2015,
predict outputs, plots and the CLI glue.

Sample-data tests read ../shared/data (SPEC §2.8; override with MDE_SHARED_DATA). They skip when it
is absent, except under CI=true, where absence fails. Torch tests likewise skip only outside CI.
Every reference figure below is computed independently in this file (numpy / torch), never by
calling the code under test.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from mde.scoring import crops, metrics
from mde.errors import InputError, MissingInputError

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("MDE_SHARED_DATA", ROOT.parent / "shared" / "data"))
IN_CI = os.environ.get("CI", "").lower() == "true"

DRIVE1 = "2011_09_26_drive_0001_sync"
ANNOTATED = f"kitti_depth_annotated_sample/data_depth_annotated/train/{DRIVE1}/proj_depth/groundtruth"
RAW = f"kitti_raw_sample/2011_09_26/{DRIVE1}"
KEY_L = f"2011_09_26/{DRIVE1} 0000000005 l"
KEY_R = f"2011_09_26/{DRIVE1} 0000000005 r"
KEY_NULL = "2011_09_26/2011_09_26_drive_0009_sync 0000000000 l"  # one of the 45 without GT


def sample(*parts: str) -> Path:
    """Path into the shared sample data; skip if absent (fail under CI=true)."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        if IN_CI:
            pytest.fail(f"CI=true but sample data is missing: {p}")
        pytest.skip(f"sample data not available: {p}")
    return p


def need(module: str):
    """Import an optional module; skip if missing (fail under CI=true)."""
    try:
        return __import__(module, fromlist=["_"])
    except ImportError as exc:
        if IN_CI:
            pytest.fail(f"CI=true but {module} is not importable: {exc}")
        pytest.skip(f"{module} not available: {exc}")


def read_png(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.array(im)


def real_gt(side: str = "image_02") -> np.ndarray:
    return read_png(sample(ANNOTATED, side, "0000000005.png")).astype(np.float64) / 256.0


def real_rgb(side: str = "image_02") -> np.ndarray:
    from PIL import Image

    with Image.open(sample(RAW, side, "data", "0000000005.png")) as im:
        return np.asarray(im.convert("RGB"))


# ---------------------------------------------------------------------------------------------
# Independent reference implementations (deliberately not using mde.eval)

# SPEC §2.5 pixel table: (H, W) -> Garg rows, Garg cols, Eigen rows, KB top/left
SPEC_TABLE = {
    (375, 1242): ((153, 371), (44, 1197), (124, 342), (23, 13)),
    (370, 1224): ((151, 366), (43, 1180), (122, 337), (18, 4)),
    (374, 1238): ((152, 370), (44, 1193), (124, 341), (22, 11)),
    (370, 1226): ((151, 366), (44, 1181), (122, 337), (18, 5)),
    (376, 1241): ((153, 372), (44, 1196), (124, 343), (24, 12)),
}
# Full-frame boxes (top, bottom, left, right) at 375x1242 for each protocol, from SPEC §3:
# kb-garg = KB offset (23, 13) + Garg on 352x1216 (rows 143:349, cols 43:1172).
REF_BOX_375 = {
    "garg": (153, 371, 44, 1197),
    "eigen": (124, 342, 44, 1197),
    "kb-garg": (23 + 143, 23 + 349, 13 + 43, 13 + 1172),
    "none": (0, 375, 0, 1242),
}


def ref_metrics(pred, gt, box, median=False):
    t, b, l, r = box
    g = np.asarray(gt, np.float64)[t:b, l:r]
    p = np.asarray(pred, np.float64)[t:b, l:r]
    keep = (g > 1e-3) & (g < 80.0)
    g, p = g[keep], p[keep]
    p = np.where(np.isnan(p), 1e-3, p)
    p = np.minimum(np.maximum(p, 1e-3), 80.0)
    if median:
        p = np.minimum(np.maximum(p * (np.median(g) / np.median(p)), 1e-3), 80.0)
    thr = np.maximum(g / p, p / g)
    err = np.log(p) - np.log(g)
    return {
        "abs_rel": np.mean(np.abs(g - p) / g),
        "sq_rel": np.mean((g - p) ** 2 / g),
        "rmse": np.sqrt(np.mean((g - p) ** 2)),
        "rmse_log": np.sqrt(np.mean(err**2)),
        "a1": np.mean(thr < 1.25),
        "a2": np.mean(thr < 1.25**2),
        "a3": np.mean(thr < 1.25**3),
        "silog": np.sqrt(np.mean(err**2) - np.mean(err) ** 2) * 100,
        "log10": np.mean(np.abs(np.log10(p) - np.log10(g))),
    }


def assert_metrics_close(got, want, tol=1e-9):
    for k, v in want.items():
        assert math.isclose(got[k], float(v), rel_tol=tol, abs_tol=tol), (k, got[k], v)


def torch_resize(a: np.ndarray, size) -> np.ndarray:
    import torch
    import torch.nn.functional as F

    t = torch.from_numpy(np.asarray(a, np.float64))[None, None]
    return F.interpolate(t, size=size, mode="bilinear", align_corners=False)[0, 0].numpy()


def random_prediction(gt: np.ndarray, seed: int) -> np.ndarray:
    """GT-correlated noisy prediction with holes, NaN, ±inf and out-of-range values."""
    rng = np.random.default_rng(seed)
    base = np.where(gt > 0, gt, rng.uniform(2, 60, gt.shape))
    p = base * np.exp(rng.normal(0.0, 0.25, gt.shape))
    flat = p.reshape(-1)
    idx = rng.choice(flat.size, 4000, replace=False)
    flat[idx[:1000]] = np.nan
    flat[idx[1000:1500]] = np.inf
    flat[idx[1500:2000]] = -np.inf
    flat[idx[2000:3000]] = rng.uniform(80, 200, 1000)
    flat[idx[3000:]] = rng.uniform(-5, 1e-3, 1000)
    return p


# ---------------------------------------------------------------------------------------------
# Test shards (same schema as the Rust core writes)


def write_test_shards(data_dir: Path, rows: list[dict], depth_source="annotated", per_shard=None,
                      format_version=1, manifest_rows=None) -> Path:
    import pyarrow as pa

    from mde.format import sha256_file

    split = data_dir / "test"
    split.mkdir(parents=True, exist_ok=True)
    meta = {"format_version": format_version, "split": "test", "depth_source": depth_source}
    schema = pa.schema(
        [("key", pa.utf8()), ("drive", pa.utf8()), ("frame", pa.int32()), ("side", pa.utf8()),
         ("height", pa.int32()), ("width", pa.int32()), ("native_height", pa.int32()),
         ("native_width", pa.int32()), ("fx", pa.float32()), ("fy", pa.float32()),
         ("cx", pa.float32()), ("cy", pa.float32()), ("image", pa.binary()),
         ("depth", pa.binary())],
        metadata={b"mde": json.dumps(meta).encode()},
    )
    per_shard = per_shard or len(rows)
    entries = []
    for s, start in enumerate(range(0, len(rows), per_shard)):
        chunk = rows[start:start + per_shard]
        cols: dict[str, list] = {n: [] for n in schema.names}
        for r in chunk:
            h, w = r["image"].shape[:2]
            date_drive, frame, side = r["key"].split(" ")
            cols["key"].append(r["key"])
            cols["drive"].append(date_drive.split("/")[1])
            cols["frame"].append(int(frame))
            cols["side"].append(side)
            for c, v in (("height", h), ("width", w), ("native_height", h), ("native_width", w)):
                cols[c].append(v)
            for c, v in (("fx", 721.5377), ("fy", 721.5377), ("cx", w / 2), ("cy", h / 2)):
                cols[c].append(v)
            cols["image"].append(np.ascontiguousarray(r["image"], np.uint8).tobytes())
            d = r["depth"]
            cols["depth"].append(None if d is None else
                                 np.clip(np.rint(d * 256), 0, 65535).astype("<u2").tobytes())
        name = f"part-{s:05d}.arrow"
        table = pa.table(cols, schema=schema)
        with pa.OSFile(str(split / name), "wb") as sink, pa.ipc.new_file(sink, schema) as w:
            w.write_table(table, max_chunksize=2)  # several record batches per shard
        entries.append({"file": name, "rows": len(chunk), "bytes": (split / name).stat().st_size,
                        "sha256": sha256_file(split / name)})
    if manifest_rows is not None:
        entries[0]["rows"] = manifest_rows
    (split / "manifest.json").write_text(json.dumps({"shards": entries}))
    return data_dir


def synthetic_rows(n=3, size=(375, 1242), null_last=True, seed=0):
    rng = np.random.default_rng(seed)
    h, w = size
    rows = []
    for i in range(n):
        depth = np.where(rng.random((h, w)) < 0.2, rng.uniform(1, 90, (h, w)), 0.0)
        depth = np.rint(depth * 256) / 256
        rows.append({
            "key": f"2011_09_26/2011_09_26_drive_0002_sync {i:010d} l",
            "image": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
            "depth": None if (null_last and i == n - 1) else depth,
        })
    return rows


@pytest.fixture(scope="module")
def real_shard(tmp_path_factory):
    """Shard with the two annotated sample frames and one NULL-GT frame (drive 0009 frame 0)."""
    rows = [
        {"key": KEY_L, "image": real_rgb("image_02"), "depth": real_gt("image_02")},
        {"key": KEY_NULL, "image": real_rgb("image_02"), "depth": None},
        {"key": KEY_R, "image": real_rgb("image_03"), "depth": real_gt("image_03")},
    ]
    return write_test_shards(tmp_path_factory.mktemp("real") / "data", rows, per_shard=2)


# ---------------------------------------------------------------------------------------------
# Crops


@pytest.mark.parametrize("size", sorted(SPEC_TABLE))
def test_crop_boxes_equal_spec_pixel_table(size):
    h, w = size
    garg_rows, garg_cols, eigen_rows, (kb_top, kb_left) = SPEC_TABLE[size]
    assert tuple(crops.garg_box(h, w)) == (*garg_rows, *garg_cols)
    assert tuple(crops.eigen_box(h, w)) == (*eigen_rows, *garg_cols)  # Eigen cols = Garg cols
    kb = crops.kb_crop_box(h, w)
    assert tuple(kb) == (kb_top, kb_top + 352, kb_left, kb_left + 1216)
    # kb-garg: Garg fractions on 352x1216 are rows 143:349, cols 43:1172 inside the KB crop
    assert tuple(crops.kb_garg_box(h, w)) == (kb_top + 143, kb_top + 349, kb_left + 43,
                                               kb_left + 1172)
    mask = crops.protocol_mask("garg", h, w)
    assert mask.sum() == (garg_rows[1] - garg_rows[0]) * (garg_cols[1] - garg_cols[0])
    assert mask[garg_rows[0], garg_cols[0]] and not mask[garg_rows[0] - 1, garg_cols[0]]


def test_crop_helpers_reject_bad_input():
    with pytest.raises(ValueError):
        crops.protocol_box("median", 375, 1242)
    with pytest.raises(InputError):
        crops.kb_crop_box(300, 1242)


# ---------------------------------------------------------------------------------------------
# Metrics


@pytest.mark.parametrize("side", ["image_02", "image_03"])
@pytest.mark.parametrize("protocol", ["garg", "eigen", "kb-garg", "none"])
def test_metrics_equal_numpy_reference_on_real_gt(side, protocol):
    gt = real_gt(side)
    assert gt.shape == (375, 1242)
    region = crops.protocol_mask(protocol, *gt.shape)
    for seed in range(3):
        pred = random_prediction(gt, seed)
        got = metrics.compute_metrics(pred, gt, region)
        assert_metrics_close(got, ref_metrics(pred, gt, REF_BOX_375[protocol]))
        got_med = metrics.compute_metrics(pred, gt, region, median_scaling=True)
        assert_metrics_close(got_med, ref_metrics(pred, gt, REF_BOX_375[protocol], median=True))


def test_sample_gt_has_documented_valid_counts():
    # SPEC §2.8: 90,839 / 85,989 valid annotated pixels (all > 0)
    assert int((real_gt("image_02") > 0).sum()) == 90839
    assert int((real_gt("image_03") > 0).sum()) == 85989


def test_metric_edge_cases():
    gt = np.array([[0.0, 5.0, 10.0, 80.0, 1e-3, 100.0]])
    pred = np.array([[np.nan, np.nan, np.inf, 3.0, 4.0, 5.0]])
    m = metrics.compute_metrics(pred, gt)
    # only GT 5 and 10 are valid (strict bounds exclude 80 and 1e-3); NaN -> 1e-3, inf -> 80
    want = ref_metrics(pred, gt, (0, 1, 0, 6))
    assert_metrics_close(m, want)
    assert math.isclose(m["abs_rel"], 0.5 * ((5 - 1e-3) / 5 + 70 / 10))
    assert metrics.compute_metrics(pred, np.zeros_like(gt)) is None  # no valid pixel: not zero
    # constant log-ratio => silog ~0, never NaN from cancellation (var clamped at 0)
    g = np.linspace(1, 70, 200)[None]
    silog = metrics.compute_metrics(g * 1.1, g)["silog"]
    assert 0.0 <= silog < 1e-5


def test_gt_scored_against_itself_is_perfect():
    gt = real_gt()
    m = metrics.compute_metrics(gt, gt, crops.protocol_mask("garg", *gt.shape))
    assert m["abs_rel"] == 0 and m["sq_rel"] == 0 and m["rmse"] == 0 and m["rmse_log"] == 0
    assert m["a1"] == 1 and m["a2"] == 1 and m["a3"] == 1 and m["silog"] == 0


def test_resize_matches_torch_bilinear():
    need("torch")
    from mde.scoring.resize import resize_bilinear

    rng = np.random.default_rng(1)
    for src, dst in [((256, 512), (375, 1242)), ((256, 512), (370, 1224)), ((400, 1300), (375, 1242)),
                     ((3, 5), (7, 2))]:
        a = rng.uniform(1, 80, src)
        np.testing.assert_allclose(resize_bilinear(a, dst), torch_resize(a, dst), rtol=0, atol=1e-10)


# ---------------------------------------------------------------------------------------------
# Shard reader and evaluation


def test_reader_reads_shards_in_manifest_order(tmp_path):
    from mde.scoring.testset import iter_test_rows, read_test_info

    rows = synthetic_rows(5, size=(6, 8), null_last=True)
    data = write_test_shards(tmp_path / "d", rows, per_shard=2)
    # reverse the manifest: rows must follow it, not the file names
    man = data / "test" / "manifest.json"
    doc = json.loads(man.read_text())
    doc["shards"].reverse()
    man.write_text(json.dumps(doc))
    got = list(iter_test_rows(data))
    order = [4, 2, 3, 0, 1]
    assert [r["key"] for r in got] == [rows[i]["key"] for i in order]
    for r, i in zip(got, order):
        assert r["image"].shape == (6, 8, 3) and r["image"].dtype == np.uint8
        np.testing.assert_array_equal(r["image"], rows[i]["image"])
        if rows[i]["depth"] is None:
            assert r["depth"] is None
        else:
            assert r["depth"].dtype == np.float32
            np.testing.assert_array_equal(r["depth"], rows[i]["depth"].astype(np.float32))
    info = read_test_info(data)
    assert info.depth_source == "annotated" and info.rows == 5 and len(info.shards) == 3
    # DATA/test itself is accepted too
    assert len(list(iter_test_rows(data / "test"))) == 5


def test_reader_errors_name_the_file(tmp_path):
    from mde.scoring.testset import iter_test_rows

    data = write_test_shards(tmp_path / "a", synthetic_rows(2, size=(4, 4)), manifest_rows=7)
    with pytest.raises(InputError, match="part-00000.arrow.*7 rows"):
        list(iter_test_rows(data))
    data = write_test_shards(tmp_path / "b", synthetic_rows(2, size=(4, 4)), format_version=9)
    with pytest.raises(InputError, match="part-00000.arrow.*format_version"):
        list(iter_test_rows(data))
    with pytest.raises(InputError, match="manifest.json"):
        list(iter_test_rows(tmp_path / "nope"))
    (tmp_path / "c" / "test").mkdir(parents=True)
    (tmp_path / "c" / "test" / "manifest.json").write_text('{"shards":[{"file":"x.arrow","rows":1}]}')
    with pytest.raises(InputError, match="x.arrow"):
        list(iter_test_rows(tmp_path / "c"))


def test_null_depth_frames_reported_and_excluded(tmp_path):
    from mde.eval.evaluate import evaluate
    from mde.eval.predictions import open_predictions
    from mde.eval.tables import build_tables, tables_to_json

    rows = synthetic_rows(3, size=(375, 1242), null_last=True, seed=3)
    rows[1], rows[2] = rows[2], rows[1]  # NULL row in the middle
    data = write_test_shards(tmp_path / "d", rows)
    rng = np.random.default_rng(0)
    preds = {r["key"]: rng.uniform(1, 80, (256, 512)) for r in rows}
    np.savez(tmp_path / "p.npz", **preds)
    res = evaluate(open_predictions(tmp_path / "p.npz"), data, protocols="all")
    null_key = rows[1]["key"]
    assert res.excluded_null == [null_key] and res.n_rows == 3
    scored = [r for r in rows if r["depth"] is not None]
    for p, pr in res.protocols.items():
        assert pr.n_images == 2 and pr.excluded_empty == []
        want = [ref_metrics(torch_resize(preds[r["key"]], (375, 1242)), r["depth"], REF_BOX_375[p])
                for r in scored]
        assert_metrics_close(pr.metrics, {k: np.mean([w[k] for w in want]) for k in want[0]})
    doc = tables_to_json(build_tables([res]), [res])
    assert doc["results"][0]["n_excluded_null"] == 1
    assert doc["results"][0]["excluded_null"] == [null_key]
    assert doc["tables"][0]["n_images"] == 2
    # a NULL frame needs no prediction; a GT frame does
    del preds[null_key]
    np.savez(tmp_path / "q.npz", **preds)
    assert evaluate(open_predictions(tmp_path / "q.npz"), data).excluded_null == [null_key]
    del preds[rows[0]["key"]]
    np.savez(tmp_path / "r.npz", **preds)
    with pytest.raises(InputError, match="r.npz.*1 test key"):
        evaluate(open_predictions(tmp_path / "r.npz"), data)


def test_frame_without_valid_pixel_in_crop_is_reported(tmp_path):
    from mde.eval.evaluate import evaluate
    from mde.eval.predictions import open_predictions

    rows = synthetic_rows(2, size=(375, 1242), null_last=False)
    rows[1]["depth"] = np.zeros((375, 1242))
    rows[1]["depth"][:100] = 10.0  # valid only above the Garg box
    data = write_test_shards(tmp_path / "d", rows)
    np.savez(tmp_path / "p.npz", **{r["key"]: np.full((8, 16), 10.0) for r in rows})
    res = evaluate(open_predictions(tmp_path / "p.npz"), data, protocols=["garg", "none"])
    assert res.protocols["garg"].n_images == 1
    assert res.protocols["garg"].excluded_empty == [rows[1]["key"]]
    assert res.protocols["none"].n_images == 2 and res.protocols["none"].excluded_empty == []


def test_real_shard_end_to_end_against_reference(real_shard, tmp_path):
    need("torch")
    from mde.eval.evaluate import evaluate
    from mde.eval.predictions import open_predictions

    gts = {KEY_L: real_gt("image_02"), KEY_R: real_gt("image_03")}
    preds = {k: np.random.default_rng(i).uniform(0.5, 90, (256, 512)) for i, k in enumerate(gts)}
    np.savez(tmp_path / "p.npz", **preds)
    res = evaluate(open_predictions(tmp_path / "p.npz"), real_shard, protocols="all")
    assert res.excluded_null == [KEY_NULL] and res.gt_variant == "annotated"
    for p, pr in res.protocols.items():
        per = [ref_metrics(torch_resize(preds[k], (375, 1242)), gts[k], REF_BOX_375[p]) for k in gts]
        assert_metrics_close(pr.metrics, {m: np.mean([x[m] for x in per]) for m in per[0]}, 1e-9)
        # micro: pool pixels of both frames
        t, b, l, r = REF_BOX_375[p]
        g = np.concatenate([gts[k][t:b, l:r].ravel() for k in gts])
        q = np.concatenate([torch_resize(preds[k], (375, 1242))[t:b, l:r].ravel() for k in gts])
        assert_metrics_close(pr.micro, ref_metrics(q[None], g[None], (0, 1, 0, g.size)), 1e-9)


def test_gt_against_itself_via_shard_is_perfect(real_shard, tmp_path):
    from mde.eval.evaluate import evaluate
    from mde.eval.predictions import open_predictions

    np.savez(tmp_path / "gt.npz", **{KEY_L: real_gt("image_02"), KEY_R: real_gt("image_03")})
    res = evaluate(open_predictions(tmp_path / "gt.npz"), real_shard, protocols="all")
    for pr in res.protocols.values():
        assert pr.metrics["abs_rel"] == 0 and pr.metrics["rmse"] == 0 and pr.metrics["a1"] == 1
        assert pr.n_images == 2


def test_predictions_npz_and_png_folder_agree(real_shard, tmp_path):
    from mde.eval.cli import add_evaluate_arguments, run_evaluate
    from mde.eval.predictions import key_to_filename, write_depth_png

    rng = np.random.default_rng(5)
    preds = {k: np.rint(rng.uniform(1, 80, (256, 512)) * 256) / 256 for k in (KEY_L, KEY_R)}
    np.savez(tmp_path / "p.npz", **preds)
    folder = tmp_path / "png"
    folder.mkdir()
    for k, v in preds.items():
        write_depth_png(folder / key_to_filename(k), v)
    assert key_to_filename(KEY_L) == "2011_09_26__2011_09_26_drive_0001_sync_0000000005_l.png"
    docs = []
    for src in (tmp_path / "p.npz", folder):
        parser = add_evaluate_arguments(argparse.ArgumentParser())
        out = tmp_path / f"{src.name}.json"
        args = parser.parse_args(["--predictions", str(src), "--data", str(real_shard),
                                  "--protocol", "all", "--json", str(out), "--quiet"])
        assert run_evaluate(args) == 0
        docs.append(json.loads(out.read_text()))
    a, b = (d["results"][0]["protocols"] for d in docs)
    assert a.keys() == b.keys() == {"garg", "kb-garg", "eigen", "none"}
    for p in a:
        assert a[p]["metrics"] == b[p]["metrics"]  # bit-identical
        assert a[p]["n_images"] == 2


# ---------------------------------------------------------------------------------------------
# Both test GT variants (prepare-kitti --annotated keeps raw lidar in test/, improved GT in
# test-annotated/; evaluate scores both, one captioned table per GT variant x protocol)


@pytest.fixture(scope="module")
def both_gt_data(tmp_path_factory) -> Path:
    """The real sample prepared with both test GTs: 3 test frames with raw lidar, of which the 2
    of drive 0001 frame 5 have improved GT (drive 0009 frame 0 is one of the 45 without)."""
    from mde.cli import main

    tmp = tmp_path_factory.mktemp("both-gt")
    (tmp / "train.txt").write_text("2011_09_26/2011_09_26_drive_0009_sync 1 l\n")
    (tmp / "test.txt").write_text(f"{KEY_L}\n{KEY_NULL}\n{KEY_R}\n")
    out = tmp / "data"
    code = main(["prepare-kitti", "--raw", str(sample("kitti_raw_sample")), "--annotated",
                 str(sample("kitti_depth_annotated_sample", "data_depth_annotated")),
                 "--train-split", str(tmp / "train.txt"), "--test-split", str(tmp / "test.txt"),
                 "--out", str(out), "--labeled-ratio", "1:0", "--no-val", "--no-progress",
                 "--train-gt", "raw", "--allow-overlap", "--workers", "2"])
    assert code == 0
    return out


def test_evaluate_reports_both_test_gt_variants_with_captions(both_gt_data, tmp_path, capsys):
    from mde.cli import main
    from mde.scoring.testset import gt_variant_splits, iter_test_rows
    from mde.scoring.score import score_frames

    infos = gt_variant_splits(both_gt_data)
    assert [(i.split_dir.name, i.depth_source, i.rows) for i in infos] == [
        ("test-annotated", "annotated", 2), ("test", "velo_x", 3)]
    assert infos[0].missing_gt_keys == (KEY_NULL,)
    raw_gt = {r["key"]: r["depth"] for r in iter_test_rows(both_gt_data, "test", with_images=False)}
    ann_gt = {r["key"]: r["depth"] for r in iter_test_rows(both_gt_data, "test-annotated", with_images=False)}
    assert set(ann_gt) < set(raw_gt)
    np.testing.assert_array_equal(ann_gt[KEY_L], real_gt("image_02").astype(np.float32))
    rng = np.random.default_rng(3)
    preds = {k: rng.uniform(2, 60, (256, 512)) for k in raw_gt}
    np.savez(tmp_path / "p.npz", **preds)
    code = main(["evaluate", "--predictions", str(tmp_path / "p.npz"), "--name", "M",
                 "--data", str(both_gt_data), "--protocol", "garg", "--protocol", "eigen",
                 "--json", str(tmp_path / "r.json"), "--csv", str(tmp_path / "r.csv")])
    assert code == 0
    out = capsys.readouterr().out
    captions = [line for line in out.splitlines() if line.startswith("**protocol")]
    assert len(captions) == 4
    ann_desc = "GT `annotated` (improved/annotated GT (KITTI depth completion)) in `test-annotated`"
    raw_desc = "GT `velo_x` (raw LiDAR, depth = x_velo (monodepth2 eigen export)) in `test`"
    for cap, (prot, gt, n) in zip(captions, [("garg", ann_desc, 2), ("eigen", ann_desc, 2),
                                             ("garg", raw_desc, 3), ("eigen", raw_desc, 3)]):
        assert cap.startswith(f"**protocol `{prot}` (") and gt in cap and f" {n} images " in cap, cap
    assert "M [test-annotated, GT annotated]: 1 frame(s) without GT excluded" in out
    doc = json.loads((tmp_path / "r.json").read_text())
    assert [(t["gt_variant"], t["split"], t["protocol"]) for t in doc["tables"]] == [
        ("annotated", "test-annotated", "garg"), ("annotated", "test-annotated", "eigen"),
        ("velo_x", "test", "garg"), ("velo_x", "test", "eigen")]
    res = {r["split"]: r for r in doc["results"]}
    assert res["test-annotated"]["excluded_null"] == [KEY_NULL] and res["test-annotated"]["n_rows"] == 3
    assert res["test"]["excluded_null"] == [] and res["test"]["n_rows"] == 3
    # each table is scored against its own GT
    for t in doc["tables"]:
        gts = ann_gt if t["gt_variant"] == "annotated" else raw_gt
        want = score_frames([(k, preds[k], g) for k, g in gts.items()], protocols=t["protocol"])[t["protocol"]]
        assert_metrics_close(t["rows"][0]["metrics"], want.metrics, 1e-12)
    csv_rows = (tmp_path / "r.csv").read_text().splitlines()
    assert csv_rows[0].split(",")[8] == "split" and csv_rows[1].split(",")[8] == "test-annotated"
    # --gt picks one variant
    for gt, want in (("raw", ["velo_x"]), ("annotated", ["annotated"])):
        assert main(["evaluate", "--predictions", str(tmp_path / "p.npz"), "--data", str(both_gt_data),
                     "--gt", gt, "--json", str(tmp_path / f"{gt}.json"), "--quiet"]) == 0
        assert [t["gt_variant"] for t in json.loads((tmp_path / f"{gt}.json").read_text())["tables"]] == want
    capsys.readouterr()


def test_single_gt_dataset_still_evaluates(real_shard, tmp_path, capsys):
    """A dataset prepared before both GTs were kept has test/ only: one variant, as before; asking
    for the other is a clear error."""
    from mde.cli import main
    from mde.scoring.testset import gt_variant_splits

    assert [i.split_dir.name for i in gt_variant_splits(real_shard)] == ["test"]
    np.savez(tmp_path / "p.npz", **{KEY_L: real_gt("image_02"), KEY_R: real_gt("image_03")})
    assert main(["evaluate", "--predictions", str(tmp_path / "p.npz"), "--data", str(real_shard),
                 "--json", str(tmp_path / "r.json"), "--quiet"]) == 0
    tables = json.loads((tmp_path / "r.json").read_text())["tables"]
    assert [(t["gt_variant"], t["split"]) for t in tables] == [("annotated", "test")]
    assert main(["evaluate", "--predictions", str(tmp_path / "p.npz"), "--data", str(real_shard),
                 "--gt", "raw", "--quiet"]) == 2
    assert "no raw GT for split 'test'" in capsys.readouterr().err


@pytest.mark.parametrize("source,desc", [
    ("velo_x", "raw LiDAR, depth = x_velo (monodepth2 eigen export)"),
    ("velodyne_velo_x", "raw LiDAR, depth = x_velo (monodepth2 eigen export)"),
    ("camera_z", "raw LiDAR, depth = camera z"),
    ("annotated", "improved/annotated GT (KITTI depth completion)"),
])
def test_caption_describes_the_gt_prepare_writes(source, desc):
    from mde.scoring.testset import gt_kind
    from mde.scoring.score import score_frames
    from mde.eval.tables import MetricsTable

    gt = np.full((375, 1242), 10.0)
    pr = score_frames([("k", gt, gt)], protocols="garg", gt_variant=source)["garg"]
    t = MetricsTable(protocol="garg", crop=pr.crop, gt_variant=source, averaging="macro",
                     min_depth=1e-3, cap=80.0, median_scaling=False, flip=False, split="test")
    assert f"GT `{source}` ({desc}) in `test`" in t.caption()
    assert gt_kind(source) == ("annotated" if source == "annotated" else "raw")


# ---------------------------------------------------------------------------------------------
# Stereo 2015


def test_stereo2015_scoring_on_sample(tmp_path):
    need("torch")
    from mde.eval.stereo2015 import (disparity_to_depth, evaluate_stereo2015,
                                     read_stereo_calibration)
    from mde.eval.predictions import open_predictions

    root = sample("kitti_stereo2015_sample")
    disp = read_png(root / "training" / "disp_occ_0" / "000046_10.png").astype(np.float64) / 256
    f, b = 721.5377, 0.54
    gt = np.where(disp > 0, f * b / np.where(disp > 0, disp, 1), 0.0)
    np.testing.assert_allclose(disparity_to_depth(disp, f, b), gt, rtol=1e-12)
    # perfect: the GT itself
    np.savez(tmp_path / "gt.npz", **{"000046_10": gt})
    res = evaluate_stereo2015(open_predictions(tmp_path / "gt.npz"), root, focal=f, baseline=b)
    pr = res.protocols["none"]
    assert pr.n_images == 1 and pr.metrics["abs_rel"] == 0 and pr.metrics["a1"] == 1
    assert pr.n_pixels == int(((gt > 1e-3) & (gt < 80)).sum())
    # random prediction vs the reference, with and without a crop
    pred = np.random.default_rng(0).uniform(1, 80, (256, 512))
    np.savez(tmp_path / "p.npz", **{"000046_10": pred})
    res = evaluate_stereo2015(open_predictions(tmp_path / "p.npz"), root / "training", focal=f,
                              baseline=b, protocols=["none", "garg"])
    full = torch_resize(pred, gt.shape)
    assert_metrics_close(res.protocols["none"].metrics, ref_metrics(full, gt, (0, 375, 0, 1242)))
    assert_metrics_close(res.protocols["garg"].metrics, ref_metrics(full, gt, REF_BOX_375["garg"]))
    # no calibration ships with the sample: focal/baseline are required
    with pytest.raises(InputError, match="--focal"):
        evaluate_stereo2015(open_predictions(tmp_path / "p.npz"), root)
    # a calib_cam_to_cam file gives f and B (the raw sample's: B ~ 0.532 m)
    calib = sample("kitti_raw_sample", "2011_09_26", "calib_cam_to_cam.txt")
    fc, bc = read_stereo_calibration(calib)
    assert fc == pytest.approx(721.5377) and bc == pytest.approx(0.5327, abs=1e-3)
    res_c = evaluate_stereo2015(open_predictions(tmp_path / "p.npz"), root, calib=calib)
    gt_c = np.where(disp > 0, fc * bc / np.where(disp > 0, disp, 1), 0.0)
    assert_metrics_close(res_c.protocols["none"].metrics, ref_metrics(full, gt_c, (0, 375, 0, 1242)))


# ---------------------------------------------------------------------------------------------
# Predictor, checkpoints, predict, CLI


def _stand_in_module():
    torch = need("torch")
    nn = torch.nn

    class StandIn(nn.Module):
        """Tiny depth net: N×3×H×W → N×1×H×W in (0.5, 80), not mirror-symmetric."""

        def __init__(self, channels: int = 4) -> None:
            super().__init__()
            self.conv = nn.Conv2d(3, channels, 3, padding=1)
            self.bn = nn.BatchNorm2d(channels)
            self.head = nn.Conv2d(channels, 1, 3, padding=1)

        def forward(self, x):
            w = x.shape[-1]
            ramp = torch.linspace(-1, 1, w, device=x.device).view(1, 1, 1, w)
            y = self.head(torch.relu(self.bn(self.conv(x)))) + 2 * ramp
            return 0.5 + 79.5 * torch.sigmoid(y)

    return StandIn


def make_stand_in_checkpoint(path: Path, generation: int, name=None, input_size=(64, 128)) -> Path:
    torch = need("torch")
    torch.manual_seed(generation)
    model = _stand_in_module()(4)
    ckpt = {"model_config": {"stand_in": True, "channels": 4}, "model": model.state_dict(),
            "input_size": list(input_size), "generation": generation}
    if name:
        ckpt["name"] = name
    from mde.format.checkpoint import save_atomic

    save_atomic(ckpt, path)
    return path


@pytest.fixture
def stand_in_factory(monkeypatch):
    """Route checkpoints with a stand-in config to the stand-in module (others to mde.model)."""
    import mde.predictor as predictor

    cls = _stand_in_module()
    original = predictor._create_model

    def factory(cfg):
        if cfg.get("stand_in"):
            return cls(cfg["channels"])
        return original(cfg)

    monkeypatch.setattr(predictor, "_create_model", factory)
    return factory


def test_predictor_resizes_normalises_and_flips(stand_in_factory, tmp_path):
    torch = need("torch")
    import torch.nn.functional as F

    from mde.predictor import load_predictor

    ck = make_stand_in_checkpoint(tmp_path / "t.safetensors", 0)
    pred = load_predictor(ck)
    assert pred.name == "Teacher" and pred.train_data == "GT" and pred.input_size == (64, 128)
    rgb = np.random.default_rng(0).integers(0, 256, (75, 250, 3), dtype=np.uint8)
    # reference pipeline, written out by hand
    model = _stand_in_module()(4)
    from mde.format.checkpoint import load as load_checkpoint

    model.load_state_dict(load_checkpoint(ck)["model"])
    model.eval()
    x = torch.tensor(rgb).permute(2, 0, 1)[None].float() / 255
    x = F.interpolate(x, size=(64, 128), mode="bilinear", align_corners=False, antialias=True)
    x = (x - torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)) / torch.tensor(
        [0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        want = model(x)[0, 0].numpy()
        want_flip = 0.5 * (want + model(torch.flip(x, [3]))[0, 0].flip(-1).numpy())
    got = pred.predict(rgb)
    assert got.shape == (64, 128) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(pred.predict(rgb, flip=True), want_flip, rtol=1e-5, atol=1e-5)
    assert np.abs(want_flip - want).max() > 1e-3  # the flip path actually differs
    assert not pred.model.training


def test_cli_evaluate_checkpoints_side_by_side(stand_in_factory, real_shard, tmp_path, capsys):
    from mde.eval.cli import add_evaluate_arguments, run_evaluate

    t = make_stand_in_checkpoint(tmp_path / "teacher.safetensors", 0)
    s = make_stand_in_checkpoint(tmp_path / "student.safetensors", 1)
    parser = add_evaluate_arguments(argparse.ArgumentParser())
    args = parser.parse_args([
        "--checkpoint", str(t), "--checkpoint", str(s), "--data", str(real_shard),
        "--protocol", "garg", "--protocol", "eigen", "--micro", "--json", str(tmp_path / "r.json"),
        "--csv", str(tmp_path / "r.csv"), "--markdown", str(tmp_path / "r.md"),
        "--plot-metrics", str(tmp_path / "m.png"),
    ])
    assert run_evaluate(args) == 0
    out = capsys.readouterr().out
    assert "| model | train data | AbsRel | SqRel | RMSE | RMSElog | δ1 | δ2 | δ3 |" in out
    assert "| Teacher | GT |" in out and "| Student-1 | unl. + GT |" in out
    assert "protocol `garg`" in out and "GT `annotated`" in out and "2 images" in out
    assert "median scaling off" in out and "< 80 m" in out and "flip off" in out
    doc = json.loads((tmp_path / "r.json").read_text())
    assert [(t["protocol"], t["averaging"]) for t in doc["tables"]] == [
        ("garg", "macro"), ("garg", "micro"), ("eigen", "macro"), ("eigen", "micro")]
    assert [r["model"] for r in doc["tables"][0]["rows"]] == ["Teacher", "Student-1"]
    assert doc["results"][0]["excluded_null"] == [KEY_NULL]
    assert doc["results"][0]["checkpoint_sha256"]
    csv_lines = (tmp_path / "r.csv").read_text().splitlines()
    assert csv_lines[0].startswith("protocol,gt_variant,averaging,n_images")
    assert len(csv_lines) == 1 + 4 * 2
    assert (tmp_path / "r.md").read_text().count("| Teacher |") == 4
    assert read_png(tmp_path / "m.png").ndim == 3
    # the figures equal the reference on the predictor's own outputs
    from mde.predictor import load_predictor

    p = load_predictor(t)
    per = [ref_metrics(torch_resize(p.predict(real_rgb(side)), (375, 1242)), real_gt(side),
                       REF_BOX_375["garg"]) for side in ("image_02", "image_03")]
    got = doc["tables"][0]["rows"][0]["metrics"]
    assert_metrics_close(got, {m: np.mean([x[m] for x in per]) for m in per[0]}, 1e-6)


def test_cli_exit_codes_and_messages(tmp_path, real_shard, capsys):
    need("torch")
    from mde.cli import main
    from mde.eval.cli import add_evaluate_arguments, run_evaluate

    parser = add_evaluate_arguments(argparse.ArgumentParser())
    bad = tmp_path / "broken.pt"
    bad.write_bytes(b"not a checkpoint")
    cases = [
        (["--checkpoint", str(bad), "--data", str(real_shard)], "broken.pt"),
        (["--checkpoint", str(tmp_path / "missing.pt"), "--data", str(real_shard)], "missing.pt"),
        (["--predictions", str(tmp_path / "none.npz"), "--data", str(real_shard)], "none.npz"),
        (["--predictions", str(bad), "--data", str(tmp_path / "nodata")], "broken.pt"),
        (["--data", str(real_shard)], "--checkpoint"),
    ]
    np.savez(tmp_path / "ok.npz", **{KEY_L: np.ones((4, 4)), KEY_R: np.ones((4, 4))})
    cases.append((["--predictions", str(tmp_path / "ok.npz"), "--data", str(tmp_path / "nodata")],
                  "nodata"))
    for argv, needle in cases:
        # run_evaluate raises the error; `mde evaluate` prints it and exits 2 (bad input), or 3
        # when an input (the prepared data, a checkpoint, a predictions file) is missing
        # altogether (as train and pseudo-label do)
        missing = needle in ("nodata", "missing.pt", "none.npz")  # a missing input file: exit 3
        with pytest.raises(MissingInputError if missing else InputError, match=re.escape(needle)):
            run_evaluate(parser.parse_args(argv))
        assert main(["evaluate", *argv]) == (3 if missing else 2), argv
        err = capsys.readouterr().err
        assert "mde evaluate: error:" in err and needle in err, (argv, err)
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(["--protocol", "nope"])
    assert exc.value.code == 2


def test_predict_writes_viewable_pngs(stand_in_factory, tmp_path):
    from PIL import Image

    from mde.eval.cli import add_predict_arguments, run_predict
    from mde.eval.predictions import key_to_filename

    image = sample(RAW, "image_02", "data", "0000000005.png")
    stereo = sample("kitti_stereo2015_sample", "training", "image_2", "000046_10.png")
    gt_root = sample("kitti_depth_annotated_sample", "data_depth_annotated")
    t = make_stand_in_checkpoint(tmp_path / "teacher.safetensors", 0)
    s = make_stand_in_checkpoint(tmp_path / "student.safetensors", 1)
    parser = add_predict_arguments(argparse.ArgumentParser())
    out = tmp_path / "out"
    args = parser.parse_args([str(image), "--checkpoint", str(t), "--out", str(out),
                              "--gt-root", str(gt_root), "--error-map"])
    assert run_predict(args) == 0
    stem = key_to_filename(KEY_L)
    comp = out / stem
    with Image.open(comp) as im:
        assert im.mode == "RGB" and im.size == (4 * 1242, 375)  # input | pred | GT | error
        arr = np.asarray(im)
    np.testing.assert_array_equal(arr[:, :1242], real_rgb("image_02"))
    err_panel = arr[:, 3 * 1242:]
    assert (err_panel.sum(-1) > 0).mean() > 0.15  # error drawn at (dilated) GT pixels only
    assert (err_panel.sum(-1) == 0).mean() > 0.3
    with Image.open(out / "depth16" / stem) as im:
        assert im.mode == "I;16" and im.size == (1242, 375)
        d = np.asarray(im).astype(np.float64) / 256
    assert 0.5 <= d.min() and d.max() <= 80.0
    Image.open(comp).save("/tmp/mde_predict_example.png")
    # two generations: one folder each + grid (rows = checkpoints); the stereo image has no
    # annotated GT under --gt-root, so it gets no GT/error panels (with a warning)
    args = parser.parse_args([str(image), str(stereo), "--checkpoint", str(t), "--checkpoint",
                              str(s), "--out", str(out / "gens"), "--gt-root", str(gt_root),
                              "--error-map", "--error-kind", "abs"])
    with pytest.warns(UserWarning, match="000046_10.png: no GT"):
        assert run_predict(args) == 0
    for sub in ("Teacher", "Student-1"):
        with Image.open(out / "gens" / sub / stem) as im:
            assert im.size == (4 * 1242, 375)
        with Image.open(out / "gens" / sub / "000046_10.png") as im:
            assert im.size == (2 * 1242, 375)
    with Image.open(out / "gens" / "grid.png") as im:
        gw, gh = im.size
        assert gw > gh > 100  # 2 columns, 4 rows (input, GT, Teacher, Student-1)
    # the raw PNG folder predict wrote is accepted by --predictions
    from mde.eval.predictions import open_predictions

    store = open_predictions(out / "depth16")
    assert KEY_L in store and store.get(KEY_L).shape == (375, 1242)


def test_predict_with_disparity_gt(stand_in_factory, tmp_path):
    from PIL import Image

    from mde.eval.predict import predict

    stereo = sample("kitti_stereo2015_sample", "training", "image_2", "000046_10.png")
    disp = sample("kitti_stereo2015_sample", "training", "disp_occ_0", "000046_10.png")
    t = make_stand_in_checkpoint(tmp_path / "t.safetensors", 0)
    outs = predict(t, [stereo], tmp_path / "o", error_map=True, gt=[disp],
                   gt_disparity=(721.5377, 0.54))
    assert outs[0].error_map and outs[0].size == (375, 1242)
    with Image.open(outs[0].composite) as im:
        assert im.size == (4 * 1242, 375)


def test_predict_and_evaluate_with_real_model(real_shard, tmp_path):
    torch = need("torch")
    model_mod = need("mde.model")
    from PIL import Image

    from mde.eval.evaluate import evaluate
    from mde.eval.predict import predict
    from mde.predictor import load_predictor
    from mde.format.checkpoint import save_atomic

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # WASP rate warnings at this tiny input size
        torch.manual_seed(0)
        cfg = model_mod.ModelConfig(name="effnet-b0-wasp").to_dict()
        model = model_mod.create_from_config(cfg)
        ck = tmp_path / "b0.safetensors"
        save_atomic({"model_config": cfg, "model": model.state_dict(), "input_size": [64, 128],
                     "name": "B0-test", "generation": 0}, ck)
        pred = load_predictor(ck)
        image = sample(RAW, "image_02", "data", "0000000005.png")
        outs = predict(pred, [image], tmp_path / "o")
        res = evaluate(pred, real_shard, protocols=["garg"])
    with Image.open(outs[0].composite) as im:
        assert im.size == (2 * 1242, 375)
    m = res.protocols["garg"].metrics
    assert res.model == "B0-test" and res.protocols["garg"].n_images == 2
    assert all(np.isfinite(v) for v in m.values()) and 0 <= m["a1"] <= 1


# ---------------------------------------------------------------------------------------------
# Keys, tables, plots


def test_key_filename_helpers():
    from mde.eval.predictions import key_to_filename, key_to_stem, stem_to_key

    key = "2011_09_26/2011_09_26_drive_0009_sync 0000000016 l"
    assert key_to_filename(key) == "2011_09_26__2011_09_26_drive_0009_sync_0000000016_l.png"
    assert stem_to_key(key_to_stem(key)) == key


def test_markdown_table_layout_matches_thesis_table_4_12():
    from mde.scoring.score import score_frames
    from mde.eval.tables import MetricsTable, TableRow, format_markdown

    gt = np.full((375, 1242), 10.0)
    pr = score_frames([("k", gt * 1.1, gt)], protocols="garg", gt_variant="annotated")["garg"]
    t = MetricsTable(protocol="garg", crop=pr.crop, gt_variant="annotated", averaging="macro",
                     min_depth=1e-3, cap=80.0, median_scaling=False, flip=False,
                     rows=[TableRow("Student-1 w/ Noisy-Teacher", "unl. + GT", 1, pr.metrics)])
    md = format_markdown([t]).splitlines()
    assert md[2] == "| model | train data | AbsRel | SqRel | RMSE | RMSElog | δ1 | δ2 | δ3 |"
    assert md[4] == "| Student-1 w/ Noisy-Teacher | unl. + GT | 0.100 | 0.100 | 1.000 | 0.095 | 1.000 | 1.000 | 1.000 |"
    assert "1 image ·" in md[0] and "< 80 m" in md[0] and "median scaling off" in md[0]


def test_plots_write_pngs(tmp_path):
    need("matplotlib")
    from mde.eval.plots import load_training_history, plot_metrics_per_generation, plot_training_curves

    hist = {"Teacher": [1.0, 0.8, 0.7], "Student-1": {"epoch": [0, 1, 2], "loss": [0.9, 0.6, 0.5]}}
    p = plot_training_curves(hist, tmp_path / "a.png")
    assert read_png(p).shape[2] in (3, 4)
    run = tmp_path / "run"
    for g, name in ((0, "gen0"), (1, "gen1")):
        (run / name).mkdir(parents=True)
        lines = [json.dumps({"generation": g, "epoch": e, "loss": 1.0 / (e + 1 + g)}) for e in range(4)]
        lines.append(json.dumps({"generation": g, "epoch": 3, "val_abs_rel": 0.2}))  # ignored
        (run / name / "history.jsonl").write_text("\n".join(lines))
    curves = load_training_history(run)
    assert list(curves) == ["Teacher", "Student-1"] and curves["Student-1"][1][0] == 0.5
    plot_training_curves(run, tmp_path / "b.png")
    table = {"caption": "test", "rows": [
        {"model": n, "metrics": {m: v for m in metrics.TABLE_METRICS}}
        for n, v in (("Teacher", 0.3), ("Student-1", 0.2), ("Student-2", 0.1))]}
    assert read_png(plot_metrics_per_generation(table, tmp_path / "c.png")).ndim == 3
    with pytest.raises(InputError, match="history"):
        load_training_history(tmp_path / "empty_run_does_not_exist")
