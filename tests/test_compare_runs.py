"""tools/compare_runs.py: a clock reading is not a difference, a value is."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _tree(root: Path, *, weight: float, seconds: float, lr: float) -> None:
    from safetensors.numpy import save_file

    (root / "gen0").mkdir(parents=True)
    (root / "gen0" / "done.json").write_text(json.dumps({"step": 8, "seconds": seconds, "lr": lr}))
    save_file({"w": np.full((2, 2), weight, np.float32)}, str(root / "gen0" / "model.safetensors"),
              metadata={"mde": json.dumps({"time": seconds, "steps": 8})})
    (root / "results.md").write_text(f"| a | 0.25 |\ndemo finished in {seconds:.0f} s\n")


def _run(a: Path, b: Path) -> tuple[int, dict]:
    p = subprocess.run([sys.executable, str(ROOT / "tools" / "compare_runs.py"), str(a), str(b)],
                       capture_output=True, text=True, check=False)
    return p.returncode, json.loads(p.stdout.strip().splitlines()[-1])


def test_clock_readings_are_not_differences(tmp_path):
    _tree(tmp_path / "a", weight=1.0, seconds=12.0, lr=1e-3)
    _tree(tmp_path / "b", weight=1.0, seconds=30.0, lr=1e-3)
    rc, out = _run(tmp_path / "a", tmp_path / "b")
    assert rc == 0 and out["different"] == 0 and out["same_content"] == 3, out
    assert {"seconds", "time", "durations"} <= set(out["volatile_left_out"])


def test_a_value_or_a_tensor_is_a_difference(tmp_path):
    _tree(tmp_path / "a", weight=1.0, seconds=12.0, lr=1e-3)
    _tree(tmp_path / "b", weight=1.5, seconds=12.0, lr=5e-4)
    (tmp_path / "b" / "extra.txt").write_text("x")
    rc, out = _run(tmp_path / "a", tmp_path / "b")
    assert rc == 1 and out["only_b"] == 1
    assert set(out["differing"]) == {"gen0/done.json", "gen0/model.safetensors"}
