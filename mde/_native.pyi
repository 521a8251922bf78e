"""Type stubs for mde._native, the pyo3 bindings of the Rust core (checked by mypy.stubtest)."""

from os import PathLike
from pathlib import Path
from typing import Any, final

import numpy as np
import numpy.typing as npt

# The native module raises mde's own exception classes; these are the same objects.
from mde.errors import KittiFormatError as KittiFormatError
from mde.errors import MdeError as MdeError
from mde.errors import ShardError as ShardError

__all__ = [
    "KittiFormatError",
    "Loader",
    "LoaderIterator",
    "MdeError",
    "PrepareWriter",
    "PseudoWriter",
    "ShardError",
    "__version__",
    "augment_preset",
    "augment_sample",
    "build_profile",
    "check_shard",
    "crop_box",
    "load_stereo_calib",
    "parse_key",
    "project_points",
    "project_velodyne",
    "read_calib",
    "read_depth_png",
    "read_pseudo",
    "read_rgb_png",
    "read_shard",
    "read_split",
    "read_velodyne",
    "resize_depth",
    "resize_image",
    "shard_format_version",
    "shard_hashes_computed",
    "verify_shard",
    "write_png",
]

__version__: str
build_profile: str
shard_format_version: int

_Path = str | PathLike[str]

def read_calib(path: _Path) -> dict[str, list[float] | str]: ...
def load_stereo_calib(date_dir: _Path, camera: int) -> dict[str, Any]: ...
def read_velodyne(path: _Path) -> npt.NDArray[np.float32]: ...
def project_velodyne(
    points: npt.NDArray[np.float32], date_dir: _Path, camera: int, mode: str = "camera_z"
) -> npt.NDArray[np.float32]: ...
def project_points(
    points: npt.NDArray[np.float32],
    velo_to_image: npt.NDArray[np.float64],
    width: int,
    height: int,
    mode: str = "camera_z",
) -> npt.NDArray[np.float32]: ...
def read_rgb_png(path: _Path) -> npt.NDArray[np.uint8]: ...
def read_depth_png(path: _Path) -> npt.NDArray[np.uint16]: ...
def write_png(path: _Path, array: npt.NDArray[np.uint8] | npt.NDArray[np.uint16]) -> None: ...
def resize_image(
    image: npt.NDArray[np.uint8], height: int, width: int, filter: str = "bilinear"
) -> npt.NDArray[np.uint8]: ...
def resize_depth(depth: npt.NDArray[Any], height: int, width: int, mode: str = "nearest") -> npt.NDArray[Any]: ...
def crop_box(name: str, height: int, width: int) -> tuple[int, int, int, int]: ...
def read_split(path: _Path) -> list[str]: ...
def parse_key(line: str) -> str: ...
def verify_shard(path: _Path) -> int: ...
def read_shard(path: _Path) -> list[dict[str, Any]]: ...
def check_shard(path: _Path, *, bytes: int | None = None, sha256: str | None = None) -> None: ...
def shard_hashes_computed() -> int: ...

@final
class PrepareWriter:
    def __new__(
        cls,
        path: _Path,
        raw_root: _Path,
        depth: str = "none",
        *,
        annotated_root: _Path | None = None,
        size: tuple[int, int] | None = None,
        image_filter: str = "bilinear",
        depth_resize: str = "nearest",
        missing_depth_is_null: bool = False,
        compression: str = "zstd",
        compression_level: int | None = None,
        metadata: dict[str, str] | None = None,
        workers: int = 1,
        batch_rows: int = 16,
    ) -> PrepareWriter: ...
    def add(self, keys: list[str]) -> list[str]: ...
    def finish(self) -> int: ...
    def abort(self) -> None: ...
    @property
    def rows(self) -> int: ...

# ---- augmentation, loader and pseudo-label shards (docs/loader.md) -------------------------

def augment_preset(name: str) -> dict[str, Any]: ...
def augment_sample(
    image: npt.NDArray[np.uint8],
    depth: npt.NDArray[np.float32] | None,
    config: str | dict[str, Any] | None,
    seed: int,
    epoch: int,
    index: int,
    *,
    output_size: tuple[int, int] | None = None,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], dict[str, Any]]: ...
@final
class Loader:
    def __new__(
        cls,
        sources: list[tuple[_Path, _Path | None, float]],
        batch_size: int,
        *,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        shuffle: bool = True,
        drop_last: bool = True,
        threads: int = 2,
        prefetch: int = 2,
        normalize: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None,
        augment: str | dict[str, Any] | None = None,
        weights: list[float] | None = None,
        output_size: tuple[int, int] | None = None,
        cache_mb: int = 256,
    ) -> Loader: ...
    def key(self, row: int) -> str: ...
    def epoch_indices(self, epoch: int) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]: ...
    def load_batch(self, epoch: int, number: int) -> dict[str, Any]: ...
    def iter(self, epoch: int, start_batch: int = 0) -> LoaderIterator: ...
    @property
    def num_samples(self) -> int: ...
    @property
    def num_rows(self) -> int: ...
    @property
    def epoch_len(self) -> int: ...
    @property
    def output_size(self) -> tuple[int, int]: ...
    @property
    def num_batches(self) -> int: ...
    @property
    def source_counts(self) -> list[int]: ...
    @property
    def augment(self) -> dict[str, Any]: ...
@final
class LoaderIterator:
    def __iter__(self) -> LoaderIterator: ...
    def __next__(self) -> dict[str, Any]: ...
    def next_into(
        self, image: npt.NDArray[np.float32], depth: npt.NDArray[np.float32]
    ) -> dict[str, Any] | None: ...
    def close(self) -> None: ...
    @property
    def remaining(self) -> int: ...
@final
class PseudoWriter:
    def __new__(
        cls,
        path: _Path,
        height: int,
        width: int,
        *,
        compression: str = "zstd",
        metadata: dict[str, str] | None = None,
    ) -> PseudoWriter: ...
    def write(
        self,
        keys: list[str],
        depth: npt.NDArray[np.float32] | npt.NDArray[np.uint16],
        confidence: npt.NDArray[Any] | None = None,
    ) -> None: ...
    def finish(self) -> int: ...
    def abort(self) -> None: ...
    @property
    def rows(self) -> int: ...
    @property
    def path(self) -> Path: ...
def read_pseudo(path: _Path) -> list[tuple[str, npt.NDArray[np.uint16]]]: ...
