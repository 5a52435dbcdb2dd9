"""A small HTTP client of the labeling service (httpx), used by the CLI and by the trainer.

Example::

    client = Client("http://127.0.0.1:8000", api_key="key1")
    session = client.create_session(camera={"P": P.ravel().tolist(), "width": W, "height": H})
    client.add_frame(session["id"], 0, T_world_cam, image=png_bytes)
    client.download_dataset(session["id"], "out/")  # KITTI object layout
"""

from __future__ import annotations

import itertools
import json
import os
import tarfile
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import httpx
import numpy as np

__all__ = [
    "CLIENT_ERRORS",
    "Client",
    "Frame",
    "ServiceHTTPError",
    "describe_error",
    "drive_log_files",
    "pack_drive_log",
]


class ServiceHTTPError(RuntimeError):
    """A non-2xx answer; ``status``, ``field`` and ``message`` come from the error body."""

    def __init__(self, status: int, field: str | None, message: str):
        self.status, self.field, self.message = status, field, message
        where = f" field {field!r}:" if field else ""
        super().__init__(f"HTTP {status}:{where} {message}")


def describe_error(exc: BaseException) -> str | None:
    """One line for a command's user: what the service answered, or that it cannot be reached."""
    if isinstance(exc, ServiceHTTPError):
        return f"service answered {exc}"
    if isinstance(exc, httpx.HTTPError):
        try:
            where = str(exc.request.url.copy_with(path="/", query=None))
        except RuntimeError:  # an error raised outside any request
            where = "the service"
        return f"cannot reach {where}: {exc}"
    return None


# What a command that talks to the service turns into exit 2 (see selfsup3d.command).
CLIENT_ERRORS: dict[type[BaseException], int] = {ServiceHTTPError: 2, httpx.HTTPError: 2}


def _object(data: Any) -> dict[str, Any]:
    """Parsed JSON that the API documents as an object (not checked here: the contract)."""
    return cast(dict[str, Any], data)


def _objects(data: Any) -> list[dict[str, Any]]:
    """Parsed JSON that the API documents as a list of objects (not checked here)."""
    return cast(list[dict[str, Any]], data)


def _raise_for(response: httpx.Response) -> httpx.Response:
    if response.is_success:
        return response
    try:
        response.read()
        error = response.json().get("error", {})
        field, message = error.get("field"), error.get("message", response.text)
    except (ValueError, AttributeError):
        field, message = None, response.text[:200]
    raise ServiceHTTPError(response.status_code, field, message)


DRIVE_LOG_FILES = ("calib.txt", "poses.txt", "times.txt")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _batches(frames: Iterator[Frame], size: int) -> Iterator[list[Frame]]:
    """``frames`` in lists of ``size`` (the last one shorter)."""
    while batch := list(itertools.islice(frames, size)):
        yield batch


def drive_log_files(log_dir: str | os.PathLike) -> dict[str, Path]:
    """The files of a drive-log folder by their name in the archive the service reads.

    Two layouts are accepted:

    * the archive's own: ``LOG_DIR/calib.txt``, ``poses.txt``, ``times.txt``, ``image_2/``;
    * KITTI odometry's (what ``selfsup3d synth sequences`` writes): ``LOG_DIR`` is
      ``…/sequences/SS`` with ``calib.txt``, ``times.txt`` and ``image_2/``, and its poses
      are ``…/poses/SS.txt`` beside ``sequences/`` (packed as ``poses.txt``).

    A file missing from both layouts is left out (the service names it). Symbolic links are
    resolved: the archive holds their targets' bytes, never a link.

    Raises:
        FileNotFoundError: ``log_dir`` is not a folder.
    """
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        what = "is not a folder" if log_dir.exists() else "no such folder"
        raise FileNotFoundError(f"{log_dir}: {what} (expected a drive log, KITTI odometry layout)")
    found = {name: log_dir / name for name in DRIVE_LOG_FILES if (log_dir / name).is_file()}
    odometry_poses = log_dir.resolve().parent.parent / "poses" / f"{log_dir.resolve().name}.txt"
    if "poses.txt" not in found and odometry_poses.is_file():
        found["poses.txt"] = odometry_poses
    images = sorted(
        p for p in (log_dir / "image_2").glob("*") if p.suffix.lower() in IMAGE_SUFFIXES
    )
    found.update({f"image_2/{p.name}": p for p in images if p.is_file()})
    return {name: path.resolve() for name, path in found.items()}


def pack_drive_log(log_dir: str | os.PathLike, archive: str | os.PathLike) -> int:
    """Tars a drive-log folder (either layout of :func:`drive_log_files`).

    Returns:
        The number of images packed.
    """
    files = drive_log_files(log_dir)
    with tarfile.open(archive, "w", dereference=True) as tar:
        for name, path in files.items():
            tar.add(path, arcname=name, recursive=False)
    return sum(name.startswith("image_2/") for name in files)


@dataclass(frozen=True)
class Frame:
    """One frame to send: its index, pose (4×4 or 12/16 numbers), time, and its image
    (JPEG/PNG bytes) and/or fleet-side detections (the service's wire form, ``DetectionWire``:
    e.g. the ``detections`` of an earlier answer)."""

    index: int
    T_world_cam: np.ndarray | Sequence[float]
    timestamp: float = 0.0
    image: bytes | None = None
    detections: Sequence[dict[str, Any]] | None = None

    def meta(self) -> dict[str, Any]:
        """The frame's ``FrameMeta`` JSON."""
        meta: dict[str, Any] = {
            "index": int(self.index),
            "timestamp": float(self.timestamp),
            "T_world_cam": np.asarray(self.T_world_cam, dtype=np.float64).ravel().tolist(),
        }
        if self.detections is not None:
            meta["detections"] = list(self.detections)
        return meta


class Client:
    """Client of one service.

    Args:
        base_url: e.g. ``http://127.0.0.1:8000``.
        api_key: bearer key (default: ``$SELFSUP3D_API_KEY``).
        timeout: seconds per request.
        retries: extra attempts on connection errors and 503 (frame uploads are idempotent).
    """

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout: float = 60.0,
        retries: int = 3,
    ):
        try:
            url = httpx.URL(base_url)
        except httpx.InvalidURL:
            url = None
        if url is None or url.scheme not in ("http", "https") or not url.host:
            raise ValueError(f"server: expected a URL like http://127.0.0.1:8000, got {base_url!r}")
        api_key = api_key if api_key is not None else os.environ.get("SELFSUP3D_API_KEY", "")
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._http = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout)
        self._retries = retries

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _request(self, method: str, url: str, **kwargs: Any) -> httpx.Response:
        """One request, made anew for each attempt (a body streamed from a file, as a
        drive log's, is read as it is sent, never whole into memory)."""
        return self._retried(lambda: self._http.request(method, url, **kwargs))

    def _send(self, request: httpx.Request) -> httpx.Response:
        """``request``, built and its body read beforehand (so it can be sent again)."""
        return self._retried(lambda: self._http.send(request))

    def _retried(self, attempt: Callable[[], httpx.Response]) -> httpx.Response:
        """``attempt()`` again on connection errors and 503; a non-2xx answer raises
        :class:`ServiceHTTPError`."""
        for n in range(self._retries + 1):
            try:
                response = attempt()
            except httpx.TransportError:
                if n == self._retries:
                    raise
                time.sleep(0.2 * 2**n)
                continue
            if response.status_code == 503 and n < self._retries:
                time.sleep(0.2 * 2**n)
                continue
            return _raise_for(response)
        raise AssertionError("unreachable")

    # -- sessions ---------------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        return _object(self._request("GET", "/healthz").json())

    def create_session(
        self, camera: dict[str, Any], name: str = "", options: dict[str, Any] | None = None
    ) -> dict[str, Any]:
        body = {"name": name, "camera": camera, "options": options or {}}
        return _object(self._request("POST", "/v1/sessions", json=body).json())

    def session(self, session_id: str) -> dict[str, Any]:
        return _object(self._request("GET", f"/v1/sessions/{session_id}").json())

    def sessions(self) -> list[dict[str, Any]]:
        return _objects(self._request("GET", "/v1/sessions").json()["sessions"])

    def close_session(self, session_id: str) -> dict[str, Any]:
        return _object(self._request("POST", f"/v1/sessions/{session_id}/close").json())

    def delete_session(self, session_id: str) -> None:
        self._request("DELETE", f"/v1/sessions/{session_id}")

    def add_frame(
        self,
        session_id: str,
        index: int,
        T_world_cam: np.ndarray | Sequence[float],
        timestamp: float = 0.0,
        image: bytes | None = None,
        detections: Sequence[dict[str, Any]] | None = None,
    ) -> dict[str, Any]:
        """Adds one frame (multipart).

        ``detections``: fleet-side detections in the service's one wire form of a detection
        (``DetectionWire`` of the OpenAPI: KITTI fields, score, σ), e.g. the ``detections`` of
        an earlier answer, which validate as they are. (This client imports nothing of the
        service, so the trainer can use it alone: it passes the dicts through.)
        """
        meta = Frame(index, T_world_cam, timestamp, image, detections).meta()
        files = {"image": ("image", image, "application/octet-stream")} if image else None
        return _object(
            self._request(
                "POST",
                f"/v1/sessions/{session_id}/frames",
                data={"meta": json.dumps(meta)},
                files=files,
            ).json()
        )

    def add_frames(self, session_id: str, frames: Sequence[Frame]) -> list[dict[str, Any]]:
        """Adds a batch of frames in one request and ONE commit (all durable, or none, when
        it answers); returns each frame's answer (``FrameOut``), in order. Re-sending a batch
        (after a lost answer) is answered ``replayed`` frame by frame."""
        return self._answers(self._batch_request(session_id, frames))

    def _answers(self, batch: httpx.Request) -> list[dict[str, Any]]:
        """The frames' answers to a batch request."""
        return _objects(self._send(batch).json()["frames"])

    def _batch_request(self, session_id: str, frames: Sequence[Frame]) -> httpx.Request:
        """The POST …/frames/batch of ``frames``, its multipart body encoded."""
        body = json.dumps({"frames": [f.meta() for f in frames]})
        files: list[tuple[str, tuple[str | None, Any, str]]] = [
            ("meta", (None, body, "application/json"))
        ]
        for i, frame in enumerate(frames):
            if frame.image is not None:
                files.append(
                    (f"frames[{i}].image", ("image", frame.image, "application/octet-stream"))
                )
        request = self._http.build_request(
            "POST",
            f"/v1/sessions/{session_id}/frames/batch",
            params={"count": len(frames)},
            files=files,
        )
        request.read()
        return request

    def stream_frames(
        self, session_id: str, frames: Iterable[Frame], batch_size: int = 8
    ) -> Iterator[dict[str, Any]]:
        """Sends ``frames`` in batches of ``batch_size`` (at most the service's 64), in order;
        yields each frame's answer once its batch is committed.

        One batch at a time is in flight (the service takes a session's frames in order);
        the next one is read from ``frames`` and encoded in another thread meanwhile, so
        the service does not wait for the client between batches. ``frames`` is read
        only that far ahead (a drive log's images need not all be in memory).
        """
        if not 1 <= batch_size <= 64:
            raise ValueError(f"batch_size: expected 1 to 64, got {batch_size}")
        batches = _batches(iter(frames), batch_size)

        def encoded() -> httpx.Request | None:
            batch = next(batches, None)
            return None if batch is None else self._batch_request(session_id, batch)

        with ThreadPoolExecutor(1, thread_name_prefix="selfsup3d-encode") as encoder:
            ahead = encoder.submit(encoded)
            while (request := ahead.result()) is not None:
                ahead = encoder.submit(encoded)
                yield from self._answers(request)

    def frame(self, session_id: str, index: int) -> dict[str, Any]:
        """A committed frame (``FrameInfo``): ``T_world_cam``, its detections, its model."""
        return _object(self._request("GET", f"/v1/sessions/{session_id}/frames/{index}").json())

    def labels(
        self, session_id: str, index: int, kitti: bool = False, difficulty: str = "all"
    ) -> dict[str, Any] | str:
        """A frame's labels now (JSON ``LabelsOut``, or a KITTI label file's text), those of
        KITTI level ``difficulty`` (easy, moderate, hard, all)."""
        params = {"format": "kitti" if kitti else "json", "difficulty": difficulty}
        response = self._request(
            "GET", f"/v1/sessions/{session_id}/frames/{index}/labels", params=params
        )
        return response.text if kitti else response.json()

    def all_labels(
        self, session_id: str, first: int = 0, last: int | None = None
    ) -> dict[str, Any]:
        """Every frame's corrected labels in ``first..last`` (JSON ``AllLabelsOut``)."""
        params: dict[str, Any] = {"first": first} | ({} if last is None else {"last": last})
        return _object(
            self._request("GET", f"/v1/sessions/{session_id}/labels", params=params).json()
        )

    def correct(
        self, session_id: str, op: str, revision: int, reviewer: str, **fields: Any
    ) -> dict[str, Any]:
        """Makes one correction (``op`` and its fields, see the API); returns it as stored
        (``revision``: the session revision after it). A 409 names the later correction."""
        body = {"op": op, "revision": revision, "reviewer": reviewer, **fields}
        return _object(
            self._request("POST", f"/v1/sessions/{session_id}/corrections", json=body).json()
        )

    def corrections(self, session_id: str) -> dict[str, Any]:
        """The live corrections, in order, each with where it attaches now."""
        return _object(self._request("GET", f"/v1/sessions/{session_id}/corrections").json())

    def undo(self, session_id: str, correction_id: str) -> dict[str, Any]:
        """Undoes a correction; returns the session revision after it."""
        url = f"/v1/sessions/{session_id}/corrections/{correction_id}"
        return _object(self._request("DELETE", url).json())

    def landmark_map(self, session_id: str) -> dict[str, Any]:
        return _object(self._request("GET", f"/v1/sessions/{session_id}/map").json())

    def rerun(self, session_id: str, model_version: str | None = None) -> dict[str, Any]:
        body = {"model_version": model_version} if model_version else {}
        return _object(self._request("POST", f"/v1/sessions/{session_id}/rerun", json=body).json())

    def wait(
        self,
        session_id: str,
        timeout: float = 3600.0,
        poll: float = 0.5,
        on_progress: Callable[[dict[str, Any]], None] | None = None,
    ) -> dict[str, Any]:
        """Polls until the session leaves ``processing``; returns it (check ``status``)."""
        deadline = time.monotonic() + timeout
        while True:
            session = self.session(session_id)
            if on_progress:
                on_progress(session)
            if session["status"] != "processing":
                return session
            if time.monotonic() > deadline:
                raise TimeoutError(f"session {session_id} still processing after {timeout} s")
            time.sleep(poll)

    # -- drive logs and datasets ------------------------------------------------------------

    def upload_drive_log(
        self, log_dir: str | os.PathLike, name: str = "", score_threshold: float | None = None
    ) -> dict[str, Any]:
        """Packs a drive-log folder into a tar and uploads it (streamed from a temp file).

        ``score_threshold``: the detector's (None: the service's default)."""
        params: dict[str, Any] = {"name": name or Path(log_dir).name}
        if score_threshold is not None:
            params["score_threshold"] = score_threshold
        with tempfile.TemporaryDirectory() as tmp:
            archive = Path(tmp) / "log.tar"
            pack_drive_log(log_dir, archive)
            with open(archive, "rb") as f:
                return _object(
                    self._request(
                        "POST",
                        "/v1/logs",
                        params=params,
                        content=f,
                        headers={"Content-Type": "application/x-tar"},
                    ).json()
                )

    def download_dataset(
        self, session_id: str, out_dir: str | os.PathLike, difficulty: str = "all"
    ) -> dict[str, Any]:
        """Downloads a session's KITTI object-layout dataset into ``out_dir``, with the labels
        of KITTI level ``difficulty`` (easy, moderate, hard, all).

        Returns:
            The archive's manifest (session, map revision, frames, model versions).
        """
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory() as tmp:
            archive = Path(tmp) / "dataset.tar"
            url = f"/v1/sessions/{session_id}/dataset"
            params = {"difficulty": difficulty}
            with self._http.stream("GET", url, params=params) as response:
                _raise_for(response)
                with open(archive, "wb") as f:
                    for chunk in response.iter_bytes():
                        f.write(chunk)
            with tarfile.open(archive) as tar:
                tar.extractall(out_dir, filter="data")
        return _object(json.loads((out_dir / "manifest.json").read_text(encoding="utf-8")))

    # -- models -----------------------------------------------------------------------------

    def models(self) -> dict[str, Any]:
        return _object(self._request("GET", "/v1/models").json())

    def upload_model(self, path: str | os.PathLike, name: str = "") -> dict[str, Any]:
        data = Path(path).read_bytes()
        return _object(
            self._request(
                "POST",
                "/v1/models",
                params={"name": name or Path(path).name},
                content=data,
                headers={"Content-Type": "application/octet-stream"},
            ).json()
        )

    def activate_model(self, version: str) -> dict[str, Any]:
        return _object(self._request("POST", f"/v1/models/{version}/activate").json())
