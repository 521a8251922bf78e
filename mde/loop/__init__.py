"""The teacher-student loop: train a teacher, pseudo-label, train noisy students, evaluate, for N
generations (``mde iterate``), and the demo that runs it end to end on a synthetic world.

    from mde.loop import IterateJob, iterate
    from mde.train import load_config
    summary = iterate(IterateJob(config=load_config("tiny"), data=Path("data"), out=Path("runs/x")))

Its own package above evaluation: it drives training (``mde.train``), pseudo-labelling
(``mde.pseudo``) and evaluation (``mde.eval``) and is driven by ``mde.study``. (The training
loop of one model is ``mde.train.loop``.) Modules: ``iterate``, ``demo`` (synthetic world →
prepare → iterate; ``make_dataset`` builds the world the tests and studies use), ``cli``
(``mde iterate``, ``mde demo``). Importing this package does not import torch.
"""

from __future__ import annotations

from typing import Any

__all__ = ["IterateJob", "iterate", "run_demo"]

_WHERE = {"IterateJob": "mde.loop.iterate", "iterate": "mde.loop.iterate", "run_demo": "mde.loop.demo"}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'mde.loop' has no attribute {name!r}")
