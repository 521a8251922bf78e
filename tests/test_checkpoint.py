"""Checkpoints are data (issue 15): the safetensors + JSON format, its determinism, the conversion of
the pickles of earlier versions, and a crafted pickle (a ``__reduce__`` payload that would create a
file) handed to every command that reads a checkpoint: a clear error, and the payload never runs.
"""

from __future__ import annotations

import io
import json
import pickle
import random
import warnings
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

pytestmark = [pytest.mark.filterwarnings("ignore::mde.model.wasp.WaspRateWarning"),
              # torch's note on reading a protocol-4 pickle (the crafted bare-pickle case)
              pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")]

from mde.cli import main as mde_main  # noqa: E402
from mde.errors import EXIT_BAD_INPUT, InputError  # noqa: E402
from mde.format import checkpoint as C  # noqa: E402

TINY = ["data.input_size=null", "train.epochs=1", "train.steps_per_epoch=2", "data.val_limit=4",
        "pseudo.batch_size=4", "pseudo.shard_rows=8", "train.progress=false",
        "iterate.student.train.epochs=1", "iterate.student.train.steps_per_epoch=2", "iterate.eval_protocols=[garg]"]


# --- fixtures: the old writer, a crafted pickle -------------------------------------------------


def _b0_training_objects():
    """A B0 with an Adam state and a LambdaLR, as the trainer holds them after one step."""
    from mde.model import ModelConfig, create_from_config

    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cfg = ModelConfig(name="effnet-b0-wasp").to_dict()
        model = create_from_config(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3, betas=(0.9, 0.999), eps=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda e: 0.5 ** e)
    model(torch.randn(2, 3, 32, 64)).mean().backward()
    opt.step()
    sched.step()
    assert all(torch.isfinite(v).all() for v in model.state_dict().values())  # equality checks need no NaN
    return cfg, model, opt, sched


def write_old_checkpoint(path: Path) -> dict:
    """What mde's format-1 writer (``torch.save`` of ``TrainState.to_checkpoint``) wrote: the same
    keys, with the RNG states as python's and numpy's own objects (tuples, a uint32 ndarray)."""
    cfg, model, opt, sched = _b0_training_objects()
    random.seed(1)
    np.random.seed(2)
    torch.manual_seed(3)
    ck = {
        "format": "mde-train-checkpoint", "version": 1, "mde_version": "0.1.0",
        "model_config": cfg, "model": model.state_dict(), "input_size": [32, 64],
        "name": "Teacher", "generation": 0, "train_data": "GT",
        "config": {"optim": {"lr": 0.001, "betas": [0.9, 0.999]}}, "config_hash": "c" * 64,
        "data_fingerprint": "d" * 64, "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
        "epoch": 1, "batch": 0, "step": 1, "epoch_loss": [0.0, 0, 0], "steps_per_epoch": 1, "world_size": 1,
        "history": [{"epoch": 1, "loss": 1.5, "val_abs_rel": float("nan")}], "complete": True,
        "rng": [{"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}],
    }
    buf = io.BytesIO()
    torch.save(ck, buf)
    path.write_bytes(buf.getvalue())
    return ck


class _Payload:
    """Unpickling this creates ``marker``: the stand-in for arbitrary code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def write_crafted(path: Path, marker: Path, kind: str = "torch") -> Path:
    """A checkpoint-looking pickle that runs its payload when loaded with weights_only=False."""
    obj = {"model_config": {"name": "effnet-b0-wasp"}, "model": {"w": torch.zeros(2)}, "input_size": [32, 64],
           "x": _Payload(marker)}
    if kind == "torch":
        torch.save(obj, path)
    else:
        path.write_bytes(pickle.dumps(obj))
    return path


def test_the_payload_is_live(tmp_path):
    """The crafted file is a real threat: an unsafe load runs it (so the tests below mean something)."""
    marker = tmp_path / "pwned"
    write_crafted(tmp_path / "c.pt", marker)
    torch.load(tmp_path / "c.pt", weights_only=False)
    assert marker.exists()


# --- format -------------------------------------------------------------------------------------


def test_round_trip_layout_and_bytes_independent_of_dict_order(tmp_path):
    from safetensors import safe_open

    cfg, model, opt, sched = _b0_training_objects()
    ck = {"model_config": cfg, "model": model.state_dict(), "input_size": [32, 64], "name": "T",
          "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "rng": [C.rng_state()],
          "history": [{"loss": 1.25, "epoch": 1}], "step": 1}
    sha = C.save_atomic(ck, tmp_path / "a.safetensors")
    back = C.load(tmp_path / "a.safetensors")
    assert back["format"] == C.FORMAT and back["version"] == C.VERSION
    assert back["model"].keys() == ck["model"].keys()
    assert all(torch.equal(back["model"][k], v) for k, v in ck["model"].items())
    for pid, entries in opt.state_dict()["state"].items():
        assert set(back["optimizer"]["state"][pid]) == set(entries)
        assert all(torch.equal(back["optimizer"]["state"][pid][n], v) for n, v in entries.items())
    assert back["scheduler"] == sched.state_dict() and back["history"] == ck["history"]
    # the restored states feed the objects they came from
    _, model2, opt2, sched2 = _b0_training_objects()
    model2.load_state_dict(back["model"])
    opt2.load_state_dict(back["optimizer"])
    sched2.load_state_dict(back["scheduler"])
    # the RNG states restore the streams
    C.set_rng_state(back["rng"][0])
    draws = (random.random(), np.random.random(), torch.rand(1).item())
    C.set_rng_state(ck["rng"][0])
    assert draws == (random.random(), np.random.random(), torch.rand(1).item())
    # a model-only read skips the resume tensors
    slim = C.load(tmp_path / "a.safetensors", resume_state=False)
    assert "optimizer" not in slim and "rng" not in slim and slim["model"].keys() == ck["model"].keys()
    # tensors in the table under structured names, the rest in one JSON string
    with safe_open(str(tmp_path / "a.safetensors"), framework="pt") as f:
        names = set(f.keys())
        meta = f.metadata()
    assert {"model/" + k for k in ck["model"]} <= names and "rng/0/torch" in names
    assert any(n.startswith("optimizer/state/0/") for n in names)
    assert list(meta) == ["mde"] and json.loads(meta["mde"])["name"] == "T"
    # the same content built in another key order gives the same bytes
    rev = {k: ck[k] for k in reversed(list(ck))}
    rev["model"] = {k: v for k, v in reversed(list(ck["model"].items()))}
    assert C.save_atomic(rev, tmp_path / "b.safetensors") == sha
    assert (tmp_path / "a.safetensors").read_bytes() == (tmp_path / "b.safetensors").read_bytes()


def test_a_header_length_with_low_byte_0x80_is_no_pickle(tmp_path):
    # A safetensors file starts with its header length (u64 LE); one length in 256 has the low
    # byte 0x80, the pickle PROTO opcode. The demo met one (Student-2's checkpoint refused as a
    # "torch pickle"); grow the metadata until the header length is such a one, then load it.
    cfg, model, opt, sched = _b0_training_objects()
    ck = {"model_config": cfg, "model": model.state_dict(), "input_size": [32, 64], "history": [], "step": 1}
    # The header grows a byte per name character (then is padded to 8): start the in-memory search
    # where the length reaches the next ...0x80, and write the file once, as saved.
    length0 = int.from_bytes(C.encode({**ck, "name": ""})[:8], "little")
    guess = (0x80 - length0) % 256
    for pad in range(max(0, guess - 8), guess + 9):
        if C.encode({**ck, "name": "S" * pad})[0] == 0x80:
            break
    else:
        pytest.fail(f"no header length with low byte 0x80 near name length {guess}")
    path = tmp_path / "c.safetensors"
    C.save_atomic({**ck, "name": "S" * pad}, path)
    head = path.read_bytes()[:16]
    assert head[0] == 0x80
    assert C.is_safetensors(head) and not C.is_pickle(head)
    assert C.load(path)["name"].startswith("S")
    # Pickles are still pickles: a bare pickle of protocols 2-5 and a torch.save zip.
    for proto in (2, 3, 4, 5):
        assert C.is_pickle(pickle.dumps({"a": 1}, protocol=proto)[:16])
    buf = io.BytesIO()
    torch.save({"a": torch.zeros(1)}, buf)
    assert C.is_pickle(buf.getvalue()[:16]) and not C.is_safetensors(buf.getvalue()[:16])


def test_channels_last_weights_are_stored_dense(tmp_path):
    """A channels_last model (train.channels_last on GPU) hands out non-contiguous weights."""
    conv = torch.nn.Conv2d(3, 4, 3).to(memory_format=torch.channels_last)
    assert not conv.weight.is_contiguous()
    C.save_atomic({"model_config": {}, "model": conv.state_dict()}, tmp_path / "cl.safetensors")
    back = C.load(tmp_path / "cl.safetensors")["model"]
    assert torch.equal(back["weight"], conv.weight) and back["weight"].is_contiguous()


def test_the_predictor_reads_a_checkpoint_whose_header_starts_with_0x80(tmp_path):
    """tools/chaos.py found it: a safetensors file starts with its header length (u64 LE), and
    when that length's low byte is 0x80 (one checkpoint in ~256: here iterate's gen2 step-4 state)
    the file was taken for a bare pickle, so resuming, evaluating or pseudo-labelling refused it."""
    from mde.predictor import load_predictor

    conv = torch.nn.Conv2d(3, 4, 3)
    for pad in range(0, 512):
        ck = {"model_config": {"name": "x"}, "model": conv.state_dict(), "pad": "p" * pad}
        data = C.encode(ck)
        if data[0] == 0x80:
            break
    else:
        pytest.fail("no padding gives a header length with low byte 0x80")
    path = tmp_path / "checkpoint.safetensors"
    C.save_atomic(ck, path)
    back = C.load(path)  # was: LegacyCheckpointError ("is a torch pickle")
    assert not C.is_pickle(data[:16]) and C.is_safetensors(data[:16])
    assert back["pad"] == "p" * pad and torch.equal(back["model"]["weight"], conv.weight)
    with pytest.raises(InputError) as e:  # past the format sniffing: the predictor reads it (and finds no real model)
        load_predictor(path)
    assert "pickle" not in str(e.value)
    # Pickles are still pickles.
    buf = io.BytesIO()
    torch.save({"a": 1}, buf)
    assert C.is_pickle(buf.getvalue()[:16]) and C.is_pickle(pickle.dumps({"a": 1}, protocol=4)[:16])
    assert C.is_pickle(pickle.dumps({"a": 1}, protocol=2)[:16])


def test_malformed_files_are_input_errors(tmp_path):
    from safetensors.torch import save_file

    cases = {
        "text": b"not a checkpoint at all",
        "truncated": (C.encode({"model_config": {}, "model": {"w": torch.zeros(3)}}))[:-5],
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(InputError, match=name):
            C.load(tmp_path / name)
    save_file({"w": torch.zeros(2)}, str(tmp_path / "plain.safetensors"))
    with pytest.raises(InputError, match="without mde metadata"):
        C.load(tmp_path / "plain.safetensors")
    save_file({"model/w": torch.zeros(2)}, str(tmp_path / "foreign.safetensors"),
              metadata={"mde": json.dumps({"format": "other", "model_config": {}})})
    with pytest.raises(InputError, match="malformed.*format is 'other'"):
        C.load(tmp_path / "foreign.safetensors")
    save_file({"model/w": torch.zeros(2)}, str(tmp_path / "future.safetensors"),
              metadata={"mde": json.dumps({"format": C.FORMAT, "version": C.VERSION + 1, "model_config": {}})})
    with pytest.raises(InputError, match="newer"):
        C.load(tmp_path / "future.safetensors")
    with pytest.raises(FileNotFoundError):
        C.load(tmp_path / "absent.safetensors")


# --- old checkpoints ----------------------------------------------------------------------------


def test_old_checkpoint_is_refused_with_the_conversion_command(tmp_path):
    from mde.predictor import load_predictor

    old = tmp_path / "checkpoint.pt"
    write_old_checkpoint(old)
    for read in (C.load, load_predictor):
        with pytest.raises(C.LegacyCheckpointError, match=r"checkpoint\.pt.*mde convert-checkpoint"):
            read(old)


def test_the_conversion_hint_for_a_pickle_named_safetensors_is_a_command_that_works(tmp_path, capsys):
    import re

    old = tmp_path / "model.safetensors"
    write_old_checkpoint(old)
    with pytest.raises(C.LegacyCheckpointError) as e:
        C.load(old)
    cmd = re.search(r"`mde (convert-checkpoint [^`]+)`", str(e.value)).group(1).split()
    assert cmd[1] == str(old) and cmd[2] != cmd[1]
    assert mde_main(cmd) == 0 and C.load(cmd[2])["model"]


def test_convert_old_checkpoint_keeps_weights_optimiser_and_rng(tmp_path, capsys):
    from mde.predictor import load_predictor
    from mde.train.state import TrainState

    old, new = tmp_path / "checkpoint.pt", tmp_path / "checkpoint.safetensors"
    ck = write_old_checkpoint(old)
    assert mde_main(["convert-checkpoint", str(old), str(new)]) == 0
    assert "converted" in capsys.readouterr().out
    got = C.load(new)
    assert all(torch.equal(got["model"][k], v) for k, v in ck["model"].items())
    for pid, entries in ck["optimizer"]["state"].items():
        assert all(torch.equal(got["optimizer"]["state"][pid][n], v) for n, v in entries.items())
    for k in ("model_config", "input_size", "name", "generation", "config_hash", "data_fingerprint", "step",
              "epoch", "scheduler"):
        assert got[k] == ck[k], k
    assert got["history"][0]["loss"] == 1.5 and np.isnan(got["history"][0]["val_abs_rel"])
    # the RNG streams continue where the old file left them
    C.set_rng_state(got["rng"][0])
    draws = (random.random(), np.random.random(), torch.rand(1).item())
    random.setstate(ck["rng"][0]["python"])
    np.random.set_state(ck["rng"][0]["numpy"])
    torch.set_rng_state(ck["rng"][0]["torch"])
    assert draws == (random.random(), np.random.random(), torch.rand(1).item())
    # a resume of the converted file restores the trainer's objects; it is a model file too
    _, model, opt, sched = _b0_training_objects()
    st = TrainState.from_checkpoint(got, model, opt, sched, rank=0)
    assert st.step == 1 and st.epoch == 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert load_predictor(new).input_size == (32, 64)
    # refusals: not a pickle, same file, missing
    assert mde_main(["convert-checkpoint", str(new), str(tmp_path / "x.safetensors")]) == EXIT_BAD_INPUT
    assert mde_main(["convert-checkpoint", str(old), str(old)]) == EXIT_BAD_INPUT
    assert mde_main(["convert-checkpoint", str(tmp_path / "absent.pt"), str(tmp_path / "y")]) == 3
    assert not (tmp_path / "x.safetensors").exists()


def test_train_refuses_to_start_beside_an_old_checkpoint(tiny_data, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    write_old_checkpoint(out / "checkpoint.pt")
    rc = mde_main(["train", "--data", str(tiny_data), "--out", str(out), "--config", "tiny",
                   *sum((["--set", s] for s in TINY), []), "--resume"])
    err = capsys.readouterr().err
    assert rc == EXIT_BAD_INPUT and "mde convert-checkpoint" in err and "checkpoint.pt" in err
    assert not (out / "checkpoint.safetensors").exists()


# --- a crafted checkpoint, for every command that reads one ---------------------------------------


def _sets() -> list[str]:
    return sum((["--set", s] for s in TINY), [])


@pytest.mark.parametrize("kind", ["torch", "pickle"])
def test_crafted_checkpoint_runs_nothing_in_any_command(tiny_data, tmp_path, capsys, kind):
    from PIL import Image

    marker = tmp_path / "pwned"
    crafted = write_crafted(tmp_path / "evil.pt", marker, kind)
    image = tmp_path / "frame.png"
    Image.fromarray(np.zeros((32, 64, 3), np.uint8)).save(image)

    def planted(sub: str) -> Path:
        """A run directory holding the crafted file under the checkpoint's name."""
        d = tmp_path / sub / "gen0" if sub == "iter" else tmp_path / sub
        d.mkdir(parents=True)
        (d / C.FILE_NAME).write_bytes(crafted.read_bytes())
        return tmp_path / sub

    commands = {
        "evaluate": ["evaluate", "--checkpoint", str(crafted), "--data", str(tiny_data), "--quiet"],
        "predict": ["predict", "--checkpoint", str(crafted), str(image), "--out", str(tmp_path / "pred")],
        "pseudo-label": ["pseudo-label", "--teacher", str(crafted), "--data", str(tiny_data),
                         "--out", str(tmp_path / "pseudo")],
        "train --resume": ["train", "--data", str(tiny_data), "--out", str(planted("train")), "--config", "tiny",
                           *_sets(), "--resume"],
        "iterate": ["iterate", "--data", str(tiny_data), "--out", str(planted("iter")), "--config", "tiny",
                    *_sets()],
        "convert-checkpoint": ["convert-checkpoint", str(crafted), str(tmp_path / "converted.safetensors")],
    }
    for name, argv in commands.items():
        rc = mde_main(argv)
        err = capsys.readouterr().err
        assert not marker.exists(), f"mde {name} ran the payload"
        assert rc == EXIT_BAD_INPUT, (name, err)
        assert "evil.pt" in err or C.FILE_NAME in err, (name, err)
        assert "pickle" in err or "refused" in err, (name, err)
    assert not (tmp_path / "converted.safetensors").exists()
    assert not (tmp_path / "pseudo" / "manifest.json").exists()


def test_convert_names_what_it_refused(tmp_path):
    from mde.train.convert import convert_checkpoint

    marker = tmp_path / "pwned"
    with pytest.raises(InputError, match=r"refused.*(builtins|io)\.open.*nothing in it was run"):
        convert_checkpoint(write_crafted(tmp_path / "evil.pt", marker), tmp_path / "out.safetensors")
    assert not marker.exists() and not (tmp_path / "out.safetensors").exists()


def test_encoder_weights_loader_refuses_a_crafted_pickle(tmp_path):
    from mde.model import create

    marker = tmp_path / "pwned"
    for name in ("evil.pth", "evil.safetensors"):  # by content, whatever the name says
        path = tmp_path / name
        path.write_bytes(pickle.dumps({"state_dict": {"w": _Payload(marker)}}))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with pytest.raises(InputError, match="refused"):
                create("effnet-b0-wasp", checkpoint=path)
        assert not marker.exists()


@pytest.mark.parametrize("field,value,says", [
    ("step", None, "'step'"), ("step", -1, "'step'"), ("epoch", "x", "'epoch'"), ("batch", 1.5, "'batch'"),
    ("epoch_loss", "xyz", "'epoch_loss'"), ("epoch_loss", [1.0, 2], "'epoch_loss'"),
    ("epoch_terms", [1], "'epoch_terms'"), ("history", {"a": 1}, "'history'"), ("rng", [], "'rng'"),
    ("rng", [{"python": "x", "numpy": 1, "torch": None}], "does not fit"),
    ("optimizer", {"state": {}}, "'optimizer'"),
    ("optimizer", {"state": {}, "param_groups": [{"params": [0, 1, 2, 3, 4, 5]}]}, "does not fit"),
    ("scheduler", 3, "'scheduler'"),
])
def test_a_resume_state_of_the_wrong_shape_is_refused_naming_the_field(field, value, says):
    from mde.errors import InputError
    from mde.train.state import TrainState

    def objects():
        model = torch.nn.Linear(2, 1)
        opt = torch.optim.Adam(model.parameters())
        return model, opt, torch.optim.lr_scheduler.LambdaLR(opt, lambda e: 1.0)

    model, opt, sched = objects()
    ck = {"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
          "epoch_loss": [0.5, 1, 0], "rng": [C.rng_state()], "epoch": 1, "batch": 0, "step": 3}
    st = TrainState.from_checkpoint(dict(ck), *objects(), rank=0, where="x/checkpoint.safetensors")
    assert (st.step, st.epoch, st.loss_n) == (3, 1, 1)
    ck[field] = value
    if value is None:
        del ck[field]
    with pytest.raises(InputError, match=says) as e:
        TrainState.from_checkpoint(ck, *objects(), rank=0, where="x/checkpoint.safetensors")
    assert "x/checkpoint.safetensors" in str(e.value)
