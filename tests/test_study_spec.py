"""The study file's schema (mde.study.spec: pydantic models): every preset loads as it did, and a
wrong key or value is a ConfigError naming where it is (the messages tests/test_study.py checks
are kept)."""

from __future__ import annotations

import re

import pytest

from mde.errors import ConfigError
from mde.study.spec import STUDY_PRESETS, WorldSpec, load_study

OK = {"base": "tiny", "variants": {"a": {}}, "data": {"path": "x"}}
WORLD = {"drives": 5, "frames": 4, "labeled_drives": 1, "image_size": [8, 16]}


@pytest.mark.parametrize("name", sorted(STUDY_PRESETS))
def test_presets_load(name, tmp_path):
    spec = load_study(name, data=tmp_path if name == "thesis-study" else None)
    assert spec.variants and spec.resolved_comparisons()
    assert spec.world is None or isinstance(spec.world, WorldSpec)


def test_a_study_file_reads_as_its_dict(tmp_path):
    f = tmp_path / "s.yaml"
    f.write_text("base: tiny\ngenerations: 1\ndata:\n  world: {drives: 5, frames: 4, labeled_drives: 1, "
                 "image_size: [8, 16], sides: [l]}\nvariants:\n  plain:\n  noisy: {generations: 0}\n")
    spec = load_study(f)
    assert [(v.name, v.generations) for v in spec.variants] == [("plain", 1), ("noisy", 0)]
    assert spec.world == WorldSpec(drives=5, frames=4, labeled_drives=1, image_size=(8, 16), sides=("l",))
    assert spec.source["variants"] == {"plain": None, "noisy": {"generations": 0}}  # study.json keeps it as given


@pytest.mark.parametrize("change, message", [
    ({"foo": 1}, "study: unknown keys ['foo']; valid keys are ['base', 'comparisons', 'data', 'generations', "),
    ({"variants": {"a": {"sett": {}}}}, "study: variant 'a': unknown keys ['sett']; valid keys are generations, set"),
    ({"variants": {}}, "study: variants must be a non-empty mapping"),
    ({"variants": ["a"]}, "study: variants must be a non-empty mapping"),
    ({"variants": {"a/b": {}}}, "study: variant name 'a/b' must be non-empty and contain no '/'"),
    ({"variants": {"a": {"generations": "2"}}}, "study: variants.a.generations: expected an integer, got '2'"),
    ({"generations": 1.5}, "study: generations: expected an integer, got 1.5"),
    ({"base": 3}, "study: base: expected a config preset name, a config file or a mapping of sections, got 3"),
    ({"rows": {"a/gen0": 1}}, "study: rows.a/gen0: expected a string, got 1"),
    ({"data": {"path": "x", "wrld": {}}}, "study: data: unknown keys ['wrld']; valid keys are ['path', 'world']"),
    ({"data": {"world": {"drives": 5}}}, "study: data.world: needs drives, frames, labeled_drives, image_size"),
    ({"data": {"world": {**WORLD, "part": "x"}}}, "study: data.world: unknown keys ['part']"),
    ({"data": {"world": {**WORLD, "partition": "x"}}}, "study: data.world.partition: expected 'drive' or 'frame'"),
    ({"data": {"world": {**WORLD, "sides": ["x"]}}}, "study: data.world.sides[0]: expected 'l' or 'r', got 'x'"),
    ({"comparisons": [{"a": "a/gen0"}]}, "study: comparisons[0]: needs b"),
    ({"comparisons": [{"a": "a/gen0", "b": "a/gen0", "c": 1}]}, "study: comparisons[0]: unknown keys ['c']"),
    ({"comparisons": [{"a": "a/gen5", "b": "a/gen0"}]}, "study: comparison 'a/gen5 − a/gen0' names 'a/gen5', not a model"),
])
def test_errors_name_the_key(change, message):
    with pytest.raises(ConfigError, match="^" + re.escape(message)):
        load_study({**OK, **change})


def test_data_replaces_an_unread_world():
    # --data (or data.path) leaves data.world unread, as before the schema
    spec = load_study({**OK, "data": {"world": {"drives": "many"}}}, data="prepared")
    assert str(spec.data_path) == "prepared" and spec.world is None


def test_print_config_shows_the_resolved_study(tmp_path, capsys):
    import yaml

    from mde.cli import main

    assert main(["study", "--config", "cpu-study", "--out", str(tmp_path / "s"), "--variants", "noisy",
                 "--set", "train.epochs=3", "--print-config"]) == 0
    d = yaml.safe_load(capsys.readouterr().out)
    assert d["base"]["train"]["epochs"] == 3 and "objective" in d["base"]["train"]  # every key, defaults included
    assert list(d["variants"]) == ["noisy"] and d["data"]["world"]["drives"] == 17
    assert d["rows"]["noisy/gen1"] == "Student-1" and d["comparisons"][0]["a"] == "noisy/gen1"
    assert not (tmp_path / "s").exists()  # nothing ran
