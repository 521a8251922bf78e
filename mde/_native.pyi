"""Type stubs for mde._native, the pyo3 bindings of the Rust core (checked by mypy.stubtest)."""

from os import PathLike
from pathlib import Path
from typing import Any, Literal, TypedDict, final, overload

import numpy as np
import numpy.typing as npt
from typing_extensions import NotRequired

# The native module raises mde's own exception classes; these are the same objects.
from mde.errors import KittiFormatError as KittiFormatError
from mde.errors import MdeError as MdeError
from mde.errors import ShardError as ShardError

__all__ = [
    "KittiFormatError",
    "FolderFrame",
    "FolderPrepareWriter",
    "Loader",
    "LoaderIterator",
    "MdeError",
    "PrepareWriter",
    "PseudoWriter",
    "ShardError",
    "__version__",
    "augment_config",
    "augment_preset",
    "augment_sample",
    "build_profile",
    "check_shard",
    "crop_box",
    "load_stereo_calib",
    "max_image_pixels",
    "parse_key",
    "prepared_schema_ipc",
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
    "imagenet_mean",
    "imagenet_std",
    "shard_hashes_computed",
    "verify_shard",
    "write_png",
]

__version__: str
build_profile: str
shard_format_version: int
# ImageNet's RGB mean and std in [0, 1] (mde_core::augment::IMAGENET_MEAN / IMAGENET_STD).
imagenet_mean: tuple[float, float, float]
imagenet_std: tuple[float, float, float]

_Path = str | PathLike[str]

# Mode strings (aliases accepted by the core are spelled out where it has them).
_DepthMode = Literal["camera_z", "camera-z", "z", "velo_x", "velo-x", "x"]
_ImageFilter = Literal["bilinear", "area"]
_DepthResize = Literal["nearest", "min", "min-pool", "closest"]
_CropName = Literal["garg", "eigen", "kb"]
_PrepareDepth = Literal["none", "camera_z", "velo_x", "annotated"]
_Compression = Literal["zstd", "lz4", "none"]

class _StereoCalib(TypedDict):
    p_rect: npt.NDArray[np.float64]
    r_rect: npt.NDArray[np.float64]
    r_velo: npt.NDArray[np.float64]
    t_velo: list[float]
    velo_to_image: npt.NDArray[np.float64]
    width: int
    height: int
    intrinsics: list[float]
    baseline_to_cam0: float

class _AugmentConfig(TypedDict, total=False):
    """An augmentation config; a partial one may name its base with ``preset``."""

    preset: str
    hflip_p: float
    color_p: float
    gamma: list[float]
    brightness: list[float]
    gain: list[float]
    saturation: list[float]
    crop_p: float
    crop_scale: list[float]
    rotate_p: float
    rotate_deg: float
    crop_depth: Literal["keep", "scale"]
    randaugment_n: int
    randaugment_m: float
    cutmix_p: float
    cutmix_area: list[float]

class _AugmentParams(TypedDict):
    """The parameters one augmentation draw used."""

    flip: bool
    color: bool
    gamma: float
    brightness: float
    gain: list[float]
    saturation: float
    crop: bool
    crop_scale: float
    crop_box: tuple[int, int, int, int] | None
    rotate: bool
    angle: float
    depth_scale: float
    randaugment: list[tuple[str, float]]

class _BatchMeta(TypedDict):
    """``next_into``'s batch: the arrays went into the caller's buffers, ``n`` rows of them."""

    keys: list[str]
    index: npt.NDArray[np.int64]
    seed_index: npt.NDArray[np.int64]
    source: npt.NDArray[np.int32]
    # (N, 5) per sample: [donor batch index, top, left, height, width], [-1, 0, 0, 0, 0] = no box.
    cutmix: npt.NDArray[np.int32]
    batch: int
    n: int
    confidence: NotRequired[npt.NDArray[np.float32]]
    # Only with pairs=True: the right views (the caller's buffers hold the left ones).
    image_right: NotRequired[npt.NDArray[np.float32]]
    depth_right: NotRequired[npt.NDArray[np.float32]]

class _Batch(TypedDict):
    """One loader batch: images N×3×H×W float32, depth N×1×H×W float32 metres (0 = invalid)."""

    image: npt.NDArray[np.float32]
    depth: npt.NDArray[np.float32]
    keys: list[str]
    index: npt.NDArray[np.int64]
    seed_index: npt.NDArray[np.int64]
    source: npt.NDArray[np.int32]
    # (N, 5) per sample: [donor batch index, top, left, height, width], [-1, 0, 0, 0, 0] = no box.
    cutmix: npt.NDArray[np.int32]
    batch: int
    # Only from a loader made with confidence=True: N×1×H×W weights in [0, 1].
    confidence: NotRequired[npt.NDArray[np.float32]]
    # Only with pairs=True: the right views under the pair's draw (image/depth are the left).
    image_right: NotRequired[npt.NDArray[np.float32]]
    depth_right: NotRequired[npt.NDArray[np.float32]]

def read_calib(path: _Path) -> dict[str, list[float] | str]:
    """A KITTI calibration text file as ``{key: numbers or text}``."""
def load_stereo_calib(date_dir: _Path, camera: int) -> _StereoCalib:
    """The projection of a drive date's velodyne into camera 2 or 3."""
def read_velodyne(path: _Path) -> npt.NDArray[np.float32]:
    """A velodyne ``.bin`` scan as N×4 float32 (x, y, z, reflectance)."""
def project_velodyne(
    points: npt.NDArray[np.float32], date_dir: _Path, camera: int, mode: _DepthMode = "camera_z"
) -> npt.NDArray[np.float32]:
    """A scan projected into camera ``camera``'s image as an H×W depth map (0 = no point)."""
def project_points(
    points: npt.NDArray[np.float32],
    velo_to_image: npt.NDArray[np.float64],
    width: int,
    height: int,
    mode: _DepthMode = "camera_z",
) -> npt.NDArray[np.float32]:
    """Points projected with an explicit 3×4 velodyne-to-image matrix."""
def read_rgb_png(path: _Path) -> npt.NDArray[np.uint8]:
    """An 8-bit PNG as H×W×3 uint8."""
def read_depth_png(path: _Path) -> npt.NDArray[np.uint16]:
    """A 16-bit depth PNG (metres·256, 0 = invalid) as H×W uint16."""
def max_image_pixels() -> int:
    """The most pixels a decoded image may declare (``MDE_MAX_IMAGE_PIXELS``, default 2**26)."""
def write_png(path: _Path, array: npt.NDArray[np.uint8] | npt.NDArray[np.uint16]) -> None:
    """An H×W×3 uint8 or H×W uint16 array as PNG, written atomically."""
def resize_image(
    image: npt.NDArray[np.uint8], height: int, width: int, filter: _ImageFilter = "bilinear"
) -> npt.NDArray[np.uint8]:
    """An RGB image resized (bilinear or area)."""
def resize_depth(
    depth: npt.NDArray[Any], height: int, width: int, mode: _DepthResize = "nearest"
) -> npt.NDArray[Any]:
    """A sparse depth map resized without blending depths (nearest or min-pool)."""
def crop_box(name: _CropName, height: int, width: int) -> tuple[int, int, int, int]:
    """An evaluation crop as (top, bottom, left, right) for an H×W frame."""
def read_split(path: _Path) -> list[str]:
    """A split list file as frame keys."""
def parse_key(line: str) -> str:
    """One split-list line as a frame key."""
def verify_shard(path: _Path) -> int:
    """Read a shard end to end; its row count."""
def read_shard(path: _Path) -> list[dict[str, Any]]:
    """Every row of a shard as a dict of column values."""
def check_shard(path: _Path, *, bytes: int | None = None, sha256: str | None = None) -> None:
    """Hold a shard to its manifest entry: size, and sha256 once per file and process."""
def prepared_schema_ipc(*, depth: bool) -> bytes:
    """The prepared-shard schema (no metadata) as an Arrow IPC stream of no batches."""
def shard_hashes_computed() -> int:
    """How many shard sha256s this process has computed (the verify-once check)."""

@final
class PrepareWriter:
    """Writes one prepared shard from KITTI keys, on a background thread (prepare-kitti)."""

    def __new__(
        cls,
        path: _Path,
        raw_root: _Path,
        depth: _PrepareDepth = "none",
        *,
        annotated_root: _Path | None = None,
        size: tuple[int, int] | None = None,
        image_filter: _ImageFilter = "bilinear",
        depth_resize: _DepthResize = "nearest",
        missing_depth_is_null: bool = False,
        compression: _Compression = "zstd",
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

@final
class FolderFrame:
    """One camera image of a folder dataset (prepare-folder): row id, files, native geometry.
    ``size`` is (H, W), ``intrinsics`` (fx, fy, cx, cy); ``lidar`` needs ``lidar_to_camera``
    (16 values, row-major 4x4), projected as camera z with K."""

    def __new__(
        cls,
        key: str,
        drive: str,
        frame: int,
        side: str,
        image: _Path,
        *,
        size: tuple[int, int],
        intrinsics: tuple[float, float, float, float] | list[float],
        calib: _Path,
        depth_png: _Path | None = None,
        lidar: _Path | None = None,
        lidar_to_camera: list[float] | None = None,
    ) -> FolderFrame: ...
    @property
    def key(self) -> str: ...

@final
class FolderPrepareWriter:
    """Writes one prepared shard from folder frames, on a background thread (prepare-folder)."""

    def __new__(
        cls,
        path: _Path,
        *,
        depth: bool = False,
        size: tuple[int, int] | None = None,
        image_filter: _ImageFilter = "bilinear",
        depth_resize: _DepthResize = "nearest",
        compression: _Compression = "zstd",
        compression_level: int | None = None,
        metadata: dict[str, str] | None = None,
        workers: int = 1,
        batch_rows: int = 16,
    ) -> FolderPrepareWriter: ...
    def add(self, frames: list[FolderFrame]) -> list[str]: ...
    def finish(self) -> int: ...
    def abort(self) -> None: ...
    @property
    def rows(self) -> int: ...

# ---- augmentation, loader and pseudo-label shards (docs/loader.md) -------------------------

def augment_config(config: str | _AugmentConfig | dict[str, Any] | None) -> _AugmentConfig:
    """A preset name or mapping (with an optional ``preset`` base) as the full, validated config."""
def augment_preset(name: str) -> _AugmentConfig:
    """The full config of an augmentation preset (none, default, student, student-strong)."""
def augment_sample(
    image: npt.NDArray[np.uint8],
    depth: npt.NDArray[np.float32] | None,
    config: str | _AugmentConfig | dict[str, Any] | None,
    seed: int,
    epoch: int,
    index: int,
    *,
    output_size: tuple[int, int] | None = None,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], _AugmentParams]:
    """One sample augmented exactly as the loader does for ``(seed, epoch, index)``."""
@final
class Loader:
    """The batch loader (docs/loader.md); mde.data.ShardLoader wraps it."""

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
        augment: str | _AugmentConfig | dict[str, Any] | None = None,
        weights: list[float] | None = None,
        output_size: tuple[int, int] | None = None,
        cache_mb: int = 256,
        confidence: bool = False,
        pairs: bool = False,
        quasi_window: int = 0,
    ) -> Loader: ...
    def key(self, row: int) -> str: ...
    def epoch_indices(self, epoch: int) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]: ...
    def load_batch(self, epoch: int, number: int) -> _Batch: ...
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
    def num_pairs(self) -> int | None: ...
    @property
    def unpaired(self) -> int: ...
    @property
    def augment(self) -> _AugmentConfig: ...
@final
class LoaderIterator:
    def __iter__(self) -> LoaderIterator: ...
    def __next__(self) -> _Batch: ...
    def next_into(
        self, image: npt.NDArray[np.float32], depth: npt.NDArray[np.float32]
    ) -> _BatchMeta | None: ...
    def close(self) -> None: ...
    @property
    def remaining(self) -> int: ...
@final
class PseudoWriter:
    """Writes one pseudo-label shard (docs/shards.md)."""

    def __new__(
        cls,
        path: _Path,
        height: int,
        width: int,
        *,
        compression: _Compression = "zstd",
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
@overload
def read_pseudo(path: _Path, *, confidence: Literal[False] = False) -> list[tuple[str, npt.NDArray[np.uint16]]]:
    """A pseudo-label shard as (key, H×W uint16 metres·256) pairs."""
@overload
def read_pseudo(
    path: _Path, *, confidence: Literal[True]
) -> list[tuple[str, npt.NDArray[np.uint16], npt.NDArray[np.uint8] | None]]:
    """(key, depth, H×W uint8 round(c·255), or None when the shard holds no confidences)."""
