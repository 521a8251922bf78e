"""``mde study``: a grid of iterate variants × seeds, with paired differences and intervals."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from mde.errors import EXIT_OK, InputError
from mde.runlock import hold

# The preset names without importing the spec module (it loads the training config).
STUDY_PRESET_NAMES = ("cpu-study", "cpu-levers", "cpu-hybrid", "cpu-hybrid-frame", "cpu-hybrid-weights",
                      "thesis-study")

__all__ = ["add_study_arguments", "run_study_command"]

DESCRIPTION = """\
Run every variant of a study for every seed, each as an `mde iterate` run, and report what
the seeds say: per-seed tables, mean ± sd per model, and paired differences (A − B of the same
seed) with 95 % intervals: Noisy-Teacher − Teacher, Student-g − its teacher, Student-1 − the
equal-budget teacher (a teacher trained for the student's number of steps on the labeled frames
only), Student-2 − Student-1.

Models are shared: a teacher two variants configure identically is trained once per seed.
Resumable: rerun the same command; finished models are never recomputed, a changed variant is
a new run. Output: OUT/summary.md, OUT/study.json, OUT/plots/.

Presets: cpu-study (B0 64x128 on a synthetic world laid out 1 : 6, ~45 min for 3 seeds on
2 CPU cores), cpu-levers (the student levers of issue 13 on that world), cpu-hybrid and
cpu-hybrid-frame (stereo-hybrid teachers and students against their equal-budget controls, on a
two-camera world partitioned by drive or by frame), cpu-hybrid-weights (the one-seed probe of
loss.photometric_weight and loss.photometric_scales that chose the default), thesis-study (B7 at 256x512, the thesis's
schedule; needs --data and a GPU). --variants runs a subset of a study's variants.

examples:
  mde study --config cpu-study --seeds 0,1,2 --out studies/cpu
  mde study --config thesis-study --data data/ --seeds 0,1,2 --out studies/thesis
  mde study --config cpu-hybrid --variants lidar,hybrid --seeds 0,1 --jobs 2 --out studies/h
"""


def _seeds(text: str) -> list[int]:
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise InputError(f"--seeds {text!r}: expected comma-separated integers, e.g. 0,1,2") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise InputError(f"--seeds {text!r}: give at least one seed, each once")
    return seeds


def _command(a: argparse.Namespace) -> str:
    """The command line that regenerates this study (for its report)."""
    parts = ["mde study", "--config", str(a.config), "--seeds", a.seeds, "--out", str(a.out)]
    if getattr(a, "variants", None):
        parts += ["--variants", a.variants]
    if a.data is not None:
        parts += ["--data", str(a.data)]
    for s in a.set or []:
        parts += ["--set", s]
    return " ".join(shlex.quote(p) if p != "mde study" else p for p in parts)


def add_study_arguments(p: argparse.ArgumentParser) -> None:
    p.description = DESCRIPTION
    p.add_argument("--config", required=True,
                   help="study file (YAML/TOML/JSON) or preset: " + ", ".join(sorted(STUDY_PRESET_NAMES)))
    p.add_argument("--variants", default=None, metavar="A,B,...",
                   help="run only these variants of the study (default: all); the report covers "
                        "them and the comparisons between them")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds (default 0,1,2)")
    p.add_argument("--out", required=True, type=Path, help="study directory")
    p.add_argument("--data", type=Path, default=None,
                   help="prepared dataset (replaces the study's data section)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override on the base config of every variant (repeatable)")
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="seeds trained at once, each in its own process (default 1). On a CPU with "
                        "one torch thread per run (the cpu-* presets), --jobs 2 uses 2 cores")
    p.add_argument("--device", default=None)
    p.add_argument("--no-progress", dest="progress", action="store_false", default=None)
    p.add_argument("--print-config", action="store_true",
                   help="print the resolved study (the base config with every key, the variants, data, rows and "
                        "comparisons) as YAML, and exit")


def run_study_command(a: argparse.Namespace) -> int:
    from mde.study.runner import StudyJob, run_study
    from mde.study.spec import load_study
    from mde.train.runtime import Callbacks

    spec = load_study(a.config, data=a.data, overrides=a.set or None)
    if getattr(a, "variants", None):
        names = [x.strip() for x in a.variants.split(",") if x.strip()]
        if not names or len(set(names)) != len(names):
            raise InputError(f"--variants {a.variants!r}: give at least one variant name, each once")
        spec = spec.select(names)
    if getattr(a, "print_config", False):
        from mde.study.spec import dump_study

        print(dump_study(spec), end="")
        return EXIT_OK
    seeds = _seeds(a.seeds)
    if a.jobs < 1:
        raise InputError(f"--jobs {a.jobs}: give 1 or more")
    with hold(a.out, "mde study"):
        s = run_study(StudyJob(spec=spec, seeds=seeds, out=a.out, device=a.device, progress=a.progress, jobs=a.jobs,
                               callbacks=getattr(a, "callbacks", None) or Callbacks(), command=_command(a)))
    print(s["markdown"])
    print(f"summary: {s['summary_md']}; study.json: {s['study_json']}; plots: {', '.join(s['plots'])}\n"
          f"study finished in {s['seconds']:.0f} s ({s['trained_now']} model(s) trained by this call)")
    return EXIT_OK
