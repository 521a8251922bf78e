"""``mde train``, ``mde pseudo-label``, ``mde iterate`` and ``mde demo`` (mounted by mde.cli).

Heavy imports (torch, timm) happen inside the run functions, so ``mde --help`` stays fast.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mde.errors import EXIT_OK, MissingInputError
from mde.runlock import hold

__all__ = [
    "add_train_arguments", "run_train", "add_pseudo_arguments", "run_pseudo",
    "add_iterate_arguments", "run_iterate", "add_demo_arguments", "run_demo",
]

CONFIG_HELP = ("YAML/TOML config file, or a preset name: thesis (default: B7, noisy teacher), "
               "thesis-plain-teacher, thesis-plus, tiny, small, demo, cpu-study, modified-monodepth, "
               "modified-monodepth-aspp (the stereo objective, thesis Table 4.5), thesis-hybrid (lidar + stereo)")

TRAIN_DESCRIPTION = """\
Training on prepared shards (thesis schedule by default: Adam, lr 1e-4 halved every 10 epochs
from epoch 30, 50 epochs, batch 4). Supervised (the default): on DATA/labeled, plus
DATA/unlabeled with depth from --pseudo GEN_DIR when given. Validates on DATA/val each epoch.

Stereo (--set train.objective=stereo, or the presets modified-monodepth and
modified-monodepth-aspp, thesis Table 4.5): Monodepth's self-supervision from the stereo pairs
of every train split (prepare both cameras; e.g. --train-split monodepth --subset 0.333); a
monodepth-effnet-bN[-wasp] disparity model; val depth = fx*B/disparity with each date's
baseline from the raw calibration. Score it with `mde evaluate --stereo2015 DIR --table45`.

Hybrid (--objective hybrid, or --config thesis-hybrid): a depth model (effnet-bN-wasp) on SILog
of its depth target plus loss.photometric_weight x the stereo photometric term of the disparity
its depth implies (fx*B/Z, left view from the right one) and loss.smoothness_weight x edge-aware
smoothness; frames of data.stereo_splits (default DATA/unlabeled) add the stereo terms only.
Prepare both cameras. `mde train --print-config` lists every key with its default.

Writes OUT/checkpoint.safetensors (a model file `mde evaluate --checkpoint` reads, and the resume
state), OUT/history.jsonl, OUT/scalars.csv, OUT/config.json. Checkpoints are written every
epoch, every train.checkpoint_every steps and on SIGTERM/SIGINT; --resume continues from the
saved step. DDP: torchrun --standalone --nproc-per-node=G -m mde.cli train ...

Examples:
  mde train --data data/prepared --out runs/teacher --config thesis --set model.noise=true
  mde train --data data/prepared --out runs/t --config tiny --set train.epochs=3 --resume
  mde train --data data/monodepth --out runs/stereo-b7 --config modified-monodepth-aspp
"""

PSEUDO_DESCRIPTION = """\
Run a teacher checkpoint (eval mode, no noise, no augmentation) over every frame of
DATA/unlabeled at its stored size and write the depth as a pseudo-label generation:
OUT/pseudo-RRRRR-of-WWWWW-PPPPP.arrow shards (uint16 depth·256, keyed like the source rows)
and OUT/manifest.json. Resumable per shard; under torchrun each rank labels every W-th frame.
"""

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


# A command's own flags are sugar for --set: each names the config key it sets (argparse dest →
# key), so the config, and its hash, is the one record of what a run was asked to do.
RUN_FLAGS = {"device": "train.device", "progress": "train.progress"}
PSEUDO_FLAGS = {**RUN_FLAGS, "threads": "train.threads", "batch_size": "pseudo.batch_size",
                "shard_rows": "pseudo.shard_rows", "confidence": "pseudo.confidence",
                "compression": "pseudo.compression"}
ITERATE_FLAGS = {**RUN_FLAGS, "generations": "iterate.generations"}
TRAIN_FLAGS = {**RUN_FLAGS, "objective": "train.objective"}


def _add_config(p: argparse.ArgumentParser, default: str | None = None) -> None:
    p.add_argument("--config", default=default, help=CONFIG_HELP + (f" (default {default})" if default else ""))
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set train.epochs=3 (repeatable)")
    p.add_argument("--device", default=None, help="= --set train.device=...: auto (default), cpu, cuda, cuda:1 ...")
    p.add_argument("--no-progress", dest="progress", action="store_false", default=None,
                   help="no progress bars (= --set train.progress=false)")


def flag_overrides(a: argparse.Namespace, flags: dict[str, str]) -> dict[str, dict[str, object]]:
    """The flags given on the command line as the config overlay they stand for."""
    out: dict[str, dict[str, object]] = {}
    for dest, key in flags.items():
        value = getattr(a, dest, None)
        if value is not None:
            section, name = key.split(".")
            out.setdefault(section, {})[name] = value
    return out


def build_config(a: argparse.Namespace, flags: dict[str, str] = RUN_FLAGS):  # -> Config
    """--config ⊕ --set ⊕ the command's flags (a flag wins over a --set of the same key)."""
    from mde.train.config import deep_merge, load_config, parse_overrides

    return load_config(a.config, deep_merge(parse_overrides(a.overrides), flag_overrides(a, flags)))


def _callbacks(a: argparse.Namespace):  # -> Callbacks
    from mde.train.runtime import Callbacks

    return getattr(a, "callbacks", None) or Callbacks()


def _need_dir(p: Path, what: str) -> Path:
    if not Path(p).is_dir():
        raise MissingInputError(f"{what} {p}: no such directory")
    return Path(p)


# --- train -------------------------------------------------------------------------------------


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    p.description = TRAIN_DESCRIPTION
    p.add_argument("--data", required=True, type=Path, help="prepared dataset (holds labeled/, val/, unlabeled/)")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    _add_config(p, "thesis")
    p.add_argument("--pseudo", type=Path, action="append", default=[], metavar="GEN_DIR",
                   help="also train on DATA/unlabeled with depth from this pseudo-label generation")
    p.add_argument("--split", action="append", default=None, metavar="NAME",
                   help="training split of DATA (repeatable; default labeled, or with train.objective = stereo "
                        "every train split there is: labeled and unlabeled, whose depth it does not read)")
    p.add_argument("--resume", action="store_true", help="continue OUT/checkpoint.safetensors (a complete one is left as is)")
    p.add_argument("--name", default=None, help="row label for tables (default Teacher / Student-g)")
    p.add_argument("--generation", type=int, default=None, help="generation number stored in the checkpoint "
                   "(default 0, or 1 with --pseudo)")
    p.add_argument("--objective", choices=("supervised", "stereo", "hybrid"), default=None,
                   help="= --set train.objective=...: supervised (default; depth GT and pseudo-labels), stereo "
                        "(Monodepth's self-supervision from stereo pairs; needs a monodepth-effnet-bN[-wasp] model, "
                        "as in --config modified-monodepth-aspp) or hybrid (a depth model on its depth target plus "
                        "the stereo photometric terms; both cameras prepared)")
    p.add_argument("--print-config", action="store_true",
                   help="print the resolved config as YAML, every key with its value (defaults included), and exit")


def run_train(a: argparse.Namespace) -> int:
    from mde.eval.predictor import default_name
    from mde.train.config import dump_yaml
    from mde.train.data import SourceSpec
    from mde.train.loop import TrainJob, train
    from mde.train.objectives.hybrid import train_data_label, with_stereo_sources

    cfg = build_config(a, TRAIN_FLAGS)
    if a.print_config:
        print(dump_yaml(cfg), end="")
        return EXIT_OK
    data = _need_dir(a.data, "--data")
    stereo = cfg.train.objective == "stereo"
    splits = a.split or (["labeled"] if not stereo else
                         [s for s in ("labeled", "unlabeled") if (data / s / "manifest.json").is_file()] or ["labeled"])
    sources = [SourceSpec(data / sp) for sp in splits]
    for pd in a.pseudo:
        _need_dir(pd, "--pseudo")
        if not (Path(pd) / "manifest.json").is_file():
            raise MissingInputError(f"--pseudo {pd}: no pseudo-label generation here (no manifest.json)")
        sources.append(SourceSpec(data / "unlabeled", depth_from=pd, weight=cfg.data.pseudo_weight))
    for s in sources:
        if not (s.path / "manifest.json").is_file():
            raise MissingInputError(f"{s.path}: no prepared split here (no manifest.json)")
    sources = with_stereo_sources(cfg, data, sources)
    gen = a.generation if a.generation is not None else (1 if a.pseudo else 0)
    name = a.name or (f"Stereo {cfg.model.name}" if stereo else default_name(gen))
    train_data = "stereo pairs" if stereo else train_data_label(cfg, 1 if a.pseudo else 0)
    with hold(a.out, "mde train"):
        res = train(TrainJob(config=cfg, sources=sources, out=a.out, val_data=data, name=name, generation=gen,
                             train_data=train_data, resume=a.resume,
                             on_step=_callbacks(a).on_step))
    state = "already complete" if res.already_complete else f"{res.steps} steps, {res.epochs} epochs"
    print(f"{name}: {state}; checkpoint {res.checkpoint} (sha256 {res.sha256[:12]})")
    if res.history:
        last = res.history[-1]
        extra = "".join(f", val {k[4:]} {last[k]:.4f}" for k in ("val_abs_rel", "val_rmse", "val_a1") if k in last)
        print(f"  last epoch {last['epoch']}: loss {last['loss']:.4f}{extra}")
    _teardown()
    return EXIT_OK


# --- pseudo-label -------------------------------------------------------------------------------


def add_pseudo_arguments(p: argparse.ArgumentParser) -> None:
    p.description = PSEUDO_DESCRIPTION
    p.add_argument("--teacher", required=True, type=Path, help="teacher checkpoint (checkpoint.safetensors of mde train)")
    p.add_argument("--data", required=True, type=Path, help="prepared dataset (or the split directory itself)")
    p.add_argument("--out", required=True, type=Path, help="output generation directory")
    p.add_argument("--split", default="unlabeled", help="split to label (default unlabeled)")
    p.add_argument("--generation", type=int, default=None, help="generation number (default teacher's + 1)")
    _add_config(p, "thesis")
    p.add_argument("--confidence", nargs="?", const=True, default=None, choices=[True, "flip", "mc_dropout"],
                   metavar="{flip,mc_dropout}",
                   help="also store a per-pixel confidence: flip consistency (the default kind) or the agreement "
                        "of pseudo.mc_passes passes with the teacher's dropout on (= --set pseudo.confidence=KIND)")
    p.add_argument("--batch-size", type=int, default=None, help="= --set pseudo.batch_size=N (default 8)")
    p.add_argument("--shard-rows", type=int, default=None,
                   help="rows per shard file (= --set pseudo.shard_rows=N, default 512)")
    # No argparse choices: the config owns them (importing it here would slow `mde --help`).
    p.add_argument("--compression", default=None, help="zstd (default), lz4 or none (= --set pseudo.compression=...)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (= --set train.threads=N; default: torch's choice)")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast on CUDA (coarser than the 1/256 m labels)")
    p.add_argument("--overwrite", action="store_true", help="replace a generation of another teacher in --out")


def run_pseudo(a: argparse.Namespace) -> int:
    from mde.train.pseudo import pseudo_label

    job = pseudo_job(a, build_config(a, PSEUDO_FLAGS))
    with hold(a.out, "mde pseudo-label"):
        res = pseudo_label(job)
    from mde.train import ddp

    if ddp.is_main():
        state = "already complete" if res.already_complete else f"labelled {res.labeled_here} frames on rank 0"
        print(f"pseudo-labels generation {res.generation} in {res.out}: {res.rows} rows ({state}); "
              f"fingerprint {res.fingerprint[:12]}")
    _teardown()
    return EXIT_OK


def pseudo_job(a: argparse.Namespace, cfg):  # (Namespace, Config) -> PseudoJob
    """The labelling job: its options from the config, its paths (and --bf16, which no config
    key holds) from the command line."""
    from mde.train.pseudo import PseudoJob

    p, t = cfg.pseudo, cfg.train
    return PseudoJob(
        teacher=a.teacher, data=a.data, out=a.out, split=a.split, generation=a.generation,
        batch_size=p.batch_size, shard_rows=p.shard_rows, confidence=p.confidence, mc_passes=p.mc_passes,
        compression=p.compression,
        device=t.device, amp=a.bf16, threads=t.threads, progress=t.progress, overwrite=a.overwrite,
        on_shard_written=_callbacks(a).on_shard_written,
    )


# --- iterate ------------------------------------------------------------------------------------


def add_iterate_arguments(p: argparse.ArgumentParser) -> None:
    p.description = ITERATE_DESCRIPTION
    p.add_argument("--data", required=True, type=Path, help="prepared dataset (labeled/, unlabeled/, val/, test/)")
    p.add_argument("--out", required=True, type=Path, help="run directory")
    _add_config(p, "thesis")
    p.add_argument("--generations", type=int, default=None,
                   help="student generations (= --set iterate.generations=N, default 2)")


def run_iterate(a: argparse.Namespace) -> int:
    from mde.train.iterate import IterateJob, iterate

    cfg = build_config(a, ITERATE_FLAGS)
    _need_dir(a.data, "--data")
    with hold(a.out, "mde iterate"):
        summary = iterate(IterateJob(config=cfg, data=a.data, out=a.out, callbacks=_callbacks(a)))
    if summary:
        print(summary["markdown"])
        print(f"results: {summary['results_md']}; plots: {', '.join(summary['plots'])}")
    _teardown()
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
    from mde.train.demo import DEMO_NOTE
    from mde.train.demo import run_demo as _run

    with hold(a.out, "mde demo"):
        s = _run(a.out, seed=a.seed, preset=a.preset, device=a.device, progress=a.progress,
                 layout=getattr(a, "layout", "kitti"))
    print(s["markdown"])
    print(DEMO_NOTE)
    print(f"\nresults: {s['results_md']}\nplots: {', '.join(s['plots'])}\n"
          f"demo finished in {s['seconds']:.0f} s (data {s['data_seconds']:.0f} s)")
    return EXIT_OK


def _teardown() -> None:
    from mde.train import ddp

    ddp.teardown()

