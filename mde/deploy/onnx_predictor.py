"""Run an ``mde export`` file with onnxruntime, as :class:`mde.predictor.Predictor` runs a
checkpoint: same call (``predict`` / ``predict_batch`` on ``H×W×3`` uint8 RGB frames, output at
the network's input size), preprocessing read from the file's metadata, no torch needed."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mde.deploy.deps import require
from mde.deploy.metadata import Contract, read_contract
from mde.deploy.preprocess import prepare_batch
from mde.errors import InputError, MissingInputError

__all__ = ["OnnxPredictor", "load_onnx_predictor", "MAX_ONNX_BYTES"]

# An exported B7 is ~0.3 GB; protobuf cannot hold a model over 2 GB in one file anyway.
MAX_ONNX_BYTES = 2**31


@dataclass
class OnnxPredictor:
    """An onnxruntime session plus the contract of its metadata."""

    session: Any
    contract: Contract
    path: Path
    flip: bool = False
    name: str = "model"
    generation: int | None = None
    train_data: str = ""
    input_size: tuple[int, int] = field(init=False)

    def __post_init__(self) -> None:
        self.input_size = self.contract.input_size

    @property
    def kind(self) -> str:
        return self.contract.kind

    @property
    def checkpoint(self) -> Path:
        return self.path

    @property
    def checkpoint_sha256(self) -> str:
        """sha256 of the checkpoint the file was exported from (its metadata)."""
        return self.contract.checkpoint_sha256

    def _run(self, x: np.ndarray) -> np.ndarray:
        c = self.contract
        if c.dynamic_batch:
            y = self.session.run([c.output_name], {c.input_name: x})[0]
        else:
            y = np.concatenate([self.session.run([c.output_name], {c.input_name: x[i:i + 1]})[0]
                                for i in range(x.shape[0])])
        y = np.asarray(y, np.float32)
        h, w = c.input_size
        if y.ndim != 4 or y.shape[1:] != (1, h, w):  # a foreign graph: never read its channel 0 as depth
            raise InputError(f"{self.path}: the graph's output {c.output_name!r} is {list(y.shape)}, its metadata "
                             f"says N×1×{h}×{w} ({c.kind})")
        return y[:, 0]

    def predict_batch(self, images: Sequence[np.ndarray], flip: bool | None = None) -> np.ndarray:
        """``N × h × w`` float32 depth in metres (or disparity, see :attr:`kind`) at input size."""
        flip = self.flip if flip is None else flip
        x = prepare_batch(images, self.input_size, self.contract.mean, self.contract.std)
        y = self._run(x)
        if flip:
            if self.kind != "depth":
                raise InputError(f"{self.path}: --flip on an exported disparity model is not supported")
            y = 0.5 * (y + self._run(np.ascontiguousarray(x[..., ::-1]))[..., ::-1])
        return y

    def predict(self, image: np.ndarray, flip: bool | None = None) -> np.ndarray:
        return self.predict_batch([image], flip=flip)[0]


def _providers(ort: Any, device: str) -> list[str]:
    if device.startswith("cuda"):
        if "CUDAExecutionProvider" not in ort.get_available_providers():
            raise InputError(f"--device {device}: this onnxruntime has no CUDA execution provider "
                             "(pip install onnxruntime-gpu), or use --device cpu")
        return ["CUDAExecutionProvider", "CPUExecutionProvider"]
    if device != "cpu":
        raise InputError(f"--device {device}: an .onnx model runs on cpu or cuda")
    return ["CPUExecutionProvider"]


def load_onnx_predictor(path: str | Path, *, flip: bool = False, device: str = "cpu",
                        name: str | None = None, threads: int | None = None) -> OnnxPredictor:
    """Open an exported model. MissingInputError when absent; InputError when it is no ONNX
    model, not an mde export, or its metadata or graph does not fit the contract."""
    ort = require("onnxruntime", f"running {path}")
    path = Path(path)
    if not path.exists():
        raise MissingInputError(f"{path}: model not found")
    if not path.is_file():
        raise InputError(f"{path}: not a model file")
    if path.stat().st_size > MAX_ONNX_BYTES:
        raise InputError(f"{path}: {path.stat().st_size} bytes, more than an ONNX model holds ({MAX_ONNX_BYTES})")
    opts = ort.SessionOptions()
    opts.log_severity_level = 3  # errors only: onnxruntime's notes would interleave with the progress bar
    if threads:
        opts.intra_op_num_threads = threads
    try:
        session = ort.InferenceSession(str(path), sess_options=opts, providers=_providers(ort, device))
    except InputError:
        raise
    except Exception as exc:  # onnxruntime raises its own Fail/InvalidProtobuf/... classes, not a shared base
        raise InputError(f"{path}: not a readable ONNX model ({type(exc).__name__}: {str(exc)[:200]})") from None
    contract = read_contract(session.get_modelmeta().custom_metadata_map, str(path))
    inputs = {i.name: i for i in session.get_inputs()}
    outputs = {o.name for o in session.get_outputs()}
    inp = inputs.get(contract.input_name)
    if inp is None or contract.output_name not in outputs:
        raise InputError(f"{path}: the graph lacks the input {contract.input_name!r} or output "
                         f"{contract.output_name!r} its metadata names")
    h, w = contract.input_size
    if list(inp.shape)[1:] != [3, h, w]:
        raise InputError(f"{path}: input {inp.name!r} has shape {inp.shape}, metadata says N×3×{h}×{w}")
    return OnnxPredictor(session=session, contract=contract, path=path, flip=flip,
                         name=name or contract.name or path.stem)
