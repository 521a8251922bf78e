"""prepare-folder's config (mde.folder.config): flags are sugar for ``prepare_folder.*`` keys,
``--config`` and ``--set`` reach every key (with the flags' spellings: ``HxW``, ``a,b/0003``,
``@FILE``), ``--print-config`` shows them all, errors name the key, and the fingerprint options
stay the ones datasets were prepared with (keys, order, values), so they keep resuming."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import yaml
from folder_world import make_world

from mde.cli import build_parser, main
from mde.cpus import default_workers
from mde.errors import EXIT_BAD_INPUT, ConfigError, InputError
from mde.folder.cli import build_config
from mde.folder.config import FolderPrepareConfig
from mde.folder.prepare import FolderPrepareConfig as Reexported
from mde.folder.prepare import prepare_folder

# The options of datasets prepared before the config was pydantic, computed with that code
# (`mde prepare-folder` with the flags of each case): keys, order and values are the fingerprint
# a resume compares.
DEFAULT_OPTIONS = {
    "root": "data/root", "image_size": [256, 512], "labeled_ratio": "1:6", "seed": 0, "partition": "frame",
    "labeled_sequences": None, "val_sequences": None, "test_sequences": None, "test_fraction": 0.2, "gt": "auto",
    "val": True, "sides": ["l", "r"], "compression": "zstd", "compression_level": None, "image_filter": "bilinear",
    "depth_resize": "nearest", "shard_rows": 512, "batch_rows": 1, "allow_overlap": False,
}
# --image-size native --labeled-ratio 1:1 --seed 3 --partition sequence --test-fraction 0 --gt depth
# --no-val --cameras left --compression lz4 --shard-rows 4 --workers 2 --allow-overlap --no-progress
OPTIONS_A = {
    **DEFAULT_OPTIONS, "root": "/r", "image_size": None, "labeled_ratio": "1:1", "seed": 3, "partition": "sequence",
    "test_fraction": 0.0, "gt": "depth", "val": False, "sides": ["l"], "compression": "lz4", "shard_rows": 4,
    "allow_overlap": True,
}
# --image-size 8x16 --labeled-sequences seq_a,seq_b/0003 --val-sequences @FILE (the same two)
# --test-sequences seq_c --compression-level 5 --test-fraction 0.5
OPTIONS_B = {
    **DEFAULT_OPTIONS, "root": "/r", "image_size": [8, 16], "labeled_sequences": ["seq_a", "seq_b/0003"],
    "val_sequences": ["seq_a", "seq_b/0003"], "test_sequences": ["seq_c"], "test_fraction": 0.5,
    "compression_level": 5,
}


def _text(opts: dict) -> str:
    return json.dumps(opts)  # order and int/float included


@pytest.mark.parametrize("kw, want", [
    (dict(root="data/root", out="o"), DEFAULT_OPTIONS),
    (dict(root="/r", out="o", image_size=None, labeled_ratio="1:1", seed=3, partition="sequence", test_fraction=0.0,
          gt="depth", val=False, sides=("l",), compression="lz4", shard_rows=4, workers=2, allow_overlap=True,
          progress=False), OPTIONS_A),
    (dict(root="/r", out="o", image_size=(8, 16), labeled_sequences=["seq_a", "seq_b/0003"],
          val_sequences=["seq_a", "seq_b/0003"], test_sequences=["seq_c"], compression_level=5, test_fraction=0.5),
     OPTIONS_B),
])
def test_api_keeps_the_fingerprint(kw, want):
    assert _text(FolderPrepareConfig(**kw).fingerprint_options()) == _text(want)


def _cfg(*argv: str) -> FolderPrepareConfig:
    return build_config(build_parser().parse_args(["prepare-folder", *argv]))


def _entries_file(tmp_path: Path) -> Path:
    f = tmp_path / "val.txt"
    f.write_text("# val frames\nseq_a\n\n  seq_b/0003\n")
    return f


def test_flags_keep_the_fingerprint(tmp_path):
    """The same flags as the golden cases, through today's CLI."""
    assert Reexported is FolderPrepareConfig
    assert _text(_cfg("--root", "data/root", "--out", "o").fingerprint_options()) == _text(DEFAULT_OPTIONS)
    a = _cfg("--root", "/r", "--out", "o", "--image-size", "native", "--labeled-ratio", "1:1", "--seed", "3",
             "--partition", "sequence", "--test-fraction", "0", "--gt", "depth", "--no-val", "--cameras", "left",
             "--compression", "lz4", "--shard-rows", "4", "--workers", "2", "--allow-overlap", "--no-progress")
    assert _text(a.fingerprint_options()) == _text(OPTIONS_A)
    b = _cfg("--root", "/r", "--out", "o", "--image-size", "8x16", "--labeled-sequences", "seq_a,seq_b/0003",
             "--val-sequences", f"@{_entries_file(tmp_path)}", "--test-sequences", "seq_c", "--compression-level", "5",
             "--test-fraction", "0.5")
    assert _text(b.fingerprint_options()) == _text(OPTIONS_B)


def test_flags_sets_and_a_file_are_the_same_config(tmp_path):
    val = _entries_file(tmp_path)
    flags = _cfg("--root", "/r", "--out", "/o", "--image-size", "8x16", "--labeled-ratio", "1:0", "--seed", "3",
                 "--partition", "sequence", "--labeled-sequences", "seq_a,seq_b/0003", "--val-sequences", f"@{val}",
                 "--test-sequences", "seq_c", "--test-fraction", "0", "--gt", "lidar", "--no-val", "--cameras", "left",
                 "--compression", "lz4", "--compression-level", "3", "--shard-rows", "7", "--workers", "3",
                 "--allow-overlap", "--no-progress")
    sets = [f"prepare_folder.{k}={v}" for k, v in [
        ("root", "/r"), ("out", "/o"), ("image_size", "8x16"), ("labeled_ratio", "'1:0'"), ("seed", "3"),
        ("partition", "sequence"), ("labeled_sequences", "seq_a,seq_b/0003"), ("val_sequences", f"@{val}"),
        ("test_sequences", "[seq_c]"), ("test_fraction", "0"), ("gt", "lidar"), ("val", "false"), ("sides", "[l]"),
        ("compression", "lz4"), ("compression_level", "3"), ("shard_rows", "7"), ("workers", "3"),
        ("allow_overlap", "true"), ("progress", "false")]]
    assert _cfg(*(a for s in sets for a in ("--set", s))) == flags
    f = tmp_path / "prep.yaml"
    f.write_text(f"""prepare_folder:
  root: /r
  out: /o
  image_size: [8, 16]
  labeled_ratio: '1:0'
  seed: 3
  partition: sequence
  labeled_sequences: [seq_a, seq_b/0003]
  val_sequences: '@{val}'
  test_sequences: seq_c
  test_fraction: 0
  gt: lidar
  val: false
  sides: [l]
  compression: lz4
  compression_level: 3
  shard_rows: 7
  workers: 3
  allow_overlap: true
  progress: false
""")
    assert _cfg("--config", str(f)) == flags
    assert flags.image_size == (8, 16) and flags.sides == ("l",) and flags.test_fraction == 0.0
    assert flags.labeled_sequences == flags.val_sequences == ["seq_a", "seq_b/0003"]
    assert _cfg("--root", "/r", "--out", "/o", "--set", "prepare_folder.image_size=native").image_size is None


def test_flag_wins_over_set_and_file(tmp_path):
    f = tmp_path / "prep.toml"
    f.write_text("[prepare_folder]\nroot = '/from-file'\nout = '/o'\nseed = 1\nshard_rows = 64\n"
                 "test_sequences = ['seq_c']\n")
    cfg = _cfg("--config", str(f), "--set", "prepare_folder.seed=2", "--set", "prepare_folder.shard_rows=8",
               "--seed", "5", "--set", "prepare_folder.test_sequences=seq_a", "--test-sequences", "seq_b")
    assert (str(cfg.root), cfg.seed, cfg.shard_rows, cfg.test_sequences) == ("/from-file", 5, 8, ["seq_b"])


def test_print_config_shows_every_key(capsys):
    assert main(["prepare-folder", "--root", "/r", "--out", "/o", "--set", "prepare_folder.image_size=32x64",
                 "--print-config"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)["prepare_folder"]
    assert list(printed) == list(FolderPrepareConfig.__dataclass_fields__)
    assert printed["image_size"] == [32, 64] and printed["root"] == "/r" and printed["workers"] == default_workers()
    assert FolderPrepareConfig(root="/r", out="/o").workers == default_workers()  # an int from construction on


@pytest.mark.parametrize("argv, message", [
    (["--set", "prepare_folder.shard_row=3"], "prepare_folder: unknown key 'shard_row' (did you mean 'shard_rows'?)"),
    (["--set", "prepare_folder.seed=3.0"], "prepare_folder.seed: expected an integer, got 3.0"),
    (["--set", "prepare_folder.sides=[x]"], "prepare_folder.sides[0]: expected 'l' or 'r', got 'x'"),
    (["--set", "prepare_folder.gt=png"], "prepare_folder.gt: expected 'auto', 'depth' or 'lidar', got 'png'"),
    (["--set", "prepare_folder.labeled_ratio=1:6"], "quote it"),
    (["--set", "prepare_folder.image_size=big"], "prepare_folder.image_size: expected HxW"),
    (["--set", "prepare_folder.test_sequences=@/no/such.txt"], "prepare_folder.test_sequences: /no/such.txt: no such file"),
    (["--set", "prepare_folder.test_sequences=[seq_a, 7]"], "prepare_folder.test_sequences[1]: expected a string"),
    (["--set", "prepare.seed=1"], "unknown section 'prepare' (did you mean 'prepare_folder'?); valid sections are: prepare_folder"),
])
def test_errors_name_the_key(argv, message):
    with pytest.raises(ConfigError, match="^config \\+ --set: .*" + re.escape(message)):
        _cfg("--root", "/r", "--out", "/o", *argv)


def test_cli_errors_exit_2(tmp_path, capsys):
    assert main(["prepare-folder", "--root", "/r", "--out", str(tmp_path / "o"),
                 "--set", "prepare_folder.seeed=1"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "prepare_folder: unknown key 'seeed' (did you mean 'seed'?)" in err and "Traceback" not in err
    assert main(["prepare-folder", "--out", str(tmp_path)]) == EXIT_BAD_INPUT
    assert "required: --root (prepare_folder.root)" in capsys.readouterr().err
    assert main(["prepare-folder"]) == EXIT_BAD_INPUT
    assert "required: --root (prepare_folder.root), --out (prepare_folder.out)" in capsys.readouterr().err
    f = tmp_path / "prep.yaml"
    f.write_text("prepare_folder:\n  out: /o\n")
    with pytest.raises(ConfigError, match="prepare_folder.root: required"):
        _cfg("--config", str(f))


@pytest.mark.parametrize("kw, message", [
    (dict(sides=("r",)), "prepare_folder.sides (--cameras) must be [l] or [l, r], got ['r']"),
    (dict(shard_rows=0), "--shard-rows (prepare_folder.shard_rows) and prepare_folder.batch_rows must be positive"),
    (dict(compression="lz4", compression_level=3), "--compression-level (prepare_folder.compression_level) 3: only zstd"),
])
def test_checks_the_types_leave_open(tmp_path, kw, message):
    with pytest.raises(InputError, match=re.escape(message)):
        prepare_folder(FolderPrepareConfig(root=tmp_path, out=tmp_path / "out", **kw))


def test_prepare_from_a_config_file_resumes_with_the_flags(tmp_path, capsys):
    """One small prepare through the CLI from a config file; the same options as flags resume it
    (the fingerprints agree), every shard kept."""
    root = make_world(tmp_path / "root")
    out = tmp_path / "out"
    (tmp_path / "test.txt").write_text("seq_c\n")
    f = tmp_path / "prep.yaml"
    f.write_text(f"prepare_folder:\n  root: {root}\n  out: {out}\n  image_size: 8x16\n  labeled_ratio: '1:1'\n"
                 f"  test_sequences: '@{tmp_path / 'test.txt'}'\n  shard_rows: 4\n  workers: 2\n  progress: false\n")
    assert main(["prepare-folder", "--config", str(f)]) == 0
    state = json.loads((out / "prepare.json").read_text())
    assert state["options"]["test_sequences"] == ["seq_c"] and state["options"]["image_size"] == [8, 16]
    assert state["test_sequences"] == ["seq_c"]
    capsys.readouterr()
    assert main(["prepare-folder", "--root", str(root), "--out", str(out), "--image-size", "8x16", "--labeled-ratio",
                 "1:1", "--test-sequences", "seq_c", "--shard-rows", "4", "--workers", "1", "--no-progress"]) == 0
    assert "; built 0, reused " in capsys.readouterr().out
