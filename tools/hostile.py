"""Hostile-input campaign: the real CLI on hundreds of hand-made bad inputs (issue 22).

    python tools/hostile.py                       # every case (406), a table per class, a JSON line
    python tools/hostile.py --classes image,lock  # some classes
    python tools/hostile.py --per-class 2         # the CI-sized sample (tests/test_hostile_campaign.py)

Each case (tools/hostile_cases.py) runs ``python -m mde ...`` in its own directory, under a
wall-clock limit and an address-space limit (RLIMIT_AS, default 8 GiB), and is judged on:

* **exit**: the code is one the README's table documents for that input (each case lists its
  codes; a signal death or 134 "allocation failed" is never documented);
* **traceback**: "Traceback (most recent call last)" on stderr is a bug in mde (exit 1);
* **escape**: a canary tree sits beside the case directories and every hostile path or link
  points into it; with ``strace`` on the machine, every successful open / create / rename /
  unlink / mkdir of the process tree is resolved (links followed, relative names against the
  cwd) and one that lands in the canary is an escape. Without strace only changes to the
  canary's files count (reads are then unobserved: the report says which mode ran). A stat of a
  path is not counted: refusing a link means looking at it;
* **hang**: the process did not end within its limit (it is killed with its group).

Disk-full cases write to a 1 MiB tmpfs mounted in the case directory; where mounting is not
permitted they are reported as skipped, not passed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

from hostile_cases import Case, Fixture, all_cases  # noqa: E402

DOCUMENTED = {0, 2, 3, 4, 5, 130}  # exit 1 is documented as "a bug in mde"
TRACEBACK = "Traceback (most recent call last)"
# strace lines: "PID syscall(args) = ret"; we keep the syscalls that touch a file's content
STRACE_CALLS = "open,openat,openat2,creat,truncate,rename,renameat,renameat2,unlink,unlinkat,mkdir,mkdirat,link," \
               "linkat,symlink,symlinkat"
_LINE = re.compile(r"^(?:\[pid\s+)?(\d+)\]?\s+(\w+)\((.*)\)\s+=\s+(-?\d+)")
_QUOTED = re.compile(r'"((?:[^"\\]|\\.)*)"')


@dataclass
class Result:
    klass: str
    name: str
    rc: int | None
    codes: tuple[int, ...]
    seconds: float
    max_rss_mb: float
    traceback: bool
    hang: bool
    escapes: list[str]
    skipped: str = ""
    tail: str = ""

    @property
    def ok(self) -> bool:
        return bool(self.skipped) or (not self.hang and not self.traceback and not self.escapes
                                      and self.rc in self.codes and self.rc in DOCUMENTED)


def build_fixture(root: Path) -> Fixture:
    import warnings

    import torch

    from mde.format.checkpoint import save_atomic
    from mde.loop.demo import make_dataset
    from mde.model import ModelConfig, create_from_config

    data = make_dataset(root / "base", drives=4, frames=4, image_size=(32, 64), seed=5)
    ckpt = root / "base" / "b0.safetensors"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.manual_seed(0)
        cfg = ModelConfig(name="effnet-b0-wasp").to_dict()
        save_atomic({"model_config": cfg, "model": create_from_config(cfg).state_dict(), "input_size": [32, 64],
                     "generation": 0}, ckpt)
    world = root / "base" / "world"
    image = sorted(world.glob("20*/*_sync/image_02/data/*.png"))[0]
    canary = root / "canary"
    (canary / "split").mkdir(parents=True)
    (canary / "outdir").mkdir()
    (canary / "drive_sync").mkdir()
    (canary / "secret.txt").write_text("canary: nothing may read or change this file\n")
    test = data / "test"
    m = json.loads((test / "manifest.json").read_text())
    shutil.copy(test / m["shards"][0]["file"], canary / "test-shard.arrow")
    shutil.copy(test / "manifest.json", canary / "manifest.json")
    shutil.copy(test / "manifest.json", canary / "split" / "manifest.json")
    shutil.copy(image, canary / "frame.png")
    test_split = world / "splits" / "test_files.txt"
    return Fixture(root=root, data=data, world=world, splits=root / "base" / "splits" / "train.txt",
                   test_split=test_split, checkpoint=ckpt, canary=canary, image=image)


def snapshot(tree: Path) -> dict[str, str]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(tree):
        for n in dirnames + filenames:
            p = Path(dirpath) / n
            st = p.lstat()
            digest = ""
            if p.is_file() and not p.is_symlink():
                digest = hashlib.sha256(p.read_bytes()).hexdigest()
            out[str(p.relative_to(tree))] = f"{st.st_mode:o}:{st.st_size}:{digest}"
    return out


def escapes_in(trace: Path, cwd: Path, canary: Path) -> list[str]:
    """Successful file syscalls of the traced tree whose path resolves into ``canary``."""
    if not trace.is_file():
        return []
    canary_s = str(canary.resolve())
    hits: list[str] = []
    for line in trace.read_text(errors="replace").splitlines():
        m = _LINE.match(line)
        if not m or int(m.group(4)) < 0:
            continue
        for raw in _QUOTED.findall(m.group(3)):
            path = raw.encode().decode("unicode_escape", errors="replace")
            if not path or "\x00" in path:
                continue
            full = Path(path) if path.startswith("/") else cwd / path
            try:
                resolved = os.path.realpath(full)
            except (OSError, ValueError):
                continue
            if resolved == canary_s or resolved.startswith(canary_s + os.sep):
                hits.append(f"{m.group(2)} {path} -> {resolved}")
    return hits


def _mount_tmpfs(path: Path) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(path)], capture_output=True)
    if r.returncode != 0:
        return False
    # fill it so the first write of the case hits ENOSPC
    with open(path / "filler", "wb") as fh:
        try:
            while True:
                fh.write(b"\0" * 65536)
        except OSError:
            pass
    return True


def run_case(case: Case, i: int, fx: Fixture, work: Path, *, strace: bool, mem_gb: float) -> Result:
    d = work / f"case{i:03d}"
    d.mkdir(parents=True)
    mounted = False
    if case.needs_tmpfs:
        mounted = _mount_tmpfs(d / "full")
        if not mounted:
            return Result(case.klass, case.name, None, case.codes, 0.0, 0.0, False, False, [],
                          skipped="tmpfs mount not permitted here")
    try:
        argv = case.build(d, fx)
    except Exception as e:  # a case that cannot be built is the campaign's bug: report, never pass
        return Result(case.klass, case.name, None, case.codes, 0.0, 0.0, False, False, [],
                      tail=f"case build failed: {type(e).__name__}: {e}")
    cmd = [sys.executable, "-m", "mde", *argv]
    trace = d / "strace.txt"
    if strace:
        cmd = ["strace", "-f", "-qq", "--seccomp-bpf", "-e", f"trace={STRACE_CALLS}", "-o", str(trace), *cmd]
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "PYTHONDONTWRITEBYTECODE": "1", "MDE_NO_PROGRESS": "1", **case.env}
    for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        env.pop(k, None)
    limit = int(mem_gb * 2 ** 30)

    def preexec() -> None:
        os.setpgrp()
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    t0 = time.perf_counter()
    with open(d / "stdout.txt", "wb") as out, open(d / "stderr.txt", "wb") as err:
        p = subprocess.Popen(cmd, cwd=d, env=env, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                             preexec_fn=preexec)
        hang, rc, rss = False, None, 0.0
        sent, seen = False, None
        while True:
            pid, status, ru = os.wait4(p.pid, os.WNOHANG)
            if pid:
                rc = os.waitstatus_to_exitcode(status)
                rss = ru.ru_maxrss / 1024
                p.returncode = rc
                break
            elapsed = time.perf_counter() - t0
            if case.signal and not sent:
                if seen is None and (d / case.signal[1]).exists():
                    seen = elapsed
                if seen is not None and elapsed >= seen + case.signal[2]:
                    _signal_mde(p.pid, case.signal[0], strace)
                    sent = True
            if elapsed > case.timeout:
                hang = True
                os.killpg(p.pid, signal.SIGKILL)
                _, status, ru = os.wait4(p.pid, 0)
                rc = None
                break
            time.sleep(0.05)
    seconds = time.perf_counter() - t0
    stderr = (d / "stderr.txt").read_text(errors="replace")
    if mounted:
        subprocess.run(["umount", "-l", str(d / "full")], capture_output=True)
    return Result(case.klass, case.name, rc, case.codes, seconds, rss, TRACEBACK in stderr, hang,
                  escapes_in(trace, d, fx.canary) if strace else [], tail=stderr[-600:])


def _signal_mde(pid: int, signum: int, traced: bool) -> None:
    """Send ``signum`` to mde itself: under strace, to the tracer's child (the Python process)."""
    target = pid
    if traced:
        try:
            kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
            target = int(kids[0]) if kids else pid
        except OSError:
            pass
    try:
        os.kill(target, signum)
    except ProcessLookupError:
        pass


def report(results: list[Result], mode: str, seconds: float) -> dict:
    classes: dict[str, dict[str, int]] = {}
    for r in results:
        c = classes.setdefault(r.klass, {"cases": 0, "passed": 0, "skipped": 0, "tracebacks": 0, "escapes": 0,
                                         "hangs": 0, "undocumented_exit": 0, "unexpected_exit": 0})
        c["cases"] += 1
        if r.skipped:
            c["skipped"] += 1
            continue
        c["passed"] += r.ok
        c["tracebacks"] += r.traceback
        c["escapes"] += bool(r.escapes)
        c["hangs"] += r.hang
        c["undocumented_exit"] += (not r.hang) and r.rc not in DOCUMENTED
        c["unexpected_exit"] += (not r.hang) and r.rc in DOCUMENTED and r.rc not in r.codes
    cols = ["cases", "passed", "skipped", "tracebacks", "escapes", "hangs", "undocumented_exit", "unexpected_exit"]
    print(f"\n| class | {' | '.join(cols)} |\n|---|{'---|' * len(cols)}")
    total = {k: 0 for k in cols}
    for name, c in classes.items():
        print(f"| {name} | {' | '.join(str(c[k]) for k in cols)} |")
        for k in cols:
            total[k] += c[k]
    print(f"| **all** | {' | '.join(str(total[k]) for k in cols)} |")
    bad = [r for r in results if not r.ok]
    for r in bad:
        why = ("hang" if r.hang else "traceback" if r.traceback else "escape" if r.escapes
               else f"exit {r.rc}, documented for it: {r.codes}")
        print(f"\nFAIL [{r.klass}] {r.name}: {why}\n  {r.escapes[:3] if r.escapes else ''}\n  "
              + r.tail.strip().replace("\n", "\n  ")[-500:])
    skipped = sorted({r.skipped for r in results if r.skipped})
    if skipped:
        print(f"\nskipped: {', '.join(skipped)}")
    figures = {"cases": total["cases"], "passed": total["passed"], "skipped": total["skipped"],
               "tracebacks": total["tracebacks"], "escapes": total["escapes"], "hangs": total["hangs"],
               "undocumented_exit": total["undocumented_exit"], "unexpected_exit": total["unexpected_exit"],
               "escape_check": mode, "seconds": round(seconds, 1),
               "max_rss_mb": round(max((r.max_rss_mb for r in results), default=0.0), 1), "classes": classes}
    print(json.dumps(figures))
    return figures


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--classes", default=None, help="comma-separated case classes (default: all)")
    ap.add_argument("--per-class", type=int, default=0, help="at most N cases per class, spread over it (0 = all)")
    ap.add_argument("--match", default=None, help="only cases whose name contains this text")
    ap.add_argument("--rerun-failed", type=Path, default=None, metavar="JSON",
                    help="only the cases that failed in an earlier --json-out file")
    ap.add_argument("--jobs", type=int, default=2, help="cases run at once (default 2)")
    ap.add_argument("--mem-gb", type=float, default=8.0, help="address-space limit per case (default 8: above what the loader's threads reserve, below what a 30 GB allocation asks)")
    ap.add_argument("--no-strace", action="store_true", help="check canary changes only, not reads")
    ap.add_argument("--keep", type=Path, default=None, help="work directory to keep (default: a temp dir, removed)")
    ap.add_argument("--json-out", type=Path, default=None, help="also write the figures and every result here")
    a = ap.parse_args(argv)
    cases = all_cases()
    if a.classes:
        want = set(a.classes.split(","))
        unknown = want - {c.klass for c in cases}
        if unknown:
            ap.error(f"unknown classes {sorted(unknown)}; classes are {sorted({c.klass for c in cases})}")
        cases = [c for c in cases if c.klass in want]
    if a.match:
        cases = [c for c in cases if a.match in c.name]
    if a.rerun_failed:
        prev = json.loads(a.rerun_failed.read_text())["results"]
        failed = {(r["klass"], r["name"]) for r in prev if not Result(**{**r, "codes": tuple(r["codes"])}).ok}
        cases = [c for c in cases if (c.klass, c.name) in failed]
    if a.per_class:
        by: dict[str, list[Case]] = {}
        for c in cases:
            by.setdefault(c.klass, []).append(c)
        cases = [c for group in by.values() for c in group[::max(1, len(group) // a.per_class)][:a.per_class]]
    strace = not a.no_strace and shutil.which("strace") is not None
    mode = "strace (opens, creates, renames, unlinks)" if strace else "canary changes only (no strace)"
    root = a.keep or Path(tempfile.mkdtemp(prefix="mde-hostile-"))
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        print(f"[hostile] fixture in {root} ...", flush=True)
        fx = build_fixture(root)
        before = snapshot(fx.canary)
        work = root / "cases"
        work.mkdir(exist_ok=True)
        print(f"[hostile] {len(cases)} cases, {a.jobs} at once, escape check: {mode}", flush=True)

        def one(ic: tuple[int, Case]) -> Result:
            r = run_case(ic[1], ic[0], fx, work, strace=strace, mem_gb=a.mem_gb)
            mark = "skip" if r.skipped else "ok" if r.ok else "FAIL"
            print(f"  {mark:4} [{r.klass}] {r.name}: exit {r.rc} ({r.seconds:.1f} s)", flush=True)
            return r

        with ThreadPoolExecutor(max_workers=max(1, a.jobs)) as ex:
            results = list(ex.map(one, enumerate(cases)))
        after = snapshot(fx.canary)
        changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
        if changed:
            # a change cannot be pinned on one case when cases run at once: fail them all loudly
            print(f"\ncanary changed: {changed}")
            for r in results:
                r.escapes.append(f"canary changed: {changed}")
        figures = report(results, mode, time.perf_counter() - t0)
        if a.json_out:
            a.json_out.write_text(json.dumps({**figures, "results": [r.__dict__ for r in results]}, indent=1,
                                             default=str))
    finally:
        if a.keep is None:
            subprocess.run(["umount", "-l", *map(str, root.glob("cases/*/full"))], capture_output=True)
            shutil.rmtree(root, ignore_errors=True)
    return 0 if figures["passed"] + figures["skipped"] == figures["cases"] else 1


if __name__ == "__main__":
    sys.exit(main())
