"""Augmentation presets and the per-sample augmentation used by the loader (implemented in Rust).

Presets (SPEC §1.6; ``student`` and ``student-strong`` are [decision]s):

==============  ======  ===========================================================  ========  ========  ============
preset          h-flip  colour block (all-or-nothing)                                crop      rotation  RandAugment
==============  ======  ===========================================================  ========  ========  ============
none            —       —                                                            —         —         —
default         p 0.5   p 0.5: gamma, brightness, per-channel gain each U(0.9, 1.1)  —         U(±1°)    —
student         p 0.5   p 0.5: gamma U(0.9, 1.1); brightness, gain, saturation       p 0.5,    U(±2.5°)  —
                        U(0.8, 1.2)                                                  s U(0.8,
                                                                                     1), keep
student-strong  p 0.5   as ``student``                                               as        U(±2.5°)  N 2, M 27
                                                                                     student,
                                                                                     depth × s
monodepth       p 0.5   p 0.5: gamma U(0.8, 1.2), brightness U(0.5, 2.0), per-       —         —         —
                        channel gain U(0.8, 1.2)
==============  ======  ===========================================================  ========  ========  ============

``monodepth`` is Monodepth's stereo-pair augmentation, for ``ShardLoader(..., pairs=True)``
(there the flip is a flip-swap of the two views; crop and rotation are refused).

A config dict has the keys of ``preset("none")`` (``hflip_p``, ``color_p``, ``gamma``,
``brightness``, ``gain``, ``saturation``, ``crop_p``, ``crop_scale``, ``rotate_p``,
``rotate_deg``, ``crop_depth``, ``randaugment_n``, ``randaugment_m``, ``cutmix_p``,
``cutmix_area``) and may name a base with ``"preset"``: ``{"preset": "default", "rotate_p": 0}``.
No preset turns CutMix on (``cutmix_p`` 0, ``cutmix_area`` [0.02, 0.4] everywhere).

``crop_depth``: a crop of side scale s stretched to the output size makes the scene look 1/s
times closer; ``"scale"`` multiplies the depth target by s so depth stays consistent with the
image (pinhole: depth × apparent size is unchanged), ``"keep"`` (the older presets) leaves it.
``randaugment_n`` photometric RandAugment operations per sample (0 = off) at magnitude
``randaugment_m`` on the 0–30 scale (docs/loader.md).

``cutmix_p``: CutMix between the pseudo-labelled samples of a batch (docs/loader.md, "CutMix"):
each one receives, with this probability, a box of another pseudo-labelled sample's image and
label (confidence, both views of a pair) at the same position, its area a fraction
U(``cutmix_area``) of the image, with the image's aspect ratio. It acts on the loader's batches,
not on one sample, so ``augment_sample`` ignores it. The sugar key ``cutmix`` stands for both:
``true`` = ``cutmix_p`` 0.5 and ``cutmix_area`` [0.02, 0.4], ``false`` = ``cutmix_p`` 0, a mapping
``{"p": .., "area": [lo, hi]}`` (either key optional, defaults 0.5 and [0.02, 0.4]); ``resolve``
expands it into the flat keys, so ``canonical`` (and the config hash) sees only those.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from mde.errors import InputError

# The one Python list of preset names (``data.augment`` in the training config adds "auto" to
# it). The presets themselves live in Rust (``AugmentConfig::PRESETS``), which the bindings do
# not export as a list: tests/test_config.py checks this tuple against the native module.
PRESETS = ("none", "default", "student", "student-strong", "monodepth")

AugmentSpec = str | Mapping[str, Any] | None

# What the ``cutmix`` sugar key means when it is ``true`` (or a mapping that leaves a key out).
CUTMIX_P = 0.5
CUTMIX_AREA = (0.02, 0.4)


def preset(name: str) -> dict[str, Any]:
    """The full configuration dict of a preset."""
    from mde import _native

    return dict(_native.augment_preset(name))


def resolve(augment: AugmentSpec) -> str | dict[str, Any] | None:
    """Validate an ``augment=`` argument early (a preset name or a config dict); a dict's
    ``cutmix`` sugar becomes ``cutmix_p`` and ``cutmix_area`` (module docstring)."""
    if augment is None or isinstance(augment, str):
        if augment is not None and augment not in PRESETS:
            raise ValueError(f"augment must be one of {PRESETS} or a dict, got {augment!r}")
        return augment
    if isinstance(augment, Mapping):
        out = {k: (list(v) if isinstance(v, tuple) else v) for k, v in augment.items()}
        if "cutmix" in out:
            both = [k for k in ("cutmix_p", "cutmix_area") if k in out]
            if both:
                raise InputError(f"augmentation config: cutmix and {', '.join(both)} both given; use one spelling")
            out.update(_cutmix(out.pop("cutmix")))
        return out
    raise TypeError(f"augment must be a preset name or a dict, got {type(augment).__name__}")


def _cutmix(v: Any) -> dict[str, Any]:
    """The flat keys that a ``cutmix`` value (``true``, ``false`` or ``{p, area}``) stands for;
    the values themselves are checked by the loader's parser."""
    if isinstance(v, bool):
        return {"cutmix_p": CUTMIX_P, "cutmix_area": list(CUTMIX_AREA)} if v else {"cutmix_p": 0.0}
    if isinstance(v, Mapping):
        unknown = sorted(set(v) - {"p", "area"})
        if unknown:
            raise InputError(f"augmentation config: cutmix: unknown key(s) {unknown} (expected 'p', 'area')")
        area = v.get("area", CUTMIX_AREA)
        return {"cutmix_p": v.get("p", CUTMIX_P), "cutmix_area": list(area) if isinstance(area, tuple) else area}
    raise InputError(f"augmentation config: cutmix must be true, false or a mapping {{p, area}}, got {v!r}")


def config(augment: AugmentSpec) -> dict[str, Any]:
    """The full configuration (every key) that ``augment`` describes, validated by the loader's
    own parser: ``ValueError`` names an unknown key or a value out of range."""
    from mde import _native

    return dict(_native.augment_config(resolve(augment)))


def canonical(augment: str | Mapping[str, Any]) -> str | dict[str, Any]:
    """The one spelling of an augmentation for hashing: a preset name stays a name; a mapping
    becomes ``{"preset": base, <keys that differ from the base>}`` in the loader's types (floats,
    lists), or the base's name when nothing differs. So key order, ``1`` vs ``1.0``, tuples vs
    lists and keys restating the base never change a config hash, and keys added to the loader
    later (at their defaults) do not either."""
    if isinstance(augment, str):
        resolve(augment)
        return augment
    if not isinstance(augment, Mapping):
        raise TypeError(f"augment must be a preset name or a mapping, got {type(augment).__name__}")
    base = augment.get("preset", "none")
    if not isinstance(base, str) or base not in PRESETS:
        raise ValueError(f"augment: preset must be one of {PRESETS}, got {base!r}")
    full, ref = config(augment), preset(base)
    diff = {k: v for k, v in full.items() if v != ref[k]}
    return {"preset": base, **diff} if diff else base


def augment_sample(
    image: np.ndarray,
    depth: np.ndarray | None,
    config: AugmentSpec,
    seed: int,
    epoch: int,
    index: int,
    *,
    output_size: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Augment one sample exactly as the loader does for ``(seed, epoch, index)``.

    ``image`` is (H, W, 3) uint8, ``depth`` (H, W) float32 metres (0 = invalid) or None.
    Returns the image as (3, H, W) float32 in [0, 1] (not normalised), the depth (H, W) float32
    and the drawn parameters (``flip``, ``color``, ``gamma``, ``brightness``, ``gain``,
    ``saturation``, ``crop``, ``crop_scale``, ``crop_box`` = (top, left, height, width) or None,
    ``rotate``, ``angle`` in degrees, ``depth_scale`` (the factor applied to depth, 1 unless
    ``crop_depth = "scale"`` and a crop), ``randaugment`` = [(operation, argument), …]).
    """
    from mde import _native

    image = np.ascontiguousarray(image, dtype=np.uint8)
    if depth is not None:
        depth = np.ascontiguousarray(depth, dtype=np.float32)
    img, dep, params = _native.augment_sample(image, depth, resolve(config), seed, epoch, index,
                                              output_size=output_size)
    return img, dep, dict(params)
