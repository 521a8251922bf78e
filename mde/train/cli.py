"""``mde train`` (mounted by mde.cli), and the config flags every training-side command shares:
``mde pseudo-label`` (mde.pseudo.cli) and ``mde iterate`` / ``mde demo`` (mde.loop.cli) take
their config flags from :func:`add_config` and the overlay they stand for from
:func:`config_overlay` here, and load the config with it directly (mde.train.config.load_config).

Heavy imports (torch, timm) happen inside the run functions, so ``mde --help`` stays fast.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from mde.errors import EXIT_OK, MissingInputError
from mde.runlock import hold

__all__ = ["add_train_arguments", "run_train", "add_config", "build_config", "config_overlay", "flag_overrides",
           "job_callbacks", "print_config",
           "need_dir", "teardown", "CONFIG_HELP", "RUN_FLAGS", "TRAIN_FLAGS"]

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

# A command's own flags are sugar for --set: each names the config key it sets (argparse dest →
# key), so the config, and its hash, is the one record of what a run was asked to do.
RUN_FLAGS = {"device": "train.device", "progress": "train.progress"}
TRAIN_FLAGS = {**RUN_FLAGS, "objective": "train.objective"}


def add_config(p: argparse.ArgumentParser, default: str | None = None) -> None:
    p.add_argument("--config", default=default, help=CONFIG_HELP + (f" (default {default})" if default else ""))
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set train.epochs=3 (repeatable)")
    p.add_argument("--device", default=None, help="= --set train.device=...: auto (default), cpu, cuda, cuda:1 ...")
    p.add_argument("--no-progress", dest="progress", action="store_false", default=None,
                   help="no progress bars (= --set train.progress=false)")
    p.add_argument("--print-config", action="store_true",
                   help="print the resolved config as YAML, every key with its value (defaults included), and exit")


def flag_overrides(a: argparse.Namespace, flags: dict[str, str]) -> dict[str, dict[str, object]]:
    """The flags given on the command line as the config overlay they stand for."""
    from mde.config.overlay import flag_overlay

    return flag_overlay(vars(a), flags)


def config_overlay(a: argparse.Namespace, flags: dict[str, str] = RUN_FLAGS) -> dict[str, Any]:
    """--set ⊕ the command's flags (a flag wins over a --set of the same key), as the overlay of
    ``load_config(a.config, ...)``."""
    from mde.train.config import deep_merge, parse_overrides

    return deep_merge(parse_overrides(a.overrides), flag_overrides(a, flags))


def build_config(a: argparse.Namespace, flags: dict[str, str] = RUN_FLAGS):  # -> Config
    """--config ⊕ --set ⊕ the command's flags."""
    from mde.train.config import load_config

    return load_config(a.config, config_overlay(a, flags))


def print_config(cfg: Any) -> None:
    """``--print-config``: ``cfg`` as YAML, every key (defaults included). The commands test the
    flag first, so a run that does not print hands its config nowhere on the way."""
    from mde.train.config import dump_yaml

    print(dump_yaml(cfg), end="")


def job_callbacks(a: argparse.Namespace):  # -> Callbacks
    from mde.train.runtime import Callbacks

    return getattr(a, "callbacks", None) or Callbacks()


def need_dir(p: Path, what: str) -> Path:
    if not Path(p).is_dir():
        raise MissingInputError(f"{what} {p}: no such directory")
    return Path(p)


# --- train -------------------------------------------------------------------------------------


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    p.description = TRAIN_DESCRIPTION
    p.add_argument("--data", required=True, type=Path, help="prepared dataset (holds labeled/, val/, unlabeled/)")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    add_config(p, "thesis")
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


def run_train(a: argparse.Namespace) -> int:
    from mde.predictor import default_name
    from mde.train.budget import train_data_label, with_stereo_sources
    from mde.train.config import load_config
    from mde.train.data import SourceSpec
    from mde.train.loop import TrainJob, train

    cfg = load_config(a.config, config_overlay(a, TRAIN_FLAGS))
    if a.print_config:
        print_config(cfg)
        return EXIT_OK
    data = need_dir(a.data, "--data")
    stereo = cfg.train.objective == "stereo"
    splits = a.split or (["labeled"] if not stereo else
                         [s for s in ("labeled", "unlabeled") if (data / s / "manifest.json").is_file()] or ["labeled"])
    sources = [SourceSpec(data / sp) for sp in splits]
    for pd in a.pseudo:
        need_dir(pd, "--pseudo")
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
                             on_step=job_callbacks(a).on_step))
    state = "already complete" if res.already_complete else f"{res.steps} steps, {res.epochs} epochs"
    print(f"{name}: {state}; checkpoint {res.checkpoint} (sha256 {res.sha256[:12]})")
    if res.history:
        last = res.history[-1]
        extra = "".join(f", val {k[4:]} {last[k]:.4f}" for k in ("val_abs_rel", "val_rmse", "val_a1") if k in last)
        print(f"  last epoch {last['epoch']}: loss {last['loss']:.4f}{extra}")
    teardown()
    return EXIT_OK


def teardown() -> None:
    from mde.train import ddp

    ddp.teardown()

