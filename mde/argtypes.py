"""argparse value types shared by the commands' argument wiring (``mde.cli`` and the packages
that mount their own commands), so no package imports the CLI on top for them."""

from __future__ import annotations

import argparse

# --cameras of the prepare commands is spelled by what it keeps; their configs hold the sides.
CAMERAS = {"both": ["l", "r"], "left": ["l"]}


def image_size(s: str) -> tuple[int, int] | None:
    """``HxW`` (positive integers), or ``native``/``none`` for the source's own size (None)."""
    if s in ("native", "none"):
        return None
    try:
        h, w = (int(x) for x in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW like 256x512 or 'native', got {s!r}") from None
    if h < 1 or w < 1:
        raise argparse.ArgumentTypeError(f"size must be positive, got {s!r}")
    return h, w


def image_size_value(s: str) -> str | list[int]:
    """``--image-size`` checked as :func:`image_size` does, as a config value: ``[H, W]``, or
    ``native`` kept as a word (a flag's None means "not given")."""
    size = image_size(s)
    return "native" if size is None else list(size)
