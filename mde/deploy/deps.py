"""The optional packages of shipping and video input; a missing one is a DependencyError (exit 3)
naming the extra that installs it."""

from __future__ import annotations

import importlib
from types import ModuleType

from mde.errors import DependencyError

__all__ = ["EXTRAS", "require"]

# module → the extra of pyproject.toml that installs it
EXTRAS = {"onnx": "export", "onnxruntime": "export", "av": "video", "torch": "train"}


def require(module: str, purpose: str) -> ModuleType:
    """``import module``, or a DependencyError saying what needs it and which extra to install."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        extra = EXTRAS.get(module, module)
        raise DependencyError(f"{purpose} needs {module}, which is not installed "
                              f"(pip install 'mde[{extra}]'): {exc}") from exc
