"""The preprocessing contract an exported model carries in its ONNX ``metadata_props``.

Every key starts with ``mde.``; every value is a string (ONNX's type for them), lists as JSON.
``mde export`` writes them, :func:`read_contract` checks them when ``mde predict`` opens an
``.onnx`` file, so the file alone says how to feed it:

=======================  ====================================================================
``mde.format``           ``mde-onnx`` (a file without it is not an mde export)
``mde.format_version``   ``1``
``mde.version``          the mde that exported it
``mde.checkpoint_sha256``  sha256 of the checkpoint file it was exported from
``mde.model``            the network (``effnet-b5-wasp``, ``monodepth-effnet-b0``, ...)
``mde.name``             the checkpoint's row label (``Teacher``, ``Student-2``, ...)
``mde.kind``             ``depth`` or ``disparity``
``mde.input_name``       ``image``
``mde.input_size``       ``HxW`` the network runs at (e.g. ``256x512``)
``mde.input_layout``     ``NCHW``, float32, RGB channel order
``mde.input_range``      how pixels become input: uint8 / 255 → [0, 1], then (x − mean) / std
``mde.mean``, ``mde.std``  ImageNet mean and std per RGB channel, JSON lists
``mde.resize``           how a frame of another size is brought to ``input_size``
``mde.dynamic_batch``    ``true``: any N; ``false``: N = 1
``mde.output_name``      ``depth`` or ``disparity``
``mde.output_layout``    ``N1HW`` at input size
``mde.output_unit``      ``metres`` (depth) or ``fraction of the input width`` (left-view
                         disparity; × the frame width gives pixels)
``mde.max_depth``        a depth model's output bound in metres (depth models only)
=======================  ====================================================================
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass

from mde.errors import InputError

__all__ = ["FORMAT", "FORMAT_VERSION", "INPUT_NAME", "OUTPUT_UNITS", "RESIZE", "INPUT_RANGE", "Contract",
           "build_metadata", "read_contract"]

FORMAT = "mde-onnx"
FORMAT_VERSION = "1"
INPUT_NAME = "image"
OUTPUT_UNITS = {"depth": "metres", "disparity": "fraction of the input width"}
RESIZE = ("bilinear with antialiasing on [0, 1] floats, half-pixel centres "
          "(torch.nn.functional.interpolate(mode='bilinear', align_corners=False, antialias=True))")
INPUT_RANGE = "uint8 RGB / 255 -> [0, 1], then (x - mean) / std per channel"
_MAX_SIDE = 4096  # as the checkpoint loader's input limit (mde.predictor.MAX_INPUT_PIXELS)


@dataclass(frozen=True)
class Contract:
    """What a predictor needs to know to feed an exported model and read its output."""

    kind: str
    input_name: str
    input_size: tuple[int, int]
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    output_name: str
    dynamic_batch: bool
    name: str
    model: str
    checkpoint_sha256: str
    version: str


def build_metadata(*, kind: str, input_size: tuple[int, int], mean: tuple[float, ...], std: tuple[float, ...],
                   dynamic_batch: bool, model: str, name: str, checkpoint_sha256: str, version: str,
                   max_depth: float | None) -> dict[str, str]:
    """The ``mde.*`` metadata of one export."""
    h, w = input_size
    meta = {
        "mde.format": FORMAT,
        "mde.format_version": FORMAT_VERSION,
        "mde.version": version,
        "mde.checkpoint_sha256": checkpoint_sha256,
        "mde.model": model,
        "mde.name": name,
        "mde.kind": kind,
        "mde.input_name": INPUT_NAME,
        "mde.input_size": f"{h}x{w}",
        "mde.input_layout": "NCHW",
        "mde.input_range": INPUT_RANGE,
        "mde.mean": json.dumps([float(x) for x in mean]),
        "mde.std": json.dumps([float(x) for x in std]),
        "mde.resize": RESIZE,
        "mde.dynamic_batch": "true" if dynamic_batch else "false",
        "mde.output_name": kind,
        "mde.output_layout": "N1HW",
        "mde.output_unit": OUTPUT_UNITS[kind],
    }
    if max_depth is not None:
        meta["mde.max_depth"] = repr(float(max_depth))
    return meta


def _triple(meta: Mapping[str, str], key: str, where: str, positive: bool) -> tuple[float, float, float]:
    try:
        values = json.loads(meta[key])
        ok = isinstance(values, list) and len(values) == 3 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values)
    except (ValueError, RecursionError):
        ok = False
    if not ok or (positive and min(values) <= 0):
        raise InputError(f"{where}: metadata {key} must be a JSON list of 3 finite numbers"
                         f"{' > 0' if positive else ''}, got {meta[key][:60]!r}")
    return float(values[0]), float(values[1]), float(values[2])


def read_contract(meta: Mapping[str, str], where: str) -> Contract:
    """The checked contract of a file's metadata; InputError naming ``where`` when the file is no
    mde export (no ``mde.format``), of a newer format, or a key is missing or malformed."""
    if meta.get("mde.format") != FORMAT:
        raise InputError(f"{where}: not an mde export (its ONNX metadata has no mde.format = {FORMAT!r}); "
                         "make one with `mde export CHECKPOINT --onnx FILE`")
    if meta.get("mde.format_version") != FORMAT_VERSION:
        raise InputError(f"{where}: mde export format version {meta.get('mde.format_version')!r:.20}, this mde "
                         f"reads {FORMAT_VERSION!r}")
    needed = ("mde.kind", "mde.input_name", "mde.input_size", "mde.mean", "mde.std", "mde.output_name",
              "mde.dynamic_batch")
    missing = [k for k in needed if k not in meta]
    if missing:
        raise InputError(f"{where}: mde export metadata lacks {missing}")
    kind = meta["mde.kind"]
    if kind not in OUTPUT_UNITS:
        raise InputError(f"{where}: metadata mde.kind must be one of {sorted(OUTPUT_UNITS)}, got {kind[:40]!r}")
    try:
        h, w = (int(x) for x in meta["mde.input_size"].split("x"))
    except ValueError:
        h = w = 0
    if not (0 < h <= _MAX_SIDE and 0 < w <= _MAX_SIDE):
        raise InputError(f"{where}: metadata mde.input_size must be HxW with sides 1..{_MAX_SIDE}, "
                         f"got {meta['mde.input_size'][:40]!r}")
    if meta["mde.dynamic_batch"] not in ("true", "false"):
        raise InputError(f"{where}: metadata mde.dynamic_batch must be 'true' or 'false'")
    return Contract(
        kind=kind, input_name=meta["mde.input_name"], input_size=(h, w),
        mean=_triple(meta, "mde.mean", where, positive=False), std=_triple(meta, "mde.std", where, positive=True),
        output_name=meta["mde.output_name"], dynamic_batch=meta["mde.dynamic_batch"] == "true",
        name=meta.get("mde.name") or "", model=meta.get("mde.model", ""),
        checkpoint_sha256=meta.get("mde.checkpoint_sha256", ""), version=meta.get("mde.version", ""),
    )
