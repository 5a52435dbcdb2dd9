"""Image decoding with the checks OpenCV alone does not make (truncation, format)."""

from __future__ import annotations

import cv2
import numpy as np

from service.errors import InvalidInput

__all__ = ["decode_image", "image_extension"]

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8\xff"


def image_extension(data: bytes) -> str | None:
    """'png' or 'jpg' from the file's magic bytes, None for anything else."""
    if data.startswith(_PNG_MAGIC):
        return "png"
    if data.startswith(_JPEG_MAGIC):
        return "jpg"
    return None


def decode_image(data: bytes, field: str = "image") -> tuple[np.ndarray, str]:
    """Decodes a JPEG or PNG into an (H, W, 3) uint8 BGR array.

    OpenCV decodes a truncated JPEG into a partly grey image without an error, so the end
    markers are checked first (JPEG EOI ``FFD9``; PNG ``IEND`` chunk).

    Raises:
        InvalidInput: naming ``field`` for an empty, unknown, truncated or undecodable image.
    """
    if not data:
        raise InvalidInput("empty image", field)
    ext = image_extension(data)
    if ext is None:
        raise InvalidInput("not a JPEG or PNG image (unknown magic bytes)", field)
    tail = data[-16:]
    if ext == "jpg" and not data.rstrip(b"\x00\r\n").endswith(b"\xff\xd9"):
        raise InvalidInput("truncated JPEG (no end-of-image marker)", field)
    if ext == "png" and b"IEND" not in tail:
        raise InvalidInput("truncated PNG (no IEND chunk)", field)
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None or image.ndim != 3 or image.size == 0:
        raise InvalidInput(f"undecodable {ext.upper()} image", field)
    return image, ext
