"""``mde iterate`` and ``mde demo`` (mounted by mde.cli): their config from the same flags as
``mde train``.

Heavy imports (torch, timm) happen inside the run functions, so ``mde --help`` stays fast.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mde.errors import EXIT_OK
from mde.runlock import hold
from mde.train.cli import RUN_FLAGS, add_config, config_overlay, job_callbacks, need_dir, print_config, teardown

__all__ = ["add_iterate_arguments", "run_iterate", "add_demo_arguments", "run_demo", "ITERATE_FLAGS"]

ITERATE_DESCRIPTION = """\
The thesis's loop: train the teacher on DATA/labeled, pseudo-label DATA/unlabeled, train a
student from scratch with noise on labeled + pseudo-labeled frames, promote it, repeat
--generations times. RUN keeps every generation (gen0/, gen1/pseudo/, gen1/, ...), run.json,
results.md/json (Table 4.12 layout on DATA/test) and plots/. Rerunning resumes and never
recomputes a finished step.
"""

DEMO_DESCRIPTION = """\
End to end on CPU in minutes: make a synthetic KITTI-format world, prepare it (labeled frames
from a few drives, unlabeled from others, unseen test drives), run 2 generations of iterate
with a tiny B0 preset, print the table and write the plots. Resumable. The table shows the
loop runs and the numbers are sane; at this size it is no evidence for or against the method.
"""

ITERATE_FLAGS = {**RUN_FLAGS, "generations": "iterate.generations"}


# --- iterate ------------------------------------------------------------------------------------


def add_iterate_arguments(p: argparse.ArgumentParser) -> None:
    p.description = ITERATE_DESCRIPTION
    p.add_argument("--data", required=True, type=Path, help="prepared dataset (labeled/, unlabeled/, val/, test/)")
    p.add_argument("--out", required=True, type=Path, help="run directory")
    add_config(p, "thesis")
    p.add_argument("--generations", type=int, default=None,
                   help="student generations (= --set iterate.generations=N, default 2)")


def run_iterate(a: argparse.Namespace) -> int:
    from mde.loop.iterate import IterateJob, iterate
    from mde.train.config import load_config

    cfg = load_config(a.config, config_overlay(a, ITERATE_FLAGS))
    if a.print_config:
        print_config(cfg)
        return EXIT_OK
    need_dir(a.data, "--data")
    with hold(a.out, "mde iterate"):
        summary = iterate(IterateJob(config=cfg, data=a.data, out=a.out, callbacks=job_callbacks(a)))
    if summary:
        print(summary["markdown"])
        print(f"results: {summary['results_md']}; plots: {', '.join(summary['plots'])}")
    teardown()
    return EXIT_OK


# --- demo ---------------------------------------------------------------------------------------


def add_demo_arguments(p: argparse.ArgumentParser) -> None:
    p.description = DEMO_DESCRIPTION
    p.add_argument("--out", type=Path, default=Path("mde-demo"), help="work directory (default ./mde-demo)")
    p.add_argument("--seed", type=int, default=0, help="seed of the world and of training (default 0)")
    p.add_argument("--preset", choices=["tiny", "small"], default="tiny",
                   help="tiny: B0 64x128, ~5 min on 2 cores (default); small: B0 128x256, longer")
    p.add_argument("--device", default="auto")
    p.add_argument("--layout", choices=["kitti", "folder"], default="kitti",
                   help="render the world in KITTI's raw layout and run prepare-kitti (default), or in the "
                        "generic folder layout and run prepare-folder (docs/datasets.md)")
    p.add_argument("--no-progress", dest="progress", action="store_false")


def run_demo(a: argparse.Namespace) -> int:
    from mde.loop.demo import DEMO_NOTE
    from mde.loop.demo import run_demo as _run

    with hold(a.out, "mde demo"):
        s = _run(a.out, seed=a.seed, preset=a.preset, device=a.device, progress=a.progress,
                 layout=getattr(a, "layout", "kitti"))
    print(s["markdown"])
    print(DEMO_NOTE)
    print(f"\nresults: {s['results_md']}\nplots: {', '.join(s['plots'])}\n"
          f"demo finished in {s['seconds']:.0f} s (data {s['data_seconds']:.0f} s)")
    return EXIT_OK
