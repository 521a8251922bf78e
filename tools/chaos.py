#!/usr/bin/env python
"""Chaos campaign: seeded SIGKILLs across mde's resumable jobs, each followed by a rerun.

On a tiny synthetic world (built once under WORK/world) every stage runs once uninterrupted as
the reference, then N times killed at a random moment and rerun to completion:

    prepare-kitti   world → labeled / unlabeled / val / test shards
    train           the teacher, on the reference's shards (``--resume``, see below)
    pseudo-label    the reference teacher over the reference's unlabeled split
    iterate         teacher → pseudo-labels → 2 noisy students → test metrics (``--generations 2``)

For each kill: the stage's command starts in a fresh output directory, its process group gets
SIGKILL at a time drawn uniformly from (0, the reference's wall time), the same command is rerun
(it must exit 0), and every artefact is compared with the reference's (sha256). Wasted
recomputation = (time of the killed run + time of the rerun) − the reference's time, in wall
time and in CPU time (user + system, from wait4): wall time on a busy shared machine is noisy
(a rerun that meets more load than the reference did looks wasteful), CPU time much less so.
A kill before the run's first output file (imports, model set-up: most of a tiny run) only
tests a fresh start and the lock takeover; ``--window work`` draws kill times from (the
reference's first output, its end) instead, to put every kill into the writing phase. Kill
times are wall seconds; with ``--clock cpu`` they are CPU seconds the run has used, drawn from
the reference's CPU time (polled from /proc), so that a kill lands at the same point of the work
however busy the machine is (with wall times, a run that meets less load than its reference
finishes before a late kill time: counted as "finished-first").

Each trial runs in the same path as its reference (WORK/run/STAGE; the reference then moves to
WORK/ref/STAGE and serves as the input of later stages), so artefacts that record their own
paths (iterate's done.json, results.json, config.json) compare byte for byte. Stages are drawn
balanced: the kills cycle through the chosen stages in a seeded shuffled order. Shard metadata
is made reproducible with ``SOURCE_DATE_EPOCH``. ``mde train`` refuses an output directory that
already holds a checkpoint unless ``--resume`` is given, so the train command carries
``--resume`` in both the killed run and the rerun (harmless on a fresh directory).

Compared: every file under the output directory (shards, manifests, checkpoints, histories,
configs, done markers, pseudo-label shards, metrics and results JSON, results.md, plots), except

    .mde.lock          the advisory run lock: holder pid and start time (removed on a clean exit)
    train.json         run facts by design (device, epoch wall times, steps resumed from)
    tb/, *.log         TensorBoard event files and logs carry wall-clock times
    prepare.json       compared with its "created" timestamp removed
    run.json           (iterate) compared without "created" and each step's "seconds" and
                       "resumed_from" (wall times; resumes)
    scalars.csv        compared without the elapsed_s column (wall time)

A reference file missing after the rerun, or differing, counts as a differing artefact; a file
that the reference lacks (e.g. a temp file left behind) is reported as a stray file.

The output is a table (one row per kill), a summary, and as the last line one JSON object.

    PYTHONPATH=. .venv/bin/python tools/chaos.py --kills 20 --seed 0
    PYTHONPATH=. .venv/bin/python tools/chaos.py --kills 20 --seed 1 --window work --clock cpu
    PYTHONPATH=. .venv/bin/python tools/chaos.py --kills 2 --preset micro --stages prepare-kitti,train
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import statistics
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))  # its other modules, also when loaded by path (tests)

# Four jobs, one module each (kept out of the docstring, which is --help): the world and the
# commands (chaos_world.py), running and killing (chaos_run.py), the artefacts compared
# (chaos_artefacts.py), and the campaign here.
from chaos_artefacts import EXCLUDED, NORMALISED, compare, digests  # noqa: E402
from chaos_run import run_cmd  # noqa: E402
from chaos_world import PRESETS, Preset, build_world, command  # noqa: E402

STAGES = ("prepare-kitti", "train", "pseudo-label", "iterate")
NEEDS = {"prepare-kitti": (), "train": ("prepare-kitti",), "pseudo-label": ("prepare-kitti", "train"),
         "iterate": ("prepare-kitti",)}


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --- the campaign --------------------------------------------------------------------------------


@dataclass
class Reference:
    seconds: float
    cpu_s: float
    first_write_s: float  # when its first output file appeared (before: imports, model set-up)
    first_write_cpu_s: float  # the CPU time it had used by then
    digests: dict[str, str]

    def span(self, clock: str) -> float:
        return self.seconds if clock == "wall" else self.cpu_s

    def first(self, clock: str) -> float:
        return self.first_write_s if clock == "wall" else self.first_write_cpu_s


@dataclass
class Kill:
    n: int
    stage: str
    kill_at: float  # seconds of the clock below
    ref_s: float
    ref_cpu_s: float
    clock: str = "wall"  # wall: kill after kill_at seconds; cpu: once the run has used kill_at CPU seconds
    phase: str = ""  # nothing-written / mid-run / finished-first
    done_at_kill: int = 0  # reference artefacts already final when killed
    artefacts: int = 0
    killed_s: float = 0.0
    killed_cpu_s: float = 0.0
    rerun_rc: int = -1
    rerun_s: float = 0.0
    rerun_cpu_s: float = 0.0
    differing: list[str] = field(default_factory=list)
    stray: list[str] = field(default_factory=list)
    wasted_s: float = 0.0  # wall: killed run + rerun − reference
    wasted_cpu_s: float = 0.0  # the same in CPU time (less sensitive to a busy machine)
    log_tail: str = ""

    @property
    def survived(self) -> bool:
        return self.rerun_rc == 0 and not self.differing


def reference(stage: str, work: Path, world: dict[str, Path], p: Preset, timeout: float) -> Reference:
    active, ref = work / "run" / stage, work / "ref" / stage
    shutil.rmtree(active, ignore_errors=True)
    shutil.rmtree(ref, ignore_errors=True)
    log = work / "logs" / f"ref-{stage}.log"
    r = run_cmd(command(stage, active, work, world, p), log, timeout=timeout, watch=active)
    if r.rc != 0:
        raise SystemExit(f"reference {stage} failed (exit {r.rc}); see {log}:\n{_tail(log)}")
    d = digests(active)
    ref.parent.mkdir(parents=True, exist_ok=True)
    active.rename(ref)
    return Reference(r.seconds, r.cpu_s, r.first_write_s if r.first_write_s is not None else 0.0,
                     r.first_write_cpu_s if r.first_write_cpu_s is not None else 0.0, d)


def _tail(p: Path, n: int = 2000) -> str:
    try:
        return p.read_text(errors="replace")[-n:]
    except OSError:
        return ""


def trial(k: Kill, work: Path, world: dict[str, Path], p: Preset, ref: dict[str, str], keep: bool,
          timeout: float) -> None:
    active = work / "run" / k.stage
    shutil.rmtree(active, ignore_errors=True)
    cmd = command(k.stage, active, work, world, p)
    logs = work / "logs"
    r = run_cmd(cmd, logs / f"{k.n:02d}-{k.stage}-killed.log", kill_at=k.kill_at, clock=k.clock,
                timeout=timeout)
    k.killed_s, k.killed_cpu_s = r.seconds, r.cpu_s
    at_kill = digests(active)
    k.artefacts = len(ref)
    k.done_at_kill = sum(1 for f, h in at_kill.items() if ref.get(f) == h)
    if not r.killed:
        k.phase = "finished-first" if r.rc == 0 else f"exit-{r.rc}-first"
    elif not at_kill:
        k.phase = "nothing-written"
    else:
        k.phase = "mid-run"
    rerun_log = logs / f"{k.n:02d}-{k.stage}-rerun.log"
    rr = run_cmd(cmd, rerun_log, timeout=timeout)
    k.rerun_rc, k.rerun_s, k.rerun_cpu_s = int(rr.rc if rr.rc is not None else -9), rr.seconds, rr.cpu_s
    if k.rerun_rc != 0:
        k.log_tail = _tail(rerun_log)
    k.differing, k.stray = compare(ref, digests(active))
    k.wasted_s = k.killed_s + k.rerun_s - k.ref_s
    k.wasted_cpu_s = k.killed_cpu_s + k.rerun_cpu_s - k.ref_cpu_s
    if keep:
        dest = work / "kills" / f"{k.n:02d}-{k.stage}"
        shutil.rmtree(dest, ignore_errors=True)
        dest.parent.mkdir(parents=True, exist_ok=True)
        active.rename(dest)
    else:
        shutil.rmtree(active, ignore_errors=True)


def plan_kills(n: int, seed: int, stages: list[str], refs: dict[str, Reference], window: str = "full",
               clock: str = "wall") -> list[Kill]:
    """Stages in a seeded shuffle of a balanced cycle; kill times uniform in (0, the reference's
    time), or with ``window="work"`` in (its first output, its time); times in wall seconds or,
    with ``clock="cpu"``, in CPU seconds used."""
    rng = random.Random(seed)
    order = [stages[i % len(stages)] for i in range(n)]
    rng.shuffle(order)
    kills = []
    for i, s in enumerate(order, 1):
        r = refs[s]
        lo = r.first(clock) if window == "work" else 0.0
        t = lo
        while t <= lo:
            t = rng.uniform(lo, r.span(clock))
        kills.append(Kill(n=i, stage=s, kill_at=round(t, 3), ref_s=r.seconds, ref_cpu_s=r.cpu_s, clock=clock))
    return kills


def _stats(xs: list[float]) -> dict[str, float | None]:
    if not xs:
        return {"mean": None, "max": None}
    return {"mean": round(statistics.fmean(xs), 2), "max": round(max(xs), 2)}


def _counts(ks: list[Kill]) -> dict[str, Any]:
    w, c = _stats([k.wasted_s for k in ks]), _stats([k.wasted_cpu_s for k in ks])
    return {
        "kills": len(ks), "survived": sum(k.survived for k in ks),
        "artefacts_differing": sum(len(k.differing) for k in ks),
        "rerun_failures": sum(k.rerun_rc != 0 for k in ks), "stray_files": sum(len(k.stray) for k in ks),
        "nothing_written": sum(k.phase == "nothing-written" for k in ks),
        "finished_first": sum(k.phase.endswith("-first") for k in ks),
        "wasted_s_mean": w["mean"], "wasted_s_max": w["max"],
        "wasted_cpu_s_mean": c["mean"], "wasted_cpu_s_max": c["max"],
    }


def summarise(kills: list[Kill], stages: list[str], refs: dict[str, Reference], seconds: float, seed: int,
              window: str, clock: str) -> dict[str, Any]:
    per: dict[str, Any] = {}
    for s in stages:
        r = refs[s]
        per[s] = {**_counts([k for k in kills if k.stage == s]), "reference_s": round(r.seconds, 2),
                  "reference_cpu_s": round(r.cpu_s, 2), "reference_first_write_s": round(r.first_write_s, 2),
                  "reference_first_write_cpu_s": round(r.first_write_cpu_s, 2),
                  "artefacts": len(r.digests)}
    return {**_counts(kills), "seed": seed, "window": window, "clock": clock, "seconds": round(seconds, 1),
            "per_stage": per}


def print_table(kills: list[Kill], clock: str = "wall") -> None:
    at, ref = ("kill at s", "ref s") if clock == "wall" else ("kill at cpu s", "ref cpu s")
    head = (f"{'#':>3}  {'stage':<13} {at:>13} {ref:>9}  {'phase':<15} {'final at kill':>13}  "
            f"{'rerun exit':>10} {'rerun s':>7}  {'differing':>9} {'stray':>5}  {'wasted s':>8} {'wasted cpu s':>12}")
    print(head)
    print("-" * len(head))
    for k in kills:
        r = k.ref_s if clock == "wall" else k.ref_cpu_s
        print(f"{k.n:>3}  {k.stage:<13} {k.kill_at:>13.2f} {r:>9.1f}  {k.phase:<15} "
              f"{f'{k.done_at_kill}/{k.artefacts}':>13}  {k.rerun_rc:>10} {k.rerun_s:>7.1f}  "
              f"{len(k.differing):>9} {len(k.stray):>5}  {k.wasted_s:>8.1f} {k.wasted_cpu_s:>12.1f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--kills", type=int, default=20, help="number of SIGKILLs (default 20)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the stage order and the kill times (default 0)")
    ap.add_argument("--work", type=Path, default=None,
                    help="work directory (default: a temporary one, removed at the end unless --keep)")
    ap.add_argument("--keep", action="store_true", help="keep every killed-and-rerun output dir (WORK/kills/) "
                    "and a temporary work directory")
    ap.add_argument("--stages", default=",".join(STAGES), help=f"comma-separated subset of {', '.join(STAGES)}")
    ap.add_argument("--preset", choices=sorted(PRESETS), default="tiny", help="world and schedule size (default tiny)")
    ap.add_argument("--window", choices=["full", "work"], default="full",
                    help="kill times uniform in (0, reference time) (full, default), or in (the reference's first "
                    "output file, reference time) (work: no kills during imports and set-up)")
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                    help="kill after a wall time drawn from the reference's wall time (default), or once the run "
                    "has used a CPU time drawn from the reference's CPU time (cpu: the kill lands at the same point "
                    "of the work whatever the load on a shared machine)")
    ap.add_argument("--world-seed", type=int, default=1, help="seed of the synthetic world (default 1)")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds any one command may run (default 900)")
    a = ap.parse_args(argv)
    stages = [s.strip() for s in a.stages.split(",") if s.strip()]
    bad = [s for s in stages if s not in STAGES]
    if bad or not stages:
        ap.error(f"--stages: unknown {', '.join(bad) or '(none given)'}; choose from {', '.join(STAGES)}")
    if a.kills < 0:
        ap.error("--kills must be ≥ 0")
    p = PRESETS[a.preset]
    t_start = time.perf_counter()
    temp = a.work is None
    work = Path(tempfile.mkdtemp(prefix="mde-chaos-")) if temp else a.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    try:
        say(f"[chaos] world ({p.drives} drives × {p.frames} frames) in {work / 'world'}")
        world = build_world(work, p, a.world_seed)
        needed = [s for s in STAGES if s in stages or any(s in NEEDS[t] for t in stages)]
        refs: dict[str, Reference] = {}
        for s in needed:
            r = refs[s] = reference(s, work, world, p, a.timeout)
            say(f"[chaos] reference {s}: {r.seconds:.1f} s (CPU {r.cpu_s:.1f} s, first output at "
                f"{r.first_write_s:.1f} s / CPU {r.first_write_cpu_s:.1f} s), {len(r.digests)} artefacts")
        kills = plan_kills(a.kills, a.seed, stages, refs, a.window, a.clock)
        for k in kills:
            trial(k, work, world, p, refs[k.stage].digests, a.keep, a.timeout)
            say(f"[chaos] kill {k.n}/{len(kills)} {k.stage} at {k.kill_at:.2f} {k.clock} s ({k.phase}): "
                f"rerun exit {k.rerun_rc}, "
                f"{len(k.differing)} differing, wasted {k.wasted_s:.1f} s (CPU {k.wasted_cpu_s:.1f} s)")
        seconds = time.perf_counter() - t_start
        summary = summarise(kills, stages, refs, seconds, a.seed, a.window, a.clock)
        print(f"chaos campaign: {len(kills)} SIGKILLs, seed {a.seed}, preset {a.preset}, window {a.window}, "
              f"clock {a.clock}, work {work}")
        print("reference (uninterrupted) runs: " + ", ".join(
            f"{s} {r.seconds:.1f} s (CPU {r.cpu_s:.1f} s, first output at {r.first_write_s:.1f} s / "
            f"CPU {r.first_write_cpu_s:.1f} s) / "
            f"{len(r.digests)} artefacts" for s, r in refs.items()))
        print()
        print_table(kills, a.clock)
        print()
        print(f"survived {summary['survived']}/{summary['kills']}; artefacts differing from the uninterrupted run: "
              f"{summary['artefacts_differing']}; rerun failures: {summary['rerun_failures']}; "
              f"stray files: {summary['stray_files']}")
        print(f"kills before anything was written: {summary['nothing_written']}; runs that finished before their "
              f"kill time: {summary['finished_first']} (both counted)")
        print("wasted recomputation per kill (killed run + rerun − reference): "
              f"wall mean {summary['wasted_s_mean']} s, "
              f"max {summary['wasted_s_max']} s; CPU mean {summary['wasted_cpu_s_mean']} s, "
              f"max {summary['wasted_cpu_s_max']} s")
        for s, v in summary["per_stage"].items():
            print(f"  {s:<13} {v['kills']:>2} kills, survived {v['survived']}, differing {v['artefacts_differing']}, "
                  f"wasted wall mean {v['wasted_s_mean']} s max {v['wasted_s_max']} s, CPU mean "
                  f"{v['wasted_cpu_s_mean']} s max {v['wasted_cpu_s_max']} s (reference {v['reference_s']} s, "
                  f"CPU {v['reference_cpu_s']} s)")
        for k in kills:
            if k.differing or k.stray or k.rerun_rc != 0:
                print(f"kill {k.n} ({k.stage} at {k.kill_at:.2f} {k.clock} s): rerun exit {k.rerun_rc}; "
                      f"differing {k.differing[:10]}; stray {k.stray[:10]}")
                if k.log_tail:
                    print("  rerun log tail:\n" + "\n".join("    " + line for line in k.log_tail.splitlines()[-15:]))
        print("excluded from the comparison: " + "; ".join(f"{k} ({v})" for k, v in EXCLUDED.items()))
        print("compared normalised: " + "; ".join(f"{k} {v}" for k, v in NORMALISED.items()))
        print(f"campaign wall time {seconds:.0f} s")
        summary["kill_rows"] = [{k2: round(v, 2) if isinstance(v, float) else v for k2, v in asdict(k).items()
                                 if k2 != "log_tail"} for k in kills]
        print(json.dumps(summary, sort_keys=False))
        return 0 if summary["survived"] == summary["kills"] else 1
    finally:
        if temp and not a.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
