"""The checkpoint metadata schema (mde.format.checkpoint_meta): each field's bad value is an
InputError naming the file and the field, with a short message; good metadata passes unchanged."""

from __future__ import annotations

import copy
import json

import pytest

pytest.importorskip("pydantic")

from mde.errors import EXIT_BAD_INPUT, InputError  # noqa: E402
from mde.format.checkpoint_meta import (  # noqa: E402
    MAX_INPUT_PIXELS,
    check_model_meta,
    check_resume_meta,
    check_run_identity,
)

WHERE = "runs/x/checkpoint.safetensors"


def model_meta() -> dict:
    return {"format": "mde-train-checkpoint", "version": 2, "model_config": {"name": "effnet-b0-wasp"},
            "model": {"w": [0.0]}, "input_size": [256, 512], "name": "Teacher", "generation": 0,
            "train_data": "GT", "anything": {"else": [1, 2]}}


def resume_meta() -> dict:
    return {"epoch": 3, "batch": 0, "step": 120, "epoch_loss": [1.5, 4, 0], "epoch_terms": {"smooth": 0.25},
            "history": [{"epoch": 0, "loss": 1.0}], "optimizer": {"state": {}, "param_groups": [{"lr": 1e-4}]},
            "scheduler": {"last_epoch": 3}, "rng": [{"python": [3, [1], None]}], "config": {"train": {}},
            "config_hash": "ab" * 32, "data_fingerprint": "cd" * 32, "complete": False}


HUGE = "x" * 10_000_000

MODEL_BAD = [
    ("model_config", "b7"), ("model_config", None), ("model", [1, 2]), ("input_size", None),
    ("input_size", [256]), ("input_size", [256, 512, 3]), ("input_size", ["256", "512"]),
    ("input_size", [256.0, 512.0]), ("input_size", [True, 512]), ("input_size", [1, 1]), ("input_size", [33, 64]),
    ("input_size", [0, 0]), ("input_size", [-32, 64]), ("input_size", [100_000, 100_000]),
    ("input_size", [4096, 4128]), ("input_size", HUGE), ("generation", "x"), ("generation", -1),
    ("generation", 10_000), ("generation", 1.0), ("generation", True), ("name", {"a": 1}), ("name", 3),
    ("train_data", ["GT"]),
]


@pytest.mark.parametrize("field,value", MODEL_BAD)
def test_each_bad_model_field_is_named(field, value):
    meta = model_meta()
    meta[field] = value
    with pytest.raises(InputError) as e:
        check_model_meta(meta, WHERE)
    msg = str(e.value)
    assert msg.startswith(f"{WHERE}: {field} must be ") and e.value.exit_code == EXIT_BAD_INPUT
    assert len(msg) < 400, msg  # a huge value is cut, never repr'd whole


@pytest.mark.parametrize("field", ["model_config", "model", "input_size"])
def test_a_missing_required_model_field_is_named(field):
    meta = model_meta()
    del meta[field]
    with pytest.raises(InputError, match=f"{WHERE}: {field} is missing"):
        check_model_meta(meta, WHERE)


def test_the_input_size_limit_is_inclusive_and_the_optional_fields_may_be_null():
    meta = model_meta()
    meta["input_size"] = [4096, MAX_INPUT_PIXELS // 4096]
    meta.update(generation=None, name=None, train_data=None)
    check_model_meta(meta, WHERE)
    for k in ("generation", "name", "train_data"):
        del meta[k]
    assert check_model_meta(meta, WHERE).generation is None
    assert check_model_meta({**meta, "input_size": (32, 32), "generation": 9999}, WHERE).input_size == (32, 32)


RESUME_BAD = [
    ("epoch", "x"), ("epoch", -1), ("epoch", 2 ** 53), ("epoch", 1.0), ("batch", 1.5), ("batch", None),
    ("step", True), ("step", HUGE), ("epoch_loss", "xyz"), ("epoch_loss", [1.0, 2]), ("epoch_loss", [1.0, 2, 3, 4]),
    ("epoch_loss", ["a", 1, 0]), ("epoch_loss", [1.0, -1, 0]), ("epoch_loss", [1.0, 1.5, 0]),
    ("epoch_loss", [True, 1, 0]), ("epoch_terms", [1]), ("epoch_terms", {"a": "b"}), ("history", {"a": 1}),
    ("history", [1, 2]), ("optimizer", 3), ("optimizer", {"state": {}}), ("optimizer", {"param_groups": []}),
    ("optimizer", {"state": [], "param_groups": []}), ("optimizer", {"state": {}, "param_groups": [3]}),
    ("scheduler", 3), ("rng", []), ("rng", {"python": 1}), ("rng", [1]), ("config", [1]),
    ("config_hash", 3), ("data_fingerprint", ["a"]), ("complete", "yes"), ("complete", 1),
]


@pytest.mark.parametrize("field,value", RESUME_BAD)
def test_each_bad_resume_field_is_named(field, value):
    meta = resume_meta()
    meta[field] = value
    with pytest.raises(InputError) as e:
        check_resume_meta(meta, WHERE)
    msg = str(e.value)
    assert msg.startswith(f"{WHERE}: resume field '{field}' must be "), msg
    assert len(msg) < 400, msg


@pytest.mark.parametrize("field", ["epoch", "batch", "step", "epoch_loss", "optimizer", "scheduler", "rng"])
def test_a_missing_resume_field_is_named(field):
    meta = resume_meta()
    del meta[field]
    with pytest.raises(InputError, match=f"{WHERE}: resume field '{field}' is missing"):
        check_resume_meta(meta, WHERE)


def test_the_run_identity_is_checked_alone():
    """A checkpoint of another run may be discarded (restart_stale): only the identity is read
    before that, so its counters do not matter yet."""
    assert check_run_identity({"config_hash": "a", "step": "junk"}, WHERE).config_hash == "a"
    with pytest.raises(InputError, match="resume field 'config' must be a mapping"):
        check_run_identity({"config": [1]}, WHERE)


@pytest.mark.parametrize("value", [[1], "x", None, 3])
def test_a_checkpoint_that_is_no_mapping_is_refused(value):
    for check in (check_model_meta, check_resume_meta, check_run_identity):
        with pytest.raises(InputError, match="expected a dict"):
            check(value, WHERE)


def test_good_metadata_passes_unchanged():
    """Validation checks and never rewrites: the dict is not touched, and the schema's view
    of each field equals what the file says."""
    for meta, check in ((model_meta(), check_model_meta), (resume_meta(), check_resume_meta)):
        before = copy.deepcopy(meta)
        got = check(meta, WHERE)
        assert meta == before
        dumped = got.model_dump(by_alias=True)
        for k, v in before.items():
            assert json.loads(json.dumps(dumped[k])) == v, k


def test_a_saved_checkpoint_round_trips_through_the_schema_unchanged(tmp_path):
    torch = pytest.importorskip("torch")
    from mde.predictor import load_checkpoint
    from mde.format.checkpoint import load, save_atomic

    path = tmp_path / "checkpoint.safetensors"
    meta = {k: v for k, v in {**model_meta(), **resume_meta()}.items() if k not in ("model", "rng", "optimizer")}
    model = torch.nn.Linear(2, 1)
    opt = torch.optim.Adam(model.parameters())
    from mde.format.checkpoint import rng_state

    ck = {**meta, "model": model.state_dict(), "optimizer": opt.state_dict(), "rng": [rng_state()]}
    save_atomic(ck, path)
    back = load_checkpoint(path)
    full = load(path)
    check_resume_meta(full, path)
    for k, v in meta.items():
        assert back[k] == v, k
    assert torch.equal(back["model"]["weight"], model.weight)


def test_the_predictor_and_resume_readers_use_the_schema(tmp_path):
    """A bad field in a file on disk: load_predictor (evaluate, predict, pseudo-label, export)
    and find_resume (train --resume) both name the file and the field."""
    torch = pytest.importorskip("torch")
    from mde.predictor import load_predictor
    from mde.format.checkpoint import save_atomic

    path = tmp_path / "checkpoint.safetensors"
    save_atomic({**model_meta(), "model": {"w": torch.zeros(2)}, "generation": "x" * 5000}, path)
    with pytest.raises(InputError) as e:
        load_predictor(path)
    assert str(path) in str(e.value) and "generation must be" in str(e.value) and len(str(e.value)) < 300

    from mde.train import resume
    from mde.format.checkpoint import rng_state
    from mde.train.config import Config

    run, training = tmp_path / "run", Config().training_dict()
    run.mkdir()
    save_atomic({**model_meta(), "model": {"w": torch.zeros(2)}, "config": [1, 2]}, run / "checkpoint.safetensors")
    with pytest.raises(InputError, match="resume field 'config' must be a mapping"):
        resume.find_resume(run, training, "h", "f", resume=True, restart_stale=False, main=True, name="x")
    good = {**model_meta(), **resume_meta(), "model": {"w": torch.zeros(2)}, "rng": [rng_state()]}
    save_atomic({**good, "step": "many", "config_hash": "h", "data_fingerprint": "f"}, run / "checkpoint.safetensors")
    with pytest.raises(InputError, match="resume field 'step' must be a whole number"):
        resume.find_resume(run, training, "h", "f", resume=True, restart_stale=False, main=True, name="x")
    # another run's checkpoint with damaged counters is still discarded when asked to
    save_atomic({**good, "step": "many"}, run / "checkpoint.safetensors")
    assert resume.find_resume(run, training, "h", "f", resume=True, restart_stale=True, main=True, name="x") is None
