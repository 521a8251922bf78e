"""EfficientNet encoder: timm ``features_only`` body (skips at strides 2–32) + 1×1 conv head.

timm's ``features_only`` model drops EfficientNet's head conv, but the thesis's encoder outputs
round(1280·w) channels at stride 32 (2560 for B7), so the head is rebuilt here under the same
attribute names as timm's full model (``conv_head``, ``bn2``). That makes an ImageNet state dict
of the full timm model loadable as-is (SPEC §1.9: mde itself never uses pretrained weights; the
``checkpoint`` path is an opt-in for users who bring their own).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import timm
from timm.layers import make_divisible
from timm.models import clean_state_dict
from torch import Tensor, nn

from mde.errors import InputError, MissingInputError
from mde.model.config import Variant

__all__ = ["EfficientNetEncoder"]

_OUT_INDICES = (0, 1, 2, 3, 4)  # timm stages 0, 1, 2, 4, 6 → strides 2, 4, 8, 16, 32
_TIMM_BODY_PREFIXES = ("conv_stem.", "bn1.", "blocks.")
_TIMM_DROPPED_PREFIXES = ("classifier.",)  # the ImageNet classifier has no place in mde
# `state_dict` / `model` as timm unwraps them; EMA weights are the fallback when neither is there.
_WRAPPER_KEYS = ("state_dict", "model", "state_dict_ema", "model_ema")


class EfficientNetEncoder(nn.Module):
    def __init__(self, variant: Variant, drop_path_rate: float = 0.0) -> None:
        super().__init__()
        self.body = timm.create_model(
            variant.timm_name,
            pretrained=False,
            features_only=True,
            out_indices=_OUT_INDICES,
            drop_path_rate=drop_path_rate,
        )
        info: Any = self.body.feature_info
        self.skip_channels: tuple[int, ...] = tuple(info.channels())
        self.reductions: tuple[int, ...] = tuple(info.reduction())
        # Same rounding rule timm uses for the full model's num_features (its round_channels).
        self.head_channels: int = make_divisible(1280 * variant.width, 8)
        self.conv_head = nn.Conv2d(self.skip_channels[-1], self.head_channels, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(self.head_channels)
        self.act2 = nn.SiLU()
        # timm's EfficientNet init for this conv (normal, fan-out), so the encoder is initialised
        # as timm would initialise the full model.
        nn.init.kaiming_normal_(self.conv_head.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> tuple[list[Tensor], Tensor]:
        """Return the five skip maps (strides 2…32) and the head output (stride 32)."""
        feats = self.body(x)
        head = self.act2(self.bn2(self.conv_head(feats[-1])))
        return feats, head

    def load_checkpoint(self, path: str | os.PathLike[str]) -> None:
        """Load encoder weights from a local file.

        Accepts a timm full-model state dict for the same EfficientNet size (its classifier is
        dropped) or an ``EfficientNetEncoder.state_dict()``, optionally wrapped under
        ``state_dict``/``model`` and/or prefixed ``module.``. ``.safetensors`` or torch files.
        Raises ``InputError`` naming the mismatching keys/shapes instead of loading partially
        (``MissingInputError`` when the file does not exist).
        """
        state = _normalise_keys(_read_state_dict(Path(path)))
        expected = self.state_dict()
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        wrong_shape = sorted(
            f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(v.shape)}"
            for k, v in expected.items()
            if k in state and tuple(state[k].shape) != tuple(v.shape)
        )
        if missing or unexpected or wrong_shape:
            parts = [f"encoder checkpoint {str(path)!r} does not match this encoder"]
            for label, items in (
                ("missing", missing),
                ("unexpected", unexpected),
                ("shape mismatch", wrong_shape),
            ):
                if items:
                    shown = ", ".join(items[:5]) + (" …" if len(items) > 5 else "")
                    parts.append(f"{len(items)} {label}: {shown}")
            if wrong_shape:
                parts.append("is it a checkpoint of a different EfficientNet size?")
            raise InputError("; ".join(parts))
        self.load_state_dict(state, strict=True)


def _read_state_dict(path: Path) -> Mapping[str, Tensor]:
    if not path.is_file():
        raise MissingInputError(f"encoder checkpoint not found: {path}")
    not_a_state_dict = f"encoder checkpoint {str(path)!r} is not a state dict of tensors"
    obj = _read_tensor_file(path)
    if isinstance(obj, Mapping) and not any(isinstance(v, Tensor) for v in obj.values()):
        # the wrappers timm's loader unwraps: training checkpoints keep weights under these keys
        for key in _WRAPPER_KEYS:
            inner = obj.get(key)
            if isinstance(inner, Mapping):
                obj = inner
                break
    if not isinstance(obj, Mapping) or not all(
        isinstance(k, str) and isinstance(v, Tensor) for k, v in obj.items()
    ):
        raise InputError(not_a_state_dict)
    return clean_state_dict(dict(obj))  # DDP `module.` and torch.compile `_orig_mod.` prefixes


def _read_tensor_file(path: Path) -> Any:
    """safetensors, or a torch file through the weights-only unpickler (tensors and plain
    containers; any other global is refused, so a crafted pickle runs nothing). Chosen by content,
    not name. timm's own loader is not used: it picks by file name, and on a TypeError from the
    weights-only load of older timm versions falls back to a full unpickle."""
    import pickle

    import torch

    from mde.format import checkpoint as ckpt_io

    with path.open("rb") as f:
        head = f.read(16)
    if not ckpt_io.is_pickle(head):
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            return load_file(str(path), device="cpu")
        except (SafetensorError, OSError, ValueError) as e:
            raise InputError(f"encoder checkpoint {str(path)!r}: neither safetensors nor a torch file ({e})") from e
    if not ckpt_io.safe_torch_pickles():
        raise InputError(f"encoder checkpoint {str(path)!r}: reading a pickled torch file safely needs torch>=2.6 "
                         f"(found {torch.__version__}); use a .safetensors file")
    try:
        return ckpt_io.load_torch_pickle(path)
    except pickle.UnpicklingError as e:
        raise InputError(f"encoder checkpoint {str(path)!r} holds more than tensors and plain data; refused, "
                         "nothing in it was run") from e
    except Exception as e:  # zip/storage errors of a truncated or foreign file
        raise InputError(f"encoder checkpoint {str(path)!r}: cannot read it ({type(e).__name__}: {e})") from e


def _normalise_keys(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    out: dict[str, Tensor] = {}
    timm_layout = not any(k.removeprefix("module.").startswith("body.") for k in state)
    for key, value in state.items():
        key = key.removeprefix("module.")
        if timm_layout:
            if key.startswith(_TIMM_DROPPED_PREFIXES):
                continue
            if key.startswith(_TIMM_BODY_PREFIXES):
                key = "body." + key
        out[key] = value
    return out
