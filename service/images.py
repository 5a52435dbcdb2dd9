"""Image decoding with the checks OpenCV alone does not make (size, truncation, format).

The size an image declares in its header (PNG ``IHDR``, JPEG ``SOFn``) is read and checked
against the size the caller expects *before* anything is decoded, so a small file declaring a
huge image (a "pixel bomb") is refused without allocating it.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

from service.errors import InvalidInput
from service.image_guard import JPEG_SOF, JPEG_STANDALONE, ImageBytes, check_decode_cost

__all__ = ["MAX_IMAGE_SIDE", "decode_image", "image_extension", "image_size"]

MAX_IMAGE_SIDE = 16384
"""Largest image width or height the service accepts, pixels (session cameras, drive logs)."""

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8\xff"
_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4}
_REDUCED[8] = cv2.IMREAD_REDUCED_COLOR_8


def image_extension(data: bytes) -> str | None:
    """'png' or 'jpg' from the file's magic bytes, None for anything else."""
    if data[:8] == _PNG_MAGIC:
        return "png"
    if data[:3] == _JPEG_MAGIC:
        return "jpg"
    return None


def _png_size(data: ImageBytes) -> tuple[int, int]:
    # Signature (8), then the IHDR chunk: length (4) = 13, type (4), width (4), height (4), ...
    if len(data) < 24 or data[12:16] != b"IHDR":
        raise ValueError("no IHDR chunk after the PNG signature")
    length, width, height = struct.unpack_from(">I4xII", data, 8)
    if length != 13:
        raise ValueError(f"IHDR chunk of {length} bytes (13 expected)")
    return width, height


def _jpeg_size(data: ImageBytes) -> tuple[int, int]:
    pos, n = 2, len(data)  # after SOI
    while pos < n:
        if data[pos] != 0xFF:
            raise ValueError(f"expected a marker at byte {pos}")
        while pos < n and data[pos] == 0xFF:  # fill bytes
            pos += 1
        if pos >= n:
            break
        marker = data[pos]
        pos += 1
        if marker in JPEG_STANDALONE:
            continue
        if marker in (0xD8, 0xD9, 0xDA):  # SOI, EOI or SOS before any frame header
            raise ValueError(f"marker FF{marker:02X} before a frame header (SOF)")
        if pos + 2 > n:
            break
        (length,) = struct.unpack_from(">H", data, pos)
        if length < 2:
            raise ValueError(f"segment FF{marker:02X} of length {length}")
        if marker in JPEG_SOF:
            # Length (2), precision (1), height (2), width (2).
            if length < 7 or pos + 7 > n:
                break
            height, width = struct.unpack_from(">HH", data, pos + 3)
            return width, height
        pos += length
    raise ValueError("no frame header (SOF) before the end of the data")


def image_size(data: ImageBytes, field: str = "image") -> tuple[str, int, int]:
    """Reads an image's format and size from its header alone, without decoding it.

    Args:
        data: the file's bytes (any buffer: bytes, memoryview, mmap).
        field: what to name in the error.

    Returns:
        ('png' or 'jpg', width, height), pixels.

    Raises:
        InvalidInput: naming ``field`` for an empty or unknown file, a header that cannot be
            parsed, or a size of 0.
    """
    if not len(data):
        raise InvalidInput("empty image", field)
    ext = image_extension(bytes(data[:8]))
    if ext is None:
        raise InvalidInput("not a JPEG or PNG image (unknown magic bytes)", field)
    try:
        width, height = _png_size(data) if ext == "png" else _jpeg_size(data)
    except (ValueError, struct.error) as exc:
        raise InvalidInput(f"unreadable {ext.upper()} header: {exc}", field) from None
    if width == 0 or height == 0:
        raise InvalidInput(f"{ext.upper()} header declares a {width}×{height} image", field)
    return ext, width, height


def decode_image(
    data: bytes, expected_size: tuple[int, int], field: str = "image", reduce: int = 1
) -> tuple[np.ndarray, str]:
    """Decodes a JPEG or PNG of a known size into an (H, W, 3) uint8 BGR array.

    The header's size is checked against ``expected_size`` before anything is decoded. OpenCV
    decodes a truncated JPEG into a partly grey image without an error, so the end markers are
    checked too (JPEG EOI ``FFD9``; PNG ``IEND`` chunk); and so is what the decode would cost
    (:func:`service.image_guard.check_decode_cost`: a JPEG's scans and segments, bytes a pixel).

    Args:
        data: the file's bytes.
        expected_size: (width, height) the image must have, pixels.
        field: what to name in errors.
        reduce: 1, 2, 4 or 8: decode at 1/reduce of the size (OpenCV's ``IMREAD_REDUCED_*``:
            a JPEG is decoded reduced, ceil(W / reduce) wide; a PNG is decoded whole, then
            resized, W // reduce wide).

    Raises:
        InvalidInput: naming ``field`` for an empty, unknown, truncated, wrongly sized,
            too costly or undecodable image.
    """
    if reduce not in _REDUCED:
        raise ValueError(f"reduce: expected 1, 2, 4 or 8, got {reduce}")
    ext, width, height = image_size(data, field)
    if (width, height) != tuple(expected_size):
        raise InvalidInput(
            f"expected {expected_size[0]}×{expected_size[1]}, got {width}×{height}", field
        )
    tail = data[-16:]
    if ext == "jpg" and not data.rstrip(b"\x00\r\n").endswith(b"\xff\xd9"):
        raise InvalidInput("truncated JPEG (no end-of-image marker)", field)
    if ext == "png" and b"IEND" not in tail:
        raise InvalidInput("truncated PNG (no IEND chunk)", field)
    check_decode_cost(data, ext, width, height, field)  # what no camera writes: never decoded
    try:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), _REDUCED[reduce])
    except cv2.error:  # e.g. past CV_IO_MAX_IMAGE_PIXELS
        raise InvalidInput(f"undecodable {ext.upper()} image ({width}×{height})", field) from None
    if image is None or image.ndim != 3 or image.size == 0:
        raise InvalidInput(f"undecodable {ext.upper()} image", field)
    if reduce == 1 and image.shape[:2] != (height, width):
        raise InvalidInput(
            f"{ext.upper()} header declares {width}×{height}, decoded "
            f"{image.shape[1]}×{image.shape[0]}",
            field,
        )
    return image, ext
