"""Training: supervised loop, pseudo-labelling, the teacher-student iteration and the demo.

    from mde.train import load_config, train, TrainJob, pseudo_label, PseudoJob, iterate, IterateJob
    cfg = load_config("tiny", ["train.epochs=3"])

Modules: ``config`` (typed configs, presets, hashes), ``data`` (loader adapter), ``loop``
(``train``: the ``Trainer``), ``state`` (``TrainState``, what a checkpoint holds), ``scalars``,
``ddp``, ``runtime`` (device, seeding, stop signal, progress, ``Callbacks``),
``pseudo`` (pseudo-label generations; their files: mde.format.pseudo), ``iterate``, ``demo``, ``cli``.
Importing this package does not import torch. See docs/training.md.
"""

from __future__ import annotations

from typing import Any

__all__ = ["Config", "load_config", "TrainJob", "train", "PseudoJob", "pseudo_label", "IterateJob", "iterate",
           "run_demo"]

_WHERE = {
    "Config": "mde.train.config", "load_config": "mde.train.config",
    "TrainJob": "mde.train.loop", "train": "mde.train.loop",
    "PseudoJob": "mde.train.pseudo", "pseudo_label": "mde.train.pseudo",
    "IterateJob": "mde.train.iterate", "iterate": "mde.train.iterate",
    "run_demo": "mde.train.demo",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'mde.train' has no attribute {name!r}")
