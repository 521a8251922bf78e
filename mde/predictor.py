"""Run a trained checkpoint on native RGB frames.

Its own module just above the model in the layers: training (row labels), pseudo-labelling (the
teacher), ``mde export`` and evaluation all load checkpoints through it, and none of them may
import another for it. ``mde.eval`` re-exports :func:`load_predictor` and :class:`Predictor`.

Checkpoint contract (written by the training code, or by anyone with
``mde.format.checkpoint.save_atomic(dict, path)``; read with :func:`load_checkpoint`, which parses
safetensors and JSON only and so never runs anything in the file)::

    {
      "model_config": {...},          # for mde.model.create_from_config(cfg)
      "model": state_dict,
      "input_size": [H, W],           # e.g. [256, 512]
      "name": "Student-1",            # optional, used as the table row label
      "generation": 1,                # optional (0 = teacher)
      "train_data": "unl. + GT",      # optional, the "train data" column of Table 4.12
    }

The model maps ``N×3×H×W`` ImageNet-normalised float input to ``N×1×H×W`` depth in metres; a
model whose ``prediction_kind`` is ``"disparity"`` (``mde.model.stereo``) returns disparity scales
instead, and the predictor returns the left view's full-resolution disparity (a fraction of the
width; :attr:`Predictor.kind`).

:class:`Predictor` resizes the native uint8 RGB frame to ``input_size`` (bilinear, antialiased,
on ``[0, 1]`` floats), normalises with ImageNet mean/std, runs the model in eval mode under
``torch.inference_mode()`` and returns the depth **at input size** (the evaluator resizes it to
the GT grid). ``flip=True`` averages with the prediction of the mirrored image, mirrored back —
off by default, as the protocol (SPEC §3) has no flip post-processing. For a disparity model it
is Monodepth's post-processing instead (:func:`monodepth_post_process`): the mirrored image's
disparity at the left border, the plain one at the right border, their mean in between.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mde import _native
from mde.errors import DependencyError, InputError, MissingInputError
from mde.format.atomic import sha256_file
from mde.format.checkpoint_meta import MAX_INPUT_PIXELS, check_model_meta

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "Predictor",
    "load_checkpoint",
    "load_predictor",
    "monodepth_post_process",
    "default_name",
    "default_train_data",
    "MAX_INPUT_PIXELS",
]

# The constants' one definition is the Rust core's (mde_core::augment::IMAGENET_MEAN).
IMAGENET_MEAN = _native.imagenet_mean
IMAGENET_STD = _native.imagenet_std


def _create_model(model_config: Mapping[str, Any]) -> Any:
    """Build the network of a checkpoint (indirection so tests can substitute a stand-in)."""
    from mde.model import create_from_config

    return create_from_config(model_config)


def model_from_checkpoint(ckpt: Mapping[str, Any], where: str,
                          model_factory: Callable[[Mapping[str, Any]], Any] | None = None) -> Any:
    """The network of a loaded checkpoint with its weights; a model_config that does not build
    or weights that do not fit it are an InputError naming ``where``."""
    factory = model_factory or _create_model
    try:
        model = factory(ckpt["model_config"])
    except ImportError as exc:
        raise DependencyError(f"{where}: cannot build the model, an import failed: {exc}") from exc
    except (ValueError, TypeError, KeyError) as exc:
        raise InputError(f"{where}: bad model_config ({exc})") from exc
    state = ckpt["model"]
    if isinstance(state, Mapping) and state and all(str(k).startswith("module.") for k in state):
        state = {str(k)[len("module."):]: v for k, v in state.items()}  # saved from a DDP wrapper
    try:
        model.load_state_dict(state)
    except (RuntimeError, KeyError, ValueError) as exc:
        raise InputError(f"{where}: state_dict does not fit model_config ({exc})") from exc
    return model


def default_name(generation: int | None) -> str:
    """Thesis naming: generation 0 → ``Teacher``, g ≥ 1 → ``Student-g``."""
    if generation is None:
        return "model"
    return "Teacher" if int(generation) == 0 else f"Student-{int(generation)}"


def default_train_data(generation: int | None) -> str:
    """Table 4.12's "train data" column: ``GT`` for the teacher, ``unl. + GT`` for students."""
    if generation is None:
        return ""
    return "GT" if int(generation) == 0 else "unl. + GT"


@dataclass
class Predictor:
    """A model plus its input size; call :meth:`predict` on ``H × W × 3`` uint8 RGB frames."""

    model: Any  # torch.nn.Module
    input_size: tuple[int, int]
    name: str = "model"
    generation: int | None = None
    train_data: str = ""
    flip: bool = False
    device: str = "cpu"
    checkpoint: Path | None = None
    checkpoint_sha256: str | None = None

    def __post_init__(self) -> None:
        self.input_size = (int(self.input_size[0]), int(self.input_size[1]))
        self.model.to(self.device)
        self.model.eval()

    def _prepare(self, images: Sequence[np.ndarray]) -> Any:
        import torch
        import torch.nn.functional as F

        h, w = self.input_size
        batch = []
        for img in images:
            a = np.asarray(img)
            if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
                raise InputError(f"expected an H×W×3 uint8 RGB image, got {a.dtype} {a.shape}")
            t = torch.tensor(a, device=self.device).permute(2, 0, 1).float().div_(255.0)
            if t.shape[1:] != (h, w):
                t = F.interpolate(t[None], size=(h, w), mode="bilinear", align_corners=False,
                                  antialias=True)[0]
            batch.append(t)
        x = torch.stack(batch)
        mean = torch.tensor(IMAGENET_MEAN, device=self.device).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD, device=self.device).view(1, 3, 1, 1)
        return (x - mean) / std

    @property
    def kind(self) -> str:
        """``depth`` (metres) or ``disparity`` (a fraction of the width, left view) — what the
        model's ``prediction_kind`` says (disparity models of the stereo objective)."""
        return str(getattr(self.model, "prediction_kind", "depth"))

    def _forward(self, x: Any) -> Any:
        out = self.model(x)
        if self.kind == "disparity":
            # stereo models: a list of scales of N×2×H×W (left, right); the left one is scored
            if isinstance(out, (tuple, list)):
                out = out[0]
            return out[:, 0].float()
        if isinstance(out, Mapping):
            out = out["depth"]
        elif isinstance(out, (tuple, list)):
            out = out[0]
        if out.ndim == 4:
            if out.shape[1] != 1:
                raise ValueError(f"model returned {tuple(out.shape)}; expected N×1×H×W depth")
            out = out[:, 0]
        return out.float()

    def predict_batch(self, images: Sequence[np.ndarray], flip: bool | None = None) -> np.ndarray:
        """``N × h × w`` float32 depth (metres) — or disparity, see :attr:`kind` — at the model's
        output size (normally input size)."""
        import torch

        flip = self.flip if flip is None else flip
        self.model.eval()
        with torch.inference_mode():
            x = self._prepare(images)
            if flip:
                n = x.shape[0]
                y = self._forward(torch.cat([x, torch.flip(x, dims=[3])]))
                if self.kind == "disparity":
                    y = monodepth_post_process(y[:n], torch.flip(y[n:], dims=[2]))
                else:
                    y = 0.5 * (y[:n] + torch.flip(y[n:], dims=[2]))
            else:
                y = self._forward(x)
        return y.cpu().numpy().astype(np.float32, copy=False)

    def predict(self, image: np.ndarray, flip: bool | None = None) -> np.ndarray:
        """``h × w`` float32 depth in metres for one frame."""
        return self.predict_batch([image], flip=flip)[0]


def monodepth_post_process(disp: Any, disp_flipped_back: Any) -> Any:
    """Monodepth's test-time blend of a left disparity ``disp`` (N×H×W) with the disparity of
    the mirrored image, mirrored back. Near the left border the plain prediction sees the
    occlusion that stereo training leaves there (the right camera cannot see it) and the mirrored
    one does not, and the other way round at the right border; so the result takes the mirrored
    one over the left 5 % of the width, the plain one over the right 5 %, their mean in the
    middle, with linear ramps 5 % wide in between (the paper's description; weights from the
    normalised column position u in [0, 1]: w_left = 1 − clip(20·(u − 0.05), 0, 1), w_right =
    w_left mirrored)."""
    import torch

    w = disp.shape[-1]
    u = torch.linspace(0.0, 1.0, w, device=disp.device, dtype=disp.dtype)
    w_left = 1.0 - (20.0 * (u - 0.05)).clamp(0.0, 1.0)
    w_right = torch.flip(w_left, dims=[0])
    mean = 0.5 * (disp + disp_flipped_back)
    return w_left * disp_flipped_back + w_right * disp + (1.0 - w_left - w_right) * mean


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint's model part (no optimiser or RNG tensors) and check the keys of the
    contract and that every floating-point weight is finite. MissingInputError (exit 3) when the
    file does not exist; InputError if malformed, if a weight is NaN or infinite (naming the
    first such tensor), or if it is a pickle (with the ``mde convert-checkpoint`` command that
    converts one). Evaluation, prediction and pseudo-labelling all load through here."""
    try:
        import safetensors  # noqa: F401
        import torch  # noqa: F401
    except ImportError as exc:
        raise DependencyError(f"loading {path} needs torch and safetensors (pip install 'mde[train]')") from exc
    from mde.format import checkpoint as ckpt_io

    path = Path(path)
    if not path.exists():
        raise MissingInputError(f"{path}: checkpoint not found")
    if not path.is_file():
        raise InputError(f"{path}: not a checkpoint file")
    ckpt = ckpt_io.load(path, resume_state=False)
    _validate(ckpt, str(path))
    _check_finite(ckpt["model"], str(path))
    return ckpt


def _check_finite(state: Any, where: str) -> None:
    """InputError naming the first (in key order) floating-point tensor holding NaN or ±Inf:
    such weights predict nothing meaningful (NaN depth scores as AbsRel 1 and writes all-zero
    pseudo-labels), so they are refused rather than used."""
    import torch

    if not isinstance(state, Mapping):
        raise InputError(f"{where}: checkpoint 'model' is a {type(state).__name__}, expected a state dict")
    for name in sorted(state):
        t = state[name]
        if isinstance(t, torch.Tensor) and (t.is_floating_point() or t.is_complex()) and t.numel():
            finite = torch.isfinite(t)
            if not bool(finite.all()):
                bad = int((~finite).sum())
                kind = "NaN" if bool(torch.isnan(t).any()) else "infinite"
                raise InputError(f"{where}: weight {name!r} holds {bad} non-finite value(s) ({kind}); "
                                 "the checkpoint is damaged or its training diverged, refusing to use it")


def _validate(ckpt: Any, where: str) -> None:
    check_model_meta(ckpt, where)  # one schema for every reader of the contract


def load_predictor(
    ckpt: str | Path | Mapping[str, Any],
    *,
    flip: bool = False,
    device: str = "cpu",
    model_factory: Callable[[Mapping[str, Any]], Any] | None = None,
    name: str | None = None,
) -> Predictor:
    """Build a :class:`Predictor` from a checkpoint path or an already loaded checkpoint dict.

    ``model_factory(model_config) -> nn.Module`` defaults to ``mde.model.create_from_config``.
    The row label is ``name``, else the checkpoint's ``name``, else Teacher/Student-g from its
    ``generation``, else the file stem.
    """
    path: Path | None = None
    sha = None
    if isinstance(ckpt, (str, Path)):
        path = Path(ckpt)
        ckpt = load_checkpoint(path)
        sha = sha256_file(path)
    else:
        _validate(ckpt, "checkpoint")
    where = str(path) if path else "checkpoint"
    model = model_from_checkpoint(ckpt, where, model_factory)
    generation = ckpt.get("generation")
    label = name or ckpt.get("name") or (
        default_name(generation) if generation is not None else (path.stem if path else "model")
    )
    return Predictor(
        model=model,
        input_size=tuple(ckpt["input_size"]),  # type: ignore[arg-type]
        name=str(label),
        generation=None if generation is None else int(generation),
        train_data=str(ckpt.get("train_data") or default_train_data(generation)),
        flip=flip,
        device=device,
        checkpoint=path,
        checkpoint_sha256=sha,
    )
