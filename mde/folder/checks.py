"""Checks of a folder dataset's files before anything is written: image sizes from the PNG or
JPEG header, depth PNGs' bit depth and size, scan sizes. They read a few bytes per file, so a
bad frame among thousands is named up front instead of after the shards before it were built.
The Rust core checks the same again while it decodes (a file may change in between).
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

from mde.errors import InputError

__all__ = ["image_size", "png_header", "check_image", "check_depth_png", "check_scan", "MAX_SCAN_BYTES"]

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# The Rust reader's limit (rust/mde-core/src/kitti/velodyne.rs MAX_SCAN_BYTES): 1 GiB, 64 M
# points; a KITTI scan is ~2 MB.
MAX_SCAN_BYTES = 1 << 30
_JPEG_HEADER_SCAN = 1 << 20  # how far into a JPEG its frame header is looked for
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def png_header(path: Path) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR chunk."""
    with open(path, "rb") as f:
        head = f.read(33)
    if len(head) < 33 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise InputError(f"{path}: not a PNG file (no PNG signature and IHDR header)")
    w, h, depth, colour = struct.unpack(">IIBB", head[16:26])
    return w, h, depth, colour


def _jpeg_size(path: Path) -> tuple[int, int]:
    """(width, height) from a JPEG's frame header, read segment by segment (a few KB usually)."""
    with open(path, "rb") as f:
        data = f.read(1 << 16)
        i = 2
        while i < _JPEG_HEADER_SCAN:
            if i + 9 > len(data):
                more = f.read(1 << 16)
                if not more:
                    break
                data += more
                continue
            if data[i] != 0xFF:
                break
            marker = data[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            if marker in _SOF:
                h, w = struct.unpack(">HH", data[i + 5 : i + 9])
                return w, h
            (length,) = struct.unpack(">H", data[i + 2 : i + 4])
            i += 2 + length
            while i + 9 > len(data) and len(data) < _JPEG_HEADER_SCAN:  # skip a long segment (EXIF)
                more = f.read(max(1 << 16, i + 9 - len(data)))
                if not more:
                    break
                data += more
    raise InputError(f"{path}: not a JPEG file mde can read (no frame header in its first "
                     f"{_JPEG_HEADER_SCAN} bytes)")


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG or JPEG (by its first bytes, not its name)."""
    with open(path, "rb") as f:
        magic = f.read(8)
    if magic == PNG_SIGNATURE:
        w, h, depth, _ = png_header(path)
        if depth != 8:
            raise InputError(f"{path}: a {depth}-bit PNG; camera images must be 8-bit RGB")
        return w, h
    if magic[:3] == b"\xff\xd8\xff":
        return _jpeg_size(path)
    raise InputError(f"{path}: neither a PNG nor a JPEG file")


def check_image(path: Path, want: tuple[int, int], calib: Path) -> None:
    """``path`` is a PNG/JPEG of ``want`` = (height, width), the size ``calib`` declares, within
    the decoder's pixel limit (``MDE_MAX_IMAGE_PIXELS``)."""
    from mde import _native

    w, h = image_size(path)
    if w * h > _native.max_image_pixels():
        raise InputError(f"{path}: image declares {w}x{h} = {w * h} pixels, over the limit of "
                         f"{_native.max_image_pixels()} (set MDE_MAX_IMAGE_PIXELS to allow larger images)")
    if (h, w) != want:
        raise InputError(f"{path}: image is {w}x{h} (W x H) but {calib} says size [{want[0]}, {want[1]}] (H, W); "
                         "every image of a sequence, right ones too, must have its calibration's size")


def check_depth_png(path: Path, want: tuple[int, int]) -> None:
    """A 16-bit greyscale PNG of ``want`` = (height, width)."""
    w, h, depth, colour = png_header(path)
    if depth != 16 or colour != 0:
        raise InputError(f"{path}: a depth map must be a 16-bit greyscale PNG (metres x 256, 0 = no depth), "
                         f"found {depth}-bit colour type {colour}")
    if (h, w) != want:
        raise InputError(f"{path}: depth map is {w}x{h} (W x H) but its image is {want[1]}x{want[0]}")


def check_scan(path: Path) -> None:
    """A scan of whole float32 x, y, z, intensity points, within the size limit."""
    n = os.stat(path).st_size
    if n % 16:
        raise InputError(f"{path}: scan size {n} bytes is not a multiple of 16 (float32 x, y, z, intensity "
                         "per point): truncated or not a scan")
    if n > MAX_SCAN_BYTES:
        raise InputError(f"{path}: scan of {n} bytes is over the {MAX_SCAN_BYTES}-byte limit")
