"""Reading a generic dataset folder (``mde prepare-folder``; docs/datasets.md)::

    ROOT/<sequence>/calib.json
                   /image/<stem>.png|.jpg        the (left) camera
                   /image_right/<stem>.*         optional stereo partner
                   /depth/<stem>.png             optional GT of the left image (uint16, m x 256)
                   /depth_right/<stem>.png       optional GT of the right image
                   /lidar/<stem>.bin             optional scan (float32 x, y, z, intensity)

A sequence is a folder of ROOT with ``image/`` or ``calib.json`` (other folders, e.g. of split
lists, are skipped); it needs both. A frame is a stem of ``image/``. Stems that are all whole numbers (below 2^31, distinct as
numbers) are sorted numerically and keep their number as the frame id; otherwise the stems are
sorted as text and a frame's id is its position in that order (``lists/frames.tsv`` maps ids
back to stems). A row's key is ``<sequence> <id:010d> <l|r>``.

Hostile input: every file and folder used must resolve inside ROOT (a symlink leading out is
refused, as :func:`mde.format.paths.leads_out` refuses it for shards), must be a regular file
(a FIFO would block the reader), and names that would break a key (spaces) are refused.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from mde.errors import InputError, MissingInputError
from mde.folder.calib import CALIB_NAME, SequenceCalib, read_calib

__all__ = ["FolderFrame", "Sequence", "scan_root", "frame_key", "IMAGE_SUFFIXES", "SUBDIRS"]

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
SUBDIRS = ("image", "image_right", "depth", "depth_right", "lidar")
_SEQUENCE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,199}")
_MAX_FRAME_ID = 2**31 - 1  # the frame column is int32


@dataclass(frozen=True)
class FolderFrame:
    sequence: str
    stem: str
    frame: int
    image: Path
    image_right: Path | None = None
    depth: Path | None = None
    depth_right: Path | None = None
    lidar: Path | None = None

    def key(self, side: str) -> str:
        return frame_key(self.sequence, self.frame, side)


@dataclass
class Sequence:
    name: str
    dir: Path
    calib: SequenceCalib
    frames: list[FolderFrame] = field(default_factory=list)
    numbered_by: str = "stem"  # "stem": ids are the stems' numbers; "index": sorted positions

    def by_stem(self) -> dict[str, FolderFrame]:
        return {f.stem: f for f in self.frames}


def frame_key(sequence: str, frame: int, side: str) -> str:
    return f"{sequence} {frame:010d} {side}"


class _Inside:
    """Whether paths resolve inside ROOT (which may itself be a link)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.real = os.path.realpath(root)

    def check(self, path: Path) -> None:
        target = os.path.realpath(path)
        if os.path.commonpath([self.real, target]) != self.real or target == self.real:
            # The target is not named: the message must not tell what lies outside.
            raise InputError(f"{path}: a symlink that leads out of {self.root}; a dataset's files must lie "
                             "inside its folder")


def _utf8(name: str) -> bool:
    """Whether a file name read from the OS is real text (undecodable bytes arrive as surrogates)."""
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _files(inside: _Inside, d: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
    """stem -> file of ``d`` with one of ``suffixes`` (case-insensitive); hidden files skipped."""
    out: dict[str, Path] = {}
    ignored = 0
    with os.scandir(d) as it:
        entries = sorted(it, key=lambda e: e.name)
    for e in entries:
        if e.name.startswith("."):
            continue
        p = Path(e.path)
        stem, suffix = os.path.splitext(e.name)
        if suffix.lower() not in suffixes:
            ignored += 1
            continue
        if e.is_symlink():  # its folder was checked already: only a link can lead out
            inside.check(p)
        if not p.is_file():
            raise InputError(f"{p}: not a regular file")
        if re.search(r"\s", stem) or not stem:
            raise InputError(f"{p}: a frame name may not be empty or hold white space (it becomes part of a row key)")
        if not _utf8(stem):  # a row key and lists/frames.tsv are UTF-8 text
            shown = str(p).encode("utf-8", "backslashreplace").decode()  # the message must be text too
            raise InputError(f"{shown}: a frame name must be valid UTF-8 (it becomes part of a row key)")
        if stem in out:
            raise InputError(f"{p}: frame {stem!r} has two files ({out[stem].name} and {e.name}); keep one")
        out[stem] = p
    if ignored:
        log.warning(f"warning: {d}: {ignored} files without a {'/'.join(suffixes)} suffix are ignored")
    return out


def _numbering(stems: list[str]) -> tuple[list[str], list[int], str]:
    """(sorted stems, their frame ids, how the ids were made)."""
    if all(s.isascii() and s.isdigit() for s in stems):
        nums = [int(s) for s in stems]
        if len(set(nums)) == len(nums) and max(nums, default=0) <= _MAX_FRAME_ID:
            order = sorted(range(len(stems)), key=lambda i: nums[i])
            return [stems[i] for i in order], [nums[i] for i in order], "stem"
    ordered = sorted(stems)
    return ordered, list(range(len(ordered))), "index"


def _subdir(inside: _Inside, seq_dir: Path, name: str) -> Path | None:
    d = seq_dir / name
    if not os.path.lexists(d):
        return None
    inside.check(d)
    if not d.is_dir():
        raise InputError(f"{d}: expected a folder")
    return d


def scan_sequence(inside: _Inside, seq_dir: Path) -> Sequence:
    name = seq_dir.name
    image_dir = _subdir(inside, seq_dir, "image")
    if image_dir is None:
        raise MissingInputError(f"{seq_dir / 'image'}: missing (every sequence holds its camera images in image/)")
    calib_path = seq_dir / CALIB_NAME
    if os.path.lexists(calib_path):
        inside.check(calib_path)
    calib = read_calib(calib_path)
    images = _files(inside, image_dir, IMAGE_SUFFIXES)
    if not images:
        raise InputError(f"{image_dir}: no .png or .jpg images")
    found: dict[str, dict[str, Path]] = {}
    for sub, suffixes in (("image_right", IMAGE_SUFFIXES), ("depth", (".png",)), ("depth_right", (".png",)),
                          ("lidar", (".bin",))):
        d = _subdir(inside, seq_dir, sub)
        found[sub] = _files(inside, d, suffixes) if d is not None else {}
        orphans = sorted(set(found[sub]) - set(images))
        if orphans:
            log.warning(f"warning: {d}: {len(orphans)} files have no image of the same name in image/ and are "
                        f"ignored (e.g. {orphans[0]})")
    if found["image_right"] and calib.baseline is None:
        raise InputError(f"{calib.path}: missing key baseline (metres), needed for the stereo images in "
                         f"{seq_dir / 'image_right'}")
    if found["lidar"] and calib.t_cam_lidar is None:
        raise InputError(f"{calib.path}: missing key T_cam_lidar (4x4 lidar -> camera), needed for the scans in "
                         f"{seq_dir / 'lidar'}")
    stems, ids, how = _numbering(list(images))
    frames = [FolderFrame(name, s, i, images[s], found["image_right"].get(s), found["depth"].get(s),
                          found["depth_right"].get(s), found["lidar"].get(s)) for s, i in zip(stems, ids)]
    return Sequence(name, seq_dir, calib, frames, how)


def scan_root(root: Path) -> list[Sequence]:
    """Every sequence under ``root`` (sorted by name), with its calibration and frames."""
    root = Path(root)
    if not root.exists():
        raise MissingInputError(f"{root}: not found")
    if not root.is_dir():  # there, but no folder: bad input (2), as predict --folder answers it
        raise InputError(f"{root}: not a directory (--root is the dataset folder)")
    inside = _Inside(root)
    seqs = []
    with os.scandir(root) as it:
        entries = sorted(it, key=lambda e: e.name)
    for e in entries:
        if e.name.startswith(".") or not e.is_dir():
            continue
        d = Path(e.path)
        inside.check(d)
        if not (os.path.lexists(d / "image") or os.path.lexists(d / CALIB_NAME)):
            # lists, docs, ...: a sequence is a folder with image/ or calib.json
            log.info(f"{d}: no image/ or {CALIB_NAME}, not a sequence; skipped")
            continue
        if not _SEQUENCE_NAME.fullmatch(e.name):
            raise InputError(f"{d}: a sequence name must be letters, digits, '.', '_' or '-' (no spaces, at most "
                             "200 characters, not starting with a dot): it becomes part of every row key")
        seqs.append(scan_sequence(inside, d))
    if not seqs:
        raise InputError(f"{root}: no sequence folders (expected ROOT/<sequence>/image/ and calib.json; "
                         "see docs/datasets.md)")
    return seqs
