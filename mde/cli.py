"""The ``mde`` command line. Each subcommand lives with the code it drives; this module only
wires them together, sets up logging, maps mde's errors to exit codes and keeps ``--help`` fast
(imports are lazy)."""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from mde import __version__
from mde.errors import (
    EXIT_BAD_INPUT,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_IO,
    EXIT_MISSING_INPUT,
    EXIT_OK,
    EXIT_VERIFY_FAILED,
    MdeError,
    RunInterrupted,
)
from mde.log import setup_logging

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from mde.train.runtime import Callbacks

# name -> (module, add_arguments function, run function, one-line help)
_DELEGATED: dict[str, tuple[str, str, str, str]] = {
    "make-synthetic": ("mde.synthetic.cli", "add_arguments", "run", "write a small synthetic KITTI-format world"),
    "evaluate": ("mde.eval.cli", "add_evaluate_arguments", "run_evaluate", "score checkpoints or predictions on the test split"),
    "predict": ("mde.eval.cli", "add_predict_arguments", "run_predict", "colourised depth maps (and error maps) for images"),
    "plot": ("mde.eval.cli", "add_plot_arguments", "run_plot", "training-curve and per-generation metric plots"),
    "export": ("mde.deploy.cli", "add_arguments", "run", "a checkpoint as ONNX, preprocessing in its metadata, checked"),
    "train": ("mde.train.cli", "add_train_arguments", "run_train", "supervised training on prepared shards"),
    "pseudo-label": ("mde.pseudo.cli", "add_pseudo_arguments", "run_pseudo", "teacher predictions → a pseudo-label generation"),
    "iterate": ("mde.loop.cli", "add_iterate_arguments", "run_iterate", "teacher → pseudo-labels → noisy students, N generations"),
    "convert-checkpoint": ("mde.train.convert", "add_arguments", "run",
                           "convert a pickled checkpoint of an earlier mde to safetensors + JSON"),
    "demo": ("mde.loop.cli", "add_demo_arguments", "run_demo", "synthetic world → prepare → iterate 2 generations (minutes on CPU)"),
    "prepare-kitti": ("mde.kitti.cli", "add_arguments", "run", "KITTI raw → labeled/unlabeled/val/test Arrow shards"),
    "prepare-folder": ("mde.folder.cli", "add_arguments", "run",
                       "a generic dataset folder → the same shards as prepare-kitti (docs/datasets.md)"),
    "study": ("mde.study.cli", "add_study_arguments", "run_study_command",
              "variants × seeds of iterate: mean ± sd, paired differences with 95 % intervals"),
}

def _add_inspect(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", type=Path, help="a shard file, a split directory (with manifest.json) or a prepared dataset")
    p.add_argument("--quick", action="store_true", help="check sizes only, skip sha256")


def _run_inspect(a: argparse.Namespace) -> int:
    from mde.format.inspect import inspect_path

    lines, ok = inspect_path(a.path, deep=not a.quick)
    print("\n".join(lines))
    return EXIT_OK if ok else EXIT_VERIFY_FAILED


def _add_models(p: argparse.ArgumentParser) -> None:
    pass


def _run_models(a: argparse.Namespace) -> int:
    from mde.model import models_table

    print(models_table())
    return EXIT_OK


_LOCAL: dict[str, tuple[Callable, Callable, str, str]] = {
    "inspect": (_add_inspect, _run_inspect, "summarise and verify shards or a prepared dataset", ""),
    "models": (_add_models, _run_models, "list the model variants with parameter counts", ""),
}


def _missing_command(name: str, module: str) -> Callable[[argparse.Namespace], int]:
    def run(_: argparse.Namespace) -> int:
        log.error(f"mde {name}: not available in this version of mde ({module} is not built yet)")
        return EXIT_INTERNAL

    return run


def _literal(help_: str) -> str:
    """A help text shown as written: argparse %-formats every help string (``%(default)s``), so
    a bare ``%`` ("95 % intervals") would crash ``mde --help``."""
    return help_.replace("%", "%%")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mde",
        description="Semi-supervised monocular depth estimation: prepare KITTI, train a teacher, "
        "pseudo-label, train noisy students, evaluate.",
    )
    parser.add_argument("--version", action="version", version=f"mde {__version__}")
    # Own dests: `mde evaluate --quiet` (nothing on stdout) is a different flag on the sub-parser.
    parser.add_argument("-v", "--verbose", dest="_verbose", action="count", default=0,
                        help="more messages on stderr (debug)")
    parser.add_argument("-q", "--quiet", dest="_quiet", action="count", default=0,
                        help="fewer messages on stderr: -q warnings and errors, -qq errors only")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    order = ["demo", "make-synthetic", "prepare-kitti", "prepare-folder", "inspect", "models", "train", "pseudo-label", "iterate", "study", "evaluate", "predict", "plot",
             "export", "convert-checkpoint"]
    for name in order:
        if name in _LOCAL:
            add, run, help_, desc = _LOCAL[name]
            p = sub.add_parser(name, help=_literal(help_), description=desc or help_,
                               formatter_class=argparse.RawDescriptionHelpFormatter)
            add(p)
            p.set_defaults(_run=run)
            continue
        module, add_name, run_name, help_ = _DELEGATED[name]
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if not (e.name or "").startswith("mde"):
                raise
            p = sub.add_parser(name, help=_literal(f"{help_} [not built in this version]"))
            p.set_defaults(_run=_missing_command(name, module))
            continue
        p = sub.add_parser(name, help=_literal(help_), formatter_class=argparse.RawDescriptionHelpFormatter)
        getattr(mod, add_name)(p)
        p.set_defaults(_run=getattr(mod, run_name))
    return parser


# A path the user gave that names the wrong kind of thing: a directory for a file, a file where a
# directory must be made (EEXIST from mkdir), a socket or device (ENXIO), a name too long, a loop.
_PATH_ERRNOS = {errno.EISDIR, errno.ENOTDIR, errno.ENAMETOOLONG, errno.ELOOP, errno.EEXIST, errno.ENXIO}


def run_command(prog: str, run: Callable[[argparse.Namespace], Any], args: argparse.Namespace) -> int:
    """Run one command and map mde's own errors to their exit codes; anything else is a bug and
    propagates with its traceback."""
    try:
        return int(run(args) or 0)
    except KeyboardInterrupt:
        log.error("interrupted; rerun the same command to resume")
        return EXIT_INTERRUPTED
    except RunInterrupted as e:
        log.error(f"{prog}: {e}")
        return e.exit_code
    except MdeError as e:
        log.error(f"{prog}: error: {e}")
        return e.exit_code
    except OSError as e:
        # A full disk or a refused permission is the machine's state, not a bug: exit 5 without
        # a traceback, whichever writer met it. Any other OSError still is one.
        from mde.format.atomic import storage_error

        mapped = storage_error(e)
        if mapped is None and e.errno in _PATH_ERRNOS and e.filename:
            log.error(f"{prog}: error: {e.filename}: {e.strerror or os.strerror(e.errno or 0)}")
            return EXIT_BAD_INPUT
        if mapped is None and e.errno == errno.ENOENT and e.filename:
            # a path that does not exist and cannot be made (an --out under /proc, a parent gone)
            log.error(f"{prog}: error: {e.filename}: no such file or directory")
            return EXIT_MISSING_INPUT
        if mapped is None:
            raise
        log.error(f"{prog}: error: {mapped}")
        return mapped.exit_code
    except (MemoryError, RuntimeError) as e:
        # Memory is the machine's state like a full disk: exit 5 with what to change. torch's
        # allocators raise RuntimeError subclasses (torch.OutOfMemoryError, DefaultCPUAllocator's).
        text = str(e)
        if not isinstance(e, MemoryError) and "out of memory" not in text and "can't allocate memory" not in text:
            raise
        log.error(f"{prog}: error: out of memory ({type(e).__name__}: {text[:200] or 'no details'}); lower "
                  "train.batch_size, data.input_size or --batch-size, or free memory, and rerun (a training run "
                  "resumes from its last checkpoint)")
        return EXIT_IO


def main(argv: list[str] | None = None, *, callbacks: Callbacks | None = None) -> int:
    """Run one command; ``callbacks`` reach the train, pseudo-label and iterate jobs (for a
    program that runs the CLI in process and observes or paces the run)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args._verbose - args._quiet)
    args.callbacks = callbacks
    if not getattr(args, "_run", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    # SIGTERM stops any command as Ctrl-C does (exit 130, rerun to resume): every writer is atomic
    # and resumable, and train / pseudo-label / iterate replace this with a stop at a safe point.
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return run_command(f"mde {args.command}", args._run, args)
    old = signal.signal(signal.SIGTERM, _terminate)
    try:
        return run_command(f"mde {args.command}", args._run, args)
    finally:
        signal.signal(signal.SIGTERM, old)


def _terminate(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


if __name__ == "__main__":
    sys.exit(main())
