"""Regression tests for the defects the hostile campaign's deployment classes found
(prepare-folder, export, predict --folder / video / .onnx; tools/hostile_cases.py, docs/hostile.md)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from mde.cli import main
from mde.errors import EXIT_BAD_INPUT, EXIT_MISSING_INPUT

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
hostile_cases = pytest.importorskip("hostile_cases")


def _prepare(root: Path, out: Path) -> int:
    return main(["prepare-folder", "--root", str(root), "--out", str(out), "--image-size", "8x16", "--no-progress",
                 "--test-sequences", "seq_c", "--labeled-sequences", "seq_a,seq_b"])


def test_a_frame_name_that_is_not_utf8_is_refused_not_a_traceback(tmp_path, capsys):
    """Undecodable bytes in a file name reach Python as surrogates, which the UTF-8 key and
    lists/frames.tsv cannot hold: was a UnicodeEncodeError traceback after the shards."""
    root = hostile_cases.folder_world(tmp_path / "root")
    os.rename(root / "seq_b" / "image" / "0001.png", os.fsencode(root / "seq_b" / "image") + b"/\xff\xfe.png")
    assert _prepare(root, tmp_path / "out") == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "must be valid UTF-8" in err and "seq_b" in err and "Traceback" not in err
    assert not list((tmp_path / "out").rglob("*.arrow"))


def test_a_root_that_is_a_file_is_bad_input_and_a_missing_one_missing(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    assert _prepare(tmp_path / "file", tmp_path / "out") == EXIT_BAD_INPUT  # was 3, "missing"
    assert _prepare(tmp_path / "absent", tmp_path / "out") == EXIT_MISSING_INPUT
    err = capsys.readouterr().err
    assert "file: not a directory" in err and "absent: not a directory" in err and "Traceback" not in err


def _checkpoint(tmp_path: Path) -> Path:
    """An untrained b0 at 32x64, as the campaign's fixture makes it."""
    torch = pytest.importorskip("torch")
    from mde.model import ModelConfig, create_from_config
    from mde.format.checkpoint import save_atomic

    torch.manual_seed(0)
    cfg = ModelConfig(name="effnet-b0-wasp").to_dict()
    ck = tmp_path / "b0.safetensors"
    save_atomic({"model_config": cfg, "model": create_from_config(cfg).state_dict(), "input_size": [32, 64]}, ck)
    return ck


def test_a_video_whose_stream_has_no_decoder_is_bad_input(tmp_path, capsys):
    """Flipped bytes in an mp4's header leave PyAV a video stream without a codec context:
    was an AttributeError traceback ('NoneType' object has no attribute 'width')."""
    pytest.importorskip("av")
    from mde.errors import InputError
    from mde.eval.frames import video_frames

    good = hostile_cases._mp4(tmp_path / "full.mp4", frames=6)
    bad = tmp_path / "v.mp4"
    bad.write_bytes(hostile_cases.flipped(good.read_bytes()))
    try:
        n = sum(1 for _ in video_frames(bad))
    except InputError as e:
        assert str(bad) in str(e)
    else:  # this FFmpeg build may read past the damage; then it is frames, not a crash
        assert n >= 0
    rc = main(["predict", "--checkpoint", str(_checkpoint(tmp_path)), "--out", str(tmp_path / "o"), "--no-progress",
               str(bad)])
    err = capsys.readouterr().err
    assert rc in (0, EXIT_BAD_INPUT) and "Traceback" not in err, err


def test_an_onnx_graph_whose_output_is_not_one_channel_is_refused(tmp_path, capsys):
    """Its metadata promises N×1×H×W; a graph returning 3 channels had its channel 0 written
    as depth (exit 0)."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    import numpy as np

    from mde import _native

    image = tmp_path / "im.png"
    _native.write_png(image, np.zeros((32, 64, 3), np.uint8))
    argv = ["predict", "--out", str(tmp_path / "o"), "--no-progress", str(image), "--checkpoint"]
    assert main([*argv, str(hostile_cases.tiny_onnx(tmp_path / "ok.onnx"))]) == 0
    assert main([*argv, str(hostile_cases.tiny_onnx(tmp_path / "m.onnx", out_channels=3))]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "m.onnx: the graph's output 'depth' is [1, 3, 32, 64]" in err and "Traceback" not in err
