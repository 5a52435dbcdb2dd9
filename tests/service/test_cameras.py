"""Session cameras are checked where they enter: a request's P or K, a drive log's calib.txt.

Real calibrations (KITTI's, with its original P2 whose last row is ``0 0 1 0.0027``,
nuScenes', Cityscapes', KITTI-360's) are cameras; a matrix no pinhole camera has (a focal length of no plausible
size for its image, a principal point outside the image, a last row other than ``0 0 1``) is
a 422 naming ``camera.P`` / ``camera.K`` at creation, or ``calib.txt`` for a drive log, with a
message that says what is wrong.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mapping.contracts.kitti import read_projection
from service.cameras import MAX_FOV_DEG, MIN_FOV_DEG, CameraInvalid, checked_camera
from tests.conftest import KITTI_TRACKING
from tests.service.conftest import CAMERA_JSON, K, drive_log_tar, image_bytes

# KITTI's original P2 (camera 2 of the raw/tracking calibrations): the stereo offset makes
# its last row 0 0 1 0.0027 — a valid camera.
KITTI_P2 = [721.5377, 0.0, 609.5593, 44.85728, 0.0, 721.5377, 172.854, 0.2163791,
            0.0, 0.0, 1.0, 0.002745884]  # fmt: skip
KITTI_P3 = [721.5377, 0.0, 609.5593, -339.5242, 0.0, 721.5377, 172.854, 2.199936,
            0.0, 0.0, 1.0, 0.002729905]  # fmt: skip
KITTI_SIZE = (1242, 375)


def _f_for_fov(fov_deg: float, side: float) -> float:
    return side / (2.0 * math.tan(math.radians(fov_deg) / 2.0))


def _with(matrix: list[float], **changes: float) -> list[float]:
    """``matrix`` (K: 9 numbers, P: 12) with entries changed by (row, column) name ``m01``."""
    out = list(matrix)
    cols = 3 if len(matrix) == 9 else 4
    for key, value in changes.items():
        out[int(key[1]) * cols + int(key[2])] = value
    return out


_P_TEST = [*K[:3], 0.0, *K[3:6], 0.0, *K[6:], 0.0]  # the test camera as a P

# (camera, field, what the message says). Before the check each of these was a 201 (or,
# for a focal length of 0, a 422 naming only "camera").
BAD_CAMERAS = [
    ({"K": _with(K, m00=0.0)}, "camera.K", "focal length"),
    ({"K": _with(K, m11=-150.0)}, "camera.K", "focal length"),
    ({"K": _with(K, m00=1e6, m11=1e6)}, "camera.K", "field of view"),  # 0.02°
    ({"K": _with(K, m00=1.0, m11=1.0)}, "camera.K", "field of view"),  # 178°
    ({"K": _with(K, m11=15000.0)}, "camera.K", "field of view"),  # fy alone
    ({"K": _with(K, m02=1000.0)}, "camera.K", "principal point"),
    ({"K": _with(K, m12=-5.0)}, "camera.K", "principal point"),
    ({"K": _with(K, m22=2.0)}, "camera.K", "last row"),
    ({"K": _with(K, m20=0.1)}, "camera.K", "last row"),
    ({"K": _with(K, m10=3.0)}, "camera.K", "upper triangular"),
    ({"K": _with(K, m00=1e308, m11=1e308)}, "camera.K", "field of view"),
    ({"K": K[:8]}, "camera.K", "9 numbers"),
    ({"P": _with(_P_TEST, m22=2.0)}, "camera.P", "last row"),
    ({"P": _with(_P_TEST, m21=1e-3)}, "camera.P", "last row"),
    ({"P": _with(_P_TEST, m03=1e12)}, "camera.P", "offset"),
    ({"P": _with(_P_TEST, m02=-1.0)}, "camera.P", "principal point"),
    ({"P": _P_TEST[:11]}, "camera.P", "12 numbers"),
]


@pytest.mark.parametrize(("matrix", "field", "why"), BAD_CAMERAS)
def test_a_camera_no_lens_makes_is_a_422_naming_its_matrix(client_a, matrix, field, why):
    camera = {**matrix, "width": CAMERA_JSON["width"], "height": CAMERA_JSON["height"]}
    r = client_a.post("/v1/sessions", json={"camera": camera})
    assert r.status_code == 422, r.text
    error = r.json()["error"]
    assert error["field"] == field, error
    assert why in error["message"], error


# Real cameras, from their datasets' published calibrations: P (12) or K (9), width, height.
REAL_CAMERAS = [
    ({"P": KITTI_P2}, *KITTI_SIZE),
    # KITTI's P3: camera 3, 0.47 m to the right of camera 0.
    ({"P": KITTI_P3}, *KITTI_SIZE),
    # nuScenes CAM_FRONT, Cityscapes, KITTI-360 perspective camera 00.
    ({"K": [1266.417, 0.0, 816.267, 0.0, 1266.417, 491.507, 0.0, 0.0, 1.0]}, 1600, 900),
    ({"K": [2262.52, 0.0, 1096.98, 0.0, 2265.3, 513.137, 0.0, 0.0, 1.0]}, 2048, 1024),
    ({"K": [552.554, 0.0, 682.049, 0.0, 552.554, 238.77, 0.0, 0.0, 1.0]}, 1408, 376),
]


def test_every_real_camera_is_accepted(client_a):
    P2 = read_projection(KITTI_TRACKING / "calib" / "0000.txt", "P2").ravel().tolist()
    for matrix, width, height in [({"P": P2}, *KITTI_SIZE), *REAL_CAMERAS]:
        camera = {**matrix, "width": width, "height": height}
        r = client_a.post("/v1/sessions", json={"camera": camera})
        assert r.status_code == 201, r.text
        given = matrix.get("P") or [*matrix["K"][:3], 0, *matrix["K"][3:6], 0, 0, 0, 1, 0]
        assert r.json()["camera"]["P"] == pytest.approx(given)


@pytest.mark.parametrize("fov", [MIN_FOV_DEG + 0.01, 45.0, 90.0, MAX_FOV_DEG - 0.01])
def test_field_of_view_bounds_are_inclusive_of_real_lenses(fov):
    width, height = 1920, 1080
    f = _f_for_fov(fov, max(width, height))
    camera = checked_camera(width, height, K=[f, 0, width / 2, 0, f, height / 2, 0, 0, 1])
    assert camera.fx == pytest.approx(f)


@pytest.mark.parametrize("fov", [MIN_FOV_DEG - 0.01, MAX_FOV_DEG + 0.01])
def test_field_of_view_just_outside_the_bounds_is_refused(fov):
    width, height = 1920, 1080
    f = _f_for_fov(fov, max(width, height))
    with pytest.raises(CameraInvalid, match="field of view") as info:
        checked_camera(width, height, K=[f, 0, width / 2, 0, f, height / 2, 0, 0, 1])
    assert info.value.field == "K"


def test_the_principal_point_may_lie_on_the_image_border():
    checked_camera(320, 96, K=_with(K, m02=0.0, m12=96.0))
    checked_camera(320, 96, K=_with(K, m02=320.0, m12=0.0))


def test_a_non_finite_matrix_is_refused_by_the_check_itself():
    # The request schema refuses NaN/Inf before the check; a calib.txt reaches it.
    with pytest.raises(CameraInvalid, match="finite") as info:
        checked_camera(1242, 375, P=_with(KITTI_P2, m03=float("nan")))
    assert info.value.field == "P"


def _drive_log_tar(P2_line: str) -> bytes:
    n = 2
    members = {
        "calib.txt": f"P0: {' '.join(map(str, KITTI_P2))}\nP2: {P2_line}\n".encode(),
        "poses.txt": "".join("1 0 0 0 0 1 0 0 0 0 1 0\n" for _ in range(n)).encode(),
        "times.txt": "".join(f"{0.1 * i:.6f}\n" for i in range(n)).encode(),
    }
    rng = np.random.default_rng(0)
    for i in range(n):
        members[f"image_2/{i:06d}.png"] = image_bytes(rng)  # 320×96, the test camera's size
    return drive_log_tar(members)


@pytest.mark.parametrize(
    ("P2", "why"),
    [
        (_with(_P_TEST, m02=1000.0), "principal point"),
        (_with(_P_TEST, m00=1e6, m11=1e6), "field of view"),
        (_with(_P_TEST, m22=0.5), "last row"),
        (_with(_P_TEST, m00=0.0), "focal length"),
    ],
)
def test_a_drive_logs_bad_calibration_is_a_422_naming_the_file_and_key(client_a, P2, why):
    before = client_a.get("/v1/sessions").json()["sessions"]
    r = client_a.post("/v1/logs", content=_drive_log_tar(" ".join(map(str, P2))))
    assert r.status_code == 422, r.text
    error = r.json()["error"]
    assert error["field"] == "calib.txt", error
    assert "P2" in error["message"] and why in error["message"], error
    assert client_a.get("/v1/sessions").json()["sessions"] == before


def test_a_drive_log_with_a_good_calibration_is_accepted(client_a):
    r = client_a.post("/v1/logs", content=_drive_log_tar(" ".join(map(str, _P_TEST))))
    assert r.status_code == 202, r.text
