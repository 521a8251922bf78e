"""evaluate's config (mde.eval.config): flags are sugar for ``evaluate.*`` keys, ``--config`` and
``--set`` reach every key, ``--print-config`` shows them all, and the checks across flags are the
config's validators: the same messages and exit code (2) from flags, a file or ``--set``."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from mde.cli import build_parser, main
from mde.errors import EXIT_BAD_INPUT, ConfigError, InputError
from mde.eval.cli.evaluate import build_config
from mde.eval.config import EvaluateConfig, Source


def _cfg(*argv: str) -> EvaluateConfig:
    return build_config(build_parser().parse_args(["evaluate", *argv]))


def test_defaults():
    cfg = _cfg("--predictions", "p.npz", "--data", "d")
    assert cfg == EvaluateConfig(sources=[Source(predictions="p.npz")], data=Path("d"))
    assert (cfg.expanded_protocols(), cfg.expanded_stereo_protocols(), cfg.expanded_stereo_crops(), cfg.averaging) == (
        ("garg",), ("monodepth",), ("none",), ("macro",))
    assert (cfg.split, cfg.gt, cfg.max_depth, cfg.min_depth, cfg.device, cfg.batch_size) == (
        "test", "all", 80.0, 1e-3, "cpu", 4)


def test_flags_are_sugar_for_keys(tmp_path):
    flags = _cfg("--checkpoint", "a.safetensors", "--predictions", "b.npz", "--checkpoint", "c.safetensors",
                 "--name", "A", "--train-data", "GT", "--data", "d", "--split", "val", "--gt", "raw",
                 "--protocol", "garg", "--protocol", "eigen", "--median-scaling", "--max-depth", "50",
                 "--min-depth", "0.1", "--micro", "--limit", "3", "--json", "r.json", "--csv", "-",
                 "--markdown", "r.md", "--per-image", "--plot-metrics", "m.png", "--quiet", "--progress",
                 "--device", "cuda", "--batch-size", "2")
    assert [(s.kind, s.value) for s in flags.sources] == [
        ("checkpoint", "a.safetensors"), ("predictions", "b.npz"), ("checkpoint", "c.safetensors")]  # in order
    f = tmp_path / "eval.yaml"
    f.write_text(yaml.safe_dump({"evaluate": {
        "sources": [{"checkpoint": "a.safetensors"}, {"predictions": "b.npz"}, {"checkpoint": "c.safetensors"}],
        "names": ["A"], "train_data": ["GT"], "data": "d", "split": "val", "gt": "raw", "protocols": ["garg", "eigen"],
        "median_scaling": True, "max_depth": 50, "min_depth": 0.1, "micro": True, "limit": 3, "json": "r.json",
        "csv": "-", "markdown": "r.md", "per_image": True, "plot_metrics": "m.png", "quiet": True, "progress": True,
        "device": "cuda", "batch_size": 2}}))
    assert _cfg("--config", str(f)) == flags
    sets = ["evaluate.sources=[{predictions: x.npz}]", "evaluate.data=d", "evaluate.stereo2015=s",
            "evaluate.stereo_protocols=[noc]", "evaluate.focal=721.5", "evaluate.baseline=0.54",
            "evaluate.stereo_crops=[garg]", "evaluate.disparity_predictions=false", "evaluate.table45=false"]
    by_set = _cfg(*(a for s in sets for a in ("--set", s)))
    assert by_set == _cfg("--predictions", "x.npz", "--data", "d", "--stereo2015", "s", "--stereo-protocol", "noc",
                          "--focal", "721.5", "--baseline", "0.54", "--stereo-crop", "garg")


def test_flag_wins_over_set():
    cfg = _cfg("--predictions", "p.npz", "--set", "evaluate.sources=[{checkpoint: c}]", "--set", "evaluate.data=x",
               "--data", "d", "--set", "evaluate.batch_size=8", "--set", "evaluate.protocols=[eigen]")
    assert [s.value for s in cfg.sources] == ["p.npz"] and cfg.data == Path("d")
    assert cfg.batch_size == 8 and cfg.protocols == ["eigen"]  # set where no flag is given


def test_print_config_shows_every_key(capsys):
    assert main(["evaluate", "--predictions", "p.npz", "--data", "d", "--print-config"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)["evaluate"]
    assert list(printed) == list(EvaluateConfig.__dataclass_fields__)
    assert printed["sources"] == [{"checkpoint": None, "predictions": "p.npz"}] and printed["protocols"] == ["garg"]


@pytest.mark.parametrize("argv, message", [
    (["--data", "d"], "give at least one --checkpoint or --predictions"),
    (["--predictions", "p.npz"], "give --data DIR (prepared test split) and/or --stereo2015 DIR"),
    (["--predictions", "p.npz", "--data", "d", "--name", "a", "--name", "b"],
     "more --name/--train-data than --checkpoint/--predictions"),
    (["--predictions", "p.npz", "--data", "d", "--min-depth", "90"], "need 0 < --min-depth < --max-depth, got 90.0, 80.0"),
    (["--predictions", "p.npz", "--stereo2015", "s", "--focal", "700"], "apply to --stereo-protocol noc/occ"),
    (["--predictions", "p.npz", "--data", "d", "--table45"], "need --stereo2015"),
    (["--predictions", "p.npz", "--data", "d", "--stereo-crop", "garg"], "need --stereo2015"),
    (["--predictions", "p.npz", "--data", "d", "--stereo2015", "s", "--disparity-predictions"],
     "the Eigen split (--data) scores depth only"),
    (["--predictions", "p.npz", "--stereo2015", "s", "--stereo-protocol", "noc", "--table45"],
     "add --stereo-protocol monodepth"),
    (["--predictions", "p.npz", "--data", "d", "--flip"], "p.npz: --flip applies to checkpoints, not to --predictions"),
])
def test_checks_across_flags(argv, message, capsys):
    with pytest.raises(InputError, match=re.escape(message)):
        _cfg(*argv)
    assert main(["evaluate", *argv]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.startswith("mde evaluate: error: ") and message in err and "Traceback" not in err


def test_a_file_is_held_to_the_same_checks(tmp_path):
    f = tmp_path / "eval.toml"
    f.write_text("[evaluate]\nsources = [{predictions = 'p.npz'}]\ndata = 'd'\ntable45 = true\n")
    with pytest.raises(InputError, match="need --stereo2015"):
        _cfg("--config", str(f))


@pytest.mark.parametrize("sets, message", [
    (["evaluate.batch_size=2.5"], "evaluate.batch_size: expected an integer, got 2.5"),
    (["evaluate.protocols=[nope]"], "evaluate.protocols: unknown protocol 'nope'"),
    (["evaluate.protocols=[]"], "evaluate.protocols: expected at least one item, got []"),
    (["evaluate.stereo_protocols=[garg]"], "evaluate.stereo_protocols: 'garg' is a crop"),
    (["evaluate.protocol=[garg]"], "unknown key 'protocol' (did you mean 'protocols'?)"),
    (["evaluate.gt=both"], "evaluate.gt: expected 'all', 'raw' or 'annotated', got 'both'"),
])
def test_key_errors_name_the_key(sets, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        _cfg("--predictions", "p.npz", "--data", "d", *(a for s in sets for a in ("--set", s)))


def test_a_source_names_one_file():
    with pytest.raises(InputError, match="names one of checkpoint: PATH or predictions: PATH"):
        _cfg("--data", "d", "--set", "evaluate.sources=[{checkpoint: a, predictions: b}]")
