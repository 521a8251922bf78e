"""tools/chaos.py: the campaign's JSON line on the smallest settings, and its moving parts
(process-group SIGKILL, artefact normalisation) in process.

The full campaign (N ≥ 20 kills over prepare-kitti, train, pseudo-label and a 2-generation
iterate) takes ~15 minutes on 2 cores; the subprocess test here kills prepare-kitti only, which
has no torch import, so that it stays well under a minute.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "chaos.py"


def _load_tool():
    spec = importlib.util.spec_from_file_location("mde_chaos_tool", TOOL)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_two_kills_json_line(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, str(TOOL), "--kills", "2", "--seed", "3", "--preset", "micro",
                        "--stages", "prepare-kitti", "--work", str(tmp_path / "w")],
                       env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    last = p.stdout.strip().splitlines()[-1]
    s = json.loads(last)
    for k in ("kills", "survived", "artefacts_differing", "rerun_failures", "stray_files", "wasted_s_mean",
              "wasted_s_max", "wasted_cpu_s_mean", "wasted_cpu_s_max", "per_stage", "kill_rows"):
        assert k in s, k
    assert s["kills"] == 2 and s["survived"] == 2
    assert s["artefacts_differing"] == 0 and s["rerun_failures"] == 0
    assert set(s["per_stage"]) == {"prepare-kitti"} and s["per_stage"]["prepare-kitti"]["kills"] == 2
    assert s["per_stage"]["prepare-kitti"]["artefacts"] > 5
    for row in s["kill_rows"]:
        assert 0 < row["kill_at"] < row["ref_s"] and row["rerun_rc"] == 0 and row["differing"] == []
        assert abs(row["wasted_s"] - (row["killed_s"] + row["rerun_s"] - row["ref_s"])) < 0.05
        assert row["rerun_cpu_s"] > 0 and "wasted_cpu_s" in row
    assert "  #  stage" in p.stdout  # the table
    assert time.perf_counter() - t0 < 120


def test_kill_takes_the_whole_process_group(tmp_path):
    chaos = _load_tool()
    pidfile = tmp_path / "child.pid"
    # A parent that starts a long-lived child of its own, then waits.
    script = ("import subprocess, sys, time; "
              "c = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)']); "
              f"open({str(pidfile)!r}, 'w').write(str(c.pid)); time.sleep(60)")
    r = chaos.run_cmd([sys.executable, "-c", script], tmp_path / "log.txt", kill_at=1.5, timeout=30)
    assert r.killed and r.rc is None and 1.4 < r.seconds < 10
    child = int(pidfile.read_text())
    stat = Path(f"/proc/{child}/stat")
    assert not stat.exists() or stat.read_text().split(")")[-1].split()[0] == "Z", "the child outlived the kill"
    burn = "import time; t = time.process_time(); open('out.txt', 'w')\nwhile time.process_time() - t < 0.3: pass"
    (tmp_path / "w").mkdir()
    r = chaos.run_cmd([sys.executable, "-c", f"import os; os.chdir({str(tmp_path / 'w')!r})\n{burn}"],
                      tmp_path / "log2.txt", kill_at=20, timeout=30, watch=tmp_path / "w")
    assert not r.killed and r.rc == 0 and r.cpu_s >= 0.3 and r.first_write_s is not None
    assert chaos.run_cmd([sys.executable, "-c", "raise SystemExit(3)"], tmp_path / "log3.txt").rc == 3
    # The CPU clock: a process that sleeps first is killed only after it has used 0.3 s of CPU.
    r = chaos.run_cmd([sys.executable, "-c", "import time; time.sleep(1.0)\nwhile True: pass"], tmp_path / "log4.txt",
                      kill_at=0.3, clock="cpu", timeout=30)
    assert r.killed and r.seconds >= 1.2 and r.cpu_s >= 0.3
    assert chaos.run_cmd([sys.executable, "-c", "import time; time.sleep(60)"], tmp_path / "log5.txt",
                         timeout=0.5).rc == 124


def test_artefact_normalisation_and_comparison(tmp_path):
    chaos = _load_tool()
    a, b = tmp_path / "a", tmp_path / "b"
    for d, t, secs in ((a, 1.0, 3.2), (b, 2.0, 9.9)):
        (d / "gen0").mkdir(parents=True)
        (d / "prepare.json").write_text(json.dumps({"options": {"x": 1}, "created": t}))
        (d / "run.json").write_text(json.dumps({"created": t, "steps": {"train-0": {"seconds": secs, "steps": 8,
                                                                                     "resumed_from": [int(t)]}}}))
        (d / "gen0" / "scalars.csv").write_text(f"step,epoch,loss,lr,elapsed_s\n1,1,0.5,0.001,{secs}\n")
        (d / "gen0" / "train.json").write_text(json.dumps({"seconds": secs}))
        (d / ".mde.lock").write_text(str(t))
        (d / "gen0" / "checkpoint.safetensors").write_bytes(b"same")
    ra, rb = chaos.digests(a), chaos.digests(b)
    assert ".mde.lock" not in ra and "gen0/train.json" not in ra
    assert chaos.compare(ra, rb) == ([], [])
    (b / "gen0" / "checkpoint.safetensors").write_bytes(b"other")
    (b / "gen0" / "history.jsonl.tmp").write_text("")
    (b / "run.json").write_text(json.dumps({"created": 0, "steps": {"train-0": {"seconds": 1, "steps": 7}}}))
    differing, stray = chaos.compare(ra, chaos.digests(b))
    assert differing == ["gen0/checkpoint.safetensors", "run.json"] and stray == ["gen0/history.jsonl.tmp"]
    (b / "prepare.json").unlink()
    assert "prepare.json" in chaos.compare(ra, chaos.digests(b))[0]  # missing counts as differing


def test_plan_is_seeded_balanced_and_inside_the_reference_time():
    chaos = _load_tool()
    secs = {"prepare-kitti": 2.0, "train": 20.0, "pseudo-label": 10.0, "iterate": 50.0}
    ref = {s: chaos.Reference(seconds=t, cpu_s=t / 4, first_write_s=t / 2, first_write_cpu_s=t / 8, digests={})
           for s, t in secs.items()}
    k1 = chaos.plan_kills(20, 0, list(chaos.STAGES), ref)
    k2 = chaos.plan_kills(20, 0, list(chaos.STAGES), ref)
    assert [(k.stage, k.kill_at) for k in k1] == [(k.stage, k.kill_at) for k in k2]
    assert all(sum(k.stage == s for k in k1) == 5 for s in chaos.STAGES)
    assert all(0 < k.kill_at < secs[k.stage] for k in k1)
    assert [(k.stage, k.kill_at) for k in chaos.plan_kills(20, 1, list(chaos.STAGES), ref)] != \
        [(k.stage, k.kill_at) for k in k1]
    assert all(secs[k.stage] / 2 < k.kill_at < secs[k.stage]
               for k in chaos.plan_kills(40, 0, list(chaos.STAGES), ref, window="work"))
    assert all(secs[k.stage] / 8 < k.kill_at < secs[k.stage] / 4 and k.clock == "cpu"
               for k in chaos.plan_kills(40, 0, list(chaos.STAGES), ref, window="work", clock="cpu"))
