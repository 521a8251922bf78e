"""The hostile-input campaign (tools/hostile.py) at CI size: one case of every class through the
real CLI, judged as the full campaign judges (documented exit code, no traceback, nothing in the
canary tree opened or changed, no hang). The full campaign (~400 cases) is
`python tools/hostile.py`; its table is in docs/hostile.md."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_one_case_of_every_class_passes(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "tools" / "hostile.py"), "--per-class", "1", "--jobs", "2",
                          "--keep", str(tmp_path / "work"), "--json-out", str(tmp_path / "r.json")],
                         capture_output=True, text=True, timeout=1500, cwd=ROOT)
    figures = json.loads(out.stdout.strip().splitlines()[-1])
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert set(figures["classes"]) >= {"help", "checkpoint", "config", "manifest", "shard", "image", "kitti", "lock",
                                       "output", "signal", "disk-full",
                                       # the commands added later: prepare-folder, export, predict --folder / video / onnx
                                       "folder", "export", "predict-folder", "video", "onnx"}
    assert figures["cases"] == len(figures["classes"]) and figures["passed"] + figures["skipped"] == figures["cases"]
    for k in ("tracebacks", "escapes", "hangs", "undocumented_exit", "unexpected_exit"):
        assert figures[k] == 0, (k, out.stdout[-4000:])
    results = json.loads((tmp_path / "r.json").read_text())["results"]
    # the judge can fail: a case whose exit code is not its documented one is reported as such
    assert all(r["rc"] in r["codes"] for r in results if not r["skipped"])


def test_the_judge_sees_an_escape_and_a_wrong_exit_code(tmp_path):
    sys.path.insert(0, str(ROOT / "tools"))
    import hostile

    canary = tmp_path / "canary"
    canary.mkdir()
    (canary / "secret.txt").write_text("x")
    (tmp_path / "link").symlink_to(canary / "secret.txt")
    trace = tmp_path / "strace.txt"
    trace.write_text('101 openat(AT_FDCWD, "link", O_RDONLY|O_CLOEXEC) = 3\n'
                     f'101 openat(AT_FDCWD, "{canary}/nope", O_RDONLY) = -1 ENOENT (No such file or directory)\n'
                     '101 openat(AT_FDCWD, "/etc/hostname", O_RDONLY) = 3\n')
    hits = hostile.escapes_in(trace, tmp_path, canary)
    assert len(hits) == 1 and "secret.txt" in hits[0]  # the followed link, not the failed open
    r = hostile.Result("x", "y", 1, (2,), 0.0, 0.0, False, False, [])
    assert not r.ok
    r = hostile.Result("x", "y", 2, (2,), 0.0, 0.0, True, False, [])
    assert not r.ok  # a traceback fails even with the documented code
    assert hostile.Result("x", "y", 2, (2,), 0.0, 0.0, False, False, []).ok
