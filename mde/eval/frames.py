"""What ``mde predict`` reads: image files, folders of images and video files, as one frame stream.

* an image file: one frame, read by :func:`mde.eval.predict.load_rgb` (PNG by the core, JPEG and
  the rest by Pillow, both under ``MDE_MAX_IMAGE_PIXELS``);
* a folder (``--folder``): its ``.png``, ``.jpg`` and ``.jpeg`` files (any case; not recursive,
  hidden files skipped) in sorted name order; an entry that is a symlink leading out of the
  folder is refused (:func:`mde.format.paths.leads_out`), an empty folder too;
* a video (an input whose suffix is one of :data:`VIDEO_SUFFIXES`): its first video stream,
  decoded with PyAV (the ``video`` extra) frame by frame, every ``every``-th frame kept; the frame
  size is checked against the pixel limit before the first frame is decoded. Frame ``i`` (counted
  in the file, from 0) is named ``<video stem>_<i:06d>``.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mde.errors import InputError, MissingInputError

__all__ = ["IMAGE_SUFFIXES", "VIDEO_SUFFIXES", "Source", "expand", "is_video", "folder_images", "video_frames",
           "video_frame_count"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".avi", ".mkv", ".webm")


@dataclass(frozen=True)
class Source:
    """One input of predict: an image file, or a video to decode."""

    path: Path
    video: bool = False


def is_video(path: Path) -> bool:
    return path.suffix.lower() in VIDEO_SUFFIXES


def folder_images(folder: str | Path) -> list[Path]:
    """The images of ``folder``, sorted by name; MissingInputError / InputError as the module says."""
    from mde.format.paths import leads_out

    folder = Path(folder)
    if not folder.exists():
        raise MissingInputError(f"{folder}: folder not found")
    if not folder.is_dir():
        raise InputError(f"{folder}: --folder needs a directory (image files go as IMAGE arguments)")
    found = []
    for p in sorted(folder.iterdir(), key=lambda q: q.name):
        if p.name.startswith(".") or p.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        if leads_out(folder, p):
            raise InputError(f"{folder}: entry {p.name!r} is a symlink that leads out of the folder; refusing it")
        if p.is_file():
            found.append(p)
    if not found:
        raise InputError(f"{folder}: no {'/'.join(s[1:] for s in IMAGE_SUFFIXES)} images in it")
    return found


def _open(path: Path):  # noqa: ANN202 - av's container type
    from mde.deploy.deps import require

    av = require("av", f"reading the video {path}")
    if not path.exists():
        raise MissingInputError(f"{path}: video not found")
    if not path.is_file():
        raise InputError(f"{path}: video is not a file")
    try:
        container = av.open(str(path), mode="r")
    except (av.error.FFmpegError, OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot open video ({type(exc).__name__}: {str(exc)[:200]})") from None
    if not container.streams.video:
        container.close()
        raise InputError(f"{path}: has no video stream")
    return av, container


def video_frame_count(path: str | Path, every: int = 1) -> int | None:
    """Frames :func:`video_frames` will yield, from the container's header (None when it does
    not say; nothing is decoded)."""
    _, container = _open(Path(path))
    try:
        n = int(container.streams.video[0].frames or 0)
    finally:
        container.close()
    return -(-n // every) if n > 0 else None


def video_frames(path: str | Path, every: int = 1) -> Iterator[tuple[int, np.ndarray]]:
    """``(index in the file, H × W × 3 uint8 RGB)`` for every ``every``-th frame."""
    from mde import _native

    path = Path(path)
    if every < 1:
        raise InputError(f"--every must be ≥ 1, got {every}")
    av, container = _open(path)
    try:
        stream = container.streams.video[0]
        if stream.codec_context is None:  # a codec FFmpeg cannot name (a damaged header): nothing to decode with
            raise InputError(f"{path}: its video stream has no decoder (an unknown codec or a damaged header)")
        w, h = int(stream.codec_context.width or 0), int(stream.codec_context.height or 0)
        limit = _native.max_image_pixels()
        if w * h > limit:
            raise InputError(f"{path}: video frames are {w}x{h}, more than MDE_MAX_IMAGE_PIXELS = {limit} pixels "
                             "(set it to allow larger frames)")
        try:
            for i, frame in enumerate(container.decode(stream)):
                if frame.width * frame.height > limit:
                    raise InputError(f"{path}: frame {i} is {frame.width}x{frame.height}, over MDE_MAX_IMAGE_PIXELS")
                if i % every == 0:
                    yield i, frame.to_ndarray(format="rgb24")
        except (av.error.FFmpegError, ValueError) as exc:
            raise InputError(f"{path}: cannot decode video ({type(exc).__name__}: {str(exc)[:200]})") from None
    finally:
        container.close()


def expand(images: Sequence[str | Path], folders: Sequence[str | Path] = ()) -> list[Source]:
    """The sources of a predict call: ``images`` in the order given (videos recognised by their
    suffix), then each folder's images."""
    out = [Source(Path(p), video=is_video(Path(p))) for p in images]
    for f in folders:
        out += [Source(p) for p in folder_images(f)]
    if not out:
        raise InputError("no input: give image or video files, or --folder DIR")
    return out
