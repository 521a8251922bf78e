"""Training batches: ``mde.data.ShardLoader`` (the Rust loader) behind a small adapter.

The loop only needs ``len(loader)`` (batches per epoch on this rank) and ``epoch(e, start)``
(an iterator over epoch ``e``'s batches from batch ``start`` on, for mid-epoch resume); batches
are dicts ``{"image": N×3×H×W float32 (ImageNet-normalised), "depth": N×1×H×W float32 metres,
0 = invalid, "keys": [...], "index": ...}``. The loader's rules (docs/loader.md): each epoch's
order depends only on ``(seed, epoch)``, rank r takes ``perm[r::W]`` truncated to an equal
count, and a sample's augmentation depends only on ``(seed, epoch, index)``.
"""

from __future__ import annotations

from collections.abc import Generator, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mde import _native
from mde.errors import MissingInputError
from mde.format import Manifest
from mde.format.integrity import check_shard
from mde.format.rows import open_shard

__all__ = ["SourceSpec", "make_loader", "PairedLoader", "split_size", "training_size", "IMAGENET_MEAN", "IMAGENET_STD",
           "normalize_images"]

# The constants' one definition is the Rust core's (mde_core::augment::IMAGENET_MEAN).
IMAGENET_MEAN = np.array(_native.imagenet_mean, np.float32)
IMAGENET_STD = np.array(_native.imagenet_std, np.float32)


@dataclass(frozen=True)
class SourceSpec:
    """A prepared split directory, optionally with depth from a pseudo-label generation."""

    path: Path
    depth_from: Path | None = None
    weight: float = 1.0


def split_size(split_dir: Path) -> tuple[int, int]:
    """Stored image size (H, W) of a prepared split, from its manifest or first row."""
    man = Manifest.read(split_dir).require_complete(split_dir)
    if man.stored_size:
        return man.stored_size
    b = open_shard(check_shard(split_dir, man.shards[0])).get_batch(0)
    return int(b.column("height")[0].as_py()), int(b.column("width")[0].as_py())


def training_size(sources: list[SourceSpec], input_size: list[int] | None) -> tuple[int, int]:
    """The training size: ``data.input_size``, else the stored size of the first source."""
    from mde.errors import InputError
    from mde.format import manifest_path

    for s in sources:
        if not manifest_path(s.path).is_file():
            raise InputError(f"{s.path}: not a prepared split (no manifest.json); run `mde prepare-kitti` first")
    size = (int(input_size[0]), int(input_size[1])) if input_size else split_size(sources[0].path)
    if size[0] % 32 or size[1] % 32:
        raise InputError(
            f"the training size {size[0]}x{size[1]} (the stored size of {sources[0].path}) is not a multiple "
            "of 32; set data.input_size or prepare with such an --image-size (e.g. 256x512)"
        )
    return size


def normalize_images(images_u8: np.ndarray) -> np.ndarray:
    """N×H×W×3 uint8 → N×3×H×W float32, ImageNet mean/std (as the loader and the predictor)."""
    x = images_u8.astype(np.float32) * np.float32(1.0 / 255.0)
    x = (x - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


class _NativeAdapter:
    """``mde.data.ShardLoader`` seen through the ``len`` / ``epoch(e, start)`` interface."""

    def __init__(self, loader: Any) -> None:
        self.loader = loader

    def __len__(self) -> int:
        return len(self.loader)

    def epoch(self, epoch: int, start_batch: int = 0) -> Generator[dict[str, Any], None, None]:
        ld = self.loader
        ld.set_epoch(epoch)
        it = ld.iter(start_batch)
        try:
            yield from it
        finally:
            it.close()  # stops the producer thread when the caller stops early


def make_loader(sources: list[SourceSpec], batch_size: int, *, augment: str | dict[str, Any], seed: int, rank: int = 0,
                world_size: int = 1, shuffle: bool = True, drop_last: bool = True, threads: int | None = None,
                prefetch: int = 2, output_size: tuple[int, int] | None = None,
                confidence: bool = False, pairs: bool = False, normalize: str = "imagenet") -> _NativeAdapter:
    """The Rust loader over ``sources``; ``pairs=True`` yields stereo pairs (``image_right``),
    ``normalize="none"`` RGB in [0, 1] (what the stereo loss compares)."""
    from mde.data import ShardLoader, Source

    for s in sources:
        if not Path(s.path).is_dir():
            raise MissingInputError(f"{s.path}: no such data directory")
        if s.depth_from is not None and not Path(s.depth_from).is_dir():
            raise MissingInputError(f"{s.depth_from}: no such pseudo-label directory")
    srcs = [Source(str(s.path), depth_from=None if s.depth_from is None else str(s.depth_from), weight=s.weight)
            for s in sources]
    ld = ShardLoader(srcs, batch_size, augment=augment, seed=seed, rank=rank, world_size=world_size,
                     shuffle=shuffle, drop_last=drop_last, threads=threads, prefetch=prefetch,
                     normalize=normalize, output_size=output_size, confidence=confidence, pairs=pairs)
    return _NativeAdapter(ld)


class PairedLoader:
    """Noisy Student's batch composition (issue 13 item 4): every step takes a labeled batch and
    a pseudo-labelled batch ``ratio`` times as large, from two loaders over disjoint sources.

    An epoch is one pass over the pseudo-labelled loader; the labeled loader cycles through its
    own epochs, its position a function of the global step (``step // len`` its epoch,
    ``step % len`` its batch), so a resume at any step restores both. Batches are concatenated
    (labeled first) with ``source`` 0 for labeled rows and 1 for pseudo-labelled ones; both
    loaders are rank-sharded, so ranks stay disjoint under DDP.
    """

    def __init__(self, labeled: _NativeAdapter, pseudo: _NativeAdapter) -> None:
        self.labeled, self.pseudo = labeled, pseudo

    def __len__(self) -> int:
        return len(self.pseudo)

    def epoch(self, epoch: int, start_batch: int = 0) -> Iterator[dict[str, Any]]:
        n_lab, n_unl = len(self.labeled), len(self.pseudo)
        step = epoch * n_unl + start_batch
        lab_epoch, lab_batch = divmod(step, n_lab)
        unl = self.pseudo.epoch(epoch, start_batch)
        lab = self.labeled.epoch(lab_epoch, lab_batch)
        try:
            for u in unl:
                try:
                    a = next(lab)
                except StopIteration:
                    lab.close()
                    lab_epoch += 1
                    lab = self.labeled.epoch(lab_epoch, 0)
                    a = next(lab)
                yield _concat(a, u)
        finally:
            lab.close()
            unl.close()


def _concat(a: dict[str, Any], u: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {k: np.concatenate([np.asarray(a[k]), np.asarray(u[k])])
                           for k in ("image", "depth", "index", "seed_index", "confidence", "image_right",
                                     "depth_right") if k in a}
    out["source"] = np.concatenate([np.zeros(len(a["keys"]), np.int32), np.ones(len(u["keys"]), np.int32)])
    out["keys"] = list(a["keys"]) + list(u["keys"])
    if "cutmix" in a and "cutmix" in u:  # donors are batch indices: the pseudo half's move by len(a)
        cu = np.array(u["cutmix"], np.int32)
        cu[:, 0] = np.where(cu[:, 0] >= 0, cu[:, 0] + len(a["keys"]), -1)
        out["cutmix"] = np.concatenate([np.asarray(a["cutmix"], np.int32), cu])
    out["batch"] = u["batch"]
    return out
