"""Pseudo-labelling: a teacher checkpoint's depth over a split, written as a pseudo-label generation.

    from mde.pseudo import PseudoJob, pseudo_label
    gen = pseudo_label(PseudoJob(teacher=Path("runs/t/checkpoint.safetensors"), data=Path("data"),
                                 out=Path("runs/gen1")))

Above training in the layers: a generation's provenance is the teacher's config hash
(``mde.train.config``) and the job runs on training's runtime (device, threads, stop signal,
DDP ranks); training reads generations only through their files (``mde.format.pseudo``).
Modules: ``label`` (the run), ``job`` (what it is asked and reports), ``confidence`` (the
confidence column), ``generation`` (a generation directory's checks), ``cli``
(``mde pseudo-label``). Importing this package does not import torch.
"""

from __future__ import annotations

from typing import Any

__all__ = ["PseudoJob", "PseudoResult", "pseudo_label", "verify_generation"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        import importlib

        return getattr(importlib.import_module("mde.pseudo.label"), name)
    raise AttributeError(f"module 'mde.pseudo' has no attribute {name!r}")
