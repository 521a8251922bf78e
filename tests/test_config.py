"""Tests of mde.train.config on pydantic: hashes identical to the hand-written config it replaced,
the model section is the model's own config, command flags are sugar for --set, and the augment
presets are named once."""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import re

import pytest

pytest.importorskip("torch")

from mde.errors import InputError  # noqa: E402
from mde.train.config import (  # noqa: E402
    AUGMENT_CHOICES,
    Config,
    ConfigError,
    ModelSection,
    config_schema,
    load_config,
)

TINY = ["data.input_size=null", "train.epochs=2", "train.steps_per_epoch=3", "data.val_limit=4",
        "pseudo.batch_size=4", "pseudo.shard_rows=8", "train.progress=false", "train.log_every=1"]

# (source, overrides) of the configs whose hashes are pinned below.
CASES = {
    "thesis": ("thesis", []),
    "thesis-plain-teacher": ("thesis-plain-teacher", []),
    "tiny": ("tiny", []),
    "small": ("small", []),
    "defaults": (None, []),
    "tests-tiny": ("tiny", TINY),
    "tests-iterate-seed": ("tiny", TINY + ["train.seed=7"]),
    "demo": ("tiny", ["train.seed=0", "train.device=auto", "train.progress=true"]),
    "b0-overrides": (None, ["model.name=effnet-b0-wasp", "train.epochs=3", "optim.lr=1e-3"]),
    "coercions": ("thesis", ["model.noise=true", "model.dropout=0.3", "model.wasp_rates=[1, 2, 3]",
                             "data.input_size=[64, 128]", "optim.lr=1", "model.max_depth=80",
                             "train.channels_last=true", "iterate.student.model.drop_path_rate=0.1",
                             "train.keep_epochs=[1, 3]", "model.activation=relu", "loss.form=thesis"]),
    "plain-with-rates": ("tiny", ["model.dropout=0.3", "iterate.teacher_noise=false", "model.wasp_rates=paper"]),
    "dict-yaml11": ({"optim": {"lr": "1e-3", "betas": (0.8, 0.99)}, "data": {"input_size": (64, 128)}}, []),
}

# Computed with the hand-written config (main 7a92f74) before the move to pydantic. ``hash`` is
# what checkpoints store, ``run_hash`` what iterate's run.json stores (resume depends on both);
# ``bundle_sha256`` covers to_dict()/training_dict()/model_config().to_dict() of the config and its
# generations 0-2 *with key order* (key order was part of the pickled checkpoints of format 1).
EXPECTED = {
    'thesis': {
        "hash": 'b11f4112d0b50b0e357c1d5f08672baea867611b7061bc69c0dfd14ea7422a96',
        "run_hash": '0717de5a1cda44bf22caf2b787467234273831d4e3efdc181cc188c8c50b445f',
        "gen_hashes": [
            '838fcb53425e1906369b972681602bad5966a37d3627420a9f0f90291a186f88',
            '712f06f90b03360d2f506b1d3e28b8369d867ba2de63d2c269f531bc238d2962',
            '5c69cb203f964858de9483e2ce14625e439e86213bad2337a7893fdf705e9e91',
        ],
        "bundle_sha256": '190851e3fde798758194392b79d70fbd6220659b129d92e807a3511f79176e60',
    },
    'thesis-plain-teacher': {
        "hash": 'b11f4112d0b50b0e357c1d5f08672baea867611b7061bc69c0dfd14ea7422a96',
        "run_hash": '236afb9044c3b86d1e857442333245531ceab9349fc81443f8fdd9b98c33f908',
        "gen_hashes": [
            'b11f4112d0b50b0e357c1d5f08672baea867611b7061bc69c0dfd14ea7422a96',
            '712f06f90b03360d2f506b1d3e28b8369d867ba2de63d2c269f531bc238d2962',
            '5c69cb203f964858de9483e2ce14625e439e86213bad2337a7893fdf705e9e91',
        ],
        "bundle_sha256": 'bf56c5372a94f7348535091ca5cdc33287c9ee1022bfbd09dc7e3449dc915447',
    },
    'tiny': {
        "hash": '31c54de75da21fee458c355b8fc1dec957d0413ab14f235bc1e981e306f69ab1',
        "run_hash": '1445cedd765a1157fa18fbbcafed575e958b2f2f113a15d78e5c5819e540ea77',
        "gen_hashes": [
            '64e33d2b11f395415ba16a3926d7767776d616b051be65749240f1de3df82923',
            '7f4358409f011fff9a9592f1eec213e9cedea30411d8aad6c7076945f5a122d9',
            '782d8729f9c4a22bdeffd49fd725cb8ecdd795f96c04869a9cc80cb25ac42849',
        ],
        "bundle_sha256": '743fc4bf15fca59cf1335ba80a5bdf1490c3f90b434326f49319a8d11f9046eb',
    },
    'small': {
        "hash": '4afca9e15392fa0517d8faf3866a29fba4aec8b42a1526c00d08ee76b6b9d03e',
        "run_hash": 'd8a86f7f8750437ca9f0731673ee792ed25677b92758f788c5ce173d218683ed',
        "gen_hashes": [
            '95d0480e230d75da933dda81e1bb513d1f7f0cc223f5a54caa13c2b222a39def',
            '726fcaf0e6d6f67cec12fed681a00f6df6db0db5b65001cb14cd7ab8290329ed',
            '2e06108af74f998828465c21841911fcfe8a021f1af0ce21077d8b175124a223',
        ],
        "bundle_sha256": '578bd18039e6727cffc52bb12eeb3510630fd8b6959e73c7236ad581381e1f8b',
    },
    'defaults': {
        "hash": 'b11f4112d0b50b0e357c1d5f08672baea867611b7061bc69c0dfd14ea7422a96',
        "run_hash": '0717de5a1cda44bf22caf2b787467234273831d4e3efdc181cc188c8c50b445f',
        "gen_hashes": [
            '838fcb53425e1906369b972681602bad5966a37d3627420a9f0f90291a186f88',
            '712f06f90b03360d2f506b1d3e28b8369d867ba2de63d2c269f531bc238d2962',
            '5c69cb203f964858de9483e2ce14625e439e86213bad2337a7893fdf705e9e91',
        ],
        "bundle_sha256": '190851e3fde798758194392b79d70fbd6220659b129d92e807a3511f79176e60',
    },
    'tests-tiny': {
        "hash": '8e924f06c353d8dbc2be7d097b2f36035de065e3b016243b39a9c639342d5337',
        "run_hash": 'a59c4ba687422514dba0c96457d043a6a1dd81f19a94c20f4c9af2f6bdfbd4cb',
        "gen_hashes": [
            '5ec18cc5bd495af36745f01116496e39de47396842bf4cad774d2fa7b13d452c',
            '5b6303fe31fe3275fbe845361e180265b3fbfad9a4786c0d49a46f65716ab01c',
            '3848bdbd2e17d97119d56f457975ace785dddd8aff169896c8d5e6629e6f6f41',
        ],
        "bundle_sha256": '10fc68a9b5cfd54d712d58ba70eb95516cf781ee8712b76f39852d68a77f465e',
    },
    'tests-iterate-seed': {
        "hash": '458086dd0263fba27e3915f6136b2307564cbc0802156b582e0818800c467f1f',
        "run_hash": '8eaf29e05fa2260b0fcd222df3ab2f48b6ca286709787904289d7f77118b5f00',
        "gen_hashes": [
            '370548624c80ff891e3d1a9622a30228db5a35dae201e84d51a562a7d1989a08',
            'a014867fa5fa61e8101d4222b1b317360e0fe73e2e62a4d279e36e4023101474',
            'af0127de6b0e823bd11e942384865e2a2c58e0f785373f286f9e2f2bc8c92c98',
        ],
        "bundle_sha256": '79fafa76e20439d774daa5c1320addafa88fadb58d668300bf9ac64ac16036b6',
    },
    'demo': {
        "hash": '31c54de75da21fee458c355b8fc1dec957d0413ab14f235bc1e981e306f69ab1',
        "run_hash": '1445cedd765a1157fa18fbbcafed575e958b2f2f113a15d78e5c5819e540ea77',
        "gen_hashes": [
            '64e33d2b11f395415ba16a3926d7767776d616b051be65749240f1de3df82923',
            '7f4358409f011fff9a9592f1eec213e9cedea30411d8aad6c7076945f5a122d9',
            '782d8729f9c4a22bdeffd49fd725cb8ecdd795f96c04869a9cc80cb25ac42849',
        ],
        "bundle_sha256": '743fc4bf15fca59cf1335ba80a5bdf1490c3f90b434326f49319a8d11f9046eb',
    },
    'b0-overrides': {
        "hash": 'df00241961b30046590b6273f9e0e21b88b2fe5f6292f04a59d1aa8d4ab715bf',
        "run_hash": '9de73b6961f1ec000261157897409e5f41c92cf3b618fea051ea56e1837ccd35',
        "gen_hashes": [
            '4de2bb0530ff18fed6950a900f6ac0d7a5a672bcfe18dff684e0b60a79f69b1d',
            '590533db200f3039306f214f44dd5084669c269473f87a82bd19272516a6adc9',
            '6390fdab9b438cb3641853ad6f72dec1994ff9ee10273d30571ded2c4c8cd367',
        ],
        "bundle_sha256": '89cbd3f92bd2b8c119f1f757685fcaa932641cec64ba77a895b2db39e66cf535',
    },
    'coercions': {
        "hash": 'a08fc504136b9969c0281546d4e45e83f95eed6bd9006d52a58c83065d8a707f',
        "run_hash": '972485480c0443f143fa20fd874fd9eea7dac532c0333553f456452262256876',
        "gen_hashes": [
            'a08fc504136b9969c0281546d4e45e83f95eed6bd9006d52a58c83065d8a707f',
            '2458bb393675cf67a03e12401b21a38cc989516ace894ace3cb209b9bdf38746',
            'c838054263bab017c45156104b983e4daa1e1e516bfe419b85054182b68bdb2c',
        ],
        "bundle_sha256": '217207fb4ac44dff21fb0523ad2c4916a0d0139f30df99a416bb7cb38eacd170',
    },
    'plain-with-rates': {
        "hash": '0f3d20cfac18263402c844cd44ebbae973e31d4d8fb2c367fa1205f66100fd59',
        "run_hash": 'e8094e9becf8e7b04c58fbfc2878cf28a606d0e9beca0c00c90c58f8f9a99f3f',
        "gen_hashes": [
            '0f3d20cfac18263402c844cd44ebbae973e31d4d8fb2c367fa1205f66100fd59',
            'da258a1a9bca162c9571ba8933aa0a8c4023e3a78e5c86aaf7ee74e6915a06ac',
            '8ef47e2b9dedc82c4ac969943c55447011ad8a6e49634764950a32178a4b89ba',
        ],
        "bundle_sha256": 'f46d945c90006069b614846f7be8e7d9e621824b3f911fc7e3fa28aa17531f25',
    },
    'dict-yaml11': {
        "hash": '643ed9c62a06e327b9b967f42df96f5c9ad926b0ea1902c55d18282b4256f66a',
        "run_hash": '546f1aaa484e4da1b69b4df336542ed2e29f5f6310c7e406b824f75c1d75f573',
        "gen_hashes": [
            'cfb5f5965bfdbd624a880305a004d489d91f17beade51e75d43392254c418324',
            'd3283b9b2a57b74150620f1a53abb23e719b3b48623f4f5697382de3e31dc868',
            '970fb3fd8bbd6d1888f51bc616132bd64d716d0694cce52f1758ad6ece2c63f7',
        ],
        "bundle_sha256": '8a592d42b99fabdfb92c1b803dea59df705f7e090499081f6c80e37983daed35',
    },
}


def _bundle(cfg: Config) -> dict:
    from mde.train.budget import run_hash

    gens = [cfg.for_generation(g) for g in range(3)]
    return {
        "to_dict": cfg.to_dict(), "hash": cfg.hash(), "run_hash": run_hash(cfg.resolved()),
        "gens": [{"to_dict": g.to_dict(), "training_dict": g.training_dict(), "hash": g.hash(),
                  "model_config": g.model.model_config().to_dict()} for g in gens],
    }


@pytest.mark.parametrize("name", list(CASES))
def test_hashes_and_dicts_are_those_of_the_hand_written_config(name):
    src, ov = CASES[name]
    b = _bundle(load_config(src, ov))
    want = EXPECTED[name]
    assert b["hash"] == want["hash"]
    assert b["run_hash"] == want["run_hash"]
    assert [g["hash"] for g in b["gens"]] == want["gen_hashes"]
    assert hashlib.sha256(json.dumps(b).encode()).hexdigest() == want["bundle_sha256"]


def test_strict_types_and_error_locations():
    c = load_config(None, ["optim.lr=1", "model.max_depth=80"])
    assert isinstance(c.optim.lr, float) and isinstance(c.model.max_depth, float)  # ints widen to floats
    bad = {
        "train.epochs=3.0": "train.epochs: expected an integer, got 3.0",
        "model.noise=1": "model.noise: expected true or false, got 1",
        "optim.lr=true": "optim.lr: expected a number, got True",
        "optim.lr=nan": "optim.lr: expected a number",
        "model.name=3": "model.name: expected a string, got 3",
        "train.keep_epochs=[1, a]": r"train.keep_epochs\[1\]: expected an integer, got 'a'",
        "model.wasp_rates=3": r"model.wasp_rates: 3 fits none of str \| list\[int\]",
        "train.channels_last=1": r"train.channels_last: 1 fits none of 'auto' \| bool",
        "train.amp=fp16": "train.amp: expected 'auto', 'bf16' or 'off', got 'fp16'",
        "pseudo.compression=gzip": "pseudo.compression: expected 'zstd', 'lz4' or 'none'",
        "iterate.student=3": "iterate.student: expected a mapping, got 3",
        "model.name=effnet-b9-wasp": "model: unknown model 'effnet-b9-wasp'",
        "data.augment=wild": r"data.augment must be one of \('auto', 'none', 'default', 'student', 'student-strong', "
                             r"'monodepth'\) "
                             r"or a mapping",
    }
    for item, msg in bad.items():
        with pytest.raises(ConfigError, match=msg):
            load_config(None, [item])
    with pytest.raises(ConfigError, match=r"train: unknown keys 'epoch', 'batchsize' \(did you mean 'epochs'\?\)"):
        load_config(None, ["train.epoch=3", "train.batchsize=2"])
    with pytest.raises(ConfigError, match="config: train: expected a mapping of keys, got 3"):
        load_config({"train": 3})
    assert load_config({"train": None}) == Config()  # an empty YAML section: all defaults


def test_sections_are_frozen_and_the_schema_is_generated():
    c = Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.train.epochs = 3  # type: ignore[misc]
    s = config_schema()
    assert set(s["properties"]) == {"model", "data", "optim", "loss", "train", "pseudo", "iterate"}
    assert s["$defs"]["LossSection"]["properties"]["form"]["enum"] == ["bts", "thesis"]


def test_model_section_is_the_model_config():
    from mde.model import ModelConfig, create_from_config

    assert issubclass(ModelSection, ModelConfig)
    assert [f.name for f in dataclasses.fields(ModelSection)] == [f.name for f in dataclasses.fields(ModelConfig)]
    c = load_config("tiny", ["model.noise=true", "model.dropout=0.3"])
    mc = c.model.model_config()
    assert type(mc) is ModelConfig and (mc.noise, mc.dropout) == (True, 0.3)
    # A section may carry rates with noise off (students turn it on); the built model drops them.
    plain = load_config("tiny", ["model.dropout=0.3"]).model
    assert plain.dropout == 0.3 and plain.model_config().dropout is None
    with pytest.raises(ValueError, match="noise=False"):
        ModelConfig(name="effnet-b0-wasp", dropout=0.3)
    # The checkpoint's dict: "auto" rates resolved, and it rebuilds the same config.
    d = json.loads(json.dumps(mc.to_dict()))
    assert d["wasp_rates"] == [1, 2, 4, 6] and create_from_config(d).config.to_dict() == d


def _parse(cmd: str, argv: list[str]) -> argparse.Namespace:
    import importlib

    cli = importlib.import_module({"train": "mde.train.cli", "pseudo": "mde.pseudo.cli", "iterate": "mde.loop.cli"}[cmd])
    p = argparse.ArgumentParser()
    getattr(cli, f"add_{cmd}_arguments")(p)
    return p.parse_args(argv)


def test_command_flags_are_sugar_for_set():
    from mde.loop.cli import ITERATE_FLAGS
    from mde.pseudo.cli import PSEUDO_FLAGS, pseudo_job
    from mde.train.cli import build_config

    base = ["--teacher", "t.pt", "--data", "d", "--out", "o"]
    flags = _parse("pseudo", base + ["--batch-size", "3", "--shard-rows", "6", "--confidence", "--compression",
                                     "lz4", "--threads", "2", "--device", "cpu", "--no-progress", "--bf16"])
    sets = _parse("pseudo", base + sum((["--set", s] for s in (
        "pseudo.batch_size=3", "pseudo.shard_rows=6", "pseudo.confidence=true", "pseudo.compression=lz4",
        "train.threads=2", "train.device=cpu", "train.progress=false", "pseudo.bf16=true")), []))
    a, b = build_config(flags, PSEUDO_FLAGS), build_config(sets, PSEUDO_FLAGS)
    assert a == b and a.pseudo.batch_size == 3 and a.train.device == "cpu"
    job = pseudo_job(flags, a)
    assert (job.batch_size, job.shard_rows, job.confidence, job.compression, job.threads, job.device,
            job.progress, job.amp) == (3, 6, True, "lz4", 2, "cpu", False, True)
    # pseudo.bf16 is hashed only when on (configs from before it keep their hashes)
    assert "bf16" not in load_config("thesis").to_dict()["pseudo"] and a.to_dict()["pseudo"]["bf16"] is True
    # No flags: the job the command built before it had a config (and the default config).
    a0 = _parse("pseudo", base)
    job0 = pseudo_job(a0, build_config(a0, PSEUDO_FLAGS))
    assert (job0.batch_size, job0.shard_rows, job0.confidence, job0.compression, job0.device, job0.threads,
            job0.progress, job0.amp) == (8, 512, False, "zstd", "auto", None, True, False)
    assert build_config(a0, PSEUDO_FLAGS) == load_config("thesis")
    # A flag wins over a --set of the same key; bad values are config errors (exit code 2).
    both = _parse("pseudo", base + ["--set", "pseudo.batch_size=5", "--batch-size", "7"])
    assert build_config(both, PSEUDO_FLAGS).pseudo.batch_size == 7
    with pytest.raises(ConfigError, match="pseudo.batch_size and pseudo.shard_rows must be ≥ 1"):
        build_config(_parse("pseudo", base + ["--batch-size", "0"]), PSEUDO_FLAGS)
    with pytest.raises(ConfigError, match="pseudo.compression"):
        build_config(_parse("pseudo", base + ["--compression", "gzip"]), PSEUDO_FLAGS)

    it = ["--data", "d", "--out", "o", "--config", "tiny"]
    g3 = build_config(_parse("iterate", it + ["--generations", "3"]), ITERATE_FLAGS)
    assert g3 == build_config(_parse("iterate", it + ["--set", "iterate.generations=3"]), ITERATE_FLAGS)
    assert g3.iterate.generations == 3
    assert build_config(_parse("iterate", it), ITERATE_FLAGS) == load_config("tiny")
    tr = _parse("train", ["--data", "d", "--out", "o", "--device", "cpu", "--no-progress"])
    assert build_config(tr) == load_config("thesis", ["train.device=cpu", "train.progress=false"])


def test_augment_presets_are_named_once():
    import numpy as np

    from mde import _native
    from mde.data.augment import PRESETS

    assert AUGMENT_CHOICES == ("auto", *PRESETS)
    for name in PRESETS:
        assert isinstance(_native.augment_preset(name), dict)
    # The native module's own list, as its error names it, is the same tuple.
    with pytest.raises(InputError) as e:
        _native.augment_preset("no-such-preset")
    listed = re.search(r"expected one of \[(.*)\]", str(e.value))
    assert listed and tuple(json.loads(f"[{listed.group(1)}]")) == PRESETS
    with pytest.raises(InputError, match="augment must be one of"):
        _native.augment_sample(np.zeros((4, 4, 3), np.uint8), None, "no-such-preset", 0, 0, 0)


def test_thesis_plus_is_the_thesis_with_a_converged_teacher():
    """thesis-plus (issue 13) differs from thesis in the teacher's budget only; thesis stays the thesis."""
    a, b = load_config("thesis").to_dict(), load_config("thesis-plus").to_dict()
    assert b["iterate"].pop("teacher_budget") == "student"
    assert a == b
    assert load_config("thesis-plus").training_dict() == load_config("thesis").training_dict()


@pytest.mark.parametrize("argv, key", [
    (["pseudo-label", "--teacher", "t.safetensors", "--data", "d", "--out", "o", "--batch-size", "3"],
     ("pseudo", "batch_size", 3)),
    (["iterate", "--data", "missing", "--out", "o", "--generations", "1"], ("iterate", "generations", 1)),
    (["train", "--data", "missing", "--out", "o", "--set", "train.epochs=2"], ("train", "epochs", 2)),
])
def test_every_training_command_prints_its_config(argv, key, capsys):
    """--print-config (shared by train, pseudo-label and iterate) prints the resolved config with
    every key and runs nothing (the data directories need not exist)."""
    import yaml

    from mde.cli import main
    from mde.train.config import SECTIONS

    assert main([*argv, "--print-config"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert list(printed) == list(SECTIONS)
    assert all(list(printed[s]) == [f.name for f in dataclasses.fields(SECTIONS[s])] for s in SECTIONS)
    section, name, value = key
    assert printed[section][name] == value
