"""Images are bounded before they are decoded: header size checks, pixel bombs, big previews.

Crafted PNGs declare a huge size in their IHDR while the file stays small (a zlib stream of
zeros); the service must refuse them from the header alone (422 on ``image``), never allocate
them, and render previews of large cameras scaled down.
"""

from __future__ import annotations

import json
import struct
import time
import zlib
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from mapping.contracts.detections import Detection
from mapping.contracts.kitti import write_calib_file, write_poses
from mapping.geometry.boxes import box_corners, project_boxes
from mapping.geometry.camera import Camera
from service.config import DEFAULT_MAX_IMAGE_PIXELS
from service.errors import InvalidInput
from service.exports import (
    PREVIEW_MAX_SIDE,
    preview_camera,
    preview_reduction,
    render_preview,
)
from service.images import MAX_IMAGE_SIDE, decode_image, image_size
from tests.service.conftest import (
    CAMERA_JSON,
    HEIGHT,
    WIDTH,
    K,
    ServerProcess,
    det_json,
    drive_log_tar,
    image_bytes,
    synthetic_stream,
)

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_POSE = [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0]


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def crafted_png(width: int, height: int, idat: bytes | None = None) -> bytes:
    """A 1-bit greyscale PNG declaring ``width``×``height``; by default a tiny IDAT of zeros."""
    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 64) if idat is None else idat
    return _PNG_SIGNATURE + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")


def zeros_idat(width: int, height: int) -> bytes:
    """The complete zlib stream of an all-zero 1-bit image (filter byte 0 on every row)."""
    row = b"\x00" * (1 + (width + 7) // 8)
    packer = zlib.compressobj(9)
    parts = [packer.compress(row * 256) for _ in range(height // 256)]
    parts.append(packer.compress(row * (height % 256)))
    parts.append(packer.flush())
    return b"".join(parts)


@pytest.fixture(scope="module")
def png_bomb() -> bytes:
    """A ~130 KB PNG that decodes to 32768×32768 (3 GiB as BGR) — the issue's bomb."""
    return crafted_png(32768, 32768, zeros_idat(32768, 32768))


def encoded(ext: str, width: int, height: int, *params: int) -> bytes:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    ok, data = cv2.imencode(ext, image, list(params))
    assert ok
    return data.tobytes()


# --- the header reader -------------------------------------------------------------------------


@pytest.mark.parametrize("size", [(1, 1), (320, 96), (1242, 375), (17, 4099)])
@pytest.mark.parametrize(
    ("ext", "params"),
    [
        (".png", ()),
        (".jpg", ()),
        (".jpg", (cv2.IMWRITE_JPEG_PROGRESSIVE, 1)),
        (".jpg", (cv2.IMWRITE_JPEG_OPTIMIZE, 1, cv2.IMWRITE_JPEG_QUALITY, 40)),
    ],
)
def test_header_size_matches_opencv(size, ext, params):
    data = encoded(ext, *size, *params)
    kind, width, height = image_size(data)
    assert kind == ext[1:] and (width, height) == size
    image, got = decode_image(data, size)
    assert got == kind and image.shape == (size[1], size[0], 3)


def test_jpeg_header_skips_tables_and_app_segments():
    data = encoded(".jpg", 64, 48)
    # An APP1 segment before the tables and a DHT (C4) ahead of the SOF must not be read as one.
    app1 = b"\xff\xe1" + struct.pack(">H", 2 + 10) + b"Exif\x00\x00" + b"\x00" * 4
    dht = (
        b"\xff\xc4" + struct.pack(">H", 2 + 17 + 2) + b"\x00" + b"\x00" * 15 + b"\x02" + b"\x00\x01"
    )
    tampered = data[:2] + app1 + dht + data[2:]
    assert image_size(tampered) == ("jpg", 64, 48)


@pytest.mark.parametrize("side", [32768, 60000])
def test_crafted_png_header_is_read_without_decoding(side):
    data = crafted_png(side, side)
    assert len(data) < 300
    assert image_size(data) == ("png", side, side)
    t0 = time.perf_counter()
    with pytest.raises(InvalidInput, match=f"expected 320×96, got {side}×{side}") as info:
        decode_image(data, (320, 96))
    assert info.value.field == "image"
    assert time.perf_counter() - t0 < 0.1


def test_past_opencvs_pixel_limit_is_invalid_input_even_when_expected():
    # 60000² is past CV_IO_MAX_IMAGE_PIXELS (2^30): OpenCV raises cv2.error, not a 500.
    with pytest.raises(InvalidInput) as info:
        decode_image(crafted_png(60000, 60000), (60000, 60000))
    assert info.value.field == "image"


@pytest.mark.parametrize(
    "data",
    [
        _PNG_SIGNATURE + b"garbage after the signature" * 3,
        _PNG_SIGNATURE + _chunk(b"IDAT", b"x") + _chunk(b"IEND", b""),  # IHDR missing
        _PNG_SIGNATURE + _chunk(b"IHDR", b"\x00" * 13) + _chunk(b"IEND", b""),  # 0×0
        _PNG_SIGNATURE[:6],
        b"\xff\xd8\xff\xe0\x00\x10JFIF" + b"\x00" * 8 + b"\xff\xd9",  # no SOF
        b"\xff\xd8\xff\xc0\x00\x11\x08\x00",  # SOF cut short
        b"\xff\xd8" + b"\x00" * 40,  # not a marker
        b"GIF89a" + b"\x00" * 20,
        b"",
    ],
)
def test_unparseable_headers_are_invalid_input(data):
    with pytest.raises(InvalidInput) as info:
        image_size(data)
    assert info.value.field == "image"
    with pytest.raises(InvalidInput):
        decode_image(data, (320, 96))


def test_reduced_decode_returns_the_reduced_size():
    data = encoded(".jpg", 1242, 375)
    image, _ = decode_image(data, (1242, 375), reduce=4)
    assert image.shape == (94, 311, 3)  # libjpeg rounds up: ceil(1242 / 4) × ceil(375 / 4)
    image, _ = decode_image(encoded(".png", 1242, 375), (1242, 375), reduce=4)
    assert image.shape == (93, 310, 3)  # OpenCV resizes a PNG after the decode (floor)


# --- previews ------------------------------------------------------------------------------

_KITTI_CAMERA = Camera.from_K(np.array([721.5, 0, 609.6, 0, 721.5, 172.9, 0, 0, 1.0]), 1242, 375)


def _car_and_its_detection(camera: Camera, x: float, z: float, ry: float):
    car = Detection(
        dims=(1.5, 1.6, 3.9), location=(x, 1.65, z), rotation_y=ry, score=0.9, track_id=19
    )
    boxes, _ = project_boxes(
        camera, box_corners(np.array([car.dims]), np.array([car.location]), [ry])
    )
    return car, car.with_(bbox=tuple(float(v) for v in boxes[0]), track_id=None)


def _greenish(pixels: np.ndarray) -> np.ndarray:
    pixels = pixels.astype(int)  # the label colour (60, 220, 60) BGR, not the orange or grey
    return ((pixels[..., 1] - pixels[..., 2]) > 60) & (pixels[..., 1] > 110)


def test_preview_landmark_tag_does_not_cover_the_score():
    rng = np.random.default_rng(0)
    (text_w, text_h), _ = cv2.getTextSize("0.90", cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1)
    for _ in range(40):
        x, z, ry = rng.uniform(-8, 8), rng.uniform(6, 40), rng.uniform(-np.pi, np.pi)
        car, det = _car_and_its_detection(_KITTI_CAMERA, x, z, ry)
        png = render_preview(None, _KITTI_CAMERA, [det], [car])
        image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        x1, y1, _, y2 = (round(v) for v in det.bbox)
        baseline = max(y1 - 3, 10)  # where draw_box_2d writes the score
        score = image[max(baseline - text_h, 0) : baseline + 1, x1 : x1 + text_w]
        assert not _greenish(score).any(), (x, z, ry)
        if y2 + 16 < image.shape[0]:  # else the tag is clipped into the canvas
            assert _greenish(image[y2 + 2 : y2 + 16]).any(), "the L19 tag is under the box"


def test_large_camera_preview_draws_on_the_scaled_canvas():
    big = _KITTI_CAMERA.scaled(4.0)  # 4968×1500 → a 2048×618 preview
    assert preview_camera(big).width == PREVIEW_MAX_SIDE
    assert preview_reduction(big) == 2 and preview_reduction(_KITTI_CAMERA) == 1
    _, det = _car_and_its_detection(big, 1.0, 12.0, 0.3)
    png = render_preview(np.zeros((big.height // 2, big.width // 2, 3), np.uint8), big, [det], [])
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (618, 2048, 3)
    s = 2048 / big.width
    x1, y1, x2, y2 = (round(v * s) for v in det.bbox)
    assert image[(y1 + y2) // 2, x1].any() and image[y2, (x1 + x2) // 2].any()  # orange edges
    assert not image[(y1 + y2) // 2, (x1 + x2) // 2].any()


# --- over HTTP -------------------------------------------------------------------------------


def vm_hwm_kib(server: ServerProcess) -> int:
    """Peak resident set size of the server process (VmHWM), KiB."""
    assert server.proc is not None
    for line in Path(f"/proc/{server.proc.pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    raise AssertionError("no VmHWM in /proc/<pid>/status")


def new_session(client: httpx.Client, camera: dict | None = None) -> str:
    r = client.post("/v1/sessions", json={"name": "bounds", "camera": camera or CAMERA_JSON})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def post_frame(client: httpx.Client, session: str, index: int, image: bytes | None, **meta):
    body = {"index": index, "timestamp": 0.1 * index, "T_world_cam": _POSE, **meta}
    files = {"image": ("f.png", image, "image/png")} if image is not None else None
    return client.post(
        f"/v1/sessions/{session}/frames", data={"meta": json.dumps(body)}, files=files
    )


def test_png_bomb_frame_is_refused_from_its_header(server, client_a, png_bomb):
    session = new_session(client_a)
    hwm = vm_hwm_kib(server)
    for send in (
        lambda: post_frame(client_a, session, 0, png_bomb),
        lambda: client_a.put(
            f"/v1/sessions/{session}/frames/0",
            params={"T_world_cam": ",".join(map(str, _POSE))},
            content=png_bomb,
        ),
    ):
        t0 = time.perf_counter()
        r = send()
        elapsed = time.perf_counter() - t0
        assert r.status_code == 422, r.text
        assert r.json()["error"]["field"] == "image"
        assert "32768×32768" in r.json()["error"]["message"]
        assert elapsed < 2.0, f"{elapsed:.1f} s for a 130 KB request"
    growth_mb = (vm_hwm_kib(server) - hwm) / 1024
    assert growth_mb < 200, f"peak RSS grew by {growth_mb:.0f} MB"
    # A normal frame still goes through.
    r = post_frame(client_a, session, 0, image_bytes(np.random.default_rng(1)))
    assert r.status_code == 200, r.text


def test_png_past_opencvs_pixel_limit_is_422_not_500(server, client_a):
    session = new_session(client_a)
    data = crafted_png(60000, 60000)
    assert len(data) < 300
    r = post_frame(client_a, session, 0, data)
    assert r.status_code == 422, r.text
    assert r.json()["error"]["field"] == "image"
    # Also with a camera as large as the pixel budget allows: never a 500.
    big = _camera_of_size(4096, 4096)
    r = post_frame(client_a, new_session(client_a, big), 0, crafted_png(4096, 4096))
    assert r.status_code == 422, r.text
    assert r.json()["error"]["field"] == "image"


def _camera_of_size(width: int, height: int) -> dict:
    """The test camera's lens (its field of view across the longer side) at another size."""
    f = K[0] / WIDTH * max(width, height)
    return {"K": [f, 0.0, width / 2, 0.0, f, height / 2, 0.0, 0.0, 1.0], "width": width,
            "height": height}  # fmt: skip


@pytest.mark.parametrize(
    ("size", "field"),
    [((16384, 16384), "camera.width"), ((4097, 4096), "camera.width"),
     ((2048, 8193), "camera.height")],
)  # fmt: skip
def test_a_camera_over_the_pixel_budget_is_refused_at_creation(client_a, size, field):
    # A 16384² camera let a 33 KB PNG cost +1.5 GB a frame (805 MB of BGR alone).
    r = client_a.post("/v1/sessions", json={"camera": _camera_of_size(*size)})
    assert r.status_code == 422, r.text
    error = r.json()["error"]
    assert error["field"] == field, error
    assert "MP" in error["message"] and "SELFSUP3D_MAX_IMAGE_PIXELS" in error["message"]


def test_a_camera_at_the_pixel_budget_is_accepted(client_a):
    assert DEFAULT_MAX_IMAGE_PIXELS == 4096 * 4096
    r = client_a.post("/v1/sessions", json={"camera": _camera_of_size(4096, 4096)})
    assert r.status_code == 201, r.text


def test_a_drive_log_over_the_pixel_budget_is_refused_at_upload(server, client_a, tmp_path):
    big = crafted_png(4097, 4096, zeros_idat(4097, 4096))
    members = _log_members(tmp_path, big)
    for i in (1, 2):
        members[f"image_2/{i:06d}.png"] = big
    lens = _camera_of_size(4097, 4096)
    write_calib_file(
        tmp_path / "calib.txt", {"P2": Camera.from_K(np.array(lens["K"]), 4097, 4096).P}
    )
    members["calib.txt"] = (tmp_path / "calib.txt").read_bytes()
    before = _sessions(client_a)
    r = client_a.post("/v1/logs", params={"name": "big"}, content=drive_log_tar(members))
    assert r.status_code == 422, r.text
    error = r.json()["error"]
    assert error["field"] == "image_2/000000.png", error
    assert "SELFSUP3D_MAX_IMAGE_PIXELS" in error["message"], error
    assert _sessions(client_a) == before


def _log_members(tmp_path: Path, first_image: bytes, n: int = 3) -> dict[str, bytes]:
    """A drive log's files (KITTI odometry layout) whose first image is ``first_image``."""
    camera = Camera.from_K(np.array(K), WIDTH, HEIGHT)
    write_calib_file(tmp_path / "calib.txt", {"P0": camera.P, "P2": camera.P})
    write_poses(tmp_path / "poses.txt", np.stack([np.eye(4)] * n))
    members = {name: (tmp_path / name).read_bytes() for name in ("calib.txt", "poses.txt")}
    members["times.txt"] = "".join(f"{0.1 * i:.6f}\n" for i in range(n)).encode()
    rng = np.random.default_rng(0)
    for i in range(n):
        members[f"image_2/{i:06d}.png"] = first_image if i == 0 else image_bytes(rng)
    return members


def _sessions(client: httpx.Client) -> list:
    return client.get("/v1/sessions").json()["sessions"]


@pytest.mark.parametrize("case", ["bomb_first", "over_api_limit", "size_disagrees"])
def test_drive_log_with_a_bad_image_header_is_refused_at_upload(
    server, client_a, png_bomb, tmp_path, case
):
    if case == "bomb_first":
        members, member = _log_members(tmp_path, png_bomb), "image_2/000000.png"
    elif case == "over_api_limit":
        # A complete (decodable) image one pixel wider than the API allows a camera to be.
        huge = crafted_png(MAX_IMAGE_SIDE + 1, 64, zeros_idat(MAX_IMAGE_SIDE + 1, 64))
        members, member = _log_members(tmp_path, huge), "image_2/000000.png"
    else:
        members = _log_members(tmp_path, image_bytes(np.random.default_rng(2)))
        members["image_2/000002.png"] = image_bytes(
            np.random.default_rng(3), size=(WIDTH * 2, HEIGHT)
        )
        member = "image_2/000002.png"
    before = _sessions(client_a)
    hwm = vm_hwm_kib(server)
    t0 = time.perf_counter()
    r = client_a.post("/v1/logs", params={"name": case}, content=drive_log_tar(members))
    elapsed = time.perf_counter() - t0
    assert r.status_code == 422, r.text
    assert r.json()["error"]["field"] == member, r.text
    assert elapsed < 3.0
    assert _sessions(client_a) == before  # no session was created
    assert (vm_hwm_kib(server) - hwm) / 1024 < 200


def test_large_camera_preview_is_scaled_down_and_cheap(server, client_a, camera):
    side = 4096  # the largest square camera of the default pixel budget
    scale = side / WIDTH  # the test camera's intrinsics scaled: the same boxes, 12.8× larger
    big_K = [v * scale for v in K[:6]] + [0.0, 0.0, 1.0]
    session = new_session(client_a, {"K": big_K, "width": side, "height": side})
    stream = synthetic_stream(camera, 12)
    k = next(i for i, d in enumerate(stream.detections) if d)
    dets = []
    for d in stream.detections[k]:
        x1, y1, x2, y2 = d.bbox
        dets.append(det_json(d.with_(bbox=(x1 * scale, y1 * scale, x2 * scale, y2 * scale))))
    r = post_frame(client_a, session, 0, None, detections=dets)
    assert r.status_code == 200, r.text
    hwm = vm_hwm_kib(server)
    r = client_a.get(f"/v1/sessions/{session}/frames/0/preview")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/png"
    growth_mb = (vm_hwm_kib(server) - hwm) / 1024
    image = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (PREVIEW_MAX_SIDE, PREVIEW_MAX_SIDE, 3)
    assert (image != 96).any(), "the detections were drawn on the scaled canvas"
    assert growth_mb < 200, f"peak RSS grew by {growth_mb:.0f} MB for one preview"


def test_preview_of_a_stored_image_of_a_large_camera(client_a):
    big = _KITTI_CAMERA.scaled(4.0)  # 4968×1500: the JPEG is decoded at 1/2, then resized
    K_big = big.K.ravel().tolist()
    session = new_session(client_a, {"K": K_big, "width": big.width, "height": big.height})
    _, det = _car_and_its_detection(big, 1.0, 12.0, 0.3)
    jpeg = image_bytes(np.random.default_rng(4), ".jpg", size=(big.width, big.height))
    r = post_frame(client_a, session, 0, jpeg, detections=[det_json(det)])
    assert r.status_code == 200, r.text
    r = client_a.get(f"/v1/sessions/{session}/frames/0/preview")
    assert r.status_code == 200, r.text
    image = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (618, PREVIEW_MAX_SIDE, 3)
