"""``mde study --jobs N``: seeds in parallel processes give what one process gives. Its own file so
that the suite's parallel workers (one file each) can run it beside tests/test_study.py's study."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from test_study import tiny_spec


def test_jobs_run_seeds_in_parallel_processes_with_the_same_results(tiny_data: Path, tmp_path: Path, full: bool):
    """--jobs 2 trains the two seeds in two processes: the same models, keys and metrics as one
    process (each seed's runs stay in order, sharing that seed's teacher). Full size: both
    variants (teacher + student per seed); by default the teacher-only variant (one model a seed)."""
    from mde.study.runner import StudyJob, run_study
    from mde.study.spec import load_study

    raw = tiny_spec(tiny_data)
    if not full:
        raw["variants"] = {"teacher-only": raw["variants"]["teacher-only"]}
    spec = load_study(raw)
    out = {}
    for jobs in (1, 2):
        out[jobs] = tmp_path / f"jobs{jobs}"
        s = run_study(StudyJob(spec=spec, seeds=[0, 1], out=out[jobs], progress=False, jobs=jobs))
        assert s["trained_now"] == (4 if full else 2)
    docs = {j: json.loads((out[j] / "study.json").read_text()) for j in out}
    assert [r["models"] for r in docs[1]["runs"]] == [r["models"] for r in docs[2]["runs"]]
    assert docs[1]["tables"][0]["per_seed"] == docs[2]["tables"][0]["per_seed"]
    with pytest.raises(ValueError, match="callbacks"):
        from mde.train.runtime import Callbacks

        run_study(StudyJob(spec=spec, seeds=[0, 1], out=tmp_path / "cb", progress=False, jobs=2,
                           callbacks=Callbacks(on_step=lambda s, l: None)))
    assert not (tmp_path / "cb").exists()  # refused before anything is written
