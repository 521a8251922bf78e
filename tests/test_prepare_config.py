"""prepare-kitti's config (mde.kitti.config): flags are sugar for ``prepare.*`` keys, ``--config``
and ``--set`` reach every key, ``--print-config`` shows them all, errors name the key, and the
defaults give the fingerprint options datasets were prepared with (so they keep resuming)."""

from __future__ import annotations

import json
import re

import pytest
import yaml

from mde.cli import build_parser, main
from mde.errors import EXIT_BAD_INPUT, ConfigError
from mde.kitti.cli import build_config
from mde.kitti.config import PrepareConfig

# The options of a dataset prepared with the defaults before the config was pydantic: its keys,
# their order and their values are the fingerprint a resume compares.
DEFAULT_OPTIONS = {
    "raw": "/r", "annotated": None, "train_split": "eigen-bts", "test_split": "eigen", "image_size": [256, 512],
    "labeled_ratio": "1:6", "seed": 0, "train_gt": "auto", "test_gt": "raw", "val": True, "labeled_drives": None,
    "val_drives": None, "sides": ["l", "r"], "compression": "zstd", "compression_level": None,
    "image_filter": "bilinear", "depth_resize": "nearest", "shard_rows": 512, "batch_rows": 1, "allow_overlap": False,
}


def _cfg(*argv: str) -> PrepareConfig:
    return build_config(build_parser().parse_args(["prepare-kitti", *argv]))


def test_defaults_keep_the_fingerprint():
    opts = _cfg("--raw", "/r", "--out", "/o").fingerprint_options()
    assert json.dumps(opts) == json.dumps(DEFAULT_OPTIONS)  # order included
    assert PrepareConfig(raw="/r", out="/o").fingerprint_options() == opts  # the API's defaults are the CLI's


def test_flags_are_sugar_for_keys(tmp_path):
    drives = tmp_path / "drives.txt"
    drives.write_text("# labeled\n2011_09_26/2011_09_26_drive_0001_sync\n")
    flags = _cfg("--raw", "/r", "--out", "/o", "--annotated", "/a", "--image-size", "native", "--cameras", "left",
                 "--subset", "0.5", "--seed", "3", "--no-val", "--compression", "lz4", "--shard-rows", "7",
                 "--allow-overlap", "--skip-missing", "--train-gt", "raw", "--labeled-ratio", "1:0",
                 "--labeled-drives", str(drives), "--workers", "3", "--no-progress")
    sets = [f"prepare.{k}={v}" for k, v in [
        ("raw", "/r"), ("out", "/o"), ("annotated", "/a"), ("image_size", "native"), ("sides", "[l]"),
        ("subset", "0.5"), ("seed", "3"), ("val", "false"), ("compression", "lz4"), ("shard_rows", "7"),
        ("allow_overlap", "true"), ("skip_missing", "true"), ("train_gt", "raw"), ("labeled_ratio", "'1:0'"),
        ("labeled_drives", "[2011_09_26/2011_09_26_drive_0001_sync]"), ("workers", "3"), ("progress", "false")]]
    assert _cfg(*(a for s in sets for a in ("--set", s))) == flags
    assert flags.image_size is None and flags.sides == ("l",) and flags.labeled_drives == [
        "2011_09_26/2011_09_26_drive_0001_sync"]


def test_flag_wins_over_set_and_file(tmp_path):
    f = tmp_path / "prep.yaml"
    f.write_text("prepare:\n  raw: /from-file\n  out: /o\n  seed: 1\n  shard_rows: 64\n  image_size: [32, 64]\n")
    cfg = _cfg("--config", str(f), "--set", "prepare.seed=2", "--set", "prepare.shard_rows=8", "--seed", "5")
    assert (str(cfg.raw), cfg.seed, cfg.shard_rows, cfg.image_size) == ("/from-file", 5, 8, (32, 64))


def test_print_config_shows_every_key(capsys):
    assert main(["prepare-kitti", "--raw", "/r", "--out", "/o", "--set", "prepare.image_size=32x64",
                 "--print-config"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)["prepare"]
    assert list(printed) == [f for f in PrepareConfig.__dataclass_fields__]
    assert printed["image_size"] == [32, 64] and printed["raw"] == "/r" and isinstance(printed["workers"], int)


@pytest.mark.parametrize("argv, message", [
    (["--set", "prepare.shard_row=3"], "prepare: unknown key 'shard_row' (did you mean 'shard_rows'?)"),
    (["--set", "prepare.seed=3.0"], "prepare.seed: expected an integer, got 3.0"),
    (["--set", "prepare.sides=[x]"], "prepare.sides[0]: expected 'l' or 'r', got 'x'"),
    (["--set", "prepare.labeled_ratio=1:6"], "quote it"),
    (["--set", "prepare.image_size=big"], "prepare.image_size: expected HxW"),
    (["--set", "train.seed=1"], "unknown section 'train'; valid sections are: prepare"),
])
def test_errors_name_the_key(argv, message):
    with pytest.raises(ConfigError, match="^config \\+ --set: .*" + re.escape(message)):
        _cfg("--raw", "/r", "--out", "/o", *argv)


def test_required_keys(tmp_path, capsys):
    assert main(["prepare-kitti", "--out", str(tmp_path)]) == EXIT_BAD_INPUT
    assert "required: --raw (prepare.raw)" in capsys.readouterr().err
    f = tmp_path / "prep.toml"
    f.write_text("[prepare]\nout = '/o'\n")
    with pytest.raises(ConfigError, match="prepare.raw: required"):
        _cfg("--config", str(f))
