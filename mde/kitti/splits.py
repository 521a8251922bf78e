"""Split lists and the seeded, frame-level labeled / unlabeled / val partition."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mde.errors import InputError

_HERE = Path(__file__).parent / "splits"

#: Named lists shipped with mde (see splits/README.md for their sources).
NAMED_SPLITS: dict[str, Path] = {
    "eigen-bts": _HERE / "eigen_bts_train.txt",
    "eigen": _HERE / "eigen_test.txt",
    "eigen-benchmark": _HERE / "eigen_benchmark_test.txt",
    # Monodepth's KITTI split (stereo pairs; its train list leaves out the scenes of the 200
    # KITTI 2015 training images it tests on): one frame per pair, both cameras prepared.
    "monodepth": _HERE / "monodepth_train.txt",
    "monodepth-val": _HERE / "monodepth_val.txt",
}


class SplitError(InputError):
    """A split list that cannot be used (unknown name, malformed line, bad ratio)."""


@dataclass(frozen=True)
class SplitList:
    name: str
    path: Path
    keys: list[str]
    sha256: str


def resolve_split(name_or_path: str | Path) -> SplitList:
    """A bundled split by name, or a file in either KITTI line format."""
    from mde import _native

    p = NAMED_SPLITS.get(str(name_or_path))
    if p is None:
        p = Path(name_or_path)
        if not p.is_file():
            raise SplitError(
                f"split {str(name_or_path)!r} is neither a bundled name ({', '.join(NAMED_SPLITS)}) nor a file"
            )
    try:
        keys = _native.read_split(p)
    # Both name the file and line. ValueError and _native.KittiFormatError: until the native
    # module raises mde.errors classes (then InputError / KittiFormatError).
    except (ValueError, InputError, _native.KittiFormatError) as e:
        raise SplitError(str(e)) from e
    if not keys:
        raise SplitError(f"{p}: split list is empty")
    return SplitList(str(name_or_path), p, keys, hashlib.sha256(p.read_bytes()).hexdigest())


def frame_of(key: str) -> str:
    """`<drive> <frame>` without the side: both cameras of a frame share it."""
    return key.rsplit(" ", 1)[0]


def with_sides(frames: list[str], sides: tuple[str, ...]) -> list[str]:
    return [f"{f} {s}" for f in frames for s in sides]


def subset_frames(keys: list[str], fraction: float, seed: int = 0) -> list[str]:
    """A seeded subset of ``fraction`` of the *frames* of ``keys`` (both cameras of a frame stay
    together), in the order of ``keys``: the thesis trains Modified Monodepth on about 1/3 of
    Monodepth's split. ``round(fraction · frames)`` frames, at least one."""
    if not 0 < fraction <= 1:
        raise SplitError(f"--subset must be in (0, 1], got {fraction}")
    frames = sorted({frame_of(k) for k in keys})
    n = max(1, int(np.floor(len(frames) * fraction + 0.5)))
    # Its own stream (the partition draws from default_rng(seed) too): the subset and the
    # labeled/unlabeled cut must not be the same permutation.
    order = np.random.default_rng([seed, 0x5B5E7]).permutation(len(frames))
    keep = {frames[i] for i in order[:n]}
    return [k for k in keys if frame_of(k) in keep]


@dataclass
class Partition:
    labeled: list[str]
    unlabeled: list[str]
    val: list[str]

    def counts(self) -> dict[str, int]:
        return {"labeled": len(self.labeled), "unlabeled": len(self.unlabeled), "val": len(self.val)}


def parse_ratio(s: str) -> tuple[int, int]:
    try:
        a, b = (int(x) for x in s.split(":"))
    except ValueError:
        raise SplitError(f"--labeled-ratio must look like 1:6, got {s!r}") from None
    if a < 1 or b < 0:
        raise SplitError(f"--labeled-ratio needs a labeled share ≥ 1 and an unlabeled share ≥ 0, got {s!r}")
    return a, b


def partition_frames(
    train_keys: list[str],
    *,
    ratio: tuple[int, int] = (1, 6),
    seed: int = 0,
    sides: tuple[str, ...] = ("l", "r"),
    labeled_drives: set[str] | None = None,
    val_drives: set[str] | None = None,
) -> Partition:
    """Split the train list by *frame* (both cameras of a frame on the same side).

    Frame mode (default): the unique frames are permuted with ``seed``; with ratio a:b the list
    is cut in a + b + 1 parts, a for labeled, 1 for val, the rest unlabeled. On the BTS list
    (23,158 frames) at 1:6 this gives 2,895 / 17,368 / 2,895 frames, i.e. the thesis's
    5,790 labeled / 34,736 unlabeled images plus a 5,790-image val set.

    Drive mode (``labeled_drives``): whole drives are labeled, optional ``val_drives`` are
    held out, everything else is unlabeled, as users meet the method on their own data.
    """
    frames = sorted({frame_of(k) for k in train_keys})
    if labeled_drives is not None:
        val_drives = val_drives or set()
        drive = lambda f: f.split(" ")[0]  # noqa: E731
        known = {drive(f) for f in frames}
        unknown = (labeled_drives | val_drives) - known
        if unknown:
            raise SplitError(f"drives not in the train list: {', '.join(sorted(unknown)[:5])}")
        lab = [f for f in frames if drive(f) in labeled_drives]
        val = [f for f in frames if drive(f) in val_drives and drive(f) not in labeled_drives]
        unl = [f for f in frames if drive(f) not in labeled_drives and drive(f) not in val_drives]
    else:
        a, b = ratio
        n = len(frames)
        n_lab = int(np.floor(n * a / (a + b + 1) + 0.5))
        n_val = int(np.floor(n / (a + b + 1) + 0.5))
        order = np.random.default_rng(seed).permutation(n)
        shuffled = [frames[i] for i in order]
        lab = sorted(shuffled[:n_lab])
        val = sorted(shuffled[n_lab : n_lab + n_val])
        unl = sorted(shuffled[n_lab + n_val :])
    return Partition(with_sides(lab, sides), with_sides(unl, sides), with_sides(val, sides))
