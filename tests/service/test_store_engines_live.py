"""The real service over HTTP on PostgreSQL with the blobs in the database as well
(``SELFSUP3D_BLOB_STORE=postgres``): images out of order, kill -9, restart, the same labels,
replays and the 409; deleting a session deletes its blob rows."""

from __future__ import annotations

import numpy as np
import psycopg
import pytest

from service.client import Client, ServiceHTTPError
from tests.service.conftest import CAMERA_JSON, ServerProcess, image_bytes, pose_forward
from tests.service.databases import postgres_database

N_FRAMES = 8
ORDER = [2, 0, 1, 5, 3, 4, 7, 6]  # out of order


def _blob_rows(url: str) -> int:
    with psycopg.connect(url) as conn:
        return conn.execute("SELECT COUNT(*) FROM blobs").fetchone()[0]


def test_images_in_postgres_survive_kill9(tmp_path, model_path):
    rng = np.random.default_rng(0)
    images = [image_bytes(rng, ".jpg") for _ in range(N_FRAMES)]
    with postgres_database() as url:
        engine = {"database_url": url, "blob_store": "postgres"}
        server = ServerProcess(tmp_path / "store", model_path, **engine).start()
        with Client(server.url, "key-a") as c:
            session_id = c.create_session(CAMERA_JSON)["id"]
            answers = {k: c.add_frame(session_id, k, pose_forward(k), image=images[k])
                       for k in ORDER}  # fmt: skip
            before = [c.labels(session_id, k) for k in range(N_FRAMES)]
        server.kill9()
        assert _blob_rows(url) == N_FRAMES + 1  # the images and the default model
        server = ServerProcess(tmp_path / "store", model_path, port=server.port, **engine).start()
        try:
            with Client(server.url, "key-a") as c:
                assert [c.labels(session_id, k) for k in range(N_FRAMES)] == before
                for k in (0, N_FRAMES - 1):
                    frame = c._request("GET", f"/v1/sessions/{session_id}/frames/{k}").json()
                    assert frame["detections"] == answers[k]["detections"]
                    preview = c._request("GET", f"/v1/sessions/{session_id}/frames/{k}/preview")
                    assert preview.status_code == 200 and preview.content[:4] == b"\x89PNG"
                again = c.add_frame(session_id, 3, pose_forward(3), image=images[3])
                assert again["replayed"]
                with pytest.raises(ServiceHTTPError) as info:  # another frame, same index
                    c.add_frame(session_id, 3, pose_forward(30), image=images[3])
                assert info.value.status == 409
                c.delete_session(session_id)
            assert _blob_rows(url) == 1  # the model's blob stays
            assert not list((tmp_path / "store" / "blobs").glob("*/*"))  # no blob directory
        finally:
            server.stop()
