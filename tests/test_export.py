"""`mde export` (checkpoint → ONNX, checked against torch) and what `mde predict` gained with it:
folders, videos, exported models, point clouds. Tiny untrained B0 models at 64×128."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
av = pytest.importorskip("av")
torch = pytest.importorskip("torch")

from mde import __version__, _native  # noqa: E402
from mde.cli import main  # noqa: E402
from mde.errors import EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_MISSING_INPUT, EXIT_OK  # noqa: E402

SIZE = (64, 128)


def _checkpoint(path: Path, name: str):
    """Save an untrained ``name`` at 64×128 as a checkpoint; returns the path and the (eval) network."""
    from mde.model import create
    from mde.format.checkpoint import save_atomic

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # WASP rate warnings at this tiny input size
        torch.manual_seed(0)
        model = create(name)
    save_atomic({"model_config": model.config.to_dict(), "model": model.state_dict(), "input_size": list(SIZE),
                 "generation": 0}, path)
    return path, model.eval()


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("export")


@pytest.fixture(scope="module")
def depth_model(work):
    return _checkpoint(work / "b0.safetensors", "effnet-b0-wasp")


@pytest.fixture(scope="module")
def depth_ckpt(depth_model) -> Path:
    return depth_model[0]


@pytest.fixture(scope="module")
def depth_export(work, depth_ckpt) -> tuple[Path, str]:
    """The depth checkpoint exported with a free batch dimension, and what `mde export` printed."""
    import contextlib
    import io

    out, printed = work / "b0.onnx", io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["export", str(depth_ckpt), "--onnx", str(out), "--dynamic-batch"]) == EXIT_OK
    return out, printed.getvalue()


@pytest.fixture(scope="module")
def depth_onnx(depth_export) -> Path:
    return depth_export[0]


@pytest.fixture(scope="module")
def frames(work) -> Path:
    """Two PNGs and a JPEG of 75×150 (not the network's size: the resize is part of what is compared)."""
    from PIL import Image

    d = work / "frames"
    d.mkdir()
    rng = np.random.default_rng(1)
    base = rng.integers(0, 256, (75, 150, 3), dtype=np.uint8)
    for i, name in enumerate(["b.png", "a.png"]):
        _native.write_png(d / name, np.roll(base, 7 * i, axis=1))
    Image.fromarray(base[::-1].copy()).save(d / "c.jpg", quality=95)
    (d / "notes.txt").write_text("not an image")
    return d


def _max_rel(got: np.ndarray, want: np.ndarray) -> float:
    return float(np.max(np.abs(got - want) / np.maximum(np.abs(want), 1e-6)))


def test_depth_export_agrees_with_torch_and_carries_its_preprocessing(depth_model, depth_export):
    from mde.predictor import IMAGENET_MEAN, IMAGENET_STD
    from mde.format.atomic import sha256_file

    depth_ckpt, net = depth_model
    depth_onnx, out = depth_export
    assert "max relative difference" in out and "64x128" in out
    assert not [p for p in depth_onnx.parent.iterdir() if p.name.endswith(".tmp")]
    meta = {p.key: p.value for p in onnx.load(str(depth_onnx)).metadata_props}
    assert meta["mde.format"] == "mde-onnx" and meta["mde.kind"] == "depth"
    assert meta["mde.input_size"] == "64x128" and meta["mde.output_unit"] == "metres"
    assert json.loads(meta["mde.mean"]) == list(IMAGENET_MEAN) and json.loads(meta["mde.std"]) == list(IMAGENET_STD)
    assert meta["mde.checkpoint_sha256"] == sha256_file(depth_ckpt) and meta["mde.version"] == __version__
    assert meta["mde.model"] == "effnet-b0-wasp" and meta["mde.dynamic_batch"] == "true"
    # an independent check: a batch of 2 through onnxruntime vs the checkpoint's network in torch
    x = torch.randn(2, 3, *SIZE, generator=torch.Generator().manual_seed(42))
    with torch.inference_mode():
        want = net(x).numpy()
    got = ort.InferenceSession(str(depth_onnx)).run(["depth"], {"image": x.numpy()})[0]
    assert got.shape == (2, 1, *SIZE) and _max_rel(got, want) < 1e-3


def test_disparity_export_at_another_size(work, capsys):
    from mde.model.stereo import left_disparity

    ckpt, net = _checkpoint(work / "stereo.safetensors", "monodepth-effnet-b0")
    out = work / "stereo.onnx"
    assert main(["export", str(ckpt), "--onnx", str(out), "--size", "64x96", "--json"]) == EXIT_OK
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["kind"] == "disparity" and report["input_size"] == [64, 96] and report["max_rel_diff"] < 1e-3
    meta = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert meta["mde.output_name"] == "disparity" and meta["mde.output_unit"] == "fraction of the input width"
    assert "mde.max_depth" not in meta and meta["mde.dynamic_batch"] == "false"
    session = ort.InferenceSession(str(out))
    assert session.get_inputs()[0].shape == [1, 3, 64, 96]
    x = torch.randn(1, 3, 64, 96, generator=torch.Generator().manual_seed(7))
    with torch.inference_mode():
        want = left_disparity(net(x)).numpy()
    assert _max_rel(session.run(["disparity"], {"image": x.numpy()})[0], want) < 1e-3


def test_onnx_preprocessing_matches_the_checkpoint_predictor(depth_ckpt, depth_onnx, frames):
    from mde.deploy.onnx_predictor import load_onnx_predictor
    from mde.deploy.preprocess import prepare_batch
    from mde.eval.predict import load_rgb
    from mde.predictor import IMAGENET_MEAN, IMAGENET_STD, load_predictor

    pred = load_predictor(depth_ckpt)
    rgb = load_rgb(frames / "a.png")
    with torch.inference_mode():
        want = pred._prepare([rgb]).numpy()
    got = prepare_batch([rgb], SIZE, IMAGENET_MEAN, IMAGENET_STD)
    assert got.shape == want.shape == (1, 3, *SIZE) and np.abs(got - want).max() < 1e-5
    onnx_pred = load_onnx_predictor(depth_onnx)
    assert onnx_pred.input_size == SIZE and onnx_pred.kind == "depth"
    assert _max_rel(onnx_pred.predict(rgb), pred.predict(rgb)) < 1e-4


def _depth16(out: Path) -> dict[str, np.ndarray]:
    return {p.stem: _native.read_depth_png(p) for p in sorted((out / "depth16").glob("*.png"))}


def test_predict_a_folder_with_a_checkpoint_and_with_its_onnx_export(depth_ckpt, depth_onnx, frames, work, capsys):
    a, b = work / "pred-ckpt", work / "pred-onnx"
    assert main(["predict", "--checkpoint", str(depth_ckpt), "--folder", str(frames), "--out", str(a),
                 "--no-progress"]) == EXIT_OK
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    assert summary.startswith("predicted 3 frame(s) with 1 model(s)") and "frames/s" in summary
    assert main(["predict", "--model", str(depth_onnx), "--folder", str(frames), "--out", str(b)]) == EXIT_OK
    da, db = _depth16(a), _depth16(b)
    assert sorted(da) == sorted(db) == ["a", "b", "c"]
    assert {p.stem for p in a.glob("*.png")} == {"a", "b", "c"}  # the colourised previews
    for stem in da:
        assert da[stem].shape == (75, 150) and da[stem].min() > 0
        # Both pipelines are float32 throughout and differ by ~1e-6 relative (ulp-level resize and
        # convolution rounding), i.e. < 1e-4 m at the 80 m cap, far below the PNG's 1/256 m step: a pixel
        # can only differ where its value sits on a rounding boundary, and then by one count.
        diff = np.abs(da[stem].astype(np.int32) - db[stem].astype(np.int32))
        assert diff.max() <= 1, (stem, diff.max())
        assert (diff > 0).mean() < 0.01


def _write_video(path: Path, n: int = 5, size: tuple[int, int] = (48, 80)) -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 256, (*size, 3), dtype=np.uint8) for _ in range(n)]
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.height, stream.width = size
        stream.pix_fmt = "yuv420p"
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return frames


def test_predict_a_video_every_second_frame(depth_onnx, work, capsys):
    video = work / "clip.mp4"
    _write_video(video)
    out = work / "pred-video"
    assert main(["predict", "--checkpoint", str(depth_onnx), str(video), "--every", "2", "--out", str(out),
                 "--no-progress"]) == EXIT_OK
    assert "predicted 3 frame(s)" in capsys.readouterr().out
    d16 = _depth16(out)
    assert sorted(d16) == ["clip_000000", "clip_000002", "clip_000004"]
    assert all(v.shape == (48, 80) for v in d16.values())
    # --grid draws image files side by side, not a video
    assert main(["predict", "--checkpoint", str(depth_onnx), str(video), "--grid", "--out", str(out)]) == EXIT_BAD_INPUT


def _read_ply(path: Path) -> tuple[list[str], np.ndarray]:
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    return header, np.frombuffer(data[end:], dtype)


def test_predict_writes_a_point_cloud_from_intrinsics(depth_onnx, frames, work):
    from mde.eval.predict import load_rgb

    fx, fy, cx, cy = 120.0, 110.0, 74.5, 37.0
    out = work / "pred-ply"
    image = frames / "a.png"
    assert main(["predict", "--checkpoint", str(depth_onnx), str(image), "--out", str(out), "--ply",
                 "--intrinsics", f"{fx},{fy},{cx},{cy}"]) == EXIT_OK
    header, verts = _read_ply(out / "ply" / "a.ply")
    d16 = _native.read_depth_png(out / "depth16" / "a.png")
    count = int(((d16 > 0) & (d16 < 65535)).sum())
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    assert f"element vertex {count}" in header and len(verts) == count == 75 * 150
    v, u = np.nonzero((d16 > 0) & (d16 < 65535))
    z = d16[v, u] / 256.0
    assert np.abs(verts["z"] - z).max() <= 0.5 / 256 + 1e-4  # the PNG rounds to 1/256 m
    assert np.allclose(verts["x"], (u - cx) * verts["z"] / fx, atol=1e-4)
    assert np.allclose(verts["y"], (v - cy) * verts["z"] / fy, atol=1e-4)
    rgb = load_rgb(image)
    assert (verts["r"] == rgb[v, u, 0]).all() and (verts["b"] == rgb[v, u, 2]).all()
    # the same intrinsics from a calib.json give the same cloud
    calib = work / "calib.json"
    calib.write_text(json.dumps({"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]}))
    out2 = work / "pred-ply2"
    assert main(["predict", "--checkpoint", str(depth_onnx), str(image), "--out", str(out2), "--ply",
                 "--intrinsics", str(calib)]) == EXIT_OK
    assert np.array_equal(_read_ply(out2 / "ply" / "a.ply")[1], verts)


def test_point_cloud_leaves_out_pixels_without_depth():
    from mde.eval.pointcloud import Intrinsics, points

    depth = np.full((4, 5), 10.0)
    depth[0, 0], depth[1, 1], depth[2, 2], depth[3, 3] = np.nan, 0.0, 300.0, 1e-4  # none, none, saturated, < 1/512
    verts = points(depth, np.zeros((4, 5, 3), np.uint8), Intrinsics(1.0, 1.0, 0.0, 0.0))
    assert len(verts) == 16 and np.all(verts["z"] == 10.0)


def test_export_errors(depth_ckpt, work, capsys, monkeypatch):
    cases = [
        (["export", str(work / "gone.safetensors"), "--onnx", str(work / "x.onnx")], EXIT_MISSING_INPUT,
         "gone.safetensors: checkpoint not found"),
        (["export", str(depth_ckpt), "--onnx", str(work / "x.onnx"), "--size", "100x100"], EXIT_BAD_INPUT,
         "multiples of 32"),
        (["export", str(depth_ckpt), "--onnx", str(work / "x.onnx"), "--size", "big"], EXIT_BAD_INPUT,
         "expected HxW"),
        (["export", str(depth_ckpt), "--onnx", str(work / "x.bin")], EXIT_BAD_INPUT, "must end in .onnx"),
    ]
    for argv, code, needle in cases:
        assert main(argv) == code, argv
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err, (argv, err)
    # a check that fails writes nothing and exits 1 with the figure
    import mde.deploy.export as export

    monkeypatch.setattr(export, "compare", lambda *a, **k: (0.5, 2.0))
    assert main(["export", str(depth_ckpt), "--onnx", str(work / "bad.onnx"), "--size", "32x32"]) == EXIT_INTERNAL
    assert "max relative difference 0.5 > tolerance 0.001" in capsys.readouterr().err
    assert not (work / "bad.onnx").exists() and not list(work.glob(".bad.onnx.*"))


def test_onnx_files_that_are_not_mde_exports_are_refused(frames, work, capsys):
    from onnx import TensorProto, helper

    plain = work / "plain.onnx"
    graph = helper.make_graph([helper.make_node("Identity", ["image"], ["depth"])], "g",
                              [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 64, 128])],
                              [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 3, 64, 128])])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(plain))
    junk = work / "junk.onnx"
    junk.write_bytes(b"\x08\x07garbage" * 10)
    image = str(frames / "a.png")
    for model, needle in [(plain, "not an mde export"), (junk, "not a readable ONNX model")]:
        assert main(["predict", "--checkpoint", str(model), image, "--out", str(work / "o")]) == EXIT_BAD_INPUT
        err = capsys.readouterr().err
        assert needle in err and str(model) in err and "Traceback" not in err
    assert main(["predict", "--checkpoint", str(work / "absent.onnx"), image, "--out", str(work / "o")]) \
        == EXIT_MISSING_INPUT


def test_predict_input_errors(depth_ckpt, frames, work, capsys):
    out = str(work / "o")
    calib = work / "bad-calib.json"
    calib.write_text(json.dumps({"K": [[1, 0, 0], [0, 1, 0]]}))
    empty = work / "empty"
    empty.mkdir()
    cases = [
        (["--ply", str(frames / "a.png")], EXIT_BAD_INPUT, "--ply needs --intrinsics"),
        (["--ply", "--intrinsics", str(calib), str(frames / "a.png")], EXIT_BAD_INPUT, '"K"'),
        (["--ply", "--intrinsics", "0,1,2,3", str(frames / "a.png")], EXIT_BAD_INPUT, "fx and fy must be > 0"),
        (["--intrinsics", "1,1,2,3", str(frames / "a.png")], EXIT_BAD_INPUT, "add --ply"),
        (["--folder", str(empty)], EXIT_BAD_INPUT, "no png/jpg/jpeg images"),
        (["--folder", str(work / "nowhere")], EXIT_MISSING_INPUT, "folder not found"),
        (["--folder", str(frames / "a.png")], EXIT_BAD_INPUT, "--folder needs a directory"),
        ([str(frames)], EXIT_BAD_INPUT, "is not a file (a folder of images goes to --folder DIR)"),
        ([str(work / "gone.mp4")], EXIT_MISSING_INPUT, "gone.mp4: video not found"),
        ([], EXIT_BAD_INPUT, "no input"),
    ]
    for extra, code, needle in cases:
        assert main(["predict", "--checkpoint", str(depth_ckpt), "--out", out, *extra]) == code, extra
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err, (extra, err)
    notvideo = work / "text.mp4"
    notvideo.write_text("not a video")
    assert main(["predict", "--checkpoint", str(depth_ckpt), "--out", out, str(notvideo)]) == EXIT_BAD_INPUT
    assert "cannot open video" in capsys.readouterr().err


@pytest.mark.parametrize("module,argv_kind,extra", [("onnx", "export", "export"),
                                                    ("onnxruntime", "onnx", "export"),
                                                    ("av", "video", "video")])
def test_a_missing_extra_is_exit_3_naming_it(module, argv_kind, extra, depth_ckpt, depth_onnx, work, capsys,
                                             monkeypatch):
    video = work / "missing-extra.mp4"
    video.write_bytes(b"")  # never opened: the import fails first
    argv = {"export": ["export", str(depth_ckpt), "--onnx", str(work / "y.onnx")],
            "onnx": ["predict", "--checkpoint", str(depth_onnx), str(video), "--out", str(work / "o")],
            "video": ["predict", "--checkpoint", str(depth_ckpt), str(video), "--out", str(work / "o")]}[argv_kind]
    monkeypatch.setitem(sys.modules, module, None)  # `import module` now raises ImportError
    assert main(argv) == EXIT_MISSING_INPUT
    err = capsys.readouterr().err
    assert f"pip install 'mde[{extra}]'" in err and "Traceback" not in err
