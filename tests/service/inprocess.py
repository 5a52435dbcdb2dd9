"""A real uvicorn server in a thread of the test process, serving an app the test can extend
(e.g. with a route that fails, or one that holds an admission slot) and inspect
(``app.state``)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import uvicorn
from fastapi import FastAPI

from service.config import Settings
from service.main import create_app
from tests.service.conftest import KEYS, free_port


def make_app(data_dir: Path, model: Path, **settings) -> FastAPI:
    return create_app(Settings(api_keys=KEYS, data_dir=data_dir, model_path=model, **settings))


@contextmanager
def serving(app: FastAPI, timeout: float = 60.0) -> Iterator[str]:
    """Serves ``app`` on a free loopback port; yields its base URL."""
    port = free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("in-process server did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=30)
