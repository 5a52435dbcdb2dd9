"""Images whose decode costs far more than their size are refused before they are decoded.

The probe's image: a progressive JPEG of exactly the camera's size (1242×375) followed by
one tiny scan (12 bytes: an AC scan of the luma whose one end-of-band run covers every
block) repeated until the file is 4 MiB. Each scan is a pass over the whole image, so the
decode costs 13–17 s of CPU; it was stored, and every preview and re-run paid it again. It is
built here by hand, marker by marker, from a real progressive JPEG, and refused from its
markers alone (cv2.imdecode is never called) — as are JPEGs and PNGs of more bytes a pixel
than any camera writes. Real encoders' output (baseline, progressive, optimised, 4:4:4 at
quality 100 of pure noise, 16-bit PNG) is not.
"""

from __future__ import annotations

import io
import json
import struct
import time
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image

import service.images
from service.errors import InvalidInput
from service.image_guard import (
    MAX_JPEG_BYTES_PER_PIXEL,
    MAX_JPEG_SCANS,
    MAX_JPEG_SEGMENTS,
    check_decode_cost,
)
from service.images import decode_image
from tests.service.conftest import drive_log_tar

KITTI_CAMERA = {
    "K": [721.5377, 0.0, 609.5593, 0.0, 721.5377, 172.854, 0.0, 0.0, 1.0],
    "width": 1242,
    "height": 375,
}
W, H = KITTI_CAMERA["width"], KITTI_CAMERA["height"]
_POSE = [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0]


def _textured(width: int, height: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (max(1, height // 8), max(1, width // 8), 3), dtype=np.uint8)
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)


def _noise(width: int, height: int) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 255, (height, width, 3), dtype=np.uint8)


def _cv2(image: np.ndarray, ext: str, *params: int) -> bytes:
    ok, data = cv2.imencode(ext, image, list(params))
    assert ok
    return data.tobytes()


def _pillow(image: np.ndarray, **options) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(image[..., ::-1]).save(buf, **options)
    return buf.getvalue()


def scan_bomb(width: int, height: int, target: int = 4 * 2**20) -> bytes:
    """The probe's JPEG: a real progressive JPEG + one 12-byte scan repeated up to ``target``.

    The scan is an AC scan of the luma (Ss=1, Se=63) coded with a one-symbol Huffman table
    (defined once, in a DHT before the first copy): a single EOBn run as long as the image
    has luma blocks, so every copy makes the decoder visit every block again.
    """
    data = _cv2(_textured(width, height), ".jpg", cv2.IMWRITE_JPEG_PROGRESSIVE, 1)
    assert data.endswith(b"\xff\xd9")
    blocks = -(-width // 8) * -(-height // 8)  # luma blocks of a non-interleaved scan
    n = blocks.bit_length() - 1  # EOBn codes a run of 2^n + (n extra bits)
    table = bytes([0x11]) + bytes([1] + [0] * 15) + bytes([n << 4])  # AC table 1: "0" → EOBn
    dht = b"\xff\xc4" + struct.pack(">H", 2 + len(table)) + table
    bits = "0" + format(blocks - 2**n, f"0{n}b") if n else "0"
    bits += "1" * (-len(bits) % 8)
    payload = int(bits, 2).to_bytes(len(bits) // 8, "big")
    assert b"\xff" not in payload
    sos = b"\xff\xda" + struct.pack(">H", 8) + bytes([1, 1, 0x01, 1, 63, 0])  # Y, AC table 1
    scan = sos + payload
    copies = (target - len(data) - len(dht)) // len(scan)
    return data[:-2] + dht + scan * copies + b"\xff\xd9"


def _no_decode(monkeypatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError("cv2.imdecode was called")

    monkeypatch.setattr(service.images.cv2, "imdecode", refuse)


# --- real encoders pass ------------------------------------------------------------------------

_Q100_444 = (
    cv2.IMWRITE_JPEG_QUALITY,
    100,
    cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
    cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444,
)
REAL_IMAGES = {
    "baseline": lambda w, h: _cv2(_textured(w, h), ".jpg"),
    "progressive": lambda w, h: _cv2(_textured(w, h), ".jpg", cv2.IMWRITE_JPEG_PROGRESSIVE, 1),
    "optimised q40": lambda w, h: _cv2(
        _textured(w, h), ".jpg", cv2.IMWRITE_JPEG_OPTIMIZE, 1, cv2.IMWRITE_JPEG_QUALITY, 40
    ),
    "restart markers": lambda w, h: _cv2(_textured(w, h), ".jpg", cv2.IMWRITE_JPEG_RST_INTERVAL, 1),
    "noise 4:4:4 q100": lambda w, h: _cv2(_noise(w, h), ".jpg", *_Q100_444),
    "noise progressive q100": lambda w, h: _cv2(
        _noise(w, h), ".jpg", cv2.IMWRITE_JPEG_QUALITY, 100, cv2.IMWRITE_JPEG_PROGRESSIVE, 1
    ),
    "pillow progressive + exif": lambda w, h: _pillow(
        _textured(w, h), format="JPEG", progressive=True, quality=95, exif=b"Exif\x00\x00" * 9000
    ),
    "png": lambda w, h: _cv2(_textured(w, h), ".png"),
    "png noise": lambda w, h: _cv2(_noise(w, h), ".png"),
    "png noise, no compression": lambda w, h: _cv2(
        _noise(w, h), ".png", cv2.IMWRITE_PNG_COMPRESSION, 0
    ),
    "png 16-bit": lambda w, h: _cv2(_noise(w, h).astype(np.uint16) * 257, ".png"),
}


@pytest.mark.parametrize("size", [(1, 1), (17, 33), (320, 96), (1242, 375)])
@pytest.mark.parametrize("kind", list(REAL_IMAGES))
def test_what_encoders_write_is_decoded(kind, size):
    data = REAL_IMAGES[kind](*size)
    image, _ = decode_image(data, size)
    assert image.shape == (size[1], size[0], 3)


# --- what no camera writes is refused from its markers ----------------------------------------


def test_the_probes_scan_bomb_is_refused_without_decoding(monkeypatch):
    bomb = scan_bomb(W, H)
    assert len(bomb) > 4 * 2**20 - 64
    _no_decode(monkeypatch)
    t0 = time.process_time()
    with pytest.raises(InvalidInput, match=f"more than {MAX_JPEG_SCANS} scans") as info:
        decode_image(bomb, (W, H))
    assert info.value.field == "image"
    assert time.process_time() - t0 < 0.1


def test_a_scan_bomb_within_the_bytes_a_pixel_is_refused_by_its_scans(monkeypatch):
    # As many copies as fit in 2 bytes a pixel (a plausible size): still some 64,000 passes.
    bomb = scan_bomb(W, H, target=2 * W * H)
    t0 = time.process_time()
    with pytest.raises(InvalidInput, match="scans"):
        check_decode_cost(bomb, "jpg", W, H)  # the walk stops at the limit
    assert time.process_time() - t0 < 0.05
    _no_decode(monkeypatch)
    with pytest.raises(InvalidInput, match="scans"):
        decode_image(bomb, (W, H))


def test_a_jpeg_of_more_bytes_a_pixel_than_a_camera_writes_is_refused(monkeypatch):
    data = _cv2(_textured(320, 96), ".jpg")
    comment = b"\xff\xfe" + struct.pack(">H", 65535) + b"x" * 65533
    padded = data[:2] + comment * 8 + data[2:]  # 512 KiB of comments on 30,720 pixels
    _no_decode(monkeypatch)
    with pytest.raises(InvalidInput, match="bytes a pixel") as info:
        decode_image(padded, (320, 96))
    assert info.value.field == "image"
    assert f"at most {MAX_JPEG_BYTES_PER_PIXEL:g}" in info.value.message


def test_a_jpeg_of_too_many_segments_is_refused(monkeypatch):
    data = _cv2(_textured(1242, 375), ".jpg")
    comment = b"\xff\xfe\x00\x03x"
    _no_decode(monkeypatch)
    with pytest.raises(InvalidInput, match="segments"):
        decode_image(data[:2] + comment * (MAX_JPEG_SEGMENTS + 1) + data[2:], (1242, 375))


def test_a_png_larger_than_its_raw_pixels_is_refused(monkeypatch):
    png = _cv2(_noise(320, 96), ".png")
    chunks, pos = [], 8
    while pos < len(png):
        (length,) = struct.unpack_from(">I", png, pos)
        chunks.append((png[pos + 4 : pos + 8], png[pos + 8 : pos + 8 + length]))
        pos += 12 + length
    idat = b"".join(d for k, d in chunks if k == b"IDAT")

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + data))
        return struct.pack(">I", len(data)) + kind + data + crc

    # The same pixels, one byte of the zlib stream per IDAT chunk: 13× their raw size.
    split = png[:33] + b"".join(chunk(b"IDAT", idat[i : i + 1]) for i in range(len(idat)))
    split += chunk(b"IEND", b"")
    assert cv2.imdecode(np.frombuffer(split, np.uint8), cv2.IMREAD_COLOR).shape == (96, 320, 3)
    _no_decode(monkeypatch)
    with pytest.raises(InvalidInput, match="raw pixels") as info:
        decode_image(split, (320, 96))
    assert info.value.field == "image"


# --- over HTTP -------------------------------------------------------------------------------


def _post(client, session: str, index: int, image: bytes):
    meta = {"index": index, "timestamp": 0.1 * index, "T_world_cam": _POSE}
    files = {"image": ("f.jpg", image, "image/jpeg")}
    return client.post(
        f"/v1/sessions/{session}/frames", data={"meta": json.dumps(meta)}, files=files
    )


def test_the_scan_bomb_frame_is_refused_at_once_and_a_real_one_goes_through(client_a):
    r = client_a.post("/v1/sessions", json={"name": "bomb", "camera": KITTI_CAMERA})
    assert r.status_code == 201, r.text
    session = r.json()["id"]
    t0 = time.perf_counter()
    r = _post(client_a, session, 0, scan_bomb(W, H))
    elapsed = time.perf_counter() - t0
    assert r.status_code == 422, r.text
    error = r.json()["error"]
    assert error["field"] == "image" and "scans" in error["message"], error
    assert elapsed < 2.0, f"{elapsed:.1f} s for a refused frame"
    assert client_a.get(f"/v1/sessions/{session}").json()["frames"] == 0  # nothing stored
    real = REAL_IMAGES["progressive"](W, H)
    assert _post(client_a, session, 0, real).status_code == 200


def test_a_drive_log_holding_the_scan_bomb_is_refused_at_upload(client_a):
    members = {
        "calib.txt": b"P2: 721.5377 0 609.5593 0 0 721.5377 172.854 0 0 0 1 0\n",
        "poses.txt": b"1 0 0 0 0 1 0 0 0 0 1 0\n" * 3,
        "times.txt": b"0.0\n0.1\n0.2\n",
        "image_2/000000.jpg": REAL_IMAGES["progressive"](W, H),
        "image_2/000001.jpg": scan_bomb(W, H),
        "image_2/000002.jpg": REAL_IMAGES["baseline"](W, H),
    }
    before = client_a.get("/v1/sessions").json()["sessions"]
    r = client_a.post("/v1/logs", params={"name": "bomb"}, content=drive_log_tar(members))
    assert r.status_code == 422, r.text
    error = r.json()["error"]
    assert error["field"] == "image_2/000001.jpg" and "scans" in error["message"], error
    assert client_a.get("/v1/sessions").json()["sessions"] == before
