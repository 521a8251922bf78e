"""Checkpoint → ONNX: the network at a fixed input size, its preprocessing in the metadata
(:mod:`mde.deploy.metadata`), checked against torch before anything is written.

The graph maps the normalised image ``N×3×H×W`` (``image``) to one ``N×1×H×W`` output: ``depth``
in metres for the depth models, ``disparity`` (the left view's, a fraction of the input width;
the full-resolution scale of the stereo models' four) for the disparity models. It is traced with
torch's TorchScript-based exporter (``dynamo=False``): the networks have no data-dependent control
flow, and that exporter needs neither onnxscript nor the seconds torch.export takes per model.

The check runs onnxruntime and torch (eval mode) on ``samples`` seeded standard-normal inputs (what
normalised images look like; with ``dynamic_batch`` the second has batch 2) and takes the largest
elementwise ``|onnx − torch| / max(|torch|, 1e-6)``; above ``tolerance`` (default 1e-3) nothing is
written and :class:`ExportMismatchError` names the figure. The file is written only after the
check passes, atomically (temp name, fsync, rename).
"""

from __future__ import annotations

import io
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mde import __version__
from mde.deploy.deps import require
from mde.deploy.metadata import INPUT_NAME, build_metadata
from mde.errors import EXIT_INTERNAL, InputError, MdeError
from mde.format.atomic import sha256_file, write_bytes_atomic

__all__ = ["DEFAULT_OPSET", "DEFAULT_TOLERANCE", "ExportMismatchError", "ExportReport", "check_size", "export_onnx"]

DEFAULT_OPSET = 17
DEFAULT_TOLERANCE = 1e-3
_REL_FLOOR = 1e-6


class ExportMismatchError(MdeError):
    """onnxruntime's output differs from torch's beyond the tolerance: the exported graph does
    not compute what the checkpoint does (a bug of the export path, exit 1, nothing written)."""

    exit_code = EXIT_INTERNAL


@dataclass(frozen=True)
class ExportReport:
    out: Path
    kind: str
    model: str
    input_size: tuple[int, int]
    dynamic_batch: bool
    samples: int
    max_rel_diff: float
    max_abs_diff: float
    bytes: int
    seconds: float
    checkpoint_sha256: str


def check_size(size: tuple[int, int], where: str) -> tuple[int, int]:
    """``size`` if the networks can run at it (multiples of 32, the encoder's stride, within the
    checkpoint loader's pixel limit); InputError naming ``where`` otherwise."""
    from mde.predictor import MAX_INPUT_PIXELS

    h, w = size
    if h < 32 or w < 32 or h % 32 or w % 32 or h * w > MAX_INPUT_PIXELS:
        raise InputError(f"{where}: size must be HxW with H and W multiples of 32 (the encoder's stride) and "
                         f"H·W ≤ {MAX_INPUT_PIXELS}, got {h}x{w}")
    return h, w


def _wrapped(model: Any, kind: str) -> Any:
    """The network with one output tensor, N×1×H×W."""
    import torch

    from mde.model.stereo import left_disparity

    class Exported(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = model

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            y = self.net(x)
            return left_disparity(y) if kind == "disparity" else y

    # torch.onnx.export restores the wrapper's mode after tracing: a fresh module is in train
    # mode, which would put every BatchNorm below it back into batch statistics.
    return Exported().eval()


def _trace(net: Any, size: tuple[int, int], output: str, opset: int, dynamic_batch: bool) -> bytes:
    import torch

    buf = io.BytesIO()
    target: Any = buf  # the TorchScript exporter writes to a file object too; torch's hint says path only
    axes = {INPUT_NAME: {0: "batch"}, output: {0: "batch"}} if dynamic_batch else None
    with warnings.catch_warnings():
        # the exporter's deprecation notice and the tracer's notes on the input-shape check
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (torch.zeros(1, 3, *size),), target, input_names=[INPUT_NAME], output_names=[output],
                          opset_version=opset, dynamic_axes=axes, dynamo=False)
    return buf.getvalue()


def compare(session: Any, net: Any, size: tuple[int, int], output: str, samples: int, dynamic_batch: bool,
            seed: int = 0) -> tuple[float, float]:
    """(max relative, max absolute) difference of onnxruntime vs torch over seeded inputs."""
    import torch

    rel = absd = 0.0
    for i in range(samples):
        n = 2 if dynamic_batch and i == 1 else 1
        x = torch.randn(n, 3, *size, generator=torch.Generator().manual_seed(seed + i))
        with torch.inference_mode():
            want = net(x).numpy().astype(np.float64)
        got = np.asarray(session.run([output], {INPUT_NAME: x.numpy()})[0], np.float64)
        if got.shape != want.shape:
            raise ExportMismatchError(f"onnxruntime returned {got.shape} for input {tuple(x.shape)}, torch {want.shape}")
        diff = np.abs(got - want)
        rel = max(rel, float(np.max(diff / np.maximum(np.abs(want), _REL_FLOOR))))
        absd = max(absd, float(diff.max()))
        if not np.isfinite(got).all():
            rel = absd = float("inf")
    return rel, absd


def export_onnx(checkpoint: str | Path, out: str | Path, *, size: tuple[int, int] | None = None,
                dynamic_batch: bool = False, samples: int = 3, tolerance: float = DEFAULT_TOLERANCE,
                opset: int = DEFAULT_OPSET) -> ExportReport:
    """Export ``checkpoint``'s network to ``out`` (an ``.onnx`` path) at ``size`` (default: the
    checkpoint's training input size) and check it; see the module doc."""
    t0 = time.perf_counter()
    require("torch", "mde export")
    onnx = require("onnx", "mde export")
    ort = require("onnxruntime", "mde export (its check)")
    from mde.predictor import IMAGENET_MEAN, IMAGENET_STD, default_name, load_checkpoint, model_from_checkpoint

    checkpoint, out = Path(checkpoint), Path(out)
    if out.suffix.lower() != ".onnx":
        raise InputError(f"{out}: the exported file's name must end in .onnx (how `mde predict` tells it from a "
                         "checkpoint)")
    if out.is_dir():
        raise InputError(f"{out}: is a directory; --onnx names the file to write")
    if samples < 1:
        raise InputError(f"--check-samples must be ≥ 1, got {samples}")
    ckpt = load_checkpoint(checkpoint)
    sha = sha256_file(checkpoint)
    h, w = check_size(tuple(size or ckpt["input_size"]), "--size" if size else str(checkpoint))  # type: ignore[arg-type]
    model = model_from_checkpoint(ckpt, str(checkpoint))
    kind = str(getattr(model, "prediction_kind", "depth"))
    net = _wrapped(model, kind)
    proto = onnx.load_from_string(_trace(net, (h, w), kind, opset, dynamic_batch))
    config = getattr(model, "config", None)
    model_name = str(getattr(config, "name", "") or ckpt["model_config"].get("name", ""))
    generation = ckpt.get("generation")
    meta = build_metadata(
        kind=kind, input_size=(h, w), mean=IMAGENET_MEAN, std=IMAGENET_STD, dynamic_batch=dynamic_batch,
        model=model_name, name=str(ckpt.get("name") or (default_name(generation) if generation is not None
                                                         else checkpoint.stem)),
        checkpoint_sha256=sha, version=__version__,
        max_depth=getattr(config, "max_depth", None) if kind == "depth" else None,
    )
    onnx.helper.set_model_props(proto, meta)
    proto.producer_name, proto.producer_version = "mde", __version__
    proto.doc_string = f"mde {kind} model {model_name} exported from {checkpoint.name} (sha256 {sha[:12]}…)"
    onnx.checker.check_model(proto)
    data = proto.SerializeToString()
    session = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    rel, absd = compare(session, net, (h, w), kind, samples, dynamic_batch)
    if not rel <= tolerance:
        raise ExportMismatchError(
            f"{checkpoint}: onnxruntime disagrees with torch on {samples} seeded inputs: max relative difference "
            f"{rel:.3g} > tolerance {tolerance:g} (max absolute {absd:.3g}); {out} not written")
    write_bytes_atomic(out, data)
    return ExportReport(out=out, kind=kind, model=model_name, input_size=(h, w), dynamic_batch=dynamic_batch,
                        samples=samples, max_rel_diff=rel, max_abs_diff=absd, bytes=len(data),
                        seconds=time.perf_counter() - t0, checkpoint_sha256=sha)
