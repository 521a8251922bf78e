"""Running a stage's command for tools/chaos.py, killing its process group at a wall or CPU time,
and measuring what it used (wait4)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from chaos_world import ROOT, child_env


def _group_alive(pgid: int) -> bool:
    """Whether a process of group ``pgid`` that is not a zombie remains (from /proc)."""
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2:].split()  # state ppid pgrp ...
        if len(fields) > 2 and int(fields[2]) == pgid and fields[0] != "Z":
            return True
    return False


@dataclass
class RunOutcome:
    rc: int | None  # None: killed
    seconds: float  # wall time
    killed: bool
    cpu_s: float = 0.0  # user + system time of the process and the children it waited for
    first_write_s: float | None = None  # when a file other than the lock first appeared under ``watch``
    first_write_cpu_s: float | None = None  # the CPU time the run had used by then


def _has_output(d: Path | None) -> bool:
    if d is None or not d.is_dir():
        return False
    for _, _, files in os.walk(d):
        if any(f != ".mde.lock" for f in files):
            return True
    return False


_TICK = os.sysconf("SC_CLK_TCK")


def _cpu_of(pid: int) -> float:
    """CPU seconds (user + system, all threads, plus children it waited for) of a live process."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return 0.0
    f = stat[stat.rfind(")") + 2:].split()
    return (int(f[11]) + int(f[12]) + int(f[13]) + int(f[14])) / _TICK


def run_cmd(cmd: list[str], log: Path, *, kill_at: float | None = None, clock: str = "wall", timeout: float = 900.0,
            watch: Path | None = None) -> RunOutcome:
    """Run ``cmd`` in its own process group; SIGKILL the whole group once it has run ``kill_at``
    seconds (``clock="wall"``) or used ``kill_at`` CPU seconds (``clock="cpu"``), and wait until
    none of the group is left. Any run is killed after ``timeout`` wall seconds (rc 124). With
    ``watch``, note when (wall and CPU) the first output file appears there."""
    log.parent.mkdir(parents=True, exist_ok=True)
    first: float | None = None
    first_cpu: float | None = None
    killed = timed_out = False
    with log.open("w") as f:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, env=child_env(), stdout=f, stderr=subprocess.STDOUT, start_new_session=True,
                                cwd=str(ROOT))
        while True:  # wait4 rather than Popen.wait: the rusage is the CPU time it spent
            pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
            dt = time.perf_counter() - t0
            if pid:
                break
            if first is None and watch is not None and _has_output(watch):
                first, first_cpu = dt, _cpu_of(proc.pid)
            timed_out = dt >= timeout
            if kill_at is not None and not timed_out:
                killed = (dt if clock == "wall" else _cpu_of(proc.pid)) >= kill_at
            if killed or timed_out:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                pid, status, ru = os.wait4(proc.pid, 0)
                dt = time.perf_counter() - t0
                deadline = time.monotonic() + 30
                while _group_alive(proc.pid) and time.monotonic() < deadline:
                    time.sleep(0.02)
                break
            time.sleep(0.01)
        proc.returncode = os.waitstatus_to_exitcode(status)
    out = RunOutcome(proc.returncode, dt, killed=False, cpu_s=ru.ru_utime + ru.ru_stime, first_write_s=first,
                     first_write_cpu_s=first_cpu)
    if timed_out:
        out.rc = 124
    elif killed:
        out.rc, out.killed = None, True
    return out
