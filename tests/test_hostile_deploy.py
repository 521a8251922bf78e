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
