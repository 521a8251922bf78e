"""``ShardLoader``: shuffled, rank-sharded, augmented batches from prepared Arrow shards.

The work happens in Rust (``mde._native.Loader``): a producer thread decodes and augments on
the loader's own thread pool and hands finished batches over a bounded queue; ``__next__``
waits with the GIL released. Batches arrive as numpy arrays that own their buffers, so
``torch.from_numpy`` wraps them without a copy.

Rules (docs/loader.md):

* **Determinism**: the epoch order depends only on ``(seed, epoch)``; a sample's augmentation
  only on ``(seed, epoch, seed_index)``. Threads, prefetch and world size change neither.
* **Rank sharding**: every rank computes the same order ``perm`` and takes
  ``perm[rank::world_size]``, truncated to ``len(perm) // world_size``, so every rank runs the
  same number of steps; the last ``len(perm) % world_size`` samples of each epoch's permutation
  are skipped.
* **Fork**: use it in the main process (``num_workers=0`` style). The pool and caches are
  created per process id, so a forked child may build a *new* iterator (from this loader or a
  new one); an iterator created before the fork raises in the child, and the parent is unaffected.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

from mde import _native
from mde.cpus import default_workers as default_threads  # the loader's name for the rule mde.cpus owns

from .augment import AugmentSpec, resolve

NORMALIZE: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]] | None] = {
    "imagenet": (_native.imagenet_mean, _native.imagenet_std),  # defined once, in the Rust core
    "none": None,
}


@dataclass(frozen=True)
class Source:
    """A split directory (``manifest.json`` + shards), or a single ``.arrow`` shard.

    ``depth_from``: a pseudo-label generation directory whose rows carry depth for the same
    keys (joined by key; every key of ``path`` must be present). It replaces any depth stored in
    ``path``. Without depth from either, the source yields all-zero (invalid) depth.

    ``weight``: how often each of this source's rows is drawn relative to other sources' rows
    (1.0 = as often; the epoch length stays the number of rows in the union).
    """

    path: str | os.PathLike[str]
    depth_from: str | os.PathLike[str] | None = None
    weight: float = 1.0


SourceLike = Source | str | os.PathLike[str]


def _sources(sources: SourceLike | Iterable[SourceLike]) -> list[Source]:
    if isinstance(sources, (Source, str, os.PathLike)):
        sources = [sources]
    out = [s if isinstance(s, Source) else Source(s) for s in sources]
    if not out:
        raise ValueError("ShardLoader needs at least one source")
    return out


def _normalize(normalize: str | tuple[Sequence[float], Sequence[float]] | None):
    if normalize is None:
        return None
    if isinstance(normalize, str):
        if normalize not in NORMALIZE:
            raise ValueError(f"normalize must be one of {tuple(NORMALIZE)} or (mean, std), got {normalize!r}")
        return NORMALIZE[normalize]
    mean, std = normalize
    mean, std = tuple(float(x) for x in mean), tuple(float(x) for x in std)
    if len(mean) != 3 or len(std) != 3:
        raise ValueError("normalize=(mean, std) needs three values each")
    return mean, std


def _as_numpy(a: Any) -> np.ndarray:
    if isinstance(a, np.ndarray):
        return a
    if hasattr(a, "numpy"):  # a CPU torch tensor (e.g. pinned): .numpy() shares its memory
        return a.numpy()
    raise TypeError(f"buffers must be numpy arrays or CPU tensors, got {type(a).__name__}")


class ShardLoader:
    """Iterable over one epoch of batches for this rank; see the module docstring.

    Each batch is a dict: ``image`` float32 (B, 3, H, W) (normalised unless ``normalize="none"``),
    ``depth`` float32 (B, 1, H, W) metres (0 = invalid), ``keys`` list[str], ``index`` int64 (B,)
    global sample ids (row in the union of the sources, in source order), ``seed_index`` int64
    (B,) the index that seeded the augmentation (``index`` unless a row is drawn more than once
    in an epoch), ``source`` int32 (B,) source number, ``cutmix`` int32 (B, 5) what CutMix did to
    each sample (``[donor, top, left, height, width]``, the donor an index into this batch;
    ``[-1, 0, 0, 0, 0]`` when it received no box, always with ``cutmix_p = 0``, see
    ``mde.data.augment``) and ``batch`` (its number in the epoch).
    With ``confidence=True`` also ``confidence`` float32 (B, 1, H, W): a pseudo-label's stored
    confidence under the same geometry as its depth (0 where it has none), 1 on a GT row, 0 on a
    row without depth; every pseudo-label generation must then have a confidence column.

    With ``pairs=True`` a sample is a stereo pair: a frame with both an ``l`` and an ``r`` row in
    the same source (joined by key; rows without a partner are left out, see ``unpaired``).
    ``image``/``depth`` are then the left views and ``image_right``/``depth_right`` the right
    ones, ``keys`` the left keys, ``index`` the pair ids (``key(index)`` gives the left key).
    One augmentation draw per pair: the photometric block on both views alike and the flip as
    a flip-swap (left ← flip(right), right ← flip(left)); a crop or rotation is refused (use
    ``augment="monodepth"``), and so is ``confidence``.

    ``quasi_window=W`` (> 0, with ``shuffle``) replaces the uniform shuffle by a quasi-random
    order: record batches permuted, the rows of every W consecutive ones shuffled together, and
    each rank a contiguous run of that order. A compressed record batch is then decompressed
    about once an epoch (with ``cache_mb`` holding W batches' columns) rather than once per
    row, at the price of batches drawn from few record batches (neighbouring, correlated
    frames); docs/loader.md says what it does to the sampling. Off (0) by default.
    """

    def __init__(
        self,
        sources: SourceLike | Iterable[SourceLike],
        batch_size: int,
        *,
        augment: AugmentSpec = "none",
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        shuffle: bool = True,
        drop_last: bool = True,
        threads: int | None = None,
        prefetch: int = 2,
        normalize: str | tuple[Sequence[float], Sequence[float]] | None = "imagenet",
        weights: Sequence[float] | None = None,
        output_size: tuple[int, int] | None = None,
        cache_mb: int = 256,
        confidence: bool = False,
        pairs: bool = False,
        quasi_window: int = 0,
    ) -> None:
        from mde import _native

        self.sources = _sources(sources)
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} must be in [0, world_size={world_size})")
        if prefetch < 0:
            raise ValueError(f"prefetch must be >= 0, got {prefetch}")
        if quasi_window < 0:
            raise ValueError(f"quasi_window must be >= 0, got {quasi_window}")
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.threads = default_threads() if threads is None else int(threads)
        self._native = _native.Loader(
            [(str(s.path), None if s.depth_from is None else str(s.depth_from), float(s.weight)) for s in self.sources],
            self.batch_size,
            seed=self.seed,
            rank=self.rank,
            world_size=self.world_size,
            shuffle=bool(shuffle),
            drop_last=bool(drop_last),
            threads=self.threads,
            prefetch=int(prefetch),
            normalize=_normalize(normalize),
            augment=resolve(augment),
            weights=None if weights is None else [float(w) for w in weights],
            output_size=None if output_size is None else (int(output_size[0]), int(output_size[1])),
            cache_mb=int(cache_mb),
            confidence=bool(confidence),
            pairs=bool(pairs),
            quasi_window=int(quasi_window),
        )
        self.pairs = bool(pairs)
        self._epoch = 0
        self._resume = 0  # start batch of the next __iter__ (from load_state_dict)
        self._consumed = 0  # batches handed out in the current epoch by the latest iterator
        self._token = 0

    # -- sizes ---------------------------------------------------------------------------------
    def __len__(self) -> int:
        """Batches per epoch for this rank."""
        return self._native.num_batches

    @property
    def num_samples(self) -> int:
        """Samples per epoch for this rank (``epoch_len // world_size``)."""
        return self._native.num_samples

    @property
    def epoch_len(self) -> int:
        """Samples per epoch over all ranks, before the truncation."""
        return self._native.epoch_len

    @property
    def num_rows(self) -> int:
        """Rows in the union of the sources."""
        return self._native.num_rows

    @property
    def num_pairs(self) -> int | None:
        """Stereo pairs indexed (``None`` unless ``pairs=True``)."""
        return self._native.num_pairs

    @property
    def unpaired(self) -> int:
        """Rows left out of pair mode for want of a partner in their source (0 without pairs)."""
        return self._native.unpaired

    @property
    def source_counts(self) -> list[int]:
        """Samples each source contributes to an epoch (over all ranks)."""
        return self._native.source_counts

    @property
    def output_size(self) -> tuple[int, int]:
        return self._native.output_size

    @property
    def augment(self) -> dict[str, Any]:
        """The resolved augmentation config."""
        return dict(self._native.augment)

    @property
    def epoch(self) -> int:
        return self._epoch

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch the next iteration yields (changes the order and the augmentation)."""
        if epoch < 0:
            raise ValueError(f"epoch must be >= 0, got {epoch}")
        self._epoch = int(epoch)
        self._resume = 0
        self._consumed = 0

    def key(self, index: int) -> str:
        """The key of a global sample id."""
        return self._native.key(int(index))

    def epoch_indices(self, epoch: int | None = None) -> np.ndarray:
        """This rank's global sample ids for an epoch, in iteration order."""
        rows, _ = self._native.epoch_indices(self._epoch if epoch is None else int(epoch))
        return rows

    def load_batch(self, number: int, epoch: int | None = None) -> dict[str, Any]:
        """Decode one batch synchronously (random access; the same data iteration yields)."""
        return dict(self._native.load_batch(self._epoch if epoch is None else int(epoch), int(number)))

    # -- iteration -----------------------------------------------------------------------------
    def __iter__(self) -> "EpochIterator":
        return self.iter()

    def iter(self, start_batch: int | None = None, *, buffers: Sequence[tuple[Any, Any]] | None = None) -> "EpochIterator":
        """Iterate the current epoch from ``start_batch`` (default: where ``load_state_dict`` left
        off, else 0). Skipping ahead costs nothing: no skipped sample is read.

        ``buffers``: optional list of ``(image, depth)`` float32 arrays of shapes
        (B, 3, H, W) / (B, 1, H, W) (numpy, or CPU tensors e.g. pinned) used round-robin; each
        batch is copied into the next pair and the yielded ``image``/``depth`` are views of it.
        """
        start = self._resume if start_batch is None else int(start_batch)
        if start < 0:
            raise ValueError(f"start_batch must be >= 0, got {start}")
        self._resume = 0
        self._token += 1
        return EpochIterator(self, self._epoch, start, buffers, self._token)

    # -- resume --------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, int]:
        """Where training stands: the epoch and the batches already consumed in it."""
        return {
            "epoch": self._epoch,
            "batches": self._consumed,
            "seed": self.seed,
            "world_size": self.world_size,
            "num_batches": len(self),
        }

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        """Resume: the next iteration starts at ``state["batches"]`` of ``state["epoch"]``."""
        for k in ("seed", "world_size"):
            if k in state and int(state[k]) != getattr(self, k):
                raise ValueError(
                    f"state was saved with {k}={state[k]} but this loader has {k}={getattr(self, k)}: "
                    "the sample order would differ"
                )
        self._epoch = int(state["epoch"])
        self._resume = int(state.get("batches", 0))
        self._consumed = self._resume

    def __repr__(self) -> str:
        return (
            f"ShardLoader({len(self.sources)} sources, {self.num_rows} rows, batch_size={self.batch_size}, "
            f"rank={self.rank}/{self.world_size}, {len(self)} batches/epoch, threads={self.threads})"
        )


class EpochIterator(Iterator[dict[str, Any]]):
    """One epoch of batches; stops the producer thread when closed or garbage-collected."""

    def __init__(self, loader: ShardLoader, epoch: int, start: int, buffers, token: int) -> None:
        self._loader = loader
        self._token = token
        self.epoch = epoch
        self._it = loader._native.iter(epoch, start)
        loader._consumed = min(start, len(loader))
        self._buffers = None if buffers is None else [(_as_numpy(i), _as_numpy(d)) for i, d in buffers]
        if self._buffers is not None and not self._buffers:
            raise ValueError("buffers must hold at least one (image, depth) pair")
        self._k = 0

    def __iter__(self) -> "EpochIterator":
        return self

    def __len__(self) -> int:
        return self._it.remaining

    def __next__(self) -> dict[str, Any]:
        b: dict[str, Any]
        if self._buffers is None:
            b = dict(next(self._it))
        else:
            img, dep = self._buffers[self._k % len(self._buffers)]
            meta = self._it.next_into(img, dep)
            if meta is None:
                raise StopIteration
            n = meta["n"]
            b = {"image": img[:n], "depth": dep[:n], "keys": meta["keys"], "index": meta["index"],
                 "seed_index": meta["seed_index"], "source": meta["source"], "cutmix": meta["cutmix"],
                 "batch": meta["batch"]}
            for k in ("confidence", "image_right", "depth_right"):
                if k in meta:  # not copied into the buffers: arrays of their own
                    b[k] = meta[k]
            self._k += 1
        if self._loader._token == self._token:
            self._loader._consumed = b["batch"] + 1
        return b

    def close(self) -> None:
        self._it.close()

    def __enter__(self) -> "EpochIterator":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

