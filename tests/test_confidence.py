"""Pseudo-label confidence end to end (issue 13 item 1): MC-dropout confidences from the
teacher, the loader delivering them, and a student trained on the kept pixels."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from mde.cli import main  # noqa: E402
from mde.errors import InputError  # noqa: E402

SETS = ["data.input_size=null", "train.epochs=1", "train.steps_per_epoch=3", "data.val_limit=4", "train.log_every=1",
        "iterate.student.train.epochs=1", "iterate.student.train.steps_per_epoch=3", "pseudo.batch_size=4",
        "pseudo.shard_rows=8", "iterate.eval_protocols=[garg]", "pseudo.mc_passes=3"]


def sets(*extra: str) -> list[str]:
    return sum((["--set", s] for s in SETS + list(extra)), [])


@pytest.fixture(scope="module")
def mc_run(tiny_data, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("mc") / "run"
    rc = main(["iterate", "--data", str(tiny_data), "--out", str(run), "--config", "tiny", "--generations", "1",
               "--no-progress", *sets("pseudo.confidence=mc_dropout", "iterate.student.loss.confidence=keep")])
    assert rc == 0
    return run


def test_mc_dropout_labels_carry_confidence_and_the_student_trains_on_them(mc_run, tiny_data, tmp_path):
    from mde.format.pseudo import read_pseudo

    gen = mc_run / "gen1" / "pseudo"
    labels = read_pseudo(gen, confidence=True)
    assert labels and all(isinstance(v, tuple) for v in labels.values())
    conf = np.stack([c for _, c in labels.values()])
    assert 0 <= conf.min() and conf.max() <= 1 and conf.std() > 0  # not a constant
    man = json.loads((gen / "manifest.json").read_text())
    assert "3 passes with dropout on" in man["confidence"]
    assert man["labeling"]["confidence"] == {"kind": "mc_dropout", "passes": 3}
    # The student read them: its config asks for the kept pixels, and it finished.
    cfg = json.loads((mc_run / "gen1" / "config.json").read_text())
    assert cfg["config"]["loss"]["confidence"] == "keep"
    assert (mc_run / "gen1" / "metrics.json").is_file()
    # The label is the deterministic pass whatever the confidence kind, and MC confidences are
    # reproducible: relabelling with the same teacher gives the same bytes.
    teacher = mc_run / "gen0" / "checkpoint.safetensors"
    outs = {}
    for kind in ("flip", "mc_dropout", "mc_dropout"):
        out = tmp_path / f"{kind}-{len(outs)}"
        assert main(["pseudo-label", "--teacher", str(teacher), "--data", str(tiny_data), "--out", str(out),
                     "--config", "tiny", "--confidence", kind, "--no-progress",
                     *sets()]) == 0
        outs[out.name] = read_pseudo(out, confidence=True)
    a, b, c = outs.values()
    assert all(np.array_equal(a[k][0], b[k][0]) for k in a)  # same depth
    assert all(np.array_equal(b[k][1], c[k][1]) for k in b)  # same MC confidence
    assert any(not np.array_equal(a[k][1], b[k][1]) for k in a)  # flip ≠ MC


def test_mc_dropout_needs_a_teacher_with_dropout(tiny_data, tmp_path, capsys):
    run = tmp_path / "plain"
    assert main(["train", "--data", str(tiny_data), "--out", str(run), "--config", "tiny", "--no-progress",
                 *sets("model.noise=false")]) == 0
    capsys.readouterr()
    rc = main(["pseudo-label", "--teacher", str(run / "checkpoint.safetensors"), "--data", str(tiny_data),
               "--out", str(tmp_path / "gen"), "--config", "tiny", "--confidence", "mc_dropout", "--no-progress",
               *sets()])
    assert rc == InputError.exit_code
    assert "mc_dropout needs a teacher with dropout" in capsys.readouterr().err
    assert not (tmp_path / "gen" / "manifest.json").exists()
