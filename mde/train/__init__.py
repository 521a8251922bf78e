"""Training: the supervised loop of one model and what it runs on (config, data, runtime, DDP).

    from mde.train import load_config, train, TrainJob
    cfg = load_config("tiny", ["train.epochs=3"])

Modules: ``config`` (typed configs, presets, hashes), ``data`` (loader adapter), ``loop``
(``train``: the ``Trainer``), ``state`` (``TrainState``, what a checkpoint holds), ``scalars``,
``ddp``, ``runtime`` (device, seeding, stop signal, progress, ``Callbacks``), ``cli``
(``mde train``). Pseudo-labelling is :mod:`mde.pseudo`, the teacher-student iteration and the
demo :mod:`mde.loop`; checkpoint files are :mod:`mde.format.checkpoint`.
Importing this package does not import torch. See docs/training.md.
"""

from __future__ import annotations

from typing import Any

__all__ = ["Config", "load_config", "TrainJob", "train"]

_WHERE = {
    "Config": "mde.train.config", "load_config": "mde.train.config",
    "TrainJob": "mde.train.loop", "train": "mde.train.loop",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'mde.train' has no attribute {name!r}")
