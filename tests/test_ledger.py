"""The run ledger (mde.format.ledger): run.json and the done markers are written byte for byte as
mde always wrote them, a bad one is an InputError naming the file and the field, and the one done
check (inputs agree, outputs hash as recorded) decides for iterate and study alike. The
per-generation config rule (mde.train.budget.generation_configs) makes each generation's config
once and agrees with the one-generation call."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mde.errors import InputError
from mde.format import json_text
from mde.format.ledger import EvalDone, PseudoDone, RunRecord, TrainDone, current, read_record, write_record

# what iterate wrote before the ledger was typed, key order and value types included
RUN = {"format": "mde-run", "version": 1, "mde_version": "0.1.0", "config": {"train": {"epochs": 2, "lr": 1e-3}},
       "run_hash": "ab" * 32, "data": "/d", "generations": 2,
       "steps": {"train-0": {"seconds": 1.25, "steps": 6, "resumed_from": [2, 3]}, "eval-0": {"seconds": 3}},
       "created": 1700000000.5}
TRAIN = {"step": "train", "generation": 0, "name": "Noisy-Teacher", "config_hash": "c" * 64,
         "data_fingerprint": "d" * 64, "checkpoint_sha256": "e" * 64, "steps": 6}
PSEUDO = {"step": "pseudo", "generation": 1, "teacher": "/r/gen0/checkpoint.safetensors", "teacher_sha256": "e" * 64,
          "fingerprint": "f" * 16, "manifest_sha256": "9" * 64}
EVAL = {"checkpoint_sha256": "e" * 64, "protocols": ["garg"], "splits": ["test-annotated", "test"],
        "results": [{"model": "Noisy-Teacher", "abs_rel": float("nan")}, {"model": "Noisy-Teacher"}]}


@pytest.mark.parametrize(("schema", "doc"), [(RunRecord, RUN), (TrainDone, TRAIN), (PseudoDone, PSEUDO),
                                             (EvalDone, EVAL), (RunRecord, {**RUN, "created": 1700000000})])
def test_records_read_and_write_the_bytes_mde_always_wrote(tmp_path: Path, schema, doc):
    old = tmp_path / "old.json"
    old.write_text(json_text(doc))
    rec = read_record(old, schema)
    assert rec is not None
    write_record(tmp_path / "new.json", rec)
    assert (tmp_path / "new.json").read_bytes() == old.read_bytes()
    # made in code with every field given: the same bytes too (what iterate writes)
    write_record(tmp_path / "made.json", schema(**doc))
    assert (tmp_path / "made.json").read_bytes() == old.read_bytes()


def test_a_missing_record_is_none_and_a_bad_one_names_file_and_field(tmp_path: Path):
    p = tmp_path / "done.json"
    assert read_record(p, TrainDone) is None
    cases = {
        json.dumps({**TRAIN, "checkpoint_sha256": 3}): "field 'checkpoint_sha256'",
        json.dumps({**TRAIN, "steps": "6"}): "field 'steps'",
        json.dumps({**TRAIN, "steps": True}): "field 'steps'",
        json.dumps({k: v for k, v in TRAIN.items() if k != "config_hash"}): "field 'config_hash' is missing",
        json.dumps({**TRAIN, "step": "pseudo"}): "field 'step'",
        "[1, 2]": "a JSON list, not an object",
        "{": "not JSON",
        "[" * 100000: "not JSON",
    }
    for text, want in cases.items():
        p.write_text(text)
        with pytest.raises(InputError, match="no TrainDone mde wrote") as e:
            read_record(p, TrainDone)
        assert str(p) in str(e.value) and want in str(e.value), str(e.value)
    (tmp_path / "run.json").write_text(json.dumps({**RUN, "version": 2}))
    with pytest.raises(InputError, match=r"field 'version'.*the steps' done markers keep the finished work"):
        read_record(tmp_path / "run.json", RunRecord)
    (tmp_path / "run.json").write_text(json.dumps({**RUN, "steps": {"train-0": 5}}))
    with pytest.raises(InputError, match=r"field 'steps.train-0'"):
        read_record(tmp_path / "run.json", RunRecord)


def test_an_earlier_metrics_json_reads_as_the_split_it_scored(tmp_path: Path):
    p = tmp_path / "metrics.json"
    p.write_text(json.dumps({"checkpoint_sha256": "e" * 64, "protocols": ["garg"],
                             "result": {"data_dir": "/d/test", "model": "Teacher"}}))
    rec = read_record(p, EvalDone)
    assert rec is not None and rec.splits == ["test"] and rec.results == [{"data_dir": "/d/test", "model": "Teacher"}]


def test_the_done_check_compares_inputs_then_outputs(tmp_path: Path):
    p = tmp_path / "done.json"
    asked: list[int] = []

    def outputs(sha: str | None):
        def f():
            asked.append(1)
            return None if sha is None else {"checkpoint_sha256": sha}
        return f

    inputs = {"config_hash": TRAIN["config_hash"], "data_fingerprint": TRAIN["data_fingerprint"]}
    assert current(p, TrainDone, inputs, outputs("e" * 64)) is None and not asked  # no marker
    p.write_text(json_text(TRAIN))
    assert current(p, TrainDone, {**inputs, "config_hash": "x"}, outputs("e" * 64)) is None
    assert not asked  # the outputs are hashed only once the inputs agree
    assert current(p, TrainDone, inputs, outputs(None)) is None  # an output missing
    assert current(p, TrainDone, inputs, outputs("0" * 64)) is None  # an output changed since
    rec = current(p, TrainDone, inputs, outputs("e" * 64))
    assert rec is not None and rec.steps == 6


def test_study_asks_the_same_check_with_the_hashes(tmp_path: Path):
    from mde.format import sha256_file
    from mde.study.runner import _is_done

    g = tmp_path / "model"
    g.mkdir()
    ck = g / "checkpoint.safetensors"
    ck.write_bytes(b"weights")
    sha = sha256_file(ck)
    (g / "done.json").write_text(json_text({**TRAIN, "checkpoint_sha256": sha}))
    assert not _is_done(g, TRAIN["config_hash"])  # no scores yet
    (g / "metrics.json").write_text(json_text({**EVAL, "checkpoint_sha256": sha}))
    assert _is_done(g, TRAIN["config_hash"])
    assert not _is_done(g, "another config")
    ck.write_bytes(b"other weights")  # the checkpoint is not the one trained and scored
    assert not _is_done(g, TRAIN["config_hash"])


@pytest.mark.parametrize("sets", [[], ["train.budget=steps"], ["iterate.teacher_budget=student"],
                                  ["iterate.teacher_budget=student", "train.budget=steps"],
                                  ["data.unlabeled_ratio=2", "loss.balance=source"]])
def test_generation_configs_make_each_generation_once_and_agree_with_one_at_a_time(monkeypatch, sets):
    from mde.train.budget import TrainRows, generation_config, generation_configs
    from mde.train.config import Config, load_config

    cfg = load_config("cpu-study", sets)
    rows = TrainRows(labeled=24, unlabeled=150)
    made: list[int] = []
    real = Config.for_generation
    monkeypatch.setattr(Config, "for_generation", lambda self, g: made.append(g) or real(self, g))
    plan = generation_configs(cfg, rows, 3)
    assert sorted(made) == [0, 1, 2, 3]
    monkeypatch.setattr(Config, "for_generation", real)
    for g, (gcfg, budget) in enumerate(plan):
        one, one_budget = generation_config(cfg, g, rows)
        assert one.hash() == gcfg.hash() and one_budget == budget, g
    assert [g for g, _ in enumerate(generation_configs(cfg, rows, 0))] == [0]
