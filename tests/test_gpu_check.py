"""tools/gpu_check.py on CPU: the dry run (B0, 64x128, a few steps) runs every section and ends
with one JSON line; a section that raises, hangs or crashes is reported and the others still run.
The real check (B7 at 256x512 on CUDA) needs a GPU machine: tools/gpu_check.sh there."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tools" / "gpu_check.py"
KEYS = {"train_loader_samples_s", "train_synthetic_samples_s", "train_compile_samples_s", "train_compile_warmup_s",
        "pseudo_label_frames_s", "pseudo_label_bf16_frames_s", "iterate_smoke_ok", "train_stereo_samples_s",
        "train_stereo_monodepth_samples_s", "device", "torch_version",
        "errors", "sections", "loader_efficiency", "dry_run", "environment", "settings", "total_s"}


def run_check(tmp: Path, world: Path, *extra: str, faults: str = "") -> tuple[subprocess.CompletedProcess, dict]:
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "PYTHONWARNINGS": "ignore", "MDE_GPU_CHECK_FAULTS": faults}
    p = subprocess.run([sys.executable, str(SCRIPT), "--cpu-dry-run", "--world", str(world), "--work", str(tmp / "w"),
                        *extra], capture_output=True, text=True, env=env, timeout=600)
    return p, json.loads(p.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_dry_run_runs_every_section_and_ends_with_one_json_line(synthetic_world, tmp_path):
    p, doc = run_check(tmp_path, synthetic_world)
    assert p.returncode == 0, p.stderr[-3000:]
    assert KEYS <= set(doc), KEYS - set(doc)
    assert doc["errors"] == {}, doc["errors"]
    assert doc["dry_run"] is True and doc["device"] == "cpu" and doc["torch_version"]
    for k in ("train_loader_samples_s", "train_synthetic_samples_s", "train_compile_samples_s", "pseudo_label_frames_s",
              "train_stereo_samples_s", "train_stereo_monodepth_samples_s"):
        assert isinstance(doc[k], float) and doc[k] > 0, (k, doc[k])
    assert doc["pseudo_label_bf16_frames_s"] is None  # CUDA only
    assert doc["iterate_smoke_ok"] is True
    smoke = doc["sections"]["iterate_smoke"]
    assert [t["gt_variant"] for t in smoke["tables"]] == ["annotated", "velo_x"]  # both test GTs
    assert list(doc["sections"]) == ["data", "train_synthetic", "train_loader", "pseudo_label", "iterate_smoke",
                                     "train_stereo", "train_compile"]
    # one readable line per section above the JSON
    lines = p.stdout.strip().splitlines()
    assert len(lines) == 8 and all(line.split()[0] in doc["sections"] for line in lines[:-1])


def test_a_failing_hanging_or_crashing_section_leaves_the_others(synthetic_world, tmp_path):
    faults = "train_synthetic:raise,train_loader:hang,pseudo_label:crash"
    p, doc = run_check(tmp_path, synthetic_world, "--only", "train_synthetic", "--only", "train_loader",
                       "--only", "pseudo_label", "--only", "train_compile", "--section-timeout", "train_loader=10",
                       faults=faults)
    assert p.returncode == 1
    assert KEYS <= set(doc)
    err = doc["errors"]
    assert doc["sections"]["data"]["ok"] and "data" not in err  # added: the loader and labelling need it
    assert err["train_synthetic"] == "RuntimeError: injected fault in train_synthetic"
    assert err["train_loader"] == "timed out after 10 s"
    assert err["pseudo_label"].startswith("worker crashed (exit 139")
    assert "train_compile" not in err and doc["train_compile_samples_s"] > 0  # a fresh worker after the crash
    assert doc["train_synthetic_samples_s"] is None and doc["iterate_smoke_ok"] is False
    assert "iterate_smoke" not in doc["sections"]
    lines = p.stdout.strip().splitlines()
    assert [line.split()[0] for line in lines[:-1]] == ["data", "train_synthetic", "train_loader", "pseudo_label",
                                                        "train_compile"]
