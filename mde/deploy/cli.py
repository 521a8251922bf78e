"""argparse glue for ``mde export`` (mounted by ``mde/cli.py``)."""

from __future__ import annotations

import argparse
import json

from mde.errors import EXIT_OK, InputError

__all__ = ["EXPORT_DESCRIPTION", "add_arguments", "run"]

EXPORT_DESCRIPTION = """\
Export a trained checkpoint to ONNX, for onnxruntime (`mde predict --checkpoint FILE.onnx`) or any
other ONNX runtime.

The graph takes `image`, N×3×H×W float32 RGB normalised with ImageNet mean/std (uint8/255, then
(x - mean)/std), and returns one N×1×H×W output at the same size: `depth` in metres for the
effnet-bN-wasp depth models, `disparity` for the monodepth-effnet-bN[-wasp] stereo models (the left
view's, a fraction of the input width). How to get there from a frame of any size is written into
the model's metadata_props (mde.input_size, mde.mean, mde.std, mde.resize, mde.output_unit, the
mde version and the checkpoint's sha256, ...; docs/evaluation.md, "mde export").

After tracing, onnxruntime and torch run the same seeded random inputs; if their largest relative
difference exceeds --tolerance, nothing is written (exit 1). The file is written atomically.

Exit codes: 0 done, 1 the check failed, 2 bad input (a --size that is no multiple of 32, a file
that is not a checkpoint), 3 missing checkpoint or missing extra (pip install 'mde[export]').
"""


def _size(s: str) -> tuple[int, int]:
    try:
        h, w = (int(x) for x in s.lower().split("x"))
    except ValueError:
        raise InputError(f"--size: expected HxW like 256x512, got {s[:40]!r}") from None
    return h, w


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = EXPORT_DESCRIPTION
    p.add_argument("checkpoint", metavar="CHECKPOINT", help="a checkpoint.safetensors written by mde train/iterate")
    p.add_argument("--onnx", required=True, metavar="FILE", help="the .onnx file to write")
    p.add_argument("--size", metavar="HxW",
                   help="input size the graph is fixed at, multiples of 32 (default: the checkpoint's training "
                        "input size, e.g. 256x512)")
    p.add_argument("--dynamic-batch", action="store_true",
                   help="leave the batch dimension free (default: batch 1)")
    p.add_argument("--tolerance", type=float, default=1e-3, metavar="REL",
                   help="largest relative difference onnxruntime vs torch that passes the check (default 1e-3)")
    p.add_argument("--check-samples", type=int, default=3, metavar="N",
                   help="seeded random inputs of the check (default 3)")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON line")


def run(a: argparse.Namespace) -> int:
    from mde.deploy.export import export_onnx

    size = _size(a.size) if a.size else None
    r = export_onnx(a.checkpoint, a.onnx, size=size, dynamic_batch=a.dynamic_batch, samples=a.check_samples,
                    tolerance=a.tolerance, opset=a.opset)
    h, w = r.input_size
    if a.json:
        print(json.dumps({"out": str(r.out), "kind": r.kind, "model": r.model, "input_size": [h, w],
                          "dynamic_batch": r.dynamic_batch, "max_rel_diff": r.max_rel_diff,
                          "max_abs_diff": r.max_abs_diff, "bytes": r.bytes, "seconds": round(r.seconds, 2),
                          "checkpoint_sha256": r.checkpoint_sha256}))
    else:
        unit = "m" if r.kind == "depth" else "of the width"
        print(f"exported {r.model} ({r.kind}) at {h}x{w}{', dynamic batch' if r.dynamic_batch else ''} -> {r.out} "
              f"({r.bytes / 1e6:.1f} MB, {r.seconds:.1f} s); onnxruntime vs torch on {r.samples} inputs: max relative "
              f"difference {r.max_rel_diff:.2e} (max absolute {r.max_abs_diff:.2e} {unit})")
    return EXIT_OK
