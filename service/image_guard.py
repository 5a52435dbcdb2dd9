"""What an image will cost to decode, bounded from its structure before it is decoded.

A header of the camera's size is not enough: a progressive JPEG's decoder makes one pass over
every block of the image per scan, so a JPEG of the camera's size with one 12-byte scan
repeated until the file is 4 MiB (335,000 scans) cost 13–17 s of CPU to decode, stored and
decoded again by every preview and re-run. :func:`check_decode_cost` refuses what no camera
writes from the file's structure alone, in Python, in linear time and a few milliseconds:

* JPEG: the markers are walked (the entropy-coded data of a scan is skipped with one regular
  expression search, in C): at most ``MAX_JPEG_SCANS`` scans in a progressive JPEG
  (libjpeg's progressive script writes 10 for a colour image; a camera's sequential JPEG
  has one, at most one per component), at most ``MAX_JPEG_SEGMENTS`` other segments (a
  camera's has ~10–30), one frame header, and at most ``MAX_JPEG_BYTES_PER_PIXEL`` bytes a
  pixel (pure noise at quality 100, 4:4:4, is 4.1–4.3) plus ``SLACK_BYTES`` of metadata.
* PNG: at most its raw pixel rows (uncompressed, with their filter bytes) plus 1 % and
  ``SLACK_BYTES``: lossless compression never needs more. A PNG's decode is linear in its
  bytes (1-byte IDAT chunks, 300,000 ancillary chunks: 20–40 ms for 4 MiB), so its chunks
  are not counted.
"""

from __future__ import annotations

import mmap
import re
import struct

from service.errors import InvalidInput

__all__ = [
    "MAX_JPEG_BYTES_PER_PIXEL",
    "MAX_JPEG_SCANS",
    "MAX_JPEG_SEGMENTS",
    "SLACK_BYTES",
    "ImageBytes",
    "check_decode_cost",
]

MAX_JPEG_SCANS = 32
"""Scans a progressive JPEG may have (each is a pass over the image in the decoder)."""
MAX_JPEG_SEGMENTS = 256
"""Segments other than scans (tables, APPn, comments) a JPEG may have."""
MAX_JPEG_BYTES_PER_PIXEL = 6.0
"""Bytes a pixel a JPEG may have beyond its metadata allowance (``SLACK_BYTES``)."""
SLACK_BYTES = 256 * 1024
"""Metadata any image may carry beyond its pixels (EXIF, ICC profile, XMP), bytes."""

_PROGRESSIVE_SOF = frozenset({0xC2, 0xC6, 0xCA, 0xCE})
# SOF0..SOF15 are C0..CF except DHT (C4), JPG (C8) and DAC (CC), which are not frame headers
# (also what service.images reads a JPEG's size from).
JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# Markers without a length field: TEM, RST0..RST7 (SOI/EOI are handled apart).
JPEG_STANDALONE = frozenset({0x01, *range(0xD0, 0xD8)})
# The end of a scan's entropy-coded data: 0xFF followed by a marker that is not a stuffed
# zero, a restart marker (RST0..7, inside the scan) or a fill byte.
_SCAN_END = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")
# PNG colour type → channels (0 grey, 2 RGB, 3 palette, 4 grey + alpha, 6 RGBA).
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}

# What the bytes of an image may come as: indexable by byte, searchable by a pattern.
ImageBytes = bytes | bytearray | memoryview | mmap.mmap


def check_decode_cost(
    data: ImageBytes, ext: str, width: int, height: int, field: str = "image"
) -> None:
    """Refuses an image whose structure no camera writes, before it is decoded.

    Args:
        data: the file's bytes (any buffer: bytes, memoryview, mmap).
        ext: 'jpg' or 'png' (from :func:`service.images.image_size`).
        width: the size its header declares, pixels.
        height: likewise.
        field: what to name in the error.

    Raises:
        InvalidInput: naming ``field`` and what no camera writes (scans, segments, bytes a
            pixel).
    """
    if ext == "jpg":
        _check_jpeg(data, width, height, field)
    elif ext == "png":
        _check_png(data, width, height, field)


def _check_jpeg(data: ImageBytes, width: int, height: int, field: str) -> None:
    _walk_jpeg(data, field)
    pixels = width * height
    if len(data) > MAX_JPEG_BYTES_PER_PIXEL * pixels + SLACK_BYTES:
        raise InvalidInput(
            f"a JPEG of {len(data)} bytes for {width}×{height} pixels "
            f"({(len(data) - SLACK_BYTES) / pixels:.1f} bytes a pixel beyond "
            f"{SLACK_BYTES // 1024} KiB of metadata): a camera's has at most "
            f"{MAX_JPEG_BYTES_PER_PIXEL:g}",
            field,
        )


def _walk_jpeg(data: ImageBytes, field: str) -> None:
    """Counts a JPEG's frame headers, scans and other segments, up to their limits."""
    pos, n = 2, len(data)  # after SOI (checked by image_size)
    scans = segments = frames = 0
    max_scans = MAX_JPEG_SCANS
    while pos + 1 < n:
        if data[pos] != 0xFF:
            return  # past the markers: what the decoder makes of it is bounded by the size
        while pos < n and data[pos] == 0xFF:  # fill bytes
            pos += 1
        if pos >= n:
            return
        marker = data[pos]
        pos += 1
        if marker in JPEG_STANDALONE:
            continue
        if marker == 0xD9:  # EOI
            return
        if pos + 2 > n:
            return
        (length,) = struct.unpack_from(">H", data, pos)
        if marker in JPEG_SOF:
            frames += 1
            if frames > 1:
                raise InvalidInput("a JPEG of more than one frame header (SOF)", field)
            if marker not in _PROGRESSIVE_SOF and pos + 8 <= n:
                max_scans = data[pos + 7]  # sequential: at most one scan per component
        if marker == 0xDA:  # SOS: its header, then the entropy-coded data up to a marker
            scans += 1
            if scans > max_scans:
                kind = "progressive" if max_scans == MAX_JPEG_SCANS else "sequential"
                raise InvalidInput(
                    f"a {kind} JPEG of more than {max_scans} scans (each a pass of the "
                    f"decoder over the whole image; a camera's has "
                    f"{'at most 10' if kind == 'progressive' else 'one'})",
                    field,
                )
            found = _SCAN_END.search(data, pos + length)
            if found is None:
                return
            pos = found.start()
            continue
        segments += 1
        if segments > MAX_JPEG_SEGMENTS:
            raise InvalidInput(
                f"a JPEG of more than {MAX_JPEG_SEGMENTS} segments (tables, APPn, comments; "
                "a camera's has a few dozen)",
                field,
            )
        pos += length


def _check_png(data: ImageBytes, width: int, height: int, field: str) -> None:
    if len(data) < 29:
        return  # a cut IHDR: refused as truncated by the caller
    depth, colour, interlace = data[24], data[25], data[28]
    channels = _PNG_CHANNELS.get(colour, 4)
    row_bytes = 1 + -(-width * channels * max(depth, 1) // 8)  # the filter byte, then pixels
    raw = height * row_bytes + (7 * height if interlace else 0)  # Adam7: a filter byte a pass
    limit = raw + raw // 100 + SLACK_BYTES
    if len(data) > limit:
        raise InvalidInput(
            f"a PNG of {len(data)} bytes for {width}×{height} pixels (at most its raw pixels, "
            f"{raw} bytes, + 1 % + {SLACK_BYTES // 1024} KiB: lossless compression never "
            "needs more)",
            field,
        )
