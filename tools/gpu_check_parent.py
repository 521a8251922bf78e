"""The parent of tools/gpu_check.py: runs the sections in worker processes, each under its own
timeout and the run's time budget, a fresh worker after a failure, and words each result."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from gpu_check_worker import ENV_TAG, RESULT_TAG, START_TAG

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = Path(__file__).resolve().with_name("gpu_check.py")  # a worker is the script in --worker mode
NEEDS_DATA = ("train_loader", "pseudo_label", "iterate_smoke")
WORKER_START_S = 180.0  # a fresh worker's imports (torch, timm; slow on a busy machine)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class Worker:
    """A worker process running a list of sections; its stdout lines are read by a thread."""

    def __init__(self, names: list[str], s: dict[str, Any], work: Path, report_env: bool) -> None:
        import queue
        import threading

        self.err = tempfile.TemporaryFile(mode="w+")
        cmd = [sys.executable, str(SCRIPT), "--worker", ",".join(names), "--work", str(work),
               "--settings", json.dumps(s)] + (["--report-env"] if report_env else [])
        env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.err, text=True, env=env, cwd=ROOT,
                                     start_new_session=True)
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.env: dict[str, Any] | None = None
        self.ended = False
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def next_tagged(self, timeout: float) -> tuple[str, str] | None:
        """The next START/RESULT line as (tag, rest); None on timeout or when the worker ended."""
        import queue

        deadline = time.perf_counter() + timeout
        while True:
            left = deadline - time.perf_counter()
            if left <= 0:
                return None
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                return None
            if line is None:  # the worker closed its stdout: it ended
                self.ended = True
                return None
            if line.startswith(ENV_TAG):
                self.env = json.loads(line[len(ENV_TAG):])
                continue
            for tag in (START_TAG, RESULT_TAG):
                if line.startswith(tag):
                    return tag, line[len(tag):]
            print(line, file=sys.stderr, flush=True)  # anything else a section printed

    def stderr_tail(self, n: int = 1500) -> str:
        self.err.flush()
        self.err.seek(0)
        return self.err.read()[-n:]

    def stop(self) -> None:
        if self.proc.poll() is None:
            import signal

            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.proc.wait()


def run_sections(wanted: list[str], s: dict[str, Any], work: Path, budget_s: float, t_start: float,
                 on_result: Any = None) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """Run ``wanted`` in order in workers (a fresh one after each failure); every section gets a
    result: its own, or why it failed, timed out or was skipped. Also returns the environment the
    first worker reported (torch, device)."""
    results: dict[str, dict[str, Any]] = {}
    env: dict[str, Any] = {}

    def record(name: str, r: dict[str, Any]) -> None:
        results[name] = r
        if on_result is not None:
            on_result(name, r)

    pending = list(wanted)
    while pending:
        if "data" in results and not results["data"].get("ok"):
            for name in [x for x in pending if x in NEEDS_DATA]:
                record(name, {"ok": False, "error": "skipped: the data section failed", "seconds": 0.0})
            pending = [x for x in pending if x not in NEEDS_DATA]
            if not pending:
                break
        left = budget_s - (time.perf_counter() - t_start)
        if left < 10:
            for name in pending:
                record(name, {"ok": False, "error": f"skipped: time budget {budget_s:.0f} s spent", "seconds": 0.0})
            break
        w = Worker(pending, s, work, report_env=not env)
        log(f"[gpu_check] worker {w.proc.pid}: {', '.join(pending)}")
        try:
            started = w.next_tagged(min(WORKER_START_S, left))
            while started is not None and started[0] == START_TAG:
                name = started[1]
                t0 = time.perf_counter()
                left = budget_s - (t0 - t_start)
                if left < 10:
                    break  # the outer loop marks this and the rest as skipped
                limit = min(float(s["timeouts"][name]), left)
                log(f"[gpu_check] {name} (timeout {limit:.0f} s) ...")
                got = w.next_tagged(limit)
                pending.remove(name)
                if got is None:
                    if w.ended:
                        try:
                            code: int | None = w.proc.wait(timeout=10)
                        except subprocess.TimeoutExpired:
                            code = None
                        why = f"worker crashed (exit {code})"
                    else:
                        why = f"timed out after {limit:.0f} s"
                    w.stop()
                    record(name, {"ok": False, "error": why, "seconds": time.perf_counter() - t0,
                                  "stderr_tail": w.stderr_tail()})
                    break
                r = json.loads(got[1])
                r.pop("section", None)
                if not r.get("ok"):
                    r["stderr_tail"] = w.stderr_tail()
                record(name, r)
                if not r.get("ok"):
                    break
                started = w.next_tagged(30.0) if pending else None
            else:
                if pending and started is None:  # the worker never started the next section
                    name = pending.pop(0)
                    w.stop()
                    record(name, {"ok": False, "error": f"worker did not start it (exit {w.proc.poll()})",
                                  "seconds": 0.0, "stderr_tail": w.stderr_tail()})
        finally:
            w.stop()
            env = env or w.env or {}
    return results, env


def summary_line(name: str, r: dict[str, Any]) -> str:
    if not r.get("ok"):
        return f"{name:<16} FAILED ({r.get('seconds', 0):.0f} s): {r.get('error')}"
    if name == "data":
        return f"{name:<16} ok ({r['seconds']:.0f} s): {r['rows']}"
    if name == "train_stereo":
        def f(v: float | None) -> str:
            return "OOM" if v is None else f"{v:.1f}"
        return (f"{name:<16} {f(r['samples_s'])} samples/s {r['model']}, {f(r['monodepth_samples_s'])} "
                f"{r['monodepth_model']} (b{r['batch']} {r['size'][0]}x{r['size'][1]}, bf16 {'on' if r['bf16'] else 'off'})")
    if name.startswith("train_"):
        extra = f", warm-up (incl. compile) {r['warmup_s']:.0f} s" if r.get("compile") else ""
        mem = f", peak {r['peak_memory_gib']:.1f} GiB" if "peak_memory_gib" in r else ""
        return (f"{name:<16} {r['samples_s']:.1f} samples/s ({r['model']} b{r['batch']} {r['size'][0]}x{r['size'][1]}, "
                f"bf16 {'on' if r['bf16'] else 'off'}, channels_last {'on' if r['channels_last'] else 'off'}"
                f"{', compile ' + r['compile'] if r.get('compile') else ''}{extra}{mem})")
    if name == "pseudo_label":
        bf = f", bf16 {r['bf16_frames_s']:.1f}" if "bf16_frames_s" in r else ""
        return f"{name:<16} {r['frames_s']:.1f} frames/s fp32{bf} ({r['model']} b{r['batch']}, {r['frames']} frames)"
    if name == "iterate_smoke":
        return f"{name:<16} ok in {r['wall_s']:.0f} s; gen0 {r['train_facts_gen0']}; tables {r['tables']}"
    return f"{name:<16} ok"
